import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from quadrace_env.dynamics import (
    DivergenceError,
    QuadState,
    derivative,
    divergence_mask,
    hover_state,
    reference_step,
    rollout,
    step,
)
from quadrace_env.rotations import is_rotation, so3_error
from quadrace_env.vehicle import load_vehicle


def random_state(rng, batch, vehicle):
    return QuadState(
        pos=rng.normal(size=batch + (3,)),
        vel=rng.normal(size=batch + (3,)),
        rot=Rotation.random(int(np.prod(batch)), random_state=rng).as_matrix().reshape(batch + (3, 3)),
        omega=rng.normal(size=batch + (3,)),
        rotor=np.full(batch + (4,), vehicle.hover_thrust),
    )


def test_hover_is_an_equilibrium(vehicle):
    s = hover_state(vehicle=vehicle, batch_shape=(2,))
    for _ in range(2000):
        s = step(s, np.full(4, vehicle.hover_thrust), 1e-3, vehicle=vehicle)
    assert np.abs(s.pos).max() < 1e-12
    assert np.abs(s.omega).max() < 1e-12


def test_vertical_acceleration_closed_form(vehicle):
    f = 11.5
    s = hover_state(vehicle=vehicle)
    n, dt = 1000, 1e-3
    for _ in range(n):
        s = step(s, np.full(4, f), dt, vehicle=vehicle)
    t = n * dt
    az = vehicle.gravity - 4 * f / vehicle.mass
    assert s.pos[2] == pytest.approx(0.5 * az * t**2, rel=1e-10)
    assert s.vel[2] == pytest.approx(az * t, rel=1e-10)
    np.testing.assert_allclose(s.pos[:2], 0.0, atol=1e-14)


def test_roll_moment_closed_form():
    # A pure roll moment M1 on a free body (external force cancelling gravity's effect is not
    # needed: attitude dynamics are independent of translation). Omega1 = M1/J11 t.
    v = load_vehicle("standard")
    s = hover_state(vehicle=v)
    cmd = v.rotor_thrusts([4 * v.hover_thrust, 0.05, 0.0, 0.0])
    n, dt = 500, 1e-3
    for _ in range(n):
        s = step(s, cmd, dt, vehicle=v)
    t = n * dt
    alpha = 0.05 / v.inertia[0, 0]
    np.testing.assert_allclose(s.omega, [alpha * t, 0, 0], atol=1e-12)
    angle = 0.5 * alpha * t**2
    expected = Rotation.from_euler("x", angle).as_matrix()
    np.testing.assert_allclose(s.rot, expected, atol=1e-12)


def test_torque_free_invariants_and_so3():
    # Saturated rotors can't give zero moment with arbitrary spin, so use an external moment to
    # cancel the rotor moments exactly: thrusts at hover give zero moment already.
    v = load_vehicle("h-shape")
    s = hover_state(vehicle=v)._replace(omega=np.array([3.0, -2.0, 5.0]))
    j = v.inertia

    def invariants(st):
        h_inertial = st.rot @ (j @ st.omega)
        energy = 0.5 * st.omega @ j @ st.omega
        return h_inertial, energy

    h0, e0 = invariants(s)
    for _ in range(10_000):
        s = step(s, np.full(4, v.hover_thrust), 1e-3, vehicle=v)
    h1, e1 = invariants(s)
    assert so3_error(s.rot) < 1e-13
    assert is_rotation(s.rot)
    np.testing.assert_allclose(h1, h0, rtol=1e-7)  # RK4 at dt=1 ms over 10 s of tumbling
    assert e1 == pytest.approx(e0, rel=1e-7)


def test_rk4_is_fourth_order():
    v = load_vehicle("cross")
    rng = np.random.default_rng(0)
    s0 = random_state(rng, (), v)
    cmd = np.array([11.0, 9.0, 10.5, 10.0])

    def run(dt):
        s = s0
        for _ in range(int(round(0.4 / dt))):
            s = step(s, cmd, dt, vehicle=v)
        return s

    ref = run(1e-4)
    e1 = np.abs(run(0.02).pos - ref.pos).max()
    e2 = np.abs(run(0.01).pos - ref.pos).max()
    assert 12 < e1 / e2 < 20  # 2^4 = 16 for a 4th-order method


def test_batched_equals_single():
    v = load_vehicle("standard")
    rng = np.random.default_rng(1)
    s = random_state(rng, (6,), v)
    cmd = rng.uniform(0, 12, size=(6, 4))
    force = rng.normal(size=(6, 3))
    moment = rng.normal(size=(6, 3)) * 0.1
    batched = step(s, cmd, 2e-3, vehicle=v, force=force, moment=moment)
    for i in range(6):
        single = step(s.index(i), cmd[i], 2e-3, vehicle=v, force=force[i], moment=moment[i])
        for a, b in zip(batched.index(i), single, strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-14, atol=1e-14)


def test_multi_dimensional_batch():
    v = load_vehicle("standard")
    rng = np.random.default_rng(2)
    s = random_state(rng, (2, 3), v)
    out = step(s, np.full((2, 3, 4), 10.0), 1e-3, vehicle=v)
    assert out.rot.shape == (2, 3, 3, 3)
    flat = step(s.index((1, 2)), np.full(4, 10.0), 1e-3, vehicle=v)
    np.testing.assert_allclose(out.index((1, 2)).pos, flat.pos, atol=1e-15)


def test_saturation_and_nan_command():
    v = load_vehicle("standard")
    s = hover_state(vehicle=v)
    out = step(s, np.array([20.0, -3.0, 5.0, 12.0]), 1e-3, vehicle=v)
    np.testing.assert_array_equal(out.rotor, [12.0, 0.0, 5.0, 12.0])
    with pytest.raises(ValueError, match="NaN or infinite"):
        step(s, np.array([np.nan, 1, 1, 1]), 1e-3, vehicle=v)
    with pytest.raises(ValueError, match="dt"):
        step(s, np.ones(4), 0.0, vehicle=v)


def test_motor_lag_first_order_response():
    tau = 0.05
    v = load_vehicle("standard", motor_time_constant=tau)
    s = hover_state(vehicle=v)
    cmd = np.full(4, 12.0)
    dt = 1e-3
    for _ in range(100):
        s = step(s, cmd, dt, vehicle=v)
    expected = 12.0 + (v.hover_thrust - 12.0) * np.exp(-0.1 / tau)
    np.testing.assert_allclose(s.rotor, expected, rtol=1e-9)
    with pytest.raises(ValueError, match="motor time constant"):
        step(s, cmd, 0.2, vehicle=v)


def test_zero_lag_thrust_is_instant():
    v = load_vehicle("standard")
    out = step(hover_state(vehicle=v), np.full(4, 11.0), 1e-3, vehicle=v)
    np.testing.assert_array_equal(out.rotor, 11.0)


def test_external_force_acts_as_acceleration():
    v = load_vehicle("standard")
    d = derivative(hover_state(vehicle=v), np.full(4, v.hover_thrust), vehicle=v,
                   force=np.array([4.34, 0, 0]))
    np.testing.assert_allclose(d.vel, [1.0, 0, 0], atol=1e-12)


def test_divergence_detected_not_propagated():
    v = load_vehicle("standard")
    s = hover_state(vehicle=v, batch_shape=(3,))

    def force(t, st):
        f = np.zeros((3, 3))
        if t > 0.0095:
            f[1, 0] = np.nan
        return f

    with pytest.raises(DivergenceError) as info:
        rollout(s, lambda t, st: np.full((3, 4), v.hover_thrust), vehicle=v, dt=1e-3, steps=50,
                force=force)
    assert info.value.step == 11
    assert info.value.indices == [(1,)]
    bad = s._replace(omega=np.array([[0, 0, 0], [0, 0, 1e6], [0, 0, np.inf]]))
    np.testing.assert_array_equal(divergence_mask(bad), [False, True, True])


def test_rollout_logs():
    v = load_vehicle("standard")
    out = rollout(hover_state(vehicle=v), lambda t, s: np.full(4, v.hover_thrust), vehicle=v,
                  dt=0.01, steps=20)
    assert out.t.shape == (21,) and out.states.pos.shape == (21, 3)
    assert out.commands.shape == (20, 4)


@pytest.mark.parametrize("tau", [0.0, 0.02])
def test_compiled_kernel_equals_numpy_reference_step(vehicle, tau):
    """The compiled RK4 (quadrace_env.integrator) against the broadcast numpy derivative."""
    v = vehicle.replace(motor_time_constant=tau)
    rng = np.random.default_rng(7)
    for batch in [(), (5,), (2, 3), (700,)]:  # 700 uses the multi-threaded kernel
        s = random_state(rng, batch, v)
        s = s._replace(rotor=rng.uniform(2.0, 11.0, batch + (4,)))
        cmd = rng.uniform(-1.0, 13.0, batch + (4,))  # includes saturated commands
        force = rng.normal(size=batch + (3,))
        moment = 0.1 * rng.normal(size=batch + (3,))
        a = step(s, cmd, 0.004, vehicle=v, force=force, moment=moment)
        b = reference_step(s, cmd, 0.004, vehicle=v, force=force, moment=moment)
        for x, y in zip(a, b, strict=True):
            assert x.shape == y.shape
            np.testing.assert_allclose(x, y, rtol=0, atol=1e-12)


def test_per_member_mass_and_thrust_limit():
    v = load_vehicle("standard")
    s = hover_state(vehicle=v, batch_shape=(3,))
    masses = np.array([4.0, 4.34, 5.0])
    limits = np.array([12.0, 11.0, 9.0])
    cmd = np.full((3, 4), 11.5)
    out = step(s, cmd, 0.01, vehicle=v, mass=masses, thrust_max=limits)
    for i in range(3):
        vi = v.replace(mass=masses[i], thrust_max=limits[i])
        ref = step(s.index(i), cmd[i], 0.01, vehicle=vi)
        for x, y in zip(out.index(i), ref, strict=True):
            np.testing.assert_array_equal(x, y)
    with pytest.raises(ValueError, match="mass of shape"):
        step(s, cmd, 0.01, vehicle=v, mass=np.ones(2))


@pytest.mark.parametrize("n", [5, 700])  # 700: the threaded kernel
def test_fused_steps_equal_repeated_single_steps(vehicle, n):
    """``rk4_step(steps=k)`` is ``k`` calls of one step, to the bit, freezing included."""
    from quadrace_env.dynamics import pack_state
    from quadrace_env.integrator import rk4_step

    rng = np.random.default_rng(3)
    s = random_state(rng, (n,), vehicle)
    y = np.ascontiguousarray(pack_state(s._replace(rotor=rng.uniform(2.0, 11.0, (n, 4)))))
    y[0, 0], y[0, 3] = 1e4 - 0.5, 100.0  # past the position bound at the third step: frozen
    cmd = rng.uniform(0.0, 12.0, (n, 4))
    force, moment = rng.normal(size=(n, 3)), 0.1 * rng.normal(size=(n, 3))
    kw = dict(inertia=vehicle.inertia, inertia_inv=vehicle.inertia_inv,
              allocation=vehicle.allocation, motor_time_constant=0.02,
              gravity=vehicle.gravity, freeze=True)
    inv_m = np.full(n, 1.0 / vehicle.mass)
    fused, bad = rk4_step(y, cmd, force, moment, inv_m, 0.002, steps=5, **kw)
    ref, ref_bad = y, np.zeros(n, dtype=bool)
    for _ in range(5):
        ref, b = rk4_step(ref, cmd, force, moment, inv_m, 0.002, **kw)
        ref_bad |= b
    assert ref_bad[0] and not ref_bad[1:].any()
    np.testing.assert_array_equal(bad, ref_bad)
    np.testing.assert_array_equal(fused, ref)
    for bad in (0, -1, 2.5, True, None, "2", 10**9):
        with pytest.raises(ValueError, match="steps=.*must be an integer in"):
            rk4_step(y, cmd, force, moment, inv_m, 0.002, steps=bad, **kw)
    with pytest.raises(ValueError, match="force has shape"):
        rk4_step(y, cmd, force[:2], moment, inv_m, 0.002, **kw)


@pytest.mark.parametrize("n", [5, 700])  # 700: the threaded kernel
def test_fused_drag_steps_equal_the_disturbance_loop(vehicle, n):
    """``rk4_drag_steps`` is the loop of ``BankedWind.force`` then one ``rk4_step``, to the
    bit, a member frozen part-way included."""
    from quadrace_env.disturbances import BankedWind
    from quadrace_env.dynamics import pack_state, unpack_state
    from quadrace_env.integrator import rk4_drag_steps, rk4_step

    rng = np.random.default_rng(5)
    wind = BankedWind(6.0, speed_range=(3.0, 9.0), bank_size=2)
    wind.reset(np.random.default_rng(1), (n,))
    s = random_state(rng, (n,), vehicle)
    y = np.ascontiguousarray(pack_state(s._replace(rotor=rng.uniform(2.0, 11.0, (n, 4)))))
    y[:, 3:6] *= 5.0
    y[0, 0], y[0, 3] = 1e4 - 0.5, 100.0  # past the position bound at the third step
    cmd = rng.uniform(0.0, 12.0, (n, 4))
    t0 = rng.uniform(0.0, 30.0, n)
    kw = dict(inertia=vehicle.inertia, inertia_inv=vehicle.inertia_inv,
              allocation=vehicle.allocation, motor_time_constant=0.02,
              gravity=vehicle.gravity, freeze=True)
    inv_m = 1.0 / rng.uniform(4.0, 5.0, n)
    fused, bad = rk4_drag_steps(y, cmd, inv_m, 0.002, t0, wind.integrator_drag(), steps=5, **kw)
    ref, ref_bad = y, np.zeros(n, dtype=bool)
    for j in range(5):
        force = wind.force(t0 + j * 0.002, unpack_state(ref))
        ref, b = rk4_step(ref, cmd, np.ascontiguousarray(force), np.zeros((n, 3)), inv_m, 0.002,
                          **kw)
        ref_bad |= b
    assert ref_bad[0] and not ref_bad[1:].any()
    np.testing.assert_array_equal(bad, ref_bad)
    np.testing.assert_array_equal(fused, ref)
