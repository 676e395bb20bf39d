"""Plain Python data (dicts, lists, numbers, strings) from numpy values, for YAML and JSON."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np


def plain(value: Any, *, finite: bool = False) -> Any:
    """``value`` with numpy scalars and arrays turned into Python numbers and lists,
    recursively through mappings (keys become strings), lists and tuples.

    With ``finite``, NaN and infinity become ``None`` (JSON has no such numbers).
    """
    if isinstance(value, Mapping):
        return {str(k): plain(v, finite=finite) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v, finite=finite) for v in value]
    if isinstance(value, np.ndarray):
        return plain(value.tolist(), finite=finite)
    if isinstance(value, np.generic):
        return plain(value.item(), finite=finite)
    if finite and isinstance(value, float) and not math.isfinite(value):
        return None
    return value
