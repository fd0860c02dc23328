"""Time-optimal reference over the full rigid-body model (needs the optional ``casadi`` extra).

The lap time of any planner is bounded from below by this solve. Formulation (RK4 multiple
shooting, CasADi + IPOPT):

* state ``x = [p, v, q, Omega]`` (NED position and velocity, unit quaternion ``q = [w, x, y, z]``
  body -> inertial, body rates), controls the four rotor thrusts in ``[f_min, f_max]``,
  piecewise constant; the layout's allocation gives ``[f, M]``; the dynamics are eqs. 2.3-2.6;
* the lap is split into segments with their own durations: start -> entry face of gate 1 ->
  gate plane -> exit face -> entry face of gate 2 -> ... -> finish. At each of the three nodes
  per gate (and at every node inside the tube) the centre of mass is inside the inner radius
  minus ``margin``; the entry/plane/exit nodes sit on the faces and the plane exactly, so the
  path cannot cut through the tube walls between nodes; the ``approach_nodes`` nodes before an
  entry face stay in front of the gate and those after an exit face behind it, so the chords
  near a gate cannot clip its outer wall either;
* start: the course's start position and velocity, level attitude, zero rates; finish: the
  course's finish position;
* heading free (the result bounds every heading policy), fixed (``b2 . e1 = 0``) or velocity:
  within a tolerance cone (0 = exactly along) of the planar velocity at every node, with the
  planar speed along the heading kept above a floor (the bound of the thesis's velocity and
  optimised headings, Table 8.2); every node between start and finish outside each spherical
  obstacle by the margin; optional ground plane (``x3 <= ground``) and body-rate bound.

Warm start: a feasible trajectory of the toolkit's planner (its nodes sampled at the gate-face
times), or, without one, the point-mass solution. The point-mass relaxation (``||g e3 - a|| <=
4 f_max / m``, same gate constraints) is solved too and its lap time returned: a looser bound.
Before a lap time is returned, the thrust sequence is re-simulated at ``check_hz`` through
:func:`quadrace_env.dynamics.step`; the result is marked verified only if the flown path passes
every gate in order without entering a gate's collision region or an obstacle and ends at the
finish.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from typing import NamedTuple

import numpy as np
from scipy.spatial.transform import Rotation

from planners.errors import PlannerError, require_casadi
from planners.heading import planar_velocity_yaw
from planners.threads import single_threaded
from quadrace_env.course import Course
from quadrace_env.dynamics import QuadState, step
from quadrace_env.rotations import orthonormalize
from quadrace_env.symbolic import dynamics_function, rk4_function
from quadrace_env.vehicle import Vehicle, load_vehicle

__all__ = ["OptimalResult", "solve_time_optimal", "solve_multistart", "require_casadi",
           "warm_start_yaw"]

SPEED_RAMP = 1.0  # s: the velocity heading's least planar speed is ramped up over this time
WARM_MOVING_FLOOR = 1e-3  # m/s: a slower warm-start sample holds its neighbour's heading (the
# solve only starts from it)



@dataclass(frozen=True, eq=False)
class OptimalResult:
    """Time-optimal solve.

    Attributes:
        status: ``"verified"``, ``"unverified"`` (solved, re-simulation failed) or the IPOPT
            return status on failure.
        lap_time: T, s (NaN unless solved).
        point_mass_lap_time: the point-mass relaxation's T, s.
        t: ``(K,)`` node times; pos, vel ``(K, 3)``; quat ``(K, 4)``; omega ``(K, 3)``.
        thrusts: ``(K - 1, 4)`` piecewise-constant rotor thrusts on the node intervals.
        iterations: IPOPT iterations (full model).
        wall_time: total seconds; warm_start_time, solve_time: its split.
        check: re-simulation summary (gates passed, collision, final error).
    """

    status: str
    lap_time: float
    point_mass_lap_time: float
    t: np.ndarray
    pos: np.ndarray
    vel: np.ndarray
    quat: np.ndarray
    omega: np.ndarray
    thrusts: np.ndarray
    iterations: int
    wall_time: float
    warm_start_time: float
    solve_time: float
    check: dict = field(default_factory=dict)

    @property
    def rotation(self) -> np.ndarray:
        """``(K, 3, 3)`` attitude matrices."""
        return _quat_to_rot_np(self.quat)


def _quat_to_rot_np(q: np.ndarray) -> np.ndarray:
    """Rotation matrices from scalar-first unit quaternions ``(..., 4)``."""
    return Rotation.from_quat(np.asarray(q).reshape(-1, 4), scalar_first=True).as_matrix(
    ).reshape(np.shape(q)[:-1] + (3, 3))


def _rot_to_quat_np(r: np.ndarray) -> np.ndarray:
    """Scalar-first quaternions of a sequence of rotations, with a continuous sign."""
    q = Rotation.from_matrix(r).as_quat(scalar_first=True)
    for k in range(1, len(q)):
        if q[k] @ q[k - 1] < 0:
            q[k] = -q[k]
    return q


def _face(kind: str, gate) -> float:
    """Axial coordinate of a gate node: entry face, gate plane or exit face (m)."""
    return {"entry": -0.5 * gate.length, "plane": 0.0, "exit": 0.5 * gate.length}[kind]


def _local(ca, gate, p):
    """CasADi expression of ``p`` in gate coordinates, ``R_h^T (p - x_h)``."""
    return ca.mtimes(ca.DM(gate.rotation.T), p - ca.DM(gate.position))


def _segments(course: Course) -> list[tuple[str, int]]:
    """(kind, gate index) for each segment end: 'entry', 'plane', 'exit' per gate, then 'finish'."""
    out = []
    for g in range(len(course.gates)):
        out += [("entry", g), ("plane", g), ("exit", g)]
    out.append(("finish", -1))
    return out


def _heading_rows(q, v, tol_deg: float, min_fwd: float = 0.0) -> list:
    """Constraints holding the heading within ``tol_deg`` of the planar velocity's direction.

    With ``b2`` the attitude's second column, the heading vector (Lee's ``b1d`` direction, which
    ``b2`` is normal to) is ``h = (b2_y, -b2_x)``; the planar velocity's components along ``h``
    and along ``(b2_x, b2_y)`` are ``fwd`` and ``side``. Within the tolerance cone:
    ``|side| <= tan(tol) fwd`` (exactly along it at 0: ``side = 0``), and ``fwd >= min_fwd``. The
    cone rows vanish at zero planar speed, where the thesis's velocity angle (eq. 5.17) is
    undefined: ``min_fwd > 0`` keeps the vehicle from stopping there to turn.
    """
    qw, qx, qy, qz = q[0], q[1], q[2], q[3]
    # homogeneous in q, divided by |q|^2: exact for the integrator's slightly non-unit q
    n2 = qw * qw + qx * qx + qy * qy + qz * qz
    b2x, b2y = 2 * (qx * qy - qw * qz) / n2, (qw * qw - qx * qx + qy * qy - qz * qz) / n2
    side = b2x * v[0] + b2y * v[1]
    fwd = b2y * v[0] - b2x * v[1]
    if tol_deg == 0.0:
        return [side == 0, fwd >= min_fwd]
    t = math.tan(math.radians(tol_deg))
    return [side <= t * fwd, -side <= t * fwd, fwd >= min_fwd]


def warm_start_yaw(vel: np.ndarray, acc: np.ndarray, jerk: np.ndarray):
    """The warm start's planar-velocity yaw and its two time derivatives, ``(N,)`` each.

    A sample slower than ``WARM_MOVING_FLOOR`` holds its neighbour's heading (only a start).
    """
    return planar_velocity_yaw(vel, acc, jerk, floor=WARM_MOVING_FLOOR)


class _Stretched:
    """A trajectory flown ``k`` times slower: ``x_k(t) = x(t / k)``."""

    def __init__(self, traj, k: float):
        self.traj, self.k = traj, float(k)
        self.duration = traj.duration * self.k

    def evaluate(self, t):
        p = self.traj.evaluate(np.asarray(t) / self.k)
        return type(p)(*(x / self.k**r for r, x in
                         enumerate(p[:5])), p.yaw, p.yaw_rate / self.k, p.yaw_acc / self.k**2)


def _warm_from_trajectory(traj, course: Course, vehicle: Vehicle, seg_nodes: list[int], *,
                          heading: str = "free", stretch: float = 1.0):
    """Node times, states and thrusts sampled from a planner trajectory.

    ``heading="velocity"`` replaces the trajectory's heading by its planar-velocity angle;
    ``stretch > 1`` flies it that many times slower.
    """
    from quadrace_env.flatness import inverse_dynamics

    if stretch != 1.0:
        traj = _Stretched(traj, stretch)

    def yaw_of(p):
        if heading == "velocity":
            return warm_start_yaw(p.vel, p.acc, p.jerk)
        return p.yaw, p.yaw_rate, p.yaw_acc

    t_dense = np.linspace(0.0, traj.duration, int(traj.duration * 2000) + 2)
    pos = traj.evaluate(t_dense).pos
    ends = []
    k0 = 0
    for kind, g in _segments(course):
        if kind == "finish":
            ends.append(traj.duration)
            continue
        gate = course.gates[g]
        local = gate.local(pos)
        axial = local[:, 0]
        target = _face(kind, gate)
        idx = np.flatnonzero((axial[k0:-1] < target) & (axial[k0 + 1:] >= target))
        # a crossing of the face's plane counts only near the gate (the plane is unbounded:
        # a hairpin can cross it far away first)
        idx = idx[np.hypot(local[k0 + idx, 1], local[k0 + idx, 2]) < gate.outer_radius]
        if idx.size == 0 and kind == "exit" and k0 > 0:
            # a plan may pass the gate plane and turn back inside the tube (a hairpin at the
            # gate): the exit node starts at the plane, and IPOPT moves it out
            idx = np.array([0])
        if idx.size == 0:
            raise PlannerError(f"warm start does not pass gate {g}", status="warm_start")
        k = k0 + int(idx[0])
        ends.append(float(t_dense[k]))
        k0 = k + 1
    times = []
    start = 0.0
    for end, n in zip(ends, seg_nodes, strict=True):
        times.append(np.linspace(start, end, n + 1)[:-1])
        start = end
    times.append(np.array([traj.duration]))
    t_nodes = np.concatenate(times)
    p = traj.evaluate(t_nodes)
    flat = inverse_dynamics(p.acc, p.jerk, p.snap, *yaw_of(p), vehicle=vehicle,
                            on_singular="nan")
    quat = _rot_to_quat_np(np.nan_to_num(flat.rot))
    mid = 0.5 * (t_nodes[:-1] + t_nodes[1:])
    pm = traj.evaluate(mid)
    thr_mid = inverse_dynamics(pm.acc, pm.jerk, pm.snap, *yaw_of(pm), vehicle=vehicle,
                               on_singular="nan").thrusts
    thr_mid = np.clip(np.nan_to_num(thr_mid, nan=vehicle.hover_thrust), vehicle.thrust_min,
                      vehicle.thrust_max)
    return np.diff(np.array([0.0] + ends)), p.pos, p.vel, quat, np.nan_to_num(flat.omega), \
        thr_mid


class _Guess(NamedTuple):
    """The warm start sampled on the shooting grid: the point IPOPT starts from.

    Attributes:
        seg_t: ``(S,)`` segment durations, s.
        pos: ``(K, 3)`` node positions; vel ``(K, 3)``; quat ``(K, 4)``; omega ``(K, 3)``.
        thrusts: ``(K - 1, 4)`` rotor thrusts on the node intervals, N.
    """

    seg_t: np.ndarray
    pos: np.ndarray
    vel: np.ndarray
    quat: np.ndarray
    omega: np.ndarray
    thrusts: np.ndarray


class _Nlp(NamedTuple):
    """The full-model NLP: the ``Opti`` problem and its decision variables.

    Attributes:
        opti: the CasADi ``Opti`` problem.
        xs: ``(13, K)`` node states ``[p, v, q, Omega]``.
        us: ``(4, K - 1)`` rotor thrusts, piecewise constant on the node intervals.
        ts: ``(S,)`` segment durations; their sum, the lap time, is the objective.
    """

    opti: object
    xs: object
    us: object
    ts: object


def _checked_warm_stretch(heading: str, heading_tol_deg: float, min_planar_speed: float,
                          warm_stretch: float | None) -> float:
    """Validate the heading arguments and return ``warm_stretch`` with its default resolved.

    Raises:
        ValueError: naming the argument that is out of range.
    """
    if heading not in ("free", "fixed", "velocity"):
        raise ValueError(f"heading must be 'free', 'fixed' or 'velocity' (got {heading!r})")
    if not 0.0 <= heading_tol_deg < 90.0:
        raise ValueError(f"heading_tol_deg must be in [0, 90) (got {heading_tol_deg})")
    if not (np.isfinite(min_planar_speed) and min_planar_speed >= 0.0):
        raise ValueError(f"min_planar_speed must be >= 0 m/s (got {min_planar_speed})")
    if warm_stretch is None:
        warm_stretch = 1.6 if heading == "velocity" else 1.0
    if not warm_stretch >= 1.0:
        raise ValueError(f"warm_stretch must be >= 1 (got {warm_stretch})")
    return warm_stretch


def _planned_warm_start(course: Course, veh: Vehicle):
    """The default warm start: the toolkit planner's trajectory for ``veh``'s layout."""
    from planners.planner import PlanOptions, plan

    return plan(course, PlanOptions(layout=veh.layout.name)).trajectory


def _grid(course: Course, nodes_per_segment: int, tube_nodes: int) -> list[int]:
    """Shooting intervals per segment: ``tube_nodes`` inside a gate tube, else the gap's."""
    return [tube_nodes if kind in ("plane", "exit") else nodes_per_segment
            for kind, _ in _segments(course)]


def _warm_guess(traj, course: Course, veh: Vehicle, seg_nodes: list[int], *, heading: str,
                stretch: float, initial_yaw_deg: float) -> _Guess:
    """Sample the warm start on the grid, its attitudes turned by ``initial_yaw_deg``.

    The turn is about each attitude's own ``b3``, so the thrust direction (and with it the
    warm start's path) is kept; :func:`solve_multistart` uses it to try several headings.
    """
    guess = _Guess(*_warm_from_trajectory(traj, course, veh, seg_nodes, heading=heading,
                                          stretch=stretch))
    if initial_yaw_deg:
        turn = Rotation.from_euler("z", initial_yaw_deg, degrees=True)
        quat = (Rotation.from_quat(guess.quat, scalar_first=True) * turn).as_quat(
            scalar_first=True)
        guess = guess._replace(quat=quat)
    return guess


def _new_nlp(ca, veh: Vehicle, seg_nodes: list[int]) -> _Nlp:
    """The decision variables, the lap-time objective and the simple bounds.

    Each segment lasts at least 0.02 s (a zero duration would collapse its nodes); every
    rotor thrust lies in ``[thrust_min, thrust_max]``.
    """
    opti = ca.Opti()
    n_total = sum(seg_nodes)
    xs = opti.variable(13, n_total + 1)
    us = opti.variable(4, n_total)
    ts = opti.variable(len(seg_nodes))
    opti.minimize(ca.sum1(ts))
    opti.subject_to(ts >= 0.02)
    opti.subject_to(opti.bounded(veh.thrust_min, ca.vec(us), veh.thrust_max))
    return _Nlp(opti, xs, us, ts)


def _node_gate_rows(ca, opti, course: Course, kind: str, gi: int, j: int, n: int, xs, k: int,
                    margin: float, approach_nodes: int) -> None:
    """Gate rows at node ``k``, the ``j``-th of ``n`` in the segment ending at ``kind``, ``gi``.

    Inside a tube the node keeps within ``inner_radius - margin`` of the axis. Approach: the
    last nodes before a gate's entry face stay in front of it, and the first nodes after the
    previous gate's exit face stay behind that one, so no chord between nodes can cut through
    a tube wall near the gate. A segment's first node (``j = 0``) is the previous one's end,
    held there already.
    """
    if j == 0:
        return
    if kind in ("plane", "exit"):
        gate = course.gates[gi]
        loc = _local(ca, gate, xs[0:3, k])
        opti.subject_to(loc[1] ** 2 + loc[2] ** 2 <= (gate.inner_radius - margin) ** 2)
        return
    if kind == "entry" and j >= n - approach_nodes:
        gate = course.gates[gi]
        loc = _local(ca, gate, xs[0:3, k])
        opti.subject_to(loc[0] <= -0.5 * gate.length - margin)
    prev = gi - 1 if kind == "entry" else len(course.gates) - 1
    if prev >= 0 and j <= approach_nodes:
        gate = course.gates[prev]
        loc = _local(ca, gate, xs[0:3, k])
        opti.subject_to(loc[0] >= 0.5 * gate.length + margin)


def _shooting_and_gate_rows(ca, nlp: _Nlp, rk4, course: Course, seg_nodes: list[int],
                            margin: float, approach_nodes: int) -> None:
    """Dynamics (two RK4 sub-steps per interval) and the gate rows, node by node.

    Each segment's end node lies exactly on its gate's entry face, plane or exit face and
    within ``inner_radius - margin`` of the axis (the finish segment's end is held by
    :func:`_boundary_rows`).
    """
    opti, xs, us, ts = nlp
    k = 0
    for si, ((kind, gi), n) in enumerate(zip(_segments(course), seg_nodes, strict=True)):
        dt = ts[si] / n
        for j in range(n):
            mid = rk4(xs[:, k], us[:, k], dt / 2)
            opti.subject_to(xs[:, k + 1] == rk4(mid, us[:, k], dt / 2))
            _node_gate_rows(ca, opti, course, kind, gi, j, n, xs, k, margin, approach_nodes)
            k += 1
        if kind != "finish":
            gate = course.gates[gi]
            loc = _local(ca, gate, xs[0:3, k])
            target = _face(kind, gate)
            opti.subject_to(loc[0] == target)
            opti.subject_to(loc[1] ** 2 + loc[2] ** 2 <= (gate.inner_radius - margin) ** 2)


def _boundary_rows(ca, nlp: _Nlp, course: Course, heading: str) -> None:
    """Start and finish rows.

    Start: the course's position and velocity (an unset velocity is 0), level attitude (the
    identity for the fixed heading, else yaw free on the unit sphere), zero body rates.
    Finish: the course's position and each finite component of its velocity.
    """
    opti, xs, _, _ = nlp
    n_total = xs.shape[1] - 1
    opti.subject_to(xs[0:3, 0] == ca.DM(course.start.position))
    v_start = np.nan_to_num(course.start.velocity, nan=0.0)
    opti.subject_to(xs[3:6, 0] == ca.DM(v_start))
    if heading == "fixed":
        opti.subject_to(xs[6:10, 0] == ca.DM([1.0, 0.0, 0.0, 0.0]))
    else:  # level at the start, yaw free
        opti.subject_to(xs[7:9, 0] == 0)
        opti.subject_to(ca.sumsqr(xs[6:10, 0]) == 1)
    opti.subject_to(xs[10:13, 0] == 0)
    opti.subject_to(xs[0:3, n_total] == ca.DM(course.finish.position))
    fin_v = course.finish.velocity
    for a in range(3):
        if np.isfinite(fin_v[a]):
            opti.subject_to(xs[3 + a, n_total] == fin_v[a])


def _heading_policy_rows(ca, nlp: _Nlp, heading: str, seg_nodes: list[int],
                         heading_tol_deg: float, min_planar_speed: float) -> None:
    """The heading policy's rows at every node (none for the free heading).

    Velocity: within ``heading_tol_deg`` of the planar velocity (:func:`_heading_rows`), with
    the planar speed along the heading kept above ``min_planar_speed``, ramped up over the
    first ``SPEED_RAMP`` s. Fixed: ``b2 . e1 = 0``.
    """
    opti, xs, _, ts = nlp
    n_total = xs.shape[1] - 1
    if heading == "velocity":
        for kk in range(1, n_total + 1):
            # at v_h = 0 the velocity's direction is undefined and the cone rows would let the
            # vehicle stop and turn on the spot, which the thesis's heading (eq. 5.17,
            # continuous in time) cannot do: hence the speed floor
            lo = min_planar_speed
            if kk < seg_nodes[0]:  # t_k = ts[0] kk / n_0 inside the first segment
                lo = lo * ca.fmin(1.0, ts[0] * kk / seg_nodes[0] / SPEED_RAMP)
            for row in _heading_rows(xs[6:10, kk], xs[3:6, kk], heading_tol_deg, lo):
                opti.subject_to(row)
    if heading == "fixed":
        for kk in range(n_total + 1):
            qk = xs[6:10, kk]
            # b2 . e1 = R[0, 1] = 2 (x y - w z) = 0
            opti.subject_to(2 * (qk[1] * qk[2] - qk[0] * qk[3]) == 0)


def _keep_out_rows(ca, nlp: _Nlp, course: Course, margin: float, ground: float | None,
                   max_rate: float | None) -> None:
    """Keep-out rows: obstacles, then the optional ground plane and body-rate bound.

    Every node between start and finish stays outside each spherical obstacle (2.1.6) by the
    margin; the ground plane is ``x3 <= ground`` (NED).
    """
    opti, xs, _, _ = nlp
    n_total = xs.shape[1] - 1
    for sph in course.obstacles:
        keep = (sph.radius + margin) ** 2
        for kk in range(1, n_total):
            opti.subject_to(ca.sumsqr(xs[0:3, kk] - ca.DM(sph.centre)) >= keep)
    if ground is not None:
        opti.subject_to(xs[2, :] <= ground)
    if max_rate is not None:
        opti.subject_to(opti.bounded(-max_rate, ca.vec(xs[10:13, :]), max_rate))


def _build_nlp(ca, course: Course, veh: Vehicle, seg_nodes: list[int], *, heading: str,
               margin: float, approach_nodes: int, ground: float | None,
               max_rate: float | None, heading_tol_deg: float,
               min_planar_speed: float) -> _Nlp:
    """The full-model NLP of the module docstring, without initial values.

    The rows are added in a fixed order (IPOPT's iterates depend on it, so a reordering
    changes the last digits of the lap time).
    """
    # the core's symbolic twin of the vehicle (quadrace_env.symbolic, tested against numpy)
    rk4 = rk4_function(dynamics_function(veh))
    nlp = _new_nlp(ca, veh, seg_nodes)
    _shooting_and_gate_rows(ca, nlp, rk4, course, seg_nodes, margin, approach_nodes)
    _boundary_rows(ca, nlp, course, heading)
    _heading_policy_rows(ca, nlp, heading, seg_nodes, heading_tol_deg, min_planar_speed)
    _keep_out_rows(ca, nlp, course, margin, ground, max_rate)
    return nlp


def _start_solver(nlp: _Nlp, guess: _Guess, max_iter: int, verbose: bool) -> None:
    """Set the warm start as IPOPT's initial point, and IPOPT's options."""
    opti, xs, us, ts = nlp
    opti.set_initial(xs, np.vstack([guess.pos.T, guess.vel.T, guess.quat.T, guess.omega.T]))
    opti.set_initial(us, guess.thrusts.T)
    opti.set_initial(ts, guess.seg_t)
    opti.solver("ipopt", {"print_time": False},
                {"max_iter": max_iter, "print_level": 5 if verbose else 0, "tol": 1e-6,
                 "acceptable_tol": 1e-4, "mu_strategy": "adaptive"})


def _read_solution(sol, nlp: _Nlp, seg_nodes: list[int]):
    """Read the solution back as arrays.

    Returns:
        Segment durations ``(S,)``, node times ``(K,)``, states ``(13, K)`` and thrusts
        ``(4, K - 1)``.
    """
    xv = np.asarray(sol.value(nlp.xs))
    uv = np.asarray(sol.value(nlp.us))
    tv = np.asarray(sol.value(nlp.ts)).ravel()
    times = [np.zeros(1)]
    acc_t = 0.0
    for tseg, n in zip(tv, seg_nodes, strict=True):
        times.append(acc_t + tseg * np.arange(1, n + 1) / n)
        acc_t += tseg
    return tv, np.concatenate(times), xv, uv


def _failed_result(ca, stats: dict, course: Course, veh: Vehicle, guess: _Guess,
                   seg_nodes: list[int], margin: float, t_start: float, t_warm: float,
                   t_solve0: float) -> OptimalResult:
    """The result of a failed solve: IPOPT's return status, NaN lap, empty arrays.

    The point-mass bound is still solved and reported (its time counts in ``solve_time``).
    """
    pm_time = _point_mass(course, veh, guess.pos, guess.vel, guess.seg_t, seg_nodes, margin, ca)
    return OptimalResult(str(stats.get("return_status", "failed")), np.nan, pm_time,
                         np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 4)),
                         np.zeros((0, 3)), np.zeros((0, 4)), int(stats.get("iter_count", 0)),
                         time.perf_counter() - t_start, t_warm,
                         time.perf_counter() - t_solve0)


@single_threaded
def solve_time_optimal(
    course: Course, *, layout: str = "standard", heading: str = "free", warm_start=None,
    nodes_per_segment: int = 20, tube_nodes: int = 2, margin: float = 0.05,
    approach_nodes: int = 3, ground: float | None = None, max_rate: float | None = None,
    check_hz: float = 1000.0, max_iter: int = 1500, vehicle: Vehicle | None = None,
    verbose: bool = False, refine: int = 2, initial_yaw_deg: float = 0.0,
    heading_tol_deg: float = 0.0, warm_stretch: float | None = None,
    min_planar_speed: float = 1.0,
) -> OptimalResult:
    """Solve the full-model time-optimal lap from one warm start (see module docstring).

    If the re-simulation check fails (a chord between nodes clipped a tube wall), the grid is
    doubled and the problem solved again, up to ``refine`` times.

    Args:
        course: the course.
        layout: rotor layout name (ignored when ``vehicle`` is given).
        heading: ``"free"``, ``"fixed"`` (``b1`` along ``e1``) or ``"velocity"`` (the heading
            within ``heading_tol_deg`` of the planar velocity's direction at every node, 0 =
            exactly along it; see :func:`_heading_rows`).
        warm_start: a planner trajectory (``evaluate``/``duration``) to start from; default
            plans one with :func:`planners.planner.plan`.
        nodes_per_segment: shooting intervals between gates.
        tube_nodes: intervals inside each gate tube (entry -> plane, plane -> exit).
        margin: radial margin inside the inner radius, m.
        approach_nodes: nodes before each entry face (after each exit face) kept in front of
            (behind) the gate.
        ground: optional ground plane ``x3 <= ground`` (NED), m.
        max_rate: optional body-rate bound, rad/s.
        check_hz: re-simulation rate.
        max_iter: IPOPT iteration limit.
        vehicle: vehicle parameters (default ``load_vehicle(layout)``).
        verbose: print IPOPT's log.
        refine: grid doublings allowed when the re-simulation check fails.
        initial_yaw_deg: the warm start's attitude is turned by this yaw about its body axis
            (the problem is non-convex; :func:`solve_multistart` tries several).
        heading_tol_deg: tolerance of the ``"velocity"`` heading, degrees in ``[0, 90)``.
        min_planar_speed: ``"velocity"``: least planar speed along the heading, m/s, reached
            by a linear ramp over the first ``SPEED_RAMP`` s.
        warm_stretch: the warm start is flown this many times slower; default 1.6 for the
            ``"velocity"`` heading (its lap is much longer than the fixed-heading plan the warm
            start is), else 1.
    """
    ca = require_casadi()
    warm_stretch = _checked_warm_stretch(heading, heading_tol_deg, min_planar_speed, warm_stretch)
    t_start = time.perf_counter()
    veh = vehicle or load_vehicle(layout)
    seg_nodes = _grid(course, nodes_per_segment, tube_nodes)
    if warm_start is None:
        warm_start = _planned_warm_start(course, veh)
    guess = _warm_guess(warm_start, course, veh, seg_nodes, heading=heading,
                        stretch=warm_stretch, initial_yaw_deg=initial_yaw_deg)
    t_warm = time.perf_counter() - t_start
    nlp = _build_nlp(ca, course, veh, seg_nodes, heading=heading, margin=margin,
                     approach_nodes=approach_nodes, ground=ground, max_rate=max_rate,
                     heading_tol_deg=heading_tol_deg, min_planar_speed=min_planar_speed)
    _start_solver(nlp, guess, max_iter, verbose)
    t_solve0 = time.perf_counter()
    try:
        sol = nlp.opti.solve()
    except RuntimeError:
        return _failed_result(ca, nlp.opti.stats(), course, veh, guess, seg_nodes, margin,
                              t_start, t_warm, t_solve0)
    t_solve = time.perf_counter() - t_solve0
    tv, t_nodes, xv, uv = _read_solution(sol, nlp, seg_nodes)
    check = _verify(course, veh, t_nodes, xv, uv.T, check_hz)
    if not check["ok"] and refine > 0:
        finer = solve_time_optimal(
            course, layout=layout, heading=heading, warm_start=warm_start,
            nodes_per_segment=2 * nodes_per_segment, tube_nodes=tube_nodes, margin=margin,
            approach_nodes=2 * approach_nodes, ground=ground, max_rate=max_rate,
            check_hz=check_hz, max_iter=max_iter, vehicle=veh, verbose=verbose,
            refine=refine - 1, initial_yaw_deg=initial_yaw_deg,
            heading_tol_deg=heading_tol_deg, warm_stretch=warm_stretch,
            min_planar_speed=min_planar_speed)
        return replace(finer, wall_time=time.perf_counter() - t_start)
    pm_time = _point_mass(course, veh, guess.pos, guess.vel, guess.seg_t, seg_nodes, margin, ca)
    quat = xv[6:10].T / np.linalg.norm(xv[6:10].T, axis=1, keepdims=True)
    return OptimalResult("verified" if check["ok"] else "unverified", float(tv.sum()), pm_time,
                         t_nodes, xv[0:3].T, xv[3:6].T, quat, xv[10:13].T, uv.T,
                         int(sol.stats().get("iter_count", 0)), time.perf_counter() - t_start,
                         t_warm, t_solve, check)


def _verify(course: Course, veh: Vehicle, t_nodes, xv, thrusts, check_hz: float) -> dict:
    """Re-simulate the piecewise-constant thrusts at ``check_hz`` from the start state."""
    s = QuadState(xv[0:3, 0].copy(), xv[3:6, 0].copy(),
                  orthonormalize(_quat_to_rot_np(xv[6:10, 0] / np.linalg.norm(xv[6:10, 0]))),
                  xv[10:13, 0].copy(), thrusts[0].copy())
    pts = [s.pos]
    for k in range(len(thrusts)):
        dt_int = t_nodes[k + 1] - t_nodes[k]
        n = max(1, int(np.ceil(dt_int * check_hz)))
        for _ in range(n):
            s = step(s, thrusts[k], dt_int / n, vehicle=veh)
            pts.append(s.pos)
    path = np.array(pts)
    passed = course.passages(path).count
    collision = bool(course.in_collision(path).any())
    final_error = float(np.linalg.norm(path[-1] - course.finish.position))
    ok = passed == len(course.gates) and not collision and final_error < 0.25
    return {"ok": ok, "gates_passed": passed, "collision": collision,
            "final_position_error_m": final_error, "samples": len(path)}


def _point_mass(course, veh, pos0, vel0, seg_t0, seg_nodes, margin, ca) -> float:
    """Lap time of the point-mass relaxation (``||g e3 - a|| <= 4 f_max / m``)."""
    opti = ca.Opti()
    n_total = sum(seg_nodes)
    p = opti.variable(3, n_total + 1)
    v = opti.variable(3, n_total + 1)
    a = opti.variable(3, n_total)
    ts = opti.variable(len(seg_nodes))
    opti.minimize(ca.sum1(ts))
    opti.subject_to(ts >= 0.02)
    amax = 4 * veh.thrust_max / veh.mass
    k = 0
    segs = _segments(course)
    for si, ((kind, gi), n) in enumerate(zip(segs, seg_nodes, strict=True)):
        dt = ts[si] / n
        for _ in range(n):
            opti.subject_to(p[:, k + 1] == p[:, k] + dt * v[:, k] + 0.5 * dt**2 * a[:, k])
            opti.subject_to(v[:, k + 1] == v[:, k] + dt * a[:, k])
            tvec = ca.vertcat(0, 0, veh.gravity) - a[:, k]
            opti.subject_to(ca.sumsqr(tvec) <= amax**2)
            k += 1
        if kind != "finish":
            gate = course.gates[gi]
            loc = _local(ca, gate, p[:, k])
            target = _face(kind, gate)
            opti.subject_to(loc[0] == target)
            opti.subject_to(loc[1] ** 2 + loc[2] ** 2 <= (gate.inner_radius - margin) ** 2)
    opti.subject_to(p[:, 0] == ca.DM(course.start.position))
    opti.subject_to(v[:, 0] == ca.DM(np.nan_to_num(course.start.velocity, nan=0.0)))
    opti.subject_to(p[:, n_total] == ca.DM(course.finish.position))
    fin_v = course.finish.velocity
    for ax in range(3):
        if np.isfinite(fin_v[ax]):
            opti.subject_to(v[ax, n_total] == fin_v[ax])
    opti.set_initial(p, pos0.T)
    opti.set_initial(v, vel0.T)
    opti.set_initial(ts, seg_t0)
    opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "max_iter": 1000})
    try:
        sol = opti.solve()
        return float(np.sum(sol.value(ts)))
    except RuntimeError:
        return float("nan")


@single_threaded
def solve_multistart(course: Course, *, initial_yaws_deg: tuple[float, ...] = (0.0, 90.0, 180.0,
                                                                               270.0),
                     warm_start=None, layout: str = "standard", **kw) -> OptimalResult:
    """:func:`solve_time_optimal` from several initial headings; the fastest verified lap wins.

    The result's ``check["starts"]`` lists every start's yaw, status and lap time.
    """
    veh = kw.pop("vehicle", None) or load_vehicle(layout)
    if warm_start is None:
        warm_start = _planned_warm_start(course, veh)
    t0 = time.perf_counter()
    results, starts = [], []
    for yaw in initial_yaws_deg:
        r = solve_time_optimal(course, warm_start=warm_start, vehicle=veh,
                               initial_yaw_deg=yaw, **kw)
        results.append(r)
        starts.append({"initial_yaw_deg": yaw, "status": r.status,
                       "lap_time_s": None if not np.isfinite(r.lap_time) else r.lap_time})
    verified = [r for r in results if r.status == "verified"]
    solved = [r for r in results if np.isfinite(r.lap_time)]
    # the fastest verified lap; else the fastest unverified one; else the last failure
    pool = verified or solved or results[-1:]
    best = min(pool, key=lambda r: r.lap_time if np.isfinite(r.lap_time) else np.inf)
    check = dict(best.check)
    check["starts"] = starts
    return replace(best, check=check, wall_time=time.perf_counter() - t0)
