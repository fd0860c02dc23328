"""Boundary mapping values: the algorithm of 6.2.2 against an exhaustive search (Figure 6.4).

For a boundary-only mapping (stage 1), every ``lambda(0), lambda(1)`` on an integer grid
``1..N`` is tried; infeasible pairs are dropped and the fastest feasible pair is reported next
to what the doubling-and-refinement algorithm finds. Thesis (thesis-6.2, B-spline): algorithm
lambda(0) = 9.50, lambda(1) = 39.75, T = 24.63 s; exhaustive 10, 37, T = 23.50 s.

    python studies/boundary_search.py [--course thesis-6.2] [--max-lambda 100] [--plot FILE]
        [--resume]

The grid's rows (one ``lambda(0)`` each) are independent: each is searched on a planning context
of its own, built from the course, options, vehicle and waypoints of the driver's, so
``python -m studies run boundary_search --workers N`` searches N rows at once (Ray) with the
same lap times. Finished rows are checkpointed atomically next to the plot (``FILE`` with
``.json``); ``--resume`` skips them, and a start without it over an earlier checkpoint is refused
unless ``--overwrite``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from planners.context import make_context
from planners.mapping import boundary_mapping
from planners.planner import PlanOptions
from planners.stages import boundary_stage
from quadrace_env.cli import ArgumentParser, add_resume_options, at_least, output_file, report_errors
from quadrace_env.course import load_course
from quadrace_env.distributed import map_tasks
from quadrace_env.io import atomic_write_json, resume_checkpoint, save_figure


def grid_row(course, opt, vehicle, waypoints, lam0: float, grid: list[float]) -> list:
    """Lap times of the boundary-only mappings ``(lam0, b)`` for ``b`` in ``grid``; None = infeasible.

    A fresh context per row: ``set_boundary`` re-solves the path from the waypoints' own
    parameters, so a row's times do not depend on the rows searched before it.
    """
    ctx = make_context(course, opt, vehicle=vehicle, waypoints=waypoints)
    ctx.set_boundary(lam0, 1.0)
    row = []
    for b in grid:
        ctx.set_boundary(lam0, b)
        m = boundary_mapping(lam0, b, kind="bspline", n_values=2)
        row.append(m.duration if ctx.feasibility(m).cost == 0 else None)
    return row


#: the picture formats --plot may end in (matplotlib picks the format by the suffix)
PLOT_SUFFIXES = (".png", ".pdf", ".svg")


def main(argv=None, *, workers: int = 1, address: str | None = None) -> int:
    """Run the study; ``workers``/``address`` as in :func:`quadrace_env.distributed.map_tasks`."""
    ap = ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--course", default="thesis-6.2")
    ap.add_argument("--layout", default="standard")
    ap.add_argument("--max-lambda", type=at_least(1), default=60, help="grid 1..N (thesis: 100)")
    ap.add_argument("--path-kind", default="polynomial", choices=["polynomial", "piecewise"])
    ap.add_argument("--plot", type=output_file(".png file"),
                    default=Path("outputs/studies/boundary_search.png"),
                    help="the picture; the grid's checkpoint is kept beside it (FILE with .json)")
    add_resume_options(ap, saved_in="--plot's .json")
    args = ap.parse_args(argv)
    if args.plot.suffix.lower() not in PLOT_SUFFIXES:
        ap.error(f"--plot must end in {', '.join(PLOT_SUFFIXES)} (got {args.plot.name!r})")
    ckpt = args.plot.with_suffix(".json")
    config = {"course": args.course, "layout": args.layout, "max_lambda": args.max_lambda,
              "path_kind": args.path_kind}
    rows: dict[int, list] = {}
    saved = resume_checkpoint(ckpt, resume=args.resume, overwrite=args.overwrite,
                              keys=("config", "rows"), option="--plot")
    if saved is not None:  # checked before the algorithm's own search
        if saved["config"] != config:
            ap.error(f"{ckpt} was made with other settings {saved['config']}; use another --plot")
        rows = {int(k): v for k, v in saved["rows"].items()}
    course = load_course(args.course)
    opt = PlanOptions.thesis(layout=args.layout, path_kind=args.path_kind)
    base = make_context(course, opt)

    def context():
        return make_context(course, opt, vehicle=base.vehicle, waypoints=base.waypoints)

    t0 = time.perf_counter()
    l0, l1, stage = boundary_stage(context())
    t_alg = time.perf_counter() - t0
    alg = {"lambda0": l0, "lambda1": l1, "lap_time_s": stage.lap_time, "wall_time_s": t_alg,
           "evaluations": stage.evaluations}
    grid = np.arange(1, args.max_lambda + 1, dtype=float)
    todo = {i: (course, opt, base.vehicle, base.waypoints, float(a), grid.tolist())
            for i, a in enumerate(grid) if i not in rows}
    t0 = time.perf_counter()
    for i, row in map_tasks(grid_row, todo, workers=workers, address=address, desc="lambda(0)",
                            done=len(grid) - len(todo)):
        rows[i] = row
        atomic_write_json(ckpt, {"config": config, "rows": {str(k): rows[k] for k in sorted(rows)}})
    t_grid = time.perf_counter() - t0
    times = np.array([[np.nan if t is None else t for t in rows[i]] for i in range(len(grid))])
    if np.all(np.isnan(times)):
        print(json.dumps({"algorithm": alg, "exhaustive": None, "note": "no feasible grid pair"}))
        print(f"saved {ckpt}")
        return 1
    i, j = np.unravel_index(np.nanargmin(times), times.shape)
    best = {"lambda0": grid[i], "lambda1": grid[j], "lap_time_s": float(times[i, j]),
            "wall_time_s": t_grid, "evaluations": int(times.size)}
    print(json.dumps({"course": args.course, "algorithm": alg, "exhaustive": best,
                      "thesis_algorithm": {"lambda0": 9.5, "lambda1": 39.75, "lap_time_s": 24.63},
                      "thesis_exhaustive": {"lambda0": 10, "lambda1": 37, "lap_time_s": 23.50}}))
    from quadrace_env.plotting import pyplot

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 5))
    cs = ax.contourf(grid, grid, times.T, levels=30)
    fig.colorbar(cs, label="lap time T [s]")
    ax.plot(l0, l1, "r*", ms=12, label="algorithm (6.2.2)")
    ax.plot(grid[i], grid[j], "wo", label="exhaustive optimum")
    ax.set(xlabel="lambda(0)", ylabel="lambda(1)", title=f"{args.course}: feasible boundary values")
    ax.legend()
    save_figure(fig, args.plot, dpi=110)
    plt.close(fig)
    print(f"saved {ckpt} and {args.plot}")
    return 0


if __name__ == "__main__":
    raise SystemExit(report_errors("boundary_search", main))
