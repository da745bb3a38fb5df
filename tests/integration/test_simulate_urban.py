"""``simulate`` on the urban arena (configs/urban.toml, thesis ch. 5): the visibility path flown by
the MPC among the buildings, with the thesis's 10 m threat closing the first way (Figs. 5.2, 6.6).

Oracles, here: the blocks of the world file, the flown track between consecutive log rows tested
by the exact segment test (``core.obstacles``) and, independently, by dense samples compared
with the blocks' extents; the threat's radius against the logged positions.
"""

from __future__ import annotations

import functools
import math
from pathlib import Path

import numpy as np
import pytest

from mission_service.adapters.world_files import load_world
from mission_service.config import load_config
from mission_service.core.obstacles import segments_enter_union
from mission_service.simulate import Model, OfflineResult, ScriptedThreat, run_offline

CONFIG = Path(__file__).resolve().parents[2] / "configs" / "urban.toml"
BLOCKS = load_world(CONFIG.parent / "urban_world.json").blocks
THREAT = ScriptedThreat(12.0, 30.0, 10.0, 4.0)
"""On the west way to the yard, reported 4 s into the track: the replan turns back east."""


@functools.cache
def _flight(model: Model) -> OfflineResult:
    return run_offline(load_config(CONFIG), model, threats=(THREAT,))


def _positions(result: OfflineResult) -> np.ndarray:
    return np.array([(r.x, r.y, r.z) for r in result.rows])


def _check(result: OfflineResult, max_error_m: float) -> None:
    cfg = load_config(CONFIG)
    rows = result.rows
    p = _positions(result)
    s = result.summary
    assert s["reached_goal"] is True and s["constraint_violations"] == 0
    assert result.path.planner == "visibility"
    goal = cfg.mission.goal
    assert goal is not None and math.dist((rows[-1].x, rows[-1].y), goal) < 0.35
    errors = [math.dist((r.x, r.y, r.z), (r.ref_x, r.ref_y, r.ref_z)) for r in rows]
    assert max(errors) <= max_error_m
    # never inside a building: the exact segment test between rows ...
    assert not segments_enter_union(p[:-1], p[1:], BLOCKS).any()
    # ... and, independently, 10 samples on each step against the blocks' extents
    t = np.linspace(0.0, 1.0, 10)[:, None, None]
    dense = (p[:-1] + t * (p[1:] - p[:-1])).reshape(-1, 3)
    clearance = cfg.mission.clearance_m
    crossed = 0
    for b in BLOCKS:
        over = (
            (dense[:, 0] >= b.xmin_m) & (dense[:, 0] <= b.xmax_m)
            & (dense[:, 1] >= b.ymin_m) & (dense[:, 1] <= b.ymax_m)
        )  # fmt: skip
        assert np.all(dense[over, 2] >= b.zmax_m)
        # over a top it keeps the clearance (the log's 0.1 m tolerance)
        assert np.all(dense[over, 2] >= b.zmax_m + clearance - 0.1)
        crossed += int(over.any())
    assert crossed >= 1  # the yard's wall is crossed: the check above is not empty
    # after the replan the track keeps the threat's radius (the planner kept radius + margin)
    replanned = next(k for k, r in enumerate(rows) if r.plan_version >= 2)
    assert rows[replanned].t >= rows[0].t + THREAT.after_s
    after = p[replanned:]
    distance = np.hypot(after[:, 0] - THREAT.x_m, after[:, 1] - THREAT.y_m)
    assert distance.min() >= THREAT.radius_m
    assert [th["radius_m"] for th in s["threats"]] == [THREAT.radius_m]


def test_ideal_model_flies_the_visibility_path_among_the_buildings_round_the_threat() -> None:
    _check(_flight("ideal"), max_error_m=0.15)


@pytest.mark.slow
def test_rigid_model_flies_it_through_the_setpoint_conversion() -> None:
    _check(_flight("rigid"), max_error_m=0.3)
