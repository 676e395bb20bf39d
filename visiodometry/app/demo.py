"""``visiodometry demo``: the paper's experiment, reproduced and beaten, on built-in data.

The whole workflow on simulated recordings with exact ground truth, which nothing but the
report's comparisons uses:

1. simulate the paper's robot and its two runs (``paper-run1``, ``paper-run2``: squares of
   four 1 m legs, counter-clockwise and clockwise), a run with wheel slip (``slip``), a
   calibration drive (``calibration``) and tape-measure images (``tape``);
2. calibrate the cameras from the tape images (marks found automatically, paper §3.1) and
   the wheels and the cameras' mounting from the calibration drive (joint calibration);
3. run visiodometry alone, wheel odometry alone and the fused smoother on each run;
4. write a report folder: ``report.html`` (the paper's table beside ours, the paper's fig. 7
   ground plots, heading error over time, the slip timeline, the calibration against the
   truth), ``summary.json`` with every figure in it, the calibrated ``rig.yaml``, and one
   output folder per run (trajectories, metrics; the slip run's slip report).

The recordings are deleted at the end unless ``--keep-recordings``.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
import time
import warnings
from pathlib import Path
from typing import Any

from visiodometry.app.demo_results import PAPER_HEADING_PCT, DemoResults, summary, targets

RUNS = ("paper-run1", "paper-run2", "slip")
#: ``--quick``: seconds of each run that are kept: the first two legs and turns of each
#: paper square, the slip run's first four events (a spin of either wheel, a slide and
#: the lateral skid). The tape images and the calibration drive stay whole.
QUICK_S = {"paper-run1": 30.0, "paper-run2": 50.0, "slip": 40.0}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "-o",
        "--output",
        default="visiodometry-demo",
        help="report folder; an earlier demo report there is replaced, anything else refused",
    )
    parser.add_argument(
        "--overwrite",
        action="store_true",
        help="replace what is at --output even when it is not an earlier demo report (never "
        "the working directory or a folder holding it)",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of every simulated run")
    parser.add_argument(
        "--quick",
        action="store_true",
        help="half the paper's squares and the first half of the slip run (about half the "
        "time; not the paper's full runs, so not comparable with its table)",
    )
    parser.add_argument(
        "--keep-recordings",
        action="store_true",
        help="keep the simulated recordings (about 1.2 GB) in OUTPUT/recordings",
    )
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress output")


class _Stages:
    """Numbered progress lines with their timing."""

    def __init__(self, total: int, quiet: bool) -> None:
        self.total, self.quiet, self.n = total, quiet, 0
        self.t0 = time.perf_counter()
        self.timings: dict[str, float] = {}

    def run(self, name: str, fn: Any, *args: Any, **kwargs: Any) -> Any:
        self.n += 1
        if not self.quiet:
            print(f"[{self.n}/{self.total}] {name} ...", end="", flush=True, file=sys.stderr)
        t = time.perf_counter()
        out = fn(*args, **kwargs)
        dt = time.perf_counter() - t
        self.timings[name] = dt
        if not self.quiet:
            print(f" {dt:.1f} s", file=sys.stderr)
        return out


def run(args: argparse.Namespace) -> int:
    from visiodometry.app.commands.common import run_inputs
    from visiodometry.app.output_kinds import DEMO
    from visiodometry.core.atomic import claim_output

    out = Path(args.output)
    stages = _Stages(12, args.quiet)
    res = DemoResults(seed=args.seed, quick=bool(getattr(args, "quick", False)))
    with claim_output(out, DEMO, overwrite=args.overwrite, inputs=run_inputs(args)) as claim:
        tmp = claim.staging
        tmp.mkdir()
        rec_dir = tmp / "recordings"
        rec_dir.mkdir()
        _calibrate(res, rec_dir, stages)
        for name in RUNS:
            path = stages.run(
                f"simulating {name}", _simulate, rec_dir / name, name, args.seed, res.quick
            )
            stages.run(f"processing {name}", _process, res, path, name, tmp)
            if not args.keep_recordings:
                shutil.rmtree(path)
        stages.run("shift estimation: ours, cv2 and the paper's method", _shifts, res)
        res.timings_s = dict(stages.timings)
        res.timings_s["total"] = time.perf_counter() - stages.t0
        stages.run("writing the report", _report, res, tmp)
        if not args.keep_recordings:
            shutil.rmtree(rec_dir, ignore_errors=True)
    _print_table(res)
    print(f"report: {(out / 'report.html').resolve()}")
    return 0


def _simulate(path: Path, name: str, seed: int, quick: bool = False) -> Path:
    from dataclasses import replace

    from visiodometry.datasets.simulator.ground import GROUND_KINDS
    from visiodometry.datasets.simulator.pairs import have_photo_textures
    from visiodometry.datasets.simulator.presets import preset
    from visiodometry.datasets.simulator.run import simulate

    cfg = preset(name, seed=seed)
    if quick and name in QUICK_S:
        keep_s = QUICK_S[name]
        cfg = replace(
            cfg,
            n_frames=round(keep_s * cfg.fps),
            slip=tuple(ev for ev in cfg.slip if ev.end_s < keep_s),
        )
    if GROUND_KINDS[cfg.ground].needs_skimage and not have_photo_textures():
        print(
            f"\nnote: scikit-image is not installed (pip install 'visiodometry[sim]'): the "
            f"{name} run is on procedural concrete instead of the {cfg.ground} photograph",
            file=sys.stderr,
        )
        cfg = replace(cfg, ground="concrete")
    simulate(path, cfg, format="mcap", quiet=True)
    return path


def _calibrate(res: DemoResults, rec_dir: Path, stages: _Stages) -> None:
    from visiodometry.app.calibrate import calibrate_joint_recording, calibrate_tape_source
    from visiodometry.core.errors import CalibrationWarning
    from visiodometry.datasets import open_recording

    tape = stages.run(
        "simulating tape-measure images", _simulate, rec_dir / "tape", "tape", res.seed
    )
    with open_recording(tape) as rec:
        res.nominal, res.truth = rec.rig, rec.truth_rig
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", CalibrationWarning)
        res.tape = stages.run(
            "calibrating the cameras from the tape images",
            calibrate_tape_source,
            tape,
            res.nominal,
        )
    drive = stages.run(
        "simulating a calibration drive",
        _simulate,
        rec_dir / "calibration",
        "calibration",
        res.seed,
    )

    def joint() -> Any:
        with open_recording(drive, rig=res.tape.rig) as rec:
            return calibrate_joint_recording(rec, res.tape.rig)

    res.joint = stages.run("calibrating wheels and mounting from the drive", joint)
    res.rig = res.joint.rig


def _process(res: DemoResults, path: Path, name: str, tmp: Path) -> None:
    from visiodometry.app.pipeline import METHODS, PipelineOptions, run_pipeline
    from visiodometry.datasets import open_recording

    with open_recording(path, rig=res.rig) as rec:
        result = run_pipeline(rec, res.rig, options=PipelineOptions(progress=False))
        res.labels[name] = rec.labels
        t0 = int(rec.frame_plan().set_stamps[0])
    res.runs[name] = result
    from visiodometry.app.outputs import write_run_files

    report = None
    if name == "slip" and result.fusion is not None:
        from visiodometry.app.slip_report import SlipReport
        from visiodometry.fusion.metrics import slip_scores

        labels = res.labels[name]
        duration = (result.stamps_ns[-1] - result.stamps_ns[0]) * 1e-9
        slipping = sum((lab.end_ns - lab.start_ns) * 1e-9 for lab in labels)
        res.slip_scores = slip_scores(
            result.fusion.intervals, labels, slip_free_s=max(duration - slipping, 0.0)
        )
        report = SlipReport(result.fusion, title="Slip report: the demo's slip run")
    (tmp / name).mkdir()
    write_run_files(
        tmp / name,
        result,
        methods=METHODS,
        command="demo",
        recording=f"simulated {name} (seed {res.seed})",
        config_yaml=f"# visiodometry demo: {name}, seed {res.seed}, start {t0} ns\n",
        slip_report=report,
    )


def _shifts(res: DemoResults) -> None:
    from visiodometry.app import shift_bench
    from visiodometry.datasets.simulator import pairs as synthetic

    if synthetic.have_photo_textures():
        textured: tuple[str, ...] = ("grass", "gravel", "brick")
        carpet = "carpet"
    else:
        textured, carpet = ("procedural",), "procedural-carpet"
    textures = (*textured, carpet)
    pairs = shift_bench.evaluate(textures, 4, seed=7, quiet=True, with_skimage=False)
    conds = tuple(shift_bench.CONDITIONS)
    for m in ("ours", "ours-fixed", "cv2", "paper"):
        res.shifts[m] = {
            "textured_rms_px": shift_bench.rms(pairs.select(m, textured, conds)),
            "carpet_rms_px": shift_bench.rms(pairs.select(m, (carpet,), conds)),
            "outliers_pct": shift_bench.outlier_pct(pairs.select(m, textures, conds)),
        }


def _report(res: DemoResults, tmp: Path) -> None:
    from visiodometry.app.demo_report import report_html
    from visiodometry.app.outputs import json_text
    from visiodometry.core.rig import save_rig

    save_rig(res.rig, tmp / "rig.yaml")
    (tmp / "summary.json").write_text(json_text(summary(res)), encoding="utf-8")
    (tmp / "report.html").write_text(report_html(res), encoding="utf-8")


def _print_table(res: DemoResults) -> None:
    print()
    print("percentage heading error (error / total angle turned), paper vs ours:")
    print(f"  {'run':<11} {'method':<15} {'paper':>7} {'ours':>8} {'end pose':>10}")
    for name in ("paper-run1", "paper-run2"):
        m = res.runs[name].metrics()
        for key, label in (
            ("vis", "visiodometry"),
            ("wheels", "wheel odometry"),
            ("fused", "fused"),
        ):
            paper = PAPER_HEADING_PCT[name].get(key)
            p = f"{paper:.1f} %" if paper is not None else "-"
            print(
                f"  {name:<11} {label:<15} {p:>7} {m[key].heading_error_pct:>6.3f} % "
                f"{m[key].end_translation_m * 1e3:>7.1f} mm"
            )
    if res.slip_scores is not None:
        s = res.slip_scores
        print(
            f"slip run: {s.matched} of {s.n_events} slip events found, {s.false_alarms} false, "
            f"right wheel and kind for {s.attribution * 100:.0f} %"
        )
    t = targets(res)
    ok = all(v for r in t.values() for k, v in r.items() if isinstance(v, bool))
    print(f"targets {'met' if ok else 'NOT met'}: {json.dumps(t, default=float)}")
    print(f"total {res.timings_s.get('total', math.nan):.0f} s")
