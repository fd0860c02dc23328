"""Shared fixtures and analytic references for the test suite."""

from __future__ import annotations

import numpy as np
import pytest

from quadrace_env.vehicle import load_vehicle


@pytest.fixture(params=["standard", "cross", "h-shape"])
def vehicle(request):
    return load_vehicle(request.param)


def sin_derivs(amp: float, w: float, phase: float, t: np.ndarray, order: int) -> np.ndarray:
    """k-th derivative of amp*sin(w t + phase) for k = 0..order, stacked on axis 0."""
    return np.stack([amp * w**k * np.sin(w * t + phase + k * np.pi / 2) for k in range(order + 1)])


def figure_eight(t: np.ndarray):
    """A gentle 3-D figure-eight with a varying heading, with exact derivatives.

    Returns (p, yaw) with p of shape (5, N, 3) = position..snap and yaw of shape (3, N).
    Position: x = sin(0.6 t), y = 0.5 sin(1.2 t), z = 0.3 cos(0.6 t) - 0.3 (NED, metres).
    Heading: 0.2 sin(0.3 t) + 0.1 rad.
    """
    x = sin_derivs(1.0, 0.6, 0.0, t, 4)
    y = sin_derivs(0.5, 1.2, 0.0, t, 4)
    z = sin_derivs(0.3, 0.6, np.pi / 2, t, 4)
    z[0] -= 0.3
    p = np.stack([x, y, z], axis=-1)
    yaw = sin_derivs(0.2, 0.3, 0.0, t, 2)
    yaw[0] += 0.1
    return p, yaw


def assert_same_arithmetic(actual, expected) -> None:
    """Equal up to the order of the same floating-point operations.

    For two code paths that do the same arithmetic in another order or layout (a batch of one
    against a member of a batch: numpy's SIMD loops group a short axis by its length): float64
    to a relative 1e-12, float32 (rounded from float64) to one unit in the last place.
    """
    a, b = np.asarray(actual), np.asarray(expected)
    assert a.shape == b.shape, (a.shape, b.shape)
    if a.dtype == np.float32 or b.dtype == np.float32:
        np.testing.assert_array_max_ulp(a.astype(np.float32), b.astype(np.float32), maxulp=1)
    elif np.issubdtype(a.dtype, np.floating):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-15)
    else:
        np.testing.assert_array_equal(a, b)
