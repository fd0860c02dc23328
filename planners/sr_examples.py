"""The thesis's sub-Riemannian examples (3.5.1, 3.6, ch. 4), one JSON line each.

``python -m planners sr-examples [--rrt-seeds 20]`` prints, per example, ``name``,
``final_position_error`` (m), ``solve_time_s`` and the thesis's values; the RRT line adds
``success_rate``, ``iterations``, ``path_length`` (medians over the seeds) and ``segments``.
"""

from __future__ import annotations

import json
import time

import numpy as np

from planners.rrt import TABLE_4_1, rrt
from planners.subriemannian import avoid_obstacles, solve_position

__all__ = ["run_examples", "TABLE_3_3", "TABLE_3_4"]

#: Table 3.3 (single velocity) and Table 3.4 (multiple velocities): [x1, x2, x3, r], m
TABLE_3_3 = np.array([[8.4, 7.0, 3.8, 0.6], [9.1, 8.7, 5.4, 0.7], [10.7, 7.0, 7.0, 5.0]])
TABLE_3_4 = np.array([[-3.0, 1.4, 0.5, 0.2], [-5.4, 1.1, 2.7, 0.3], [-5.7, 2.0, 2.0, 0.4],
                      [-4.0, 1.6, 2.5, 0.7], [-4.6, 1.0, 3.0, 0.6]])
SINGLE = {"nu1": 1.0, "c": 200.0}
MULTIPLE = {"nu3": 1.0, "c": 20.0, "c3": 1.0, "m": 5.0, "m3": 50.0}


def run_examples(*, rrt_seeds: int = 20, seed: int = 0) -> list[dict]:
    """All examples; returns the JSON-ready lines."""
    lines = []
    for name, kind, x, w, thesis in (
            ("3.5.1 single velocity", "single", [6.0, 12.0, 15.0], SINGLE,
             {"xi": [16.6665, -14.1895, 11.5624, 27.9885], "solve_time_s": 0.56}),
            ("3.5.1 multiple velocities", "multiple", [-8.0, 2.0, 4.0], MULTIPLE,
             {"xi": [0.2574, 3.9942, -0.4156, 19.3300], "solve_time_s": 0.20})):
        r = solve_position(x, kind=kind, weights=w)
        lines.append({"name": name, "status": r.status.value,
                      "final_position_error": r.position_error, "solve_time_s": r.solve_time_s,
                      "xi": [round(float(v), 4) for v in r.xi], "thesis": thesis})
    rng = np.random.default_rng(seed)
    for name, kind, x, w, obs in (
            ("3.6 single velocity obstacles", "single", [6.0, 12.0, 6.0], SINGLE, TABLE_3_3),
            ("3.6 multiple velocities obstacles", "multiple", [-8.0, 2.0, 4.0], MULTIPLE,
             TABLE_3_4)):
        out = avoid_obstacles(x, obs, kind=kind, weights=w, n=50, rng=rng)
        best = out["best"]
        lines.append({"name": name, "status": out["status"],
                      "final_position_error": None if best is None else best.position_error,
                      "solve_time_s": out["solve_time_s"],
                      "path_length": None if best is None else best.curve.length,
                      "candidates": out["candidates"], "reached": out["reached"],
                      "collision_free": out["collision_free"],
                      "thesis": {"candidates": 50, "selection": "shortest collision-free"}})
    t0 = time.perf_counter()
    runs = [rrt([5.0, 5.0, 5.0], TABLE_4_1, rng=np.random.default_rng(seed + s))
            for s in range(rrt_seeds)]
    ok = [r for r in runs if r.status == "reached"]
    errs = [float(np.linalg.norm(r.trajectory.evaluate([r.trajectory.duration]).pos[0]
                                 - np.diag([1.0, -1.0, -1.0]) @ np.array([5.0, 5.0, 5.0])))
            for r in ok]
    lines.append({
        "name": "ch4 RRT", "seeds": rrt_seeds, "success_rate": len(ok) / max(1, len(runs)),
        "iterations": float(np.median([r.iterations for r in ok])) if ok else None,
        "segments": float(np.median([r.segments for r in ok])) if ok else None,
        "path_length": float(np.median([r.path_length for r in ok])) if ok else None,
        "path_length_range": [min(r.path_length for r in ok), max(r.path_length for r in ok)]
        if ok else None,
        "final_position_error": max(errs) if errs else None,
        "solve_time_s": (time.perf_counter() - t0) / max(1, len(runs)),
        "thesis": {"iterations": 119, "segments": 4, "path_length": 16.7}})
    return lines


def main(args) -> int:
    """CLI body (``python -m planners sr-examples``)."""
    for line in run_examples(rrt_seeds=args.rrt_seeds, seed=args.seed):
        print(json.dumps(line))
    return 0
