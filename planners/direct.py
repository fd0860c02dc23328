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
is cleared by flying the same path re-timed by the least factor that passes
(:func:`~planners.direct_recheck.settle`, at most 2 %). The result passes the 1 kHz re-check
(rotor limits, gates in order, no collision) or :class:`~planners.errors.PlannerError` says what failed.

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
acceleration, jerk or snap pins leg 0's first control points (see
:func:`~planners.direct_nlp.build_nlp`), so the lap leaves along a fixed direction; the yaw there
is that direction. Needs CasADi (``pip install 'quadrace[optimal]'``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import make_lsq_spline

from planners.direct_nlp import (
    DEGREE,
    SLOTS,
    WALLS,
    basis_matrix,
    build_nlp,
    heading_cone,
    heading_mode,
    leg_bounds,
    leg_floor,
    piecewise_trajectory,
    pinned_fit,
)
from planners.direct_recheck import (
    heading_violation,
    recheck,
    sample_cuts,
    settle,
    verify,
    wall_cuts,
    worst_violations,
)
from planners.errors import BudgetExceeded, PlannerError, require_casadi
from planners.feasibility import Feasibility, Limits
from planners.spline_trajectory import SplineTrajectory
from planners.threads import single_threaded
from quadrace_env.course import Course
from quadrace_env.symbolic import thrust_function
from quadrace_env.vehicle import Vehicle

__all__ = ["SplineTrajectory", "DirectResult", "refine_min_time", "heading_violation"]

CONVERGED = ("Solve_Succeeded", "Solved_To_Acceptable_Level")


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
        max_iter: IPOPT iteration limit per solve (None: 500; 3000 for the velocity heading).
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
    cone = heading_cone(heading, heading_tol, min_planar_speed, speed_ramp,
                        rest=bool(np.all(np.isfinite(v_start)) and not np.any(v_start)))
    mode = heading_mode(cone)
    if max_iter is None:
        max_iter = 3000 if mode == "velocity" else 500
    t_start = time.perf_counter()
    t0 = float(start.duration)
    tt = np.linspace(0.0, t0, max(4000, int(t0 * 400)))
    pos0 = start.evaluate(tt).pos
    bounds = leg_bounds(course, start, tt, pos0)
    legs = []
    # a flying start with a fixed acceleration (jerk, snap) must ramp the thrust from there:
    # knots graded towards t = 0 let that ramp be short instead of one knot interval long.
    # Not at rest: there IPOPT diverged with them or the lap got slower (docs/results.md).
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
        if i == 0 and pin:  # the pinned start (see direct_nlp.build_nlp)
            fit = pinned_fit(knots, (ts - ta) / (tb - ta), pt.pos, np.asarray(cond[0], float))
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
            built = build_nlp(ca, course, vehicle, legs, thr_fn, thrust_margin, gate_margin,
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
            p += [basis_matrix(leg["knots"], s_slot, r).ravel() for r in (0, 1, 2, 3, 4)]
            if cone is not None:
                p.append(leg_floor(cone, i, s_slot, leg["T"]))
            off = rows.reshape(-1, SLOTS)[:, used:].ravel()  # unused slots: unconstrained
            lbg[off], ubg[off] = -np.inf, np.inf
            walls = leg["walls"]
            w_s = np.r_[[w[0] for w in walls], np.full(WALLS - len(walls), 0.5)]
            w_n = np.vstack([np.reshape([w[1] for w in walls], (-1, 3)),
                             np.zeros((WALLS - len(walls), 3))])
            w_d = np.r_[[w[2] for w in walls], np.zeros(WALLS - len(walls))]
            p += [basis_matrix(leg["knots"], w_s, 0).ravel(), w_n.ravel(), w_d]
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
        traj = piecewise_trajectory(legs, unpack(x0), vehicle, yaw, course,
                                    velocity_heading=mode == "velocity")
        for leg, dur in zip(legs, traj.durations, strict=True):
            leg["T"] = float(dur)
        check = recheck(traj, course, limits, check_hz, cone)
        added = sample_cuts(traj, legs, check) + wall_cuts(traj, legs, course, check, gate_margin)
        if verbose:
            print(f"direct round {_round}: builds so far {t_build:.2f} s, IPOPT "
                  f"{st.get('iter_count')} iterations {time.perf_counter() - t1:.2f} s, {status}, "
                  f"lap {traj.duration:.3f} s, {added} re-check samples added "
                  f"({worst_violations(traj, check, cone)})")
        if not added:
            break
    if np.any(check.violation > 0) and not check.hits.any():
        traj, check, factor = settle(traj, course, limits, check_hz, cone, check)
        if factor != 1.0:
            status += f", re-timed {factor:.7g}x to clear the re-check"
    verify(course, check)
    return DirectResult(traj, status, iters, _round + 1, time.perf_counter() - t_start, t_solve,
                        check.feasibility)
