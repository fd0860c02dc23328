"""Heading (yaw) profiles on the virtual domain (thesis 5.3).

The heading ``theta`` is the angle of the first body axis about ``e3`` from ``e1``
(``b1d = [cos theta, sin theta, 0]``, as in :func:`quadrace_env.flatness.inverse_dynamics`).
Three modes, each a :class:`HeadingProfile` giving ``theta`` and its tau-derivatives up to 4:

``fixed``
    A constant yaw (default 0, i.e. ``b1d = [1, 0, 0]``).
``velocity``
    The planar velocity angle ``atan2(v2, v1)`` (eq. 5.17), unwrapped. At a start or finish at
    rest it is the limit direction, from the velocity's Taylor series (:func:`velocity_samples`);
    where the planar speed is otherwise zero the previous non-zero angle is held, or the next
    one where none came before (5.3.1). Derivatives come from a quintic interpolating spline
    through dense samples.
``optimised``
    A clamped B-spline of order ``n = 7`` (degree 6: smooth to the fourth derivative) that stays
    within ``+-theta_tol`` of the unwrapped velocity angle (eqs. 5.19-5.20) and minimises
    ``J = int_0^1 theta''(tau)^2 dtau`` (eq. 5.18, computed exactly as a quadratic form of the
    coefficients). The initial guess is the fixed-knot least-squares spline (``make_lsq_spline``,
    the thesis's ``spap2``), with a knot inserted at the worst band violation until it fits; the
    boundary angle and its derivatives are clamped by repeating ``r + 1 = 5`` coefficients. Two
    solvers:

    * ``method="penalty"`` — the thesis's weighted cost ``j_theta J_theta + j_acc J`` (eq. 5.22)
      with ``J_theta`` the largest band violation, minimised by a derivative-free method.
    * ``method="qp"`` (default, beyond the thesis) — ``J`` is quadratic in the coefficients and
      the band is linear in them on a grid, so the problem is a convex QP with hard constraints:
      solved to its global optimum with no weights and no violation on the grid.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from math import factorial
from typing import Literal

import numpy as np
from scipy.interpolate import BSpline, make_interp_spline, make_lsq_spline
from scipy.optimize import minimize

from planners.errors import PlannerError
from planners.threads import single_threaded
from planners.virtual import MAX_ORDER, VirtualPath, gauss_gram

__all__ = [
    "HeadingProfile",
    "HeadingResult",
    "fixed_heading",
    "velocity_angle",
    "hold_angle",
    "hold_index",
    "planar_moving",
    "planar_angle",
    "planar_velocity_yaw",
    "velocity_samples",
    "motion_directions",
    "rest_orders",
    "velocity_angle_rates",
    "velocity_heading",
    "optimise_heading",
    "heading_acceleration_cost",
]

_ORDER = 7  # B-spline order n = r + 3 with r = 4 (5.3.2)
PATH_MOVING_REL = 1e-6  # a path direction vector under this fraction of the largest is the
# solve's round-off, no direction (the "is it moving" threshold of :func:`velocity_samples`)


@dataclass(frozen=True, eq=False)
class HeadingProfile:
    """A heading ``theta(tau)`` with derivatives.

    Attributes:
        mode: ``"fixed"``, ``"velocity"`` or ``"optimised"``.
        spline: a ``scipy.interpolate.BSpline`` for the non-fixed modes.
        value: the constant yaw for ``fixed``.
    """

    mode: str
    spline: BSpline | None = None
    value: float = 0.0

    def derivatives(self, tau: np.ndarray | float, max_order: int = MAX_ORDER) -> np.ndarray:
        """``(max_order + 1,) + shape(tau)``: ``theta, theta', ...`` with respect to tau."""
        t = np.asarray(tau, dtype=float)
        out = np.zeros((max_order + 1,) + t.shape)
        if self.spline is None:
            out[0] = self.value
            return out
        for r in range(max_order + 1):
            out[r] = self.spline.derivative(r)(t) if r else self.spline(t)
        return out

    def __call__(self, tau: np.ndarray | float, order: int = 0) -> np.ndarray:
        """``theta^(order)(tau)``."""
        return self.derivatives(tau, order)[order]


def fixed_heading(yaw: float = 0.0) -> HeadingProfile:
    """Constant heading ``yaw`` rad (``b1d = [cos yaw, sin yaw, 0]``)."""
    if not np.isfinite(yaw):
        raise ValueError(f"yaw must be finite (got {yaw})")
    return HeadingProfile("fixed", None, float(yaw))


def velocity_angle(path: VirtualPath, tau: np.ndarray, *, rel_eps: float = PATH_MOVING_REL
                   ) -> np.ndarray:
    """Unwrapped planar velocity angle (eq. 5.17) on ``tau`` with the zero-velocity rule."""
    return planar_angle(*velocity_samples(path, tau, rel_eps=rel_eps))


REST_WINDOW = 0.005  # tau this close to a rest end reads its direction from the Taylor series


def velocity_samples(path: VirtualPath, tau: np.ndarray, *, rel_eps: float = PATH_MOVING_REL
                     ) -> tuple[np.ndarray, np.ndarray]:
    """``(directions, moving)``: a vector along the planar velocity at each ``tau``.

    Near an end where the conditions pin the first ``m`` planar orders to zero (a start at
    rest), the velocity is of size ``s^m`` and below ``s ~ 1e-3`` mostly round-off of the
    solve, so its angle there would follow the BLAS kernel. Within :data:`REST_WINDOW` of such
    an end the vector is the velocity's exact Taylor series over ``s^m / m!`` with the pinned
    terms left out (:func:`motion_directions`): the same direction, defined at rest too (the
    first free derivative's) and smooth in the path. ``moving`` is False where even that
    vector is round-off (5.3.1's rule, :func:`hold_angle`, then holds a neighbour's angle).
    """
    tau = np.asarray(tau, dtype=float)
    u = motion_directions(path, tau)
    moving = np.zeros(tau.shape, bool)
    near = np.zeros(tau.shape, bool)
    for _, _, _, idx in _rest_windows(path, tau):
        moving[idx] = planar_moving(u[idx], rel=rel_eps)
        near[idx] = True
    far = ~near
    if far.any():
        moving[far] = planar_moving(u[far], rel=rel_eps)
    return u, moving


def motion_directions(path: VirtualPath, tau: np.ndarray, derivatives=None) -> np.ndarray:
    """``(..., N, 3)``: :func:`velocity_samples`'s direction vectors, linear in the path.

    ``derivatives(s, r)`` gives ``P, ..., P^(r)`` on ``s`` ``(..., r + 1, len(s), 3)``
    (default: ``path``'s own); a move of the path's derivatives gives the vectors' move.
    Away from a rest end the vector is ``P'``; within the window of an end ``t0`` with ``m``
    pinned orders it is ``sign^m sum_{k > m} sigma^(k-1-m) m! / (k-1)! P^(k)(t0)``,
    ``sigma = tau - t0`` (exact: the window lies in one polynomial piece).
    """
    tau = np.asarray(tau, dtype=float)
    if derivatives is None:
        def derivatives(s, r):
            return path.derivatives(s, r)
    u = np.array(derivatives(tau, 1)[..., 1, :, :])
    for t0, m, top, idx in _rest_windows(path, tau):
        d = derivatives(np.array([t0]), top)[..., m + 1:, 0, :]  # (..., top - m, 3)
        k = np.arange(m + 1, top + 1)
        sigma = tau[idx][:, None] - t0
        fact = np.array([factorial(m) / factorial(j - 1) for j in k])
        coef = sigma ** (k - 1 - m) * fact * (1.0 if t0 == 0.0 else -1.0) ** m
        u[..., idx, :] = np.einsum("nk,...ka->...na", coef, d)
    return u


def rest_orders(path: VirtualPath) -> tuple[int, int]:
    """How many leading orders (1, 2, ...) the conditions pin to zero in the plane, per end."""
    def count(cond):
        pinned = np.all(cond[:, :2] == 0.0, axis=1)  # NaN (free) is not pinned
        return int(np.argmin(pinned)) if not pinned.all() else len(pinned)
    return count(path.start), count(path.end)


def _rest_windows(path: VirtualPath, tau: np.ndarray):
    """``(t0, m, top, indices)`` per rest end: its pinned orders, the path's degree, samples."""
    top = max(path.degrees)
    width = min(REST_WINDOW, *path.end_pieces)  # inside the end pieces: the series is exact
    out = []
    for t0, m in zip((0.0, 1.0), rest_orders(path), strict=True):
        idx = np.flatnonzero(np.abs(tau - t0) <= width)
        if m > 0 and idx.size:
            out.append((t0, m, top, idx))
    return out


def planar_moving(vec: np.ndarray, *, rel: float = 0.0, floor: float = 0.0) -> np.ndarray:
    """Where the planar part of ``(..., 2+)`` vectors is a direction, not round-off.

    Its size above ``max(floor, rel * largest)``: zero vectors never (the rule of 5.3.1
    then holds a neighbour's angle, :func:`hold_angle`).
    """
    size = np.hypot(vec[..., 0], vec[..., 1])
    return size > max(floor, rel * float(np.max(size, initial=0.0)))


def planar_angle(vec: np.ndarray, moving: np.ndarray) -> np.ndarray:
    """Unwrapped planar angle ``atan2(v2, v1)`` (eq. 5.17), held where not ``moving``."""
    return hold_angle(np.arctan2(vec[..., 1], vec[..., 0]), moving)


def hold_angle(ang: np.ndarray, moving: np.ndarray) -> np.ndarray:
    """Unwrapped angle, each not-``moving`` sample held at a moving sample's angle.

    The previous moving sample's, or the next one's where none comes before (the rule after
    eq. 5.17); zeros where nothing moves.
    """
    if not moving.any():
        return np.zeros_like(ang)
    return np.unwrap(ang[hold_index(moving)])


def hold_index(moving: np.ndarray) -> np.ndarray:
    """The sample each one takes its angle from in :func:`hold_angle` (itself where moving)."""
    idx = np.where(moving, np.arange(len(moving)), -1)
    idx = np.maximum.accumulate(idx)  # previous moving sample
    idx[idx < 0] = int(np.argmax(moving))  # none before: the next one
    return idx


def velocity_angle_rates(vel: np.ndarray, acc: np.ndarray, jerk: np.ndarray,
                         moving: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Time derivatives of the planar velocity angle ``atan2(v2, v1)`` from ``(N, 3)`` samples.

    ``rate = cross(v, a) / |v|^2`` and ``accel = cross(v, j) / |v|^2 - 2 cross(v, a) (v . a)
    / |v|^4`` (planar parts), both 0 where not ``moving`` (the held angle of 5.3.1).
    """
    sp2 = vel[:, 0] ** 2 + vel[:, 1] ** 2
    den = np.where(moving, sp2, 1.0)
    cr = vel[:, 0] * acc[:, 1] - vel[:, 1] * acc[:, 0]
    dt = vel[:, 0] * acc[:, 0] + vel[:, 1] * acc[:, 1]
    crd = vel[:, 0] * jerk[:, 1] - vel[:, 1] * jerk[:, 0]
    rate = np.where(moving, cr / den, 0.0)
    accel = np.where(moving, crd / den - 2 * cr * dt / den**2, 0.0)
    return rate, accel


def planar_velocity_yaw(vel: np.ndarray, acc: np.ndarray, jerk: np.ndarray, *,
                        rel: float = 0.0, floor: float = 0.0):
    """A lap's planar-velocity yaw from ``(N, 3)`` time samples: angle, rate, acceleration.

    The angle as :func:`planar_angle`, moving as :func:`planar_moving` with ``rel`` and
    ``floor``; its rates from :func:`velocity_angle_rates`.
    """
    moving = planar_moving(vel, rel=rel, floor=floor)
    return (planar_angle(vel, moving), *velocity_angle_rates(vel, acc, jerk, moving))


def velocity_heading(path: VirtualPath, *, samples: int = 2001) -> HeadingProfile:
    """Heading that follows the planar velocity exactly (``velocity`` mode)."""
    tau = np.linspace(0.0, 1.0, samples)
    theta = velocity_angle(path, tau)
    return HeadingProfile("velocity", make_interp_spline(tau, theta, k=5))


def _gram2(knots: np.ndarray, k: int) -> np.ndarray:
    """Exact ``int_0^1 B_i'' B_j''`` of the degree-``k`` basis (its products: degree ``2k - 4``)."""
    return gauss_gram(knots, k, BSpline(knots, np.eye(len(knots) - k - 1), k).derivative(2))


def heading_acceleration_cost(spline: BSpline) -> float:
    """``J = int_0^1 theta''(tau)^2 dtau`` (eq. 5.18), exact."""
    h = _gram2(spline.t, spline.k)
    return float(spline.c @ h @ spline.c)


@dataclass(frozen=True, eq=False)
class HeadingResult:
    """Result of :func:`optimise_heading`.

    Attributes:
        profile: the optimised :class:`HeadingProfile`.
        initial: the clamped least-squares spline (the optimiser's start).
        cost: ``J`` of the optimum (eq. 5.18).
        initial_cost: ``J`` of ``initial``.
        max_violation: largest band violation on a dense check grid (rad, 0 = inside).
        method: ``"qp"`` or ``"penalty"``.
        knots: the knot vector used.
        inserted_knots: knots added to make the least-squares guess feasible.
        iterations: optimiser iterations.
        wall_time: seconds.
        success: optimiser's convergence flag.
    """

    profile: HeadingProfile
    initial: HeadingProfile
    cost: float
    initial_cost: float
    max_violation: float
    method: str
    knots: np.ndarray
    inserted_knots: int
    iterations: int
    wall_time: float
    success: bool


def _violation(theta: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    return np.maximum(lo - theta, theta - hi)


@single_threaded
def optimise_heading(
    path: VirtualPath | None = None,
    *,
    tol: float,
    tau: np.ndarray | None = None,
    target: np.ndarray | None = None,
    n_knots: int = 15,
    method: Literal["qp", "penalty"] = "qp",
    clamp_start: bool = True,
    clamp_end: bool = False,
    start_angle: float | None = None,
    end_angle: float | None = None,
    samples: int = 501,
    check_samples: int = 5001,
    j_theta: float = 1e4,
    j_acc: float = 1e-4,
    max_inserted_knots: int = 40,
    max_iter: int = 500,
) -> HeadingResult:
    """Optimised heading within ``+-tol`` of the velocity angle (5.3.2).

    Args:
        path: virtual path whose planar velocity angle is tracked; or give ``tau``/``target``.
        tol: tolerance ``theta_tol`` (rad, > 0).
        tau: ``(S,)`` grid for a given target (instead of ``path``).
        target: ``(S,)`` unwrapped target angle on ``tau``.
        n_knots: unique knots including 0 and 1 (the thesis's 10-30).
        method: ``"qp"`` (hard constraints, global optimum) or ``"penalty"`` (eq. 5.22).
        clamp_start: fix the start angle and zero its derivatives up to 4.
        clamp_end: same at the end.
        start_angle: clamped start angle (default the target's first value).
        end_angle: clamped end angle (default the target's last value).
        samples: constraint/fit grid size.
        check_samples: dense grid for the final violation check.
        j_theta: penalty weight of the band violation (``penalty`` method).
        j_acc: weight of ``J`` (``penalty`` method).
        max_inserted_knots: knot insertions allowed for the initial guess.
        max_iter: optimiser iteration limit.

    Raises:
        PlannerError: ``status="heading_infeasible"`` when no spline of this size fits the band.
    """
    t0 = time.perf_counter()
    if not (np.isfinite(tol) and tol > 0):
        raise ValueError(f"tol must be a heading tolerance > 0 rad (got {tol})")
    if n_knots < 2:
        raise ValueError(f"n_knots must be >= 2 (got {n_knots})")
    if method not in ("qp", "penalty"):
        raise ValueError(f"method must be 'qp' or 'penalty' (got {method!r})")
    if path is not None:
        tau = np.linspace(0.0, 1.0, samples)
        target = velocity_angle(path, tau)
        dense_tau = np.linspace(0.0, 1.0, check_samples)
        dense_target = velocity_angle(path, dense_tau)
    else:
        if tau is None or target is None:
            raise ValueError("give a path, or both tau and target")
        tau, target = np.asarray(tau, float), np.asarray(target, float)
        dense_tau = np.linspace(tau[0], tau[-1], check_samples)
        dense_target = np.interp(dense_tau, tau, target)
    k = _ORDER - 1
    lo, hi = target - tol, target + tol
    a0 = target[0] if start_angle is None else float(start_angle)
    a1 = target[-1] if end_angle is None else float(end_angle)
    n_fix = MAX_ORDER + 1  # r + 1 repeated coefficients clamp the angle and derivatives 1..4

    interior = list(np.linspace(0.0, 1.0, n_knots)[1:-1])
    inserted = 0

    def knots_of(inner):
        return np.concatenate([np.zeros(_ORDER), np.sort(inner), np.ones(_ORDER)])

    def clamp(c):
        c = c.copy()
        if clamp_start:
            c[:n_fix] = a0
        if clamp_end:
            c[-n_fix:] = a1
        return c

    while True:
        knots = knots_of(interior)
        lsq = make_lsq_spline(tau, target, knots, k=k)
        c0 = clamp(lsq.c)
        theta0 = BSpline(knots, c0, k)(tau)
        viol = _violation(theta0, lo, hi)
        if viol.max() <= 0:
            break
        if inserted >= max_inserted_knots:
            raise PlannerError(
                f"no heading spline with {n_knots} knots (+{inserted} inserted) stays within "
                f"+-{tol:.3f} rad of the velocity angle (worst violation {viol.max():.3f} rad at "
                f"tau={tau[np.argmax(viol)]:.3f}); raise the tolerance or the knot count, or the "
                "path stops and turns there",
                status="heading_infeasible",
            )
        worst = float(tau[np.argmax(viol)])
        spacing = np.diff(np.concatenate([[0.0], np.sort(interior), [1.0]])).min()
        # a knot on top of an existing one would be a repeated knot (lower smoothness): nudge it
        existing = np.concatenate([[0.0], interior, [1.0]])
        if np.min(np.abs(existing - worst)) < 0.25 * spacing:
            near = existing[np.argmin(np.abs(existing - worst))]
            worst = near + 0.5 * spacing * (1 if worst >= near and near < 1 else -1)
        interior.append(float(np.clip(worst, 1e-6, 1 - 1e-6)))
        inserted += 1

    initial = HeadingProfile("optimised", BSpline(knots, c0, k))
    h = _gram2(knots, k)
    design = BSpline.design_matrix(tau, knots, k).toarray()
    n_c = len(c0)
    free = np.ones(n_c, dtype=bool)
    if clamp_start:
        free[:n_fix] = False
    if clamp_end:
        free[-n_fix:] = False
    fixed_part = c0 * ~free
    b_free = design[:, free]
    b_fix = design @ fixed_part
    h_ff = h[np.ix_(free, free)]
    h_fx = h[np.ix_(free, ~free)] @ c0[~free] if (~free).any() else np.zeros(free.sum())
    scale = max(float(c0 @ h @ c0), 1e-12)

    def full(z):
        c = fixed_part.copy()
        c[free] = z
        return c

    def acc_cost(z):
        return float(z @ h_ff @ z + 2 * z @ h_fx + c0[~free] @ h[np.ix_(~free, ~free)] @ c0[~free])

    z0 = c0[free]
    dense_design = BSpline.design_matrix(dense_tau, knots, k).toarray()
    dense_lo, dense_hi = dense_target - tol, dense_target + tol
    iterations, success = 0, True
    if method == "qp":
        # Hard band on the grid, tightened by ``1e-4 tol`` so that what happens between check
        # points (order 1e-7 rad) stays inside the true band. The dense check's violators are
        # added as constraints and the QP re-solved (cutting planes).
        margin = 1e-4 * tol
        rows_b, rows_lo, rows_hi = b_free, lo + margin - b_fix, hi - margin - b_fix
        z = z0
        for _ in range(6):
            cb, clo, chi = rows_b, rows_lo, rows_hi
            res = minimize(
                lambda z: acc_cost(z) / scale,
                z,
                jac=lambda z: (2 * h_ff @ z + 2 * h_fx) / scale,
                method="SLSQP",
                constraints=[{
                    "type": "ineq",
                    "fun": lambda z, cb=cb, clo=clo, chi=chi: np.concatenate(
                        [cb @ z - clo, chi - cb @ z]),
                    "jac": lambda z, cb=cb: np.vstack([cb, -cb]),
                }],
                options={"maxiter": max_iter, "ftol": 1e-12},
            )
            iterations += int(res.nit)
            success = bool(res.success)
            z = res.x
            th = dense_design @ full(z)
            bad = _violation(th, dense_lo + margin, dense_hi - margin) > 0
            if not bad.any():
                break
            d_fix = dense_design @ fixed_part
            rows_b = np.vstack([rows_b, dense_design[bad][:, free]])
            rows_lo = np.concatenate([rows_lo, dense_lo[bad] + margin - d_fix[bad]])
            rows_hi = np.concatenate([rows_hi, dense_hi[bad] - margin - d_fix[bad]])
    else:
        def penalty(z):
            th = b_free @ z + b_fix
            j_theta_val = max(0.0, float(_violation(th, lo, hi).max()))
            return j_theta * j_theta_val + j_acc * acc_cost(z)

        res = minimize(penalty, z0, method="Powell",
                       options={"maxiter": max_iter, "xtol": 1e-8, "ftol": 1e-8})
        iterations, success, z = int(res.nit), bool(res.success), res.x
    if acc_cost(z) > acc_cost(z0):
        z = z0
    spline = BSpline(knots, full(z), k)
    dense_violation = float(max(0.0, _violation(spline(dense_tau), dense_target - tol,
                                                dense_target + tol).max()))
    return HeadingResult(
        profile=HeadingProfile("optimised", spline),
        initial=initial,
        cost=heading_acceleration_cost(spline),
        initial_cost=heading_acceleration_cost(initial.spline),
        max_violation=dense_violation,
        method=method,
        knots=knots,
        inserted_knots=inserted,
        iterations=iterations,
        wall_time=time.perf_counter() - t0,
        success=success,
    )
