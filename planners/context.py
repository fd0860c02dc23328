"""The staged planner's working state and its constraint rows (thesis 6.2).

:class:`PlanContext` holds the course, the options, the waypoints, the virtual path and heading
with their derivatives on the feasibility grid, and the time budget; it evaluates a mapping's
feasibility there. The constraint rows (rotor thrusts, speed and acceleration bounds) and their
exact Jacobian with respect to the mapping values (the per-sample CasADi Jacobian times the
mapping's basis, which is linear in its values) live here too, next to the grid they are built
on, exact also in the boundary values that scale eq. 6.9's path conditions (fixed heading).
The waypoint-parameter stage's path columns (:func:`planners.stages.optimise_waypoint_path`) take the
path solve's exact derivative (:mod:`planners.path_sensitivity`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

from planners.errors import BudgetExceeded, PlannerError
from planners.feasibility import (
    Feasibility,
    Limits,
    evaluate,
)
from planners.heading import HeadingProfile, fixed_heading, optimise_heading, velocity_heading
from planners.mapping import (
    Mapping,
    make_mapping,
    mapping_basis,
)
from planners.options import PlanOptions
from planners.path_sensitivity import velocity_heading_derivatives
from planners.symbolic import SAMPLE_ROWS, sample_function
from planners.tau import optimise_tau
from planners.virtual import VirtualPath, solve_path, virtual_conditions
from planners.wsa import WaypointSet, check_obstacles, select_waypoints
from quadrace_env.course import Course
from quadrace_env.vehicle import Vehicle, load_vehicle

__all__ = ["PlanContext", "check_plan", "condition_path", "constraint_rows", "make_context",
           "sample_rows", "value_jacobian"]

MAX_CHECK_SAMPLES = 50_000_000  # the 1 kHz re-check of a lap up to about 14 h

@dataclass(eq=False)
class PlanContext:
    """The path, heading and their derivatives on the grid, rebuilt when boundary values move."""

    course: Course
    options: PlanOptions
    vehicle: Vehicle
    limits: Limits
    waypoints: WaypointSet
    tau: np.ndarray
    lam: tuple[float, float] = (1.0, 1.0)
    path: VirtualPath | None = None
    heading: HeadingProfile | None = None
    ders: tuple[np.ndarray, np.ndarray] | None = None
    depends_on_lambda: bool = False
    path_owns_ends: bool = False  # the path stage's path: boundary values no longer re-solve it
    evaluations: int = 0
    deadline: float = np.inf  # time.perf_counter() value of the end of the time budget
    stage: str = "setup"  # the stage running, named when the budget runs out
    cache: dict = field(default_factory=dict)

    @property
    def grade(self) -> float:
        """B-spline mapping knot grading (:attr:`PlanOptions.knot_grade`)."""
        return self.options.knot_grade

    def mapping(self, kind: str, values: np.ndarray) -> Mapping:
        """The mapping of ``kind`` with this context's knots."""
        return make_mapping(kind, values, grade=self.grade)

    def basis(self, kind: str, n_values: int, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:func:`planners.mapping.mapping_basis` on ``tau`` with this context's knots, cached.

        The grid changes only with the re-check's extra samples.
        """
        key = (kind, n_values, tau.tobytes())
        if key not in self.cache:
            if len(self.cache) > 8:
                self.cache.clear()
            self.cache[key] = mapping_basis(kind, n_values, tau, grade=self.grade)
        return self.cache[key]

    def conditions(self, lam0: float, lam1: float):
        """The virtual start and finish conditions for boundary values ``lam0``, ``lam1``."""
        return (virtual_conditions(self.course.start.derivatives, lam0),
                virtual_conditions(self.course.finish.derivatives, lam1))

    def set_boundary(self, lam0: float, lam1: float, *, reoptimise: bool = True) -> None:
        """Re-solve the virtual path for new boundary mapping values (eq. 6.9) if needed.

        Not a path of the path stage (``path_owns_ends``): it meets the conditions itself.
        """
        if self.path_owns_ends and self.path is not None:
            self.lam = (lam0, lam1)
            return
        if self.path is not None and (not self.depends_on_lambda or (lam0, lam1) == self.lam):
            return
        start, end = self.conditions(lam0, lam1)
        if self.path is not None and np.array_equal(start, self.path.start, equal_nan=True) \
                and np.array_equal(end, self.path.end, equal_nan=True):
            self.lam = (lam0, lam1)  # e.g. only lambda(1) moved and the finish is at rest
            return
        wp = self.waypoints
        if reoptimise or self.path is None:
            res = optimise_tau(wp.positions, start, end, tau0=wp.path.tau,
                               kind=self.options.path_kind)
            path = res.path
        else:
            path = solve_path(wp.positions, self.path.tau, start, end,
                              kind=self.options.path_kind, check_condition=False)
        self.path = path
        self.lam = (lam0, lam1)
        self.heading = _heading(path, self.options)
        self.ders = (path.derivatives(self.tau, 4), self.heading.derivatives(self.tau, 2))

    def set_path(self, path: VirtualPath, *, heading: HeadingProfile | None = None) -> None:
        """Use ``path`` (and recompute the heading unless one is given)."""
        self.path = path
        self.heading = heading if heading is not None else _heading(path, self.options)
        self.ders = (path.derivatives(self.tau, 4), self.heading.derivatives(self.tau, 2))

    def feasibility(self, mapping: Mapping, tau: np.ndarray | None = None, *,
                    limits: Limits | None = None) -> Feasibility:
        """Feasibility on the grid (cached derivatives) or on ``tau``.

        ``limits`` default to the margin-tightened ones.
        """
        self.evaluations += 1
        if time.perf_counter() > self.deadline:
            raise BudgetExceeded(self.stage)
        lim = self.limits if limits is None else limits
        if tau is None:
            return evaluate(*self.ders, mapping, self.tau, vehicle=self.vehicle, limits=lim)
        return evaluate(self.path.derivatives(tau, 4), self.heading.derivatives(tau, 2), mapping,
                        tau, vehicle=self.vehicle, limits=lim)


def _heading(path: VirtualPath, options: PlanOptions) -> HeadingProfile:
    if options.heading == "fixed":
        return fixed_heading(options.yaw)
    if options.heading == "velocity":
        return velocity_heading(path)
    return optimise_heading(path, tol=options.heading_tol, n_knots=options.heading_knots,
                            clamp_start=True, clamp_end=False).profile


def constraint_rows(feas: Feasibility, mapping: Mapping, limits: Limits) -> np.ndarray:
    """Inequality vector ``g >= 0``: rotor thrusts, speed/acceleration, lambda > 0."""
    st = feas.states
    return _limit_rows(feas.thrusts, st.x[1], st.x[2], mapping.spline(st.tau), st.tau, limits)


def _limit_rows(thrusts: np.ndarray, vel: np.ndarray, acc: np.ndarray, lam: np.ndarray,
                tau: np.ndarray, limits: Limits) -> np.ndarray:
    """``(..., rows)`` rows of :func:`constraint_rows`; non-finite rows read as violated (-1e6).

    From ``(..., N, 4)`` thrusts, ``(..., N, 3)`` velocity and acceleration and ``(..., N)``
    lambda. The speed/acceleration rows are the samples inside ``limits.interval``, so every member of
    a batch (and every iterate) has the same rows.
    """
    f = thrusts.reshape(thrusts.shape[:-2] + (-1,))
    g = [(limits.thrust_max - limits.margin) - f, f - (limits.thrust_min + limits.margin)]
    inside = (tau >= limits.interval[0]) & (tau <= limits.interval[1])
    if limits.max_speed is not None:
        g.append(limits.max_speed - np.linalg.norm(vel[..., inside, :], axis=-1))
    if limits.max_accel is not None:
        g.append(limits.max_accel - np.linalg.norm(acc[..., inside, :], axis=-1))
    g.append(lam - 1e-3)
    out = np.concatenate(g, axis=-1)
    return np.where(np.isfinite(out), out, -1e6)


def value_jacobian(ctx: PlanContext, kind: str, values: np.ndarray, cols: np.ndarray,
                   tau: np.ndarray, ders: tuple[np.ndarray, np.ndarray], *,
                   moving: np.ndarray | None = None, boundary: tuple[float, float] | None = None,
                   d_paths: np.ndarray | None = None, d_headings: np.ndarray | None = None
                   ) -> np.ndarray:
    """``(rows, len(cols) [+ C])``: the exact Jacobian of the rows in the mapping values ``cols``.

    ``lambda``'s derivatives are linear in the values (the basis), so a column is the
    per-sample Jacobian of thrusts and time derivatives in ``lambda`` (CasADi,
    :func:`planners.symbolic.sample_function`) times the basis. A column marked ``moving`` is a
    boundary value that also scales eq. 6.9's path conditions: the path solve is linear in its
    conditions, so the path's derivative is the path solved through zero waypoints with the
    conditions' derivative, and the column adds the per-sample Jacobian in the path's
    derivatives times it (and in the heading's, for a velocity heading, which follows the path:
    :func:`planners.path_sensitivity.velocity_heading_derivatives`); ``boundary`` is the
    path's ``(lambda(0), lambda(1))`` there (default ``ctx.lam``).
    ``d_paths`` ``(C, 4, N, 3)`` adds ``C`` columns after those, each a move of the path's
    derivatives (orders 1-4) on ``tau`` with the values held: the waypoint parameters'
    (:func:`planners.path_sensitivity.tau_derivatives`), with ``d_headings`` ``(C, 3, N)``
    the heading's move (orders 0-2) where it follows the path.
    Rows that read as violated for a non-finite value (:func:`_limit_rows`) are constant: 0.
    """
    basis, _ = ctx.basis(kind, len(values), tau)  # (4, N, n_values)
    moved = np.flatnonzero(np.zeros(len(cols), bool) if moving is None else moving)
    follows = ctx.options.heading == "velocity"
    # (16, N), (16, N, 4), and (16, N, 16) in the path's derivatives too where a column needs it
    out, d_lam, d_pl, d_h = sample_rows(ctx, basis, values, ders,
                                        path=moved.size > 0 or d_paths is not None,
                                        heading=follows and (moved.size > 0
                                                             or d_headings is not None))
    d = np.einsum("knr,rnc->knc", d_lam, basis[:, :, cols])  # (16, N, C)
    n = len(tau)
    d_pos = None if d_pl is None else d_pl[:, :, :12].reshape(16, n, 4, 3)
    for c in moved:
        d_path = condition_path(ctx, int(cols[c]), boundary)
        d[:, :, c] += np.einsum("knra,rna->kn", d_pos, d_path.derivatives(tau, 4)[1:5])
        if follows:
            d_head = velocity_heading_derivatives(
                ctx.path, tau, lambda s, r, p=d_path: p.derivatives(s, r)[None])
            d[:, :, c] += np.einsum("knh,hn->kn", d_h, d_head[0])
    lam_rows = basis[0][:, cols]
    if d_paths is not None:
        d_extra = np.einsum("knra,crna->knc", d_pos, d_paths)
        if d_headings is not None:
            d_extra += np.einsum("knh,chn->knc", d_h, d_headings)
        d = np.concatenate([d, d_extra], axis=2)
        lam_rows = np.concatenate([lam_rows, np.zeros((n, len(d_paths)))], axis=1)
    d_thrust = d[SAMPLE_ROWS["thrusts"]].transpose(1, 0, 2).reshape(4 * n, d.shape[2])
    jac = [-d_thrust, d_thrust]
    inside = (tau >= ctx.limits.interval[0]) & (tau <= ctx.limits.interval[1])
    for bound, name in ((ctx.limits.max_speed, "velocity"), (ctx.limits.max_accel,
                                                             "acceleration")):
        if bound is not None:
            vec, dvec = out[SAMPLE_ROWS[name]][:, inside], d[SAMPLE_ROWS[name]][:, inside]
            with np.errstate(invalid="ignore", divide="ignore"):
                norm = np.linalg.norm(vec, axis=0)[:, None]
                jac.append(-np.einsum("an,anc->nc", vec, dvec) / norm)
    jac.append(lam_rows)
    jac = np.concatenate(jac, axis=0)
    return np.where(np.isfinite(jac), jac, 0.0)


def condition_path(ctx: PlanContext, col: int, boundary: tuple[float, float] | None = None
                   ) -> VirtualPath:
    """d/d(boundary value) of the path: the solve through zero waypoints, conditions' derivative.

    The solve is linear in its conditions. ``col`` 0 is ``lambda(0)``, else ``lambda(1)``; the
    conditions are ``x^(r) lambda^r``, at the path's ``boundary`` values (default ``ctx.lam``).
    """
    path = ctx.path
    first = col == 0
    cond = (ctx.course.start if first else ctx.course.finish).derivatives
    lam = (ctx.lam if boundary is None else boundary)[0 if first else 1]
    r = np.arange(1, cond.shape[0] + 1)[:, None]
    d_cond = cond * r * lam ** (r - 1)

    def zero(c):
        return np.where(np.isfinite(c), 0.0, np.nan)

    start, end = (d_cond, zero(path.end)) if first else (zero(path.start), d_cond)
    return solve_path(np.zeros_like(path.waypoints), path.tau, start, end,
                      kind=ctx.options.path_kind, check_condition=False)


def sample_rows(ctx: PlanContext, basis: np.ndarray, values: np.ndarray,
                ders: tuple[np.ndarray, np.ndarray], *, path: bool = False,
                heading: bool = False
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]:
    """:func:`planners.symbolic.sample_function` and its Jacobian in ``lambda`` on the grid.

    With ``path`` also the Jacobian in the path's derivatives and ``lambda`` (about 3x the
    cost: the stages' inner loop asks for it only where the path moves), else None; with
    ``heading`` the one in the heading's ``(16, N, 3)``, else None.
    """
    lam = np.einsum("rnj,j->rn", basis, values)
    n = lam.shape[1]
    fun, jac, jac_pl, jac_h = sample_function(ctx.vehicle, n)
    p = ders[0][1:5].transpose(0, 2, 1).reshape(12, n)
    args = (p, ders[1], lam)
    ctx.evaluations += 1
    out = np.asarray(fun(*args))
    d_h = np.asarray(jac_h(*args)).reshape(16, n, 3) if heading else None
    if not path:
        return out, np.asarray(jac(*args)).reshape(16, n, 4), None, d_h
    d_pl = np.asarray(jac_pl(*args)).reshape(16, n, 16)
    return out, d_pl[:, :, 12:], d_pl, d_h


def check_plan(ctx: PlanContext, mapping: Mapping) -> tuple[Feasibility, np.ndarray]:
    """Feasibility at ``check_hz`` in time; returns it and the tau of violating samples."""
    if not mapping.duration * ctx.options.check_hz <= MAX_CHECK_SAMPLES:
        raise PlannerError(f"the stages ended at a {mapping.duration:.4g} s lap, too long to "
                           f"re-check at {ctx.options.check_hz:g} Hz: an optimiser diverged; "
                           "report the course and options", status="unconverged")
    t = np.arange(0.0, mapping.duration, 1.0 / ctx.options.check_hz)
    t = np.append(t, mapping.duration)
    tau = mapping.tau_at(t)
    feas = ctx.feasibility(mapping, tau, limits=replace(ctx.limits, margin=0.0))
    viol = np.maximum.reduce([feas.thrust_violation, feas.speed_violation, feas.accel_violation])
    return feas, tau[viol > 0]


def make_context(course: Course, options: PlanOptions, *, vehicle: Vehicle | None = None,
                 waypoints: WaypointSet | None = None) -> PlanContext:
    """The planner's working state for ``course``.

    Vehicle, limits (with the optimisation margin), waypoints (the WSA's unless given) and the
    feasibility grid. Used by :func:`plan` and by the studies that run single stages.
    """
    check_obstacles(course)
    veh = vehicle or load_vehicle(options.layout)
    limits = Limits.for_vehicle(veh, thrust_max=options.thrust_max, max_speed=options.max_speed,
                                max_accel=options.max_accel, interval=options.limit_interval,
                                margin=options.margin)
    start = virtual_conditions(course.start.derivatives)
    end = virtual_conditions(course.finish.derivatives)
    # the virtual boundary conditions scale with lambda^r (eq. 6.9) unless they are all 0/free
    depends = bool(np.any(np.nan_to_num(start) != 0) or np.any(np.nan_to_num(end) != 0))
    if waypoints is None:
        waypoints = select_waypoints(course, start=start, end=end, kind=options.path_kind)
    return PlanContext(course, options, veh, limits, waypoints,
                       np.linspace(0.0, 1.0, options.samples), depends_on_lambda=depends)


