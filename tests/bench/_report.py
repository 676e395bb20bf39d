"""The benchmarks' figures, written into ``docs/pages/benchmarks.md`` by the benchmarks.

Each benchmark ends with ``sys.exit(_report.run(main, "<name>"))``: what ``main`` prints
(its table, ending with the one last line) goes to the terminal as before and, when ``main``
returns 0, replaces the benchmark's own section of the page, with the command line, the
time, the commit and the machine's load beside it. The other sections are kept as they are,
so the page always holds each benchmark's latest run, and nobody edits the figures by hand.

A section is the text between ``<!-- bench:<name> -->`` and ``<!-- /bench:<name> -->``;
sections are kept in the order of :data:`ORDER` (a name not in it goes last).
"""

from __future__ import annotations

import io
import os
import re
import shlex
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import TextIO

ROOT = Path(__file__).resolve().parents[2]
PAGE = ROOT / "docs" / "pages" / "benchmarks.md"
ORDER = ("shifts", "simulate", "fusion", "calibration", "pipeline", "recording", "fuzz")
HEADER = """\
# Benchmarks

The latest figures of each benchmark in `tests/bench/`, written by the benchmark itself at
the end of a run (`tests/bench/_report.py`): running `python tests/bench/bench_<name>.py`
from the repository root replaces its section below and leaves the others. Do not edit the
figures by hand. What each benchmark measures, and its targets, are in
[Tests and benchmarks](testing.md#benchmarks).
"""
_SECTION = re.compile(r"<!-- bench:(?P<name>[\w-]+) -->\n.*?<!-- /bench:(?P=name) -->\n", re.S)


class _Tee(io.TextIOBase):
    """Writes go to the terminal and are kept."""

    def __init__(self, terminal: TextIO) -> None:
        self.terminal = terminal
        self.kept = io.StringIO()

    def write(self, text: str) -> int:
        self.kept.write(text)
        return self.terminal.write(text)

    def flush(self) -> None:
        self.terminal.flush()

    def isatty(self) -> bool:
        return self.terminal.isatty()


def _commit() -> str:
    """The checkout's commit, ``+`` when it has uncommitted changes (``unknown`` outside git)."""
    try:
        head = subprocess.run(
            ["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(ROOT), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head + ("+" if dirty else "")


def section(name: str, output: str, *, command: str, when: str, machine: str) -> str:
    """One benchmark's section of the page.

    Parameters
    ----------
    name : str
        The benchmark's name, ``shifts`` for ``bench_shifts.py``.
    output : str
        Everything the benchmark printed: its table, ending with its one last line.
    command : str
        The command line it ran with.
    when : str
        When it ran, and on which commit.
    machine : str
        The machine it ran on (CPUs, load).

    Returns
    -------
    str
        The section, between its two markers.
    """
    lines = output.rstrip().splitlines()
    last = next((line for line in reversed(lines) if line.strip()), "")
    body = "\n".join(lines).replace("```", "'''")
    return (
        f"<!-- bench:{name} -->\n## {name}\n\n`{command}`: {when}; {machine}.\n\n"
        f"Last line:\n\n```text\n{last}\n```\n\nThe run's table:\n\n```text\n{body}\n```\n"
        f"<!-- /bench:{name} -->\n"
    )


def replace_section(page: str, name: str, text: str) -> str:
    """``page`` with the section ``name`` replaced by ``text`` (added if it had none).

    The page's header is kept if it has one (:data:`HEADER` otherwise), and the sections are
    put in the order of :data:`ORDER`.
    """
    sections = {m["name"]: m.group(0) for m in _SECTION.finditer(page)}
    first = _SECTION.search(page)
    header = page[: first.start()] if first else (page if page.strip() else HEADER)
    sections[name] = text
    rank = {n: i for i, n in enumerate(ORDER)}
    names = sorted(sections, key=lambda n: (rank.get(n, len(ORDER)), n))
    return header.rstrip("\n") + "\n\n" + "\n".join(sections[n] for n in names)


def record(name: str, output: str, page: Path = PAGE) -> None:
    """Replace the section ``name`` of ``page`` with this run's ``output``.

    Parameters
    ----------
    name : str
        The benchmark's name, ``shifts`` for ``bench_shifts.py``.
    output : str
        Everything the benchmark printed, its last line last.
    page : Path
        The generated page (``docs/pages/benchmarks.md``); written under a temporary name
        and moved into place, so an interrupted write leaves the earlier page.
    """
    command = "python " + shlex.join(
        [os.path.relpath(sys.argv[0], ROOT) if sys.argv[0] else "-", *sys.argv[1:]]
    )
    when = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()) + f", commit {_commit()}"
    load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    machine = f"{os.cpu_count()} CPUs, load average {load} at the end"
    old = page.read_text(encoding="utf-8") if page.exists() else ""
    new = replace_section(
        old, name, section(name, output, command=command, when=when, machine=machine)
    )
    tmp = page.with_name(f".{page.name}.tmp")
    tmp.write_text(new, encoding="utf-8")
    os.replace(tmp, page)


def run(main: Callable[[], int], name: str) -> int:
    """Run a benchmark's ``main`` and, when it returns 0, record what it printed.

    Parameters
    ----------
    main : callable
        The benchmark's ``main()``, returning the process's exit status.
    name : str
        The benchmark's name, ``shifts`` for ``bench_shifts.py``.

    Returns
    -------
    int
        ``main``'s exit status.
    """
    terminal = sys.stdout
    tee = _Tee(terminal)
    sys.stdout = tee
    try:
        status = main()
    finally:
        sys.stdout = terminal
    if status == 0:
        record(name, tee.kept.getvalue(), PAGE)
        print(f"figures written to {os.path.relpath(PAGE)} (section {name})")
    return status
