"""Command line of the planners.

``python -m planners plan --course NAME_OR_FILE --layout standard|cross|h-shape
--heading fixed|velocity|optimised [--heading-tol-deg 15] [--method bspline|polynomial|heuristic|direct]
[--max-speed V] [--max-accel A] [--time-budget S] [--quiet] --out traj.npz``

writes the trajectory ``.npz`` (see :mod:`quadrace_env.trajectory`) atomically (an existing file
is replaced whole, or kept when the write fails) and prints one JSON line: lap time, planning
wall time, min/max rotor thrust, gates passed, stage times, whether every stage's solver
converged, and the file written (``out``). While it runs, one progress line per stage goes to
stderr (``--quiet`` silences them). A failed plan (including one past ``--time-budget``) exits with
status 1 and a message naming the gate, obstacle, constraint or stage, and writes no file.

``python -m planners animate INPUT [INPUT ...] [--course NAME_OR_FILE] [--states speed,thrusts,...]
[--camera static|follow] [--speed 1.0] [--fps 10] [--frames N] [--time T] --out FILE.gif|mp4|png``

plays planner trajectories, flight logs and recorded env episodes back in 3-D with synchronised
state plots (:mod:`planners.analyser`, thesis 8.4).

``python -m planners references [--out quadrace_env/data/references] [--only NAME ...]``

plans, re-checks at 1 kHz and saves the shipped default references (:mod:`planners.references`);
it resumes, keeping the valid files already there unless ``--refresh``.

``python -m planners sr-examples [--rrt-seeds 20]`` runs the sub-Riemannian examples of thesis
3.5.1, 3.6 and ch. 4 (:mod:`planners.sr_examples`) and prints one JSON line each.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from planners.errors import PlannerError
from planners.planner import PlanOptions, plan
from quadrace_env.cli import (
    ArgumentParser,
    at_least,
    os_error_message,
    output_dir,
    output_dir_for,
    output_file,
    positive_float,
    report_errors,
)
from quadrace_env.course import CourseError, load_course
from quadrace_env.vehicle import LAYOUT_NAMES, load_vehicle


def _heading_tol_rad(args: argparse.Namespace) -> float:
    """``--heading-tol-deg`` in rad, checked in the degrees it was given in."""
    deg = args.heading_tol_deg
    if not (np.isfinite(deg) and 0.0 < deg <= 180.0):
        raise ValueError(f"--heading-tol-deg must be in (0, 180] degrees (got {deg:g})")
    if args.method == "direct" and args.heading == "optimised" and not deg < 90.0:
        raise ValueError(f"--method direct --heading optimised needs --heading-tol-deg < 90 "
                         f"degrees (got {deg:g}); use --method bspline for wider cones")
    return float(np.deg2rad(deg))


def _progress(line: str) -> None:
    """A stage's progress line, on stderr (stdout keeps the one JSON line)."""
    print(f"plan: {line}", file=sys.stderr, flush=True)


def _plan_command(args: argparse.Namespace) -> int:
    try:
        heading_tol = _heading_tol_rad(args)
        course = load_course(args.course)
        kw = dict(layout=args.layout, heading=args.heading,
                  heading_tol=heading_tol, method=args.method,
                  max_speed=args.max_speed, max_accel=args.max_accel,
                  thrust_max=args.thrust_limit)
        if args.solver:
            kw["solver"] = args.solver
        if args.n_values:
            kw["n_values"] = args.n_values
        if args.mapping_grade is not None:
            kw["mapping_grade"] = args.mapping_grade
        if args.min_planar_speed is not None:
            kw["min_planar_speed"] = args.min_planar_speed
        if args.time_budget is not None:
            kw["time_budget"] = args.time_budget
        if args.path_variables is not None:
            kw["path_variables"] = args.path_variables
        options = PlanOptions.thesis(**kw) if args.thesis else PlanOptions(**kw)
        result = plan(course, options, progress=None if args.quiet else _progress)
    except (CourseError, PlannerError, ValueError) as exc:
        print(f"plan failed: {exc}", file=sys.stderr)
        return 1
    traj = result.trajectory
    thr = result.check.thrusts
    pts = traj.evaluate(np.linspace(0.0, traj.duration, int(traj.duration * 1000) + 2)).pos
    gates = course.passages(pts).count
    meta = {"course": course.name, "layout": args.layout, "heading": args.heading,
            "method": args.method, "lap_time": result.lap_time}
    try:
        traj.save(args.out, meta=meta)  # atomic: the old file or the whole new one
    except OSError as exc:
        print(f"plan failed: {os_error_message(exc)}; the plan is lost, and any earlier file "
              "there is kept", file=sys.stderr)
        return 1
    line = {
        "lap_time_s": round(result.lap_time, 4),
        "planning_wall_time_s": round(result.wall_time, 3),
        "min_rotor_thrust_N": round(float(np.nanmin(thr)), 4),
        "max_rotor_thrust_N": round(float(np.nanmax(thr)), 4),
        "gates_passed": gates,
        "gates_total": len(course.gates),
        "stage_times_s": {f"{i + 1}:{s.name}": round(s.lap_time, 4)
                          for i, s in enumerate(result.stages)},
        "converged": result.converged,
        "unconverged_stages": [f"{i + 1}:{s.name}" for i, s in enumerate(result.stages)
                               if not s.converged],
        "out": str(args.out),
    }
    print(json.dumps(line))
    return 0


def _optimal_command(args: argparse.Namespace) -> int:
    import io

    from planners.optimal import solve_multistart
    from quadrace_env.io import atomic_write_bytes

    try:
        course = load_course(args.course)
        warm = None
        if args.warm_start:
            from quadrace_env.trajectory import load_trajectory

            warm = load_trajectory(args.warm_start)
        vehicle = load_vehicle(args.layout)
        if args.thrust_limit is not None:
            vehicle = vehicle.with_rotor_limit(args.thrust_limit, "--thrust-limit")
        res = solve_multistart(course, layout=args.layout, heading=args.heading,
                               vehicle=vehicle, warm_start=warm, nodes_per_segment=args.nodes,
                               ground=args.ground, max_rate=args.max_rate,
                               heading_tol_deg=args.heading_tol_deg,
                               warm_stretch=args.warm_stretch,
                               initial_yaws_deg=tuple(args.starts or (
                                   (0.0,) if args.heading == "velocity"
                                   else (0.0, 90.0, 180.0, 270.0))))
    except (CourseError, PlannerError, ValueError) as exc:
        print(f"optimal failed: {exc}", file=sys.stderr)
        return 1
    line = {"lap_time_s": None if not np.isfinite(res.lap_time) else round(res.lap_time, 4),
            "point_mass_lap_time_s": round(res.point_mass_lap_time, 4),
            "status": res.status, "iterations": res.iterations,
            "wall_time_s": round(res.wall_time, 3),
            "warm_start_time_s": round(res.warm_start_time, 3),
            "solve_time_s": round(res.solve_time, 3), "check": res.check}
    if res.status != "verified":
        print(json.dumps(line))
        print(f"optimal failed: solver status {res.status}; no file written", file=sys.stderr)
        return 1
    thr = np.vstack([res.thrusts, res.thrusts[-1:]])  # hold the last interval's thrust
    buf = io.BytesIO()
    np.savez_compressed(buf, t=res.t, pos=res.pos, vel=res.vel, thrusts=thr, quat=res.quat,
                        R=res.rotation, omega=res.omega,
                        meta=np.array(json.dumps({"course": course.name, "layout": args.layout,
                                                  "heading": args.heading,
                                                  "thrust_limit": args.thrust_limit, **line})))
    try:
        atomic_write_bytes(args.out, buf.getvalue())
    except OSError as exc:
        print(f"optimal failed: {os_error_message(exc)}; any earlier file there is kept",
              file=sys.stderr)
        return 1
    line["out"] = str(args.out)
    print(json.dumps(line))
    return 0


def _demo_command(args: argparse.Namespace) -> int:
    from planners.references import shipped_reference
    from quadrace_env.io import atomic_path
    from quadrace_env.plotting import plot_plan

    course = load_course(args.course)
    traj = None if args.replan else shipped_reference(course, args.layout, "fixed")
    shipped = traj is not None
    if shipped:
        meta = traj.meta
        print(f"{course.name} ({args.layout} layout, fixed heading), the shipped reference "
              f"(quadrace_env/data/references, made by `python -m planners references`): lap "
              f"time {traj.duration:.2f} s (thesis Table 8.2: 15.18 / 15.00 / 15.08 s)")
        print("its stages: " + ", ".join(f"{k.split(':', 1)[1]} {v:.2f} s"
                                         for k, v in meta.get("stages", {}).items()))
        waypoints = None
    else:
        result = plan(course, PlanOptions(layout=args.layout))
        traj = result.trajectory
        print(f"planned {course.name} ({args.layout} layout, fixed heading): lap time "
              f"{result.lap_time:.2f} s (thesis Table 8.2: 15.18 / 15.00 / 15.08 s) in "
              f"{result.wall_time:.1f} s of planning")
        print("stages: " + ", ".join(f"{st.name} {st.lap_time:.2f} s" for st in result.stages))
        waypoints = result.waypoints.positions
    s = traj.sample(1e-3)
    gates = course.passages(s["pos"]).count
    print(f"1 kHz re-check: rotor thrusts {np.nanmin(s['thrusts']):.2f}..."
          f"{np.nanmax(s['thrusts']):.3f} N (limits 0..12 N), gates passed {gates}/"
          f"{len(course.gates)}, collision free: {not course.in_collision(s['pos']).any()}")
    out = Path(args.out)
    traj.save(out / "plan.npz", meta={"course": course.name})
    pic = out / "plan.png"
    with atomic_path(pic) as tmp:
        plot_plan(course, s["t"], s["pos"], s["thrusts"], tmp,
                  title=f"{course.name}: T = {traj.duration:.2f} s", waypoints=waypoints)
    print(f"saved {out / 'plan.npz'} and {pic}")
    if shipped:
        print("(`python -m planners demo --replan` plans it here instead, and with method direct)")
        return 0
    try:  # beyond the thesis: path and timing optimised together (needs CasADi)
        fast = plan(course, PlanOptions(layout=args.layout, method="direct"))
    except PlannerError as exc:
        print(f"method direct: {exc}")
        return 0
    fast.trajectory.save(out / "plan_direct.npz", meta={"course": course.name,
                                                        "method": "direct"})
    print(f"method direct (path and timing optimised together): lap time {fast.lap_time:.2f} s "
          f"in {fast.wall_time:.1f} s of planning, rotor thrusts {np.nanmin(fast.check.thrusts):.2f}"
          f"...{np.nanmax(fast.check.thrusts):.3f} N at 1 kHz; saved {out / 'plan_direct.npz'}")
    return 0


def _references_command(args: argparse.Namespace) -> int:
    from planners.references import make_references

    manifest = make_references(args.out, only=tuple(args.only or ()), refresh=args.refresh)
    bad = [k for k, v in manifest["references"].items() if not v["check"]["passed"]]
    if bad:
        print(f"references failed their 1 kHz re-check: {bad}", file=sys.stderr)
        return 1
    return 0


def _bank_command(args: argparse.Namespace) -> int:
    from planners.bank import build_bank
    from quadrace_env.procedural import parse_course_kwargs, parse_seed_range

    seeds = parse_seed_range(args.seeds)
    kwargs = parse_course_kwargs(args.course_kwargs)
    extra = parse_course_kwargs(args.plan_options, option="--plan-options")
    try:
        options = PlanOptions(layout=args.layout, heading=args.heading, **extra)
    except TypeError as exc:
        raise ValueError(f"--plan-options {args.plan_options!r}: {exc}; give PlanOptions "
                         "fields, as Track-v0's plan_options") from None
    root = args.out
    print(f"bank: {len(seeds)} course seeds {seeds.start}-{seeds.stop - 1}, course kwargs "
          f"{kwargs}, {args.layout}/{args.heading}, in {root or 'the plan cache'}", flush=True)
    counts = build_bank(seeds, course_kwargs=kwargs, options=options, root=root,
                        log=lambda line: print(line, flush=True))
    print(f"bank: {counts['planned']} planned, {counts['skipped']} banked already")
    return 0


def _animate_command(args: argparse.Namespace) -> int:
    from planners.analyser import AnalyserError, animate, load_track, writer_for
    from quadrace_env.io import atomic_path

    try:
        writer_for(args.out)  # the suffix and encoder, named as given (not the temporary's)
        tracks = [load_track(p) for p in args.inputs]
        if args.time is not None:  # a snapshot outside the input was drawn at its end, silently
            span = float(tracks[0].t[-1] - tracks[0].t[0])
            if args.out.suffix.lower() != ".png":
                raise ValueError("--time picks the instant of a .png snapshot; give --out "
                                 "FILE.png, or leave --time out to animate the whole input")
            if not 0.0 <= args.time <= span:
                raise ValueError(f"--time {args.time:g} s is outside the first input "
                                 f"({args.inputs[0]}: 0 to {span:.4g} s)")
        states = tuple(s for s in args.states.split(",") if s) if args.states else ()
        with atomic_path(args.out) as tmp:  # the encoder writes a temporary file (same suffix)
            summary = animate(tracks, tmp, course=args.course, states=states,
                              camera=args.camera, speed=args.speed, fps=args.fps,
                              frames=args.frames, time=args.time, dpi=args.dpi)
    except (AnalyserError, CourseError, ValueError) as exc:
        print(f"animate failed: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:
        print(f"animate failed: {os_error_message(exc)}; any earlier file there is kept",
              file=sys.stderr)
        return 1
    summary["out"] = str(args.out)
    print(json.dumps(summary))
    return 0


def finite_float(text: str) -> float:
    """An option's type: a finite number of either sign (a position, an angle, an instant)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number (got {text!r})") from None
    if not np.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number (got {text})")
    return value


def main(argv: list[str] | None = None) -> int:
    """Entry point."""
    ap = ArgumentParser(prog="python -m planners", description=__doc__,
                        formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="command", required=True)
    p = sub.add_parser("plan", help="plan a minimum-time trajectory through a course")
    p.add_argument("--course", required=True, help="shipped course name or TOML file")
    p.add_argument("--layout", default="standard", choices=LAYOUT_NAMES)
    p.add_argument("--heading", default="fixed", choices=["fixed", "velocity", "optimised"])
    p.add_argument("--heading-tol-deg", type=float, default=15.0)
    p.add_argument("--method", default="bspline",
                   choices=["bspline", "polynomial", "heuristic", "direct"])
    p.add_argument("--solver", choices=["slsqp", "penalty"], default=None)
    p.add_argument("--n-values", type=at_least(2), default=None, help="number of mapping values")
    p.add_argument("--mapping-grade", type=float, default=None,
                   help="B-spline mapping knots u^G towards the start (1: uniform; default 2 "
                        "for --heading velocity, else 1)")
    p.add_argument("--min-planar-speed", type=float, default=None,
                   help="--method direct --heading optimised|velocity: least planar speed along "
                        "the heading, m/s (default 0.5)")
    p.add_argument("--max-speed", type=float, default=None, help="m/s")
    p.add_argument("--max-accel", type=float, default=None, help="m/s^2")
    p.add_argument("--thrust-limit", type=float, default=None,
                   help="plan with a rotor limit below the vehicle's (N)")
    p.add_argument("--thesis", action="store_true",
                   help="the thesis's pipeline (penalty cost, 12 values, no path stage)")
    p.add_argument("--path-variables", choices=["tau", "coefficients"], default=None,
                   help="what the path stage moves: the waypoint parameters (tau, default) or "
                        "the path's B-spline coefficients (exact derivatives, IPOPT; faster "
                        "laps, 2-10x the wall time)")
    p.add_argument("--time-budget", type=positive_float, default=None,
                   help="seconds the plan may take (default 900); past it the plan fails "
                        "naming the stage")
    p.add_argument("--quiet", action="store_true",
                   help="no progress line per stage on stderr")
    p.add_argument("--out", required=True, type=output_file(".npz file"), help="output .npz")
    o = sub.add_parser("optimal", help="time-optimal lap over the full model (needs casadi)")
    o.add_argument("--course", required=True)
    o.add_argument("--layout", default="standard", choices=LAYOUT_NAMES)
    o.add_argument("--heading", default="free", choices=["free", "fixed", "velocity"],
                   help="velocity: within --heading-tol-deg of the planar velocity's direction")
    o.add_argument("--heading-tol-deg", type=float, default=0.0,
                   help="velocity heading's tolerance, deg (0 = exactly along the velocity)")
    o.add_argument("--warm-stretch", type=float, default=None,
                   help="fly the warm start this many times slower (default 1.6 for velocity)")
    o.add_argument("--nodes", type=at_least(1), default=20,
                   help="shooting intervals between gates")
    o.add_argument("--warm-start", default=None, help="planner .npz (default: plan one)")
    o.add_argument("--ground", type=finite_float, default=None, help="x3 <= ground (NED), m")
    o.add_argument("--max-rate", type=positive_float, default=None, help="body-rate bound, rad/s")
    o.add_argument("--thrust-limit", type=positive_float, default=None,
                   help="each rotor limited to this, N (default the vehicle's). Race-v0's "
                        "thrust_share caps the collective alone: its point-mass lap is this "
                        "run's point_mass_lap_time_s with limit = share x thrust_max")
    o.add_argument("--starts", type=finite_float, nargs="+", default=None,
                   help="initial headings (deg) of the multi-start; the best verified wins "
                        "(default 0 90 180 270; 0 for the velocity heading)")
    o.add_argument("--out", required=True, type=output_file(".npz file"))
    d = sub.add_parser("demo", help="plan a thesis course, re-check it, save a picture")
    d.add_argument("--course", default="thesis-8.1")
    d.add_argument("--layout", default="standard", choices=LAYOUT_NAMES)
    d.add_argument("--out", default="outputs/demo", help="output folder",
                   type=output_dir_for("plan.npz", "plan.png", "plan_direct.npz"))
    d.add_argument("--replan", action="store_true",
                   help="plan here (bspline and direct) instead of showing the shipped reference")
    rf = sub.add_parser("references", help="plan, re-check and save the shipped default "
                        "references (Track-v0's and the racer's teacher's)")
    rf.add_argument("--out", default="quadrace_env/data/references", type=output_dir,
                    help="output folder")
    rf.add_argument("--only", nargs="+", default=None,
                    help="names (course-layout-heading) or prefixes to (re-)make")
    rf.add_argument("--refresh", action="store_true",
                    help="re-plan files that exist (default: keep valid ones, so it resumes)")
    bk = sub.add_parser("bank", help="pre-plan the references of procedural course seeds "
                        "(Track-v0 course='random'); resumes: banked seeds are skipped")
    bk.add_argument("--seeds", default="0-999", help="course seeds FIRST-LAST (default 0-999)")
    bk.add_argument("--course-kwargs", default=None,
                    help="JSON object of random_course kwargs (gates, obstacles, "
                         "hairpin_chance, max_tilt_deg), as the env's course_kwargs")
    bk.add_argument("--layout", default="standard", choices=LAYOUT_NAMES)
    bk.add_argument("--heading", default="fixed", choices=["fixed", "velocity", "optimised"])
    bk.add_argument("--plan-options", default=None,
                    help="JSON object of PlanOptions fields, as Track-v0's plan_options (the "
                         "bank is shared only with envs planning with the same options)")
    bk.add_argument("--out", default=None, type=output_dir,
                    help="bank folder (default: the plan cache, $QUADRACE_CACHE)")
    r = sub.add_parser("reproduce", help="Table 8.2, Figure 8.10, 8.3 and the chapter-6 stages")
    r.add_argument("--quick", action="store_true", help="one case per table")
    r.add_argument("--out", default="outputs/reproduce", help="output folder",
                   type=output_dir_for("reproduce.json", "thesis-8.1_plan.png",
                                       "thesis-8.1_states.png"))
    a = sub.add_parser("animate", help="Quadrotor Trajectory Analyser (8.4): 3-D playback + "
                       "state plots to GIF/MP4/PNG")
    a.add_argument("inputs", nargs="+", help="planner .npz, flight log .npz or positions .npz; "
                   "several overlay")
    a.add_argument("--course", default=None, help="course name or TOML (default: the input's)")
    a.add_argument("--states", default="speed,thrusts,attitude",
                   help="comma list of thrusts, attitude, position, velocity, acceleration, "
                   "speed, tracking_error (empty for none)")
    a.add_argument("--camera", default="static", choices=["static", "follow"])
    a.add_argument("--speed", type=positive_float, default=1.0, help="playback speed")
    a.add_argument("--fps", type=positive_float, default=10.0)
    a.add_argument("--frames", type=at_least(1), default=None, help="cap on the number of frames")
    a.add_argument("--time", type=finite_float, default=None,
                   help="instant of a .png snapshot, s from the first input's start")
    a.add_argument("--dpi", type=at_least(1), default=72)
    a.add_argument("--out", required=True, type=output_file(".gif, .mp4 or .png file"),
                   help="FILE.gif, FILE.mp4 or FILE.png")
    sr = sub.add_parser("sr-examples", help="sub-Riemannian curves and RRT examples (ch. 3, 4)")
    sr.add_argument("--rrt-seeds", type=at_least(1), default=20,
                    help="RRT runs per example (>= 1)")
    sr.add_argument("--seed", type=at_least(0), default=0, help="first RRT seed (>= 0)")
    args = ap.parse_args(argv)
    if args.command == "sr-examples":
        from planners.sr_examples import main as sr_main

        return sr_main(args)
    if args.command == "animate":
        return _animate_command(args)
    if args.command == "reproduce":
        from planners.reproduce import main as reproduce_main

        return report_errors("reproduce", reproduce_main, args)
    if args.command == "plan":
        return _plan_command(args)
    if args.command == "demo":
        return report_errors("demo", _demo_command, args)
    if args.command == "references":
        return report_errors("references", _references_command, args)
    if args.command == "optimal":
        return _optimal_command(args)
    if args.command == "bank":
        return report_errors("bank", _bank_command, args)
    return 2  # pragma: no cover


if __name__ == "__main__":
    sys.exit(main())
