"""Checks on rendered matplotlib figures shared by the report tests."""

from __future__ import annotations

from typing import Any

import numpy as np


def data_under_legends(fig: Any) -> list[str]:
    """Plotted data points (lines and line collections) that a legend of ``fig`` covers.

    The figure is drawn; every vertex of every line and line collection is carried to
    display coordinates and tested against each legend's box, counting only vertices inside
    their own axes (the ones a reader sees). Returns one description per covered artist.
    """
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    legends = [*fig.legends, *(ax.get_legend() for ax in fig.axes if ax.get_legend())]
    hits = []
    for legend in legends:
        box = legend.get_window_extent(renderer)
        for ax in fig.axes:
            frame = ax.get_window_extent(renderer)
            artists: list[tuple[Any, Any]] = [(ln, ln.get_xydata()) for ln in ax.get_lines()]
            for coll in ax.collections:
                segments = getattr(coll, "get_segments", lambda: [])()
                if segments:
                    artists.append((coll, np.concatenate(segments)))
            for artist, xy in artists:
                xy = np.asarray(xy, dtype=float).reshape(-1, 2)
                if xy.size == 0:
                    continue
                with np.errstate(invalid="ignore"):
                    d = artist.get_transform().transform(xy)
                    seen = (
                        (d[:, 0] >= frame.x0)
                        & (d[:, 0] <= frame.x1)
                        & (d[:, 1] >= frame.y0)
                        & (d[:, 1] <= frame.y1)
                    )
                    under = (
                        (d[:, 0] >= box.x0)
                        & (d[:, 0] <= box.x1)
                        & (d[:, 1] >= box.y0)
                        & (d[:, 1] <= box.y1)
                    )
                if np.any(seen & under):
                    hits.append(f"{ax.get_title() or ax.get_ylabel()}: {artist.get_label()}")
    return hits
