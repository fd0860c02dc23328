"""Command line of the controllers.

``python -m controllers evaluate --course NAME_OR_FILE --controller se3|leso|se3i
--disturbance none|square|sine|wind|dryden [--wind-speed MEAN_M_S] [--seed N] [--plot FILE.png]
[--log FLIGHT.npz]
[--layout L] [--heading H] [--plan-thrust-limit F] [--position-noise M] [--latency S]
--out result.json``

plans (or loads from the cache) the reference — fixed heading, B-spline mapping, standard
layout unless told otherwise; ``--plan-thrust-limit F`` plans with rotor limit ``F < 12 N`` so
the controller keeps authority to reject disturbances — flies it and writes the metrics
(every output replaced atomically; the printed JSON line names the files written, under
``out``, ``log`` and ``plot``): ``rms_pos_error``, ``max_pos_error`` (m),
``rms_pos_error_axes``, ``max_pos_error_axes``, ``max_vel_error``, ``rms_estimate_error`` (null
for se3), ``saturation_fraction``, ``gates_passed``, ``crashed``, plus the lap time and
settings.

``--course random --course-seeds A-B [--course-kwargs JSON]`` flies each procedural course
(:func:`quadrace_env.random_course.random_course`; its reference from the reference bank, the plan
cache that ``python -m planners bank`` fills) and writes ``{"courses": [one result per seed],
...}`` with the medians over the courses of ``rms_pos_error`` and ``max_pos_error`` and the
number crashed (``--log`` and ``--plot`` take one course: ``--course-seeds A-A``).

``python -m controllers reproduce [--out DIR]`` runs both controllers under the three thesis
disturbances on thesis-6.2 and prints the table.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from controllers.evaluation import evaluate, json_value, plot_log
from controllers.reproduce import OUTPUTS as REPRODUCE_OUTPUTS
from controllers.reproduce import REFERENCE_COURSE
from controllers.tracking import CONTROLLER_NAMES, make_controller

# The reference comes through the core's named entry point (quadrace_env.registration:
# planned_reference, the planners' plan cache), so the controllers import no planner module.
from quadrace_env.cli import (
    ArgumentParser,
    at_least,
    os_error_message,
    output_dir_for,
    output_file,
    positive_float,
    report_errors,
)
from quadrace_env.course import Course, CourseError, load_course
from quadrace_env.disturbances import DISTURBANCE_NAMES, make_disturbance
from quadrace_env.io import atomic_path, atomic_write_json
from quadrace_env.registration import planned_reference
from quadrace_env.simulate import simulate, tracking_metrics
from quadrace_env.vehicle import LAYOUT_NAMES, load_vehicle


def _demo(args: argparse.Namespace) -> int:
    from quadrace_env.plotting import draw_course, pyplot
    from quadrace_env.trajectory import load_trajectory

    course = load_course(args.course)
    # a --plan that is missing or unreadable is an error naming it (ValueError), never
    # silently replaced by the cached plan
    if args.plan is None:
        ref = planned_reference(course)
    else:
        try:
            ref = load_trajectory(args.plan)
        except ValueError as exc:
            raise ValueError(f"--plan: {exc} (leave --plan out to fly the cached plan)") from None
        planned_for = getattr(ref, "meta", {}).get("course")
        if isinstance(planned_for, str) and planned_for != course.name:  # flown past no gate
            raise ValueError(f"--plan {args.plan} was planned for course {planned_for!r}, not "
                             f"--course {course.name!r}; give the course it was planned for")
    vehicle = load_vehicle("standard")
    print(f"flying {course.name} (lap {ref.duration:.2f} s) in {args.wind_speed:g} m/s "
          "turbulent wind, 100 Hz control, 500 Hz simulation:")
    logs = {}
    for name in ("se3", "leso"):
        log = simulate(ref, make_controller(name, vehicle), vehicle=vehicle,
                       disturbance=make_disturbance("wind", wind_speed=args.wind_speed),
                       rng=np.random.default_rng(args.seed), course=course)
        m = tracking_metrics(log, course)
        logs[name] = log
        print(f"  {name:<5} rms position error {float(m['rms_pos_error']) * 100:6.2f} cm, max "
              f"{float(m['max_pos_error']) * 100:6.2f} cm, gates passed {int(m['gates_passed'])}"
              f"/{len(course.gates)}, crashed {bool(m['crashed'])}, rotor saturation "
              f"{float(m['saturation_fraction']) * 100:.0f} % of steps")
    plt = pyplot()
    fig = plt.figure(figsize=(13, 5))
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    draw_course(ax, course)
    ax.plot(log.ref_pos[:, 0], log.ref_pos[:, 1], -log.ref_pos[:, 2], "k--", lw=1,
            label="reference")
    for name, lg in logs.items():
        ax.plot(lg.pos[:, 0], lg.pos[:, 1], -lg.pos[:, 2], lw=1.2, label=f"flown ({name})")
    ax.set(xlabel="x1 [m]", ylabel="x2 [m]", zlabel="altitude [m]", title=course.name)
    ax.legend(fontsize=8)
    ax2 = fig.add_subplot(1, 2, 2)
    for name, lg in logs.items():
        ax2.plot(lg.t, 100 * np.linalg.norm(lg.pos - lg.ref_pos, axis=-1), label=name)
    ax2.set(xlabel="t [s]", ylabel="position error [cm]",
            title=f"tracking error in {args.wind_speed:g} m/s wind")
    ax2.grid(alpha=0.3)
    ax2.legend()
    fig.tight_layout()
    out = Path(args.out)
    with atomic_path(out / "flight.png") as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)
    print(f"saved {out / 'flight.png'}")
    return 0


#: the longest measurement delay ``--latency`` takes, s (a delay buffer of that many steps)
MAX_LATENCY_S = 1.0
#: the formats ``--plot`` may end in (matplotlib picks the format by the suffix)
PLOT_SUFFIXES = (".png", ".pdf", ".svg")


def _check_evaluate_args(ap: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """What the option types let through, refused before the flight (``ap.error``, status 2)."""
    moment = args.moment_disturbance or ()
    if not all(np.isfinite(moment)):
        ap.error(f"--moment-disturbance must be finite numbers, N m (got {list(moment)})")
    if not (np.isfinite(args.position_noise) and args.position_noise >= 0):
        ap.error(f"--position-noise must be a finite number >= 0 m (got {args.position_noise})")
    if not 0 <= args.latency <= MAX_LATENCY_S:  # NaN fails too
        ap.error(f"--latency must be in [0, {MAX_LATENCY_S:g}] s (got {args.latency})")
    if args.plot is not None and args.plot.suffix.lower() not in PLOT_SUFFIXES:
        ap.error(f"--plot must end in {', '.join(PLOT_SUFFIXES)} (got {args.plot.name!r})")


def _courses(args: argparse.Namespace) -> list:
    """The courses ``evaluate`` flies: ``--course``, or the ``--course-seeds`` of ``random``."""
    from quadrace_env.procedural import evaluation_courses, make_random_course, parse_course_kwargs

    if args.course_kwargs is not None and args.course != "random":
        raise ValueError("--course-kwargs shapes procedural courses; give --course random with "
                         "it (or drop --course-kwargs)")
    kwargs = parse_course_kwargs(args.course_kwargs)
    entries = evaluation_courses(args.course, args.course_seeds, kwargs)
    if args.course != "random":
        return [args.course]
    if len(entries) > 1 and (args.log is not None or args.plot is not None):
        raise ValueError(f"--log and --plot save one flight; --course-seeds "
                         f"{args.course_seeds!r} names {len(entries)} courses: give one "
                         "(--course-seeds A-A) or drop --log/--plot")
    return [make_random_course(e["course_seeds"][0], kwargs) for e in entries]


def _pooled(results: list[dict], args: argparse.Namespace) -> dict:
    """The result of ``--course random``: each course's, and medians over the courses."""
    out = {"courses": results, "course_seeds": args.course_seeds,
           "course_kwargs": json.loads(args.course_kwargs or "{}"), "course": "random"}
    for k in ("rms_pos_error", "max_pos_error", "max_vel_error", "saturation_fraction"):
        vals = [r[k] for r in results if r.get(k) is not None]
        out[k] = json_value(float(np.median(vals))) if vals else None
    est = [r["rms_estimate_error"] for r in results if r.get("rms_estimate_error") is not None]
    out["rms_estimate_error"] = float(np.median(est)) if est else None
    out["gates_passed"] = [r["gates_passed"] for r in results]
    out["crashed"] = int(sum(bool(r["crashed"]) for r in results))
    return out


def main(argv: list[str] | None = None) -> int:
    """Entry point."""
    ap = ArgumentParser(prog="python -m controllers", description=__doc__,
                        formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="command", required=True)
    e = sub.add_parser("evaluate", help="fly a planned reference with a controller")
    e.add_argument("--course", required=True)
    e.add_argument("--controller", required=True, choices=CONTROLLER_NAMES)
    e.add_argument("--disturbance", default="none", choices=DISTURBANCE_NAMES)
    e.add_argument("--wind-speed", type=float, default=5.0, help="mean wind, m/s")
    e.add_argument("--seed", type=at_least(0), default=0)
    e.add_argument("--layout", default="standard", choices=LAYOUT_NAMES)
    e.add_argument("--heading", default="fixed", choices=["fixed", "velocity", "optimised"])
    e.add_argument("--plan-thrust-limit", type=float, default=None, help="N per rotor")
    e.add_argument("--position-noise", type=float, default=0.0, help="m (std)")
    e.add_argument("--latency", type=float, default=0.0, help="s")
    e.add_argument("--rotational-observer", action="store_true",
                   help="LESO only: add the rotational ESO (beyond the thesis)")
    e.add_argument("--moment-disturbance", type=float, nargs=3, default=None,
                   metavar=("M1", "M2", "M3"), help="body moment step from t = 1 s, N m")
    e.add_argument("--plot", type=output_file(".png file"), default=None)
    e.add_argument("--log", type=output_file(".npz file"), default=None,
                   help="also save the flight as a flight-log .npz (python -m planners animate)")
    e.add_argument("--out", type=output_file(".json file"), required=True)
    e.add_argument("--course-seeds", default=None,
                   help="with --course random: procedural course seeds FIRST-LAST")
    e.add_argument("--course-kwargs", default=None,
                   help="with --course random: JSON object of random_course kwargs")
    r = sub.add_parser("reproduce", help="both controllers x the thesis's three disturbances")
    r.add_argument("--out", type=output_dir_for(*REPRODUCE_OUTPUTS), default="outputs/controllers")
    d = sub.add_parser("demo", help="fly a planned course with SE(3) and LESO in wind")
    d.add_argument("--course", default="thesis-8.1")
    d.add_argument("--plan", default=None, help="planner .npz (default: plan and cache)")
    d.add_argument("--wind-speed", type=positive_float, default=5.0, help="mean wind, m/s")
    d.add_argument("--seed", type=at_least(0), default=0)
    d.add_argument("--out", type=output_dir_for("flight.png"), default="outputs/demo")
    args = ap.parse_args(argv)
    if args.command == "demo":
        return report_errors("demo", _demo, args)
    if args.command == "reproduce":
        from controllers.reproduce import reproduce

        def run() -> int:
            reproduce(planned_reference(REFERENCE_COURSE), args.out)  # prints its files
            return 0

        return report_errors("reproduce", run)
    _check_evaluate_args(e, args)
    try:
        courses = _courses(args)
        results = []
        for course in courses:
            c = course if isinstance(course, Course) else load_course(course)
            ref = planned_reference(c, layout=args.layout, heading=args.heading,
                                    thrust_max=args.plan_thrust_limit)
            res, log = evaluate(ref, c, args.controller, args.disturbance,
                                wind_speed=args.wind_speed, seed=args.seed, layout=args.layout,
                                position_noise=args.position_noise, latency=args.latency,
                                rotational_observer=args.rotational_observer,
                                moment_disturbance=(tuple(args.moment_disturbance)
                                                    if args.moment_disturbance else None))
            res.update({"heading": args.heading, "plan_thrust_limit": args.plan_thrust_limit})
            results.append(res)
    except (CourseError, ValueError) as exc:  # a failed plan is a ValueError naming its cause
        print(f"evaluate failed: {exc}", file=sys.stderr)
        return 1
    if args.course == "random":
        res = _pooled(results, args)
    try:  # each atomic: an earlier file is replaced whole or kept
        atomic_write_json(args.out, res)
        if args.log is not None:
            log.save(args.log, meta={"course": res["course"], "layout": args.layout,
                                     "controller": args.controller})
        if args.plot is not None:
            plot_log(log, args.plot, f"{args.controller} / {args.disturbance} on {res['course']}")
    except OSError as exc:
        print(f"evaluate failed: {os_error_message(exc)}", file=sys.stderr)
        return 1
    line = {k: res[k] for k in ("rms_pos_error", "max_pos_error", "max_vel_error",
                                "rms_estimate_error", "saturation_fraction", "gates_passed",
                                "crashed")}
    line.update({k: str(v) for k, v in (("out", args.out), ("log", args.log),
                                        ("plot", args.plot)) if v is not None})  # what it wrote
    print(json.dumps(line))
    return 0


if __name__ == "__main__":
    sys.exit(main())
