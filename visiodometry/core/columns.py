"""Per-step columns collected in blocks and concatenated once at the end."""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt


class Columns:
    """Growable per-step rows of several named columns (numpy blocks, joined on demand)."""

    def __init__(self) -> None:
        self.parts: dict[str, list[npt.NDArray[Any]]] = {}

    def add(self, **cols: npt.NDArray[Any]) -> None:
        """Append one block of rows to each named column."""
        for key, value in cols.items():
            self.parts.setdefault(key, []).append(value)

    def get(self, key: str, tail: tuple[int, ...], dtype: Any = float) -> npt.NDArray[Any]:
        """Column ``key`` as one array of shape ``(rows, *tail)`` (empty if never added)."""
        parts = self.parts.get(key)
        if not parts:
            return np.zeros((0, *tail), dtype=dtype)
        return np.concatenate(parts).astype(dtype, copy=False)
