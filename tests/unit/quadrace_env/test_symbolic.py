"""The core's symbolic twin (CasADi) equals its numpy physics."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from quadrace_env.dynamics import QuadState, derivative
from quadrace_env.flatness import inverse_dynamics
from quadrace_env.symbolic import dynamics_function, rk4_function, thrust_function
from quadrace_env.vehicle import load_vehicle

ca = pytest.importorskip("casadi")


@pytest.mark.parametrize("layout", ["standard", "cross", "h-shape"])
def test_symbolic_dynamics_equal_the_numpy_derivative(layout):
    """p', v', Omega' agree to round-off; q' is R's rate: R(q +- h q') differences give R'."""
    vehicle = load_vehicle(layout)
    f = dynamics_function(vehicle)
    rng = np.random.default_rng(1)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        x = np.concatenate([rng.normal(0, 5, 3), rng.normal(0, 5, 3), q, rng.normal(0, 3, 3)])
        u = rng.uniform(0.0, vehicle.thrust_max, 4)
        rot = Rotation.from_quat(q, scalar_first=True).as_matrix()
        want = derivative(QuadState(x[:3], x[3:6], rot, x[10:], u), u, vehicle=vehicle)
        got = np.asarray(f(x, u)).ravel()
        np.testing.assert_allclose(got[:3], want.pos, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(got[3:6], want.vel, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(got[10:], want.omega, rtol=1e-10, atol=1e-10)
        h = 1e-6
        r = [Rotation.from_quat(q + s * h * got[6:10], scalar_first=True).as_matrix()
             for s in (1, -1)]
        np.testing.assert_allclose((r[0] - r[1]) / (2 * h), want.rot, atol=1e-6)


def test_symbolic_rk4_step_is_exact_for_free_fall():
    """Zero thrust, no rotation: one RK4 step of h is the parabola (RK4 is exact for it)."""
    vehicle = load_vehicle("standard")
    step = rk4_function(dynamics_function(vehicle))
    x = np.concatenate([[1.0, 2.0, -3.0], [4.0, 0.0, -1.0], [1.0, 0, 0, 0], np.zeros(3)])
    h = 0.3
    out = np.asarray(step(x, np.zeros(4), h)).ravel()
    g = np.array([0.0, 0.0, vehicle.gravity])
    np.testing.assert_allclose(out[:3], x[:3] + h * x[3:6] + 0.5 * h * h * g, rtol=1e-12)
    np.testing.assert_allclose(out[3:6], x[3:6] + h * g, rtol=1e-12)
    np.testing.assert_array_equal(out[6:], x[6:])


@pytest.mark.parametrize("yaw", [0.0, 0.7])
def test_symbolic_thrusts_equal_the_flatness_map(vehicle, yaw):
    """The CasADi copy of the inverse dynamics IPOPT differentiates is the numpy one."""
    f = thrust_function(ca, vehicle, yaw)
    rng = np.random.default_rng(3)
    a, j, s = rng.normal(0, 3, (50, 3)), rng.normal(0, 10, (50, 3)), rng.normal(0, 60, (50, 3))
    ours = np.asarray(f.map(50)(a.T, j.T, s.T)).T
    ref = inverse_dynamics(a, j, s, yaw, vehicle=vehicle).thrusts
    np.testing.assert_allclose(ours, ref, rtol=1e-10, atol=1e-10)


def test_symbolic_thrusts_with_a_heading_input_equal_the_flatness_map(vehicle):
    """With ``psi`` as an input (heading spline), the CasADi map still equals the numpy one."""
    f = thrust_function(ca, vehicle, None)
    rng = np.random.default_rng(4)
    a, j, s = rng.normal(0, 3, (50, 3)), rng.normal(0, 10, (50, 3)), rng.normal(0, 60, (50, 3))
    psi = np.stack([rng.uniform(-np.pi, np.pi, 50), rng.normal(0, 1, 50), rng.normal(0, 2, 50)])
    ours = np.asarray(f.map(50)(a.T, j.T, s.T, psi)).T
    ref = inverse_dynamics(a, j, s, psi[0], psi[1], psi[2], vehicle=vehicle).thrusts
    np.testing.assert_allclose(ours, ref, rtol=1e-10, atol=1e-10)


def test_symbolic_thrusts_with_the_velocity_heading_equal_the_flatness_map(vehicle):
    """With the velocity as input (``b1d`` its planar unit), the CasADi map is the numpy one at
    ``yaw = atan2(v2, v1)`` and its closed-form rates (those of ``SplineTrajectory``)."""
    f = thrust_function(ca, vehicle, "velocity")
    rng = np.random.default_rng(5)
    a, j, s = rng.normal(0, 3, (50, 3)), rng.normal(0, 10, (50, 3)), rng.normal(0, 60, (50, 3))
    v = rng.normal(0, 4, (50, 3))
    ours = np.asarray(f.map(50)(a.T, j.T, s.T, v.T)).T
    r2 = v[:, 0] ** 2 + v[:, 1] ** 2
    cross, dot = v[:, 0] * a[:, 1] - v[:, 1] * a[:, 0], v[:, 0] * a[:, 0] + v[:, 1] * a[:, 1]
    rate = cross / r2
    acc = (v[:, 0] * j[:, 1] - v[:, 1] * j[:, 0]) / r2 - 2 * cross * dot / r2**2
    ref = inverse_dynamics(a, j, s, np.arctan2(v[:, 1], v[:, 0]), rate, acc,
                           vehicle=vehicle).thrusts
    np.testing.assert_allclose(ours, ref, rtol=1e-9, atol=1e-9)
