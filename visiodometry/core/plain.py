"""Plain Python data (dicts, lists, numbers, strings) from numpy values, for YAML and JSON."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np


def plain(value: Any, *, finite: bool = False, other: Callable[[Any], Any] | None = None) -> Any:
    """``value`` with numpy scalars and arrays turned into Python numbers and lists,
    recursively through mappings (keys become strings), lists and tuples.

    With ``finite``, NaN and infinity become ``None`` (JSON has no such numbers). ``other``
    converts any other value that is not a string, number, bool or None (for example
    ``str`` for paths); by default such values are kept as they are.
    """
    if isinstance(value, Mapping):
        return {str(k): plain(v, finite=finite, other=other) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v, finite=finite, other=other) for v in value]
    if isinstance(value, np.ndarray):
        return plain(value.tolist(), finite=finite, other=other)
    if isinstance(value, np.generic):
        return plain(value.item(), finite=finite, other=other)
    if finite and isinstance(value, float) and not math.isfinite(value):
        return None
    if other is not None and not (value is None or isinstance(value, (str, int, float))):
        return other(value)
    return value
