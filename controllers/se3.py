"""Lee's geometric SE(3) tracking controller (thesis 7.1.1, eqs. 7.1-7.8), batched.

Frames: NED inertial, FRD body, thrust along ``-b3``. With ``A = -k_x e_x - k_v e_v - m g e3 +
m a_d - D_hat`` (``D_hat`` = 0 for the standard controller, the LESO estimate for the modified
one, eqs. 7.24-7.26):

* ``b3_c = -A / ||A||`` — the thesis's eq. 7.8 prints it without the minus sign; in NED the
  thrust must point against gravity, as eq. 7.26 has it;
* ``f = -A . R e3`` — projected on the *actual* thrust axis, as in Lee et al. [88] (the thesis's
  7.1 writes ``R_d e3``; the two agree when attitude errors vanish);
* ``R_c = [b2_c x b3_c, b2_c, b3_c]`` with ``b2_c = b3_c x b1_d / ||b3_c x b1_d||`` and the
  heading vector ``b1_d = [cos psi, sin psi, 0]`` (axes as columns);
* ``M = -k_R e_R - k_Omega e_Omega + Omega x J Omega - J (hat(Omega) R^T R_c Omega_d -
  R^T R_c Omega_d')`` with ``e_R = vee(R_c^T R - R^T R_c) / 2`` and ``e_Omega = Omega -
  R^T R_c Omega_d``; the feed-forward ``Omega_d, Omega_d'`` come from the reference's jerk, snap
  and heading derivatives through :func:`quadrace_env.flatness.inverse_dynamics`.

Gains are data (``controllers/data/gains.toml``); the defaults are the thesis's.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from importlib import resources
from typing import NamedTuple

import numpy as np

from quadrace_env.dynamics import QuadState
from quadrace_env.flatness import inverse_dynamics
from quadrace_env.rotations import cross, dot, hat, norm, vee
from quadrace_env.vehicle import Vehicle

__all__ = ["SE3Gains", "load_gains", "se3_wrench", "attitude_command", "AttitudeCommand",
           "Reference", "reference_feedforward"]


@dataclass(frozen=True)
class SE3Gains:
    """Gains of eqs. 7.1-7.2.

    ``k_x = kx_per_kg m`` (N/m), ``k_v = kv_per_kg m`` (N s/m), ``k_R`` (N m/rad),
    ``k_Omega`` (N m s/rad).
    """

    kx_per_kg: float = 10.0
    kv_per_kg: float = 5.6
    kR: float = 15.0
    kOmega: float = 2.54

    def __post_init__(self) -> None:
        for k in ("kx_per_kg", "kv_per_kg", "kR", "kOmega"):
            if not getattr(self, k) > 0:
                raise ValueError(f"gain {k} must be > 0 (got {getattr(self, k)})")


def load_gains(section: str = "se3") -> dict:
    """A table of ``controllers/data/gains.toml``."""
    with (resources.files("controllers") / "data" / "gains.toml").open("rb") as fh:
        data = tomllib.load(fh)
    if section not in data:
        raise ValueError(f"no [{section}] in gains.toml; have {sorted(data)}")
    return dict(data[section])


@dataclass(frozen=True, eq=False)
class Reference:
    """Reference at the control instants, leading shape ``B``.

    Attributes:
        pos, vel, acc: ``B + (3,)`` desired position (m), velocity, acceleration.
        yaw: ``B`` heading (rad).
        omega: ``B + (3,)`` feed-forward body rates (rad/s).
        omega_dot: ``B + (3,)`` feed-forward body angular acceleration (rad/s^2).
    """

    pos: np.ndarray
    vel: np.ndarray
    acc: np.ndarray
    yaw: np.ndarray
    omega: np.ndarray
    omega_dot: np.ndarray


def reference_feedforward(point, *, vehicle: Vehicle) -> Reference:
    """:class:`Reference` from a trajectory point (pos ... snap, yaw, yaw rate, yaw acc)."""
    flat = inverse_dynamics(point.acc, point.jerk, point.snap, point.yaw, point.yaw_rate,
                            point.yaw_acc, vehicle=vehicle, on_singular="nan")
    omega = np.nan_to_num(flat.omega)
    omega_dot = np.nan_to_num(flat.omega_dot)
    return Reference(np.asarray(point.pos), np.asarray(point.vel), np.asarray(point.acc),
                     np.asarray(point.yaw), omega, omega_dot)


class AttitudeCommand(NamedTuple):
    """The force and attitude part of Lee's law (:func:`attitude_command`), leading shape ``B``.

    Attributes:
        collective: ``B`` thrust ``f = -A . R e3`` (N).
        rc: ``B + (3, 3)`` commanded attitude ``R_c`` (columns ``b1c, b2c, b3c``).
        e_r: ``B + (3,)`` attitude error ``vee(R_c^T R - R^T R_c) / 2``.
        rt_rc: ``B + (3, 3)`` ``R^T R_c``.
        w_d: ``B + (3,)`` feed-forward rates in the body frame, ``R^T R_c Omega_r``.
    """

    collective: np.ndarray
    rc: np.ndarray
    e_r: np.ndarray
    rt_rc: np.ndarray
    w_d: np.ndarray


def attitude_command(
    state: QuadState,
    ref: Reference,
    *,
    vehicle: Vehicle,
    gains: SE3Gains,
    disturbance: np.ndarray | None = None,
    extra_force: np.ndarray | None = None,
) -> AttitudeCommand:
    """Lee's force ``A``, the attitude ``R_c`` it asks for and the errors against it (7.1).

    The part of :func:`se3_wrench` before the moment law; a rate-command interface (collective
    thrust and body rates) closes the attitude loop on ``e_r`` and ``w_d`` instead. Arguments
    as :func:`se3_wrench` (``gains.kR``, ``gains.kOmega`` unused).
    """
    m = vehicle.mass
    ex = state.pos - ref.pos
    ev = state.vel - ref.vel
    a = -gains.kx_per_kg * m * ex - gains.kv_per_kg * m * ev + m * ref.acc
    a = a.copy()
    a[..., 2] -= m * vehicle.gravity
    if disturbance is not None:
        a = a - disturbance
    if extra_force is not None:
        a = a + extra_force
    b3c = -a / np.maximum(norm(a)[..., None], 1e-9)
    b1d = np.stack([np.cos(ref.yaw), np.sin(ref.yaw), np.zeros_like(ref.yaw)], axis=-1)
    c = cross(b3c, b1d)
    b2c = c / np.maximum(norm(c)[..., None], 1e-9)
    b1c = cross(b2c, b3c)
    rc = np.stack([b1c, b2c, b3c], axis=-1)
    rot = state.rot
    f = -dot(a, rot[..., :, 2])
    rt_rc = np.swapaxes(rot, -1, -2) @ rc
    e_r = 0.5 * vee(np.swapaxes(rt_rc, -1, -2) - rt_rc)  # R_c^T R = (R^T R_c)^T
    w_d = (rt_rc @ ref.omega[..., None])[..., 0]
    return AttitudeCommand(f, rc, e_r, rt_rc, w_d)


def se3_wrench(
    state: QuadState,
    ref: Reference,
    *,
    vehicle: Vehicle,
    gains: SE3Gains,
    disturbance: np.ndarray | None = None,
    extra_force: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """``[f, M]`` (``B + (4,)``) and the commanded attitude ``R_c`` (``B + (3, 3)``).

    Args:
        state: vehicle state (``B``).
        ref: reference with feed-forward rates.
        vehicle: vehicle parameters.
        gains: controller gains.
        disturbance: estimated force ``D_hat`` (N, inertial) subtracted in ``A`` (eq. 7.24).
        extra_force: additional feedback force added to ``A`` (e.g. integral action), N.
    """
    f, rc, e_r, rt_rc, w_d = attitude_command(state, ref, vehicle=vehicle, gains=gains,
                                              disturbance=disturbance, extra_force=extra_force)
    wdot_d = (rt_rc @ ref.omega_dot[..., None])[..., 0]
    e_w = state.omega - w_d
    jw = state.omega @ vehicle.inertia.T
    moment = (-gains.kR * e_r - gains.kOmega * e_w + cross(state.omega, jw)
              - (hat(state.omega) @ w_d[..., None])[..., 0] @ vehicle.inertia.T
              + wdot_d @ vehicle.inertia.T)
    return np.concatenate([f[..., None], moment], axis=-1), rc
