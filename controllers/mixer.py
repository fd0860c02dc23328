"""Wrench to rotor thrusts under saturation (thesis 7.1.3, eq. 7.17), batched.

The thesis vehicle hovers at 89 % of its maximum rotor thrust and its yaw authority is tiny
(``c_kf = 8e-4 m``: 1 N m of yaw moment asks +-312 N of rotor difference), so saturation is the
normal case. Two policies:

``"prioritised"`` (default)
    1. the collective thrust ``f`` is clipped to ``[4 f_min, 4 f_max]``;
    2. roll and pitch come next: if the rotors needed for ``[f, M1, M2]`` leave the limits,
       the collective thrust is shifted (down from the top, up from the bottom) just enough to
       fit them — attitude authority is what keeps the vehicle stable, and at full collective
       it would otherwise be zero; only if the roll/pitch spread alone exceeds the thrust range
       are the roll/pitch moments scaled down;
    3. the yaw moment is scaled by the largest ``beta in [0, 1]`` that fits the headroom left.
    Collective thrust is never given up for yaw.
``"clip"``
    ``L^-1 [f, M]`` clipped rotor by rotor (naive; loses collective thrust when yaw saturates).

Shapes: ``wrench`` ``(..., 4)`` = ``[f, M1, M2, M3]`` (N, N m); returns thrusts ``(..., 4)``
and a boolean ``(...,)`` "saturated" flag (the command had to be changed).
"""

from __future__ import annotations

import functools
from typing import Literal

import numpy as np

from quadrace_env.vehicle import Vehicle

__all__ = ["mix", "MixPolicy", "last_max", "last_min"]

MixPolicy = Literal["prioritised", "clip"]


def last_max(x: np.ndarray) -> np.ndarray:
    """``x.max(axis=-1)`` as elementwise maxima over the (four) rotors.

    The same numbers, without numpy's slow reduction over a short last axis.
    """
    return functools.reduce(np.maximum, [x[..., i] for i in range(x.shape[-1])])


def last_min(x: np.ndarray) -> np.ndarray:
    """``x.min(axis=-1)``, as :func:`last_max`."""
    return functools.reduce(np.minimum, [x[..., i] for i in range(x.shape[-1])])


def _scale_into(base: np.ndarray, delta: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Largest ``s in [0, 1]`` with ``lo <= base + s delta <= hi`` for every rotor (``(...,)``)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        up = np.where(delta > 0, (hi - base) / delta, np.inf)
        down = np.where(delta < 0, (lo - base) / delta, np.inf)
    s = last_min(np.minimum(up, down))
    return np.clip(s, 0.0, 1.0)


def mix(wrench: np.ndarray, *, vehicle: Vehicle, policy: MixPolicy = "prioritised"
        ) -> tuple[np.ndarray, np.ndarray]:
    """Rotor thrusts for a wrench under the vehicle's thrust limits (see module docstring)."""
    w = np.asarray(wrench, dtype=float)
    if not np.all(np.isfinite(w)):
        raise ValueError("wrench contains NaN or infinite values; check the controller inputs")
    lo, hi = vehicle.thrust_min, vehicle.thrust_max
    linv = vehicle.allocation_inv
    raw = w @ linv.T
    if policy == "clip":
        out = np.clip(raw, lo, hi)
        return out, np.any(out != raw, axis=-1)
    if policy != "prioritised":
        raise ValueError(f"policy must be 'prioritised' or 'clip' (got {policy!r})")
    f = np.clip(w[..., 0], 4.0 * lo, 4.0 * hi)
    unit = linv[:, 0]  # rotor thrust per newton of collective
    d_rp = w[..., 1:2] * linv[:, 1] + w[..., 2:3] * linv[:, 2]
    # roll/pitch spread that fits the thrust range around some collective
    span = last_max(d_rp) - last_min(d_rp)
    alpha = np.clip(np.where(span > 0, (hi - lo) / np.maximum(span, 1e-300), 1.0), 0.0, 1.0)
    d_rp = alpha[..., None] * d_rp
    mid = f[..., None] * unit + d_rp
    # shift along the collective direction into the limits (unit > 0 for every quad layout)
    over = last_max((mid - hi) / unit)
    under = last_max((lo - mid) / unit)
    shift = np.where(over > 0, -over, np.where(under > 0, under, 0.0))
    mid = mid + shift[..., None] * unit
    f_out = f + shift
    d_yaw = w[..., 3:4] * linv[:, 3]
    beta = _scale_into(mid, d_yaw, lo, hi)
    out = np.clip(mid + beta[..., None] * d_yaw, lo, hi)  # clip only removes round-off
    saturated = (f_out != w[..., 0]) | (alpha < 1.0) | (beta < 1.0)
    return out, saturated
