"""Fused, compiled RK4 step of the rigid-body equations (the integrator behind ``dynamics.step``).

This is :func:`quadrace_env.dynamics.derivative` and the classical RK4 combination written once
as a scalar loop over batch members and compiled with numba, so one call advances ``N`` vehicles
without the ~40 temporary numpy arrays per stage of the broadcast form. The equations, frames and
units are those of :mod:`quadrace_env.dynamics` (NED, FRD body, thrust along ``-b3``):

    x' = v,  v' = g e3 - (f / m) R e3 + D / m,  R' = R hat(Omega),
    Omega' = J^-1 (M + M_d - Omega x J Omega),  f_i' = (f_cmd,i - f_i) / tau   (tau > 0)

with ``[f, M] = L f_rotor``. With ``tau = 0`` the rotor thrust is the (already saturated)
command. After the step the attitude gets two Newton iterations of the polar decomposition,
``R <- R (3 I - R^T R) / 2`` (as :func:`quadrace_env.rotations.orthonormalize`).

``tests/unit/quadrace_env/test_dynamics.py`` checks this kernel against an RK4 built from the numpy
``derivative`` (agreement to round-off), so the two forms cannot drift apart.

Per-member state is packed into a row of :data:`~quadrace_env.state.STATE_SIZE` numbers, its
fields named in :mod:`quadrace_env.state` (position, velocity, ``R`` row-major, body rates,
rotor thrusts).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit, prange

from quadrace_env.kernels import BatchKernel
from quadrace_env.state import OMEGA0, POS0, ROT0, ROTOR0, STATE_SIZE, VEL0
from quadrace_env.wind import sample_point

__all__ = ["rk4_step", "rk4_drag_steps", "WindDrag", "MAX_POSITION", "MAX_SPEED", "MAX_RATE"]

#: divergence bounds: a state beyond them (or non-finite) counts as diverged (m, m/s, rad/s)
MAX_POSITION, MAX_SPEED, MAX_RATE = 1e4, 1e3, 1e3

_NY = STATE_SIZE


@njit(cache=True, inline="always")
def _deriv(y, cmd, frc, mom, inv_m, jm, jinv, alloc, tau, g, dy):  # pragma: no cover - compiled
    if tau > 0.0:
        t0, t1, t2, t3 = y[ROTOR0], y[ROTOR0 + 1], y[ROTOR0 + 2], y[ROTOR0 + 3]
        dy[ROTOR0] = (cmd[0] - t0) / tau
        dy[ROTOR0 + 1] = (cmd[1] - t1) / tau
        dy[ROTOR0 + 2] = (cmd[2] - t2) / tau
        dy[ROTOR0 + 3] = (cmd[3] - t3) / tau
    else:
        t0, t1, t2, t3 = cmd[0], cmd[1], cmd[2], cmd[3]
        dy[ROTOR0] = 0.0
        dy[ROTOR0 + 1] = 0.0
        dy[ROTOR0 + 2] = 0.0
        dy[ROTOR0 + 3] = 0.0
    f = alloc[0, 0] * t0 + alloc[0, 1] * t1 + alloc[0, 2] * t2 + alloc[0, 3] * t3
    m0 = alloc[1, 0] * t0 + alloc[1, 1] * t1 + alloc[1, 2] * t2 + alloc[1, 3] * t3 + mom[0]
    m1 = alloc[2, 0] * t0 + alloc[2, 1] * t1 + alloc[2, 2] * t2 + alloc[2, 3] * t3 + mom[1]
    m2 = alloc[3, 0] * t0 + alloc[3, 1] * t1 + alloc[3, 2] * t2 + alloc[3, 3] * t3 + mom[2]
    dy[POS0] = y[VEL0]
    dy[POS0 + 1] = y[VEL0 + 1]
    dy[POS0 + 2] = y[VEL0 + 2]
    fm = f * inv_m
    dy[VEL0] = -fm * y[ROT0 + 2] + frc[0] * inv_m
    dy[VEL0 + 1] = -fm * y[ROT0 + 5] + frc[1] * inv_m
    dy[VEL0 + 2] = -fm * y[ROT0 + 8] + g + frc[2] * inv_m
    w0, w1, w2 = y[OMEGA0], y[OMEGA0 + 1], y[OMEGA0 + 2]
    for i in range(3):
        r0 = y[ROT0 + 3 * i]
        r1 = y[ROT0 + 1 + 3 * i]
        r2 = y[ROT0 + 2 + 3 * i]
        dy[ROT0 + 3 * i] = r1 * w2 - r2 * w1
        dy[ROT0 + 1 + 3 * i] = r2 * w0 - r0 * w2
        dy[ROT0 + 2 + 3 * i] = r0 * w1 - r1 * w0
    j0 = jm[0, 0] * w0 + jm[0, 1] * w1 + jm[0, 2] * w2
    j1 = jm[1, 0] * w0 + jm[1, 1] * w1 + jm[1, 2] * w2
    j2 = jm[2, 0] * w0 + jm[2, 1] * w1 + jm[2, 2] * w2
    q0 = m0 - (w1 * j2 - w2 * j1)
    q1 = m1 - (w2 * j0 - w0 * j2)
    q2 = m2 - (w0 * j1 - w1 * j0)
    dy[OMEGA0] = jinv[0, 0] * q0 + jinv[0, 1] * q1 + jinv[0, 2] * q2
    dy[OMEGA0 + 1] = jinv[1, 0] * q0 + jinv[1, 1] * q1 + jinv[1, 2] * q2
    dy[OMEGA0 + 2] = jinv[2, 0] * q0 + jinv[2, 1] * q1 + jinv[2, 2] * q2


@njit(cache=True, inline="always")
def _project(y, rm, tmp):  # pragma: no cover - compiled
    for i in range(3):
        for j in range(3):
            rm[i, j] = y[ROT0 + 3 * i + j]
    for _ in range(2):
        for i in range(3):  # tmp = 3 I - R^T R
            for j in range(3):
                s = rm[0, i] * rm[0, j] + rm[1, i] * rm[1, j] + rm[2, i] * rm[2, j]
                tmp[i, j] = (3.0 if i == j else 0.0) - s
        for i in range(3):
            a0, a1, a2 = rm[i, 0], rm[i, 1], rm[i, 2]
            for j in range(3):
                rm[i, j] = 0.5 * (a0 * tmp[0, j] + a1 * tmp[1, j] + a2 * tmp[2, j])
    for i in range(3):
        for j in range(3):
            y[ROT0 + 3 * i + j] = rm[i, j]


@njit(cache=True, inline="always")
def _rk4_row(yb, cb, fb, mb, inv_m, dt, jm, jinv, alloc, tau, g, ob, k, z, rm, tmp
             ):  # pragma: no cover - compiled
    """One RK4 step of one member, ``yb`` -> ``ob``; whether ``ob`` is finite and in bounds.

    ``k`` ``(4, 22)``, ``z`` ``(22,)``, ``rm``, ``tmp`` ``(3, 3)`` are scratch.
    """
    _deriv(yb, cb, fb, mb, inv_m, jm, jinv, alloc, tau, g, k[0])
    for i in range(_NY):
        z[i] = yb[i] + 0.5 * dt * k[0, i]
    _deriv(z, cb, fb, mb, inv_m, jm, jinv, alloc, tau, g, k[1])
    for i in range(_NY):
        z[i] = yb[i] + 0.5 * dt * k[1, i]
    _deriv(z, cb, fb, mb, inv_m, jm, jinv, alloc, tau, g, k[2])
    for i in range(_NY):
        z[i] = yb[i] + dt * k[2, i]
    _deriv(z, cb, fb, mb, inv_m, jm, jinv, alloc, tau, g, k[3])
    for i in range(_NY):
        ob[i] = yb[i] + (dt / 6.0) * (k[0, i] + 2.0 * k[1, i] + 2.0 * k[2, i] + k[3, i])
    if tau <= 0.0:
        for i in range(4):
            ob[ROTOR0 + i] = cb[i]
    _project(ob, rm, tmp)
    ok = True
    for i in range(_NY):
        if not np.isfinite(ob[i]):
            ok = False
    for i in range(3):
        if (abs(ob[POS0 + i]) > MAX_POSITION or abs(ob[VEL0 + i]) > MAX_SPEED
                or abs(ob[OMEGA0 + i]) > MAX_RATE):
            ok = False
    return ok


@njit(cache=True, inline="always")
def _rk4_member(b, y, cmd, frc, mom, inv_m, dt, steps, jm, jinv, alloc, tau, g, out, bad, freeze,
                k, z, rm, tmp, cur):  # pragma: no cover - compiled
    """Member ``b``: ``steps`` RK4 steps with its inputs held, from ``y[b]`` into ``out[b]``.

    The state stays in the ``(22,)`` scratch ``cur`` between steps, so the substeps of a
    control period cost one read and one write of the batch. A member that diverges is marked
    in ``bad``; with ``freeze`` it keeps its last finite state and stops (its inputs are held,
    so every later step would diverge the same way).
    """
    cb, fb, mb, im = cmd[b], frc[b], mom[b], inv_m[b]
    ob = out[b]
    for i in range(_NY):
        cur[i] = y[b, i]
    for _ in range(steps):
        if not _rk4_row(cur, cb, fb, mb, im, dt, jm, jinv, alloc, tau, g, ob, k, z, rm, tmp):
            bad[b] = True
            if freeze:
                for i in range(_NY):
                    ob[i] = cur[i]
                return
        for i in range(_NY):
            cur[i] = ob[i]


#: members per chunk of the threaded variant: each chunk allocates its scratch once (a few
#: hundred bytes), instead of an ``(N, 5, 22)`` scratch array per call (14 MB at 16384)
_CHUNK = 256


@njit(cache=True, inline="always")
def _scratch():  # pragma: no cover - compiled
    """One member's scratch, allocated once per chunk of members.

    ``k`` (4, 22), ``z``, ``cur`` (22,), ``rm``, ``tmp`` (3, 3); for the drag kernel also
    ``frc`` (3,), ``mom`` (zeros, 3) and ``turb`` (3,).
    """
    return (np.empty((4, _NY)), np.empty(_NY), np.empty(_NY), np.empty((3, 3)),
            np.empty((3, 3)), np.empty(3), np.zeros(3), np.empty(3))


# serial and threaded variants, picked by batch size (quadrace_env.kernels)
@njit(cache=True)
def _rk4_serial(y, cmd, frc, mom, inv_m, dt, steps, jm, jinv, alloc, tau, g, freeze
                ):  # pragma: no cover - compiled
    n = y.shape[0]
    out = np.empty_like(y)
    bad = np.zeros(n, dtype=np.bool_)
    k, z, cur, rm, tmp, _, _, _ = _scratch()
    for b in range(n):
        _rk4_member(b, y, cmd, frc, mom, inv_m, dt, steps, jm, jinv, alloc, tau, g, out, bad,
                    freeze, k, z, rm, tmp, cur)
    return out, bad


@njit(cache=True, parallel=True)
def _rk4_parallel(y, cmd, frc, mom, inv_m, dt, steps, jm, jinv, alloc, tau, g, freeze
                  ):  # pragma: no cover - compiled
    n = y.shape[0]
    out = np.empty_like(y)
    bad = np.zeros(n, dtype=np.bool_)
    for c in prange((n + _CHUNK - 1) // _CHUNK):
        k, z, cur, rm, tmp, _, _, _ = _scratch()
        for b in range(c * _CHUNK, min(n, (c + 1) * _CHUNK)):
            _rk4_member(b, y, cmd, frc, mom, inv_m, dt, steps, jm, jinv, alloc, tau, g, out, bad,
                        freeze, k, z, rm, tmp, cur)
    return out, bad


_RK4 = BatchKernel("integrator.rk4_step", _rk4_serial, _rk4_parallel)

#: the most RK4 steps one call takes (a control period is a handful)
MAX_STEPS = 100_000


def _check_steps(steps) -> int:
    """``steps`` as an int in ``[1, MAX_STEPS]``, else a ValueError naming it."""
    if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or not (
            1 <= steps <= MAX_STEPS):
        raise ValueError(f"steps={steps!r}: the number of RK4 steps must be an integer in "
                         f"[1, {MAX_STEPS}]")
    return int(steps)


def _check_shapes(y: np.ndarray, **rows) -> int:
    """The batch size of ``y`` ``(N, 22)``, each of ``rows`` checked against it.

    ``rows``: ``name=(array, trailing shape)``, each must be ``(N,) + trailing``, else a
    ValueError naming it (the compiled kernels do not bounds-check).
    """
    if y.ndim != 2 or y.shape[1] != _NY:
        raise ValueError(f"y has shape {y.shape}; packed states are (N, {_NY})")
    n = y.shape[0]
    for name, (arr, trailing) in rows.items():
        if np.shape(arr) != (n,) + trailing:
            raise ValueError(f"{name} has shape {np.shape(arr)}; expected {(n,) + trailing}, one "
                             f"row per member of y")
    return n


def rk4_step(y: np.ndarray, cmd: np.ndarray, force: np.ndarray, moment: np.ndarray,
             inv_mass: np.ndarray, dt: float, *, inertia: np.ndarray, inertia_inv: np.ndarray,
             allocation: np.ndarray, motor_time_constant: float, gravity: float,
             freeze: bool = False, steps: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Advance packed states ``y`` (``(N, 22)``) by ``steps`` RK4 steps of ``dt`` seconds.

    The inputs are held over the steps; ``steps=n`` is ``n`` calls with ``steps=1`` (the same
    arithmetic, so the same numbers), without the batch's round trips through memory between
    them: a control period of an env with a steady disturbance is one call.

    Args:
        y: packed states (see module docstring), float64, C-contiguous.
        cmd: ``(N, 4)`` saturated rotor thrust commands, N.
        force: ``(N, 3)`` inertial disturbance force, N.
        moment: ``(N, 3)`` body disturbance moment, N m.
        inv_mass: ``(N,)`` inverse masses, 1/kg.
        dt: step, s.
        inertia: ``(3, 3)`` inertia matrix, kg m^2.
        inertia_inv: its inverse.
        allocation: ``(4, 4)`` rotor thrusts -> ``[f, M]``.
        motor_time_constant: first-order rotor lag, s (0 for none).
        gravity: m/s^2.
        freeze: members whose new state diverges (non-finite, or beyond :data:`MAX_POSITION`,
            :data:`MAX_SPEED`, :data:`MAX_RATE`) keep their last state that did not (and take
            no further steps).
        steps: RK4 steps, at least 1.

    Returns:
        The new ``(N, 22)`` packed states and the ``(N,)`` boolean mask of diverged members.
    """
    steps = _check_steps(steps)
    n = _check_shapes(y, cmd=(cmd, (4,)), force=(force, (3,)), moment=(moment, (3,)),
                      inv_mass=(inv_mass, ()))
    return _RK4.select(n)(y, cmd, force, moment, inv_mass, float(dt), steps, inertia,
                          inertia_inv, allocation, float(motor_time_constant), float(gravity),
                          bool(freeze))


class WindDrag(NamedTuple):
    """Drag (eq. 7.41) in banked wind, as ``disturbances.BankedWind`` computes it.

    In the form :func:`rk4_drag_steps` reads: per member the realisation ``index``, speed
    ``scale`` and ``offset``; the bank's series and geometry; ``coef = -rho C_d A / 2``.
    """

    series: np.ndarray
    index: np.ndarray
    scale: np.ndarray
    offset: np.ndarray
    e_u: np.ndarray
    e_v: np.ndarray
    e_w: np.ndarray
    mean_speed: float
    dt: float
    n_t: int
    g0: float
    dg: float
    n_g: int
    coef: float


@njit(cache=True, inline="always")
def _drag_member(b, y, cmd, inv_m, dt, steps, t0, w, jm, jinv, alloc, tau, g, out, bad, freeze,
                 k, z, rm, tmp, cur, frc, mom, turb):  # pragma: no cover - compiled
    """Member ``b``: ``steps`` RK4 steps, the drag recomputed at the start of each.

    The arithmetic of ``BankedWind.force`` then :func:`rk4_step`, step by step, freezing
    included (a frozen member tries the next step from its frozen state, as the loop does).
    """
    cb, im = cmd[b], inv_m[b]
    s = w.scale[b]
    ob = out[b]
    for i in range(_NY):
        cur[i] = y[b, i]
    for j in range(steps):
        t = t0[b] + j * dt
        sample_point(w.series, w.index[b], s * t + w.offset[b], cur[POS0], cur[POS0 + 1],
                     cur[POS0 + 2], w.e_u, w.e_v, w.e_w, w.mean_speed, w.dt, w.n_t, w.g0, w.dg,
                     w.n_g, turb)
        for c in range(3):
            wind = s * ((w.mean_speed + turb[0]) * w.e_u[c] + turb[1] * w.e_v[c]
                        + turb[2] * w.e_w[c])
            rel = cur[VEL0 + c] - wind
            frc[c] = w.coef * rel * abs(rel)
        if _rk4_row(cur, cb, frc, mom, im, dt, jm, jinv, alloc, tau, g, ob, k, z, rm, tmp):
            for i in range(_NY):
                cur[i] = ob[i]
        else:
            bad[b] = True
            if not freeze:
                for i in range(_NY):
                    cur[i] = ob[i]
    for i in range(_NY):
        ob[i] = cur[i]


@njit(cache=True)
def _drag_serial(y, cmd, inv_m, dt, steps, t0, w, jm, jinv, alloc, tau, g, freeze
                 ):  # pragma: no cover - compiled
    n = y.shape[0]
    out = np.empty_like(y)
    bad = np.zeros(n, dtype=np.bool_)
    k, z, cur, rm, tmp, frc, mom, turb = _scratch()
    for b in range(n):
        _drag_member(b, y, cmd, inv_m, dt, steps, t0, w, jm, jinv, alloc, tau, g, out, bad,
                     freeze, k, z, rm, tmp, cur, frc, mom, turb)
    return out, bad


@njit(cache=True, parallel=True)
def _drag_parallel(y, cmd, inv_m, dt, steps, t0, w, jm, jinv, alloc, tau, g, freeze
                   ):  # pragma: no cover - compiled
    n = y.shape[0]
    out = np.empty_like(y)
    bad = np.zeros(n, dtype=np.bool_)
    for c in prange((n + _CHUNK - 1) // _CHUNK):
        k, z, cur, rm, tmp, frc, mom, turb = _scratch()
        for b in range(c * _CHUNK, min(n, (c + 1) * _CHUNK)):
            _drag_member(b, y, cmd, inv_m, dt, steps, t0, w, jm, jinv, alloc, tau, g, out, bad,
                         freeze, k, z, rm, tmp, cur, frc, mom, turb)
    return out, bad


_DRAG = BatchKernel("integrator.rk4_drag_steps", _drag_serial, _drag_parallel)


def rk4_drag_steps(y: np.ndarray, cmd: np.ndarray, inv_mass: np.ndarray, dt: float,
                   t0: np.ndarray, wind: WindDrag, *, steps: int, inertia: np.ndarray,
                   inertia_inv: np.ndarray, allocation: np.ndarray, motor_time_constant: float,
                   gravity: float, freeze: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """``steps`` RK4 steps of ``dt`` in banked wind, the drag re-sampled before each step.

    The same numbers as ``steps`` calls of :func:`rk4_step`, each with the force
    ``BankedWind.force(t0 + j dt, state)``
    (``tests/unit/quadrace_env/test_dynamics.py``), in one pass over the
    batch: each member's wind cells stay in cache across its steps. ``t0`` is ``(N,)``, the
    members' clocks at the first step; the other arguments are :func:`rk4_step`'s.
    """
    steps = _check_steps(steps)
    n = _check_shapes(y, cmd=(cmd, (4,)), inv_mass=(inv_mass, ()), t0=(t0, ()),
                      **{f"wind.{k}": (getattr(wind, k), ()) for k in ("index", "scale", "offset")})
    return _DRAG.select(n)(y, cmd, inv_mass, float(dt), steps,
                           np.ascontiguousarray(t0, dtype=float), wind, inertia, inertia_inv,
                           allocation, float(motor_time_constant), float(gravity), bool(freeze))
