"""Monte Carlo of the heading knot count (thesis 5.3.4, Figures 5.15-5.16), penalty vs QP.

Random planar trajectories (5-10 waypoints, 3-5 m apart, turns within +-pi/2), each planned in
the virtual domain; for every heading tolerance theta_tol and unique-knot count, the optimised
heading is solved by the thesis's penalty method and by the convex QP. Prints, per method, the
mean normalised computation time (eq. 5.28) and the mean percentage decrease of the angular
acceleration cost against the clamped least-squares spline with the most knots (as the thesis
does), plus the mean dense-check band violation; saves a JSON of every run and a plot.

    python studies/heading_knots.py                    # 3 trajectories, under a minute
    python studies/heading_knots.py --trajectories 1000 --resume   # the thesis's study
    python studies/heading_knots.py --overwrite        # afresh, over an earlier run in --out

Results are checkpointed atomically after every trajectory (``runs.json``, keyed by trajectory
index); ``--resume`` continues a run, skipping the trajectories already there (a start without
it over an earlier run's checkpoint is refused unless ``--overwrite``). Trajectory ``i``
draws its waypoints from its own seed, ``SeedSequence(seed).spawn(n)[i]``, so the numbers do not
depend on how many run at once: ``python -m studies run heading_knots --workers N`` spreads the
trajectories over N processes (Ray) and writes the same results (wall times aside).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from planners.errors import PlannerError
from planners.heading import optimise_heading
from planners.random_paths import random_planar_waypoints
from planners.tau import optimise_tau
from quadrace_env.cli import ArgumentParser, add_run_folder, at_least, positive_float, report_errors
from quadrace_env.distributed import map_tasks
from quadrace_env.io import atomic_write_json, resume_checkpoint, save_figure

TOLS = [0.26, 0.35, 0.44, 0.52, 0.61]
KNOTS = [10, 15, 20, 25, 30]


def plan(rng: np.random.Generator):
    wp = random_planar_waypoints(rng)
    try:
        return optimise_tau(wp).path
    except PlannerError:
        return optimise_tau(wp, kind="piecewise").path


def trajectory(index: int, seed: int, tols, knots, methods) -> list[dict]:
    """Plan random trajectory ``index`` of the study seeded ``seed`` and solve all its headings.

    Its seed is child ``index`` of ``SeedSequence(seed)`` (what ``.spawn(n)[index]`` gives for
    any ``n > index``), so a trajectory's numbers do not depend on the others or on the worker.
    """
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(index,)))
    return run_one(plan(rng), tols, knots, methods)


def load_runs(saved) -> dict[int, list]:
    """The finished trajectories of a checkpoint: index -> rows (older files hold a list)."""
    runs = saved["runs"]
    if isinstance(runs, list):
        return dict(enumerate(runs))
    return {int(k): v for k, v in runs.items()}


def run_one(path, tols, knots, methods):
    rows = []
    for tol in tols:
        ref = None
        for method in methods:
            for nk in knots:
                t0 = time.perf_counter()
                try:
                    r = optimise_heading(path, tol=tol, n_knots=nk, method=method)
                except PlannerError as exc:
                    rows.append({"tol": tol, "knots": nk, "method": method, "ok": False,
                                 "error": str(exc), "time": time.perf_counter() - t0})
                    continue
                if nk == max(knots):
                    ref = r.initial_cost
                rows.append({"tol": tol, "knots": nk, "method": method, "ok": True,
                             "time": r.wall_time, "cost": r.cost, "initial_cost": r.initial_cost,
                             "violation": r.max_violation})
        for row in rows:
            if row["tol"] == tol and row["ok"]:
                row["ref_cost"] = ref
    return rows


def summarise(runs, tols, knots, methods):
    table = {}
    for method in methods:
        for tol in tols:
            for nk in knots:
                t_norm, t_abs, dec, viol, fails = [], [], [], [], 0
                for traj in runs:
                    rows = [r for r in traj if r["method"] == method and r["tol"] == tol]
                    tmax = max((r["time"] for r in rows), default=np.nan)
                    row = next((r for r in rows if r["knots"] == nk), None)
                    if row is None or not row["ok"] or row.get("ref_cost") is None:
                        fails += 1
                        continue
                    t_norm.append(row["time"] / tmax)
                    t_abs.append(row["time"])
                    dec.append(100.0 * (1.0 - row["cost"] / row["ref_cost"]))
                    viol.append(row["violation"])
                table[(method, tol, nk)] = {
                    "time_norm": float(np.mean(t_norm)) if t_norm else np.nan,
                    "time_s": float(np.mean(t_abs)) if t_abs else np.nan,
                    "cost_decrease_pct": float(np.mean(dec)) if dec else np.nan,
                    "max_violation": float(np.max(viol)) if viol else np.nan,
                    "failures": fails,
                }
    return table


def print_table(table, tols, knots, methods):
    for method in methods:
        for key, label in (("time_norm", "mean normalised computation time (eq. 5.28)"),
                           ("time_s", "mean computation time, s"),
                           ("cost_decrease_pct", "mean angular-acceleration cost decrease, %"),
                           ("max_violation", "largest band violation on the dense check, rad")):
            print(f"\n[{method}] {label}")
            print("tol \\ knots " + "".join(f"{k:>10}" for k in knots))
            for tol in tols:
                vals = "".join(f"{table[(method, tol, k)][key]:>10.3g}" for k in knots)
                print(f"{tol:<12}{vals}")


def plot(table, tols, knots, methods, path: Path) -> None:
    from quadrace_env.plotting import pyplot

    plt = pyplot()
    fig, axes = plt.subplots(len(methods), 2, figsize=(11, 3.6 * len(methods)), squeeze=False)
    for i, method in enumerate(methods):
        for k in knots:
            axes[i, 0].plot(tols, [table[(method, t, k)]["time_norm"] for t in tols], "o-",
                            label=f"{k} knots")
            axes[i, 1].plot(tols, [table[(method, t, k)]["cost_decrease_pct"] for t in tols],
                            "o-", label=f"{k} knots")
        axes[i, 0].set(title=f"{method}: computation time (Fig. 5.15)", xlabel="theta_tol [rad]",
                       ylabel="mean normalised time")
        axes[i, 1].set(title=f"{method}: cost decrease (Fig. 5.16)", xlabel="theta_tol [rad]",
                       ylabel="mean decrease [%]")
        for ax in axes[i]:
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, path, dpi=110)
    plt.close(fig)


#: what the study writes in --out
OUTPUTS = ("runs.json", "summary.json", "heading_knots.png")


def main(argv=None, *, workers: int = 1, address: str | None = None) -> int:
    """Run the study; ``workers``/``address`` as in :func:`quadrace_env.distributed.map_tasks`."""
    ap = ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--trajectories", type=at_least(1), default=3,
                    help="number of random trajectories (1000 = thesis)")
    ap.add_argument("--seed", type=at_least(0), default=0)
    ap.add_argument("--tols", type=positive_float, nargs="+", default=TOLS,
                    help="heading tolerances theta_tol, rad")
    ap.add_argument("--knots", type=at_least(2), nargs="+", default=KNOTS,
                    help="unique knot counts")
    ap.add_argument("--methods", nargs="+", default=["penalty", "qp"], choices=["penalty", "qp"])
    add_run_folder(ap, "outputs/studies/heading_knots", OUTPUTS)
    args = ap.parse_args(argv)
    ckpt = args.out / "runs.json"
    config = {"seed": args.seed, "tols": args.tols, "knots": args.knots, "methods": args.methods}
    runs: dict[int, list] = {}
    saved = resume_checkpoint(ckpt, resume=args.resume, overwrite=args.overwrite,
                              keys=("config", "runs"))
    if saved is not None:
        if saved["config"] != config:
            ap.error(f"{ckpt} was made with other settings {saved['config']}; use another --out")
        runs = load_runs(saved)
    todo = {i: (i, args.seed, args.tols, args.knots, args.methods)
            for i in range(args.trajectories) if i not in runs}
    for i, rows in map_tasks(trajectory, todo, workers=workers, address=address,
                             desc="trajectories", done=args.trajectories - len(todo)):
        runs[i] = rows
        atomic_write_json(ckpt, {"config": config, "runs": {str(k): runs[k] for k in sorted(runs)}})
    runs = [runs[k] for k in sorted(runs)]
    table = summarise(runs, args.tols, args.knots, args.methods)
    print(f"\n{len(runs)} trajectories, seed {args.seed}")
    print_table(table, args.tols, args.knots, args.methods)
    picture = args.out / "heading_knots.png"
    plot(table, args.tols, args.knots, args.methods, picture)
    summary = {f"{m}|{t}|{k}": v for (m, t, k), v in table.items()}
    atomic_write_json(args.out / "summary.json", summary)
    print(f"\nsaved {ckpt}, {args.out / 'summary.json'} and {picture}")
    return 0


if __name__ == "__main__":
    raise SystemExit(report_errors("heading_knots", main))
