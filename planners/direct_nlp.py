"""The direct method's NLP: legs, knots, start fits and the IPOPT transcription.

The unknowns are every leg's B-spline control points (and, for ``heading="optimised"``, a
heading spline's) and its rate ``u_i = 1 / T_i``; :func:`build_nlp` writes the rotor-thrust,
speed, acceleration, heading-cone and gate rows over them (see :mod:`planners.direct`).
Re-check samples and collision cuts enter as parameters in ``SLOTS`` and ``WALLS`` slots per
leg, so adding them needs no rebuild.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.interpolate import BSpline

from planners.errors import PlannerError
from planners.spline_trajectory import SplineTrajectory
from planners.symbolic import sparse_dm
from quadrace_env.course import Course
from quadrace_env.vehicle import Vehicle

DEGREE = 5
SLOTS = 16  # re-check samples per leg added between rebuilds of the NLP
WALLS = 10  # collision half-space cuts per leg
LIMIT_MARGIN = 2e-3  # relative margin kept inside the sampled bounds: speed, acceleration and
# the heading's cone and planar-speed floor (relative: a start at rest has no speed at t = 0)
RAMP_POWER = 5  # the floor's ramp (t / ramp)^5: a start at rest with zero acceleration,
# jerk and snap (thesis-8.1) leaves with a speed ~ t^4, which a linear ramp would forbid
FLOOR_SAMPLES = 12  # velocity heading: planar-speed floor rows per knot interval (cheap rows;
# between the thrust samples a dip of the planar speed is a near-singular yaw acceleration)
TURN_STEP = float(np.deg2rad(20.0))  # velocity heading: the most the planar velocity turns
# between consecutive floor rows
# IPOPT's Hessian per heading mode: the heading's rows (yaw authority is small: J_33 / c_kf =
# 172 N per rad/s^2) left quasi-Newton at its iteration limit; for the velocity heading
# limited-memory converged to a slower lap than the exact Hessian
HESSIAN = {"fixed": "limited-memory", "optimised": "exact", "velocity": "exact"}


def basis_matrix(knots: np.ndarray, s: np.ndarray, order: int) -> np.ndarray:
    """``(len(s), n)`` values of the ``order``-th derivative of every basis function."""
    n = len(knots) - DEGREE - 1
    spl = BSpline(knots, np.eye(n), DEGREE, extrapolate=False)
    return np.nan_to_num(spl.derivative(order)(s) if order else spl(s))


def leg_bounds(course: Course, start, tt: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """Leg boundaries: 0, the start trajectory's gate-plane crossing times, its duration."""
    res = course.passages(pos)
    if res.count < len(course.gates):
        raise PlannerError(f"the start trajectory misses gate {res.count + 1}; plan it with "
                           "another method first", status="gates")
    times = [0.0]
    for k, gate in zip(res.segments, course.gates, strict=True):
        a0, a1 = gate.local(pos[k : k + 2])[:, 0]
        times.append(float(tt[k] + (tt[k + 1] - tt[k]) * (-a0) / (a1 - a0)))
    times.append(float(start.duration))
    return np.array(times)



def build_nlp(ca, course: Course, vehicle: Vehicle, legs: list[dict], thr_fn, thrust_margin: float,
              gate_margin: float, min_gate_speed: float, max_speed: float | None,
              max_accel: float | None, max_iter: int, cone: dict | None, pin: bool = False,
              wall_time: float | None = None):
    """The NLP over every leg's control points and rate ``u_i = 1 / T_i``.

    Besides each leg's fixed samples it has ``SLOTS`` more per leg whose basis rows are
    parameters, so the re-check's cuts are added without building the NLP again (an unused
    slot gets infinite bounds). Returns the solver, the bounds, an unpacker and the
    constraint rows of every leg's slots (``(k, SLOTS)`` blocks flattened, k the rows per slot).
    ``pin``: a start at rest with no acceleration, jerk or snap is held by fixing leg 0's
    first ``DEGREE`` control points at the start position (bounds, not rows): the leg then
    leaves along ``C_5 - x_0`` exactly, as ``x_0 + c s^5``, which the velocity heading's
    ``b1d`` needs, since rows met only to IPOPT's tolerance would leave its direction at
    ``v ~ s^4`` to round-off.
    """
    cs, hs, us, g, lb, ub, params, slot_rows, wall_rows = [], [], [], [], [], [], [], [], []
    n_rows = [0]
    mode = heading_mode(cone)

    def add(expr, lo, hi):
        g.append(ca.densify(ca.vec(expr)))  # a structural zero row must stay a row
        k = expr.numel()
        n_rows[0] += k
        lb.append(np.broadcast_to(np.asarray(lo, float), (k,)))
        ub.append(np.broadcast_to(np.asarray(hi, float), (k,)))

    def heading_rows(vel, psi, floor):
        """The cone ``|side| <= tan(tol) fwd`` and ``fwd >= floor``, ``LIMIT_MARGIN`` inside.

        The velocity heading (``psi`` the velocity itself) has no cone (``side = 0``): only
        the floor, as ``|v_planar|^2 >= floor^2``.
        """
        if mode == "velocity":
            return [vel[0, :] ** 2 + vel[1, :] ** 2 - (floor * (1.0 + LIMIT_MARGIN)) ** 2]
        fwd, side = planar_split(ca.cos(psi[0, :]), ca.sin(psi[0, :]), vel[0, :], vel[1, :])
        tan = np.tan(cone["tol"]) * (1.0 - LIMIT_MARGIN)
        return [tan * fwd - side, tan * fwd + side, fwd - floor * (1.0 + LIMIT_MARGIN)]

    for i, leg in enumerate(legs):
        n = len(leg["knots"]) - DEGREE - 1
        c, u = ca.SX.sym(f"c{i}", n, 3), ca.SX.sym(f"u{i}")
        cs.append(c)
        us.append(u)
        bases = [sparse_dm(basis_matrix(leg["knots"], leg["s"], r)) for r in range(5)]
        vel, acc, jerk, snap = ((bases[r] @ c).T * u**r for r in (1, 2, 3, 4))
        extra = []
        if mode == "optimised":
            h = ca.SX.sym(f"h{i}", n)
            hs.append(h)
            extra = [ca.vertcat(*[(bases[r] @ h).T * u**r for r in range(3)])]
        elif mode == "velocity":
            extra = [vel]
        add(thr_fn.map(len(leg["s"]))(acc, jerk, snap, *extra),
            vehicle.thrust_min + thrust_margin, vehicle.thrust_max - thrust_margin)
        if max_speed is not None:
            add(ca.sum1(vel**2), 0.0, (max_speed * (1 - LIMIT_MARGIN)) ** 2)
        if max_accel is not None:
            add(ca.sum1(acc**2), 0.0, (max_accel * (1 - LIMIT_MARGIN)) ** 2)
        if cone is not None:
            for row in heading_rows(vel, extra[0], leg_floor(cone, i, leg["s"], leg["T0"])[None, :]):
                add(row, 0.0, np.inf)
        if mode == "velocity":  # the floor between the thrust samples
            dense = np.linspace(0.0, 1.0, (len(leg["knots"]) - 2 * DEGREE - 1) * FLOOR_SAMPLES + 1)
            v_d = (sparse_dm(basis_matrix(leg["knots"], dense, 1)) @ c).T * u
            add(heading_rows(v_d, None, leg_floor(cone, i, dense, leg["T0"])[None, :])[0], 0.0,
                np.inf)
            # consecutive planar velocities less than TURN_STEP apart, so the velocity cannot
            # pass through zero between them (a reversal turns the heading for free)
            va, vb = v_d[:2, :-1], v_d[:2, 1:]
            dot = ca.sum1(va * vb)
            add(dot, 0.0, np.inf)
            add(dot**2 - np.cos(TURN_STEP) ** 2 * ca.sum1(va**2) * ca.sum1(vb**2), 0.0, np.inf)
        slot = [ca.SX.sym(f"p{i}_{r}", n, SLOTS) for r in range(5)]
        params += slot
        vel, acc, jerk, snap = ((slot[r].T @ c).T * u**r for r in (1, 2, 3, 4))
        if mode == "optimised":
            extra = [ca.vertcat(*[(slot[r].T @ h).T * u**r for r in range(3)])]
        elif mode == "velocity":
            extra = [vel]
        first = n_rows[0]
        add(thr_fn.map(SLOTS)(acc, jerk, snap, *extra), vehicle.thrust_min + thrust_margin,
            vehicle.thrust_max - thrust_margin)
        rows = [np.arange(first, n_rows[0]).reshape(SLOTS, 4).T]  # (4, SLOTS)
        for bound, val in ((max_speed, vel), (max_accel, acc)):
            if bound is not None:
                first = n_rows[0]
                add(ca.sum1(val**2), 0.0, (bound * (1 - LIMIT_MARGIN)) ** 2)
                rows.append(np.arange(first, n_rows[0])[None, :])
        if cone is not None:
            floor = ca.SX.sym(f"f{i}", 1, SLOTS)  # the slots' speed floors (parameters)
            params.append(floor)
            for row in heading_rows(vel, extra[0], floor):
                first = n_rows[0]
                add(row, 0.0, np.inf)
                rows.append(np.arange(first, n_rows[0])[None, :])
        slot_rows.append(np.vstack(rows).ravel())
        # WALLS half-space cuts n . x(s) >= d (basis rows, normals, offsets as parameters)
        w_b, w_n, w_d = (ca.SX.sym(f"w{i}_b", n, WALLS), ca.SX.sym(f"w{i}_n", 3, WALLS),
                         ca.SX.sym(f"w{i}_d", 1, WALLS))
        params += [w_b, w_n, w_d]
        first = n_rows[0]
        add(ca.sum1(w_n * (w_b.T @ c).T) - w_d, 0.0, np.inf)
        wall_rows.append(np.arange(first, n_rows[0]))

    def deriv(i: int, s: float, r: int, of=cs):
        return (ca.DM(basis_matrix(legs[i]["knots"], np.array([s]), r)) @ of[i]).T * us[i] ** r

    for r, val in enumerate(np.asarray(course.start.conditions(), float)[:5]):  # x, v, a, j, s
        keep = np.flatnonzero(np.isfinite(val) & (not pin))
        if keep.size:
            add(deriv(0, 0.0, r)[keep.tolist()] - ca.DM(val[keep]), 0.0, 0.0)
    last = len(legs) - 1
    for r, val in enumerate((np.asarray(course.finish.position, float),
                             np.asarray(course.finish.velocity, float))):
        keep = np.flatnonzero(np.isfinite(val))
        if keep.size:
            add(deriv(last, 1.0, r)[keep.tolist()] - ca.DM(val[keep]), 0.0, 0.0)
    if mode == "optimised" and cone["rest"]:  # at rest: no yaw rate
        add(deriv(0, 0.0, 1, hs), 0.0, 0.0)
    for k, gate in enumerate(course.gates):
        for r in range(5):  # snap-continuous joint at the gate plane
            add(deriv(k, 1.0, r) - deriv(k + 1, 0.0, r), 0.0, 0.0)
            if hs:
                add(deriv(k, 1.0, r, hs) - deriv(k + 1, 0.0, r, hs), 0.0, 0.0)
        rg = ca.DM(gate.rotation)
        loc = rg.T @ (deriv(k, 1.0, 0) - ca.DM(gate.position))
        vl = rg.T @ deriv(k, 1.0, 1)
        r_in = gate.inner_radius - gate_margin
        add(loc[0], 0.0, 0.0)
        add(ca.sumsqr(loc[1:]), 0.0, r_in**2)
        add(vl[0], min_gate_speed, np.inf)
        # inside the tube: the last (first) polynomial piece of the leg before (after) the
        # plane, exactly its Taylor series at the joint, at times up to 2 x the time to
        # the faces at the plane's axial speed, stays within the opening
        tau_face = 0.5 * gate.length / vl[0]
        for leg, s_end, sign in ((k, 1.0, -1.0), (k + 1, 0.0, 1.0)):
            d = [deriv(leg, s_end, r) for r in range(DEGREE + 1)]
            for frac in (0.25, 0.5, 0.75, 1.0, 1.25, 1.5, 2.0):
                tau = sign * frac * tau_face
                pt = sum(d[r] * tau**r / math.factorial(r) for r in range(DEGREE + 1))
                lat = (rg.T @ (pt - ca.DM(gate.position)))[1:]
                add(ca.sumsqr(lat), 0.0, r_in**2)
    x = ca.vertcat(*[ca.vec(c) for c in cs], *hs, *us)
    nlp = {"x": x, "p": ca.vertcat(*[ca.vec(q) for q in params]),
           "f": sum(1.0 / u for u in us), "g": ca.vertcat(*g)}
    opts = {"print_time": False,
            "ipopt": {"max_iter": max_iter, "print_level": 0, "tol": 1e-6,
                      "acceptable_tol": 1e-4, "mu_strategy": "adaptive",
                      "hessian_approximation": HESSIAN[mode],
                      "warm_start_init_point": "yes"}}
    if wall_time is not None:  # what is left of the plan's time budget
        opts["ipopt"]["max_wall_time"] = max(float(wall_time), 1.0)
    solver = ca.nlpsol("direct", "ipopt", nlp, opts)
    sizes = [c.numel() for c in cs]
    lbx, ubx = np.full(x.numel(), -np.inf), np.full(x.numel(), np.inf)
    lbx[x.numel() - len(us):] = 1e-3  # u_i > 0
    if pin:  # vec(C_0) is column-major: C_0[r, col] at col * n + r
        n0 = cs[0].shape[0]
        idx = (np.arange(3)[:, None] * n0 + np.arange(DEGREE)[None, :]).ravel()
        lbx[idx] = ubx[idx] = np.repeat(np.asarray(course.start.position, float), DEGREE)

    def unpack(xv: np.ndarray) -> list[tuple[np.ndarray, np.ndarray | None, float]]:
        out, heads, off = [], [], 0
        for c, size in zip(cs, sizes, strict=True):
            out.append(xv[off:off + size].reshape(3, c.shape[0]).T)
            off += size
        for h in hs:
            heads.append(xv[off:off + h.numel()])
            off += h.numel()
        heads = heads or [None] * len(out)
        return [(ctrl, hc, 1.0 / xv[off + i])
                for i, (ctrl, hc) in enumerate(zip(out, heads, strict=True))]

    return (solver, lbx, ubx, np.concatenate(lb), np.concatenate(ub), unpack, slot_rows,
            wall_rows)


def pinned_fit(knots: np.ndarray, s: np.ndarray, pos: np.ndarray, x0: np.ndarray) -> BSpline:
    """Least-squares B-spline through ``pos`` at ``s``, its first ``DEGREE`` control points ``x0``.

    It leaves ``x0`` at rest, with no acceleration, jerk or snap, along the fixed direction
    ``C_DEGREE - x0`` (``x0 + c s^5`` on the first knot interval).
    """
    b = basis_matrix(knots, s, 0)
    ctrl = np.empty((b.shape[1], 3))
    ctrl[:DEGREE] = x0
    ctrl[DEGREE:] = np.linalg.lstsq(b[:, DEGREE:], pos - b[:, :DEGREE].sum(1)[:, None] * x0,
                                    rcond=None)[0]
    return BSpline(knots, ctrl, DEGREE)


def piecewise_trajectory(legs: list[dict], parts, vehicle: Vehicle, yaw: float, course: Course,
                         velocity_heading: bool = False) -> SplineTrajectory:
    """The legs' solved control points, heading splines and durations as one trajectory.

    ``parts`` is :func:`build_nlp`'s unpacked solution, ``(ctrl, heading ctrl or None, T_i)``
    per leg; each round's re-check flies it.
    """
    splines = tuple(BSpline(leg["knots"], ctrl, DEGREE)
                    for leg, (ctrl, _, _) in zip(legs, parts, strict=True))
    headings = None
    if parts[0][1] is not None:
        headings = tuple(BSpline(leg["knots"], hc, DEGREE)
                         for leg, (_, hc, _) in zip(legs, parts, strict=True))
    return SplineTrajectory(splines, np.array([dur for _, _, dur in parts]), vehicle, float(yaw),
                            course, headings=headings, velocity_heading=velocity_heading)


def heading_cone(heading: str, tol: float, min_speed: float, ramp: float, *, rest: bool
                 ) -> dict | None:
    """The heading cone's constants (None for a fixed heading), arguments checked.

    ``rest``: the course starts at rest, so the heading starts with no yaw rate. ``spline``:
    the heading is a spline of its own (``"optimised"``), not the velocity angle
    (``"velocity"``, whose cone has ``tol = 0``: only the planar-speed floor constrains it).
    """
    if heading == "fixed":
        return None
    if heading not in ("optimised", "velocity"):
        raise ValueError(f"heading must be 'fixed', 'velocity' or 'optimised' (got {heading!r})")
    if heading == "velocity":
        tol = 0.25 * np.pi  # unused: the velocity heading has no side velocity
    if not (np.isfinite(tol) and 0.0 < tol < 0.5 * np.pi):
        raise ValueError(f"heading_tol must be in (0, pi/2) rad for the direct method (got {tol!r})")
    if not (np.isfinite(min_speed) and min_speed >= 0.0):
        raise ValueError(f"min_planar_speed must be >= 0 m/s (got {min_speed!r})")
    if not (np.isfinite(ramp) and ramp > 0.0):
        raise ValueError(f"speed_ramp must be > 0 s (got {ramp!r})")
    return {"tol": float(tol) if heading == "optimised" else 0.0, "floor": float(min_speed),
            "ramp": float(ramp), "rest": rest, "spline": heading == "optimised"}


def heading_mode(cone: dict | None) -> str:
    """The heading mode a cone stands for: ``fixed``, ``optimised`` or ``velocity``."""
    return "fixed" if cone is None else ("optimised" if cone["spline"] else "velocity")


def speed_floor(t: np.ndarray, min_planar_speed: float, speed_ramp: float) -> np.ndarray:
    """The planar-speed floor at lap times ``t``: ``v_min min(1, t / ramp)^5``, m/s."""
    return min_planar_speed * np.minimum(1.0, np.asarray(t, float) / speed_ramp) ** RAMP_POWER


def leg_floor(cone: dict, leg: int, s: np.ndarray, duration: float) -> np.ndarray:
    """The floor at normalised times ``s`` of ``leg`` (only leg 0 holds the ramp), m/s."""
    s = np.asarray(s, dtype=float)
    t = s * duration if leg == 0 else np.full(s.shape, np.inf)
    return speed_floor(t, cone["floor"], cone["ramp"])


def planar_split(c, s, vx, vy):
    """``(fwd, side)``: the planar velocity along ``b1d = (c, s)`` and across (numpy/CasADi)."""
    return c * vx + s * vy, c * vy - s * vx
