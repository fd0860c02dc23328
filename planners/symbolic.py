"""The staged planner's feasibility sample as CasADi expressions, beside the numpy one.

The vehicle's own symbolic twin (its dynamics, the flatness map) is the core's,
:mod:`quadrace_env.symbolic`. :func:`sample_function` is one sample of the staged planner's
feasibility (:func:`planners.feasibility.evaluate`): virtual-domain path and heading
derivatives and the mapping's ``lambda`` to rotor thrusts and time-domain derivatives, by the
chain rule that the numpy side uses too (:func:`planners.mapping.chain_rule`);
``tests/unit/planners/test_planner.py`` checks it against numpy.
"""

from __future__ import annotations

import numpy as np

from planners.errors import require_casadi
from planners.mapping import chain_rule
from quadrace_env.symbolic import thrust_function
from quadrace_env.vehicle import Vehicle

__all__ = ["sample_function", "sparse_dm", "SAMPLE_ROWS"]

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
