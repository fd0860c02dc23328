"""Planning wall time per case (median of repeats), lap time, and the time-optimal comparison.

Run: ``python benchmarks/bench_planner.py [--repeats 3] [--cases ...] [--no-optimal]``.
For every fixed-heading case the time-optimal solver (needs ``casadi``; free heading unless
``--optimal-heading fixed``) runs in the same process, warm-started by the plan; the table
prints both lap times and both wall times with
their ratios (the planner issue's goals: lap <= 1.15 x optimal, planning <= optimal / 10).
"""

from __future__ import annotations

import argparse
import statistics
import time

from planners.errors import PlannerError
from planners.planner import PlanOptions, plan
from quadrace_env.course import load_course

CASES = {
    "8.1-standard-fixed": ("thesis-8.1", dict(layout="standard")),
    "8.1-cross-fixed": ("thesis-8.1", dict(layout="cross")),
    "8.1-h-shape-fixed": ("thesis-8.1", dict(layout="h-shape")),
    "8.1-standard-optimised": ("thesis-8.1", dict(heading="optimised")),
    "6.2-standard-fixed": ("thesis-6.2", dict()),
    "6.2-thesis-bspline": ("thesis-6.2", dict(thesis=True)),
    "8.1-standard-direct": ("thesis-8.1", dict(method="direct")),
    "8.1-cross-direct": ("thesis-8.1", dict(layout="cross", method="direct")),
    "8.1-h-shape-direct": ("thesis-8.1", dict(layout="h-shape", method="direct")),
    "6.2-standard-direct": ("thesis-6.2", dict(method="direct")),
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, allow_abbrev=False)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    ap.add_argument("--optimal-heading", choices=("free", "fixed"), default="free",
                    help="heading of the time-optimal comparison (fixed: b1 along e1, as the "
                         "fixed-heading plans)")
    ap.add_argument("--no-optimal", action="store_true")
    args = ap.parse_args()
    print(f"{'case':<26}{'lap s':>8}{'median wall s':>15}{'min':>7}{'max':>7}"
          f"{'opt lap s':>11}{'lap/opt':>9}{'opt wall s':>12}{'wall/opt':>10}")
    for name in args.cases:
        course_name, kw = CASES[name]
        kw = dict(kw)
        opts = PlanOptions.thesis() if kw.pop("thesis", False) else PlanOptions(**kw)
        course = load_course(course_name)
        walls, result = [], None
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            result = plan(course, opts)
            walls.append(time.perf_counter() - t0)
        med = statistics.median(walls)
        opt_cols = f"{'-':>11}{'-':>9}{'-':>12}{'-':>10}"
        if not args.no_optimal and opts.heading == "fixed":
            try:
                from planners.optimal import solve_time_optimal

                t0 = time.perf_counter()
                r = solve_time_optimal(course, layout=opts.layout, heading=args.optimal_heading,
                                       warm_start=result.trajectory)
                w = time.perf_counter() - t0
                if r.status == "verified":
                    opt_cols = (f"{r.lap_time:>11.2f}{result.lap_time / r.lap_time:>9.3f}"
                                f"{w:>12.2f}{med / w:>10.2f}")
            except PlannerError as exc:
                opt_cols = f"  ({exc.status})"
        print(f"{name:<26}{result.lap_time:>8.2f}{med:>15.2f}{min(walls):>7.2f}"
              f"{max(walls):>7.2f}{opt_cols}", flush=True)


if __name__ == "__main__":
    main()
