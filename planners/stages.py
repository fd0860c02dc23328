"""The thesis's planning stages (6.2): boundary values, mapping values, mapping and path together.

* :func:`boundary_stage`: the doubling-and-refinement search of Figure 6.2.
* :func:`optimise_values`: the interior and all-value stages (SLSQP with hard constraints and
  the exact constraint Jacobian, or the thesis's penalty cost).
* :func:`optimise_waypoint_path`: the joint mapping-value and waypoint-parameter stage (beyond
  the thesis; its waypoint-parameter columns differentiate the path solve,
  :mod:`planners.path_sensitivity`; :mod:`planners.path_nlp` moves the path's coefficients
  instead).
* :func:`heuristic_stage`: the node-by-node reduction of 6.2.3.1.

Each returns a :class:`~planners.options.StageResult` with its solver's convergence status.
"""

from __future__ import annotations

import time

import numpy as np
from scipy.optimize import minimize

from planners.clearance import Clearance
from planners.context import (
    PlanContext,
    condition_path,
    constraint_rows,
    value_jacobian,
)
from planners.errors import PlannerError
from planners.mapping import (
    boundary_mapping,
    make_mapping,
)
from planners.options import StageResult, accept_tol
from planners.path_sensitivity import tau_derivatives, velocity_heading_derivatives
from planners.retime import bracket, stretch_until
from planners.virtual import solve_path

__all__ = ["boundary_stage", "heuristic_stage", "optimise_values", "optimise_waypoint_path"]

#: restarts of the waypoint-parameter stage's SLSQP after a failed line search, and the least
#: relative shortening of the lap that earns another
PATH_RESTARTS = 6
PATH_RESTART_GAIN = 1e-6

#: the path stage's fallback iterate may miss a row by this much (N, or m/s, m/s^2): the values'
#: restore that follows puts it back inside
ITERATE_SLACK = 0.05
#: the values stages keep each mapping value below this times the start's largest: a step far
#: outside the thrust rows (1/lambda^2) once took SLSQP to a 1e11 s lap it called converged
VALUE_CEILING = 10.0
CUT_ROUNDS = 2  # path-stage runs again with the rows where its result entered a ring or sphere
#: the values' re-timing (the penalty optimum, a start just outside the rows): x1.05 steps below
#: 4 until one is feasible, then 20 bisections
STRETCH = bracket(1.05, 4.0, bisections=20)


def _stretch(feasible, x: np.ndarray) -> float:
    """The smallest factor ``>= 1`` that makes ``x`` feasible (:data:`STRETCH`, capped near 4)."""
    return stretch_until(lambda k: feasible(x * k), STRETCH).factor


def _restarted_slsqp(fun, x0, weights, bounds, cons, cjac, record, max_iter: int, best: dict, *,
                     restart_on: tuple[int, ...], inside, lap_of):
    """SLSQP (linear cost ``weights @ x``), restarted while a restart shortens the lap.

    After a run that ends with a status in ``restart_on`` (a failed line search on a stale
    BFGS estimate, far from the optimum), another starts: from where it stopped when
    ``inside(x)``, else from ``best["x"]``, the fastest nearly feasible iterate ``record``
    keeps. Restarts end at another status, after :data:`PATH_RESTARTS`, or when ``lap_of(res)``
    shortens by at most :data:`PATH_RESTART_GAIN`. Returns ``(res, runs, iterations)``.
    """
    laps, runs, iterations, x_run = [], 0, 0, x0
    while True:
        res = minimize(fun, x_run, method="SLSQP", jac=lambda x: weights, bounds=bounds,
                       constraints=[{"type": "ineq", "fun": cons, "jac": cjac}],
                       options={"maxiter": max_iter, "ftol": 1e-9}, callback=record)
        runs, iterations = runs + 1, iterations + res.nit
        laps.append(lap_of(res))
        if (res.status not in restart_on or runs > PATH_RESTARTS
                or (runs > 1 and laps[-2] - laps[-1] <= PATH_RESTART_GAIN * laps[-1])):
            return res, runs, iterations
        x_run = res.x if inside(res.x) or best["x"] is None else best["x"]


def _straight_and_free(ctx: PlanContext) -> bool:
    """Whether the path is a straight line at constant virtual speed with nothing to bound it.

    That is: no interior waypoint, a constant heading, no speed bound, and end conditions such a
    line meets (no velocity, higher orders zero).

    Both path kinds then solve to that line exactly (it has no snap and the least ``int |P'|^2``),
    so no thrust limit bounds the lap; decided from the data, not from the solve's round-off
    (the piecewise solve leaves ~1e-5 relative curvature, enough to fake a finite lap).
    """
    if len(ctx.path.tau) > 2 or ctx.limits.max_speed is not None:
        return False
    ends = np.stack([ctx.course.start.derivatives, ctx.course.finish.derivatives])
    higher = ends[:, 1:]
    if np.isfinite(ends[:, 0]).any() or np.any(higher[np.isfinite(higher)] != 0.0):
        return False
    return bool(np.ptp(ctx.ders[1][0]) == 0.0)


def _unbounded(why: str) -> PlannerError:
    return PlannerError(
        f"stage 1: the lap has no lower bound ({why}): with free start/finish derivatives the "
        "path needs no thrust change at any speed; give the start a velocity (e.g. velocity = "
        "[0, 0, 0] in [start]), a gate to pass or a speed bound", status="unbounded")


def boundary_stage(ctx: PlanContext) -> tuple[float, float, StageResult]:
    """Boundary mapping values: doubling, then bisection on each half (Figure 6.2)."""
    t0 = time.perf_counter()
    opt = ctx.options
    ctx.stage = "boundary"
    n_eval0 = ctx.evaluations
    lam = [1.0, 1.0]
    converged = False
    bad = [0.0, 0.0]  # largest value known infeasible on that half (0: none)
    good: list[float | None] = [None, None]
    kind = "polynomial" if opt.method in ("polynomial", "heuristic") else "bspline"
    ctx.set_boundary(1.0, 1.0)
    if _straight_and_free(ctx):
        raise _unbounded("the path is a straight line flown at constant virtual speed and "
                         "nothing bounds its speed")
    for _ in range(80):
        ctx.set_boundary(lam[0], lam[1])
        m = boundary_mapping(lam[0], lam[1], kind=kind, grade=ctx.grade, n_values=2)
        feas = ctx.feasibility(m)
        halves = feas.half_costs()
        for s in (0, 1):
            if halves[s] > 0:
                bad[s] = lam[s]
            else:
                good[s] = lam[s] if good[s] is None else min(good[s], lam[s])
        if any(g is None for g in good):
            for s in (0, 1):
                if good[s] is None:
                    lam[s] *= 2.0
            if max(lam) > 1e6:
                break
            continue
        # refinement: bisect each side between its infeasible and feasible values
        peak = np.nanmax(feas.thrusts) if np.isfinite(feas.thrusts).any() else np.inf
        done = []
        for s in (0, 1):
            step_small = (good[s] - bad[s]) <= opt.boundary_step_tol * good[s]
            done.append(step_small)
        near_limit = feas.cost == 0 and peak >= ctx.limits.thrust_max - opt.boundary_thrust_tol
        if all(done) or (near_limit and lam == [good[0], good[1]]):
            converged = True
            break
        lam = [0.5 * (bad[s] + good[s]) if not done[s] else good[s] for s in (0, 1)]
    if any(g is None for g in good):
        raise PlannerError(
            "stage 1 found no feasible boundary mapping values (lambda grew past 1e6): the "
            "course's boundary conditions or gates cannot be flown within the thrust limits; "
            "relax the start/finish derivatives or the speed/acceleration bounds",
            status="infeasible",
        )
    if min(good) < 1e-6:
        raise _unbounded(f"lambda fell to {min(good):.3g} and every value stayed feasible")
    lam = [good[0], good[1]]
    # the halves interact: make sure the pair is feasible as a whole
    for _ in range(80):  # up to 1.1^80 ~ 2000x
        ctx.set_boundary(lam[0], lam[1])
        m = boundary_mapping(lam[0], lam[1], kind=kind, grade=ctx.grade, n_values=2)
        feas = ctx.feasibility(m)
        if feas.cost == 0:
            break
        h = feas.half_costs()
        lam = [lam[s] * (1.1 if h[s] > 0 else 1.0) for s in (0, 1)]
    else:
        raise PlannerError("stage 1 could not make both halves feasible together",
                           status="infeasible")
    res = StageResult("boundary", m.duration, time.perf_counter() - t0, ctx.evaluations - n_eval0,
                      f"lambda(0)={lam[0]:.4g}, lambda(1)={lam[1]:.4g}", converged,
                      f"bisection to {opt.boundary_step_tol:g} relative or "
                      f"{opt.boundary_thrust_tol:g} N of the limit, 80 steps")
    return lam[0], lam[1], res


def optimise_values(ctx: PlanContext, values: np.ndarray, free: np.ndarray, kind: str, name: str,
                    tau_extra: np.ndarray | None = None, start_any: bool = False,
                    history: list | None = None) -> tuple[np.ndarray, StageResult]:
    """Stage 2/3 optimisation of the mapping values marked ``free``.

    The result replaces ``values`` only when it is feasible and (unless ``start_any``, for an
    infeasible start) not slower. ``history``, when given, receives the lap time of every
    optimiser iterate (the 6.2.4 convergence study).
    """
    t0 = time.perf_counter()
    opt = ctx.options
    ctx.stage = name
    n_eval0 = ctx.evaluations
    values = np.array(values, dtype=float)
    moves_boundary = bool(free[0] or free[-1]) and ctx.depends_on_lambda
    if moves_boundary and (opt.heading == "optimised" or ctx.path_owns_ends):
        # re-optimising the heading spline inside every cost evaluation is too slow, and a
        # path from the path stage meets the boundary conditions at its own boundary values
        # (re-solving it would replace it): keep them (and so the path) fixed in those cases
        free = free.copy()
        free[0] = free[-1] = False
    tau = ctx.tau if tau_extra is None else np.union1d(ctx.tau, tau_extra)

    def build(x):
        v = values.copy()
        v[free] = x
        return v

    def feas_of(x):
        v = build(x)
        if v[0] <= 0 or v[-1] <= 0:
            return None, None
        if moves_boundary:
            ctx.set_boundary(v[0], v[-1], reoptimise=False)
        m = ctx.mapping(kind, v)
        return m, ctx.feasibility(m, None if tau_extra is None else tau)

    x0 = values[free]

    def feasible(x):
        m_x, f_x = feas_of(x)
        return m_x is not None and f_x.cost <= accept_tol(opt)

    best = {"x": None, "lap": np.inf}  # the fastest iterate inside every row

    def record(xk, *_):
        xk = np.array(xk)
        if history is not None:
            history.append(ctx.mapping(kind, build(xk)).duration)
        m_k, f_k = feas_of(xk)
        if m_k is not None and m_k.duration < best["lap"] and f_k.cost <= accept_tol(opt):
            best.update(x=xk, lap=m_k.duration)

    if opt.solver == "slsqp":
        def fun(x):
            m = ctx.mapping(kind, build(x)) if min(build(x)[[0, -1]]) > 0 else None
            return m.duration if m is not None else 1e9

        def cons(x):
            m, feas = feas_of(x)
            if m is None:  # invalid point: every row violated (same length as a valid one)
                return -np.ones(n_rows)
            return constraint_rows(feas, m, ctx.limits)

        m_start, f_start = feas_of(x0)
        if m_start is None:
            raise PlannerError("the mapping values to optimise are not positive",
                               status="infeasible")
        n_rows = len(constraint_rows(f_start, m_start, ctx.limits))
        idx = np.flatnonzero(free)
        # columns that move the boundary values also move the path (and a velocity heading)
        moving = moves_boundary & ((idx == 0) | (idx == len(values) - 1))

        def cjac(x):
            v = build(x)
            if min(v[0], v[-1]) <= 0:  # an invalid point's rows are constant (see cons)
                return np.zeros((n_rows, len(x)))
            if moves_boundary:
                ctx.set_boundary(v[0], v[-1], reoptimise=False)  # x's path
            ders = ctx.ders if tau_extra is None else (ctx.path.derivatives(tau, 4),
                                                       ctx.heading.derivatives(tau, 2))
            return value_jacobian(ctx, kind, v, idx, tau, ders, moving=moving)

        weights = ctx.basis(kind, len(values), ctx.tau)[1][free]  # T = w @ values
        # as in the path stage, a failed line search (8) or an incompatible linearisation (4)
        # far from the optimum is a stale BFGS estimate: restart where it stopped while that
        # shortens the lap
        def inside(x):
            m_r, f_r = feas_of(x)
            return m_r is not None and f_r.cost <= ITERATE_SLACK

        res, runs, iterations = _restarted_slsqp(
            fun, x0, weights, [(1e-3, VALUE_CEILING * float(x0.max()))] * int(free.sum()),
            cons, cjac, record, opt.max_iter, best, restart_on=(4, 8, 9), inside=inside,
            lap_of=lambda r: min(float(r.fun), best["lap"]))
        x = res.x
        msg = str(res.message)
        solver = (f"SLSQP ftol 1e-9, {iterations} iterations in {runs} runs of at most "
                  f"{opt.max_iter}")
        converged = bool(res.success)
        m_x, f_x = feas_of(x)
        if best["x"] is not None and not (m_x is not None and f_x.cost <= accept_tol(opt)):
            x, converged = best["x"], False  # not the point SLSQP converged to
            msg += f" (ended outside the constraints: its fastest feasible iterate, {best['lap']:.3f} s)"
    else:
        def jm(x):
            m, feas = feas_of(x)
            if m is None:
                return 1e12
            jf = feas.cost
            return opt.j_time * m.duration + opt.j_feasibility * (jf**2 if np.isfinite(jf)
                                                                  else 1e10)

        res = minimize(jm, x0, method="Powell", bounds=[(1e-3, None)] * int(free.sum()),
                       options={"maxiter": opt.max_iter, "maxfev": 20 * opt.max_iter,
                                "xtol": 1e-4, "ftol": 1e-9},
                       callback=record)
        x = res.x
        msg, converged = str(res.message), bool(res.success)
        solver = f"Powell xtol 1e-4 ftol 1e-9, {res.nit}/{opt.max_iter} iterations"
        # the penalty optimum may violate the limits slightly (5.3.2, 6.2.1): stretch it in
        # time, free values only, by the smallest factor that makes it feasible again
        m_x, f_x = feas_of(x)
        if m_x is not None and f_x.cost > accept_tol(opt):
            hi = _stretch(feasible, x)
            x = x * hi
            msg += f" (stretched x{hi:.4f} to restore feasibility)"
    # accept the optimum unless it is worse than the start (violations within the solver's
    # tolerance are covered by the optimisation margin and the final re-check)
    m_c, f_c = feas_of(x)
    m_0, f_0 = feas_of(x0)
    ok_c = m_c is not None and f_c.cost <= accept_tol(opt)
    ok_0 = m_0 is not None and f_0.cost <= accept_tol(opt)
    if m_0 is not None and not ok_0 and not start_any:
        # a start just outside the rows (stage 1 stops within 0.05 N): the optimum must beat
        # it stretched to feasibility, not any feasible point (SLSQP once ended at a 1e11 s lap)
        k = _stretch(feasible, x0)
        if feasible(x0 * k):
            m_0, ok_0 = ctx.mapping(kind, build(x0 * k)), True
    if ok_c and (start_any or not ok_0 or m_c.duration <= m_0.duration):
        final = build(x)
    else:
        final = values
        converged = converged and ok_c  # an infeasible optimum is not a converged stage
        msg += " (kept the start: the optimum was not better)"
    if moves_boundary:
        ctx.set_boundary(final[0], final[-1], reoptimise=False)
    m = ctx.mapping(kind, final)
    return final, StageResult(name, m.duration, time.perf_counter() - t0,
                              ctx.evaluations - n_eval0, msg, converged, solver)



def optimise_waypoint_path(ctx: PlanContext, values: np.ndarray, kind: str
                           ) -> tuple[np.ndarray, StageResult]:
    """Mapping values and interior waypoint parameters together, minimising T (SLSQP).

    The rows: the thrusts (and speed, acceleration bounds) on the grid, the parameters' order,
    and :class:`planners.clearance.Clearance` out of the rings and spheres; where the result
    still enters one between the samples, those samples join (at most :data:`CUT_ROUNDS`).
    """
    t0 = time.perf_counter()
    ctx.stage = "path"
    n_eval0 = ctx.evaluations
    opt = ctx.options
    base_path, base_heading = ctx.path, ctx.heading
    positions = ctx.waypoints.positions
    nv, tau0 = len(values), base_path.tau.copy()
    nt = len(tau0) - 2
    keep_heading = base_heading if opt.heading == "optimised" else None
    gap = 1e-3
    memo: dict = {}

    def use(x):
        v, ti = x[:nv], x[nv:]
        key = (tuple(ti), v[0], v[-1])
        if memo.get("key") != key:
            start, end = ctx.conditions(v[0], v[-1])
            path = solve_path(positions, np.concatenate([[0.0], ti, [1.0]]), start, end,
                              kind=opt.path_kind, check_condition=False)
            ctx.set_path(path, heading=keep_heading)
            memo["key"] = key
        return v

    def fun(x):
        return ctx.mapping(kind, x[:nv]).duration

    def order_rows(x):
        """The waypoint parameters' ordering rows, and whether ``x`` can be evaluated."""
        order = np.diff(np.concatenate([[0.0], x[nv:], [1.0]])) - gap
        return order, not (np.any(order <= 0) or x[0] <= 0 or x[nv - 1] <= 0)

    def cons(x):
        order, ok = order_rows(x)
        invalid = np.concatenate([-np.ones(n_rows + len(clear["rows"])), order])
        if not ok:
            return invalid
        try:
            v = use(x)
        except (PlannerError, ValueError):
            return invalid
        m = ctx.mapping(kind, v)
        return np.concatenate([constraint_rows(ctx.feasibility(m), m, ctx.limits),
                               clear["rows"].rows(ctx.path), order])

    x0 = np.concatenate([values, tau0[1:-1]])
    m0 = ctx.mapping(kind, values)
    n_rows = len(constraint_rows(ctx.feasibility(m0), m0, ctx.limits))
    # the gates' rings and the spheres, on the side the starting path keeps (cut rounds add more)
    clear = {"rows": Clearance.around(base_path, ctx.course)}
    if nt == 0 and not ctx.depends_on_lambda:  # no gate and fixed boundary values
        return values, StageResult("path", m0.duration, time.perf_counter() - t0,
                                   ctx.evaluations - n_eval0,
                                   "skipped: a course without gates has no interior waypoint to "
                                   "move (rejected: kept the path)", True, "none")
    # the ordering rows are linear in the waypoint parameters: t_1 - 0, t_2 - t_1, ..., 1 - t_nt
    order_jac = np.zeros((nt + 1, nv + nt))
    order_jac[np.arange(nt), nv + np.arange(nt)] = 1.0
    order_jac[np.arange(1, nt + 1), nv + np.arange(nt)] = -1.0
    moving = np.zeros(nv, dtype=bool)
    moving[[0, -1]] = ctx.depends_on_lambda  # boundary values that scale eq. 6.9's conditions

    def cjac(x):
        """Exact: the values' columns, the waypoint parameters' through the path solve."""
        order, ok = order_rows(x)
        rows = clear["rows"]
        n_clear = len(rows)
        jac = np.zeros((n_rows + n_clear + nt + 1, nv + nt))
        jac[n_rows + n_clear:] = order_jac
        if not ok:  # an invalid point's rows are constant (see cons)
            return jac
        try:
            v = use(x)
        except (PlannerError, ValueError):
            return jac
        d_paths = tau_derivatives(ctx.path, ctx.tau)[:, 1:5]
        d_headings = (velocity_heading_derivatives(ctx.path, ctx.tau)
                      if opt.heading == "velocity" else None)
        jac[:n_rows] = value_jacobian(ctx, kind, v, np.arange(nv), ctx.tau, ctx.ders,
                                      moving=moving, boundary=(v[0], v[-1]), d_paths=d_paths,
                                      d_headings=d_headings)
        if n_clear:
            at = slice(n_rows, n_rows + n_clear)
            jac[at, nv:] = rows.jacobian(ctx.path)
            s_clear = rows.samples(ctx.path)
            p_clear = ctx.path(s_clear) if moving.any() else None
            for c in np.flatnonzero(moving):  # a boundary value moves the path too
                d_path = condition_path(ctx, int(c), (v[0], v[-1]))
                jac[at, c] = rows.moves(p_clear, d_path(s_clear)[None])[0]
        return jac

    weights = np.r_[ctx.basis(kind, nv, ctx.tau)[1], np.zeros(nt)]  # T = w @ values
    best = {"x": None, "lap": np.inf}  # the fastest iterate nearly inside every row

    def record(xk):
        xk = np.array(xk)
        if order_rows(xk)[1] and fun(xk) < best["lap"] and cons(xk).min() >= -ITERATE_SLACK:
            best.update(x=xk, lap=fun(xk))

    # SLSQP's line search fails on this stage far from its optimum (its BFGS estimate of the
    # Lagrangian's curvature in the waypoint parameters goes stale); a restart from where it
    # stopped, with a fresh estimate, goes on. Restarts end at convergence, when a restart no
    # longer shortens the lap, or after PATH_RESTARTS. Near the optimum the iterates stay
    # ~1e-6 N outside the rows, too far for SLSQP's own test; a last run from the restored
    # (feasible) point then passes it.
    counts = {"iterations": 0, "runs": 0}

    def search(x_run):
        """Restarted SLSQP from ``x_run``: its result and the point to settle (see above)."""
        best.update(x=None, lap=np.inf)  # the rows may have changed (cut rounds)
        # a restart from outside the rows (a line search can step past the waypoint
        # parameters' order) starts from the fastest nearly feasible iterate instead
        res, runs, iterations = _restarted_slsqp(
            fun, x_run, weights, [(1e-3, None)] * nv + [(gap, 1.0 - gap)] * nt, cons, cjac,
            record, opt.max_iter, best, restart_on=(8,),
            inside=lambda x: order_rows(x)[1] and cons(x).min() >= -ITERATE_SLACK,
            lap_of=lambda r: float(r.fun))
        counts["iterations"] += iterations
        counts["runs"] += runs
        x_end, note = res.x, ""
        if best["x"] is not None and not (order_rows(x_end)[1]
                                          and cons(x_end).min() >= -ITERATE_SLACK):
            # SLSQP stopped outside its constraints (a failed line search can end there, where
            # round-off picks): take its fastest iterate nearly inside them (the restore below
            # makes it feasible) instead
            x_end = best["x"]
            note = f" (ended outside the constraints: its fastest feasible iterate, {best['lap']:.3f} s)"
        return res, x_end, note

    def settle(x_end):
        """The path at ``x_end`` checked and its values made feasible: (values, feasible, note)."""
        try:
            v = use(x_end)
            if keep_heading is not None:  # re-fit the heading band to the new path
                ctx.set_path(ctx.path)
            pts = ctx.path(np.linspace(0.0, 1.0, 4001))
            collision_free = not ctx.course.in_collision(pts).any()
            passes = ctx.course.passages(pts).count == len(ctx.course.gates)
            if not (collision_free and passes):
                return v, False, f" [collision_free={collision_free} gates_passed={passes}]"
            # SLSQP may stop marginally infeasible: restore feasibility on the new path with a
            # values-only solve, then compare lap times
            ctx.lam = (v[0], v[-1])
            v, _ = optimise_values(ctx, v, np.ones(nv, dtype=bool), kind, "restore", start_any=True)
            m = ctx.mapping(kind, v)
            feasible = ctx.feasibility(m).cost <= accept_tol(opt)
            return v, feasible, f" [feasible={feasible} T={m.duration:.3f}]"
        except (PlannerError, ValueError) as exc:
            return None, False, f" [{exc}]"

    res, x_end, note = search(x0)
    v, feasible, settled = settle(x_end)
    msg, converged = str(res.message) + note + settled, bool(res.success)
    for _ in range(CUT_ROUNDS):  # the path entered a ring or sphere between the rows' samples
        try:
            use(x_end)
        except (PlannerError, ValueError):
            break
        if feasible or not ctx.course.in_collision(ctx.path(np.linspace(0.0, 1.0, 4001))).any():
            break
        clear["rows"] = clear["rows"].cut(ctx.path, ctx.course)
        res, x_end, note = search(x_end)
        v, feasible, settled = settle(x_end)
        msg += f"; with {len(clear['rows'])} clearance rows: {res.message}{note}{settled}"
        converged = bool(res.success)
    if feasible and not converged:
        res2, x_end2, note = search(np.r_[v, x_end[nv:]])
        v2, feasible2, settled = settle(x_end2)
        msg += f"; from the restored point: {res2.message}{note}{settled}"
        if feasible2:
            v, converged = v2, bool(res2.success)
        else:  # back to the first run's settled point
            v, feasible, _ = settle(x_end)
    accepted = feasible and ctx.mapping(kind, v).duration < fun(x0)
    if accepted:
        values = v
    else:
        ctx.set_path(base_path, heading=base_heading)
        msg += " (rejected: kept the previous path)"
    return values, StageResult("path", ctx.mapping(kind, values).duration,
                               time.perf_counter() - t0, ctx.evaluations - n_eval0, msg,
                               converged,
                               f"SLSQP ftol 1e-9, {counts['iterations']} iterations in "
                               f"{counts['runs']} runs of at most {opt.max_iter}, "
                               + "exact Jacobian")


def heuristic_stage(ctx: PlanContext, values: np.ndarray, name: str, first: bool
                    ) -> tuple[np.ndarray, StageResult]:
    """6.2.3.1: reduce each node value as far as feasibility allows."""
    t0 = time.perf_counter()
    ctx.stage = name
    n_eval0 = ctx.evaluations
    v = np.array(values, dtype=float)
    n = len(v)
    interior = list(range(1, n - 1))
    if first:  # alternate from the ends inwards
        order = []
        lo, hi = 0, len(interior) - 1
        while lo <= hi:
            order.append(interior[lo])
            if hi != lo:
                order.append(interior[hi])
            lo, hi = lo + 1, hi - 1
        sweeps = [order]
    else:
        sweeps = [interior] * 20

    def feasible(vals):
        if np.any(vals <= 0):
            return False
        try:
            return ctx.feasibility(make_mapping("polynomial", vals)).cost == 0
        except PlannerError:
            return False

    for sweep in sweeps:
        improved = False
        for i in sweep:
            step = 0.5 * v[i]
            while step >= ctx.options.heuristic_step:
                trial = v.copy()
                trial[i] -= step
                if feasible(trial):
                    v = trial
                    improved = True
                else:
                    step *= 0.5
        if not first and not improved:
            break
    m = make_mapping("polynomial", v)
    return v, StageResult(name, m.duration, time.perf_counter() - t0, ctx.evaluations - n_eval0,
                          "", True, f"halving each value's step to {ctx.options.heuristic_step:g}")


