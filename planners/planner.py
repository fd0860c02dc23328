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
  bound) on the grid as a hard inequality constraint. ``T`` is linear in the mapping values (its
  gradient is exact); the constraint Jacobian is central differences (forward ones, SLSQP's
  default, were accurate to ~1e-4 and let round-off pick where the line search stopped), with
  every mapping-value column in one batched pass per side (the mapping is linear in its values, so the
  perturbed ``lambda``s are one matrix product, and each column is evaluated only on its basis
  function's support, where its rows can change) and one path solve per column only for the
  columns that move the path (waypoint parameters; boundary values where eq. 6.9 scales the
  conditions), whose rotor thrusts then share one batched pass too.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
from scipy.optimize import minimize

from planners.direct import SplineTrajectory, refine_min_time
from planners.errors import PlannerError
from planners.feasibility import (
    Feasibility,
    Limits,
    evaluate,
    mapped_derivatives,
    rotor_thrusts,
)
from planners.heading import HeadingProfile, fixed_heading, optimise_heading, velocity_heading
from planners.mapping import (
    Mapping,
    boundary_mapping,
    make_mapping,
    mapping_basis,
    time_derivatives,
)
from planners.threads import single_threaded
from planners.trajectory import MappedTrajectory
from planners.virtual import VirtualPath, optimise_tau, solve_path, virtual_conditions
from planners.wsa import WaypointSet, path_collisions, select_waypoints
from quadrace_env.course import Course
from quadrace_env.vehicle import Vehicle, load_vehicle

__all__ = ["PlanOptions", "PlanResult", "StageResult", "make_context", "plan"]

_FEAS_TOL = 1e-6  # N (or m/s, m/s^2): solver tolerance on the constraints
_MARGIN = 5e-3  # N kept inside the thrust limits while optimising


def _counts(value) -> tuple:
    """``direct_intervals`` as a tuple of its entries (one int, or a sequence), unconverted."""
    return tuple(np.atleast_1d(np.asarray(value, dtype=object)))


@dataclass(frozen=True)
class PlanOptions:
    """Planner options (defaults: the toolkit's best; ``thesis()`` gives the thesis's settings).

    Attributes:
        layout: rotor layout name.
        heading: ``"fixed"``, ``"velocity"`` or ``"optimised"``.
        heading_tol: optimised-heading tolerance, rad.
        heading_knots: unique knots of the heading spline.
        min_planar_speed: method ``direct`` with the optimised (velocity) heading: the least
            planar speed along the heading (the planar speed), m/s (ramped in over the first
            2 s; the cone's rows vanish at zero planar speed, so without a floor the vehicle
            could stop and turn on the spot). Lower floors let the heading turn where the
            path is slow: thesis-8.1 standard 27.74 s at 1 m/s, 20.84 s at 0.5 m/s (the
            default); at 0.25 m/s the re-check failed.
        yaw: fixed heading angle, rad.
        method: ``"bspline"``, ``"polynomial"`` or ``"heuristic"`` (the thesis's mapping
            methods), or ``"direct"``: beyond the thesis, the stage-1 trajectory refined by
            optimising path and timing together (:mod:`planners.direct`; any heading, needs
            CasADi).
        solver: ``"slsqp"`` or ``"penalty"``.
        n_values: unique mapping values (thesis: 12 in ch. 6, 15 recommended in 6.2.4).
        mapping_grade: B-spline mapping knots ``u^grade`` (:func:`planners.mapping.bspline_knots`):
            1 uniform (the thesis), > 1 crowded towards the start; None: 2 for the velocity
            heading with the ``bspline`` method, 1 otherwise. The velocity angle of a path
            leaving a rest start swings while the vehicle is still slow, and the yaw authority is
            tiny (``J_33 / c_kf`` = 172 N of differential thrust per rad/s^2), so ``lambda(0)``
            is large; finer knots there let ``lambda`` fall soon after (thesis-8.1 standard:
            73.1 -> 49.1 s with one BLAS thread, 57.0 s with two: SLSQP's path is round-off
            sensitive there). With a fixed heading graded knots were slower (18.1 against 15.0 s).
        direct_intervals: method ``direct``: knot intervals over the lap, shared among the
            legs (:func:`planners.direct.refine_min_time`'s ``intervals``), or several: one
            refinement from the same start for each, the fastest kept. None: ``(112, 168)``
            for the optimised heading, ``56`` otherwise. The optimised heading's yaw is a
            spline on the path's knots and its limit a rotor thrust difference that must switch
            quickly (yaw authority at hover 0.032 rad/s^2), so finer knots pay, and each count
            ends in its own local optimum (thesis-8.1, 56 / 112 / 168: standard 20.84 / 19.14 /
            18.33 s, cross 22.70 / 20.64 / 18.46 s, h-shape 20.73 / 20.35 / 18.65 s; 84 gave
            22.48 s on standard, 140 19.56 s on cross and failed its re-check on h-shape).
            Round-off picks the optimum (with two BLAS threads standard gave 22.94 s at 56 and
            25.84 s at 112), so the direct method runs with one (:mod:`planners.threads`)
            whatever the core count.
        samples: tau samples of the feasibility grid.
        path_kind: virtual path kind (``"polynomial"`` or ``"piecewise"``).
        max_speed: speed bound, m/s (8.3) or None.
        max_accel: acceleration bound, m/s^2 or None.
        limit_interval: tau interval of the speed/acceleration bounds.
        thrust_max: plan with a lower rotor limit than the vehicle's (N) or None.
        margin: thrust margin kept inside the limits while optimising (N); the final 1 kHz
            re-check uses the limits themselves.
        j_time: ``j_T`` of eq. 6.10 (penalty solver).
        j_feasibility: ``j_f`` of eq. 6.10 (penalty solver).
        stage3: run stage 3.
        optimise_path: beyond the thesis, a last stage that optimises the mapping values and
            the waypoint parameters tau_i together for lap time (the path shape follows), kept
            only when the new path stays collision free and passes every gate.
        path_rounds: repetitions of that stage (each restarts SLSQP from the last optimum).
        boundary_step_tol: relative bisection step ending stage 1.
        boundary_thrust_tol: stage 1 also ends when the peak thrust is this close to the limit, N.
        heuristic_step: smallest reduction of the heuristic method (thesis: 0.1).
        max_iter: optimiser iteration limit per stage.
        check_hz: rate of the final feasibility re-check.
    """

    layout: str = "standard"
    heading: Literal["fixed", "velocity", "optimised"] = "fixed"
    heading_tol: float = float(np.deg2rad(15.0))
    heading_knots: int = 15
    min_planar_speed: float = 0.5
    yaw: float = 0.0
    method: Literal["bspline", "polynomial", "heuristic", "direct"] = "bspline"
    solver: Literal["slsqp", "penalty"] = "slsqp"
    n_values: int = 25
    mapping_grade: float | None = None
    direct_intervals: int | tuple[int, ...] | None = None
    samples: int = 400
    path_kind: Literal["polynomial", "piecewise"] = "piecewise"
    max_speed: float | None = None
    max_accel: float | None = None
    limit_interval: tuple[float, float] = (0.0, 1.0)
    thrust_max: float | None = None
    margin: float = _MARGIN
    j_time: float = 0.1
    j_feasibility: float = 20.0
    stage3: bool = True
    optimise_path: bool = True
    path_rounds: int = 2
    boundary_step_tol: float = 0.01
    boundary_thrust_tol: float = 0.05
    heuristic_step: float = 0.1
    max_iter: int = 200
    check_hz: float = 1000.0

    def __post_init__(self) -> None:
        choices = {
            "heading": ("fixed", "velocity", "optimised"),
            "method": ("bspline", "polynomial", "heuristic", "direct"),
            "solver": ("slsqp", "penalty"),
            "path_kind": ("polynomial", "piecewise"),
        }
        for key, allowed in choices.items():
            if getattr(self, key) not in allowed:
                raise ValueError(f"{key} must be one of {allowed} (got {getattr(self, key)!r})")
        if self.n_values < 2:
            raise ValueError(f"n_values must be >= 2 (got {self.n_values})")
        if not 0 < self.heading_tol <= np.pi:
            raise ValueError(f"heading_tol must be in (0, pi] rad (got {self.heading_tol})")
        if not (np.isfinite(self.min_planar_speed) and self.min_planar_speed >= 0.0):
            raise ValueError(f"min_planar_speed must be a speed >= 0 m/s (got "
                             f"{self.min_planar_speed!r})")
        if self.direct_intervals is not None:
            counts = _counts(self.direct_intervals)
            if not counts or not all(isinstance(n, (int, np.integer)) and not isinstance(n, bool)
                                     and n >= 3 for n in counts):
                raise ValueError(f"direct_intervals must be an integer >= 3, a tuple of them, or "
                                 f"None (got {self.direct_intervals!r})")
        if self.samples < 50:
            raise ValueError(f"samples must be >= 50 (got {self.samples})")
        if self.mapping_grade is not None:
            if not (isinstance(self.mapping_grade, (int, float)) and np.isfinite(self.mapping_grade)
                    and self.mapping_grade >= 1.0):
                raise ValueError(f"mapping_grade must be a number >= 1 (1: uniform knots) or None "
                                 f"(got {self.mapping_grade!r})")
            if self.mapping_grade != 1.0 and self.method not in ("bspline", "direct"):
                raise ValueError(f"mapping_grade {self.mapping_grade} spaces B-spline mapping "
                                 f"knots; method {self.method!r} uses polynomial nodes: leave "
                                 "it at None or 1")
        if self.method == "direct":
            if self.heading == "optimised" and not self.heading_tol < 0.5 * np.pi:
                raise ValueError(f"method 'direct' needs heading_tol < pi/2 rad (got "
                                 f"{self.heading_tol}); use method 'bspline' for wider cones")
            if tuple(self.limit_interval) != (0.0, 1.0):
                raise ValueError("method 'direct' applies max_speed/max_accel to the whole lap; "
                                 "leave limit_interval at (0, 1) or use method 'bspline'")

    @property
    def intervals(self) -> tuple[int, ...]:
        """``direct_intervals`` resolved (None: ``(112, 168)`` optimised heading, else ``(56,)``)."""
        if self.direct_intervals is not None:
            return tuple(int(n) for n in _counts(self.direct_intervals))
        return (112, 168) if self.heading == "optimised" else (56,)

    @property
    def knot_grade(self) -> float:
        """``mapping_grade`` resolved (None: 2 for the velocity heading's B-spline mapping)."""
        if self.mapping_grade is not None:
            return float(self.mapping_grade)
        return 2.0 if self.heading == "velocity" and self.method == "bspline" else 1.0

    @classmethod
    def thesis(cls, **kw) -> PlanOptions:
        """The thesis's settings: penalty cost, 12 values, uniform knots (chapter 6)."""
        base = {"solver": "penalty", "n_values": 12, "optimise_path": False,
                "path_kind": "polynomial", "mapping_grade": 1.0}
        base.update(kw)
        return cls(**base)


@dataclass(frozen=True)
class StageResult:
    """One stage: lap time ``T`` (s), planning wall time (s), cost evaluations, message."""

    name: str
    lap_time: float
    wall_time: float
    evaluations: int
    message: str = ""


@dataclass(frozen=True, eq=False)
class PlanResult:
    """A planned trajectory and how it was found.

    Attributes:
        trajectory: the :class:`~planners.trajectory.MappedTrajectory` (method ``direct``:
            a :class:`~planners.direct.SplineTrajectory`).
        waypoints: the final :class:`~planners.wsa.WaypointSet`.
        mapping: the final mapping function (method ``direct``: the start trajectory's).
        stages: per-stage results.
        options: the options used.
        wall_time: total planning time, s.
        check: feasibility at ``check_hz`` of the returned trajectory.
    """

    trajectory: MappedTrajectory | SplineTrajectory
    waypoints: WaypointSet
    mapping: Mapping
    stages: list[StageResult]
    options: PlanOptions
    wall_time: float
    check: Feasibility

    @property
    def lap_time(self) -> float:
        """Lap time T, s."""
        return self.trajectory.duration


def _accept_tol(opt: PlanOptions) -> float:
    """Violation of the margin-tightened limits still inside the true limits."""
    return max(_FEAS_TOL, 0.9 * opt.margin)


@dataclass(eq=False)
class _Context:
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
    evaluations: int = 0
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
        return (virtual_conditions(self.course.start.derivatives, lam0),
                virtual_conditions(self.course.finish.derivatives, lam1))

    def set_boundary(self, lam0: float, lam1: float, *, reoptimise: bool = True) -> None:
        """Re-solve the virtual path for new boundary mapping values (eq. 6.9) if needed."""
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


def _stage1(ctx: _Context) -> tuple[float, float, StageResult]:
    """Boundary mapping values: doubling, then bisection on each half (Figure 6.2)."""
    t0 = time.perf_counter()
    opt = ctx.options
    n_eval0 = ctx.evaluations
    lam = [1.0, 1.0]
    bad = [0.0, 0.0]  # largest value known infeasible on that half (0: none)
    good: list[float | None] = [None, None]
    kind = "polynomial" if opt.method in ("polynomial", "heuristic") else "bspline"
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
            break
        lam = [0.5 * (bad[s] + good[s]) if not done[s] else good[s] for s in (0, 1)]
    else:
        pass
    if any(g is None for g in good):
        raise PlannerError(
            "stage 1 found no feasible boundary mapping values (lambda grew past 1e6): the "
            "course's boundary conditions or gates cannot be flown within the thrust limits; "
            "relax the start/finish derivatives or the speed/acceleration bounds",
            status="infeasible",
        )
    lam = [good[0], good[1]]
    # the halves interact: make sure the pair is feasible as a whole
    for _ in range(30):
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
                      f"lambda(0)={lam[0]:.4g}, lambda(1)={lam[1]:.4g}")
    return lam[0], lam[1], res


def _constraints(feas: Feasibility, mapping: Mapping, limits: Limits) -> np.ndarray:
    """Inequality vector ``g >= 0``: rotor thrusts, speed/acceleration, lambda > 0."""
    st = feas.states
    return _limit_rows(feas.thrusts, st.x[1], st.x[2], mapping.spline(st.tau), st.tau, limits)


def _limit_rows(thrusts: np.ndarray, vel: np.ndarray, acc: np.ndarray, lam: np.ndarray,
                tau: np.ndarray, limits: Limits) -> np.ndarray:
    """``(..., rows)`` rows of :func:`_constraints`; non-finite rows read as violated (-1e6).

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


#: central-difference step of the constraint Jacobians (error ~ eps^(2/3), against ~ eps^(1/2)
#: for SLSQP's own forward differences: those left ~1e-4 relative error in the path columns,
#: and where the path stages' line search then stopped was round-off's choice)
_FD_STEP = float(np.finfo(float).eps ** (1 / 3))


def _batched_rows(ctx: _Context, lam: np.ndarray, tau: np.ndarray, path_ders: np.ndarray,
                  heading_ders: np.ndarray) -> np.ndarray:
    """``(K, rows)`` constraint rows of ``K`` mappings in one batched pass.

    ``lam`` is ``(4, K, N)`` (``lambda`` and its derivatives on ``tau``); the derivatives are
    one path's (``(5, N, 3)`` and ``(3, N)``) or one per mapping (``(5, K, N, 3)``,
    ``(3, K, N)``). Equal to :func:`_constraints` of each mapping's feasibility.
    """
    thrusts, x = _mapped_thrusts(ctx, lam, path_ders, heading_ders)
    ctx.evaluations += lam.shape[1]
    return _limit_rows(thrusts, x[1], x[2], lam[0], tau, ctx.limits)


def _mapped_thrusts(ctx: _Context, lam: np.ndarray, path_ders: np.ndarray,
                    heading_ders: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotor thrusts and time-domain path derivatives of mapped virtual derivatives.

    ``path_ders`` ``(5, N, 3)`` (one path, ``lam`` ``(4, N)`` or ``(4, K, N)``) or with the
    batch axis of ``lam`` after the first (``(5, K, N, 3)``, one path per mapping).
    """
    if path_ders.ndim == 3:
        x, yaw = mapped_derivatives(path_ders, heading_ders, lam)
    else:
        x, yaw = time_derivatives(path_ders, lam), time_derivatives(heading_ders, lam)
    return rotor_thrusts(x, yaw, vehicle=ctx.vehicle), x


def _value_jacobian(ctx: _Context, kind: str, values: np.ndarray, cols: np.ndarray,
                    tau: np.ndarray, ders: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """``(rows, len(cols))`` central differences of the rows in the mapping values ``cols``.

    The path stays fixed. A value moves ``lambda`` only on its basis function's support, so
    each column is evaluated on its support alone (elsewhere its rows are the unperturbed
    ones and their differences exactly zero); all columns share one batched pass per side,
    padded to the widest support.
    """
    basis, _ = ctx.basis(kind, len(values), tau)  # (4, N, n_values)
    n_cols = len(cols)
    lam_0 = np.einsum("rnj,j->rn", basis, values)
    thr_0, x_0 = _mapped_thrusts(ctx, lam_0, *ders)
    support = np.any(basis[:, :, cols] != 0.0, axis=0).T  # (C, N)
    width = max(1, int(support.sum(axis=1).max()))
    idx = np.zeros((n_cols, width), dtype=int)
    for c in range(n_cols):
        on = np.flatnonzero(support[c])
        if on.size:
            idx[c] = np.r_[on, np.full(width - on.size, on[0])]
    rows_c = np.arange(n_cols)[:, None]
    base = [np.repeat(a[None], n_cols, axis=0) for a in (thr_0, x_0[1], x_0[2], lam_0[0])]
    path_ders = (ders[0][:, idx], ders[1][:, idx])

    def rows_at(moved: np.ndarray) -> np.ndarray:
        perturbed = np.repeat(values[None], n_cols, axis=0)
        perturbed[np.arange(n_cols), cols] = moved
        lam = np.einsum("rcwj,cj->rcw", basis[:, idx, :], perturbed)  # (4, C, W)
        thr, x = _mapped_thrusts(ctx, lam, *path_ders)  # (C, W, 4)
        ctx.evaluations += n_cols
        full = [a.copy() for a in base]  # off its support a column's rows are the base rows
        for a, part in zip(full, (thr, x[1], x[2], lam[0]), strict=True):
            a[rows_c, idx] = part
        return _limit_rows(*full, tau, ctx.limits)

    ctx.evaluations += 1
    hi, lo = values[cols] + _FD_STEP, values[cols] - _FD_STEP
    return ((rows_at(hi) - rows_at(lo)) / (hi - lo)[:, None]).T


def _fd_columns(fun, x: np.ndarray, cols: np.ndarray, upper: np.ndarray | None = None,
                lower: np.ndarray | None = None) -> np.ndarray:
    """Central differences of ``fun`` in ``x[cols]``, two calls per column.

    For the columns that move the path (see :func:`_fd_points`).
    """
    pairs = _fd_points(x, cols, upper, lower)
    return np.stack([(fun(p) - fun(m)) / (p[j] - m[j]) for j, (p, m) in zip(cols, pairs,
                                                                             strict=True)],
                    axis=1)


def _fd_points(x: np.ndarray, cols: np.ndarray, upper: np.ndarray | None = None,
               lower: np.ndarray | None = None) -> list[tuple[np.ndarray, np.ndarray]]:
    """Central-difference pairs ``(x + h e_j, x - h e_j)`` for each ``j`` in ``cols``.

    Where ``x + h`` would pass ``upper`` the pair is ``(x, x - h e_j)`` (backwards), where
    ``x - h`` would pass ``lower`` it is ``(x + h e_j, x)`` (forwards).
    """
    out = []
    for j in cols:
        plus, minus = x.copy(), x.copy()
        if upper is None or x[j] + _FD_STEP <= upper[j]:
            plus[j] = x[j] + _FD_STEP
        if lower is None or x[j] - _FD_STEP >= lower[j] or plus[j] == x[j]:
            minus[j] = x[j] - _FD_STEP
        out.append((plus, minus))
    return out


def _optimise(ctx: _Context, values: np.ndarray, free: np.ndarray, kind: str, name: str,
              tau_extra: np.ndarray | None = None, start_any: bool = False,
              history: list | None = None) -> tuple[np.ndarray, StageResult]:
    """Stage 2/3 optimisation of the mapping values marked ``free``.

    The result replaces ``values`` only when it is feasible and (unless ``start_any``, for an
    infeasible start) not slower. ``history``, when given, receives the lap time of every
    optimiser iterate (the 6.2.4 convergence study).
    """
    t0 = time.perf_counter()
    opt = ctx.options
    n_eval0 = ctx.evaluations
    values = np.array(values, dtype=float)
    moves_boundary = bool(free[0] or free[-1]) and ctx.depends_on_lambda
    if moves_boundary and opt.heading == "optimised":
        # re-optimising the heading spline inside every cost evaluation is too slow: keep the
        # boundary values (and so the path and its heading) fixed in that case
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

    def record(xk, *_):
        if history is not None:
            history.append(ctx.mapping(kind, build(np.asarray(xk))).duration)

    if opt.solver == "slsqp":
        def fun(x):
            m = ctx.mapping(kind, build(x)) if min(build(x)[[0, -1]]) > 0 else None
            return m.duration if m is not None else 1e9

        def cons(x):
            m, feas = feas_of(x)
            if m is None:  # invalid point: every row violated (same length as a valid one)
                return -np.ones(n_rows)
            return _constraints(feas, m, ctx.limits)

        m_start, f_start = feas_of(x0)
        if m_start is None:
            raise PlannerError("the mapping values to optimise are not positive",
                               status="infeasible")
        n_rows = len(_constraints(f_start, m_start, ctx.limits))
        idx = np.flatnonzero(free)
        # columns that move the boundary values re-solve the path: one call each; the others
        # share one batched pass
        moving = moves_boundary & ((idx == 0) | (idx == len(values) - 1))

        def cjac(x):
            v = build(x)
            if min(v[0], v[-1]) <= 0:
                return _fd_columns(cons, x, np.arange(len(x)))
            jac = np.empty((n_rows, len(x)))
            if moving.any():
                jac[:, moving] = _fd_columns(cons, x, np.flatnonzero(moving))
                ctx.set_boundary(v[0], v[-1], reoptimise=False)  # back to x's path
            ders = ctx.ders if tau_extra is None else (ctx.path.derivatives(tau, 4),
                                                       ctx.heading.derivatives(tau, 2))
            jac[:, ~moving] = _value_jacobian(ctx, kind, v, idx[~moving], tau, ders)
            return jac

        weights = ctx.basis(kind, len(values), ctx.tau)[1][free]  # T = w @ values
        res = minimize(fun, x0, method="SLSQP", jac=lambda x: weights,
                       bounds=[(1e-3, None)] * int(free.sum()),
                       constraints=[{"type": "ineq", "fun": cons, "jac": cjac}],
                       options={"maxiter": opt.max_iter, "ftol": 1e-9}, callback=record)
        x = res.x
        msg = str(res.message)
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
        msg = str(res.message)
        # the penalty optimum may violate the limits slightly (5.3.2, 6.2.1): stretch it in
        # time, free values only, by the smallest factor that makes it feasible again
        m_x, f_x = feas_of(x)
        if m_x is not None and f_x.cost > _accept_tol(opt):
            lo, hi = 1.0, 1.0
            while hi < 4.0:
                hi *= 1.05
                m_h, f_h = feas_of(x * hi)
                if m_h is not None and f_h.cost <= _accept_tol(opt):
                    break
            for _ in range(20):
                mid = 0.5 * (lo + hi)
                m_m, f_m = feas_of(x * mid)
                if m_m is not None and f_m.cost <= _accept_tol(opt):
                    hi = mid
                else:
                    lo = mid
            x = x * hi
            msg += f" (stretched x{hi:.4f} to restore feasibility)"
    # accept the optimum unless it is worse than the start (violations within the solver's
    # tolerance are covered by the optimisation margin and the final re-check)
    m_c, f_c = feas_of(x)
    m_0, f_0 = feas_of(x0)
    ok_c = m_c is not None and f_c.cost <= _accept_tol(opt)
    ok_0 = m_0 is not None and f_0.cost <= _accept_tol(opt)
    if ok_c and (start_any or not ok_0 or m_c.duration <= m_0.duration):
        final = build(x)
    else:
        final = values
        msg += " (kept the start: the optimum was not better)"
    if moves_boundary:
        ctx.set_boundary(final[0], final[-1], reoptimise=False)
    m = ctx.mapping(kind, final)
    return final, StageResult(name, m.duration, time.perf_counter() - t0,
                              ctx.evaluations - n_eval0, msg)


def _optimise_path(ctx: _Context, values: np.ndarray, kind: str
                   ) -> tuple[np.ndarray, StageResult]:
    """Mapping values and interior waypoint parameters together, minimising T (SLSQP)."""
    t0 = time.perf_counter()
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
        if not ok:
            return np.concatenate([-np.ones(n_rows), order])
        try:
            v = use(x)
        except (PlannerError, ValueError):
            return np.concatenate([-np.ones(n_rows), order])
        m = ctx.mapping(kind, v)
        return np.concatenate([_constraints(ctx.feasibility(m), m, ctx.limits), order])

    x0 = np.concatenate([values, tau0[1:-1]])
    m0 = ctx.mapping(kind, values)
    n_rows = len(_constraints(ctx.feasibility(m0), m0, ctx.limits))
    upper = np.r_[np.full(nv, np.inf), np.full(nt, 1.0 - gap)]
    lower = np.r_[np.full(nv, 1e-3), np.full(nt, gap)]
    # the waypoint parameters (and, where the boundary conditions scale with them, the
    # boundary values) move the path: one call per column; the other values share one pass
    path_cols = np.r_[[0, nv - 1] if ctx.depends_on_lambda else [], nv + np.arange(nt)]
    path_cols = path_cols.astype(int)
    if path_cols.size == 0:  # no gate and fixed boundary values: the path cannot move
        return values, StageResult("path", m0.duration, time.perf_counter() - t0,
                                   ctx.evaluations - n_eval0,
                                   "skipped: a course without gates has no interior waypoint to "
                                   "move (rejected: kept the path)")
    value_cols = np.setdiff1d(np.arange(nv), path_cols)

    def rows_of(points: list[np.ndarray]) -> np.ndarray:
        """``(len(points), rows)``: a path solve per point, their thrusts in one batched pass."""
        ders, lams, orders, invalid = [], [], [], []
        for xj in points:
            order, ok = order_rows(xj)
            if ok:
                try:
                    use(xj)
                except (PlannerError, ValueError):
                    ok = False
            orders.append(order)
            invalid.append(not ok)
            ders.append(ctx.ders)  # an invalid point's rows are overwritten below
            lams.append(ctx.mapping(kind, xj[:nv]).derivatives(ctx.tau, 3) if ok
                        else np.ones((4, len(ctx.tau))))
        rows = _batched_rows(ctx, np.stack(lams, axis=1), ctx.tau,
                             np.stack([d[0] for d in ders], axis=1),
                             np.stack([d[1] for d in ders], axis=1))
        g = np.concatenate([rows, np.stack(orders)], axis=1)
        g[np.asarray(invalid), :n_rows] = -1.0  # as cons reads an invalid point
        return g

    def path_jacobian(x):
        """Central differences in the path columns (:func:`_fd_points`)."""
        pairs = _fd_points(x, path_cols, upper, lower)
        steps = np.array([p[j] - m[j] for j, (p, m) in zip(path_cols, pairs, strict=True)])
        g_plus, g_minus = rows_of([p for p, _ in pairs]), rows_of([m for _, m in pairs])
        return ((g_plus - g_minus) / steps[:, None]).T

    def cjac(x):
        g0 = cons(x)
        if np.all(g0[:n_rows] == -1.0):  # an invalid point (see cons): plain differences
            return _fd_columns(cons, x, np.arange(len(x)), upper, lower)
        jac = np.zeros((len(g0), len(x)))
        jac[:, path_cols] = path_jacobian(x)
        use(x)  # back to x's path
        jac[:n_rows, value_cols] = _value_jacobian(ctx, kind, x[:nv], value_cols, ctx.tau,
                                                   ctx.ders)
        return jac

    weights = np.r_[ctx.basis(kind, nv, ctx.tau)[1], np.zeros(nt)]  # T = w @ values
    res = minimize(fun, x0, method="SLSQP", jac=lambda x: weights,
                   bounds=[(1e-3, None)] * nv + [(gap, 1.0 - gap)] * nt,
                   constraints=[{"type": "ineq", "fun": cons, "jac": cjac}],
                   options={"maxiter": opt.max_iter, "ftol": 1e-9})
    msg = str(res.message)
    accepted = False
    try:
        v = use(res.x)
        if keep_heading is not None:  # re-fit the heading band to the new path
            ctx.set_path(ctx.path)
        pts = ctx.path(np.linspace(0.0, 1.0, 4001))
        collision_free = not ctx.course.gate_collisions(pts).any()
        passes = ctx.course.passages(pts).count == len(ctx.course.gates)
        if collision_free and passes:
            # SLSQP may stop marginally infeasible: restore feasibility on the new path with a
            # values-only solve, then compare lap times
            ctx.lam = (v[0], v[-1])
            v, _ = _optimise(ctx, v, np.ones(nv, dtype=bool), kind, "restore", start_any=True)
            m = ctx.mapping(kind, v)
            feasible = ctx.feasibility(m).cost <= _accept_tol(opt)
            accepted = feasible and m.duration < fun(x0)
            msg += f" [feasible={feasible} T={m.duration:.3f}]"
        else:
            msg += f" [collision_free={collision_free} gates_passed={passes}]"
    except (PlannerError, ValueError) as exc:
        msg += f" [{exc}]"
    if accepted:
        values = v
    else:
        ctx.set_path(base_path, heading=base_heading)
        msg += " (rejected: kept the previous path)"
    return values, StageResult("path", ctx.mapping(kind, values).duration,
                               time.perf_counter() - t0, ctx.evaluations - n_eval0, msg)


def _heuristic(ctx: _Context, values: np.ndarray, name: str, first: bool
               ) -> tuple[np.ndarray, StageResult]:
    """6.2.3.1: reduce each node value as far as feasibility allows."""
    t0 = time.perf_counter()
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
    return v, StageResult(name, m.duration, time.perf_counter() - t0, ctx.evaluations - n_eval0)


def _check(ctx: _Context, mapping: Mapping) -> tuple[Feasibility, np.ndarray]:
    """Feasibility at ``check_hz`` in time; returns it and the tau of violating samples."""
    t = np.arange(0.0, mapping.duration, 1.0 / ctx.options.check_hz)
    t = np.append(t, mapping.duration)
    tau = mapping.tau_at(t)
    feas = ctx.feasibility(mapping, tau, limits=replace(ctx.limits, margin=0.0))
    viol = np.maximum.reduce([feas.thrust_violation, feas.speed_violation, feas.accel_violation])
    return feas, tau[viol > 0]


def make_context(course: Course, options: PlanOptions, *, vehicle: Vehicle | None = None,
                 waypoints: WaypointSet | None = None) -> _Context:
    """The planner's working state for ``course``.

    Vehicle, limits (with the optimisation margin), waypoints (the WSA's unless given) and the
    feasibility grid. Used by :func:`plan` and by the studies that run single stages.
    """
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
    return _Context(course, options, veh, limits, waypoints,
                    np.linspace(0.0, 1.0, options.samples), depends_on_lambda=depends)


@single_threaded
def plan(course: Course, options: PlanOptions | None = None, *, vehicle: Vehicle | None = None,
         start: PlanResult | None = None) -> PlanResult:
    """Plan a minimum-time feasible trajectory through ``course``.

    Args:
        course: the course.
        options: planner options (default :class:`PlanOptions`).
        vehicle: vehicle parameters (default: the thesis vehicle with ``options.layout``).
        start: method ``direct`` only: a plan of the same course to refine instead of the
            start :func:`_plan_direct` would plan (e.g. the ``bspline`` optimised-heading plan
            an optimised- or velocity-heading run starts from, when it is at hand); its stages
            are kept, and ``wall_time`` counts this call only.

    Raises:
        PlannerError: no feasible trajectory (``status`` says which step; the message says what
            to change).
    """
    t_start = time.perf_counter()
    opt = options or PlanOptions()
    if start is not None and opt.method != "direct":
        raise ValueError(f"start= is for method 'direct' (got method {opt.method!r}); leave it "
                         "out")
    if opt.method == "direct":
        return _plan_direct(make_context(course, opt, vehicle=vehicle), t_start, start)
    ctx = make_context(course, opt, vehicle=vehicle)
    veh = ctx.vehicle
    kind = "polynomial" if opt.method in ("polynomial", "heuristic") else "bspline"
    stages: list[StageResult] = []
    for _attempt in range(3):
        lam0, lam1, s1 = _stage1(ctx)
        stages.append(s1)
        values = boundary_mapping(lam0, lam1, kind=kind, grade=ctx.grade,
                                  n_values=opt.n_values).values.copy()
        free = np.ones(len(values), dtype=bool)
        free[[0, -1]] = False
        if opt.method == "heuristic":
            values, s2 = _heuristic(ctx, values, "interior", first=True)
        else:
            values, s2 = _optimise(ctx, values, free, kind, "interior")
        stages.append(s2)
        if opt.stage3:
            if opt.method == "heuristic":
                values, s3 = _heuristic(ctx, values, "all", first=False)
            else:
                values, s3 = _optimise(ctx, values, np.ones(len(values), dtype=bool), kind, "all")
            stages.append(s3)
        for _ in range(opt.path_rounds if opt.optimise_path and opt.method != "heuristic" else 0):
            values, s4 = _optimise_path(ctx, values, kind)
            stages.append(s4)
            if "rejected" in s4.message:
                break
            if opt.heading == "optimised" and "rejected" not in s4.message:
                values, s5 = _optimise(ctx, values, np.ones(len(values), dtype=bool), kind,
                                       "heading-refit")
                stages.append(s5)
        # Figure 5.3: the path moved with the boundary values; re-check the gates
        if not path_collisions(ctx.path, course).any():
            break
        s_cond, e_cond = ctx.conditions(values[0], values[-1])
        ctx.waypoints = select_waypoints(course, start=s_cond, end=e_cond, kind=opt.path_kind)
        ctx.path = None
        ctx.set_boundary(values[0], values[-1])
    else:
        raise PlannerError("the mapped path keeps entering a gate's collision region after "
                           "re-running the WSA; loosen the boundary conditions or move the gate",
                           status="collision")
    mapping = ctx.mapping(kind, values)
    # 1 kHz re-check with cutting planes
    extra = np.zeros(0)
    for _ in range(4):
        feas, bad = _check(ctx, mapping)
        if bad.size == 0:
            break
        extra = np.union1d(extra, bad)
        free = np.ones(len(values), dtype=bool)
        if opt.method == "heuristic":
            values = values * 1.01
        else:
            values, _ = _optimise(ctx, values, free, kind, "recheck", tau_extra=extra)
        mapping = ctx.mapping(kind, values)
    else:
        feas, bad = _check(ctx, mapping)
        scale = 1.0
        while bad.size and scale < 1.5:
            scale *= 1.005
            ctx.set_boundary(values[0] * scale, values[-1] * scale)
            mapping = ctx.mapping(kind, values * scale)
            feas, bad = _check(ctx, mapping)
        if bad.size:
            raise PlannerError("the 1 kHz feasibility re-check keeps failing", status="infeasible")
        values = values * scale
    final_ws = replace(ctx.waypoints, path=ctx.path)
    traj = MappedTrajectory(path=ctx.path, heading=ctx.heading, mapping=mapping, vehicle=veh,
                            course=course)
    return PlanResult(traj, final_ws, mapping, stages, opt, time.perf_counter() - t_start, feas)


VELOCITY_FIRST_ITER = 1500  # velocity/direct: IPOPT iterations before the slower start
VELOCITY_RETRY_STRETCH = 1.3
#: velocity/direct: the yaw-inertia continuation, ``J_33`` scaled by each factor in turn, each
#: solve started from the last; only the last (1, the vehicle itself) is the plan
VELOCITY_YAW_STEPS = (0.1, 0.3, 0.45, 0.6, 0.75, 0.8, 0.85, 0.9, 0.95, 1.0)


def _yaw_inertia_scaled(vehicle: Vehicle, scale: float) -> Vehicle:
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


def _refine(course: Course, start, opt: PlanOptions, kw: dict, intervals: int):
    """One refinement; the velocity heading's yaw-inertia continuation (see _plan_direct)."""
    if opt.heading != "velocity":
        return refine_min_time(course, start, intervals=intervals, **kw), ""
    note, done = "", []
    for scale in VELOCITY_YAW_STEPS:
        step = dict(kw, vehicle=_yaw_inertia_scaled(kw["vehicle"], scale))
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
            res, how = _refine(course, start, opt, kw, n)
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


def _plan_direct(ctx: _Context, t_start: float, given: PlanResult | None = None) -> PlanResult:
    """A start trajectory, then :func:`planners.direct.refine_min_time`.

    Fixed heading: the stage-1 trajectory (boundary mapping values). Optimised heading: the
    whole ``bspline`` plan with that heading, which is feasible and inside the cone (from the
    stage-1 trajectory the refinement was 4x slower and found a slower local optimum:
    thesis-8.1 standard 32.78 s in 563 s against 27.97 s in 134 s), refined once per
    ``PlanOptions.intervals`` (112 and 168 knot intervals), the faster kept. Velocity heading:
    the same ``bspline`` optimised-heading plan, then a continuation in the yaw inertia
    (``VELOCITY_YAW_STEPS``): the heading must turn with the planar velocity, and the yaw
    authority is what sets the lap (``J_33 / c_kf`` = 172 N of differential thrust per
    rad/s^2), so the first solve is for the vehicle with a tenth of its ``J_33``, where the
    velocity heading costs little (thesis-8.1 standard 15.20 s), and each next solve, for a
    heavier yaw axis, starts from the last: 20.85 s at 0.3, 24.29 s at 0.45, 27.60 s at 0.6,
    31.69 s at 0.75, ... 34.71 s at 1 (the vehicle itself). The last steps are finer: with
    0.75, 0.9, 1 cross jumped to a slower branch at 0.9 (43.26 s) and ended at 35.52 s (34.65 s
    with the finer steps; standard 34.66 / 34.71 s, h-shape 34.76 / 34.97 s). Started at the
    vehicle itself, from the optimised-heading ``direct`` plan, IPOPT found 45.25 s (35.06 s
    from the same plan re-sampled from its file: that sensitive), and ended infeasible from
    the ``bspline`` velocity plan, the stage-1 trajectory, or with a counter-clockwise-only
    turn constraint. A step whose first solve has not converged in ``VELOCITY_FIRST_ITER``
    iterations starts again from its start flown ``VELOCITY_RETRY_STRETCH`` times slower.
    """
    opt, veh, course = ctx.options, ctx.vehicle, ctx.course
    if given is not None:
        start, mapping, stages = given.trajectory, given.mapping, list(given.stages)
    elif opt.heading == "fixed":
        lam0, lam1, s1 = _stage1(ctx)
        mapping = boundary_mapping(lam0, lam1, kind="bspline", grade=ctx.grade,
                                   n_values=opt.n_values)
        start = MappedTrajectory(path=ctx.path, heading=ctx.heading, mapping=mapping,
                                 vehicle=veh, course=course)
        stages = [s1]
    else:
        base = plan(course, replace(opt, heading="optimised", method="bspline"), vehicle=veh)
        start, mapping, stages = base.trajectory, base.mapping, list(base.stages)
    if opt.thrust_max is not None:  # ctx.limits has it already
        veh = replace(veh, thrust_max=float(opt.thrust_max))
    t0 = time.perf_counter()
    kw = dict(vehicle=veh, yaw=opt.yaw, max_speed=opt.max_speed, max_accel=opt.max_accel,
              check_hz=opt.check_hz, heading=opt.heading, heading_tol=opt.heading_tol,
              min_planar_speed=opt.min_planar_speed)
    res, note = _best_refinement(course, start, opt, kw)
    s2 = StageResult("direct", res.trajectory.duration, time.perf_counter() - t0, res.iterations,
                     f"{res.status}, {res.solves} solves{note}")
    return PlanResult(res.trajectory, replace(ctx.waypoints, path=ctx.path), mapping,
                      [*stages, s2], opt, time.perf_counter() - t_start, res.check)  # 1 kHz
