"""Chapter 5 reproductions, each printed next to the thesis's numbers as one JSON line.

    python studies/ch5_examples.py

* 5.1.4 planar polynomial example (Tables 5.1, 5.2): optimal Xi_w and eqs. 5.14-5.15.
* 5.2.2 single gate: WSA iterations (thesis: 4) and collision freedom.
* 5.2.3 three gates (Table 5.3): WSA vs simple approach, collision freedom and path length.
* 5.3.3-style heading example: theta_tol = 0.2618 rad, 18 unique knots, order 7; cost of the
  clamped least-squares guess, the penalty optimum (thesis's method) and the QP optimum (thesis:
  9.70e5 -> 1.26e5, an 87 % decrease, on its own random trajectory).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from planners.heading import optimise_heading
from planners.random_paths import random_planar_waypoints
from planners.tau import optimise_tau
from planners.virtual import solve_path
from planners.wsa import centre_waypoints, select_waypoints, simple_waypoints
from quadrace_env.course import load_course

DENSE = np.linspace(0, 1, 20001)


def _sig(values) -> list[float]:
    """Five significant digits; round-off below 1e-9 printed as 0."""
    return [0.0 if abs(c) < 1e-9 else float(f"{c:.5g}") for c in values]


def ex_5_1_4() -> dict:
    wp = np.array([[0, 5, 0], [0, 4, 0], [1, 3, 0], [4, 6, 0], [5, 5, 0.0]])
    start = np.full((4, 3), np.nan)
    start[:, 0] = [-5, 0, 0, 0]
    start[:3, 1] = [4, 0, 0]
    end = np.full((4, 3), np.nan)
    end[0, :2] = [0, -5]
    res = optimise_tau(wp, start, end)
    p = solve_path(wp, np.array([0, 0.38, 0.51, 0.86, 1]), start, end)
    p1, p2, _ = p.monomial_coefficients()
    return {
        "name": "5.1.4 planar polynomial",
        "tau": np.round(res.tau, 4).tolist(), "thesis_tau": [0, 0.38, 0.51, 0.86, 1],
        "cost_J": res.cost, "solve_time_s": res.wall_time,
        "p1_at_thesis_tau": _sig(p1),
        "thesis_p1": [0, -5, 0, 0, 0, 1706.6, -7201.6, 11699, -8534.1, 2304],
        "p2_at_thesis_tau": _sig(p2),
        "thesis_p2": [5, 4, 0, 0, -473.67, 1283.4, -911.59, -155.318, 253.19],
        "condition_numbers": [float(f"{c:.3g}") for c in res.path.condition_numbers],
    }


def ex_5_2_2() -> dict:
    c = load_course("thesis-5.2-single-gate")
    first = centre_waypoints(c)
    ws = select_waypoints(c)
    return {
        "name": "5.2.2 single gate WSA",
        "centres_only_collision_free": first.collision_free,
        "iterations": ws.iterations, "thesis_iterations": 4,
        "waypoints": list(ws.kinds), "collision_free": ws.collision_free,
        "gates_passed": c.passages(ws.path(DENSE)).count,
        "path_length_m": round(ws.path.path_length(), 3), "wall_time_s": round(ws.wall_time, 3),
    }


def ex_5_2_3() -> dict:
    c = load_course("thesis-5.2-three-gates")
    ws = select_waypoints(c)
    simple = simple_waypoints(c)
    return {
        "name": "5.2.3 three gates: WSA vs simple approach",
        "wsa_collision_free": ws.collision_free, "simple_collision_free": simple.collision_free,
        "wsa_gates_passed": c.passages(ws.path(DENSE)).count,
        "simple_gates_passed": c.passages(simple.path(DENSE)).count,
        "wsa_path_length_m": round(ws.path.path_length(), 3),
        "simple_path_length_m": round(simple.path.path_length(), 3),
        "wsa_iterations": ws.iterations, "wsa_wall_time_s": round(ws.wall_time, 3),
        "thesis": "both collision free; the simple approach slightly shorter but with tighter turns",
    }


def ex_5_3_3(seed: int = 7) -> dict:
    path = optimise_tau(random_planar_waypoints(np.random.default_rng(seed))).path
    out = {"name": "5.3.3-style optimised heading", "seed": seed, "theta_tol": 0.2618,
           "unique_knots": 18, "thesis_initial_cost": 9.70e5, "thesis_cost": 1.26e5,
           "thesis_decrease_pct": 87.0}
    for method in ("penalty", "qp"):
        t0 = time.perf_counter()
        r = optimise_heading(path, tol=0.2618, n_knots=18, method=method)
        out[f"{method}_initial_cost"] = float(f"{r.initial_cost:.4g}")
        out[f"{method}_cost"] = float(f"{r.cost:.4g}")
        out[f"{method}_decrease_pct"] = round(100 * (1 - r.cost / r.initial_cost), 2)
        out[f"{method}_max_violation_rad"] = float(f"{r.max_violation:.3g}")
        out[f"{method}_time_s"] = round(time.perf_counter() - t0, 3)
    return out


def main(argv: list[str] | None = None) -> int:
    """Print the four examples (no options; ``--help`` shows what they are)."""
    argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter,
                            allow_abbrev=False).parse_args(argv)
    for fn in (ex_5_1_4, ex_5_2_2, ex_5_2_3, ex_5_3_3):
        print(json.dumps(fn()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
