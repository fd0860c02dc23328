"""Differential-flatness inverse dynamics (thesis 7.1.2-7.1.3), batched.

Given a reference's acceleration ``a``, jerk ``j`` and snap ``s`` (``(..., 3)``, NED, SI) and its
heading angle ``psi`` with ``psi'``, ``psi''`` (``(...,)``, rad, rad/s, rad/s^2), compute the
attitude ``R_d``, body rates ``Omega_d``, body angular acceleration ``Omega_d'``, collective
thrust ``f``, moments ``M`` and the four rotor thrusts that fly it with zero tracking error.

Reading of the thesis (where text and physics disagree, physics wins):
    * ``b3 = (g e3 - a) / ||g e3 - a||``. From eq. 2.4 with zero disturbance,
      ``f R e3 = m (g e3 - a)``; eq. 7.9 as printed drops the minus sign (eq. 7.26 has it).
    * ``R_d = [b1, b2, b3]`` with the axes as **columns** (eq. 7.12's transpose is a slip), where
      ``b2 = b3 x b1d / ||b3 x b1d||``, ``b1 = b2 x b3`` (eqs. 7.10-7.11) and the heading vector
      ``b1d = [cos psi, sin psi, 0]``.
    * ``hat(Omega_d) = R_d^T R_d'`` (7.13) and ``hat(Omega_d') = R_d^T R_d'' + R_d'^T R_d'``; the
      second term equals ``-hat(Omega)^2``, which is symmetric, so
      ``Omega_d' = vee(R_d^T R_d'')`` (eq. 7.14 as printed has the product order swapped).
    * ``f = m ||g e3 - a||`` (eq. 7.16), ``M = J Omega_d' + Omega_d x J Omega_d`` (eq. 7.15; its
      ``hat(Omega) Omega`` term is zero), rotor thrusts ``L^-1 [f, M]`` (eq. 7.17).

Singularities: free fall (``||g e3 - a|| -> 0``, no thrust direction) and ``b3`` parallel to the
heading vector (``b3 x b1d -> 0``, heading undefined). With ``on_singular="raise"`` these raise
:class:`FlatnessSingularityError` naming the sample indices; with ``"nan"`` the affected samples
are NaN so a planner can treat them as infeasible.
"""

from __future__ import annotations

from typing import Literal, NamedTuple

import numpy as np

from quadrace_env.rotations import cross, vee
from quadrace_env.vehicle import Vehicle

__all__ = ["FlatOutput", "FlatnessSingularityError", "inverse_dynamics", "unit_with_derivatives"]


class FlatnessSingularityError(ValueError):
    """The reference is singular for the flatness map (free fall or heading parallel to b3)."""


class FlatOutput(NamedTuple):
    """Inverse-dynamics result; leading shape ``B`` of the inputs.

    Attributes:
        rot: ``B + (3, 3)`` desired attitude ``R_d`` (columns b1, b2, b3).
        omega: ``B + (3,)`` body rates, rad/s.
        omega_dot: ``B + (3,)`` body angular acceleration, rad/s^2.
        collective: ``B`` total thrust ``f``, N.
        moment: ``B + (3,)`` body moments ``M``, N m.
        thrusts: ``B + (4,)`` rotor thrusts, N (not saturated).
    """

    rot: np.ndarray
    omega: np.ndarray
    omega_dot: np.ndarray
    collective: np.ndarray
    moment: np.ndarray
    thrusts: np.ndarray


def unit_with_derivatives(
    u: np.ndarray, du: np.ndarray, ddu: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``e = u/|u|`` and its first two derivatives, plus ``|u|``.

    With ``n = |u|``: ``n' = e.u'``, ``e' = (u' - e n')/n``, ``n'' = e'.u' + e.u''`` and
    ``e'' = (u'' - 2 e' n' - e n'')/n``.
    """
    n = np.linalg.norm(u, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        e = u / n
        dn = np.sum(e * du, axis=-1, keepdims=True)
        de = (du - e * dn) / n
        ddn = np.sum(de * du, axis=-1, keepdims=True) + np.sum(e * ddu, axis=-1, keepdims=True)
        dde = (ddu - 2.0 * de * dn - e * ddn) / n
    return e, de, dde, n[..., 0]


def inverse_dynamics(
    acc: np.ndarray,
    jerk: np.ndarray,
    snap: np.ndarray,
    yaw: np.ndarray | float = 0.0,
    yaw_rate: np.ndarray | float = 0.0,
    yaw_acc: np.ndarray | float = 0.0,
    *,
    vehicle: Vehicle,
    on_singular: Literal["raise", "nan"] = "raise",
    eps: float = 1e-6,
) -> FlatOutput:
    """Flatness map from ``(a, j, s, psi, psi', psi'')`` to attitude, rates and rotor thrusts.

    Args:
        acc: ``B + (3,)`` acceleration, m/s^2 (NED).
        jerk: ``B + (3,)`` m/s^3.
        snap: ``B + (3,)`` m/s^4.
        yaw: heading angle(s) ``psi`` (rad) broadcastable to ``B``; ``b1d = [cos, sin, 0]``.
        yaw_rate: ``psi'`` rad/s.
        yaw_acc: ``psi''`` rad/s^2.
        vehicle: vehicle parameters (mass, inertia, allocation).
        on_singular: ``"raise"`` or ``"nan"`` (see module docstring).
        eps: singularity threshold, relative (``||g e3 - a|| < eps g`` or ``|b3 x b1d| < eps``).

    Returns:
        :class:`FlatOutput`.
    """
    if on_singular not in ("raise", "nan"):
        raise ValueError(f"on_singular must be 'raise' or 'nan' (got {on_singular!r})")
    acc = np.asarray(acc, dtype=float)
    jerk = np.asarray(jerk, dtype=float)
    snap = np.asarray(snap, dtype=float)
    batch = np.broadcast_shapes(
        acc.shape[:-1], jerk.shape[:-1], snap.shape[:-1], np.shape(yaw), np.shape(yaw_rate),
        np.shape(yaw_acc),
    )
    acc, jerk, snap = (np.broadcast_to(x, batch + (3,)) for x in (acc, jerk, snap))
    psi, dpsi, ddpsi = (np.broadcast_to(np.asarray(x, float), batch) for x in (yaw, yaw_rate, yaw_acc))

    thrust_dir = -acc.copy()
    thrust_dir[..., 2] += vehicle.gravity
    b3, db3, ddb3, norm = unit_with_derivatives(thrust_dir, -jerk, -snap)

    c, s = np.cos(psi), np.sin(psi)
    zero = np.zeros_like(psi)
    h = np.stack([c, s, zero], axis=-1)
    h_perp = np.stack([-s, c, zero], axis=-1)
    dh = dpsi[..., None] * h_perp
    ddh = ddpsi[..., None] * h_perp - (dpsi**2)[..., None] * h

    cr = cross(b3, h)
    dcr = cross(db3, h) + cross(b3, dh)
    ddcr = cross(ddb3, h) + 2.0 * cross(db3, dh) + cross(b3, ddh)
    b2, db2, ddb2, cross_norm = unit_with_derivatives(cr, dcr, ddcr)
    b1 = cross(b2, b3)
    db1 = cross(db2, b3) + cross(b2, db3)
    ddb1 = cross(ddb2, b3) + 2.0 * cross(db2, db3) + cross(b2, ddb3)

    singular = (norm < eps * vehicle.gravity) | (cross_norm < eps) | ~np.isfinite(norm)
    if np.any(singular):
        if on_singular == "raise":
            idx = np.argwhere(singular)[:5].tolist()
            raise FlatnessSingularityError(
                f"flatness is singular at sample(s) {idx}: the reference is in free fall "
                "(||g e3 - a|| ~ 0, no thrust direction) or b3 is parallel to the heading "
                "vector; reduce the downward acceleration there or change the heading"
            )

    rot = np.stack([b1, b2, b3], axis=-1)
    drot = np.stack([db1, db2, db3], axis=-1)
    ddrot = np.stack([ddb1, ddb2, ddb3], axis=-1)
    rot_t = np.swapaxes(rot, -1, -2)
    omega = vee(rot_t @ drot)
    omega_dot = vee(rot_t @ ddrot)
    collective = vehicle.mass * norm
    jw = omega @ vehicle.inertia.T
    moment = omega_dot @ vehicle.inertia.T + cross(omega, jw)
    wrench = np.concatenate([collective[..., None], moment], axis=-1)
    thrusts = wrench @ vehicle.allocation_inv.T
    if np.any(singular):
        for arr in (rot, omega, omega_dot, moment, thrusts):
            arr[singular] = np.nan
        collective = np.where(singular, np.nan, collective)
    return FlatOutput(rot, omega, omega_dot, collective, moment, thrusts)
