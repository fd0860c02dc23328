"""The planner's options and results: :class:`PlanOptions`, :class:`StageResult`, :class:`PlanResult`.

Options are data (a frozen dataclass, checked when built); each stage of :func:`planners.planner.plan`
reports a :class:`StageResult` with its solver's convergence status.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, fields
from typing import Literal

import numpy as np

from planners.feasibility import (
    Feasibility,
)
from planners.mapping import (
    Mapping,
)
from planners.spline_trajectory import SplineTrajectory
from planners.trajectory import MappedTrajectory
from planners.wsa import WaypointSet

__all__ = ["PlanOptions", "PlanResult", "StageLog", "StageResult", "accept_tol"]

_FEAS_TOL = 1e-6  # N (or m/s, m/s^2): solver tolerance on the constraints
_MARGIN = 5e-3  # N kept inside the thrust limits while optimising
_ADDED = {"path_variables": "tau"}  # fields added after the shipped references, their defaults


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
            path is slow (laps per floor: ``docs/results.md``).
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
            is large; finer knots there let ``lambda`` fall soon after. With a fixed heading
            graded knots were slower (``docs/results.md``).
        direct_intervals: method ``direct``: knot intervals over the lap, shared among the
            legs (:func:`planners.direct.refine_min_time`'s ``intervals``), or several: one
            refinement from the same start for each, the fastest kept. None: ``(112, 168)``
            for the optimised heading, ``56`` otherwise. The optimised heading's yaw is a
            spline on the path's knots and its limit a rotor thrust difference that must switch
            quickly (yaw authority at hover 0.032 rad/s^2), so finer knots pay, and each count
            ends in its own local optimum (laps per count: ``docs/results.md``). Round-off
            picks the optimum, so the direct method runs with one BLAS thread
            (:mod:`planners.threads`) whatever the core count.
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
            the path together for lap time, kept only when the new path stays collision free,
            passes every gate (and, for ``path_variables="coefficients"``, the 1 kHz re-check).
        path_rounds: repetitions of that stage (each starts from the last optimum).
        path_variables: what that stage moves: ``"tau"``, the waypoint parameters (SLSQP; the
            path re-solved through the WSA's waypoints; central differences in those columns),
            or ``"coefficients"``, the path's B-spline coefficients (:mod:`planners.path_nlp`:
            IPOPT with exact derivatives, gates and spheres as constraints; faster laps but
            2-10x the wall time, ``docs/results.md``). A coefficients stage that is rejected
            (not converged, or its lap fails a check) is followed by the waypoint-parameter
            rounds, so the plan is never the worse for it.
        boundary_step_tol: relative bisection step ending stage 1.
        boundary_thrust_tol: stage 1 also ends when the peak thrust is this close to the limit, N.
        heuristic_step: smallest reduction of the heuristic method (thesis: 0.1).
        max_iter: optimiser iteration limit per stage.
        check_hz: rate of the final feasibility re-check.
        time_budget: wall-clock seconds a plan may take; past it :func:`plan` raises a
            :class:`~planners.errors.PlannerError` (``status="budget"``) naming the stage.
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
    path_variables: Literal["tau", "coefficients"] = "tau"
    boundary_step_tol: float = 0.01
    boundary_thrust_tol: float = 0.05
    heuristic_step: float = 0.1
    max_iter: int = 200
    check_hz: float = 1000.0
    time_budget: float = field(default=900.0, compare=False)  # not part of what is planned

    def __post_init__(self) -> None:
        choices = {
            "heading": ("fixed", "velocity", "optimised"),
            "method": ("bspline", "polynomial", "heuristic", "direct"),
            "solver": ("slsqp", "penalty"),
            "path_kind": ("polynomial", "piecewise"),
            "path_variables": ("tau", "coefficients"),
        }
        for key, allowed in choices.items():
            if getattr(self, key) not in allowed:
                raise ValueError(f"{key} must be one of {allowed} (got {getattr(self, key)!r})")
        if self.n_values < 2:
            raise ValueError(f"n_values must be >= 2 (got {self.n_values})")
        if not (isinstance(self.path_rounds, (int, np.integer)) and not isinstance(
                self.path_rounds, bool) and self.path_rounds >= 0):
            raise ValueError(f"path_rounds must be an integer >= 0 (0: no waypoint-parameter "
                             f"path stage; got {self.path_rounds!r})")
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
        if not (isinstance(self.time_budget, int | float) and self.time_budget > 0
                and not isinstance(self.time_budget, bool)):
            raise ValueError(f"time_budget must be a number of seconds > 0 (got "
                             f"{self.time_budget!r})")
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

    def as_task(self) -> dict:
        """The fields that decide the plan (all but ``time_budget``), by name.

        They are the plan cache's key and the options a reference file records. A field added
        after references were shipped (:data:`_ADDED`) appears only away from its default, the
        behaviour before it existed, so the shipped files' keys stay theirs.
        """
        return {f.name: getattr(self, f.name) for f in fields(self) if f.compare
                and not (f.name in _ADDED and getattr(self, f.name) == _ADDED[f.name])}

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
    """One stage: lap time ``T`` (s), planning wall time (s), cost evaluations, message.

    ``converged`` is what the stage's solver reported: SLSQP's or Powell's ``success``, IPOPT's
    ``Solve_Succeeded`` / ``Solved_To_Acceptable_Level``, the bisection's or the heuristic's step
    tolerance met; ``solver`` names the solver and its tolerance. A stage that did not converge
    is kept only when its result is feasible and no slower than its start (the message says
    which), and :attr:`PlanResult.converged` is then False.
    """

    name: str
    lap_time: float
    wall_time: float
    evaluations: int
    message: str = ""
    converged: bool = False  # only a solver's own report makes it True
    solver: str = ""

    def line(self) -> str:
        """The progress line of this stage."""
        how = "converged" if self.converged else "NOT converged"
        return (f"stage {self.name}: lap {self.lap_time:.3f} s, {self.wall_time:.2f} s, "
                f"{self.evaluations} evaluations, {how} ({self.solver}): {self.message[:160]}")


class StageLog(list):
    """The stage list of a plan; every append is reported to ``progress`` (a line each)."""

    def __init__(self, progress: Callable[[str], None] | None, items=()):
        super().__init__(items)
        self.progress = progress

    def append(self, stage: StageResult) -> None:
        """Add ``stage`` and report its line to ``progress``."""
        super().append(stage)
        if self.progress is not None:
            self.progress(stage.line())


@dataclass(frozen=True, eq=False)
class PlanResult:
    """A planned trajectory and how it was found.

    Attributes:
        trajectory: the :class:`~planners.trajectory.MappedTrajectory` (method ``direct``:
            a :class:`~planners.spline_trajectory.SplineTrajectory`).
        waypoints: the final :class:`~planners.wsa.WaypointSet`.
        mapping: the final mapping function (method ``direct``: the start trajectory's).
        stages: per-stage results (each with its solver's convergence status).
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

    @property
    def converged(self) -> bool:
        """Every stage's solver reported convergence."""
        return all(st.converged for st in self.stages)


def accept_tol(opt: PlanOptions) -> float:
    """Violation of the margin-tightened limits still inside the true limits."""
    return max(_FEAS_TOL, 0.9 * opt.margin)


