"""SO(3) helpers shared by the whole toolkit, batched over leading dimensions.

Conventions:
    * Rotation matrices ``R`` map body-frame vectors to the inertial NED frame; their columns
      are the body axes ``b1, b2, b3`` expressed in the inertial frame. Shape ``(..., 3, 3)``.
    * Euler angles follow the thesis (2.2.2): ``[phi1, phi2, phi3]`` = roll about ``b1``, pitch
      about ``b2``, yaw about ``b3``, composed ``R = Rz(phi3) @ Ry(phi2) @ Rx(phi1)`` (intrinsic
      Z-Y-X). Shape ``(..., 3)``, radians unless a name ends in ``_deg``.
    * ``hat`` maps ``w`` to the skew matrix with ``hat(w) @ v == cross(w, v)`` (thesis eq. 7.7);
      ``vee`` is its inverse.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = [
    "cross",
    "dot",
    "norm",
    "hat",
    "vee",
    "euler_to_matrix",
    "matrix_to_euler",
    "orthonormalize",
    "so3_error",
    "is_rotation",
]


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a x b`` over the last axis (``(..., 3)``).

    Several times faster than ``np.cross`` on small batches (the simulator's hot path).
    """
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a . b`` over the last axis (``(..., 3)`` -> ``(...)``), as ``np.sum(a * b, axis=-1)``.

    Summed in the same order, elementwise: numpy reduces a short last axis slowly.
    """
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def norm(a: np.ndarray) -> np.ndarray:
    """``||a||`` over the last axis (``(..., 3)`` -> ``(...)``), as ``np.linalg.norm(a, axis=-1)``."""
    return np.sqrt(dot(a, a))


def hat(w: np.ndarray) -> np.ndarray:
    """Skew-symmetric matrix of ``w`` (``(..., 3)`` -> ``(..., 3, 3)``), eq. 7.7."""
    w = np.asarray(w, dtype=float)
    out = np.zeros(w.shape[:-1] + (3, 3))
    out[..., 0, 1] = -w[..., 2]
    out[..., 0, 2] = w[..., 1]
    out[..., 1, 0] = w[..., 2]
    out[..., 1, 2] = -w[..., 0]
    out[..., 2, 0] = -w[..., 1]
    out[..., 2, 1] = w[..., 0]
    return out


def vee(m: np.ndarray) -> np.ndarray:
    """Inverse of :func:`hat` on the skew part of ``m`` (``(..., 3, 3)`` -> ``(..., 3)``)."""
    m = np.asarray(m, dtype=float)
    return 0.5 * np.stack(
        [m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]],
        axis=-1,
    )


def euler_to_matrix(euler: np.ndarray) -> np.ndarray:
    """Rotation ``Rz(phi3) Ry(phi2) Rx(phi1)`` from ``[phi1, phi2, phi3]`` in radians."""
    euler = np.asarray(euler, dtype=float)
    flat = euler.reshape(-1, 3)
    # scipy's intrinsic "ZYX" with angles [yaw, pitch, roll] is exactly Rz @ Ry @ Rx.
    mats = Rotation.from_euler("ZYX", flat[:, ::-1]).as_matrix()
    return mats.reshape(euler.shape[:-1] + (3, 3))


def matrix_to_euler(rot: np.ndarray) -> np.ndarray:
    """Inverse of :func:`euler_to_matrix`; pitch in ``[-pi/2, pi/2]``."""
    rot = np.asarray(rot, dtype=float)
    flat = rot.reshape(-1, 3, 3)
    ang = Rotation.from_matrix(flat).as_euler("ZYX")[:, ::-1]
    return ang.reshape(rot.shape[:-2] + (3,))


def orthonormalize(rot: np.ndarray) -> np.ndarray:
    """Project nearly-orthonormal matrices back onto SO(3).

    Uses two Newton steps of the polar decomposition, ``R <- R (3 I - R^T R) / 2``, which converge
    quadratically from the ``O(dt^5)`` drift of one integrator step to machine precision and are
    cheap and batched (no SVD).
    """
    eye = np.eye(3)
    for _ in range(2):
        rtr = np.matmul(np.swapaxes(rot, -1, -2), rot)
        rot = 0.5 * np.matmul(rot, 3.0 * eye - rtr)
    return rot


def so3_error(rot: np.ndarray) -> np.ndarray:
    """Frobenius norm of ``R^T R - I`` plus ``|det R - 1|``, per matrix (``(...,)``)."""
    rot = np.asarray(rot, dtype=float)
    rtr = np.matmul(np.swapaxes(rot, -1, -2), rot)
    return np.linalg.norm(rtr - np.eye(3), axis=(-2, -1)) + np.abs(np.linalg.det(rot) - 1.0)


def is_rotation(rot: np.ndarray, *, tol: float = 1e-9) -> np.ndarray:
    """``True`` where ``rot`` is in SO(3) to within ``tol`` (eq. 2.7)."""
    return so3_error(rot) <= tol
