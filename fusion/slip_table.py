"""The slip detector's per-step table (``slip_steps.csv``): its columns and how it is made.

One row per step: stamps (ns), the joint test (``d2``, ``p_value``), slip and skid (m),
encoder and ground distances (m), slip ratios, the windowed statistics ``z2_*`` and the
interval flags. :data:`STEP_TABLE` names the columns with their types.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

from visiodometry.core import kinematics
from visiodometry.core.columns import Columns
from visiodometry.core.spool import SpoolColumns, row_blocks
from visiodometry.fusion._slip_rows import RowStore
from visiodometry.fusion.slip_intervals import SlipInterval

#: The columns of :meth:`SlipDetector.step_table`, with their types.
STEP_TABLE: dict[str, Any] = {
    "stamp_ns_start": np.int64,
    "stamp_ns_end": np.int64,
    **{
        name: np.float64
        for name in (
            "d2",
            "p_value",
            "slip_left_m",
            "slip_right_m",
            "skid_m",
            "encoder_left_m",
            "encoder_right_m",
            "ground_left_m",
            "ground_right_m",
            "path_m",
            "ratio_left",
            "ratio_right",
            "z2_left",
            "z2_right",
            "z2_lateral",
        )
    },
    **{name: np.int8 for name in ("disagree", "slip_left", "slip_right", "skid", "usable")},
}


def step_table(
    st: RowStore, ivs: list[SlipInterval], alpha_step: float, out: Columns | SpoolColumns
) -> dict[str, npt.NDArray[Any]]:
    """Per-step columns for ``slip_steps.csv`` from the detector's rows ``st``, with the
    flags of ``ivs`` and ``disagree`` where the step's p-value is below ``alpha_step``.

    Made a block of steps at a time into ``out``; for spooled columns the arrays returned
    are mapped from the spool.
    """
    for a, b in row_blocks(st.n):
        flags = {
            name: np.zeros(b - a, dtype=np.int8) for name in ("slip_left", "slip_right", "skid")
        }
        for iv in ivs:
            lo, hi = max(iv.first_step, a), min(iv.last_step + 1, b)
            if lo >= hi:
                continue
            if iv.kind == "lateral":
                flags["skid"][lo - a : hi - a] = 1
            else:
                for wname in iv.wheels:
                    flags[f"slip_{wname}"][lo - a : hi - a] = 1
        enc, gnd = st.rows("enc", a, b), st.rows("ground", a, b)
        usable = st.rows("usable", a, b)
        ratio = kinematics.slip_ratio(np.nan_to_num(enc), np.nan_to_num(gnd))
        ratio = np.where(usable[:, None], ratio, np.nan)
        z2, slip, p = st.rows("z2", a, b), st.rows("slip", a, b), st.rows("p", a, b)
        cols = dict(
            stamp_ns_start=st.rows("start", a, b),
            stamp_ns_end=st.rows("end", a, b),
            d2=st.rows("d2", a, b),
            p_value=p,
            slip_left_m=slip[:, 0],
            slip_right_m=slip[:, 1],
            skid_m=st.rows("skid", a, b),
            encoder_left_m=enc[:, 0],
            encoder_right_m=enc[:, 1],
            ground_left_m=gnd[:, 0],
            ground_right_m=gnd[:, 1],
            path_m=st.rows("path", a, b),
            ratio_left=ratio[:, 0],
            ratio_right=ratio[:, 1],
            z2_left=z2[:, 0],
            z2_right=z2[:, 1],
            z2_lateral=z2[:, 2],
            disagree=(np.nan_to_num(p, nan=1.0) < alpha_step).astype(np.int8),
            **flags,
            usable=usable,
        )
        out.add(**{k: np.asarray(v, dtype=STEP_TABLE[k]) for k, v in cols.items()})
    table = {name: out.get(name, (), dtype) for name, dtype in STEP_TABLE.items()}
    if isinstance(out, SpoolColumns):
        out.close()
    return table
