"""The command line: version, help without heavy imports, one-line errors, signals."""

from __future__ import annotations

import argparse
import contextlib
import signal
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

from visiodometry import __version__
from visiodometry.app import cli
from visiodometry.core.atomic import OutputKind, claim_output


def test_version(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        cli.main(["--version"])
    assert info.value.code == 0
    assert __version__ in capsys.readouterr().out


def test_help_imports_nothing_heavy() -> None:
    code = (
        "import sys; from visiodometry.app import cli; "
        "import contextlib, io\n"
        "with contextlib.redirect_stdout(io.StringIO()):\n"
        "    try: cli.main(['--help'])\n"
        "    except SystemExit: pass\n"
        "mods = ('gtsam', 'cv2', 'numpy', 'rosbags', 'matplotlib')\n"
        "heavy = [m for m in mods if m in sys.modules]\n"
        "print(heavy)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_every_verb_has_help_with_example() -> None:
    for verb in cli.VERBS:
        parser = cli.build_parser(verb)
        sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
        text = sub.choices[verb].format_help()
        assert "example:" in text and f"visiodometry {verb}" in text


def test_no_verb_prints_help_and_fails(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main([]) == 2
    assert "COMMAND" in capsys.readouterr().out


def _swallowing_run(out: Path, signum: int) -> Callable[[argparse.Namespace], int]:
    """A verb that stages an output, gets ``signum`` where its exception is lost (as in an
    at-fork hook or a ``__del__``), and goes on to put the output in place."""

    def run(args: argparse.Namespace) -> int:
        with claim_output(out, OutputKind("t", "a test output", folder=True)) as claim:
            claim.staging.mkdir()
            (claim.staging / "result.txt").write_text("new")
            with contextlib.suppress(BaseException):  # lost, as Python may lose it
                signal.raise_signal(signum)
        return 0

    return run


@pytest.mark.parametrize(
    ("signum", "status", "word"), [(15, 143, "terminated"), (2, 130, "interrupted")]
)
def test_sigterm_and_ctrl_c_end_the_run_and_write_nothing(
    signum: int,
    status: int,
    word: str,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    # issue 12 section 3: SIGTERM is handled as Ctrl-C: one line, 143 (128 + 15) or 130
    # (128 + 2), the outputs untouched, even when the signal's exception was swallowed
    from visiodometry.app.commands import inspect

    out = tmp_path / "out"
    monkeypatch.setattr(inspect, "run", _swallowing_run(out, signum))
    before = signal.getsignal(signum)
    assert cli.main(["inspect", str(tmp_path)]) == status
    assert capsys.readouterr().err == f"visiodometry inspect: {word}\n"
    assert list(tmp_path.iterdir()) == []  # no output, no temporary, no lock file
    assert signal.getsignal(signum) is before
    # and the next run writes again
    monkeypatch.setattr(inspect, "run", lambda args: _write(out))
    assert cli.main(["inspect", str(tmp_path)]) == 0
    assert (out / "result.txt").read_text() == "next"


def _write(out: Path) -> int:
    with claim_output(out, OutputKind("t", "a test output", folder=True)) as claim:
        claim.staging.mkdir()
        (claim.staging / "result.txt").write_text("next")
    return 0
