"""Matplotlib figures (PNG, headless): plan top views and the thesis's flight figures.

An adapter: it writes files. Matplotlib is the ``plot`` extra; it is imported lazily.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mission_service.core.terrain import Terrain
from mission_service.types import Block, NoFlyZone, PlannedPath

_COLOURS = ("tab:red", "tab:purple", "tab:blue", "tab:green", "tab:orange", "tab:brown")


def pyplot() -> Any:
    """``matplotlib.pyplot`` on the headless Agg backend (imported on first use)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def draw_top_background(
    ax: Any, terrain: Terrain | None, zones: Sequence[NoFlyZone], blocks: Sequence[Block]
) -> None:
    """Terrain contours, no-fly disks and building footprints on a top-view axis."""
    if terrain is not None:
        xmin, xmax, ymin, ymax = terrain.extent_m
        xs = np.linspace(xmin, xmax, terrain.nx)
        ys = np.linspace(ymin, ymax, terrain.ny)
        cs = ax.contourf(xs, ys, terrain.heights_m, levels=20, cmap="terrain")
        ax.contour(xs, ys, terrain.heights_m, levels=10, colors="k", linewidths=0.3)
        ax.figure.colorbar(cs, ax=ax, label="terrain height [m]")
    for z in zones:
        ax.add_patch(
            pyplot().Circle((z.x_m, z.y_m), z.radius_m, color="m", alpha=0.25, label="no-fly")
        )
        ax.plot(z.x_m, z.y_m, "m*", ms=10)
    for b in blocks:
        ax.add_patch(
            pyplot().Rectangle(
                (b.xmin_m, b.ymin_m),
                b.xmax_m - b.xmin_m,
                b.ymax_m - b.ymin_m,
                color="tab:green",
                alpha=0.6,
            )
        )
    ax.set_aspect("equal")
    ax.set_xlabel("x east [m]")
    ax.set_ylabel("y north [m]")


def plot_plans_top(
    out: Path,
    terrain: Terrain | None,
    paths: Sequence[PlannedPath],
    zones: Sequence[NoFlyZone] = (),
    blocks: Sequence[Block] = (),
) -> Path:
    """Fig. 6.2: one smallest-weighted path per alpha over the terrain contours."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 6))
    draw_top_background(ax, terrain, zones, blocks)
    for k, p in enumerate(paths):
        w = p.waypoints_m
        ax.plot(
            w[:, 0],
            w[:, 1],
            "-",
            color=_COLOURS[k % len(_COLOURS)],
            lw=2,
            label=f"alpha = {p.alpha:g} (cost {p.cost:.1f})",
        )
    if paths:
        w = paths[0].waypoints_m
        ax.plot(w[0, 0], w[0, 1], "r*", ms=14, label="start")
        ax.plot(w[-1, 0], w[-1, 1], "ro", ms=10, mfc="none", label="goal")
    ax.legend(loc="best", fontsize=8)
    ax.set_title("smallest weighted path")
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return out
