"""Planning wall time per case, median of repeats, with the lap time.

Run: ``python benchmarks/bench_planner.py [--repeats 3] [--cases fixed-std ...]``.
The time-optimal column is filled in once the time-optimal solver exists (its issue).
"""

from __future__ import annotations

import argparse
import statistics
import time

from planners.planner import PlanOptions, plan
from quadrace_env.course import load_course

CASES = {
    "8.1-standard-fixed": ("thesis-8.1", dict(layout="standard")),
    "8.1-cross-fixed": ("thesis-8.1", dict(layout="cross")),
    "8.1-standard-optimised": ("thesis-8.1", dict(heading="optimised")),
    "6.2-standard-fixed": ("thesis-6.2", dict()),
    "6.2-thesis-bspline": ("thesis-6.2", dict(thesis=True)),
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    args = ap.parse_args()
    print(f"{'case':<26}{'lap s':>8}{'median wall s':>15}{'min':>8}{'max':>8}")
    for name in args.cases:
        course_name, kw = CASES[name]
        kw = dict(kw)
        opts = PlanOptions.thesis() if kw.pop("thesis", False) else PlanOptions(**kw)
        course = load_course(course_name)
        walls, lap = [], None
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            r = plan(course, opts)
            walls.append(time.perf_counter() - t0)
            lap = r.lap_time
        print(f"{name:<26}{lap:>8.2f}{statistics.median(walls):>15.2f}{min(walls):>8.2f}"
              f"{max(walls):>8.2f}", flush=True)


if __name__ == "__main__":
    main()
