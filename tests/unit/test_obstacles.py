"""Obstacles: the segment test against an LP oracle (eq. 5.4-5.8), buildings, footprints, files."""

from __future__ import annotations

import json
from pathlib import Path

import networkx as nx
import numpy as np
import pytest
from scipy.optimize import linprog

from mission_service.adapters.world_files import load_world
from mission_service.core.obstacles import (
    buildings,
    footprint_mask,
    point_in_block_interior,
    points_in_union_interior,
    segment_enters_block,
    segments_enter_blocks,
    segments_enter_union,
)
from mission_service.errors import InputError
from mission_service.types import Block, FloatArray

ORACLE_TOL = 1e-7
REPO = Path(__file__).resolve().parents[2]


def lp_margin(
    p0: FloatArray,
    p1: FloatArray,
    lo: FloatArray,
    hi: FloatArray,
    eq_axis: int | None = None,
) -> float:
    """``max s`` s.t. ``lo + s <= p0 + l (p1 - p0) <= hi - s`` on the finite bounds, ``0<=l<=1``.

    The thesis's (5.4)-(5.8) as a margin LP: the face inequalities ``A_k r + b_k <= -s``. With
    ``eq_axis`` the point is held on the plane ``r_a = lo_a`` (a shared face) instead.
    Returns -inf when infeasible.
    """
    d = p1 - p0
    a_ub: list[list[float]] = []
    b_ub: list[float] = []
    for a in range(3):
        if a == eq_axis:
            continue
        if np.isfinite(lo[a]):
            a_ub.append([-d[a], 1.0])
            b_ub.append(p0[a] - lo[a])
        if np.isfinite(hi[a]):
            a_ub.append([d[a], 1.0])
            b_ub.append(hi[a] - p0[a])
    eq: dict[str, object] = {}
    if eq_axis is not None:
        eq = {"A_eq": [[d[eq_axis], 0.0]], "b_eq": [lo[eq_axis] - p0[eq_axis]]}
    res = linprog(
        [0.0, -1.0], A_ub=a_ub, b_ub=b_ub, bounds=[(0.0, 1.0), (None, None)], method="highs", **eq
    )
    return float(-res.fun) if res.status == 0 else -np.inf


def box_bounds(b: Block) -> tuple[FloatArray, FloatArray]:
    """The block extended below the ground: ``z`` from -inf."""
    return np.array([b.xmin_m, b.ymin_m, -np.inf]), np.array([b.xmax_m, b.ymax_m, b.zmax_m])


def oracle_enters_block(p0: FloatArray, p1: FloatArray, b: Block) -> bool:
    lo, hi = box_bounds(b)
    return lp_margin(p0, p1, lo, hi) > ORACLE_TOL


def oracle_enters_union(p0: FloatArray, p1: FloatArray, blocks: list[Block]) -> bool:
    """Interior of a union of face-sharing blocks (no three meet): the open boxes and the
    relative interiors of the shared faces (an LP on the face plane)."""
    if any(oracle_enters_block(p0, p1, b) for b in blocks):
        return True
    for ia, a in enumerate(blocks):
        for b in blocks[ia + 1 :]:
            lo_a, hi_a = box_bounds(a)
            lo_b, hi_b = box_bounds(b)
            lo, hi = np.maximum(lo_a, lo_b), np.minimum(hi_a, hi_b)
            flat = np.flatnonzero(lo == hi)
            shared_face = flat.size == 1 and bool(np.all(lo <= hi))
            if shared_face and lp_margin(p0, p1, lo, hi, eq_axis=int(flat[0])) > ORACLE_TOL:
                return True
    return False


def _dyadic(
    rng: np.random.Generator, lo: float, hi: float, size: int | tuple[int, ...]
) -> FloatArray:
    """Random multiples of 1/8 in [lo, hi]: exact in binary floating point."""
    return np.asarray(rng.integers(int(lo * 8), int(hi * 8) + 1, size=size) / 8.0)


def _random_block(rng: np.random.Generator) -> Block:
    x0, y0 = _dyadic(rng, -5, 5, 2)
    w, d = _dyadic(rng, 0.5, 6, 2)
    return Block(x0, x0 + w, y0, y0 + d, 0.0, float(_dyadic(rng, 0.5, 8, 1)[0]))


def _point_on_face(rng: np.random.Generator, b: Block, face: int) -> FloatArray:
    """A dyadic point on face ``face`` (0..3 the sides xmin, xmax, ymin, ymax; 4 the top)."""
    x = _dyadic(rng, b.xmin_m, b.xmax_m, 1)[0]
    y = _dyadic(rng, b.ymin_m, b.ymax_m, 1)[0]
    z = _dyadic(rng, -3, b.zmax_m, 1)[0]
    if face < 4:
        if face < 2:
            x = (b.xmin_m, b.xmax_m)[face]
        else:
            y = (b.ymin_m, b.ymax_m)[face - 2]
    else:
        z = b.zmax_m
    return np.array([x, y, z])


def _segment_cases(
    rng: np.random.Generator, b: Block, n: int
) -> list[tuple[FloatArray, FloatArray]]:
    """``n`` segments near ``b`` of every kind: general, touching a face, lying in a face plane,
    grazing an edge or corner, at ground level, below ground, and single points."""
    out: list[tuple[FloatArray, FloatArray]] = []
    cx, cy = 0.5 * (b.xmin_m + b.xmax_m), 0.5 * (b.ymin_m + b.ymax_m)
    for k in range(n):
        kind = k % 7
        if kind == 0:  # general position, floats
            p0 = rng.uniform([cx - 8, cy - 8, -2], [cx + 8, cy + 8, 10])
            p1 = rng.uniform([cx - 8, cy - 8, -2], [cx + 8, cy + 8, 10])
        elif kind == 1:  # from a face point, in a random dyadic direction (in or out)
            p1 = _point_on_face(rng, b, int(rng.integers(5)))
            p0 = p1 + _dyadic(rng, -4, 4, 3)
        elif kind == 2:  # both ends in one face plane, possibly far beyond the face
            face = int(rng.integers(5))
            q0, q1 = _point_on_face(rng, b, face), _point_on_face(rng, b, face)
            axis = (0, 0, 1, 1, 2)[face]
            spread = _dyadic(rng, -3, 3, (2, 3))
            spread[:, axis] = 0.0
            p0, p1 = q0 + spread[0], q1 + spread[1]
        elif kind == 3:  # through an edge or corner point, grazing or (signs flipped) entering
            sx, sy = rng.choice([-1.0, 1.0], 2)
            q = np.array(
                [
                    b.xmax_m if sx > 0 else b.xmin_m,
                    b.ymax_m if sy > 0 else b.ymin_m,
                    float(rng.choice([0.5 * b.zmax_m, b.zmax_m])),
                ]
            )
            a, bb, c = _dyadic(rng, 0.125, 2, 3)
            d = np.array([sx * a, -sy * bb, c * rng.choice([-1.0, 0.0, 1.0])])
            if rng.random() < 0.5:  # a top edge along x: grazes with (c, sy a, -b)
                q[0] = _dyadic(rng, b.xmin_m, b.xmax_m, 1)[0]
                q[2] = b.zmax_m
                d = np.array([c, sy * a, -bb])
            if rng.random() < 0.25:
                d = d * rng.choice([-1.0, 1.0], 3)
            u, v = _dyadic(rng, 0, 3, 2)
            p0, p1 = q - u * d, q + v * d
        elif kind == 4:  # at ground level: free, along a footprint side, or across it
            (ax, ay), (bx, by) = _dyadic(rng, -8, 8, (2, 2))
            p0, p1 = np.array([cx + ax, cy + ay, 0.0]), np.array([cx + bx, cy + by, 0.0])
            if rng.random() < 0.3:
                p0[1] = p1[1] = float(rng.choice([b.ymin_m, b.ymax_m]))
        elif kind == 5:  # below ground or at the top plane, across the footprint
            z = float(rng.choice([-2.0, b.zmax_m]))
            p0 = np.array([b.xmin_m - 1, _dyadic(rng, b.ymin_m - 1, b.ymax_m + 1, 1)[0], z])
            p1 = np.array([b.xmax_m + 1, _dyadic(rng, b.ymin_m - 1, b.ymax_m + 1, 1)[0], z])
        else:  # a single point: inside, on a face, or outside
            p0 = _point_on_face(rng, b, int(rng.integers(5))) + _dyadic(rng, -1, 1, 3) * (
                rng.random() < 0.5
            )
            p1 = p0.copy()
        out.append((np.asarray(p0, dtype=np.float64), np.asarray(p1, dtype=np.float64)))
    return out


def test_segment_test_matches_lp_oracle_on_random_and_degenerate_segments() -> None:
    rng = np.random.default_rng(20240501)
    boxes = [_random_block(rng) for _ in range(35)]
    owner: list[int] = []
    segs: list[tuple[FloatArray, FloatArray]] = []
    for k, b in enumerate(boxes):
        cases = _segment_cases(rng, b, 60)
        segs.extend(cases)
        owner.extend([k] * len(cases))
    p0 = np.array([s[0] for s in segs])
    p1 = np.array([s[1] for s in segs])
    matrix = segments_enter_blocks(p0, p1, boxes)
    assert matrix.shape == (len(segs), len(boxes))
    expected = np.array(
        [oracle_enters_block(a, c, boxes[k]) for (a, c), k in zip(segs, owner, strict=True)]
    )
    got = matrix[np.arange(len(segs)), owner]
    scalar = np.array(
        [segment_enters_block(a, c, boxes[k]) for (a, c), k in zip(segs, owner, strict=True)]
    )
    assert len(segs) >= 2000
    assert 300 < expected.sum() < len(segs) - 300, "both outcomes well represented"
    bad = np.flatnonzero(got != expected)
    assert bad.size == 0, [(segs[i], boxes[owner[i]], expected[i]) for i in bad[:3]]
    assert np.array_equal(scalar, expected)
    # Off-diagonal entries (a segment against other blocks) against the oracle too.
    picks = rng.choice(len(segs) * len(boxes), size=200, replace=False)
    for m, k in zip(*np.unravel_index(picks, matrix.shape), strict=True):
        assert matrix[m, k] == oracle_enters_block(p0[m], p1[m], boxes[k])


def test_touching_and_ground_cases_from_the_interface() -> None:
    b = Block(0.0, 4.0, 0.0, 2.0, 0.0, 3.0)
    # Side face, top face, a vertical edge: touching is allowed.
    assert not segment_enters_block((4.0, -1.0, 1.0), (4.0, 5.0, 1.0), b)
    assert not segment_enters_block((-1.0, 1.0, 3.0), (5.0, 1.0, 3.0), b)
    assert not segment_enters_block((5.0, 1.0, 1.0), (3.0, -1.0, 1.0), b)
    # At ground level (and below it) under the footprint the segment is inside the block.
    assert segment_enters_block((-1.0, 1.0, 0.0), (5.0, 1.0, 0.0), b)
    assert segment_enters_block((1.0, 1.0, -4.0), (2.0, 1.0, -4.0), b)
    # At ground level along the footprint's side it is not.
    assert not segment_enters_block((-1.0, 0.0, 0.0), (5.0, 0.0, 0.0), b)
    assert point_in_block_interior((1.0, 1.0, -100.0), b)
    assert not point_in_block_interior((1.0, 1.0, 3.0), b)
    assert not point_in_block_interior((0.0, 1.0, 1.0), b)


PAIR = [Block(0.0, 2.0, 0.0, 2.0, 0.0, 4.0), Block(2.0, 5.0, 0.5, 3.0, 0.0, 2.0)]
"""Two blocks sharing the face x = 2, y in [0.5, 2], z up to 2."""


def test_union_rejects_a_segment_along_the_shared_face_only() -> None:
    along = (np.array([[2.0, 1.0, -1.0]]), np.array([[2.0, 1.5, 1.5]]))
    assert not segments_enter_blocks(*along, PAIR).any()
    assert segments_enter_union(*along, PAIR)[0]
    # On the shared plane but outside the shared face (above the lower block, or at y < 0.5).
    assert not segments_enter_union([[2.0, 1.0, 2.0]], [[2.0, 1.8, 3.5]], PAIR)[0]
    assert not segments_enter_union([[2.0, 0.25, 1.0]], [[2.0, 0.25, -3.0]], PAIR)[0]
    # Along the outer faces of both.
    assert not segments_enter_union([[-1.0, 0.0, 1.0]], [[6.0, 0.0, 1.0]], PAIR)[0]
    assert points_in_union_interior(
        [[2.0, 1.0, 1.0], [2.0, 0.5, 1.0], [2.0, 2.0, 1.0]], PAIR
    ).tolist() == [
        True,
        False,
        False,
    ]


def test_union_matches_lp_oracle_on_random_segments() -> None:
    rng = np.random.default_rng(7)
    hull = Block(-1.0, 6.0, -1.0, 4.0, 0.0, 5.0)
    segs = _segment_cases(rng, hull, 280)
    for _ in range(120):  # in the shared plane x = 2
        q = np.array([[2.0, *_dyadic(rng, -1, 4, 2)], [2.0, *_dyadic(rng, -1, 4, 2)]])
        q[:, 2] = _dyadic(rng, -2, 5, 2)
        segs.append((q[0], q[1]))
    p0 = np.array([s[0] for s in segs])
    p1 = np.array([s[1] for s in segs])
    got = segments_enter_union(p0, p1, PAIR)
    expected = np.array([oracle_enters_union(a, c, PAIR) for a, c in segs])
    face_only = expected & ~segments_enter_blocks(p0, p1, PAIR).any(axis=1)
    assert face_only.sum() >= 20, "the shared face matters in this sample"
    assert np.array_equal(got, expected)


def test_buildings_are_networkx_components_of_touching_footprints() -> None:
    rng = np.random.default_rng(3)
    for _ in range(20):
        blocks = []
        for _ in range(int(rng.integers(1, 15))):
            x0, y0 = rng.integers(0, 12, 2).astype(float)
            w, d = rng.integers(1, 4, 2).astype(float)
            blocks.append(Block(x0, x0 + w, y0, y0 + d, 0.0, float(rng.integers(1, 9))))
        g = nx.Graph()
        g.add_nodes_from(range(len(blocks)))
        for i, a in enumerate(blocks):
            for j, b in enumerate(blocks[:i]):
                gap_x = max(a.xmin_m - b.xmax_m, b.xmin_m - a.xmax_m)
                gap_y = max(a.ymin_m - b.ymax_m, b.ymin_m - a.ymax_m)
                if gap_x <= 0 and gap_y <= 0:
                    g.add_edge(i, j)
        expected = sorted(tuple(sorted(c)) for c in nx.connected_components(g))
        assert buildings(blocks) == expected
    assert buildings([]) == []


def test_footprint_mask_counts_closed_cells() -> None:
    x, y = np.meshgrid(np.arange(10.0), np.arange(8.0))
    blocks = [Block(2.0, 5.0, 3.0, 4.0, 0.0, 1.0), Block(7.5, 8.5, 0.0, 0.5, 0.0, 1.0)]
    mask = footprint_mask(x, y, blocks)
    assert mask.shape == (8, 10)
    # 4 x 2 cells on or inside the first footprint, the single cell (8, 0) in the second.
    assert mask.sum() == 9
    assert mask[3, 2] and mask[4, 5] and mask[0, 8] and not mask[5, 5]


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "world.json"
    path.write_text(text, encoding="utf-8")
    return path


def test_load_world_reads_rotorpy_json_ignoring_extra_keys(tmp_path: Path) -> None:
    world = {
        "bounds": {"extents": [0, 20, 0, 10, 0, 8]},
        "blocks": [{"extents": [1, 2, 3, 4.5, 0, 6], "color": [1, 0, 0]}],
    }
    loaded = load_world(_write(tmp_path, json.dumps(world)))
    assert loaded.bounds == Block(0.0, 20.0, 0.0, 10.0, 0.0, 8.0)
    assert loaded.blocks == (Block(1.0, 2.0, 3.0, 4.5, 0.0, 6.0),)


UNIT_BOUNDS = '{"bounds": {"extents": [0, 1, 0, 1, 0, 1]}, "blocks": '


@pytest.mark.parametrize(
    ("text", "what"),
    [
        ("{not json", "not valid JSON"),
        ("[1, 2]", "'bounds'"),
        ('{"blocks": []}', "'bounds'"),
        ('{"bounds": {"extents": [0, 1, 0, 1, 0]}, "blocks": []}', "bounds.extents"),
        ('{"bounds": [0, 1, 0, 1, 0, 1], "blocks": []}', "bounds"),
        ('{"bounds": {"extents": [0, 1, 0, 1, 0, 1]}, "blocks": {}}', "blocks"),
        (UNIT_BOUNDS + '[{"extents": [2, 1, 0, 1, 0, 1]}]}', "xmin >= xmax"),
        (UNIT_BOUNDS + '[{"extents": [0, 1, 0, 1, 3, 3]}]}', "zmin >= zmax"),
        (UNIT_BOUNDS + '[{"extents": [0, "1", 0, 1, 0, 1]}]}', "blocks[0]"),
        (UNIT_BOUNDS + '[{"color": [1, 0, 0]}]}', "blocks[0]"),
        ('{"bounds": {"extents": [0, 1, 0, NaN, 0, 1]}, "blocks": []}', "NaN"),
        ('{"bounds": {"extents": [0, 1, 0, 1, 0, true]}, "blocks": []}', "6 numbers"),
    ],
)
def test_bad_world_files_raise_input_error_naming_the_file(
    tmp_path: Path, text: str, what: str
) -> None:
    path = _write(tmp_path, text)
    with pytest.raises(InputError) as err:
        load_world(path)
    message = str(err.value)
    assert str(path) in message and what in message and "\n" not in message


def test_missing_world_file_raises_input_error(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="cannot read"):
        load_world(tmp_path / "absent.json")


def test_sample_urban_world_has_a_complex_building() -> None:
    world = load_world(REPO / "configs" / "urban_world.json")
    assert 6 <= len(world.blocks) <= 12
    assert any(len(g) > 1 for g in buildings(world.blocks))
    assert (
        world.bounds.xmax_m - world.bounds.xmin_m,
        world.bounds.ymax_m - world.bounds.ymin_m,
    ) == (
        40.0,
        40.0,
    )
