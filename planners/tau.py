"""Choosing the waypoint parameters of a virtual path (thesis 5.1.3, eqs. 5.4-5.6).

:func:`optimise_tau` minimises the path's cost ``J = int |P'|^2`` over the interior waypoint
parameters, with the exact gradient of :mod:`planners.path_sensitivity`; the Waypoint Selection
Algorithm (:mod:`planners.wsa`) and the planner's boundary stage call it after every solve that
moves the waypoints.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize

from planners.errors import PlannerError
from planners.path_sensitivity import cost_gradient
from planners.threads import single_threaded
from planners.virtual import Basis, Kind, VirtualPath, solve_path, validate_path

__all__ = ["TauResult", "optimise_tau"]


@dataclass(frozen=True)
class TauResult:
    """Result of :func:`optimise_tau`.

    Attributes:
        path: the optimal :class:`VirtualPath`.
        tau: ``(W,)`` optimal parameters.
        cost: ``J`` at the optimum.
        initial_cost: ``J`` at the start point.
        iterations: optimiser iterations.
        evaluations: cost evaluations.
        success: optimiser's convergence flag.
        message: optimiser's message.
        wall_time: seconds.
    """

    path: VirtualPath
    tau: np.ndarray
    cost: float
    initial_cost: float
    iterations: int
    evaluations: int
    success: bool
    message: str
    wall_time: float


@single_threaded
def optimise_tau(
    waypoints: np.ndarray,
    start: np.ndarray | None = None,
    end: np.ndarray | None = None,
    *,
    tau0: np.ndarray | None = None,
    kind: Kind = "polynomial",
    basis: Basis = "chebyshev",
    min_gap: float = 1e-3,
    tol: float = 1e-10,
    max_iter: int = 200,
) -> TauResult:
    """Choose the interior waypoint parameters minimising ``J`` (eq. 5.4) under eq. 5.5.

    SLSQP on the interior parameters with the ordering as linear inequality constraints
    ``tau_{i+1} - tau_i >= min_gap`` (the thesis's ``L_w Xi_w <= b_w``, eq. 5.6), on ``log J``
    with its exact gradient (:func:`planners.path_sensitivity.cost_gradient`): ``J`` falls by
    orders of magnitude from a poor start, and on ``J`` itself the line search stalled at the
    iteration limit in a local minimum that the BLAS kernel chose. The start is
    ``tau0`` when given (warm start, as the time-mapping loop does); a cold start tries uniform
    and chord-length spacing and keeps the better optimum.
    """
    t_start = time.perf_counter()
    wp = np.asarray(waypoints, dtype=float)
    w = len(wp)
    cold = tau0 is None
    if cold:
        tau0 = np.linspace(0.0, 1.0, w)
    tau0 = np.asarray(tau0, dtype=float)
    validate_path(tau0, wp)
    evals = 0

    def full(x: np.ndarray) -> np.ndarray:
        return np.concatenate([[0.0], x, [1.0]])

    last: dict = {}

    def path_at(x: np.ndarray) -> VirtualPath | None:
        """The path at ``x`` (the last one kept: the gradient follows its cost), or None."""
        if last.get("x") is None or not np.array_equal(last["x"], x):
            t = full(x)
            path = None
            if np.all(np.diff(t) > 0):
                try:
                    path = solve_path(wp, t, start, end, kind=kind, basis=basis,
                                      check_condition=False)
                except PlannerError:
                    pass
            last.update(x=np.array(x), path=path)
        return last["path"]

    def cost(x: np.ndarray) -> float:
        nonlocal evals
        evals += 1
        path = path_at(x)
        return 1e30 if path is None else path.cost

    def log_gradient(x: np.ndarray) -> np.ndarray:
        path = path_at(x)
        return np.zeros(len(x)) if path is None else cost_gradient(path) / path.cost

    first = solve_path(wp, tau0, start, end, kind=kind, basis=basis)
    if w == 2:
        return TauResult(first, tau0, first.cost, first.cost, 0, 1, True, "no interior waypoints",
                         time.perf_counter() - t_start)
    n = w - 2
    lw = np.zeros((n + 1, n))
    for i in range(n + 1):
        if i < n:
            lw[i, i] = 1.0
        if i > 0:
            lw[i, i - 1] = -1.0
    bw = np.full(n + 1, min_gap)
    bw[-1] = min_gap - 1.0
    starts = [tau0]
    if cold:
        # the cost has local minima (the thesis saw gradient methods stick): a cold start also
        # tries chord-length spacing and keeps the better optimum
        chord = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(wp, axis=0), axis=1))])
        if chord[-1] > 0:
            tc = chord / chord[-1]
            if np.all(np.diff(tc) > min_gap):
                starts.append(tc)
    best = None
    for s0 in starts:
        res = minimize(
            lambda x: np.log(cost(x)),
            s0[1:-1],
            method="SLSQP",
            jac=log_gradient,
            constraints=[{"type": "ineq", "fun": lambda x: lw @ x - bw, "jac": lambda x: lw}],
            bounds=[(min_gap, 1.0 - min_gap)] * n,
            options={"ftol": tol, "maxiter": max_iter},
        )
        tau = full(np.clip(res.x, min_gap, 1 - min_gap))
        if np.any(np.diff(tau) <= 0):
            continue
        try:
            cand = solve_path(wp, tau, start, end, kind=kind, basis=basis)
        except PlannerError:
            continue
        if best is None or cand.cost < best[0].cost:
            best = (cand, tau, res)
    if best is None or best[0].cost > first.cost:
        path, tau = first, tau0
    else:
        path, tau, res = best
    return TauResult(
        path=path, tau=tau, cost=path.cost, initial_cost=first.cost, iterations=int(res.nit),
        evaluations=evals, success=bool(res.success), message=str(res.message),
        wall_time=time.perf_counter() - t_start,
    )
