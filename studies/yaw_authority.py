"""Where the thesis's heading rows part from its own vehicle (Table 8.2 against 2.1.5).

The thesis's optimised-heading (19.55 s) and velocity-heading (24.03 s) laps of thesis-8.1 are
far below what its method gives for its own vehicle (ours: 41.57 s and 47.75 s, standard
layout). The heading has to turn with the path, and the vehicle can hardly turn: at hover, with
the collective and the roll/pitch moments held, the largest yaw acceleration is
``max M3 / J_33`` over rotor thrusts in ``[f_min, f_max]`` (a linear programme, solved here),
0.032 rad/s^2 for ``c_kf = 8.004e-4 m`` and ``J_33 = 0.1377 kg m^2``. Yaw authority scales with
``c_kf / J_33``, so scaling ``J_33`` by ``s`` is the same as scaling ``c_kf`` by ``1 / s``.

This study plans the two rows with the thesis's method (``bspline``, the toolkit's defaults) for
the vehicle with ``J_33`` scaled by each ``s`` in ``--scales``, re-checks each lap at 1 kHz and
prints lap against ``s``; then it interpolates (in ``log s``) the scale at which the lap meets
the thesis's row: the yaw authority the thesis's lap implies, as ``J_33`` and as ``c_kf``.

    python studies/yaw_authority.py [--scales 1 0.5 0.25 0.1 0.05] [--headings optimised velocity]
        [--out outputs/studies/yaw_authority.json] [--resume]

Each plan is written to the JSON as it finishes (atomically); ``--resume`` skips those there,
and a start without it over an earlier file is refused unless ``--overwrite``.
"""

from __future__ import annotations

import math
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
from scipy.optimize import linprog

from planners.errors import PlannerError
from planners.planner import PlanOptions, plan
from planners.references import check_reference
from quadrace_env.cli import ArgumentParser, add_resume_options, output_file, positive_float, report_errors
from quadrace_env.course import load_course
from quadrace_env.io import atomic_write_json, resume_checkpoint
from quadrace_env.vehicle import Vehicle, load_vehicle

#: Table 8.2, thesis-8.1 standard layout
THESIS_ROWS = {"optimised": 19.55, "velocity": 24.03}


def hover_yaw_authority(vehicle: Vehicle) -> float:
    """Largest yaw acceleration at hover, rad/s^2: collective ``m g``, roll and pitch moments 0."""
    alloc = vehicle.allocation
    res = linprog(-alloc[3], A_eq=alloc[:3], b_eq=[vehicle.mass * vehicle.gravity, 0.0, 0.0],
                  bounds=[(vehicle.thrust_min, vehicle.thrust_max)] * 4)
    if not res.success:
        raise RuntimeError(f"hover yaw authority LP: {res.message}")
    return float(-res.fun / vehicle.inertia[2, 2])


def scaled(vehicle: Vehicle, s: float) -> Vehicle:
    """The vehicle with ``J_33`` scaled by ``s`` (its products with the third axis by sqrt s)."""
    d = np.diag([1.0, 1.0, math.sqrt(s)])
    return replace(vehicle, inertia=d @ np.asarray(vehicle.inertia, float) @ d)


def implied_scale(rows: list[dict], target: float) -> float | None:
    """``s`` at which the lap meets ``target``, interpolated in ``log s``; None if not bracketed."""
    pts = sorted((r["scale"], r["lap_s"]) for r in rows if r.get("lap_s"))
    for (s0, t0), (s1, t1) in zip(pts, pts[1:], strict=False):
        if (t0 - target) * (t1 - target) <= 0 and t0 != t1:
            u = (target - t0) / (t1 - t0)
            return float(math.exp(math.log(s0) + u * (math.log(s1) - math.log(s0))))
    return None


def main(argv: list[str] | None = None) -> int:
    ap = ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scales", type=positive_float, nargs="+", default=[1.0, 0.5, 0.25, 0.1, 0.05])
    ap.add_argument("--headings", nargs="+", default=["optimised", "velocity"],
                    choices=sorted(THESIS_ROWS))
    ap.add_argument("--out", type=output_file(".json file"),
                    default=Path("outputs/studies/yaw_authority.json"),
                    help="the results, rewritten after every plan")
    add_resume_options(ap)
    args = ap.parse_args(argv)
    data = resume_checkpoint(args.out, resume=args.resume, overwrite=args.overwrite,
                             keys=("rows",)) or {}
    rows = data.setdefault("rows", [])
    if not isinstance(rows, list) or not all(isinstance(r, dict) and {"heading", "scale"} <= set(r)
                                             for r in rows):
        raise ValueError(f"{args.out}: 'rows' must be a list of plans (heading, scale, ...); "
                         "choose another --out, or "
                         "--overwrite to start afresh there")
    course = load_course("thesis-8.1")
    base = load_vehicle("standard")
    data["hover_yaw_authority_rad_s2"] = hover_yaw_authority(base)
    print(f"hover yaw authority: {data['hover_yaw_authority_rad_s2']:.4f} rad/s^2 "
          f"(c_kf {base.torque_coefficient:g} m, J_33 {base.inertia[2, 2]:g} kg m^2)")
    for heading in args.headings:
        for s in args.scales:
            if any(r["heading"] == heading and r["scale"] == s for r in rows):
                continue
            veh = scaled(base, s)
            row = {"heading": heading, "scale": s,
                   "hover_yaw_authority_rad_s2": hover_yaw_authority(veh)}
            try:
                r = plan(course, PlanOptions(heading=heading), vehicle=veh)
                check = check_reference(r.trajectory, course)
                row.update(lap_s=r.lap_time, wall_s=r.wall_time, converged=r.converged,
                           recheck=check["passed"])
            except PlannerError as exc:
                row.update(lap_s=None, error=f"{exc.status}: {exc}")
            rows.append(row)
            atomic_write_json(args.out, data)
            lap = f"{row['lap_s']:.2f} s" if row.get("lap_s") else row["error"][:60]
            print(f"{heading:<10} J_33 x {s:<6g} authority {row['hover_yaw_authority_rad_s2']:.3f}"
                  f" rad/s^2: lap {lap}", flush=True)
    for heading, target in THESIS_ROWS.items():
        s = implied_scale([r for r in rows if r["heading"] == heading], target)
        if s is None:
            print(f"{heading}: the thesis's {target} s is not bracketed by the scales run")
            continue
        print(f"{heading}: the thesis's {target} s needs J_33 x {s:.3g} = {s * base.inertia[2, 2]:.4g}"
              f" kg m^2, or c_kf x {1 / s:.3g} = {base.torque_coefficient / s:.4g} m (yaw authority "
              f"{data['hover_yaw_authority_rad_s2'] / s:.3f} rad/s^2)")
    atomic_write_json(args.out, data)  # a resume that planned nothing still writes its file
    print(f"saved {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(report_errors("yaw_authority", main))
