"""Planning wall time per case (median of repeats), lap time, and the time-optimal comparison.

Run: ``python benchmarks/bench_planner.py [--repeats 3] [--cases ...] [--no-optimal]``: for every
fixed-heading case the time-optimal solver (needs ``casadi``; free heading unless
``--optimal-heading fixed``) runs in the same process, warm-started by the plan, and the table
prints both lap times and both wall times with their ratios.

Or ``python benchmarks/bench_planner.py --suite [--method M] [--headings fixed optimised
velocity] [--only NAME ...] [--fresh] [--workers N [--address auto|HOST:PORT]]``: every course of
``benchmarks/suite/`` (``make_suite.py``) planned once per heading
(:func:`planners.suite.suite_row`), each row lap, stored limit, lap / limit, plan wall time,
real-time factor (plan wall / lap), whether every stage's solver converged (else the stages
that did not) and the 1 kHz re-check; then the median and worst ratio and the worst real-time
factor (the planner issue's goals: median <= 1.10, worst <= 1.15, factor <= 0.10). Rows go to
``suite/results-METHOD.json`` as each plan ends, atomically, and a re-run resumes from there
unless ``--fresh``. ``--workers N`` plans N rows at once on Ray
(:func:`quadrace_env.distributed.map_tasks`; the wall times are then of shared cores).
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


def suite(args: argparse.Namespace) -> int:
    """``--suite``: the robustness suite table (see the module docstring)."""
    import json
    import os
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from make_suite import SUITE, THESIS, course_file

    from planners.suite import suite_row
    from quadrace_env.distributed import map_tasks

    store = SUITE / "limits.json"
    limits = json.loads(store.read_text()) if store.exists() else {}
    names = [n for n in [*THESIS, *sorted(p.stem for p in (SUITE / "courses").glob("*.toml"))]
             if args.only is None or n in args.only]
    suffix = "" if args.path_variables == "tau" else f"-{args.path_variables}"
    out = SUITE / f"results-{args.method}{suffix}.json"
    rows = {} if args.fresh or not out.exists() else json.loads(out.read_text())
    todo = [(n, h) for n in names for h in args.headings]
    tasks = {f"{n}/{h}": (course_file(n), n, h, args.method, args.time_budget,
                          args.path_variables)
             for n, h in todo if f"{n}/{h}" not in rows}
    for key, row in map_tasks(suite_row, tasks, workers=args.workers, address=args.address,
                              desc="suite plans", done=len(todo) - len(tasks)):
        rows[key] = row  # each row as it comes, atomically
        tmp = out.with_name(out.name + f".tmp{os.getpid()}")
        tmp.write_text(json.dumps(rows, indent=1, sort_keys=True) + "\n")
        os.replace(tmp, out)
    print(f"{'course':<12}{'heading':<10}{'lap s':>8}{'limit s':>9}{'ratio':>7}{'wall s':>8}"
          f"{'RTF':>7}  {'converged':<22}{'1 kHz':<8}")
    for name, heading in todo:
        r = rows[f"{name}/{heading}"]
        if r["status"] != "planned":
            print(f"{name:<12}{heading:<10}{r['status']}: {r.get('error', '')[:90]}", flush=True)
            continue
        conv = "yes" if r["converged"] else "no: " + ",".join(r["unconverged"])
        limit = limits.get(name, {}).get("limit_s")
        if limit:
            r["limit_s"], r["ratio"] = limit, r["lap_s"] / limit
        lim = f"{limit:>9.2f}" if limit else f"{'-':>9}"
        ratio = f"{r['ratio']:>7.3f}" if limit else f"{'-':>7}"
        print(f"{name:<12}{heading:<10}{r['lap_s']:>8.2f}{lim}{ratio}{r['wall_s']:>8.1f}"
              f"{r['rtf']:>7.2f}  {conv[:21]:<22}{r['recheck']:<8}", flush=True)
    for heading in args.headings:
        got = [rows[f"{n}/{heading}"] for n in names if f"{n}/{heading}" in rows]
        ok = [r for r in got if r["status"] == "planned"]
        ratios = [r["ratio"] for r in ok if "ratio" in r]
        if not ratios:
            continue
        print(f"{heading}: {len(ok)}/{len(got)} planned, lap/limit median "
              f"{statistics.median(ratios):.3f} worst {max(ratios):.3f}, real-time factor "
              f"median {statistics.median(r['rtf'] for r in ok):.2f} worst "
              f"{max(r['rtf'] for r in ok):.2f}, all stages converged on "
              f"{sum(r['converged'] for r in ok)}/{len(ok)}, 1 kHz re-check passed on "
              f"{sum(r['recheck'] == 'passed' for r in ok)}/{len(ok)}")
    return 0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, allow_abbrev=False)
    ap.add_argument("--suite", action="store_true", help="the robustness suite table")
    ap.add_argument("--method", default="bspline",
                    choices=("bspline", "polynomial", "heuristic", "direct"))
    ap.add_argument("--headings", nargs="+", default=["fixed"],
                    choices=("fixed", "optimised", "velocity"))
    ap.add_argument("--only", nargs="+", default=None, help="suite course names")
    ap.add_argument("--path-variables", default="tau", choices=("tau", "coefficients"),
                    help="--suite: what the path stage moves (rows go to "
                         "results-METHOD-coefficients.json for coefficients)")
    ap.add_argument("--time-budget", type=float, default=900.0, help="s per plan")
    ap.add_argument("--fresh", action="store_true", help="plan every row again")
    ap.add_argument("--workers", type=int, default=1,
                    help="--suite: plans at once (> 1: on Ray, pip install -e '.[cluster]')")
    ap.add_argument("--address", default=None,
                    help="--suite: a running Ray cluster, 'auto' or HOST:PORT")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    ap.add_argument("--optimal-heading", choices=("free", "fixed"), default="free",
                    help="heading of the time-optimal comparison (fixed: b1 along e1, as the "
                         "fixed-heading plans)")
    ap.add_argument("--no-optimal", action="store_true")
    args = ap.parse_args()
    if args.path_variables != "tau" and not args.suite:
        ap.error("--path-variables applies to --suite only (the cases fix their options)")
    if args.path_variables != "tau" and args.method in ("heuristic", "direct"):
        ap.error(f"--path-variables {args.path_variables}: method {args.method!r} has no path "
                 "stage; use bspline or polynomial")
    if args.suite:
        raise SystemExit(suite(args))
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
