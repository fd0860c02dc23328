"""Minimum-time feasible trajectories through a course (thesis ch. 6 and 8.1-8.3).

Pipeline (:func:`plan`):

1. Waypoints by the WSA (:mod:`planners.wsa`) and the virtual path with the course's boundary
   conditions scaled by the boundary mapping values (eq. 6.9); the heading profile on tau.
2. **Stage 1** — boundary mapping values by the doubling-and-refinement algorithm of 6.2.2
   (Figure 6.2) on the two halves of the trajectory; the virtual path is re-solved (warm-started
   waypoint parameters) whenever the virtual boundary conditions depend on them.
3. **Stage 2** — interior mapping values with the boundary values fixed.
4. **Stage 3** — all mapping values.
5. Collision re-check of the final path (Figure 5.3 loop) and a feasibility re-check of the
   rotor thrusts at ``check_hz`` (1 kHz); points that violate are added to the constraint grid
   and the last stage re-run (cutting planes) so that the returned trajectory passes the re-check.

Methods for stages 2-3, all available by name (``method``):

* ``"heuristic"`` — 6.2.3.1: polynomial mapping, each node reduced in turn (alternating from the
  ends inwards, then sweeps) while the trajectory stays feasible.
* ``"polynomial"`` — 6.2.3.2: polynomial mapping through the node values.
* ``"bspline"`` — 6.2.3.3: clamped B-spline mapping (the thesis's choice).

and, for the last two, the optimiser (``solver``):

* ``"penalty"`` — the thesis's scalarised cost ``J_m = j_T T + j_f J_f^2`` (eq. 6.10) minimised
  by a derivative-free search (Powell, standing in for ``patternsearch``).
* ``"slsqp"`` (default) — minimise ``T`` subject to every rotor thrust (and speed/acceleration
  bound) on the grid as a hard inequality constraint. ``T`` is linear in the mapping values and
  so is ``lambda``: the rows' Jacobian is exact, the per-sample CasADi Jacobian of thrusts and
  time derivatives in ``lambda`` times the mapping's basis (:func:`planners.context.value_jacobian`).

Beyond the thesis, a last stage (``optimise_path``) optimises the mapping values and the path
together: the waypoint parameters (:func:`planners.stages.optimise_waypoint_path`, the default) or the
path's B-spline coefficients (``path_variables="coefficients"``, :mod:`planners.path_nlp`,
IPOPT with exact derivatives).
"""
from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from planners.context import PlanContext, check_plan, make_context
from planners.direct import CONVERGED, refine_min_time
from planners.errors import BudgetExceeded, PlannerError
from planners.feasibility import Feasibility
from planners.mapping import Mapping, boundary_mapping
from planners.options import PlanOptions, PlanResult, StageLog, StageResult
from planners.path_nlp import optimise_path
from planners.retime import geometric_steps, stretch_until
from planners.stages import boundary_stage, heuristic_stage, optimise_values, optimise_waypoint_path
from planners.threads import single_threaded
from planners.trajectory import MappedTrajectory
from planners.wsa import path_collisions, select_waypoints
from quadrace_env.course import Course
from quadrace_env.vehicle import Vehicle

__all__ = ["PlanOptions", "PlanResult", "StageResult", "make_context", "plan", "refine_direct",
           "yaw_inertia_scaled"]

#: the 1 kHz re-check's last resort after its cutting planes: every mapping value (the interior
#: ones where the path holds its ends) times 1.005, 1.005^2, ... up to 1.5 until it passes
RECHECK_RETIMING = geometric_steps(1.005, 1.5)


@single_threaded
def plan(course: Course, options: PlanOptions | None = None, *, vehicle: Vehicle | None = None,
         start: PlanResult | None = None,
         progress: Callable[[str], None] | None = None) -> PlanResult:
    """Plan a minimum-time feasible trajectory through ``course``.

    Args:
        course: the course.
        options: planner options (default :class:`PlanOptions`).
        vehicle: vehicle parameters (default: the thesis vehicle with ``options.layout``).
        start: method ``direct`` only: a plan of the same course to refine instead of the
            start :func:`_plan_direct` would plan (e.g. the ``bspline`` optimised-heading plan
            an optimised- or velocity-heading run starts from, when it is at hand); its stages
            are kept, and ``wall_time`` counts this call only.
        progress: called with one line per finished stage (its lap, wall time and convergence
            status), e.g. ``print``; None: silent.

    Raises:
        PlannerError: no feasible trajectory (``status`` says which step; the message says what
            to change), or ``status="budget"``: ``options.time_budget`` ran out (naming the
            stage).
    """
    t_start = time.perf_counter()
    opt = options or PlanOptions()
    if start is not None and opt.method != "direct":
        raise ValueError(f"start= is for method 'direct' (got method {opt.method!r}); leave it "
                         "out")
    try:
        ctx = make_context(course, opt, vehicle=vehicle)
        ctx.deadline = t_start + opt.time_budget
        stages = StageLog(progress)
        if opt.method == "direct":
            return _plan_direct(ctx, t_start, start, stages)
        return _plan_staged(ctx, t_start, stages)
    except BudgetExceeded as exc:
        raise PlannerError(f"the plan's time budget of {opt.time_budget:g} s ran out in stage "
                           f"{exc.stage} (method {opt.method}, heading {opt.heading}); raise "
                           "PlanOptions.time_budget (--time-budget) or relax the limits",
                           status="budget") from None


def _plan_staged(ctx: PlanContext, t_start: float, stages: StageLog) -> PlanResult:
    """The thesis's stages (6.2): boundary values, interior, all, path, then the re-check."""
    opt, veh, course = ctx.options, ctx.vehicle, ctx.course
    kind = "polynomial" if opt.method in ("polynomial", "heuristic") else "bspline"
    for _attempt in range(3):
        lam0, lam1, s1 = boundary_stage(ctx)
        stages.append(s1)
        values = boundary_mapping(lam0, lam1, kind=kind, grade=ctx.grade,
                                  n_values=opt.n_values).values.copy()
        free = np.ones(len(values), dtype=bool)
        free[[0, -1]] = False
        if opt.method == "heuristic":
            values, s2 = heuristic_stage(ctx, values, "interior", first=True)
        else:
            values, s2 = optimise_values(ctx, values, free, kind, "interior")
        stages.append(s2)
        if opt.stage3:
            if opt.method == "heuristic":
                values, s3 = heuristic_stage(ctx, values, "all", first=False)
            else:
                values, s3 = optimise_values(ctx, values, np.ones(len(values), dtype=bool), kind, "all")
            stages.append(s3)
        # the coefficients' stage ends converged (a second round would start at its optimum);
        # rejected, it leaves the path as it was and the waypoint-parameter rounds follow
        exact = opt.path_variables == "coefficients"
        rounds = (int(exact) + opt.path_rounds
                  if opt.optimise_path and opt.method != "heuristic" else 0)
        for k in range(rounds):
            on_coefficients = exact and k == 0
            values, s4 = (optimise_path if on_coefficients else optimise_waypoint_path)(ctx, values, kind)
            stages.append(s4)
            if "rejected" in s4.message:
                if on_coefficients and time.perf_counter() < ctx.deadline:
                    continue  # the waypoint-parameter rounds, unless the budget is spent
                break
            if opt.heading == "optimised":
                values, s5 = optimise_values(ctx, values, np.ones(len(values), dtype=bool), kind,
                                             "heading-refit")
                stages.append(s5)
            if on_coefficients:
                break
        # Figure 5.3: the path moved with the boundary values; re-check the gates and obstacles
        if not path_collisions(ctx.path, course).any():
            break
        s_cond, e_cond = ctx.conditions(values[0], values[-1])
        ctx.waypoints = select_waypoints(course, start=s_cond, end=e_cond, kind=opt.path_kind)
        ctx.path = None
        ctx.set_boundary(values[0], values[-1])
    else:
        hits = path_collisions(ctx.path, course).any(axis=0)
        names = [f"gate {i}" for i in range(len(course.gates))] + [
            f"obstacle {i}" for i in range(len(course.obstacles))]
        raise PlannerError(f"the mapped path keeps entering {', '.join(np.array(names)[hits])} "
                           "after re-running the WSA; loosen the boundary conditions or move it",
                           status="collision")
    mapping = ctx.mapping(kind, values)
    # 1 kHz re-check with cutting planes
    extra = np.zeros(0)
    for _ in range(4):
        feas, bad = check_plan(ctx, mapping)
        if bad.size == 0:
            break
        extra = np.union1d(extra, bad)
        free = np.ones(len(values), dtype=bool)
        if opt.method == "heuristic":
            values = values * 1.01
        else:
            values, _ = optimise_values(ctx, values, free, kind, "recheck", tau_extra=extra)
        mapping = ctx.mapping(kind, values)
    else:
        feas, bad = check_plan(ctx, mapping)
        if bad.size:
            values, mapping, feas = _retimed(ctx, kind, values)
    pos = feas.states.x[0]  # the same 1 kHz samples: gates in order, no gate ring or sphere
    hits = np.flatnonzero(course.obstacle_collisions(pos).any(axis=0))
    if hits.size or course.gate_collisions(pos).any() or (
            course.passages(pos).count < len(course.gates)):
        what = f"enters obstacle {int(hits[0])}" if hits.size else "misses or clips a gate"
        raise PlannerError(f"the planned lap {what} at the 1 kHz re-check", status="collision")
    final_ws = replace(ctx.waypoints, path=ctx.path)
    traj = MappedTrajectory(path=ctx.path, heading=ctx.heading, mapping=mapping, vehicle=veh,
                            course=course)
    return PlanResult(traj, final_ws, mapping, stages, opt, time.perf_counter() - t_start, feas)


def _retimed(ctx: PlanContext, kind: str, values: np.ndarray
             ) -> tuple[np.ndarray, Mapping, Feasibility]:
    """The re-check's last resort: the mapping values stretched until the lap passes at 1 kHz.

    By :data:`RECHECK_RETIMING`. The path stage's path meets its boundary conditions at its
    boundary values (when they scale the conditions, eq. 6.9): only the interior values are
    stretched then. Returns the values, their mapping and its re-check.
    """
    hold = ctx.path_owns_ends and ctx.depends_on_lambda
    last = {}

    def passes(scale: float) -> bool:
        factor = np.full(len(values), scale)
        if hold:
            factor[[0, -1]] = 1.0
        ctx.set_boundary(values[0] * factor[0], values[-1] * factor[-1])
        mapping = ctx.mapping(kind, values * factor)
        feas, bad = check_plan(ctx, mapping)
        last.update(values=values * factor, mapping=mapping, feas=feas)
        return not bad.size

    if not stretch_until(passes, RECHECK_RETIMING).passed:
        raise PlannerError("the 1 kHz feasibility re-check keeps failing", status="infeasible")
    return last["values"], last["mapping"], last["feas"]  # no bisection: the last trial's


VELOCITY_FIRST_ITER = 1500  # velocity/direct: IPOPT iterations before the slower start
VELOCITY_RETRY_STRETCH = 1.3
#: velocity/direct: the yaw-inertia continuation, ``J_33`` scaled by each factor in turn, each
#: solve started from the last; only the last (1, the vehicle itself) is the plan
VELOCITY_YAW_STEPS = (0.1, 0.3, 0.45, 0.6, 0.75, 0.8, 0.85, 0.9, 0.95, 1.0)


def yaw_inertia_scaled(vehicle: Vehicle, scale: float) -> Vehicle:
    """``vehicle`` with ``J_33`` times ``scale`` (``D J D``, ``D = diag(1, 1, sqrt(scale))``).

    The other principal moments stay; a product of inertia with the third axis scales by
    ``sqrt(scale)``, so the inertia stays symmetric positive definite.
    """
    if scale == 1.0:
        return vehicle
    d = np.diag([1.0, 1.0, np.sqrt(scale)])
    return replace(vehicle, inertia=d @ np.asarray(vehicle.inertia, float) @ d)


def _refine_once(course: Course, start, kw: dict, intervals: int):
    """A velocity-heading refinement; from ``start`` flown slower when it does not converge."""
    try:
        return refine_min_time(course, start, max_iter=VELOCITY_FIRST_ITER, unconverged="raise",
                               intervals=intervals, **kw), ""
    except PlannerError as exc:
        if exc.status != "unconverged" or not hasattr(start, "stretched"):
            raise
        res = refine_min_time(course, start.stretched(VELOCITY_RETRY_STRETCH),
                              intervals=intervals, **kw)
        return res, f", from its start flown {VELOCITY_RETRY_STRETCH}x slower ({exc})"


def refine_direct(course: Course, start, opt: PlanOptions, kw: dict, intervals: int):
    """One direct refinement of ``start`` with ``intervals`` knot intervals, ``kw`` its arguments.

    Fixed and optimised heading: a single :func:`planners.direct.refine_min_time` solve.
    Velocity heading: a continuation in the yaw inertia, one solve per ``VELOCITY_YAW_STEPS``
    factor of ``J_33``, each started from the last, since started at the vehicle itself the
    solver finds a much slower lap or none; only the last solve (the vehicle itself) is the
    plan. Returns ``(result, note)``, the note saying how each step went (for the stage log).
    """
    if opt.heading != "velocity":
        return refine_min_time(course, start, intervals=intervals, **kw), ""
    note, done = "", []
    for scale in VELOCITY_YAW_STEPS:
        step = dict(kw, vehicle=yaw_inertia_scaled(kw["vehicle"], scale))
        try:
            res, how = _refine_once(course, start, step, intervals)
        except PlannerError as exc:
            raise PlannerError(f"velocity heading, yaw-inertia continuation at J_33 x {scale:g}: "
                               f"{exc}", status=exc.status) from exc
        if how:
            note += f", J_33 x {scale:g}{how}"
        done.append(res)
        start = res.trajectory
    laps = ", ".join(f"{scale:g}: {r.trajectory.duration:.2f} s"
                     for scale, r in zip(VELOCITY_YAW_STEPS, done, strict=True))
    res = replace(res, iterations=sum(r.iterations for r in done),
                  solves=sum(r.solves for r in done),
                  wall_time=sum(r.wall_time for r in done),
                  solve_time=sum(r.solve_time for r in done))
    return res, f"{note}; yaw-inertia continuation J_33 x {laps}"


def _best_refinement(course: Course, start, opt: PlanOptions, kw: dict):
    """One refinement per ``opt.intervals``; the fastest that succeeds (else the first error)."""
    best, note, first_error = None, "", None
    laps = []
    for n in opt.intervals:
        try:
            res, how = refine_direct(course, start, opt, kw, n)
        except PlannerError as exc:
            first_error = first_error or exc
            laps.append(f"{n}: failed")
            continue
        laps.append(f"{n}: {res.trajectory.duration:.2f} s")
        if best is None or res.trajectory.duration < best.trajectory.duration:
            best, note = res, how
    if best is None:
        raise first_error
    if len(laps) > 1:
        note += f"; knot intervals {', '.join(laps)}"
    return best, note


def _plan_direct(ctx: PlanContext, t_start: float, given: PlanResult | None,
                 stages: StageLog) -> PlanResult:
    """A start trajectory, then :func:`planners.direct.refine_min_time`.

    Fixed heading: the stage-1 trajectory (boundary mapping values). Optimised heading: the
    whole ``bspline`` plan with that heading, which is feasible and inside the cone (from the
    stage-1 trajectory the refinement was 4x slower and found a slower local optimum), refined
    once per
    ``PlanOptions.intervals`` (112 and 168 knot intervals), the faster kept. Velocity heading:
    the same ``bspline`` optimised-heading plan, then a continuation in the yaw inertia
    (``VELOCITY_YAW_STEPS``): the heading must turn with the planar velocity, and the yaw
    authority is what sets the lap (``J_33 / c_kf`` = 172 N of differential thrust per
    rad/s^2), so the first solve is for the vehicle with a tenth of its ``J_33``, where the
    velocity heading costs little, and each next solve, for a heavier yaw axis, starts from
    the last; only the last (the vehicle itself) is the plan. The last steps are finer: with
    coarse ones a layout jumped to a slower branch. Started at the vehicle itself IPOPT found
    a much slower lap, or none (the laps of each step and of each start: ``docs/results.md``).
    A step whose first solve has not converged in ``VELOCITY_FIRST_ITER``
    iterations starts again from its start flown ``VELOCITY_RETRY_STRETCH`` times slower.
    """
    opt, veh, course = ctx.options, ctx.vehicle, ctx.course
    if given is not None:
        start, mapping = given.trajectory, given.mapping
        list.extend(stages, given.stages)
    elif opt.heading == "fixed":
        lam0, lam1, s1 = boundary_stage(ctx)
        mapping = boundary_mapping(lam0, lam1, kind="bspline", grade=ctx.grade,
                                   n_values=opt.n_values)
        start = MappedTrajectory(path=ctx.path, heading=ctx.heading, mapping=mapping,
                                 vehicle=veh, course=course)
        stages.append(s1)
    else:
        left = ctx.deadline - time.perf_counter()
        if left <= 0:
            raise BudgetExceeded("direct start")
        base = plan(course, replace(opt, heading="optimised", method="bspline",
                                    time_budget=left), vehicle=veh, progress=stages.progress)
        start, mapping = base.trajectory, base.mapping
        list.extend(stages, base.stages)
    if opt.thrust_max is not None:  # ctx.limits has it already
        veh = replace(veh, thrust_max=float(opt.thrust_max))
    t0 = time.perf_counter()
    kw = dict(vehicle=veh, yaw=opt.yaw, max_speed=opt.max_speed, max_accel=opt.max_accel,
              check_hz=opt.check_hz, heading=opt.heading, heading_tol=opt.heading_tol,
              min_planar_speed=opt.min_planar_speed, deadline=ctx.deadline)
    ctx.stage = "direct"
    res, note = _best_refinement(course, start, opt, kw)
    converged = res.status.split(",")[0] in CONVERGED
    if not converged and res.trajectory.duration > start.duration:
        # IPOPT stopped short (an iteration limit, a restoration failure) at a point that
        # passes the re-check but is slower than where it started: not a plan to return
        raise PlannerError(f"the direct refinement ended {res.status.split(',')[0]} at a "
                           f"{res.trajectory.duration:.2f}-s lap, slower than its "
                           f"{start.duration:.2f}-s start; plan with method 'bspline' or "
                           "another direct_intervals", status="unconverged")
    stages.append(StageResult("direct", res.trajectory.duration, time.perf_counter() - t0,
                              res.iterations, f"{res.status}, {res.solves} solves{note}",
                              converged, "IPOPT tol 1e-6 (acceptable 1e-4)"))
    return PlanResult(res.trajectory, replace(ctx.waypoints, path=ctx.path), mapping,
                      list(stages), opt, time.perf_counter() - t_start, res.check)  # 1 kHz

