"""Reproductions of the thesis's planning results, each printed next to the thesis's numbers.

``python -m planners reproduce [--quick] [--out DIR]``:

* Table 8.2 — 3 layouts x fixed / velocity / optimised (15 deg) heading on thesis-8.1;
* Figure 8.10 — lap time against the heading tolerance (5 ... 180 deg), standard layout;
* 8.3 — thesis-8.1 with ``||v|| <= 3 m/s`` and ``||a|| <= 1.5 m/s^2``;
* chapter 6 — the three interior-mapping methods' stage times on thesis-6.2 with the thesis's
  settings (12 values, penalty cost), and the toolkit's default pipeline;
* the time-optimal bound (full model, free heading; needs ``casadi``) per layout and for
  thesis-6.2, with our lap time's ratio to it and both wall times;
* beyond the thesis, ``method="direct"`` (:mod:`planners.direct`) for the fixed-heading rows,
  8.3 and thesis-6.2, and (full run only) the optimised-heading rows with a heading spline
  and the velocity-heading rows (the heading the planar velocity's angle inside the NLP),
  each from its ``bspline`` optimised-heading plan through a continuation in the yaw inertia
  (``plan`` plans it; its wall time counts it).

Every row has our lap time, our planning wall time and the thesis's lap time; ``--quick`` runs
a subset (one case per table). Results go to ``DIR/reproduce.json`` and figures to ``DIR``.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from planners.errors import PlannerError
from planners.planner import PlanOptions, plan
from quadrace_env.course import load_course
from quadrace_env.io import atomic_write_json, save_figure

TABLE_8_2 = {
    ("standard", "fixed"): 15.18, ("cross", "fixed"): 15.00, ("h-shape", "fixed"): 15.08,
    ("standard", "velocity"): 24.03, ("cross", "velocity"): 24.07, ("h-shape", "velocity"): 24.55,
    ("standard", "optimised"): 19.55, ("cross", "optimised"): 19.23,
    ("h-shape", "optimised"): 19.50,
}
STAGES_6_2 = {"heuristic": (18.50, 16.20, 12.65), "polynomial": (18.50, 13.09, 12.32),
              "bspline": (18.75, 12.81, 11.61)}
TOLS_8_10 = [5, 10, 15, 20, 25, 30, 35, 40, 45, 50, 60, 70, 80, 90, 120, 150, 180]


def _run(course_name: str, options: PlanOptions) -> dict:
    t0 = time.perf_counter()
    try:
        r = plan(load_course(course_name), options)
    except PlannerError as exc:
        return {"ok": False, "error": str(exc), "wall_time_s": time.perf_counter() - t0}
    s = r.check
    return {"ok": True, "lap_time_s": round(r.lap_time, 3), "wall_time_s": round(r.wall_time, 2),
            "max_thrust_N": round(float(np.nanmax(s.thrusts)), 4),
            "min_thrust_N": round(float(np.nanmin(s.thrusts)), 4),
            "stages": [(st.name, round(st.lap_time, 3)) for st in r.stages], "_result": r}


def _optimal(course_name: str, layout: str, warm) -> dict:
    """Time-optimal bound (free heading) warm-started by a planner result, or why not."""
    try:
        from planners.optimal import solve_time_optimal

        r = solve_time_optimal(load_course(course_name), layout=layout,
                               warm_start=warm.trajectory)
    except PlannerError as exc:
        return {"ok": False, "error": str(exc)}
    return {"ok": r.status == "verified", "status": r.status, "lap_time_s": round(r.lap_time, 3),
            "point_mass_lap_time_s": round(r.point_mass_lap_time, 3),
            "wall_time_s": round(r.solve_time, 2), "iterations": r.iterations}


def _row(label: str, ours: dict, thesis: float | None, opt: dict | None = None) -> str:
    if not ours["ok"]:
        return f"{label:<34} FAILED: {ours['error']}"
    th = f"{thesis:>8.2f}" if thesis is not None else f"{'-':>8}"
    ratio = f"{ours['lap_time_s'] / thesis:>7.3f}" if thesis else f"{'-':>7}"
    if opt and opt.get("ok"):
        o = (f"{opt['lap_time_s']:>8.2f}{ours['lap_time_s'] / opt['lap_time_s']:>7.3f}"
             f"{opt['wall_time_s']:>9.1f}")
    else:
        o = f"{'-':>8}{'-':>7}{'-':>9}"
    return (f"{label:<34}{ours['lap_time_s']:>8.2f}{th}{ratio}{ours['wall_time_s']:>9.1f}"
            f"{ours['max_thrust_N']:>9.3f}{o}")


HEADER = (f"{'case':<34}{'ours s':>8}{'thesis':>8}{'ratio':>7}{'wall s':>9}{'max f N':>9}"
          f"{'opt s':>8}{'T/opt':>7}{'opt wall':>9}")


def reproduce(out: Path, quick: bool = False) -> dict:
    """Run the reproductions, print the tables, save JSON and figures."""
    results: dict = {}
    print("Table 8.2: thesis-8.1 lap times; 'opt s' is the full-model time-optimal lap with free "
          "heading (a bound for every heading policy) of that layout")
    print(HEADER)
    cases = [("standard", "fixed")] if quick else list(TABLE_8_2)
    optimal: dict = {}
    for layout, heading in cases:
        r = _run("thesis-8.1", PlanOptions(layout=layout, heading=heading))
        results[f"8.2|{layout}|{heading}"] = r
        if layout not in optimal and r["ok"]:
            optimal[layout] = _optimal("thesis-8.1", layout, r["_result"])
            results[f"8.2|{layout}|optimal"] = optimal[layout]
        print(_row(f"{layout}, {heading}", r, TABLE_8_2[(layout, heading)],
                   optimal.get(layout)), flush=True)
    # beyond the thesis: path and timing optimised together (fixed heading)
    for layout in (["standard"] if quick else ["standard", "cross", "h-shape"]):
        r = _run("thesis-8.1", PlanOptions(layout=layout, method="direct"))
        results[f"8.2|{layout}|fixed|direct"] = r
        print(_row(f"{layout}, fixed, method direct", r, TABLE_8_2[(layout, "fixed")],
                   optimal.get(layout)), flush=True)
    if not quick:  # the optimised (15-deg) rows, heading spline optimised with the path
        for layout in ("standard", "cross", "h-shape"):
            r = _run("thesis-8.1", PlanOptions(layout=layout, method="direct",
                                               heading="optimised"))
            results[f"8.2|{layout}|optimised|direct"] = r
            print(_row(f"{layout}, optimised, direct", r, TABLE_8_2[(layout, "optimised")],
                       optimal.get(layout)), flush=True)
        for layout in ("standard", "cross", "h-shape"):  # the exact velocity heading: from
            # the bspline optimised-heading plan, continued in the yaw inertia (_plan_direct)
            r = _run("thesis-8.1", PlanOptions(layout=layout, method="direct",
                                               heading="velocity"))
            results[f"8.2|{layout}|velocity|direct"] = r
            print(_row(f"{layout}, velocity, direct", r, TABLE_8_2[(layout, "velocity")],
                       optimal.get(layout)), flush=True)

    print("\nFigure 8.10: lap time against the heading tolerance (standard layout)")
    print(HEADER)
    for tol in ([15, 90] if quick else TOLS_8_10):
        r = _run("thesis-8.1", PlanOptions(heading="optimised", heading_tol=float(np.deg2rad(tol))))
        results[f"8.10|{tol}"] = r
        print(_row(f"theta_tol = {tol} deg", r, 19.55 if tol == 15 else None), flush=True)

    print("\n8.3: thesis-8.1, fixed heading, ||v|| <= 3 m/s, ||a|| <= 1.5 m/s^2")
    print(HEADER)
    r = _run("thesis-8.1", PlanOptions(max_speed=3.0, max_accel=1.5))
    results["8.3"] = r
    print(_row("speed/acceleration limited", r, None), flush=True)
    r = _run("thesis-8.1", PlanOptions(max_speed=3.0, max_accel=1.5, method="direct"))
    results["8.3|direct"] = r
    print(_row("speed/acceleration limited, direct", r, None), flush=True)

    print("\nChapter 6: stage lap times on thesis-6.2 (thesis settings: 12 values, penalty cost)")
    print(f"{'method':<34}{'stage 1':>9}{'stage 2':>9}{'stage 3':>9}   thesis         {'wall s':>7}")
    for method in (["bspline"] if quick else ["heuristic", "polynomial", "bspline"]):
        r = _run("thesis-6.2", PlanOptions.thesis(method=method))
        results[f"6.2|thesis|{method}"] = r
        if r["ok"]:
            st = [t for _, t in r["stages"]][:3]
            th = "/".join(f"{x:.2f}" for x in STAGES_6_2[method])
            print(f"{method:<34}" + "".join(f"{x:>9.2f}" for x in st)
                  + f"   {th:<15}{r['wall_time_s']:>7.1f}", flush=True)
        else:
            print(f"{method:<34} FAILED: {r['error']}")
    r = _run("thesis-6.2", PlanOptions())
    results["6.2|default"] = r
    opt62 = _optimal("thesis-6.2", "standard", r["_result"]) if r["ok"] else None
    results["6.2|optimal"] = opt62
    print(HEADER)
    print(_row("thesis-6.2, toolkit default", r, 11.61, opt62), flush=True)
    r = _run("thesis-6.2", PlanOptions(method="direct"))
    results["6.2|direct"] = r
    print(_row("thesis-6.2, method direct", r, 11.61, opt62), flush=True)

    out.mkdir(parents=True, exist_ok=True)
    best = results.get("8.2|standard|fixed")
    if best and best["ok"]:
        figures(best["_result"], out)
    clean = {k: {kk: vv for kk, vv in v.items() if not kk.startswith("_")}
             for k, v in results.items() if v is not None}
    atomic_write_json(out / "reproduce.json", clean)
    print(f"\nsaved {out / 'reproduce.json'} and figures in {out}")
    return clean


def figures(result, out: Path) -> None:
    """Save ``thesis-8.1_plan.png`` and ``thesis-8.1_states.png`` of a plan in ``out``.

    ``result`` is a planner result (``trajectory``, ``lap_time``, ``mapping``, ``waypoints``);
    public so the pictures can be made (and their atomic saving tested) without planning.
    """
    from quadrace_env.plotting import plot_plan, pyplot

    traj = result.trajectory
    s = traj.sample(1e-3)
    plot_plan(traj.course, s["t"], s["pos"], s["thrusts"], out / "thesis-8.1_plan.png",
              title=f"thesis-8.1 standard fixed: T = {result.lap_time:.2f} s",
              waypoints=result.waypoints.positions)
    plt = pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(14, 3.8))
    tau = np.linspace(0, 1, 1001)
    axes[0].plot(tau, result.mapping.spline(tau))
    axes[0].set(xlabel="tau", ylabel="lambda = dt/dtau", title="mapping function")
    axes[1].plot(s["t"], np.linalg.norm(s["vel"], axis=1), label="|v|")
    axes[1].plot(s["t"], np.linalg.norm(s["acc"], axis=1), label="|a|")
    axes[1].set(xlabel="t [s]", title="speed and acceleration")
    axes[1].legend()
    for i, lab in enumerate(("x1", "x2", "x3")):
        axes[2].plot(s["t"], s["pos"][:, i], label=lab)
    axes[2].set(xlabel="t [s]", ylabel="m", title="position (NED)")
    axes[2].legend()
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    try:
        save_figure(fig, out / "thesis-8.1_states.png", dpi=110)  # atomic, as every output
    finally:
        plt.close(fig)


def main(args) -> int:
    """CLI hook."""
    reproduce(Path(args.out), quick=args.quick)
    return 0

