"""The stability of the MPC's unconstrained closed loop against its prediction step ``dt``.

For each ``dt`` (0.05 to 0.30 s) and each cost form (eq. 3.1 as printed, ``cost = "thesis"``, and
the project's tracking cost), Np = 5 and gamma = 0.001 (Table 3.1, section 6.2), the spectral
radius of the closed loop measured on the tracker itself
(:func:`mission_service.core.mpc_stability.closed_loop_spectral_radius`), with the solve applied
every ``dt`` and every 0.02 s (the project's 50 Hz loop); then the ``dt`` where eq. (3.1)'s
radius crosses 1 (scipy's brentq). Below 1 the loop is stable.

    python scripts/mpc_stability.py [--json OUT.json]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from scipy.optimize import brentq

from mission_service.core.mpc import CostForm, MpcParams
from mission_service.core.mpc_stability import closed_loop_spectral_radius

CONTROL_PERIOD_S = 0.02
DT_GRID_S = np.round(np.arange(0.05, 0.3001, 0.01), 2)


def radius(dt_s: float, cost: CostForm, every_dt: bool) -> float:
    """The spectral radius at ``dt_s`` (the solve applied every dt, or every 0.02 s)."""
    period = None if every_dt else CONTROL_PERIOD_S
    return closed_loop_spectral_radius(MpcParams(dt_s=dt_s, cost=cost, control_period_s=period))


def crossing_s(every_dt: bool) -> float:
    """The ``dt`` in [0.10, 0.13] s where eq. (3.1)'s radius is 1."""
    return float(brentq(lambda dt: radius(dt, "thesis", every_dt) - 1.0, 0.10, 0.13, xtol=1e-6))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    rows = []
    print("  dt [s] | (3.1) every dt | (3.1) at 50 Hz | tracking every dt | tracking at 50 Hz")
    for dt in DT_GRID_S:
        row = {
            "dt_s": float(dt),
            "thesis_every_dt": radius(float(dt), "thesis", True),
            "thesis_50hz": radius(float(dt), "thesis", False),
            "tracking_every_dt": radius(float(dt), "tracking", True),
            "tracking_50hz": radius(float(dt), "tracking", False),
        }
        rows.append(row)
        print(
            f"  {dt:6.2f} | {row['thesis_every_dt']:14.3f} | {row['thesis_50hz']:14.4f} | "
            f"{row['tracking_every_dt']:17.3f} | {row['tracking_50hz']:17.4f}"
        )
    crossings = {"every_dt_s": crossing_s(True), "at_50hz_s": crossing_s(False)}
    print(
        f"eq. (3.1) is stable for dt above {crossings['every_dt_s']:.4f} s (applied every dt) "
        f"and {crossings['at_50hz_s']:.4f} s (at 50 Hz)"
    )
    if args.json is not None:
        doc = {"horizon": 5, "gamma": 0.001, "rows": rows, "stable_above": crossings}
        args.json.write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
