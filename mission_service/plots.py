"""Matplotlib figures (PNG, headless): plan top views, the visibility graph (Fig. 5.1) and the
drawing helpers of the thesis's flight figures.

An adapter: it writes files. Matplotlib is the ``plot`` extra; it is imported lazily.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mission_service.core.terrain import Terrain
from mission_service.core.visibility import VisibilityGraph
from mission_service.types import Block, FloatArray, NoFlyZone, PlannedPath

_COLOURS = ("tab:red", "tab:purple", "tab:blue", "tab:green", "tab:orange", "tab:brown")


def pyplot() -> Any:
    """``matplotlib.pyplot`` on the headless Agg backend (imported on first use)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _footprint(ax: Any, b: Block, **style: Any) -> None:
    ax.add_patch(
        pyplot().Rectangle((b.xmin_m, b.ymin_m), b.xmax_m - b.xmin_m, b.ymax_m - b.ymin_m, **style)
    )


def draw_top_background(
    ax: Any,
    terrain: Terrain | None,
    zones: Sequence[NoFlyZone],
    blocks: Sequence[Block],
    margins: Sequence[Block] = (),
) -> None:
    """Terrain contours (none for flat ground), no-fly disks, building footprints and (dashed)
    the footprints grown by a planner's standoff on a top-view axis."""
    if terrain is not None and terrain.max_height_m > terrain.min_height_m:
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
        _footprint(ax, b, color="tab:green", alpha=0.6)
    for b in margins:
        _footprint(ax, b, fill=False, ls="--", lw=0.6, color="tab:green")
    ax.set_aspect("equal")
    ax.set_xlabel("x east [m]")
    ax.set_ylabel("y north [m]")


def draw_blocks_3d(ax: Any, blocks: Sequence[Block], ground_z_m: float = 0.0) -> None:
    """The buildings as green cuboids from the ground to their tops on a 3-D axis."""
    if not blocks:
        return
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    faces = []
    for b in blocks:
        x0, x1, y0, y1 = b.xmin_m, b.xmax_m, b.ymin_m, b.ymax_m
        z0, z1 = ground_z_m, max(b.zmax_m, ground_z_m)
        bottom = [(x0, y0, z0), (x1, y0, z0), (x1, y1, z0), (x0, y1, z0)]
        top = [(x, y, z1) for x, y, _ in bottom]
        faces.append(top)
        faces.extend([bottom[k], bottom[(k + 1) % 4], top[(k + 1) % 4], top[k]] for k in range(4))
    ax.add_collection3d(
        Poly3DCollection(faces, facecolor="tab:green", edgecolor="darkgreen", lw=0.3, alpha=0.25)
    )


def equal_aspect_3d(ax: Any, points_m: FloatArray) -> None:
    """Equal scales on the three axes around ``points_m`` ``(N, 3)``."""
    lo, hi = points_m.min(axis=0), points_m.max(axis=0)
    ax.set_box_aspect(tuple(np.maximum(hi - lo, 1e-3)))


def block_corners(blocks: Sequence[Block], ground_z_m: float) -> FloatArray:
    """``(8 B, 3)`` the corners of the cuboids drawn by :func:`draw_blocks_3d`."""
    rows = [
        (x, y, z)
        for b in blocks
        for x in (b.xmin_m, b.xmax_m)
        for y in (b.ymin_m, b.ymax_m)
        for z in (ground_z_m, b.zmax_m)
    ]
    return np.array(rows, dtype=np.float64).reshape(-1, 3)


def plot_visibility_graph(
    out: Path,
    graph: VisibilityGraph,
    paths: Sequence[PlannedPath],
    blocks: Sequence[Block],
    zones: Sequence[NoFlyZone] = (),
    margins: Sequence[Block] = (),
    lift_m: float = 0.0,
) -> Path:
    """Fig. 5.1: the candidate nodes (magenta *), the visible node pairs (grey), the selected
    path(s) (red dotted), the buildings (green) and start (*) / goal (o), in 3-D and from above.

    ``lift_m`` raises the nodes and edges as the planner raised the waypoints; ``margins`` are
    the grown footprints the graph was built on (dashed, top view)."""
    plt = pyplot()
    from matplotlib.collections import LineCollection
    from mpl_toolkits.mplot3d.art3d import Line3DCollection

    nodes = graph.nodes_m + np.array([0.0, 0.0, lift_m])
    segments = np.stack([nodes[graph.i], nodes[graph.j]], axis=1)
    fig = plt.figure(figsize=(15, 6.5))
    ax3 = fig.add_subplot(1, 2, 1, projection="3d")
    ax2 = fig.add_subplot(1, 2, 2)
    fig.subplots_adjust(wspace=0.25)
    draw_blocks_3d(ax3, blocks)
    draw_top_background(ax2, None, zones, blocks, margins)
    ax3.add_collection3d(Line3DCollection(segments, colors="0.55", lw=0.3, alpha=0.5))
    ax2.add_collection(LineCollection(list(segments[:, :, :2]), colors="0.55", lw=0.3, alpha=0.5))
    candidates = nodes[2:]
    for ax, cols in ((ax3, candidates.T), (ax2, candidates[:, :2].T)):
        ax.plot(*cols, "m*", ms=6, ls="none", label=f"candidate nodes ({len(candidates)})")
    for k, p in enumerate(paths):
        w = p.waypoints_m
        style = {"color": "tab:red" if k == 0 else _COLOURS[k % len(_COLOURS)], "lw": 2}
        label = f"alpha = {p.alpha:g} (cost {p.cost:.1f})"
        ax3.plot(*w.T, ":", label=label, **style)
        ax2.plot(*w[:, :2].T, ":", label=label, **style)
    for ax, three_d in ((ax3, True), (ax2, False)):
        for point, marker, name in ((nodes[0], "r*", "start"), (nodes[1], "ro", "goal")):
            coords = point if three_d else point[:2]
            ax.plot(*([c] for c in coords), marker, ms=12, mfc="none" if name == "goal" else None)
    ax3.set_xlabel("x east [m]")
    ax3.set_ylabel("y north [m]")
    ax3.set_zlabel("z up [m]")
    equal_aspect_3d(ax3, np.vstack([nodes, block_corners(blocks, 0.0)]))
    ax3.legend(loc="upper left", fontsize=7)
    ax2.legend(loc="best", fontsize=7)
    fig.suptitle(
        f"Fig. 5.1: candidate nodes and {len(graph.i)} visible edges; selected path dotted red"
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return out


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
    ax.set_title("Fig. 6.2: smallest weighted path per alpha")
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return out
