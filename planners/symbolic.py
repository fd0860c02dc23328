"""The planner's physics as CasADi expressions, beside the numpy ones they mirror.

:func:`thrust_function` is :func:`quadrace_env.flatness.inverse_dynamics` for one sample (the
direct and time-optimal solvers and the path stage build on it); :func:`sample_function` is one
sample of the staged planner's feasibility (:func:`planners.feasibility.evaluate`): virtual-domain
path and heading derivatives and the mapping's ``lambda`` to rotor thrusts and time-domain
derivatives, by the chain rule that the numpy side uses too (:func:`planners.mapping.chain_rule`).
``tests/test_direct.py`` and ``tests/test_planner.py`` check both against numpy.
"""

from __future__ import annotations

import numpy as np

from planners.errors import require_casadi
from planners.mapping import chain_rule
from quadrace_env.vehicle import Vehicle

__all__ = ["thrust_function", "sample_function", "sparse_dm", "SAMPLE_ROWS"]

#: rows of :func:`sample_function`'s output: the rotor thrusts, then velocity, acceleration,
#: jerk and snap (time domain, 3 each)
SAMPLE_ROWS = {"thrusts": slice(0, 4), "velocity": slice(4, 7), "acceleration": slice(7, 10),
               "jerk": slice(10, 13), "snap": slice(13, 16)}

_SAMPLE_CACHE: dict = {}


def sparse_dm(a: np.ndarray):
    """A CasADi matrix of ``a`` that stores its non-zeros only.

    A dense one makes every row of a product depend on every variable, and the Hessian dense.
    """
    from scipy.sparse import csc_matrix

    ca = require_casadi()
    return ca.DM(csc_matrix(np.where(np.abs(a) > 0, a, 0.0)))


def sample_function(vehicle: Vehicle, n: int = 1):
    """CasADi ``(p, h, l) -> (16,)`` for one feasibility sample, and its Jacobians.

    ``p`` is ``(12,)``: the virtual path's derivatives of orders 1-4 (3 each, in order), ``h``
    ``(3,)`` the heading and its first two tau-derivatives, ``l`` ``(4,)`` ``lambda`` and its
    first three; the output's rows are :data:`SAMPLE_ROWS`. Returns ``(f, df/dl, df/d(p, l),
    df/dh)`` (``(16, 4)``, ``(16, 16)`` and ``(16, 3)`` per sample), mapped over
    ``n`` samples (inputs and outputs side by side in columns), cached per vehicle and ``n``.
    """
    key = (vehicle.mass, vehicle.gravity, np.asarray(vehicle.inertia, float).tobytes(),
           np.asarray(vehicle.allocation_inv, float).tobytes())
    if key not in _SAMPLE_CACHE:
        ca = require_casadi()
        p, h, lam = ca.SX.sym("p", 12), ca.SX.sym("h", 3), ca.SX.sym("l", 4)
        ls = [lam[i] for i in range(4)]
        x = chain_rule([ca.SX.zeros(3)] + [p[3 * r:3 * r + 3] for r in range(4)], ls)
        yaw = chain_rule([h[0], h[1], h[2]], ls)
        thrusts = thrust_function(ca, vehicle, None)(x[2], x[3], x[4], ca.vertcat(*yaw))
        out = ca.vertcat(thrusts, x[1], x[2], x[3], x[4])
        _SAMPLE_CACHE[key] = (
            ca.Function("sample", [p, h, lam], [out]),
            ca.Function("sample_dl", [p, h, lam], [ca.jacobian(out, lam)]),
            ca.Function("sample_dpl", [p, h, lam], [ca.jacobian(out, ca.vertcat(p, lam))]),
            ca.Function("sample_dh", [p, h, lam], [ca.jacobian(out, h)]))
    if (key, n) not in _SAMPLE_CACHE:
        if len(_SAMPLE_CACHE) > 32:
            _SAMPLE_CACHE.clear()
            return sample_function(vehicle, n)
        _SAMPLE_CACHE[key, n] = tuple(f.map(n) for f in _SAMPLE_CACHE[key])
    return _SAMPLE_CACHE[key, n]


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
