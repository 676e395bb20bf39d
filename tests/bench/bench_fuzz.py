"""Fuzzing benchmark: the fuzzers of the test suite (``tests/fuzz/fuzzing.py``), run long.

Run: ``python tests/bench/bench_fuzz.py [--scale N] [--targets a,b]``. Every target tries N
times its test-suite number of inputs (default 17: 5,185 in all), seeded as in the
test suite, so a run of one scale always tries the same inputs. Prints a table per target
(verdicts, time, the kinds of correct outcome), every input that was not, and ends with
``fuzz: inputs=<n> tracebacks=<n> hangs=<n> silent_wrong=<n> data_loss=<n>`` (targets:
inputs >= 5000, all others 0).

The toolkit is imported as installed; the harness is a file of the test suite, loaded by
its path; Hypothesis comes with the test extra.
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
import tempfile
import time
from pathlib import Path
from types import ModuleType

HARNESS = Path(__file__).resolve().parents[1] / "fuzz" / "fuzzing.py"


def load_harness() -> ModuleType:
    spec = importlib.util.spec_from_file_location("visiodometry_fuzzing", HARNESS)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # (its dataclasses look their module up there)
    spec.loader.exec_module(module)
    return module


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scale", type=float, default=17.0, help="inputs per target, times")
    parser.add_argument("--targets", help="comma-separated target names (default: all)")
    args = parser.parse_args()
    fz = load_harness()
    names = args.targets.split(",") if args.targets else list(fz.TARGET_NAMES)
    unknown = sorted(set(names) - set(fz.TARGET_NAMES))
    if unknown:
        parser.error(f"unknown targets {unknown}; expected some of {list(fz.TARGET_NAMES)}")
    tally = fz.Tally()
    with tempfile.TemporaryDirectory(prefix="bench-fuzz-") as tmp:
        started = time.perf_counter()
        seeds = fz.make_seeds(Path(tmp) / "seeds")
        print(f"seed inputs made in {time.perf_counter() - started:.1f} s", flush=True)
        scratch = Path(tmp) / "scratch"
        scratch.mkdir()
        head = f"{'target':<16} {'inputs':>6} " + " ".join(f"{k:>12}" for k in fz.VERDICTS)
        print(head + f" {'s':>7} {'ms/input':>8}", flush=True)
        for name in names:
            t = fz.target(name)
            fz.run_target(t, seeds, scratch, tally, max(1, round(t.examples * args.scale)))
            counts, secs = tally.counts.get(name, {}), tally.seconds[name]
            n = sum(counts.values())
            cells = " ".join(f"{counts.get(k, 0):>12}" for k in fz.VERDICTS)
            print(
                f"{name:<16} {n:>6} {cells} {secs:>7.1f} {secs / max(n, 1) * 1e3:>8.1f}", flush=True
            )
    print("\ncorrect outcomes, by kind:")
    for name in names:
        for note, k in sorted(tally.notes.get(name, {}).items(), key=lambda x: -x[1]):
            print(f"  {name:<16} {k:>5}  {note}")
    problems = tally.problems()
    if problems:
        print(f"\n{len(problems)} input(s) not handled cleanly:")
        for v in problems:
            print(f"  {v}")
    print(tally.line())
    return 0


if __name__ == "__main__":
    import _report  # tests/bench/_report.py: the figures go to docs/pages/benchmarks.md

    sys.exit(_report.run(main, "fuzz"))
