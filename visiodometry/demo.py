"""``visiodometry demo``: shift estimation on a small built-in set of pairs (for now).

Renders pairs from the texture photographs scikit-image ships (or procedural textures
where it is missing) with known sub-pixel shifts, rotation, blur, noise and a lighting
change, and prints our tracker's accuracy beside ``cv2.phaseCorrelate`` and the paper's
integer-peak method. Writes the per-pair errors (CSV) and a summary (JSON) to ``-o DIR``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("-o", "--output", default="visiodometry-demo", help="report folder")
    parser.add_argument("--pairs", type=int, default=6, help="pairs per texture and condition")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from calibration.atomic import write_text_atomic
    from calibration.errors import InputError
    from visiodometry import shift_bench, synthetic

    if args.pairs < 1:
        raise InputError(f"--pairs: expected a positive number, got {args.pairs}")
    if synthetic.have_photo_textures():
        textured: tuple[str, ...] = ("grass", "gravel", "brick")
        carpet = "carpet"
    else:
        print(
            "note: scikit-image is not installed (pip install 'visiodometry[sim]'), so the "
            "demo uses procedural textures instead of the photographs"
        )
        textured, carpet = ("procedural",), "procedural-carpet"
    textures = (*textured, carpet)
    res = shift_bench.evaluate(textures, args.pairs, seed=7, quiet=args.quiet)
    print(shift_bench.table(res, textures))
    conds = tuple(shift_bench.CONDITIONS)
    summary: dict[str, dict[str, float]] = {}
    print()
    print(f"{'method':<12} {'textured rms px':>16} {'carpet rms px':>14} {'outliers %':>11}")
    for m in ("ours", "cv2", "paper"):
        row = {
            "textured_rms_px": shift_bench.rms(res.select(m, textured, conds)),
            "carpet_rms_px": shift_bench.rms(res.select(m, (carpet,), conds)),
            "outliers_pct": shift_bench.outlier_pct(res.select(m, textures, conds)),
        }
        summary[m] = row
        print(
            f"{m:<12} {row['textured_rms_px']:>16.3f} {row['carpet_rms_px']:>14.3f} "
            f"{row['outliers_pct']:>11.1f}"
        )
    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    lines = ["texture,condition," + ",".join(f"err_{m}_px" for m in shift_bench.METHODS)]
    for i, (t, c) in enumerate(zip(res.texture, res.condition)):
        lines.append(f"{t},{c}," + ",".join(f"{res.errors[m][i]:.6f}" for m in shift_bench.METHODS))
    write_text_atomic(out / "shift_errors.csv", "\n".join(lines) + "\n")
    write_text_atomic(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    print(f"\nwrote {out / 'shift_errors.csv'} and {out / 'summary.json'}")
    return 0
