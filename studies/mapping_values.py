"""Monte Carlo of the B-spline mapping parameters (thesis 6.2.4, Figures 6.14-6.15).

Random trajectories (waypoints as in 5.3.4; velocity and acceleration boundary conditions each
applied with 50 % chance per end, uniform in eq. 6.12's bounds); stage 1 by the boundary
algorithm, then stage 2 with 5, 10, 15, 20, 25 and 30 unique mapping values and stage 3 with 15.
Prints the mean percentage decrease of the lap time against optimiser iteration (every 10th)
and saves the curves and a plot. Checkpointed atomically per trajectory (``runs.json``, keyed by
trajectory index; ``--resume`` skips those already there, and a start without it over an earlier
run's checkpoint is refused unless ``--overwrite``). Trajectory ``i`` draws from its own
seed, ``SeedSequence(seed).spawn(n)[i]``, so ``python -m studies run mapping_values --workers N``
spreads the trajectories over N processes (Ray) and gives the same numbers.

    python studies/mapping_values.py                       # 3 trajectories
    python studies/mapping_values.py --trajectories 50 --resume   # the thesis's study
"""

from __future__ import annotations

import argparse
from dataclasses import replace

import numpy as np

from planners.context import make_context
from planners.errors import PlannerError
from planners.mapping import boundary_mapping
from planners.planner import PlanOptions
from planners.random_paths import random_planar_waypoints
from planners.stages import boundary_stage, optimise_values
from planners.tau import optimise_tau
from planners.virtual import virtual_conditions
from planners.wsa import centre_waypoints
from quadrace_env.cli import ArgumentParser, add_run_folder, at_least, report_errors
from quadrace_env.course import course_from_dict
from quadrace_env.distributed import map_tasks
from quadrace_env.io import atomic_write_json, resume_checkpoint, save_figure

COUNTS = [5, 10, 15, 20, 25, 30]


def random_course(rng: np.random.Generator):
    wp = random_planar_waypoints(rng)
    start = {"position": wp[0].tolist(), "jerk": [0.0] * 3, "snap": [0.0] * 3}
    finish = {"position": wp[-1].tolist()}
    for table in (start, finish):
        if rng.random() < 0.5:
            table["velocity"] = rng.uniform(-5, 5, 3).tolist()
        if rng.random() < 0.5:
            table["acceleration"] = rng.uniform(-1, 1, 3).tolist()
    # a course without gates carries the boundary conditions; the random waypoints are used as
    # the waypoint set directly (there is nothing for the WSA to correct)
    return course_from_dict({"name": "random", "start": start, "finish": finish}), wp


def one(rng, counts, iters):
    course, wp = random_course(rng)
    opt = PlanOptions(max_iter=iters)
    ws0 = centre_waypoints(course)
    s, e = virtual_conditions(course.start.derivatives), virtual_conditions(course.finish.derivatives)
    path = optimise_tau(wp, s, e).path
    ws = replace(ws0, positions=wp, kinds=("start",) + ("gate",) * (len(wp) - 2) + ("finish",),
                 gate_index=np.full(len(wp), -1), path=path)
    ctx = make_context(course, opt, waypoints=ws)
    lam0, lam1, s1 = boundary_stage(ctx)
    out = {"stage1": s1.lap_time, "stage2": {}, "stage3": None}
    for n in counts:
        values = boundary_mapping(lam0, lam1, n_values=n).values.copy()
        free = np.ones(n, dtype=bool)
        free[[0, -1]] = False
        hist: list = []
        v2, _ = optimise_values(ctx, values, free, "bspline", "interior", history=hist)
        out["stage2"][str(n)] = [s1.lap_time] + hist
        if n == 15:
            h3: list = []
            optimise_values(ctx, v2, np.ones(n, dtype=bool), "bspline", "all", history=h3)
            out["stage3"] = [hist[-1] if hist else s1.lap_time] + h3
    return out


def trajectory(index: int, seed: int, counts, iters) -> dict:
    """Random trajectory ``index`` of the study seeded ``seed``; a planner failure is its result.

    Its seed is child ``index`` of ``SeedSequence(seed)``, independent of the other trajectories.
    """
    try:
        return one(np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(index,))),
                   counts, iters)
    except PlannerError as exc:
        return {"error": str(exc)}


def load_runs(saved) -> dict[int, dict]:
    """The finished trajectories of a checkpoint: index -> result (older files hold a list)."""
    runs = saved["runs"]
    if isinstance(runs, list):
        return dict(enumerate(runs))
    return {int(k): v for k, v in runs.items()}


def pct_curves(runs, key, iters):
    curves = []
    for r in runs:
        seq = r[key] if key == "stage3" else r["stage2"].get(key)
        if not seq:
            continue
        seq = np.array(seq + [seq[-1]] * (iters + 1 - len(seq)))[: iters + 1]
        curves.append(100.0 * (1.0 - seq / seq[0]))
    return np.mean(curves, axis=0) if curves else np.full(iters + 1, np.nan)


#: what the study writes in --out
OUTPUTS = ("runs.json", "summary.json", "mapping_values.png")


def main(argv=None, *, workers: int = 1, address: str | None = None) -> int:
    """Run the study; ``workers``/``address`` as in :func:`quadrace_env.distributed.map_tasks`."""
    ap = ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--trajectories", type=at_least(1), default=3, help="thesis: 50")
    ap.add_argument("--iterations", type=at_least(1), default=100)
    ap.add_argument("--seed", type=at_least(0), default=0)
    add_run_folder(ap, "outputs/studies/mapping_values", OUTPUTS)
    args = ap.parse_args(argv)
    ckpt = args.out / "runs.json"
    runs: dict[int, dict] = {}
    saved = resume_checkpoint(ckpt, resume=args.resume, overwrite=args.overwrite,
                              keys=("seed", "runs"))
    if saved is not None:
        if saved["seed"] != args.seed or saved.get("iterations", args.iterations) != args.iterations:
            ap.error(f"{ckpt} was made with seed {saved['seed']} and iterations "
                     f"{saved.get('iterations')}; use another --out")
        runs = load_runs(saved)
    todo = {i: (i, args.seed, COUNTS, args.iterations)
            for i in range(args.trajectories) if i not in runs}
    for i, result in map_tasks(trajectory, todo, workers=workers, address=address,
                               desc="trajectories", done=args.trajectories - len(todo)):
        runs[i] = result
        atomic_write_json(ckpt, {"seed": args.seed, "iterations": args.iterations,
                                 "runs": {str(k): runs[k] for k in sorted(runs)}})
    runs = [runs[k] for k in sorted(runs)]
    ok = [r for r in runs if "error" not in r]
    print(f"\n{len(ok)} of {len(runs)} trajectories planned (seed {args.seed})")
    print("mean % decrease of lap time, stage 2, by unique mapping values (rows: iteration)")
    curves = {str(n): pct_curves(ok, str(n), args.iterations) for n in COUNTS}
    curves["stage3-15"] = pct_curves(ok, "stage3", args.iterations)
    print(f"{'iter':>5}" + "".join(f"{k:>11}" for k in curves))
    for it in range(0, args.iterations + 1, 10):
        print(f"{it:>5}" + "".join(f"{c[it]:>11.2f}" for c in curves.values()))
    atomic_write_json(args.out / "summary.json", {k: v.tolist() for k, v in curves.items()})
    from quadrace_env.plotting import pyplot

    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(12, 4))
    for n in COUNTS:
        axes[0].plot(curves[str(n)], label=f"{n} values")
    axes[0].set(title="stage 2 (Fig. 6.14)", xlabel="iteration", ylabel="mean decrease [%]")
    axes[1].plot(curves["stage3-15"], label="15 values")
    axes[1].set(title="stage 3 (Fig. 6.15)", xlabel="iteration", ylabel="mean decrease [%]")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    save_figure(fig, args.out / "mapping_values.png", dpi=110)
    plt.close(fig)
    print(f"saved {ckpt}, {args.out / 'summary.json'} and {args.out / 'mapping_values.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(report_errors("mapping_values", main))
