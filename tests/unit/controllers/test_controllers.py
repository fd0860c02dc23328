import numpy as np
import pytest
from scipy.linalg import expm
from scipy.signal import welch

from controllers.leso import ESOState, eso_gains, leso_step, zoh_matrices
from controllers.mixer import mix
from controllers.se3 import SE3Gains, reference_feedforward, se3_wrench
from controllers.tracking import (
    IntegralSE3Controller,
    LESOController,
    SE3Controller,
    TrackingController,
    make_controller,
)
from quadrace_env.disturbances import (
    Disturbance,
    NoDisturbance,
    Sinusoid,
    SquareWave,
    StepGust,
    Wind,
    make_disturbance,
)
from quadrace_env.dynamics import hover_state
from quadrace_env.simulate import simulate, tracking_metrics
from quadrace_env.trajectory import TrajectoryPoint
from quadrace_env.vehicle import load_vehicle
from quadrace_env.wind import TurbulentWindField, drag_force, kaimal_spectrum

V = load_vehicle("standard")


class Hover:
    """A hover reference at the origin (known answer)."""

    duration = 6.0

    def evaluate(self, t):
        t = np.atleast_1d(t)
        z = np.zeros((len(t), 3))
        zz = np.zeros(len(t))
        return TrajectoryPoint(z, z, z, z, z, zz, zz, zz)


class Circle:
    """A slow horizontal circle with exact derivatives."""

    duration = 8.0
    r, w = 1.0, 0.5

    def evaluate(self, t):
        t = np.atleast_1d(np.asarray(t, float))
        p = []
        for k in range(5):
            c = self.r * self.w**k
            x = c * np.cos(self.w * t + k * np.pi / 2)
            y = c * np.sin(self.w * t + k * np.pi / 2)
            p.append(np.stack([x, y, np.zeros_like(t)], axis=-1))
        p[0] = p[0] - np.array([self.r, 0, 0])
        zz = np.zeros(len(t))
        return TrajectoryPoint(*p, zz, zz, zz)


def test_controllers_conform_to_protocol():
    for name in ("se3", "leso", "se3i"):
        assert isinstance(make_controller(name, V), TrackingController)
    for d in (NoDisturbance(), SquareWave(), Sinusoid(), StepGust(), Wind(3.0)):
        assert isinstance(d, Disturbance)
    with pytest.raises(ValueError, match="unknown controller"):
        make_controller("pid", V)
    with pytest.raises(ValueError, match="unknown disturbance"):
        make_disturbance("storm")


def test_se3_at_reference_gives_hover_wrench():
    s = hover_state(vehicle=V)
    ref = reference_feedforward(Hover().evaluate(0.0), vehicle=V)
    ref = type(ref)(*(a[0] for a in (ref.pos, ref.vel, ref.acc, ref.yaw, ref.omega,
                                      ref.omega_dot)))
    w, rc = se3_wrench(s, ref, vehicle=V, gains=SE3Gains())
    np.testing.assert_allclose(w, [V.mass * V.gravity, 0, 0, 0], atol=1e-9)
    np.testing.assert_allclose(rc, np.eye(3), atol=1e-12)


def test_prioritised_mixer_keeps_collective_against_yaw():
    rng = np.random.default_rng(0)
    f = rng.uniform(30, 46, 200)
    m_rp = rng.normal(0, 0.05, (200, 2))
    m_yaw = rng.normal(0, 0.5, 200)  # far beyond the yaw authority
    w = np.column_stack([f, m_rp, m_yaw])
    thr, sat = mix(w, vehicle=V)
    assert np.all(thr >= 0) and np.all(thr <= 12)
    no_yaw, _ = mix(np.column_stack([f, m_rp, np.zeros(200)]), vehicle=V)
    # yaw never costs collective thrust: the same collective as without any yaw request
    np.testing.assert_allclose(thr.sum(axis=1), no_yaw.sum(axis=1), atol=1e-9)
    assert sat.mean() > 0.9
    naive, _ = mix(w, vehicle=V, policy="clip")
    assert np.mean(np.abs(naive.sum(axis=1) - f) > 0.5) > 0.3  # the naive mixer loses it


def test_mixer_unsaturated_is_exact():
    w = np.array([V.mass * V.gravity, 0.01, -0.02, 0.001])
    thr, sat = mix(w, vehicle=V)
    np.testing.assert_allclose(V.wrench(thr), w, atol=1e-12)
    assert not sat
    with pytest.raises(ValueError, match="NaN"):
        mix(np.array([np.nan, 0, 0, 0]), vehicle=V)


def test_leso_gains():
    assert eso_gains(bandwidth=5.0) == (20.0, 75.0)
    with pytest.raises(ValueError, match="beta1"):
        eso_gains(beta1=10.0, beta2=30.0)


def test_leso_error_dynamics_closed_form_7_36():
    """Constant disturbance: the estimation error follows e^{A~ t} of eq. 7.36."""
    wc = 5.0
    b1, b2 = eso_gains(bandwidth=wc)
    gamma = np.array([0.3, -0.2, 0.1])  # constant disturbance acceleration (gamma' = 0)
    dt, n = 1e-3, 600
    # the true system: v' = gamma + known with known = 0 (thrust cancels gravity)
    vel0 = np.zeros(3)
    obs = ESOState(np.array([0.05, 0.0, -0.02]), np.zeros(3))
    eps0 = np.stack([vel0 - obs.x_hat, (gamma - obs.d_hat) / wc])
    collective = np.full((), V.mass * V.gravity)
    rot = np.eye(3)
    for k in range(n):
        t = k * dt
        v = vel0 + gamma * t
        obs = leso_step(obs, v, collective, rot, dt, vehicle=V, beta1=b1, beta2=b2)
    t_end = n * dt
    v_end = vel0 + gamma * t_end
    eps = np.stack([v_end - obs.x_hat, (gamma - obs.d_hat) / wc])
    a_t = np.array([[-4 * wc, wc], [-3 * wc, 0.0]])
    closed = 0.5 * np.exp(-3 * wc * t_end) * np.array(
        [[3 - np.exp(2 * wc * t_end), -1 + np.exp(2 * wc * t_end)],
         [3 * (1 - np.exp(2 * wc * t_end)), -1 + 3 * np.exp(2 * wc * t_end)]])
    np.testing.assert_allclose(closed, expm(a_t * t_end), atol=1e-12)  # eq. 7.36 itself
    # the ZOH observer sees v as piecewise constant: error O(dt) on the velocity channel
    np.testing.assert_allclose(eps, closed @ eps0, atol=2e-3)


def test_leso_steady_bound_7_39():
    wc = 4.0
    b1, b2 = eso_gains(bandwidth=wc)
    a, om = 2.0, 1.5
    delta = a * om  # max |gamma'| per axis for gamma = a sin(om t)
    dt = 1e-3
    obs = ESOState(np.zeros(3), np.zeros(3))
    errs = []
    for k in range(12000):
        t = k * dt
        gamma = a * np.sin(om * t) * np.ones(3)
        v = -a / om * np.cos(om * t) * np.ones(3) + a / om
        obs = leso_step(obs, v, V.mass * V.gravity, np.eye(3), dt, vehicle=V, beta1=b1, beta2=b2)
        if t > 6:
            errs.append(np.linalg.norm(gamma - obs.d_hat))
    bound = np.sqrt(78) * delta * np.sqrt(3) / 3 / wc  # per-axis delta, 3 axes: ||gamma'|| <= sqrt(3) delta
    assert max(errs) <= bound


def test_zoh_matrices_exact():
    phi, gam = zoh_matrices(15.0, 50.0, 0.01)
    np.testing.assert_allclose(phi, expm(np.array([[-15.0, 1], [-50, 0]]) * 0.01))


def test_square_and_sine_values():
    sq = SquareWave()
    np.testing.assert_allclose(sq.value(0.2), [2.0, 0.6, -0.8])  # e2: 2.2 s, e3: 3.3 s offsets
    np.testing.assert_allclose(sq.value(3.1), [-2.0, 0.6, -0.8])
    sn = Sinusoid()
    np.testing.assert_allclose(sn.value(1.0), [2 * np.sin(0.4330), np.sin(0.2165),
                                               0.5 * np.sin(1.7321)])


def test_drag_eq_7_41():
    f = drag_force(np.array([0.0, 2.0, 0.0]), np.array([5.0, 2.0, -1.0]))
    k = 0.5 * 1.225 * 0.5 * 0.202
    np.testing.assert_allclose(f, [k * 25, 0.0, -k * 1.0])


def test_turbulence_std_spectrum_and_coherence():
    field = TurbulentWindField(8.0, rng=np.random.default_rng(3), duration=400.0, dt=0.1,
                               nodes=5, extent=20.0)
    s = field.series  # (T, ny, nz, 3)
    target = field.target_std()
    std = s.std(axis=0).mean(axis=(0, 1))
    np.testing.assert_allclose(std, target, rtol=0.10)
    f, pxx = welch(s[:, 2, 2, 0], fs=1 / field.dt, nperseg=512)
    band = (f > 0.02) & (f < 1.0)
    expect = kaimal_spectrum(f[band], "u", mean_speed=8.0, height=field.height,
                             u_star=field.u_star)
    ratio = np.exp(np.mean(np.log(pxx[band] / expect)))  # geometric mean over the band
    assert 0.9 < ratio < 1.1
    # coherence decays with separation: correlation of u between neighbours > far apart
    u = s[..., 0]
    near = np.corrcoef(u[:, 2, 2], u[:, 3, 2])[0, 1]
    far = np.corrcoef(u[:, 0, 2], u[:, 4, 2])[0, 1]
    assert near > far + 0.1


def test_wind_seeded_and_reproducible():
    a, b = Wind(5.0, nodes=3), Wind(5.0, nodes=3)
    s = hover_state(vehicle=V, batch_shape=(2,))
    a.reset(np.random.default_rng(7), (2,))
    b.reset(np.random.default_rng(7), (2,))
    np.testing.assert_array_equal(a.force(1.0, s), b.force(1.0, s))
    assert not np.allclose(a.force(1.0, s)[0], a.force(1.0, s)[1])  # members differ
    d = Wind(5.0, model="dryden")
    d.reset(np.random.default_rng(1), (3,))
    assert d.force(0.5, hover_state(vehicle=V, batch_shape=(3,))).shape == (3, 3)


def test_wind_member_reset_draws_what_a_single_reset_draws():
    w = Wind(5.0, nodes=3)
    w.reset(np.random.default_rng(0), (2,))
    before = w.fields[0].series.copy()
    w.reset_members(np.array([False, True]), [None, np.random.default_rng(5)])
    single = Wind(5.0, nodes=3)
    single.reset(np.random.default_rng(5), ())
    np.testing.assert_array_equal(w.fields[1].series, single.fields[0].series)
    np.testing.assert_array_equal(w.fields[0].series, before)  # untouched member
    d = Wind(5.0, model="dryden")
    d.reset(np.random.default_rng(1), (2,))
    with pytest.raises(ValueError, match="whole batches"):
        d.reset_members(np.array([True, False]), [np.random.default_rng(2), None])


def test_closed_loop_hover_rejects_step_gust():
    """A constant 3 N gust: SE(3) keeps a steady offset F/k_x, the LESO removes it."""
    gust = StepGust(value=(3.0, 0.0, 0.0), t0=0.5)
    kx = 10.0 * V.mass
    logs = {}
    for name in ("se3", "leso", "se3i"):
        logs[name] = simulate(Hover(), make_controller(name, V), vehicle=V, disturbance=gust,
                              rng=np.random.default_rng(0))
    se3_offset = logs["se3"].pos[-1, 0]
    assert se3_offset == pytest.approx(3.0 / kx, rel=0.05)
    assert abs(logs["leso"].pos[-1, 0]) < 0.05 * se3_offset
    assert abs(logs["se3i"].pos[-1, 0]) < 0.5 * se3_offset
    np.testing.assert_allclose(logs["leso"].d_hat[-1], [3.0, 0, 0], atol=0.02)


def test_batched_simulation_equals_single():
    d = SquareWave()
    batched = simulate(Circle(), SE3Controller(V), vehicle=V, disturbance=d,
                       rng=np.random.default_rng(0), batch_shape=(3,), duration=2.0)
    single = simulate(Circle(), SE3Controller(V), vehicle=V, disturbance=d,
                      rng=np.random.default_rng(0), duration=2.0)
    for i in range(3):
        np.testing.assert_allclose(batched.pos[:, i], single.pos, atol=1e-12)


def test_noise_and_latency_are_seeded():
    kw = dict(vehicle=V, position_noise=0.005, latency=0.01, duration=2.0)
    a = simulate(Circle(), LESOController(V), rng=np.random.default_rng(5), **kw)
    b = simulate(Circle(), LESOController(V), rng=np.random.default_rng(5), **kw)
    np.testing.assert_array_equal(a.pos, b.pos)
    with pytest.raises(ValueError, match="rng"):
        simulate(Circle(), SE3Controller(V), vehicle=V, position_noise=0.01)


def test_metrics_keys():
    log = simulate(Circle(), IntegralSE3Controller(V), vehicle=V, duration=1.0)
    m = tracking_metrics(log)
    for k in ("rms_pos_error", "max_pos_error", "rms_pos_error_axes", "max_pos_error_axes",
              "max_vel_error", "rms_estimate_error", "saturation_fraction", "crashed"):
        assert k in m
    assert m["max_pos_error"] < 0.05


def test_rotational_observer_rejects_moment_disturbance():
    from quadrace_env.disturbances import MomentStep

    d = MomentStep(value=(0.05, -0.04, 0.0), t0=0.5)
    plain = simulate(Hover(), LESOController(V), vehicle=V, disturbance=d,
                     rng=np.random.default_rng(0))
    rot = simulate(Hover(), LESOController(V, rotational=True), vehicle=V, disturbance=d,
                   rng=np.random.default_rng(0))
    e_plain = np.linalg.norm(plain.pos[-100:], axis=-1).max()
    e_rot = np.linalg.norm(rot.pos[-100:], axis=-1).max()
    assert e_rot < 0.5 * e_plain
    # the attitude offset kR e_R = M_d of the plain controller is removed
    tilt_plain = np.abs(plain.rot[-1] - np.eye(3)).max()
    tilt_rot = np.abs(rot.rot[-1] - np.eye(3)).max()
    assert tilt_rot < 0.2 * tilt_plain


def test_evaluate_cli(tmp_path):
    import json
    import os
    import subprocess
    import sys

    env = dict(os.environ, QUADRACE_CACHE=str(tmp_path / "cache"))
    out = tmp_path / "r.json"
    cmd = [sys.executable, "-m", "controllers", "evaluate", "--course", "thesis-5.2-single-gate",
           "--controller", "leso", "--disturbance", "sine", "--seed", "1", "--out", str(out)]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env)
    assert res.returncode == 0, res.stderr
    data = json.loads(out.read_text())
    for k in ("rms_pos_error", "max_pos_error", "rms_pos_error_axes", "max_pos_error_axes",
              "max_vel_error", "rms_estimate_error", "saturation_fraction", "gates_passed",
              "crashed"):
        assert k in data
    assert data["gates_passed"] == 1 and data["crashed"] is False
    assert len(data["rms_pos_error_axes"]) == 3
    bad = subprocess.run(cmd[:5] + ["nowhere", "--controller", "leso", "--out", str(out)],
                         capture_output=True, text=True, timeout=60, env=env)
    assert bad.returncode == 1 and "unknown course" in bad.stderr


def test_dryden_intensities_and_correlation_time():
    from quadrace_env.wind import DrydenGust

    g = DrydenGust(10.0, rng=np.random.default_rng(2), altitude=10.0, airspeed=5.0,
                   batch_shape=(64,))
    xs = np.stack([g.step(0.02) for _ in range(3000)])[500:]
    std = xs.std(axis=(0, 1))
    np.testing.assert_allclose(std, [g.sigma_u, g.sigma_v, g.sigma_w], rtol=0.1)
    # the u component is first-order Gauss-Markov: lag-tau autocorrelation ~ exp(-1)
    tau = g.length_u / g.airspeed
    lag = int(round(tau / 0.02))
    u = xs[:, :, 0]
    rho = np.mean(u[lag:] * u[:-lag]) / np.mean(u * u)
    assert abs(rho - np.exp(-1)) < 0.1


def test_flight_into_a_sphere_is_a_crash():
    """A hover inside a spherical obstacle (and no gate) crashes; outside it does not."""
    from quadrace_env.course import Boundary, Course, Sphere

    def course(centre):
        return Course("sphere", Boundary(np.zeros(3)), Boundary(np.zeros(3)),
                      obstacles=(Sphere(np.asarray(centre, float), 0.5),))

    hit = simulate(Hover(), SE3Controller(V), vehicle=V, duration=1.0,
                   course=course([0.2, 0.0, 0.0]))
    miss = simulate(Hover(), SE3Controller(V), vehicle=V, duration=1.0,
                    course=course([2.0, 0.0, 0.0]))
    assert bool(hit.crashed) and not bool(miss.crashed)


def test_elementwise_reductions_equal_numpys_to_the_bit():
    # rotations.norm / dot and the mixer's rotor maxima replace numpy's slow reductions over a
    # short last axis in the controllers' hot path; they must give the same numbers
    from controllers.mixer import last_max, last_min
    from quadrace_env.rotations import dot, norm

    rng = np.random.default_rng(0)
    a = rng.normal(size=(4000, 3)) * rng.lognormal(0.0, 5.0, (4000, 1))
    b = rng.normal(size=(2, 2000, 3))
    x = rng.normal(size=(4000, 4))
    x[0, 2] = np.nan
    np.testing.assert_array_equal(norm(a), np.linalg.norm(a, axis=-1))
    np.testing.assert_array_equal(dot(a.reshape(2, 2000, 3), b), np.sum(a.reshape(b.shape) * b,
                                                                          axis=-1))
    np.testing.assert_array_equal(last_max(x), x.max(axis=-1))
    np.testing.assert_array_equal(last_min(x), x.min(axis=-1))


class _HoldHover:
    """A controller that commands hover thrust whatever the state (a known answer)."""

    def reset(self, state):
        pass

    def command(self, state, point, dt, feedforward=None):
        from types import SimpleNamespace

        n = np.shape(state.pos)[:-1]
        return SimpleNamespace(thrusts=np.full(n + (4,), V.hover_thrust),
                               saturated=np.zeros(n, dtype=bool), d_hat=None)


def test_simulate_crashes_on_a_wall_crossed_between_control_instants():
    """simulate() has the envs' crash rule: collision samples along each control step's chord.

    A member flies at 40 m/s along a gate's axis through the middle of its ring wall; at
    10 Hz control both control instants lie outside the wall (4 m apart), so a check at the
    instants alone would pass it, and the other member, through the opening, is no crash.
    """
    from quadrace_env.course import load_course
    from quadrace_env.course_events import CourseMonitor
    from quadrace_env.dynamics import QuadState

    course = load_course("thesis-5.2-single-gate")
    g = course.gates[0]
    axis, side = g.rotation[:, 0], g.rotation[:, 1]
    wall = 0.5 * (g.inner_radius + g.outer_radius)
    pos = np.stack([g.position - 2.0 * axis + wall * side, g.position - 2.0 * axis])
    rot = np.broadcast_to(np.eye(3), (2, 3, 3)).copy()
    start = QuadState(pos, np.tile(40.0 * axis, (2, 1)), rot, np.zeros((2, 3)),
                      np.full((2, 4), V.hover_thrust))
    log = simulate(Hover(), _HoldHover(), vehicle=V, batch_shape=(2,), state=start,
                   control_hz=10.0, sim_hz=500.0, duration=0.1, course=course)
    # the instants miss the wall (the end one: 2 m past the gate, within a few mm)
    assert not course.in_collision(log.pos[0]).any()
    assert not course.in_collision(pos + 4.0 * axis).any()
    mon = CourseMonitor(course, 2, margin=3.0)
    _, hit, _ = mon.update(pos, pos + 4.0 * axis)
    assert hit.tolist() == [True, False]
    assert log.crashed.tolist() == [True, False]


def test_simulate_ends_only_the_member_whose_rotor_command_is_not_finite():
    """simulate() flies the envs' simulator: a NaN command marks that member, the rest fly on."""
    from types import SimpleNamespace

    class NaNForFirst(_HoldHover):
        def command(self, state, point, dt, feedforward=None):
            out = super().command(state, point, dt, feedforward)
            out.thrusts[0] = np.nan
            return SimpleNamespace(thrusts=out.thrusts, saturated=out.saturated, d_hat=None)

    log = simulate(Hover(), NaNForFirst(), vehicle=V, batch_shape=(2,), duration=0.2)
    assert log.diverged.tolist() == [True, False] and log.crashed.tolist() == [True, False]
    assert np.isfinite(log.pos).all()
    assert np.allclose(log.pos[-1, 1], log.pos[0, 1], atol=1e-6)  # the other one hovers
