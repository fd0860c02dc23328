"""Direct minimum-time refinement: path and timing optimised together (beyond the thesis).

The thesis's planner keeps the path it found first and only re-times it through the mapping
function lambda(tau). This method (``PlanOptions(method="direct")``) optimises the path and
its timing together. The trajectory is split at the gate planes into legs; each leg is a
clamped B-spline of degree 5 in its normalised time ``s = (t - t_i) / T_i`` and the legs join
at the gate planes with position ... snap continuous, so the whole lap is smooth to snap. The
unknowns are every leg's control points ``C_i`` and rate ``u_i = 1 / T_i``; the time
derivatives ``x^(r)(t) = u_i^r C_i^T B^(r)(s)`` are linear in ``C_i`` at fixed samples, and
every rotor thrust is a closed-form function of them through the differential-flatness map
(thesis 7.1.2, written once more in CasADi symbols so that IPOPT gets exact gradients; a test
holds it equal to :func:`quadrace_env.flatness.inverse_dynamics`). The problem

    minimise sum_i T_i
    subject to  f_min + margin <= f_k(t_m) <= f_max - margin   every rotor k, every sample m
                the start's position and derivatives, the finish position (and velocity)
                snap-continuous joints on each gate plane, inside its opening (less a margin),
                the leg's end and the next leg's start, followed exactly (they are single
                polynomial pieces) up to twice the time to the tube's faces, inside it too
                optional |v| <= v_max and |a| <= a_max at the samples (8.3)

is solved by IPOPT (quasi-Newton Hessian) from a least-squares fit of a start trajectory that
passes every gate (the planner uses its stage-1 trajectory, which need not be feasible). Knots
are uniform per leg; on a moving start with a fixed acceleration leg 0's first interval is
graded by halves towards t = 0, so the thrust can leave the start's state quickly. Then
an independent re-check at ``check_hz`` (numpy inverse dynamics) adds the worst instant of
every violating run as a new sample and re-solves from the last optimum (cutting planes);
where that grid enters a gate's ring or an obstacle, a half-space cut at the deepest point of
the run pushes it out (through the nearer face or past the outer rim; into the opening for
the tube being passed). The cuts are NLP parameters, so no re-solve rebuilds the problem
until a leg has used ``SLOTS`` of them. A violation the last round leaves (with no collision)
is cleared by flying the same path re-timed by the least factor that passes (:func:`_settle`,
at most 2 %). The result passes the 1 kHz re-check (rotor limits,
gates in order, no collision) or :class:`~planners.errors.PlannerError` says what failed.

Heading: fixed (``b1d`` at a constant yaw), or ``heading="optimised"``: a per-leg clamped
B-spline ``psi`` on the same knots, a second flat output optimised with the path (snap
continuous at the joints, ``psi' = 0`` at a start at rest), which stays within
``heading_tol`` of the planar velocity (``|side| <= tan(tol) fwd``, ``side``/``fwd`` the
planar velocity across/along ``b1d``) while the planar speed along it is at least
``min_planar_speed`` (ramped as ``(t / speed_ramp)^5`` over the first ``speed_ramp`` s): the rows of
:mod:`planners.optimal`'s velocity heading, at the samples, and re-checked at ``check_hz``
with the others (a violating run adds its worst instant as a sample). The floor keeps the
vehicle from stopping to turn on the spot, which the cone alone would allow (its rows vanish
at zero planar speed).

Or ``heading="velocity"``: the heading is the planar velocity angle itself (eq. 5.17), no
variables of its own: ``b1d`` is the unit of the planar velocity, its derivatives from the
planar acceleration and jerk, inside the thrust map. The planar speed must stay above the
same ramped floor, on a grid ``FLOOR_SAMPLES`` times finer than the knots, and the planar
velocity may turn at most ``TURN_STEP`` between neighbours of that grid: otherwise IPOPT
passes the velocity through zero between samples, which turns the heading for nothing at the
samples and by a near-singular yaw acceleration between them. A start at rest with no
acceleration, jerk or snap pins leg 0's first control points (see :func:`_build`), so the lap
leaves along a fixed direction; the yaw there is that direction. Needs CasADi
(``pip install 'quadrace[optimal]'``).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from functools import cached_property
from typing import NamedTuple

import numpy as np
from scipy.interpolate import BSpline, make_lsq_spline

from planners.errors import BudgetExceeded, PlannerError, require_casadi
from planners.feasibility import Feasibility, Limits, States, check_states
from planners.heading import hold_angle, velocity_angle_rates
from planners.symbolic import sparse_dm, thrust_function
from planners.threads import single_threaded
from planners.trajectory import TrajectoryBase, TrajectoryPoint
from quadrace_env.course import Course
from quadrace_env.vehicle import Vehicle

__all__ = ["SplineTrajectory", "DirectResult", "refine_min_time", "heading_violation"]

DEGREE = 5
SLOTS = 16  # re-check samples per leg added between rebuilds of the NLP
WALLS = 10  # collision half-space cuts per leg
NEAR_JOINT = 0.2  # s: a collision this close to a leg's own gate passage is the tube's wall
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
HEADING_CHECK_TOL = 1e-6  # m/s: the re-check's tolerance on the heading cone and floor
CONVERGED = ("Solve_Succeeded", "Solved_To_Acceptable_Level")
SETTLE_STRETCH = 1.02  # the most a lap is re-timed to clear a re-check violation the cuts left
# (h-shape thesis-8.1 optimised heading: 5.4e-5 N over after 6 re-solves)


@dataclass(frozen=True, eq=False)
class SplineTrajectory(TrajectoryBase):
    """Legs ``x(t) = C_i^T B_i((t - t_i) / T_i)``, clamped B-splines, and their heading.

    Attributes:
        splines: one :class:`scipy.interpolate.BSpline` per leg, in the leg's normalised time.
        durations: ``(L,)`` leg durations ``T_i``, s.
        vehicle: vehicle parameters (for the rotor thrusts).
        yaw_angle: the fixed heading, rad (when ``headings`` is None).
        course: the course, if any (gate times).
        meta: free-form metadata saved with the ``.npz``.
        headings: one scalar ``BSpline`` ``psi`` per leg (normalised time), or None: fixed
            (or the velocity heading).
        velocity_heading: the heading is the planar velocity angle ``atan2(v2, v1)`` (eq. 5.17),
            its rates from the planar acceleration and jerk; unwrapped along the lap, and held
            where the planar speed is zero (the next moving angle at a start at rest, as in
            :func:`planners.heading.hold_angle`).
    """

    splines: tuple
    durations: np.ndarray
    vehicle: Vehicle
    yaw_angle: float = 0.0
    course: Course | None = None
    meta: dict = field(default_factory=dict)
    headings: tuple | None = None
    velocity_heading: bool = False

    @property
    def duration(self) -> float:
        """Lap time T, s."""
        return float(np.sum(self.durations))

    @property
    def edges(self) -> np.ndarray:
        """``(L + 1,)`` leg start times and the end, s."""
        return np.concatenate([[0.0], np.cumsum(self.durations)])

    def evaluate(self, t: np.ndarray) -> TrajectoryPoint:
        """States at ``t`` (s, clipped to ``[0, T]``); a fixed heading has zero yaw rates."""
        t = np.clip(np.atleast_1d(np.asarray(t, dtype=float)), 0.0, self.duration)
        edges, leg = self.edges, self.leg_at(t)
        n = t.shape[0]
        d = [np.empty((n, 3)) for _ in range(5)]
        yaw = [np.full(n, self.yaw_angle), np.zeros(n), np.zeros(n)]
        for i, (spl, dur) in enumerate(zip(self.splines, self.durations, strict=True)):
            m = leg == i
            if m.any():
                s = np.clip((t[m] - edges[i]) / dur, 0.0, 1.0)
                for r in range(5):
                    d[r][m] = spl(s, nu=r) / dur**r
                if self.headings is not None:
                    for r in range(3):
                        yaw[r][m] = self.headings[i](s, nu=r) / dur**r
        if self.velocity_heading:
            yaw = self._velocity_yaw(t, d[1], d[2], d[3])
        return TrajectoryPoint(*d, *yaw)

    def _velocity_yaw(self, t, vel, acc, jerk) -> list[np.ndarray]:
        """``atan2(v2, v1)`` and its first two time derivatives.

        Where the planar speed is 0: the held angle and no rates; elsewhere on the branch of
        the unwrapped lap reference.
        """
        moving = _moving(vel[:, 0] ** 2 + vel[:, 1] ** 2)
        rate, accel = velocity_angle_rates(vel, acc, jerk, moving)
        ref_t, ref = self._yaw_reference
        near = np.interp(t, ref_t, ref)
        wrapped = np.arctan2(vel[:, 1], vel[:, 0])
        ang = np.where(moving, wrapped + 2 * np.pi * np.round((near - wrapped) / (2 * np.pi)), near)
        return [ang, rate, accel]

    @cached_property
    def _yaw_reference(self) -> tuple[np.ndarray, np.ndarray]:
        """The unwrapped velocity angle on a 1 kHz grid (held where the planar speed is 0)."""
        t = np.linspace(0.0, self.duration, int(self.duration * 1000) + 2)
        vel = replace(self, velocity_heading=False).evaluate(t).vel
        moving = _moving(vel[:, 0] ** 2 + vel[:, 1] ** 2)
        return t, hold_angle(np.arctan2(vel[:, 1], vel[:, 0]), moving)

    def leg_at(self, t: np.ndarray) -> np.ndarray:
        """Index of the leg flown at each time ``t`` (s)."""
        return np.clip(np.searchsorted(self.edges, t, side="right") - 1, 0,
                       len(self.splines) - 1)

    def feasibility(self, *, limits: Limits, check_hz: float = 1000.0) -> Feasibility:
        """Rotor thrusts and limit violations on a ``check_hz`` grid over the lap."""
        t = np.linspace(0.0, self.duration, int(self.duration * check_hz) + 2)
        p = self.evaluate(t)
        st = States(t / self.duration, t, np.stack(p[:5]), np.stack(p[5:]))
        return check_states(st, self.duration, vehicle=self.vehicle, limits=limits)

    def stretched(self, factor: float) -> SplineTrajectory:
        """The same path flown ``factor`` times slower."""
        return replace(self, durations=self.durations * factor, meta=dict(self.meta))


def _moving(r2: np.ndarray) -> np.ndarray:
    """Where a squared planar speed (m^2/s^2) is a direction, not round-off.

    Speeds above ``1e-9`` of the largest (at least 1 m/s).
    """
    return r2 > 1e-18 * max(1.0, float(np.max(r2, initial=0.0)))


@dataclass(frozen=True)
class DirectResult:
    """Refinement outcome.

    Attributes:
        trajectory: the refined :class:`SplineTrajectory`.
        status: IPOPT's return status of the last solve.
        iterations: IPOPT iterations over all solves.
        solves: solves (1 + the re-check rounds that added samples).
        wall_time: total, s.
        solve_time: inside IPOPT, s.
        check: the final re-check at ``check_hz`` (rotor thrusts, limit violations).
    """

    trajectory: SplineTrajectory
    status: str
    iterations: int
    solves: int
    wall_time: float
    solve_time: float
    check: Feasibility

    @property
    def min_thrust(self) -> float:
        """Smallest rotor thrust of the re-check, N."""
        return float(np.nanmin(self.check.thrusts))

    @property
    def max_thrust(self) -> float:
        """Largest rotor thrust of the re-check, N."""
        return float(np.nanmax(self.check.thrusts))


def _basis(knots: np.ndarray, s: np.ndarray, order: int) -> np.ndarray:
    """``(len(s), n)`` values of the ``order``-th derivative of every basis function."""
    n = len(knots) - DEGREE - 1
    spl = BSpline(knots, np.eye(n), DEGREE, extrapolate=False)
    return np.nan_to_num(spl.derivative(order)(s) if order else spl(s))


def _legs(course: Course, start, tt: np.ndarray, pos: np.ndarray) -> np.ndarray:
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


@single_threaded
def refine_min_time(course: Course, start, *, vehicle: Vehicle, yaw: float = 0.0,
                    intervals: int = 56, samples_per_knot: int = 3, start_knots: int = 4,
                    thrust_margin: float = 0.05, gate_margin: float = 0.05,
                    min_gate_speed: float = 0.5, max_speed: float | None = None,
                    max_accel: float | None = None, heading: str = "fixed",
                    heading_tol: float = float(np.deg2rad(15.0)),
                    min_planar_speed: float = 1.0, speed_ramp: float = 2.0, cuts: int = 6,
                    max_iter: int | None = None, check_hz: float = 1000.0,
                    unconverged: str = "continue", verbose: bool = False,
                    deadline: float | None = None) -> DirectResult:
    """Minimise the lap time of a piecewise B-spline and its heading (see module docstring).

    Args:
        course: the course (start/finish conditions, gates).
        start: a trajectory (``duration``, ``evaluate``) to start from; it must pass every gate.
        vehicle: vehicle parameters (mass, inertia, allocation, rotor limits).
        yaw: the fixed heading, rad (``heading="fixed"``).
        heading: ``"fixed"`` (``yaw``), ``"optimised"``: a heading spline within
            ``heading_tol`` of the planar velocity, warm-started from ``start``'s yaw, or
            ``"velocity"``: the planar velocity angle (see the module docstring).
        heading_tol: the cone's half-angle, rad, in (0, pi/2).
        min_planar_speed: the least planar speed along the heading (``"optimised"``,
            ``"velocity"``), m/s,
            ramped in as ``(t / speed_ramp)^5`` over the first ``speed_ramp`` s.
        speed_ramp: s (> 0).
        intervals: knot intervals in all, shared among the legs by their durations (at
            least 3 each).
        samples_per_knot: thrust-constraint samples per knot interval.
        start_knots: extra knots at 1/2, 1/4, ... of the first interval when the start is
            moving and fixes the acceleration, so the thrust ramp from it can be short.
        thrust_margin: margin kept inside the rotor limits at the samples, N.
        gate_margin: radial margin kept inside each opening, m.
        min_gate_speed: least speed along each gate's axis at its plane, m/s.
        max_speed: optional speed bound over the whole lap, m/s (8.3).
        max_accel: optional acceleration-magnitude bound, m/s^2.
        cuts: re-solves with the re-check's violating instants added as samples.
        max_iter: IPOPT iteration limit per solve (None: 500; 3000 for the velocity heading,
            whose first solve took 796 on thesis-8.1 and ended far off at 500 or 1000).
        check_hz: rate of the independent re-check.
        unconverged: ``"continue"`` (re-check and cut after a first solve that stopped at
            ``max_iter``) or ``"raise"`` (a :class:`PlannerError` with status
            ``"unconverged"``, so a caller can start again from elsewhere).
        verbose: print a line per solve (build and IPOPT times, iterations, lap).
        deadline: ``time.perf_counter()`` value by which to stop (IPOPT's ``max_wall_time``
            is what is left at each build), or None.

    Raises:
        PlannerError: CasADi missing, the start misses a gate, or no feasible refinement.
        BudgetExceeded: ``deadline`` passed (:func:`planners.planner.plan` reports it).
    """
    ca = require_casadi()
    if unconverged not in ("continue", "raise"):
        raise ValueError(f"unconverged must be 'continue' or 'raise' (got {unconverged!r})")
    if not (isinstance(start_knots, (int, np.integer)) and start_knots >= 0):
        raise ValueError(f"start_knots must be an integer >= 0 (got {start_knots!r})")
    v_start = course.start.conditions()[1]
    cone = _cone(heading, heading_tol, min_planar_speed, speed_ramp,
                 rest=bool(np.all(np.isfinite(v_start)) and not np.any(v_start)))
    mode = _mode(cone)
    if max_iter is None:
        max_iter = 3000 if mode == "velocity" else 500
    t_start = time.perf_counter()
    t0 = float(start.duration)
    tt = np.linspace(0.0, t0, max(4000, int(t0 * 400)))
    pos0 = start.evaluate(tt).pos
    bounds = _legs(course, start, tt, pos0)
    legs = []
    # a flying start with a fixed acceleration (jerk, snap) must ramp the thrust from there:
    # knots graded towards t = 0 let that ramp be short instead of one knot interval long.
    # Not at rest: there IPOPT diverged with them for two of the three layouts and the third
    # got slower (docs/results.md).
    cond = course.start.conditions()
    pin = bool(mode == "velocity" and cone["rest"]  # at rest with no acc, jerk or snap
               and np.all(np.isfinite(cond[2:5])) and not np.any(cond[2:5]))
    flying = np.any(np.abs(np.nan_to_num(cond[1])) > 0) and np.isfinite(cond[2]).any()
    grade = start_knots if flying else 0
    for i, (ta, tb) in enumerate(zip(bounds[:-1], bounds[1:], strict=True)):
        n_int = max(3, int(np.ceil(intervals * (tb - ta) / t0)))
        inner = np.linspace(0, 1, n_int + 1)
        if i == 0 and grade:
            inner = np.union1d(inner, inner[1] * 0.5 ** np.arange(1, grade + 1))
        knots = np.concatenate([np.zeros(DEGREE + 1), inner[1:-1], np.ones(DEGREE + 1)])
        ts = np.linspace(ta, tb, max(200, 20 * n_int))
        pt = start.evaluate(ts)
        if i == 0 and pin:  # the pinned start (see _build)
            fit = _pinned_fit(knots, (ts - ta) / (tb - ta), pt.pos, np.asarray(cond[0], float))
        else:
            fit = make_lsq_spline((ts - ta) / (tb - ta), pt.pos, knots, k=DEGREE)
        samples = np.linspace(0.0, 1.0, n_int * samples_per_knot + 1)
        if i == 0 and grade:  # the first interval: samples_per_knot in each graded span
            fine = inner[: grade + 2]
            samples = np.r_[np.linspace(fine[:-1], fine[1:], samples_per_knot + 1,
                                        axis=-1)[:, :-1].ravel(), samples[samples_per_knot:]]
        if i == 0 and mode == "velocity" and cone["rest"]:
            samples = samples[1:]  # at rest b1d (the planar velocity's unit) is undefined
        leg = {"knots": knots, "c0": fit.c, "T0": tb - ta, "T": tb - ta, "s": samples}
        if mode == "optimised":
            leg["h0"] = make_lsq_spline((ts - ta) / (tb - ta), pt.yaw, knots, k=DEGREE).c
        legs.append(leg)
    thr_fn = thrust_function(ca, vehicle, {"fixed": yaw, "optimised": None}.get(mode, mode))
    limits = Limits.for_vehicle(vehicle, max_speed=max_speed, max_accel=max_accel)
    x0 = np.concatenate([np.concatenate([leg["c0"].T.ravel() for leg in legs]),
                         *[leg["h0"] for leg in legs if "h0" in leg],
                         [1.0 / leg["T0"] for leg in legs]])
    status, iters, t_solve, built, t_build = "", 0, 0.0, None, 0.0
    warm: dict = {}
    for _round in range(cuts + 1):
        if built is None or any(len(leg["cuts"]) > SLOTS for leg in legs):
            for leg in legs:  # (re)build: the cuts so far become fixed samples
                leg["s"] = np.union1d(leg["s"], leg.pop("cuts", []))
                leg["cuts"] = []
                leg.setdefault("walls", [])
            t_b = time.perf_counter()
            built = _build(ca, course, vehicle, legs, thr_fn, thrust_margin, gate_margin,
                           min_gate_speed, max_speed, max_accel, max_iter, cone, pin,
                           None if deadline is None else deadline - time.perf_counter())
            t_build += time.perf_counter() - t_b
            warm = {}
        solver, lbx, ubx, lbg, ubg, unpack, slot_rows, wall_rows = built
        lbg, ubg = lbg.copy(), ubg.copy()
        p = []
        for i, (leg, rows, wrows) in enumerate(zip(legs, slot_rows, wall_rows, strict=True)):
            used = len(leg["cuts"])
            s_slot = np.r_[leg["cuts"], np.full(SLOTS - used, 0.5)]
            p += [_basis(leg["knots"], s_slot, r).ravel() for r in (0, 1, 2, 3, 4)]
            if cone is not None:
                p.append(_floor(cone, i, s_slot, leg["T"]))
            off = rows.reshape(-1, SLOTS)[:, used:].ravel()  # unused slots: unconstrained
            lbg[off], ubg[off] = -np.inf, np.inf
            walls = leg["walls"]
            w_s = np.r_[[w[0] for w in walls], np.full(WALLS - len(walls), 0.5)]
            w_n = np.vstack([np.reshape([w[1] for w in walls], (-1, 3)),
                             np.zeros((WALLS - len(walls), 3))])
            w_d = np.r_[[w[2] for w in walls], np.zeros(WALLS - len(walls))]
            p += [_basis(leg["knots"], w_s, 0).ravel(), w_n.ravel(), w_d]
            lbg[wrows[len(walls):]], ubg[wrows[len(walls):]] = -np.inf, np.inf
        t1 = time.perf_counter()
        if deadline is not None and t1 >= deadline:
            raise BudgetExceeded(f"direct, solve {_round + 1}")
        sol = solver(x0=x0, p=np.concatenate(p), lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg, **warm)
        t_solve += time.perf_counter() - t1
        st = solver.stats()
        status, iters = str(st.get("return_status", "")), iters + int(st.get("iter_count", 0))
        if status == "Maximum_WallTime_Exceeded":
            raise BudgetExceeded(f"direct, solve {_round + 1} (IPOPT stopped at the budget)")
        if _round == 0 and unconverged == "raise" and status not in CONVERGED:
            raise PlannerError(f"the direct refinement's first solve ended {status} after "
                               f"{iters} iterations; start it from another trajectory or raise "
                               "max_iter", status="unconverged")
        x0 = np.asarray(sol["x"]).ravel()
        warm = {"lam_x0": sol["lam_x"], "lam_g0": sol["lam_g"]}
        traj = _piecewise(legs, unpack(x0), vehicle, yaw, course,
                          velocity_heading=mode == "velocity")
        for leg, dur in zip(legs, traj.durations, strict=True):
            leg["T"] = float(dur)
        check = _recheck(traj, course, limits, check_hz, cone)
        added = _cut(traj, legs, check) + _wall_cuts(traj, legs, course, check, gate_margin)
        if verbose:
            print(f"direct round {_round}: builds so far {t_build:.2f} s, IPOPT "
                  f"{st.get('iter_count')} iterations {time.perf_counter() - t1:.2f} s, {status}, "
                  f"lap {traj.duration:.3f} s, {added} re-check samples added "
                  f"({_worst(traj, check, cone)})")
        if not added:
            break
    if np.any(check.violation > 0) and not check.hits.any():
        traj, check, factor = _settle(traj, course, limits, check_hz, cone, check)
        if factor != 1.0:
            status += f", re-timed {factor:.7g}x to clear the re-check"
    _verify(course, check)
    return DirectResult(traj, status, iters, _round + 1, time.perf_counter() - t_start, t_solve,
                        check.feasibility)


def _settle(traj: SplineTrajectory, course: Course, limits: Limits, check_hz: float,
            cone: dict | None, check: _Recheck) -> tuple[SplineTrajectory, _Recheck, float]:
    """The same path re-timed by the least factor ``1 -+ 1e-6 * 2^k`` that passes the re-check.

    Used when the cuts left a violation and no collision; of each pair the faster is tried
    first, up to ``SETTLE_STRETCH - 1`` away. The path, so the gates and collisions, stays.
    Slower is not always safer: near free fall (collective ~ 0, ``b3`` turning fast) the rotor
    thrusts can change by thousands of N per unit of the factor either way (one thesis-8.1
    fixed plan: +6e-3 N at 1 + 1e-6, +0.43 N at 1 -+ 6.4e-5); where the worst instant is such
    a point no factor may pass. Returns ``(traj, check, 1.0)`` unchanged when none passes (the
    caller's check then raises).
    """
    delta = 1e-6
    while delta <= SETTLE_STRETCH - 1.0:
        for factor in (1.0 - delta, 1.0 + delta):
            timed = traj.stretched(factor)
            again = _recheck(timed, course, limits, check_hz, cone)
            if not np.any(again.violation > 0):
                return timed, again, factor
        delta *= 2.0
    return traj, check, 1.0


def _build(ca, course: Course, vehicle: Vehicle, legs: list[dict], thr_fn, thrust_margin: float,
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
    mode = _mode(cone)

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
        fwd, side = _planar_split(ca.cos(psi[0, :]), ca.sin(psi[0, :]), vel[0, :], vel[1, :])
        tan = np.tan(cone["tol"]) * (1.0 - LIMIT_MARGIN)
        return [tan * fwd - side, tan * fwd + side, fwd - floor * (1.0 + LIMIT_MARGIN)]

    for i, leg in enumerate(legs):
        n = len(leg["knots"]) - DEGREE - 1
        c, u = ca.SX.sym(f"c{i}", n, 3), ca.SX.sym(f"u{i}")
        cs.append(c)
        us.append(u)
        bases = [sparse_dm(_basis(leg["knots"], leg["s"], r)) for r in range(5)]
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
            for row in heading_rows(vel, extra[0], _floor(cone, i, leg["s"], leg["T0"])[None, :]):
                add(row, 0.0, np.inf)
        if mode == "velocity":  # the floor between the thrust samples
            dense = np.linspace(0.0, 1.0, (len(leg["knots"]) - 2 * DEGREE - 1) * FLOOR_SAMPLES + 1)
            v_d = (sparse_dm(_basis(leg["knots"], dense, 1)) @ c).T * u
            add(heading_rows(v_d, None, _floor(cone, i, dense, leg["T0"])[None, :])[0], 0.0,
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
        return (ca.DM(_basis(legs[i]["knots"], np.array([s]), r)) @ of[i]).T * us[i] ** r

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


def _pinned_fit(knots: np.ndarray, s: np.ndarray, pos: np.ndarray, x0: np.ndarray) -> BSpline:
    """Least-squares B-spline through ``pos`` at ``s``, its first ``DEGREE`` control points ``x0``.

    It leaves ``x0`` at rest, with no acceleration, jerk or snap, along the fixed direction
    ``C_DEGREE - x0`` (``x0 + c s^5`` on the first knot interval).
    """
    b = _basis(knots, s, 0)
    ctrl = np.empty((b.shape[1], 3))
    ctrl[:DEGREE] = x0
    ctrl[DEGREE:] = np.linalg.lstsq(b[:, DEGREE:], pos - b[:, :DEGREE].sum(1)[:, None] * x0,
                                    rcond=None)[0]
    return BSpline(knots, ctrl, DEGREE)


def _piecewise(legs: list[dict], parts, vehicle: Vehicle, yaw: float, course: Course,
               velocity_heading: bool = False) -> SplineTrajectory:
    splines = tuple(BSpline(leg["knots"], ctrl, DEGREE)
                    for leg, (ctrl, _, _) in zip(legs, parts, strict=True))
    headings = None
    if parts[0][1] is not None:
        headings = tuple(BSpline(leg["knots"], hc, DEGREE)
                         for leg, (_, hc, _) in zip(legs, parts, strict=True))
    return SplineTrajectory(splines, np.array([dur for _, _, dur in parts]), vehicle, float(yaw),
                            course, headings=headings, velocity_heading=velocity_heading)


def _cone(heading: str, tol: float, min_speed: float, ramp: float, *, rest: bool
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


def _mode(cone: dict | None) -> str:
    """The heading mode a cone stands for: ``fixed``, ``optimised`` or ``velocity``."""
    return "fixed" if cone is None else ("optimised" if cone["spline"] else "velocity")


def _speed_floor(t: np.ndarray, min_planar_speed: float, speed_ramp: float) -> np.ndarray:
    """The planar-speed floor at lap times ``t``: ``v_min min(1, t / ramp)^5``, m/s."""
    return min_planar_speed * np.minimum(1.0, np.asarray(t, float) / speed_ramp) ** RAMP_POWER


def _floor(cone: dict, leg: int, s: np.ndarray, duration: float) -> np.ndarray:
    """The floor at normalised times ``s`` of ``leg`` (only leg 0 holds the ramp), m/s."""
    s = np.asarray(s, dtype=float)
    t = s * duration if leg == 0 else np.full(s.shape, np.inf)
    return _speed_floor(t, cone["floor"], cone["ramp"])


def _planar_split(c, s, vx, vy):
    """``(fwd, side)``: the planar velocity along ``b1d = (c, s)`` and across (numpy/CasADi)."""
    return c * vx + s * vy, c * vy - s * vx


class _Recheck(NamedTuple):
    """One independent re-check of a round's trajectory at ``check_hz``.

    Computed once per round and shared by the thrust cuts, the collision cuts and the final
    verification (and returned as the plan's check).
    """

    feasibility: Feasibility
    violation: np.ndarray  # (N,) worst of rotor limits (N), speed, acceleration, heading cone
    # and floor (m/s); inf if singular
    hits: np.ndarray  # (N, gates + obstacles) collision flags

    @property
    def t(self) -> np.ndarray:
        return self.feasibility.states.t

    @property
    def pos(self) -> np.ndarray:
        return self.feasibility.states.x[0]


def heading_violation(traj, *, tol: float, min_planar_speed: float, speed_ramp: float,
                      t: np.ndarray) -> np.ndarray:
    """``(N,)`` how far the heading at ``t`` is outside the cone or below the speed floor, m/s.

    ``max(|side| - tan(tol) fwd, floor(t) - fwd)`` with ``side``/``fwd`` the planar velocity
    across/along ``b1d`` and ``floor(t) = min_planar_speed min(1, t / speed_ramp)^5``: positive
    where violated.
    """
    p = traj.evaluate(t)
    fwd, side = _planar_split(np.cos(p.yaw), np.sin(p.yaw), p.vel[:, 0], p.vel[:, 1])
    floor = _speed_floor(t, min_planar_speed, speed_ramp)
    return np.maximum(np.abs(side) - np.tan(tol) * fwd, floor - fwd)


def _recheck(traj: SplineTrajectory, course: Course, limits: Limits, check_hz: float,
             cone: dict | None = None) -> _Recheck:
    f = traj.feasibility(limits=limits, check_hz=check_hz)
    pos = f.states.x[0]
    hits = np.concatenate([course.gate_collisions(pos), course.obstacle_collisions(pos)], axis=1)
    viol = [f.thrust_violation, f.speed_violation, f.accel_violation]
    if cone is not None:
        viol.append(heading_violation(traj, tol=cone["tol"], min_planar_speed=cone["floor"],
                                      speed_ramp=cone["ramp"], t=f.states.t)
                    - HEADING_CHECK_TOL)
    viol = np.maximum.reduce(viol)
    return _Recheck(f, np.where(np.isnan(viol), np.inf, viol), hits)  # singular: infeasible


def _worst(traj: SplineTrajectory, check: _Recheck, cone: dict | None) -> str:
    """The re-check's worst violations, for the verbose log: what the cuts are repairing."""
    viol = np.nan_to_num(check.feasibility.thrust_violation, nan=np.inf)
    k = int(np.argmax(viol))
    at = traj.evaluate(check.t[k:k + 1])
    out = (f"worst thrust {max(float(viol[k]), 0.0):.3g} N at t = {check.t[k]:.3f} s, planar "
           f"speed {float(np.hypot(*at.vel[0, :2])):.3g} m/s")
    if cone is not None:
        head = heading_violation(traj, tol=cone["tol"], min_planar_speed=cone["floor"],
                                 speed_ramp=cone["ramp"], t=check.t)
        out += f", heading {max(float(np.max(head)), 0.0):.3g} m/s"
    return out + f", {int(check.hits.any(axis=1).sum())} colliding samples"


def _runs(bad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """First and last index of every run of ``True`` in ``bad``."""
    return (np.flatnonzero(bad & ~np.r_[False, bad[:-1]]),
            np.flatnonzero(bad & ~np.r_[bad[1:], False]))


def _cut(traj: SplineTrajectory, legs: list[dict], check: _Recheck) -> int:
    """Add the worst re-check violation of each violating run as a sample; how many."""
    t, viol = check.t, check.violation
    bad = viol > 0
    if not bad.any():
        return 0
    edges, leg = traj.edges, traj.leg_at(t)
    starts, ends = _runs(bad)
    for a, b in zip(starts, ends, strict=True):
        j = a + int(np.argmax(viol[a:b + 1]))
        i = leg[j]
        legs[i]["cuts"].append((t[j] - edges[i]) / traj.durations[i])
    return len(starts)


def _wall_cuts(traj: SplineTrajectory, legs: list[dict], course: Course, check: _Recheck,
               margin: float) -> int:
    """Half-space cuts ``n . x >= d`` that push the deepest point of each colliding run out.

    For a gate's ring: out through the nearer of its faces or its outer rim, or, within
    ``NEAR_JOINT`` s of the plane crossing of the gate a leg ends or starts in (the tube being
    passed), in towards its axis; for a sphere: out along the radius. Returns how many cuts
    were added.
    """
    t, pos, hits = check.t, check.pos, check.hits
    bad = hits.any(axis=1)
    if not bad.any():
        return 0
    edges, leg_of = traj.edges, traj.leg_at(t)
    starts, ends = _runs(bad)
    n_gates = len(course.gates)
    for a, b in zip(starts, ends, strict=True):
        best = None
        for j in range(a, b + 1):
            i, q = int(leg_of[j]), pos[j]
            for k in np.flatnonzero(hits[j]):
                if k < n_gates:
                    gate = course.gates[k]
                    ax, y, z = gate.local(q)
                    rad = float(np.hypot(y, z))
                    radial = gate.rotation @ np.array([0.0, y, z]) / max(rad, 1e-9)
                    near = ((k == i - 1 and t[j] - edges[i] < NEAR_JOINT)
                            or (k == i and edges[i + 1] - t[j] < NEAR_JOINT))
                    if near:  # in the tube being passed: towards the axis
                        cands = [(rad - (gate.inner_radius - margin), -radial,
                                  float(-radial @ gate.position) - gate.inner_radius + margin)]
                    else:
                        face = np.sign(ax) if ax != 0 else 1.0
                        nrm = face * gate.axis
                        cands = [(0.5 * gate.length + margin - abs(ax), nrm,
                                  float(nrm @ gate.position) + 0.5 * gate.length + margin),
                                 (gate.outer_radius + margin - rad, radial,
                                  float(radial @ gate.position) + gate.outer_radius + margin)]
                else:
                    sph = course.obstacles[k - n_gates]
                    d = q - sph.centre
                    nrm = d / max(float(np.linalg.norm(d)), 1e-9)
                    cands = [(sph.radius + margin - float(np.linalg.norm(d)), nrm,
                              float(nrm @ sph.centre) + sph.radius + margin)]
                depth, nrm, off = min(cands, key=lambda c: c[0])
                if best is None or depth > best[0]:
                    best = (depth, i, (t[j] - edges[i]) / traj.durations[i], nrm, off)
        _, i, s_cut, nrm, off = best
        if len(legs[i]["walls"]) >= WALLS:
            raise PlannerError(f"the direct refinement keeps entering a collision region near "
                               f"t = {t[a]:.2f} s; raise gate_margin or plan with method "
                               "'bspline'", status="collision")
        legs[i]["walls"].append((float(s_cut), np.asarray(nrm, float), float(off)))
    return len(starts)


def _verify(course: Course, check: _Recheck) -> None:
    """Raise unless the last re-check is within every limit, in gate order, collision free."""
    t, viol = check.t, check.violation
    if np.any(viol > 0):
        k = int(np.argmax(viol))
        raise PlannerError(f"the direct refinement still violates a limit at t = {t[k]:.3f} s "
                           f"(by {viol[k]:.3g}) after its re-solves; allow more cuts or a larger "
                           "thrust_margin, or plan with method 'bspline'", status="infeasible")
    passed = course.passages(check.pos).count
    if passed < len(course.gates):
        raise PlannerError(f"the direct refinement misses gate {passed + 1}; raise gate_margin or "
                           "plan with method 'bspline'", status="gates")
    hit = check.hits.any(axis=1)
    if hit.any():
        raise PlannerError(f"the direct refinement enters a collision region at t = "
                           f"{t[np.argmax(hit)]:.3f} s; raise gate_margin or plan with method "
                           "'bspline'", status="collision")
