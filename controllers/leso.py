"""Linear Extended State Observers (thesis 7.2, eqs. 7.27-7.28), batched, exactly discretised.

Translational (the thesis), NED: with ``gamma = D / m`` the unknown disturbance acceleration,

    v_hat' = gamma_hat + beta1 (v - v_hat) - f R e3 / m + g e3
    gamma_hat' = beta2 (v - v_hat)

and ``D_hat = m gamma_hat`` enters the modified controller (eqs. 7.24-7.26). The error dynamics
``e = [v - v_hat, (gamma - gamma_hat)/omega_c]`` obey ``e' = A~ e + [0, gamma'/omega_c]`` with
``A~ = [[-4 omega_c, omega_c], [-3 omega_c, 0]]`` when ``beta1 = 4 omega_c`` and
``beta2 = 3 omega_c^2`` (eq. 7.2 as printed says ``3 omega_c``; the error dynamics 7.30 use
``3 omega_c^2``, which puts the poles at ``-omega_c`` and ``-3 omega_c``). The steady bound is
``||gamma - gamma_hat|| <= sqrt(78) delta / (3 omega_c)`` for ``||gamma'|| <= delta`` (7.39).

Rotational (beyond the thesis, 9.2): the same observer on ``J Omega' = M - Omega x J Omega +
M_d`` estimates the moment disturbance ``M_d``.

Each observer update holds its inputs over the control period and uses the exact
zero-order-hold discretisation of the linear 2x2 dynamics (``scipy.linalg.expm``), so it is
stable and exact at any control rate. Observer states are explicit :class:`ESOState` tuples.
"""

from __future__ import annotations

from functools import lru_cache
from typing import NamedTuple

import numpy as np
from scipy.linalg import expm

from quadrace_env.rotations import cross
from quadrace_env.vehicle import Vehicle

__all__ = ["ESOState", "eso_gains", "leso_step", "rotational_eso_step", "zoh_matrices"]


class ESOState(NamedTuple):
    """Observer state, both fields ``B + (3,)``.

    ``x_hat`` is the estimated velocity (or body rate), ``d_hat`` the estimated disturbance
    acceleration.
    """

    x_hat: np.ndarray
    d_hat: np.ndarray


def eso_gains(*, beta1: float | None = None, beta2: float | None = None,
              bandwidth: float | None = None) -> tuple[float, float]:
    """``(beta1, beta2)`` given directly or from a bandwidth ``omega_c`` (4 omega_c, 3 omega_c^2).

    Raises ``ValueError`` unless ``beta1^2 > 4 beta2 > 0`` (real, distinct, stable poles).
    """
    if bandwidth is not None:
        if not bandwidth > 0:
            raise ValueError(f"bandwidth must be > 0 rad/s (got {bandwidth})")
        beta1, beta2 = 4.0 * bandwidth, 3.0 * bandwidth**2
    if beta1 is None or beta2 is None:
        raise ValueError("give beta1 and beta2, or bandwidth")
    if not (beta1 > 0 and beta2 > 0 and beta1**2 > 4 * beta2):
        raise ValueError(f"LESO gains need beta1^2 > 4 beta2 > 0 (got beta1={beta1}, "
                         f"beta2={beta2})")
    return float(beta1), float(beta2)


@lru_cache(maxsize=64)
def zoh_matrices(beta1: float, beta2: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact ZOH ``z+ = Phi z + Gamma u`` for ``z = [x_hat, d_hat]``, ``u = [x, a_known]``."""
    a = np.array([[-beta1, 1.0], [-beta2, 0.0]])
    b = np.array([[beta1, 1.0], [beta2, 0.0]])
    big = np.zeros((4, 4))
    big[:2, :2] = a
    big[:2, 2:] = b
    e = expm(big * dt)
    return e[:2, :2], e[:2, 2:]


def _step(obs: ESOState, x: np.ndarray, known: np.ndarray, beta1: float, beta2: float,
          dt: float) -> ESOState:
    phi, gam = zoh_matrices(beta1, beta2, dt)
    xh = phi[0, 0] * obs.x_hat + phi[0, 1] * obs.d_hat + gam[0, 0] * x + gam[0, 1] * known
    dh = phi[1, 0] * obs.x_hat + phi[1, 1] * obs.d_hat + gam[1, 0] * x + gam[1, 1] * known
    return ESOState(xh, dh)


def leso_step(obs: ESOState, vel: np.ndarray, collective: np.ndarray, rot: np.ndarray,
              dt: float, *, vehicle: Vehicle, beta1: float, beta2: float) -> ESOState:
    """Advance the translational LESO by ``dt`` with measured velocity and applied thrust.

    Args:
        obs: current estimate.
        vel: ``B + (3,)`` measured velocity, m/s.
        collective: ``B`` applied collective thrust ``f``, N.
        rot: ``B + (3, 3)`` attitude.
        dt: control period, s.
        vehicle: vehicle parameters.
        beta1: observer gain, 1/s.
        beta2: observer gain, 1/s^2.
    """
    known = -(np.asarray(collective)[..., None] / vehicle.mass) * rot[..., :, 2]
    known = known.copy()
    known[..., 2] += vehicle.gravity
    return _step(obs, vel, known, beta1, beta2, dt)


def rotational_eso_step(obs: ESOState, omega: np.ndarray, moment: np.ndarray, dt: float, *,
                        vehicle: Vehicle, beta1: float, beta2: float) -> ESOState:
    """Advance the body-rate ESO; ``d_hat`` is ``J^-1 M_d`` (rad/s^2)."""
    jw = omega @ vehicle.inertia.T
    known = (moment - cross(omega, jw)) @ vehicle.inertia_inv.T
    return _step(obs, omega, known, beta1, beta2, dt)
