"""simulate() on BatchedSim against a plain numpy closed loop written out here (the reference)."""

from types import SimpleNamespace

import numpy as np
import pytest

from quadrace_env.disturbances import MomentStep, SquareWave, WithMoment
from quadrace_env.dynamics import reference_step
from quadrace_env.simulate import initial_state, simulate
from quadrace_env.trajectory import TrajectoryPoint
from quadrace_env.vehicle import load_vehicle

V = load_vehicle()


class Climb:
    """A reference rising at 0.5 m/s (NED: -z), level, no yaw."""

    duration = 1.0

    def evaluate(self, t):
        t = np.atleast_1d(np.asarray(t, dtype=float))
        z = np.zeros((t.size, 3))
        pos = z.copy()
        pos[:, 2] = -0.5 * t
        vel = z.copy()
        vel[:, 2] = -0.5
        zero = np.zeros(t.size)
        return TrajectoryPoint(pos, vel, z, z, z, zero, zero, zero)


class Vertical:
    """Collective thrust from the height and climb-rate errors (a known, simple controller)."""

    def reset(self, state):
        pass

    def command(self, state, point, dt, feedforward=None):
        up = -(point.pos[..., 2] - state.pos[..., 2]) * 8.0 - (point.vel[..., 2]
                                                               - state.vel[..., 2]) * 4.0
        f = V.hover_thrust + 0.25 * V.mass * up
        shape = np.shape(state.pos)[:-1]
        return SimpleNamespace(thrusts=np.broadcast_to(f[..., None], shape + (4,)).copy(),
                               saturated=np.zeros(shape, dtype=bool), d_hat=None)


def _both():
    """A square-wave force and a body-moment step at once."""
    return WithMoment(SquareWave(), MomentStep(t0=0.3))


def _reference_loop(reference, controller, disturbance, rng, batch_shape, *, latency,
                    noise, sim_hz=500.0, control_hz=100.0):
    """The closed loop in broadcast numpy: the rules simulate() documents, one at a time."""
    n_sub, dt_sim, dt_ctrl = int(sim_hz / control_hz), 1.0 / sim_hz, 1.0 / control_hz
    s = initial_state(reference, vehicle=V, batch_shape=batch_shape)
    disturbance.reset(rng, batch_shape)
    controller.reset(s)
    history = [s] * (int(round(latency * sim_hz)) + 1)
    pos = []
    for k in range(int(np.floor(reference.duration * control_hz + 1e-9))):
        t = k * dt_ctrl
        meas = history[0]
        meas = meas._replace(pos=meas.pos + noise * rng.standard_normal(meas.pos.shape),
                             vel=meas.vel + noise * rng.standard_normal(meas.vel.shape))
        p, m = reference.evaluate(t), reference.evaluate(t + 0.5 * dt_ctrl)
        point = type(p)(*(np.broadcast_to(a[0], batch_shape + a[0].shape) for a in p))
        mid = type(m)(*(np.broadcast_to(a[0], batch_shape + a[0].shape) for a in m))
        out = controller.command(meas, point, dt_ctrl, feedforward=mid)
        pos.append(s.pos.copy())
        for j in range(n_sub):
            ts = t + j * dt_sim
            s = reference_step(s, out.thrusts, dt_sim, vehicle=V,
                               force=disturbance.force(ts, s), moment=disturbance.moment(ts, s))
            history = history[1:] + [s]
    return np.stack(pos)


@pytest.mark.parametrize("latency", [0.0, 0.004, 0.013])  # none, within and past a period
@pytest.mark.parametrize("batch_shape", [(), (2, 3)])
def test_simulate_is_the_plain_closed_loop(latency, batch_shape):
    kw = dict(latency=latency, noise=0.01)
    log = simulate(Climb(), Vertical(), vehicle=V, disturbance=_both(),
                   rng=np.random.default_rng(7), batch_shape=batch_shape, latency=latency,
                   position_noise=0.01, velocity_noise=0.01)
    ref = _reference_loop(Climb(), Vertical(), _both(), np.random.default_rng(7), batch_shape, **kw)
    assert log.pos.shape == ref.shape
    np.testing.assert_allclose(log.pos, ref, rtol=0, atol=1e-9)
    assert np.abs(ref[-1, ..., 2] + 0.5).max() < 0.2  # it climbed: the check has teeth
    assert not log.crashed.any()


def test_a_state_of_another_batch_shape_is_refused():
    start = initial_state(Climb(), vehicle=V, batch_shape=(3,))
    with pytest.raises(ValueError, match="batch_shape"):
        simulate(Climb(), Vertical(), vehicle=V, batch_shape=(2,), state=start)
