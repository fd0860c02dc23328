"""The core's physics as CasADi expressions, a symbolic twin beside the numpy one.

:func:`dynamics_function` is the rigid-body model of :func:`quadrace_env.dynamics.derivative`
(attitude as a unit quaternion ``(w, x, y, z)``, body to NED, so an optimiser's state stays
small), :func:`rk4_function` one RK4 step of it; :func:`thrust_function` is the flatness map of
:func:`quadrace_env.flatness.inverse_dynamics` for one sample. The planners' optimisers (direct,
time-optimal, the path stages) are built on them; ``tests/unit/quadrace_env/test_symbolic.py``
checks each against its numpy twin. CasADi is imported only when one is built (:func:`require_casadi`).
"""

from __future__ import annotations

import numpy as np

from quadrace_env.vehicle import Vehicle

__all__ = ["require_casadi", "dynamics_function", "rk4_function", "thrust_function"]


def require_casadi():
    """Import CasADi, or raise ``ModuleNotFoundError`` naming the extra that installs it."""
    try:
        import casadi
    except ImportError as exc:
        raise ModuleNotFoundError(
            "the time-optimal solver and method 'direct' need CasADi: pip install "
            "'quadrace[optimal]' (or pip install casadi)", name="casadi") from exc
    return casadi


def dynamics_function(vehicle: Vehicle):
    """CasADi ``(x, u) -> x'``: ``x = (p, v, q, Omega)`` ``(13,)``, ``u`` the rotor thrusts.

    NED, thrust along ``-b3``: ``p' = v``, ``v' = g e3 - (f / m) b3``, ``q' = q (0, Omega) / 2``
    (``q`` normalised first, so a drifting iterate keeps a rotation),
    ``Omega' = J^-1 (M - Omega x J Omega)``, with ``(f, M) = L u``. No motor lag and no
    external force: the optimisers' model of the vehicle.
    """
    ca = require_casadi()
    m, g = vehicle.mass, vehicle.gravity
    jm = ca.DM(vehicle.inertia)
    jinv = ca.DM(vehicle.inertia_inv)
    alloc = ca.DM(vehicle.allocation)
    x = ca.SX.sym("x", 13)
    u = ca.SX.sym("u", 4)
    v_, q_, w_ = x[3:6], x[6:10], x[10:13]
    qn = q_ / ca.norm_2(q_)
    qw, qx, qy, qz = qn[0], qn[1], qn[2], qn[3]
    b3 = ca.vertcat(2 * (qx * qz + qw * qy), 2 * (qy * qz - qw * qx), 1 - 2 * (qx * qx + qy * qy))
    wrench = ca.mtimes(alloc, u)
    acc = ca.vertcat(0, 0, g) - wrench[0] / m * b3
    qdot = 0.5 * ca.vertcat(-qx * w_[0] - qy * w_[1] - qz * w_[2],
                            qw * w_[0] + qy * w_[2] - qz * w_[1],
                            qw * w_[1] - qx * w_[2] + qz * w_[0],
                            qw * w_[2] + qx * w_[1] - qy * w_[0])
    wdot = ca.mtimes(jinv, wrench[1:] - ca.cross(w_, ca.mtimes(jm, w_)))
    return ca.Function("f", [x, u], [ca.vertcat(v_, acc, qdot, wdot)])


def rk4_function(f):
    """CasADi ``(x, u, h) -> x(h)``: one classical RK4 step of ``f`` with ``u`` held."""
    ca = require_casadi()
    x, u, h = ca.SX.sym("x", 13), ca.SX.sym("u", 4), ca.SX.sym("h")
    k1 = f(x, u)
    k2 = f(x + h / 2 * k1, u)
    k3 = f(x + h / 2 * k2, u)
    k4 = f(x + h * k3, u)
    return ca.Function("rk4", [x, u, h], [x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)])


def thrust_function(ca, vehicle: Vehicle, yaw: float | str | None):
    """CasADi ``(a, j, s[, psi | v]) -> rotor thrusts`` for one sample (3-vectors in, 4 out).

    The same map as :func:`quadrace_env.flatness.inverse_dynamics`: ``b3`` the unit of
    ``g e3 - a``, ``b2`` the unit of ``b3 x b1d``, ``b1 = b2 x b3``, ``Omega = vee(R^T R')``,
    ``Omega' = vee(R^T R'')``, ``M = J Omega' + Omega x J Omega``. With a fixed ``yaw``
    ``b1d`` is constant; with ``yaw=None`` a fourth input ``psi = (psi, psi', psi'')`` gives
    ``b1d = (cos psi, sin psi, 0)`` and its derivatives; with ``yaw="velocity"`` the fourth
    input is the velocity ``v`` and ``b1d`` is the unit of its planar part (eq. 5.17's heading
    ``atan2(v2, v1)`` without the angle, its derivatives from the planar acceleration and
    jerk).
    """
    a, j, sn = ca.SX.sym("a", 3), ca.SX.sym("j", 3), ca.SX.sym("s", 3)

    def unit(u, du, ddu):
        n = ca.norm_2(u)
        e = u / n
        dn = ca.dot(e, du)
        de = (du - e * dn) / n
        ddn = ca.dot(de, du) + ca.dot(e, ddu)
        dde = (ddu - 2 * de * dn - e * ddn) / n
        return e, de, dde, n

    g = ca.DM([0.0, 0.0, vehicle.gravity])
    b3, db3, ddb3, norm = unit(g - a, -j, -sn)
    if yaw == "velocity":
        v = ca.SX.sym("v", 3)
        planar = ca.DM([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 0.0]])
        h, dh, ddh, _ = unit(planar @ v, planar @ a, planar @ j)
        inputs = [a, j, sn, v]
    elif yaw is None:
        psi = ca.SX.sym("psi", 3)
        c, si = ca.cos(psi[0]), ca.sin(psi[0])
        h = ca.vertcat(c, si, 0.0)
        hp = ca.vertcat(-si, c, 0.0)
        dh = hp * psi[1]
        ddh = hp * psi[2] - h * psi[1] ** 2
        inputs = [a, j, sn, psi]
    else:
        h = ca.DM([np.cos(yaw), np.sin(yaw), 0.0])
        dh = ddh = ca.DM.zeros(3)
        inputs = [a, j, sn]
    b2, db2, ddb2, _ = unit(ca.cross(b3, h), ca.cross(db3, h) + ca.cross(b3, dh),
                            ca.cross(ddb3, h) + 2 * ca.cross(db3, dh) + ca.cross(b3, ddh))
    b1 = ca.cross(b2, b3)
    db1 = ca.cross(db2, b3) + ca.cross(b2, db3)
    ddb1 = ca.cross(ddb2, b3) + 2 * ca.cross(db2, db3) + ca.cross(b2, ddb3)
    rot = ca.horzcat(b1, b2, b3)
    w_hat = rot.T @ ca.horzcat(db1, db2, db3)
    wd_hat = rot.T @ ca.horzcat(ddb1, ddb2, ddb3)
    def vee(m):  # the skew part (R^T R'' = hat(Omega') + hat(Omega)^2, the square symmetric)
        return 0.5 * ca.vertcat(m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1])

    omega, omega_dot = vee(w_hat), vee(wd_hat)
    jm = ca.DM(vehicle.inertia)
    moment = jm @ omega_dot + ca.cross(omega, jm @ omega)
    wrench = ca.vertcat(vehicle.mass * norm, moment)
    return ca.Function("thrusts", inputs, [ca.DM(vehicle.allocation_inv) @ wrench])
