"""Sub-Riemannian extremals on SE(3) (thesis ch. 3).

Closed-form curves, the extremal flow, parametric optimisation and obstacle avoidance by
velocity biasing.

Frame: the ``e^s`` frame of the thesis's Figure 2.1a (ch. 3-4); :data:`R_S` (eq. 2.2) maps it to
NED (``x = R_s x^s``, ``R = R_s R^s``, eq. 2.1). Curves start at the origin with ``R^s(0) = I``.

**Kinematics and cost.** ``x' = R nu``, ``R' = R hat(Omega)`` (eq. 3.6) with body velocities
``nu`` and rates ``Omega``, cost ``1/2 int sum m_i nu_i^2 + c_i Omega_i^2`` (eqs. 3.8, 3.43). With
the momenta ``p = mu_1..3``, ``L = mu_4..6`` the optimal controls are ``nu = p / m``,
``Omega = L / c`` (eqs. 3.11, 3.45) and the Hamiltonian flow (eqs. 3.14, 3.47) is the Lie-Poisson
system ``p' = p x Omega``, ``L' = L x Omega + p x nu``, with the conserved ``H`` (eq. 3.12, 3.46)
and Casimirs ``|p|^2`` and ``p . L`` (eqs. 3.15, 3.16). The single-velocity case of 3.2 is
the limit ``1/m_2 = 1/m_3 = 0`` (no sway/heave), ``1/c_1 = 0`` (no roll control), ``m_1 = 1``,
``c_2 = c_3 = c``. :func:`extremal_flow` integrates this flow numerically (any initial momenta).

**Particular solutions, in closed form.** In the thesis's particular solutions (eqs. 3.27,
3.56) the momenta rotate at a constant rate ``theta'`` about one body axis, and so do the
controls: ``nu = P(theta) nu_0``, ``Omega = P(theta) w_0`` with ``P = Rx(theta)`` (single) or
``Rz(-theta)`` (multiple). Then ``S = R P(theta)`` turns at the constant rate
``w = w_0 + theta' a`` (``a`` the rotation axis of ``P``, signed), so

    R(t) = S_0 exp(t hat w) P(theta(t))^T,   x(t) = S_0 J(t) nu_0,
    J(t) = t I + (1 - cos gt) / g^2 hat w + (g t - sin gt) / g^3 hat w^2,   g = |w|,

a helix; every derivative of ``x`` is ``S_0 exp(t hat w) hat w^k nu_0``. ``g`` is the thesis's
``gamma`` (eq. 3.39) and ``w / g`` holds its ``j_1, j_2``. This replaces eqs. 3.38-3.42 and
3.67-3.68, whose scan has slips: ``j_1, j_2`` of eq. 3.39 lack a square root (they are the
components of the unit vector ``w / g``), ``Omega_1 = mu_4`` in eq. 3.25 is a costate, not a
control (3.7 has no roll control), and eq. 3.56's ``s`` is ``eta_1``.
``tests/unit/planners/test_subriemannian.py``
checks the closed form against :func:`extremal_flow`.

**Parameters (the optimisation vectors of eqs. 3.77, 3.78).**

* Single velocity, ``Xi_1 = [mu_3(0), mu_5(0), mu_6(0), T]`` with ``mu_1 = nu_1``: ``eta_1 =
  |(mu_5, mu_6)|``, ``beta = atan2(mu_5, -mu_6)``, ``eta_2 = eta_1 mu_3 / mu_6``, ``mu_2 = eta_2
  sin beta``, ``mu_4 = nu_1 (eta_1^2 + c eta_2^2) / (eta_1 eta_2)`` (eq. 3.26). (Reading: the
  scan's ``Xi_1`` lists ``mu_1(0)``, but ``mu_1 = nu_1`` is fixed and the reachable-set bounds
  3.71 draw ``mu_3, mu_5, mu_6``; with this reading the thesis's ``Xi_1`` reaches
  ``[6.00, 12.02, 16.07]`` for its target ``[6, 12, 15]``.)
* Multiple velocities, ``Xi_2 = [mu_2(0), mu_4(0), mu_5(0), T]`` with the fixed ``mu_3 = nu_3``
  (the thesis sets the costate, eq. 3.56), ``m_1 = m_2 = m``, ``c_1 = c_2 = c``:
  ``mu_1 = mu_2 mu_4 / mu_5`` (eq. 3.55), ``eta_2 = |(mu_1, mu_2)|``, ``eta_1 = (mu_1 mu_4 +
  mu_2 mu_5) / eta_2`` (signed), ``mu_6 = nu_3 (c eta_2 (m - m_3) / (m m_3 eta_1) + eta_1 / eta_2)``
  (eq. 3.54), ``beta = atan2(mu_2, -mu_1)``. With this reading the thesis's ``Xi_2`` reaches its
  target ``[-8, 2, 4]`` to 1e-3 m.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np
from scipy.integrate import solve_ivp
from scipy.optimize import minimize

from quadrace_env.rotations import hat

__all__ = ["R_S", "SRCurve", "single_velocity_curve", "multiple_velocity_curve",
           "extremal_flow", "conserved_quantities", "SolveStatus", "SolveResult",
           "solve_position", "avoid_obstacles", "random_bias_directions", "CurveError",
           "SRTrajectory"]

#: eq. 2.2: e^s frame -> NED
R_S = np.diag([1.0, -1.0, -1.0])


class CurveError(ValueError):
    """Invalid curve parameters (the message names the parameter)."""


def _rx(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    out = np.zeros(np.shape(a) + (3, 3))
    out[..., 0, 0] = 1.0
    out[..., 1, 1], out[..., 1, 2], out[..., 2, 1], out[..., 2, 2] = c, -s, s, c
    return out


def _rz(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    out = np.zeros(np.shape(a) + (3, 3))
    out[..., 2, 2] = 1.0
    out[..., 0, 0], out[..., 0, 1], out[..., 1, 0], out[..., 1, 1] = c, -s, s, c
    return out


def _expm_so3(w: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``exp(t hat w)`` for times ``t`` (``(N,)``) by Rodrigues."""
    g = float(np.linalg.norm(w))
    k = hat(w)
    k2 = k @ k
    t = np.asarray(t, dtype=float)[:, None, None]
    if g < 1e-12:
        return np.eye(3) + t * k + 0.5 * t**2 * k2
    return np.eye(3) + np.sin(g * t) / g * k + (1 - np.cos(g * t)) / g**2 * k2


@dataclass(frozen=True, eq=False)
class SRCurve:
    """A particular extremal (see the module docstring), evaluated in closed form.

    Attributes:
        kind: ``"single"`` or ``"multiple"``.
        mu0: ``(6,)`` initial momenta ``mu(0)``.
        duration: ``T``, s.
        inv_mass: ``(3,)`` ``1 / m_i`` (0 for an uncontrolled direction).
        inv_inertia: ``(3,)`` ``1 / c_i``.
        nu0, w, axis: rotating-frame body velocity, constant rate of ``S`` and the rotation
            axis of ``P`` (signed unit vector).
        theta_rate, beta: ``theta = theta_rate t + beta``.
        origin, rot0: start pose (``x(0)``, ``R(0)``) in the ``e^s`` frame.
    """

    kind: str
    mu0: np.ndarray
    duration: float
    inv_mass: np.ndarray
    inv_inertia: np.ndarray
    nu0: np.ndarray
    w: np.ndarray
    axis: np.ndarray
    theta_rate: float
    beta: float
    origin: np.ndarray = field(default_factory=lambda: np.zeros(3))
    rot0: np.ndarray = field(default_factory=lambda: np.eye(3))

    def _p(self, theta: np.ndarray) -> np.ndarray:
        return _rx(theta) if self.axis[0] != 0 else _rz(-theta)

    @property
    def s0(self) -> np.ndarray:
        """``S_0 = R(0) P(beta)``."""
        return self.rot0 @ self._p(np.array(self.beta))

    @property
    def speed(self) -> float:
        """Constant translational speed ``|nu|``, m/s (eq. 3.69)."""
        return float(np.linalg.norm(self.nu0))

    @property
    def length(self) -> float:
        """Path length ``|nu| T``, m."""
        return self.speed * self.duration

    def derivatives(self, t: np.ndarray, order: int = 4) -> np.ndarray:
        """``(order + 1, N, 3)``: position, velocity, ... at times ``t`` (``e^s`` frame)."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        w = self.w
        g = float(np.linalg.norm(w))
        k = hat(w)
        k2 = k @ k
        tt = t[:, None, None]
        if g < 1e-9:
            jint = tt * np.eye(3) + 0.5 * tt**2 * k + tt**3 / 6.0 * k2
        else:
            jint = (tt * np.eye(3) + (1 - np.cos(g * tt)) / g**2 * k
                    + (g * tt - np.sin(g * tt)) / g**3 * k2)
        s0 = self.s0
        out = [self.origin + (s0 @ jint @ self.nu0)]
        e = _expm_so3(w, t)
        v = self.nu0
        for _ in range(order):
            out.append(s0 @ e @ v)
            v = k @ v
        return np.stack(out)

    def position(self, t: np.ndarray) -> np.ndarray:
        """``(N, 3)`` positions, m (``e^s`` frame)."""
        return self.derivatives(t, 0)[0]

    def attitude(self, t: np.ndarray) -> np.ndarray:
        """``(N, 3, 3)`` attitudes ``R^s(t)``."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        theta = self.theta_rate * t + self.beta
        return self.s0 @ _expm_so3(self.w, t) @ np.swapaxes(self._p(theta), -1, -2)

    def controls(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(nu, Omega)`` body velocities and rates at ``t`` (``(N, 3)`` each)."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        p = self._p(self.theta_rate * t + self.beta)
        w0 = self.w - self.theta_rate * self.axis
        return p @ self.nu0, p @ w0

    def moved(self, origin: np.ndarray, rot0: np.ndarray) -> SRCurve:
        """The same curve started from pose ``(origin, rot0)`` (left translation on SE(3))."""
        return SRCurve(self.kind, self.mu0, self.duration, self.inv_mass, self.inv_inertia,
                       self.nu0, self.w, self.axis, self.theta_rate, self.beta,
                       np.asarray(origin, dtype=float), np.asarray(rot0, dtype=float))

    def end_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """``(x(T), R(T))``."""
        return self.position([self.duration])[0], self.attitude([self.duration])[0]


def _positive(name: str, v: float) -> float:
    v = float(v)
    if not (np.isfinite(v) and v > 0):
        raise CurveError(f"weighting {name} must be a finite number > 0 (got {v!r})")
    return v


def single_velocity_curve(xi, *, nu1: float = 1.0, c: float = 200.0) -> SRCurve:
    """The single-velocity particular extremal of 3.2 for ``Xi_1 = [mu3, mu5, mu6, T]``."""
    c = _positive("c", c)
    mu3, mu5, mu6, T = (float(x) for x in xi)
    eta1 = float(np.hypot(mu5, mu6))
    if eta1 < 1e-12 or abs(mu6) < 1e-12 or not T >= 0:
        raise CurveError("Xi_1 needs (mu5, mu6) != 0, mu6 != 0 and T >= 0 (got "
                         f"{[mu3, mu5, mu6, T]})")
    beta = float(np.arctan2(mu5, -mu6))
    eta2 = eta1 * mu3 / mu6
    if abs(eta2) < 1e-12:
        raise CurveError("Xi_1 needs mu3 != 0 (eta_2 = 0 makes the curve singular)")
    theta_rate = nu1 * eta1 / (c * eta2)
    mu0 = np.array([nu1, eta2 * np.sin(beta), mu3, nu1 * (eta1**2 + c * eta2**2) / (eta1 * eta2),
                    mu5, mu6])
    axis = np.array([1.0, 0.0, 0.0])
    w = np.array([theta_rate, 0.0, -eta1 / c])
    return SRCurve("single", mu0, T, np.array([1.0, 0.0, 0.0]), np.array([0.0, 1 / c, 1 / c]),
                   np.array([nu1, 0.0, 0.0]), w, axis, theta_rate, beta)


def multiple_velocity_curve(xi, *, nu3: float = 1.0, c: float = 20.0, c3: float = 1.0,
                            m: float = 5.0, m3: float = 50.0) -> SRCurve:
    """The multiple-velocity particular extremal of 3.3 for ``Xi_2 = [mu2, mu4, mu5, T]``."""
    c, c3, m, m3 = (_positive(n, v) for n, v in (("c", c), ("c3", c3), ("m", m), ("m3", m3)))
    mu2, mu4, mu5, T = (float(x) for x in xi)
    if abs(mu5) < 1e-12 or not T >= 0:
        raise CurveError(f"Xi_2 needs mu5 != 0 and T >= 0 (got {[mu2, mu4, mu5, T]})")
    mu1 = mu2 * mu4 / mu5
    eta2 = float(np.hypot(mu1, mu2))
    if eta2 < 1e-12:
        raise CurveError("Xi_2 needs mu2 != 0 (eta_2 = 0 makes the curve singular)")
    eta1 = (mu1 * mu4 + mu2 * mu5) / eta2
    if abs(eta1) < 1e-12:
        raise CurveError("Xi_2 needs mu1 mu4 + mu2 mu5 != 0 (eta_1 = 0)")
    mu3 = nu3
    mu6 = nu3 * (c * eta2 * (m - m3) / (m * m3 * eta1) + eta1 / eta2)
    beta = float(np.arctan2(mu2, -mu1))
    theta_rate = mu6 / c3 - mu3 * eta1 / (c * eta2)
    axis = np.array([0.0, 0.0, -1.0])
    nu0 = np.array([-eta2 / m, 0.0, mu3 / m3])
    w0 = np.array([-eta1 / c, 0.0, mu6 / c3])
    return SRCurve("multiple", np.array([mu1, mu2, mu3, mu4, mu5, mu6]), T,
                   np.array([1 / m, 1 / m, 1 / m3]), np.array([1 / c, 1 / c, 1 / c3]), nu0,
                   w0 + theta_rate * axis, axis, theta_rate, beta)


def extremal_flow(mu0, t_eval, *, inv_mass, inv_inertia, rtol: float = 1e-11) -> dict:
    """Integrate the Hamiltonian flow (eqs. 3.14, 3.47) with the kinematics (eq. 3.6).

    Returns ``{"mu": (N, 6), "rot": (N, 3, 3), "pos": (N, 3)}`` at ``t_eval`` (start at the
    origin, ``R = I``).
    """
    im = np.asarray(inv_mass, dtype=float)
    ic = np.asarray(inv_inertia, dtype=float)
    t_eval = np.asarray(t_eval, dtype=float)

    def f(_t, z):
        p, lam, r = z[0:3], z[3:6], z[6:15].reshape(3, 3)
        nu, om = im * p, ic * lam
        dp = np.cross(p, om)
        dl = np.cross(lam, om) + np.cross(p, nu)
        return np.concatenate([dp, dl, (r @ hat(om)).ravel(), r @ nu])

    z0 = np.concatenate([np.asarray(mu0, dtype=float), np.eye(3).ravel(), np.zeros(3)])
    sol = solve_ivp(f, (0.0, float(t_eval[-1])), z0, t_eval=t_eval, method="DOP853",
                    rtol=rtol, atol=rtol)
    y = sol.y.T
    return {"mu": y[:, 0:6], "rot": y[:, 6:15].reshape(-1, 3, 3), "pos": y[:, 15:18]}


def conserved_quantities(mu: np.ndarray, *, inv_mass, inv_inertia) -> dict:
    """``H`` (eqs. 3.12/3.46), ``I_2 = |p|^2`` (3.15), ``I_3 = p . L`` (3.16) for ``(..., 6)``."""
    mu = np.asarray(mu, dtype=float)
    p, lam = mu[..., 0:3], mu[..., 3:6]
    h = 0.5 * (np.sum(np.asarray(inv_mass) * p**2, axis=-1)
               + np.sum(np.asarray(inv_inertia) * lam**2, axis=-1))
    return {"H": h, "I2": np.sum(p**2, axis=-1), "I3": np.sum(p * lam, axis=-1)}


class SolveStatus(StrEnum):
    """Outcome of a parametric optimisation."""

    CONVERGED = "converged"
    UNREACHED = "unreached"
    INVALID = "invalid_input"


@dataclass(frozen=True, eq=False)
class SolveResult:
    """Result of :func:`solve_position`.

    Attributes:
        status: :class:`SolveStatus`.
        message: what happened (and what to change when it failed).
        xi: ``(4,)`` the optimisation vector found (NaN when invalid).
        curve: the curve (None when invalid).
        position_error: ``|x_des - x(T)|``, m.
        solve_time_s: wall time.
        iterations: optimiser iterations.
    """

    status: SolveStatus
    message: str
    xi: np.ndarray
    curve: SRCurve | None
    position_error: float
    solve_time_s: float
    iterations: int = 0


def _builder(kind: str, weights: dict):
    if kind == "single":
        return lambda xi: single_velocity_curve(xi, **weights)
    if kind == "multiple":
        return lambda xi: multiple_velocity_curve(xi, **weights)
    raise CurveError(f"kind must be 'single' or 'multiple' (got {kind!r})")


def solve_position(x_des, *, kind: str = "single", weights: dict | None = None,
                   xi0=(1.0, 1.0, 1.0, 1.0), v_des=None, j_x: float = 1.0, j_v: float = 0.0,
                   tol: float = 1e-3, t_max: float | None = None, max_iter: int = 500
                   ) -> SolveResult:
    """Parametric optimisation: eq. 3.80 (final position) or, with ``v_des``, eq. 3.82.

    Minimises ``j_x |x_des - x(T)| + j_v |v_des - x'(T)|`` over ``Xi`` with ``0 <= T``
    (``<= t_max``) by SLSQP from ``xi0`` (thesis: ``[1, 1, 1, 1]``; the position term is
    squared inside the solver for smoothness). Returns a :class:`SolveResult`; an unreachable
    target gives status ``unreached`` with the distance left, bad weightings ``invalid_input``.
    """
    t0 = time.perf_counter()
    weights = dict(weights or {})
    try:
        build = _builder(kind, weights)
        for k, v in weights.items():
            if k in ("c", "c3", "m", "m3"):
                _positive(k, v)
    except (CurveError, TypeError) as exc:
        return SolveResult(SolveStatus.INVALID, str(exc), np.full(4, np.nan), None, np.inf,
                           time.perf_counter() - t0)
    x_des = np.asarray(x_des, dtype=float)
    vd = None if v_des is None else np.asarray(v_des, dtype=float)

    def cost(xi):
        try:
            d = build(xi).derivatives([xi[3]], 1)
        except CurveError:
            return 1e9
        if not np.all(np.isfinite(d)):
            return 1e9
        val = j_x * float(np.sum((x_des - d[0, 0]) ** 2))
        if vd is not None and j_v > 0:
            val += j_v * float(np.linalg.norm(vd - d[1, 0]))
        return val

    bounds = [(None, None)] * 3 + [(0.0, t_max)]
    res = minimize(cost, np.asarray(xi0, dtype=float), method="SLSQP", bounds=bounds,
                   options={"maxiter": max_iter, "ftol": 1e-14})
    xi = res.x
    try:
        curve = build(xi)
        err = float(np.linalg.norm(x_des - curve.position([xi[3]])[0]))
    except CurveError as exc:
        return SolveResult(SolveStatus.UNREACHED, f"optimiser ended at a singular curve: {exc}",
                           xi, None, np.inf, time.perf_counter() - t0, int(res.nit))
    ok = err <= tol
    msg = ("reached the target" if ok else
           f"closest approach {err:.3g} m > tol {tol:g} m: the target is not reachable from "
           "this start with these weightings (try another initial guess or weighting)")
    return SolveResult(SolveStatus.CONVERGED if ok else SolveStatus.UNREACHED, msg, xi, curve,
                       err, time.perf_counter() - t0, int(res.nit))


def random_bias_directions(n: int, *, rng: np.random.Generator) -> np.ndarray:
    """``(n, 3)`` unit biasing directions from angles uniform in ``[0, 2 pi]`` (eq. 3.83).

    The scan's eq. 3.83 is garbled; this reading takes the first column of ``Rz(phi3) Ry(phi2)
    Rx(phi1)``, i.e. ``[cos phi2 cos phi3, cos phi2 sin phi3, -sin phi2]``.
    """
    phi = rng.uniform(0.0, 2.0 * np.pi, (n, 3))
    c2 = np.cos(phi[:, 1])
    return np.stack([c2 * np.cos(phi[:, 2]), c2 * np.sin(phi[:, 2]), -np.sin(phi[:, 1])],
                    axis=1)


def _collides(curve: SRCurve, obstacles: np.ndarray, samples: int = 400) -> bool:
    if len(obstacles) == 0:
        return False
    pts = curve.position(np.linspace(0.0, curve.duration, samples))
    d = np.linalg.norm(pts[:, None, :] - obstacles[None, :, :3], axis=-1)
    return bool(np.any(d <= obstacles[None, :, 3]))


def avoid_obstacles(x_des, obstacles, *, kind: str = "single", weights: dict | None = None,
                    n: int = 50, rng: np.random.Generator, j_x: float = 1.0, j_v: float = 0.5,
                    tol: float = 1e-2) -> dict:
    """3.6: curves biased towards random final-velocity directions; the shortest that misses.

    ``n`` curves are solved with eq. 3.82 towards random directions (eq. 3.83); a biased curve
    that misses the target is then polished on the position alone from where the bias left it.
    Those that reach the target and miss every sphere ``[x1, x2, x3, r]`` are kept and the
    shortest wins (weights ``j_x``, ``j_v`` are not given in the thesis; these are ours).

    Returns ``{"best": SolveResult or None, "candidates", "reached", "collision_free",
    "status", "message", "solve_time_s"}``.
    """
    obstacles = np.asarray(obstacles, dtype=float).reshape(-1, 4)
    t0 = time.perf_counter()
    results = []
    for v in random_bias_directions(n, rng=rng):
        r = solve_position(x_des, kind=kind, weights=weights, v_des=v, j_x=j_x, j_v=j_v, tol=tol)
        if r.status == SolveStatus.INVALID:
            return {"best": None, "candidates": 0, "reached": 0, "collision_free": 0,
                    "status": r.status.value, "message": r.message, "solve_time_s": 0.0}
        if r.status == SolveStatus.UNREACHED and np.all(np.isfinite(r.xi)):
            # the bias shaped the curve; polish the position from there (keeps the shape)
            r = solve_position(x_des, kind=kind, weights=weights, xi0=r.xi, tol=tol)
        results.append(r)
    reached = [r for r in results if r.status == SolveStatus.CONVERGED]
    free = [r for r in reached if not _collides(r.curve, obstacles)]
    best = min(free, key=lambda r: r.curve.length) if free else None
    return {"best": best, "candidates": len(results), "reached": len(reached),
            "collision_free": len(free),
            "status": "converged" if best else "no_collision_free_curve",
            "message": ("shortest collision-free curve selected" if best else
                        "no biased curve both reached the target and missed the obstacles; try "
                        "more directions or the RRT planner"),
            "solve_time_s": time.perf_counter() - t0}


class SRTrajectory:
    """Curves (or a concatenated RRT path) as a time-parametrised reference in NED.

    Implements the :class:`quadrace_env.trajectory.Trajectory` protocol: ``evaluate(t)`` gives
    position ... snap of ``R_s x^s`` (eq. 2.1) and a fixed heading ``yaw`` (rad). A single curve
    is smooth; a concatenated path is only C^1 at the joins (the velocity is continuous, the
    acceleration jumps), which :meth:`continuity` measures and :meth:`check` turns into a clear
    error for consumers that need more (the controllers' flatness feed-forward uses
    acceleration, jerk and snap).

    Args:
        segments: curves, each already moved to its start pose, flown one after the other.
        yaw: heading of the quadrotor following the path, rad.
    """

    def __init__(self, segments: list[SRCurve], *, yaw: float = 0.0):
        if not segments:
            raise CurveError("a trajectory needs at least one curve segment")
        self.segments = list(segments)
        self.starts = np.concatenate([[0.0], np.cumsum([s.duration for s in segments])])
        self.yaw = float(yaw)

    @property
    def duration(self) -> float:
        """Total time, s."""
        return float(self.starts[-1])

    @property
    def length(self) -> float:
        """Total path length, m."""
        return float(sum(s.length for s in self.segments))

    def _derivs(self, t: np.ndarray, order: int) -> np.ndarray:
        t = np.clip(np.atleast_1d(np.asarray(t, dtype=float)), 0.0, self.duration)
        idx = np.clip(np.searchsorted(self.starts, t, side="right") - 1, 0,
                      len(self.segments) - 1)
        out = np.zeros((order + 1, len(t), 3))
        for k, seg in enumerate(self.segments):
            sel = idx == k
            if sel.any():
                out[:, sel] = seg.derivatives(t[sel] - self.starts[k], order)
        return out

    def evaluate(self, t: np.ndarray):
        """:class:`quadrace_env.trajectory.TrajectoryPoint` in NED at times ``t`` (s)."""
        from quadrace_env.trajectory import TrajectoryPoint

        d = self._derivs(t, 4) @ R_S.T
        n = d.shape[1]
        return TrajectoryPoint(d[0], d[1], d[2], d[3], d[4], np.full(n, self.yaw), np.zeros(n),
                               np.zeros(n))

    def continuity(self) -> dict[str, float]:
        """Largest jump at the joins of position, velocity, acceleration, jerk, snap."""
        names = ("position", "velocity", "acceleration", "jerk", "snap")
        jumps = np.zeros(5)
        for k in range(1, len(self.segments)):
            a = self.segments[k - 1].derivatives([self.segments[k - 1].duration], 4)[:, 0]
            b = self.segments[k].derivatives([0.0], 4)[:, 0]
            jumps = np.maximum(jumps, np.linalg.norm(a - b, axis=-1))
        return dict(zip(names, jumps.tolist(), strict=True))

    def check(self, order: int = 4, tol: float = 1e-6) -> None:
        """Raise ``ValueError`` naming the first derivative up to ``order`` that jumps."""
        names = ("position", "velocity", "acceleration", "jerk", "snap")
        jumps = self.continuity()
        for k in range(order + 1):
            if jumps[names[k]] > tol:
                joins = [round(float(x), 3) for x in self.starts[1:-1]]
                raise ValueError(
                    f"the path cannot supply a continuous {names[k]}: it jumps by "
                    f"{jumps[names[k]]:.3g} at the segment joins t = {joins} s (sub-Riemannian "
                    f"segments join C^1, thesis 4.2); a tracking controller's feed-forward needs "
                    f"derivatives up to order {order} — fly a single curve, or accept the jumps")

    def save(self, path, *, layout: str = "standard", dt: float = 1e-3,
             meta: dict | None = None) -> None:
        """Write the planner ``.npz`` contract (thrusts by inverse dynamics) for ``Track-v0``."""
        import io
        import json

        from quadrace_env.flatness import inverse_dynamics
        from quadrace_env.io import atomic_write_bytes
        from quadrace_env.vehicle import load_vehicle

        t = np.append(np.arange(0.0, self.duration, dt), self.duration)
        p = self.evaluate(t)
        flat = inverse_dynamics(p.acc, p.jerk, p.snap, p.yaw, p.yaw_rate, p.yaw_acc,
                                vehicle=load_vehicle(layout), on_singular="nan")
        arrays = dict(zip(("pos", "vel", "acc", "jerk", "snap", "yaw", "yaw_rate", "yaw_acc"), p,
                          strict=True))
        info = {"kind": "subriemannian", "layout": layout, "segments": len(self.segments),
                "lap_time": self.duration, **(meta or {})}
        buf = io.BytesIO()
        np.savez_compressed(buf, t=t, thrusts=flat.thrusts, meta=np.array(json.dumps(info)),
                            **arrays)
        atomic_write_bytes(path, buf.getvalue())
