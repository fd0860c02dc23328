import numpy as np
import pytest

from quadrace_env.dynamics import QuadState, step
from quadrace_env.flatness import FlatnessSingularityError, inverse_dynamics
from quadrace_env.rotations import is_rotation
from quadrace_env.vehicle import load_vehicle
from tests.conftest import figure_eight


def test_hover(vehicle):
    out = inverse_dynamics(np.zeros(3), np.zeros(3), np.zeros(3), vehicle=vehicle)
    np.testing.assert_allclose(out.rot, np.eye(3), atol=1e-15)
    np.testing.assert_allclose(out.thrusts, vehicle.hover_thrust, rtol=1e-12)
    np.testing.assert_allclose(out.omega, 0, atol=1e-15)


def test_thrust_direction_and_magnitude(vehicle):
    a = np.array([1.5, -0.5, -1.0])
    out = inverse_dynamics(a, np.zeros(3), np.zeros(3), 0.3, vehicle=vehicle)
    t = np.array([0, 0, vehicle.gravity]) - a
    np.testing.assert_allclose(out.rot[:, 2], t / np.linalg.norm(t), atol=1e-14)
    assert out.collective == pytest.approx(vehicle.mass * np.linalg.norm(t))
    # thrust -f b3 / m plus gravity gives back the acceleration (eq. 2.4)
    acc = -out.collective * out.rot[:, 2] / vehicle.mass + np.array([0, 0, vehicle.gravity])
    np.testing.assert_allclose(acc, a, atol=1e-13)
    # forward acceleration tilts the nose down: -b3 leans forward
    assert out.rot[0, 2] < 0
    # heading (Lee): b2 is normal to the heading vector b1d, b1 leans towards it (eqs. 7.10-7.11)
    b1d = np.array([np.cos(0.3), np.sin(0.3), 0.0])
    assert abs(out.rot[:, 1] @ b1d) < 1e-14
    assert out.rot[:, 0] @ b1d > 0.9
    assert is_rotation(out.rot, tol=1e-12)


def test_rates_match_finite_differences():
    v = load_vehicle("standard")
    t = np.linspace(0.0, 5.0, 2001)
    p, yaw = figure_eight(t)
    out = inverse_dynamics(p[2], p[3], p[4], yaw[0], yaw[1], yaw[2], vehicle=v)
    dt = t[1] - t[0]
    rdot = np.gradient(out.rot, dt, axis=0)
    omega_fd = np.einsum("nji,njk->nik", out.rot, rdot)
    omega_fd = np.stack([omega_fd[:, 2, 1], omega_fd[:, 0, 2], omega_fd[:, 1, 0]], axis=-1)
    np.testing.assert_allclose(out.omega[5:-5], omega_fd[5:-5], atol=1e-5)
    omega_dot_fd = np.gradient(out.omega, dt, axis=0)
    np.testing.assert_allclose(out.omega_dot[5:-5], omega_dot_fd[5:-5], atol=1e-5)


@pytest.mark.parametrize("layout", ["standard", "cross", "h-shape"])
def test_round_trip_open_loop(layout):
    """Flatness -> rotor thrusts -> dynamics for 3 s stays on the reference to 1e-4 m."""
    # The thesis vehicle has 1.4 N of headroom above hover; lift the limit so saturation can't
    # mask a flatness error (feasibility is tested elsewhere).
    v = load_vehicle(layout, thrust_max=30.0)
    dt, n = 1e-3, 3000
    t_mid = (np.arange(n) + 0.5) * dt
    p, yaw = figure_eight(t_mid)
    thrusts = inverse_dynamics(p[2], p[3], p[4], yaw[0], yaw[1], yaw[2], vehicle=v).thrusts
    p0, yaw0 = figure_eight(np.zeros(1))
    init = inverse_dynamics(p0[2], p0[3], p0[4], yaw0[0], yaw0[1], yaw0[2], vehicle=v)
    s = QuadState(p0[0], p0[1], init.rot, init.omega, thrusts[:1])
    for k in range(n):
        s = step(s, thrusts[k : k + 1], dt, vehicle=v)
    p_end, yaw_end = figure_eight(np.array([n * dt]))
    end = inverse_dynamics(p_end[2], p_end[3], p_end[4], yaw_end[0], yaw_end[1], yaw_end[2],
                           vehicle=v)
    assert np.abs(s.pos - p_end[0]).max() < 1e-4
    assert np.abs(s.rot - end.rot).max() < 1e-4


def test_batched_equals_single():
    v = load_vehicle("cross")
    t = np.linspace(0, 4, 9)
    p, yaw = figure_eight(t)
    out = inverse_dynamics(p[2], p[3], p[4], yaw[0], yaw[1], yaw[2], vehicle=v)
    for i in range(len(t)):
        one = inverse_dynamics(p[2][i], p[3][i], p[4][i], yaw[0][i], yaw[1][i], yaw[2][i],
                               vehicle=v)
        for a, b in zip(out, one, strict=True):
            np.testing.assert_allclose(a[i], b, rtol=1e-13, atol=1e-13)


def test_yaw_acceleration_needs_yaw_moment():
    v = load_vehicle("standard")
    out = inverse_dynamics(np.zeros(3), np.zeros(3), np.zeros(3), 0.0, 0.0, 0.01, vehicle=v)
    assert out.moment[2] == pytest.approx(v.inertia[2, 2] * 0.01)
    # 1.377e-3 N m of yaw moment costs +-0.43 N per rotor on this vehicle (c_kf = 8e-4 m)
    np.testing.assert_allclose(np.abs(out.thrusts - v.hover_thrust), 0.1377 * 0.01 / (4 * 8.004e-4))


def test_free_fall_is_singular():
    v = load_vehicle("standard")
    a = np.array([[0, 0, 0.0], [0, 0, 9.81]])
    with pytest.raises(FlatnessSingularityError, match=r"\[\[1\]\].*free fall"):
        inverse_dynamics(a, np.zeros(3), np.zeros(3), vehicle=v)
    out = inverse_dynamics(a, np.zeros(3), np.zeros(3), vehicle=v, on_singular="nan")
    assert np.all(np.isnan(out.thrusts[1])) and np.all(np.isfinite(out.thrusts[0]))


def test_heading_parallel_to_b3_is_singular():
    v = load_vehicle("standard")
    # b3 along +x (thrust pointing backwards, a = g e3 + g e1 ... tilted 90 deg) with heading +x
    a = np.array([-9.81, 0.0, 9.81])
    with pytest.raises(FlatnessSingularityError):
        inverse_dynamics(a, np.zeros(3), np.zeros(3), 0.0, vehicle=v)
    with pytest.raises(ValueError, match="on_singular"):
        inverse_dynamics(a, np.zeros(3), np.zeros(3), vehicle=v, on_singular="clip")
