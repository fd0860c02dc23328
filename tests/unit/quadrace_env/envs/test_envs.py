"""The Gymnasium environments: contract, physics, batched == single, SB3 adapter, rendering."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode, SyncVectorEnv
from stable_baselines3.common.env_checker import check_env as sb3_check_env
from stable_baselines3.common.vec_env import DummyVecEnv

import quadrace_env  # noqa: F401  (registers the ids)
from controllers.tracking import LESOController, SE3Controller
from quadrace_env.disturbances import BankedWind, Sinusoid
from quadrace_env.envs import ENV_IDS
from quadrace_env.envs.sb3 import SB3VecEnv
from quadrace_env.simulate import simulate
from tests.conftest import assert_same_arithmetic

TRACK = {"course": "thesis-6.2"}  # the quickest thesis course to plan (cached on disk)


def _no_checker_warnings(fn, *args, **kw):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        fn(*args, **kw)
    relevant = [str(w.message) for w in caught
                if "gymnasium" in str(w.filename) or "stable_baselines3" in str(w.filename)]
    assert relevant == []


def test_ids_registered_with_string_entry_points():
    for env_id, (entry, vector_entry) in ENV_IDS.items():
        spec = gym.spec(env_id)
        assert spec.entry_point == entry and spec.vector_entry_point == vector_entry
        assert isinstance(entry, str) and ":" in entry


@pytest.mark.parametrize("mode", ["rotor_thrusts", "ctbr", "acceleration"])
def test_race_passes_both_checkers(mode):
    _no_checker_warnings(check_env, gym.make("quadrace/Race-v0", action_mode=mode).unwrapped)
    _no_checker_warnings(sb3_check_env, gym.make("quadrace/Race-v0", action_mode=mode).unwrapped)


@pytest.mark.parametrize("base", ["se3", "leso", "none"])
def test_track_passes_both_checkers(base):
    _no_checker_warnings(check_env, gym.make("quadrace/Track-v0", base_controller=base,
                                             **TRACK).unwrapped)
    _no_checker_warnings(sb3_check_env, gym.make("quadrace/Track-v0", base_controller=base,
                                                 **TRACK).unwrapped)


def test_rgb_array_render_passes_checker_and_draws():
    env = gym.make("quadrace/Race-v0", render_mode="rgb_array")
    _no_checker_warnings(check_env, env.unwrapped)
    env.reset(seed=0)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    assert frame.shape[0] > 200 and frame.shape[1] > 300
    assert len(np.unique(frame.reshape(-1, 3), axis=0)) > 20  # gates, vehicle, bars, text
    env.close()


def test_bad_kwargs_name_the_kwarg_and_choices():
    with pytest.raises(ValueError, match="layout='quad'.*'standard'"):
        gym.make("quadrace/Race-v0", layout="quad")
    with pytest.raises(ValueError, match="action_mode='rpm'.*'ctbr'"):
        gym.make("quadrace/Race-v0", action_mode="rpm")
    with pytest.raises(ValueError, match="disturbance='storm'.*'wind'"):
        gym.make("quadrace/Race-v0", disturbance="storm")
    with pytest.raises(ValueError, match="base_controller='pid'.*'leso'"):
        gym.make("quadrace/Track-v0", base_controller="pid", **TRACK)
    with pytest.raises(ValueError, match="sim_hz .* integer multiple"):
        gym.make("quadrace/Race-v0", sim_hz=250, control_hz=100)
    with pytest.raises(ValueError, match="domain_randomization key='drag'"):
        gym.make("quadrace/Race-v0", domain_randomization={"drag": (0.9, 1.1)})
    with pytest.raises(ValueError, match="course='nowhere'"):
        gym.make("quadrace/Race-v0", course="nowhere")
    with pytest.raises(ValueError, match=r"random_start must be a probability in \[0, 1\]"):
        gym.make("quadrace/Race-v0", random_start=1.5)
    with pytest.raises(ValueError, match="thrust_share must be in"):
        gym.make("quadrace/Race-v0", thrust_share=0.0)
    with pytest.raises(ValueError, match="miss_terminates must be True or False"):
        gym.make("quadrace/Race-v0", miss_terminates="yes")
    with pytest.raises(ValueError, match="reference=.*no such file"):
        gym.make("quadrace/Track-v0", reference="missing.npz", **TRACK)


def test_bad_actions_raise_instead_of_clipping():
    env = gym.make("quadrace/Race-v0").unwrapped
    env.reset(seed=0)
    with pytest.raises(ValueError, match="NaN or infinite"):
        env.step(np.array([0.0, np.nan, 0.0, 0.0], np.float32))
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(3, np.float32))
    with pytest.raises(ValueError, match=r"outside \[-1, 1\]"):
        env.step(np.full(4, 2.0, np.float32))


def test_free_fall_and_hover_closed_forms():
    env = gym.make("quadrace/Race-v0", start_noise=0.0).unwrapped
    env.reset(seed=0)
    z0 = env.state.pos[2]
    for _ in range(50):  # 0.5 s with every rotor off: z = g t^2 / 2 (NED, z down)
        env.step(np.full(4, -1.0, np.float32))
    assert env.state.pos[2] - z0 == pytest.approx(0.5 * 9.81 * 0.5**2, rel=1e-9)
    env.reset(seed=0)
    hover = env.core.vehicle.hover_thrust / 6.0 - 1.0  # (a + 1) / 2 * 12 N = m g / 4
    for _ in range(100):
        env.step(np.full(4, hover, np.float32))
    assert np.abs(env.state.pos - env.core.course.start.position).max() < 1e-6


def test_ctbr_rate_loop_tracks_the_commanded_rate():
    env = gym.make("quadrace/Race-v0", action_mode="ctbr", start_noise=0.0).unwrapped
    env.reset(seed=0)
    collective = 4 * env.core.vehicle.hover_thrust / 24.0 - 1.0
    for _ in range(30):  # 0.3 s = 6 time constants of the 20 1/s rate loop
        env.step(np.array([collective, 0.05, 0.0, 0.0], np.float32))
    assert env.state.omega[0] == pytest.approx(0.05 * 8.0, rel=0.01)
    assert np.abs(env.state.omega[1:]).max() < 1e-6


def _place(env, pos, vel):
    y = env.core.sim.y
    y[0, 0:3], y[0, 3:6] = pos, vel


def test_acceleration_mode_hovers_at_zero_and_follows_a_command():
    env = gym.make("quadrace/Race-v0", action_mode="acceleration", start_noise=0.0).unwrapped
    env.reset(seed=0)
    for _ in range(100):  # zero command = hover, heading 0 as at the start
        env.step(np.zeros(4, np.float32))
    assert np.abs(env.state.pos - env.core.course.start.position).max() < 1e-6
    cmd = 1.0 / env.core.actions.max_accel  # 1 m/s^2 along north
    for _ in range(150):
        env.step(np.array([cmd, 0.0, 0.0, 0.0], np.float32))
    # v = a t after the attitude loop's lag (~0.1 s): 1.4-1.5 m/s after 1.5 s, no climb or fall
    assert 1.3 < env.state.vel[0] < 1.5
    assert abs(env.state.vel[2]) < 0.05 and abs(env.state.vel[1]) < 1e-6
    assert env.core.reward.weights["time"] == 0.0
    env = gym.make("quadrace/Race-v0", action_mode="acceleration", control_hz=25.0,
                   time_weight=0.5).unwrapped
    env.reset(seed=0)
    _, reward, _, _, info = env.step(np.zeros(4, np.float32))
    assert info["reward_terms"]["time"] == -0.5 / 25.0
    assert reward == pytest.approx(sum(info["reward_terms"].values()))


def test_feasible_acceleration_keeps_height_and_the_thrust_cap():
    env = gym.make("quadrace/Race-v0", action_mode="acceleration").unwrapped
    env.reset(seed=0)
    core = env.core
    rng = np.random.default_rng(0)
    acc = rng.uniform(-1.0, 1.0, (1000, 3)) * 8.0
    out = core.actions.feasible(acc)
    m, g = core.vehicle.mass, core.vehicle.gravity
    force = m * (out - np.array([0.0, 0.0, g]))
    cap = core.actions.thrust_share * 4.0 * core.vehicle.thrust_max
    assert np.linalg.norm(force, axis=1).max() <= cap * (1 + 1e-12)
    fz = np.clip(m * (acc[:, 2] - g), -cap, 0.0)
    np.testing.assert_allclose(force[:, 2], fz, rtol=0, atol=1e-9)  # vertical part kept
    horiz = np.linalg.norm(acc[:, :2], axis=1)
    scale = np.linalg.norm(out[:, :2], axis=1) / horiz
    assert np.all(scale <= 1 + 1e-12)
    cross = out[:, 0] * acc[:, 1] - out[:, 1] * acc[:, 0]
    np.testing.assert_allclose(cross, 0.0, atol=1e-9)  # direction kept
    fits = m * np.hypot(horiz, acc[:, 2] - g) <= cap  # already reachable: unchanged
    np.testing.assert_allclose(out[fits], acc[fits], atol=1e-12)
    assert 100 < fits.sum() < 900


def test_direction_clip_shortens_commands_along_their_direction_to_the_cap():
    env = gym.make("quadrace/Race-v0", action_mode="acceleration",
                   acceleration_clip="direction").unwrapped
    core = env.core
    rng = np.random.default_rng(1)
    acc = rng.uniform(-1.0, 1.0, (1000, 3)) * 8.0
    acc[0] = 0.0
    acc[1] = [0.0, 0.0, 12.0]  # more than g down: the thrust may not pull
    out = core.actions.feasible(acc)
    m, g = core.vehicle.mass, core.vehicle.gravity
    cap = core.actions.thrust_share * 4.0 * core.vehicle.thrust_max
    force = m * (out - np.array([0.0, 0.0, g]))
    norm = np.linalg.norm(force, axis=1)
    assert norm.max() <= cap * (1 + 1e-12) and force[:, 2].max() <= 1e-9
    s = np.einsum("ni,ni->n", out, acc) / np.maximum(np.einsum("ni,ni->n", acc, acc), 1e-300)
    np.testing.assert_allclose(out, s[:, None] * acc, atol=1e-12)  # same direction
    assert np.all((s >= 0) & (s <= 1 + 1e-12))
    fits = (m * np.linalg.norm(acc - np.array([0.0, 0.0, g]), axis=1) <= cap) & (acc[:, 2] <= g)
    np.testing.assert_allclose(out[fits], acc[fits], atol=1e-12)  # reachable: unchanged
    assert 100 < fits.sum() < 900
    np.testing.assert_allclose(norm[~fits & (acc[:, 2] <= g)], cap, rtol=1e-12)  # on the cap
    np.testing.assert_allclose(out[1], [0.0, 0.0, g])  # free fall, not a pull down
    np.testing.assert_array_equal(out[0], 0.0)
    # a full climb with a sideways command keeps some of both (vertical first keeps none)
    both = np.array([[0.0, 6.0, -6.0]])
    d = core.actions.feasible(both)[0]
    assert d[1] > 0.5 and d[2] < -0.5 and d[1] == pytest.approx(-d[2])
    with pytest.raises(ValueError, match="acceleration_clip='up'.*'direction'"):
        gym.make("quadrace/Race-v0", acceleration_clip="up")
    with pytest.raises(ValueError, match="thrust_share=0.85 cannot hold hover"):
        gym.make("quadrace/Race-v0", acceleration_clip="direction", thrust_share=0.85)


def test_random_start_places_members_behind_a_gate():
    env = gym.make("quadrace/Race-v0", random_start=1.0, start_speed=2.0, start_noise=0.0,
                   target_offset=1.5).unwrapped
    core = env.core
    seen = set()
    for seed in range(40):
        obs, info = env.reset(seed=seed)
        k = info["gates_passed"]
        assert 1 <= k <= core.n_gates
        seen.add(k)
        axis = core.rotations[k - 1][:, 0]
        rel = env.state.pos - core.centres[k - 1]
        along = rel @ axis
        assert 0.6 <= along <= 2.0 and np.linalg.norm(rel - along * axis) < 1e-12
        speed = env.state.vel @ axis
        assert 0.0 <= speed <= 2.0 and np.allclose(env.state.vel, speed * axis)
        d = core.centres[k] - env.state.pos
        assert env.state.rot[:, 0] @ np.array([d[0], d[1], 0.0]) / np.hypot(d[0], d[1]) \
            == pytest.approx(1.0)
        target = core.centres[k] + (1.5 * core.rotations[k][:, 0] if k < core.n_gates else 0.0)
        assert core.prev_dist[0] == pytest.approx(np.linalg.norm(env.state.pos - target))
        np.testing.assert_allclose(obs[0:3], core.rotations[k].T @ (env.state.pos
                                                                   - core.centres[k]), atol=1e-5)
    assert seen == set(range(1, core.n_gates + 1))
    env0 = gym.make("quadrace/Race-v0").unwrapped  # the default draws nothing more
    env1 = gym.make("quadrace/Race-v0", random_start=0.0).unwrapped
    np.testing.assert_array_equal(env0.reset(seed=3)[0], env1.reset(seed=3)[0])


def _fly_to_targets(core) -> np.ndarray:
    """An acceleration-mode action steering every member at its progress target (a PD law)."""
    y, tgt = core.sim.y, core.targets[core.next_gate]
    acc = np.clip(0.8 * (tgt - y[:, 0:3]) - 1.5 * y[:, 3:6], -6.0, 6.0) / 6.0
    d = tgt - y[:, 0:3]
    return np.concatenate([acc, np.arctan2(d[:, 1], d[:, 0])[:, None] / np.pi],
                          axis=1).astype(np.float32)


def test_replay_start_restarts_members_from_recorded_gate_passages():
    venv = gym.make_vec("quadrace/Race-v0", num_envs=8, replay_start=0.5, random_start=0.3,
                        action_mode="acceleration", control_hz=25.0, start_speed=3.0,
                        replay_capacity=4)
    core = venv.unwrapped.core
    venv.reset(seed=0)
    replays = 0
    for _ in range(450):
        obs, _, term, trunc, info = venv.step(_fly_to_targets(core))
        done = np.flatnonzero(term | trunc)
        for i in done:  # a restarted member is a stored passage of gate k - 1, or a fresh start
            k = info["gates_passed"][i]
            match = [np.array_equal(core.sim.y[i], s) for s in core.replay.states[k - 1]] \
                if k >= 1 else [False]
            if any(match):
                replays += 1
                slot = int(np.flatnonzero(match)[0])
                np.testing.assert_array_equal(obs[i, 33:37],
                                              core.replay.actions[k - 1, slot].astype(np.float32))
                assert core.prev_dist[i] == pytest.approx(
                    core.potential(core.sim.y[i:i + 1, 0:3], np.array([k]))[0])
    assert replays > 0
    count = core.replay.count
    assert count.sum() > 0 and (count[count > 0] >= 1).all()
    filled = np.flatnonzero(count)
    for g in filled:  # every stored state is just past gate g: on its exit side, near its plane
        n = min(count[g], 4)
        rel = core.replay.states[g, :n, 0:3] - core.centres[g]
        along = rel @ core.rotations[g][:, 0]
        assert ((along >= 0.0) & (along < 1.0)).all()
    with pytest.raises(ValueError, match="replay_start must be a probability"):
        gym.make("quadrace/Race-v0", replay_start=0.6, random_start=0.5)
    with pytest.raises(ValueError, match="replay_capacity must be an integer >= 1"):
        gym.make("quadrace/Race-v0", replay_start=0.5, replay_capacity=0)
    idle = gym.make("quadrace/Race-v0", random_start=0.3).unwrapped  # replay off: same draws
    same = gym.make("quadrace/Race-v0", random_start=0.3, replay_start=0.0).unwrapped
    for seed in range(5):
        np.testing.assert_array_equal(idle.reset(seed=seed)[0], same.reset(seed=seed)[0])


def test_approach_funnel_potential():
    """Distance to go through the approach funnel (and plain distance without one)."""
    plain = gym.make("quadrace/Race-v0", target_offset=1.5).unwrapped.core
    core = gym.make("quadrace/Race-v0", target_offset=1.5, approach_distance=3.0,
                    approach_radius=1.5).unwrapped.core
    gate = core.course.gates[1]
    c, axis = gate.position, gate.axis
    side = np.cross(axis, [0.0, 0.0, 1.0])
    side /= np.linalg.norm(side)
    target, pre = c + 1.5 * axis, c - 3.0 * axis
    pts = np.array([c - 1.5 * axis,                # on the axis, inside: straight to the target
                    c - 1.5 * axis + 0.9 * side,   # cone radius there 0.35 + 1.15 / 2 = 0.925
                    c - 1.5 * axis + 0.95 * side,  # just outside: round by the approach point
                    c - 3.5 * axis,                # before the approach point
                    c + 0.3 * axis + 0.1 * side])  # past the plane, not passed: outside
    g = np.ones(len(pts), dtype=np.int64)
    via = np.linalg.norm(pts - pre, axis=1) + 4.5
    direct = np.linalg.norm(pts - target, axis=1)
    np.testing.assert_allclose(core.potential(pts, g), [direct[0], direct[1], via[2], via[3],
                                                         via[4]])
    np.testing.assert_allclose(plain.potential(pts, g), direct)
    # continuous along the axis through the approach point; the finish has no funnel
    eps = np.array([pre - 1e-9 * axis, pre + 1e-9 * axis])
    np.testing.assert_allclose(*core.potential(eps, np.ones(2, dtype=np.int64)), atol=1e-8)
    fin = np.array([[3.0, 4.0, -1.0]])
    last = np.array([core.n_gates])
    np.testing.assert_allclose(core.potential(fin, last), plain.potential(fin, last))
    with pytest.raises(ValueError, match="approach_distance"):
        gym.make("quadrace/Race-v0", approach_distance=-1.0)


def test_progress_reward_is_the_potential_decrease():
    env = gym.make("quadrace/Race-v0", action_mode="acceleration", start_noise=0.0,
                   approach_distance=2.0, target_offset=1.0).unwrapped
    env.reset(seed=0)
    core = env.core
    total, phi0 = 0.0, core.potential(core.sim.y[:, 0:3].copy(), core.next_gate.copy())[0]
    for _ in range(80):
        _, _, term, _, info = env.step(np.array([0.5, 0.0, 0.0, 0.0], np.float32))
        total += info["reward_terms"]["progress"]
        assert not term and info["gates_passed"] == 0
    phi1 = core.potential(core.sim.y[:, 0:3].copy(), core.next_gate.copy())[0]
    assert total == pytest.approx(phi0 - phi1, abs=1e-9) and total > 0.3


def test_a_missed_gate_ends_the_episode_only_when_asked():
    for terminates in (False, True):
        env = gym.make("quadrace/Race-v0", start_noise=0.0, miss_terminates=terminates).unwrapped
        env.reset(seed=0)
        gate = env.core.course.gates[0]
        side = np.cross(gate.axis, [0.0, 0.0, 1.0])
        _place(env, gate.position - 0.05 * gate.axis + 1.5 * side, 10.0 * gate.axis)
        hover = env.core.vehicle.hover_thrust / 6.0 - 1.0
        _, reward, terminated, _, info = env.step(np.full(4, hover, np.float32))
        assert info["missed_gate"] and info["gates_passed"] == 0
        assert terminated == terminates
        assert info["reward_terms"]["crash"] == (-10.0 if terminates else 0.0)


def test_set_opening_widens_the_pass_test_and_the_tube_then_restores():
    venv = gym.make_vec("quadrace/Race-v0", num_envs=2, vectorization_mode="vector_entry_point",
                        start_noise=0.0)
    core = venv.unwrapped.core if hasattr(venv.unwrapped, "core") else venv.core
    gate = core.course.gates[0]
    side = np.cross(gate.axis, [0.0, 0.0, 1.0])
    p0 = np.array([gate.position - 0.1 * gate.axis + 0.6 * side] * 2)
    p1 = p0 + 0.2 * gate.axis  # crosses the plane 0.6 m off-centre, through the tube wall
    venv.set_opening(0.8)
    core.gates.next_gate[:] = 0
    passed, collision, _ = core.gates.update(p0, p1)
    assert passed.all() and not collision.any()
    venv.set_opening(None)
    core.gates.next_gate[:] = 0
    passed, collision, _ = core.gates.update(p0, p1)
    assert not passed.any() and collision.all() and core.gates.missed.all()
    np.testing.assert_array_equal(core.gates.inner[:-1], [g.inner_radius
                                                          for g in core.course.gates])
    with pytest.raises(ValueError, match="opening radius must be a positive"):
        venv.set_opening(-1.0)


def test_gate_pass_bonus_then_collision_terminates():
    env = gym.make("quadrace/Race-v0", start_noise=0.0).unwrapped
    env.reset(seed=0)
    gate = env.core.course.gates[0]
    _place(env, gate.position - 0.05 * gate.axis, 10.0 * gate.axis)
    env.core.prev_dist[0] = np.linalg.norm(env.state.pos - gate.position)
    hover = env.core.vehicle.hover_thrust / 6.0 - 1.0
    _, reward, terminated, _, info = env.step(np.full(4, hover, np.float32))
    assert info["gates_passed"] == 1 and info["reward_terms"]["gate"] == 10.0
    assert not terminated
    assert reward == pytest.approx(sum(info["reward_terms"].values()))
    # into the annulus of the second gate's collision cylinder
    g2 = env.core.course.gates[1]
    _place(env, g2.position + 0.6 * g2.rotation[:, 1], np.zeros(3))
    _, _, terminated, _, info = env.step(np.full(4, hover, np.float32))
    assert terminated and info["collision"] and info["reward_terms"]["crash"] == -10.0


def test_leaving_the_course_box_terminates():
    env = gym.make("quadrace/Race-v0", start_noise=0.0).unwrapped
    env.reset(seed=0)
    _place(env, env.core.gates.hi + 0.01, np.zeros(3))
    _, _, terminated, _, info = env.step(np.zeros(4, np.float32))
    assert terminated and info["out_of_bounds"] and not info["success"]


def test_race_observation_matches_numpy_reference():
    venv = gym.make_vec("quadrace/Race-v0", num_envs=6)
    venv.reset(seed=1)
    rng = np.random.default_rng(0)
    for _ in range(40):
        obs, *_ = venv.step(rng.uniform(-0.2, 0.3, (6, 4)).astype(np.float32))
    c = venv.core
    y, g = c.sim.y, c.next_gate
    rgt = np.swapaxes(c.rotations[g], 1, 2)
    cols = [np.einsum("nij,nj->ni", rgt, y[:, 0:3] - c.centres[g]),
            np.einsum("nij,nj->ni", rgt, y[:, 3:6]),
            (rgt @ y[:, 6:15].reshape(-1, 3, 3))[:, :, :2].transpose(0, 2, 1).reshape(-1, 6),
            y[:, 15:18]]
    for k in (1, 2):
        gk = np.minimum(g + k, c.n_gates)
        cols += [np.einsum("nij,nj->ni", rgt, c.centres[gk] - c.centres[g]),
                 (rgt @ c.rotations[gk])[:, :, :2].transpose(0, 2, 1).reshape(-1, 6)]
    cols.append(c.prev_action)
    np.testing.assert_allclose(obs, np.concatenate(cols, axis=1).astype(np.float32), atol=1e-6)


def test_compiled_course_events_match_the_course_geometry():
    from quadrace_env.course import Sphere
    from quadrace_env.course_events import CourseMonitor

    course = quadrace_env.load_course("thesis-8.1")
    course = type(course)(course.name, course.start, course.finish, course.gates,
                          (Sphere(np.array([10.0, 1.0, -1.5]), 1.0),))
    rng = np.random.default_rng(3)
    n = 20000
    gate = rng.integers(0, len(course.gates) + 1, n)
    centres = np.array([g.position for g in course.gates] + [course.finish.position])
    p0 = centres[gate] + rng.normal(0.0, 0.8, (n, 3))
    p1 = p0 + rng.normal(0.0, 0.5, (n, 3))
    mon = CourseMonitor(course, n, margin=1.0)
    mon.next_gate[:] = gate
    passed, collision, outside = mon.update(p0, p1)
    expect = np.zeros(n, dtype=bool)
    for k, g in enumerate(course.gates):
        sel = gate == k
        expect[sel] = g.passage(p0[sel], p1[sel])
    np.testing.assert_array_equal(passed, expect)
    assert 50 < passed.sum() < n // 2  # the sample exercises both outcomes
    # a miss: the plane crossed along the passing direction, outside the opening
    miss = np.zeros(n, dtype=bool)
    for k, g in enumerate(course.gates):
        sel = gate == k
        a0, a1 = g.local(p0[sel])[:, 0], g.local(p1[sel])[:, 0]
        miss[sel] = (a0 < 0.0) & (a1 >= 0.0) & ~expect[sel]
    np.testing.assert_array_equal(mon.missed, miss)
    assert miss.sum() > 50
    np.testing.assert_array_equal(mon.next_gate, gate + expect)
    from quadrace_env.course_events import CHORD_STEP

    n_sub = np.maximum(1, np.ceil(np.linalg.norm(p1 - p0, axis=1) / CHORD_STEP)).astype(int)
    expect_hit = np.array([course.in_collision(p0[i] + np.outer(np.arange(1, n_sub[i] + 1)
                                                                / n_sub[i], p1[i] - p0[i])).any()
                           for i in range(n)])
    np.testing.assert_array_equal(collision, expect_hit)
    assert (collision & ~course.in_collision(p1)).sum() > 50  # chords through a wall, ends clear
    assert collision.sum() > 50
    lo, hi = course.bounds(1.0)
    np.testing.assert_array_equal(outside, np.any((p1 < lo) | (p1 > hi), axis=1))


def _rollout_single(env_id, seeds, actions, kwargs):
    """Per seed: a single env stepped with ``actions[:, i]``, autoreset by hand (same step)."""
    out = []
    for i, s in enumerate(seeds):
        env = gym.make(env_id, **kwargs)  # max_episode_steps -> gymnasium's TimeLimit
        obs, _ = env.reset(seed=s)
        rows = []
        for a in actions[:, i]:
            o, r, te, tr, info = env.step(a)
            final = o
            if te or tr:
                o, _ = env.reset()
            rows.append((o, r, te, tr, final))
        out.append(rows)
    return out


@pytest.mark.parametrize("env_id,kwargs", [
    ("quadrace/Race-v0", {"disturbance": "wind", "max_episode_steps": 17,
                          "domain_randomization": {"mass": (0.9, 1.1), "thrust_max": (0.95, 1.0),
                                                   "wind_speed": (3.0, 8.0)}}),
    ("quadrace/Race-v0", {"action_mode": "ctbr", "max_episode_steps": 23}),
    ("quadrace/Race-v0", {"action_mode": "acceleration", "max_episode_steps": 21,
                          "random_start": 0.5, "miss_terminates": True, "target_offset": 1.0,
                          "approach_distance": 2.0}),
    ("quadrace/Track-v0", dict(TRACK, disturbance="wind", max_episode_steps=19,
                               domain_randomization={"mass": (0.9, 1.1)})),
])
def test_batched_equals_single_step_by_step(env_id, kwargs):
    n, steps, seed = 3, 45, 11
    rng = np.random.default_rng(5)
    actions = rng.uniform(-0.2, 0.2, (steps, n, 4)).astype(np.float32)
    if env_id == "quadrace/Race-v0" and kwargs.get("action_mode") != "ctbr":
        actions += np.float32(4.34 * 9.81 / 24.0 - 1.0)  # around hover
    venv = gym.make_vec(env_id, num_envs=n, vectorization_mode="vector_entry_point", **kwargs)
    assert venv.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
    ref = _rollout_single(env_id, [seed + i for i in range(n)], actions, kwargs)
    venv.reset(seed=seed)
    ends = 0
    for k in range(steps):
        obs, rew, te, tr, info = venv.step(actions[k])
        for i in range(n):
            o, r, t_e, t_r, final = ref[i][k]
            # the same arithmetic for a batch of one and of three, in another SIMD layout
            assert_same_arithmetic(obs[i], o)
            assert_same_arithmetic(rew[i], r)
            assert te[i] == t_e and tr[i] == t_r
            if t_e or t_r:
                ends += 1
                assert_same_arithmetic(info["final_obs"][i], final)
                assert info["_final_obs"][i]
    assert ends >= n  # every member went through an autoreset


def test_native_vector_env_matches_gymnasium_sync_vector_env():
    kwargs = {"max_episode_steps": 9, "disturbance": "sine"}
    native = gym.make_vec("quadrace/Race-v0", num_envs=2, vectorization_mode="vector_entry_point",
                          **kwargs)
    sync = SyncVectorEnv([lambda: gym.make("quadrace/Race-v0", **kwargs) for _ in range(2)],
                         autoreset_mode=AutoresetMode.SAME_STEP)
    a_obs, _ = native.reset(seed=3)
    b_obs, _ = sync.reset(seed=3)
    np.testing.assert_array_equal(a_obs, b_obs)
    rng = np.random.default_rng(1)
    for _ in range(20):
        act = (rng.uniform(-0.2, 0.2, (2, 4)) - 0.29).astype(np.float32)
        a, b = native.step(act), sync.step(act)
        for x, y in zip(a[:4], b[:4], strict=True):
            assert_same_arithmetic(x, y)
        if "final_obs" in b[4]:
            for i in np.flatnonzero(b[4]["_final_obs"]):
                assert_same_arithmetic(a[4]["final_obs"][i], b[4]["final_obs"][i])


def test_sb3_adapter_matches_dummy_vec_env():
    kwargs = dict(TRACK, disturbance="wind", max_episode_steps=13)
    adapter = SB3VecEnv(gym.make_vec("quadrace/Track-v0", num_envs=2,
                                     vectorization_mode="vector_entry_point", **kwargs))
    dummy = DummyVecEnv([lambda: gym.make("quadrace/Track-v0", **kwargs) for _ in range(2)])
    adapter.seed(7)
    dummy.seed(7)
    assert_same_arithmetic(adapter.reset(), dummy.reset())
    rng = np.random.default_rng(2)
    for _ in range(30):
        act = rng.uniform(-1, 1, (2, 4)).astype(np.float32)
        a, b = adapter.step(act), dummy.step(act)
        for x, y in zip(a[:3], b[:3], strict=True):
            assert_same_arithmetic(x, y)
        for ia, ib in zip(a[3], b[3], strict=True):
            assert ia["TimeLimit.truncated"] == ib["TimeLimit.truncated"]
            if "terminal_observation" in ib:
                assert_same_arithmetic(ia["terminal_observation"], ib["terminal_observation"])
            assert_same_arithmetic(ia["position_error"], ib["position_error"])


def _same_info(a, b):
    assert a.keys() == b.keys()
    for k in a:
        if isinstance(a[k], dict):
            _same_info(a[k], b[k])
        else:
            assert type(a[k]) is type(b[k]), k
            assert_same_arithmetic(np.asarray(a[k]), np.asarray(b[k]))


@pytest.mark.parametrize("env_id", ["quadrace/Race-v0", "quadrace/Track-v0"])
def test_column_wise_member_infos_equal_the_per_member_ones(env_id):
    # the SB3 adapter builds every env's info a column at a time (base.member_infos): the same
    # dicts, masked keys left out, nested reward terms included, as member_info per env
    from quadrace_env.envs.base import member_info, member_infos

    kw = dict(TRACK, disturbance="wind") if "Track" in env_id else {}
    env = gym.make_vec(env_id, num_envs=24, vectorization_mode="vector_entry_point",
                       max_episode_steps=9, **kw)
    env.reset(seed=3)
    rng = np.random.default_rng(0)
    masked = 0
    for _ in range(12):
        _, _, _, _, info = env.step(rng.uniform(-1, 1, (24, 4)).astype(np.float32))
        rows = member_infos(info, 24)
        for i in range(24):
            _same_info(rows[i], member_info(info, i))
        masked += sum(len(r) < len(rows[0]) for r in rows) + ("_final_info" in info)
    assert masked  # masked-out keys occurred


@pytest.mark.parametrize("base,controller", [("leso", LESOController), ("se3", SE3Controller)])
@pytest.mark.parametrize("dist", ["sine", "wind"])
def test_zero_residual_reproduces_the_closed_loop_simulation(base, controller, dist):
    env = gym.make("quadrace/Track-v0", base_controller=base, disturbance=dist, **TRACK).unwrapped
    env.reset(seed=4)
    core = env.core
    disturbance = Sinusoid() if dist == "sine" else BankedWind(5.0)
    log = simulate(core.reference, controller(core.vehicle), vehicle=core.vehicle,
                   disturbance=disturbance, rng=np.random.default_rng(4), batch_shape=(1,))
    for k in range(1, len(log.t)):
        _, _, terminated, _, info = env.step(np.zeros(4, np.float32))
        assert not terminated
        np.testing.assert_array_equal(env.state.pos, log.pos[k, 0])
        np.testing.assert_array_equal(env.state.rot, log.rot[k, 0])
    assert info["position_error"] < 0.1


def test_track_reward_terms_and_residual_effect():
    env = gym.make("quadrace/Track-v0", disturbance="none", **TRACK).unwrapped
    env.reset(seed=0)
    _, reward, _, _, info = env.step(np.ones(4, np.float32))
    terms = info["reward_terms"]
    assert reward == pytest.approx(sum(terms.values()))
    assert terms["effort"] == pytest.approx(-0.01 * 4)
    # +1 collective residual (2 N up along -b3) for 50 ms pushes the vehicle up (NED -z)
    env.reset(seed=0)
    base = gym.make("quadrace/Track-v0", disturbance="none", **TRACK).unwrapped
    base.reset(seed=0)
    for _ in range(5):
        env.step(np.array([1.0, 0.0, 0.0, 0.0], np.float32))
        base.step(np.zeros(4, np.float32))
    assert env.state.pos[2] < base.state.pos[2] - 1e-4


def test_same_seed_same_rollout_different_seed_differs():
    def run(seed):
        env = gym.make("quadrace/Race-v0", disturbance="wind",
                       domain_randomization={"mass": (0.8, 1.2)})
        obs, _ = env.reset(seed=seed)
        out = [obs]
        for _ in range(30):
            out.append(env.step(np.full(4, -0.29, np.float32))[0])
        return np.array(out)

    np.testing.assert_array_equal(run(1), run(1))
    assert np.abs(run(1) - run(2)).max() > 1e-3


@pytest.mark.parametrize("env_id,kwargs", [
    ("quadrace/Race-v0", {}),
    ("quadrace/Race-v0", {"action_mode": "ctbr"}),
    ("quadrace/Track-v0", dict(TRACK, disturbance="wind")),
])
def test_sb3_ppo_learns_for_a_few_thousand_steps(env_id, kwargs):
    from stable_baselines3 import PPO

    from quadrace_env.envs.sb3 import make_sb3_vec_env

    venv = make_sb3_vec_env(env_id, num_envs=4, seed=0, **kwargs)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model = PPO("MlpPolicy", venv, n_steps=256, batch_size=256, n_epochs=2, seed=0,
                    device="cpu", verbose=0)
        model.learn(total_timesteps=2048)
    assert model.num_timesteps >= 2048
    assert [str(w.message) for w in caught if "stable_baselines3" in str(w.filename)] == []
    action, _ = model.predict(venv.reset(), deterministic=True)
    assert action.shape == (4, 4) and np.all(np.abs(action) <= 1.0)


def test_human_render_mode_runs_headless():
    env = gym.make("quadrace/Race-v0", render_mode="human")
    env.reset(seed=0)
    for _ in range(2):
        env.step(np.zeros(4, np.float32))
    assert env.render() is None
    env.close()


def test_wind_speed_range_may_start_in_still_air():
    wind = BankedWind(5.0, speed_range=(0.0, 8.0), bank_size=2)
    wind.reset(np.random.default_rng(0), (64,))
    assert wind.scale.min() >= 0.0 and wind.scale.max() <= 1.6
    wind.scale[0] = 0.0  # a member drawn at 0 m/s flies in still air
    v = wind.wind_velocity(3.0, np.zeros((64, 3)))
    assert np.all(v[0] == 0.0) and np.any(v[1:] != 0.0)
    for bad in ((0.0, 0.0), (-1.0, 8.0)):
        with pytest.raises(ValueError, match=r"speed_range must be 0 <= lo <= hi, hi > 0"):
            BankedWind(5.0, speed_range=bad)
    env = gym.make_vec("quadrace/Track-v0", num_envs=32, disturbance="wind",
                       domain_randomization={"wind_speed": (0.0, 8.0)})
    env.reset(seed=0)
    speeds = env.core.sim.disturbance.scale * env.core.sim.disturbance.mean_speed
    assert speeds.min() < 1.0 and speeds.max() > 7.0 and np.all((speeds >= 0) & (speeds <= 8))
    env.close()
    with pytest.raises(ValueError, match=r"\['mass'\] must satisfy 0 < low <= high"):
        gym.make_vec("quadrace/Track-v0", num_envs=2, domain_randomization={"mass": (0.0, 1.0)})
    with pytest.raises(ValueError, match=r"\['wind_speed'\] must satisfy 0 <= low <= high, high"):
        gym.make_vec("quadrace/Track-v0", num_envs=2, disturbance="wind",
                     domain_randomization={"wind_speed": (0.0, 0.0)})


@pytest.mark.parametrize("course", [{}, {"course": "random", "course_seeds": (0, 40)}],
                         ids=["thesis-8.1", "random"])
def test_set_funnel_equals_an_env_made_with_that_funnel(course):
    kw = {"num_envs": 3, "action_mode": "acceleration", "random_start": 0.5, **course}
    short = gym.make_vec("quadrace/Race-v0", approach_distance=3.0, approach_radius=1.5, **kw)
    long = gym.make_vec("quadrace/Race-v0", approach_distance=8.0, approach_radius=3.0, **kw)
    short.reset(seed=4)
    long.reset(seed=4)
    rng = np.random.default_rng(0)
    for _ in range(5):  # fly a little first: the change re-measures the distance to go
        a = rng.uniform(-1, 1, (3, 4)).astype(np.float32)
        short.step(a)
        long.step(a)
    short.set_funnel(8.0, 3.0)
    assert np.array_equal(short.core.approach_points, long.core.approach_points)
    assert np.array_equal(short.core.prev_dist, long.core.prev_dist)
    for _ in range(200):  # with resets (and, on random courses, new courses) on the way
        a = rng.uniform(-1, 1, (3, 4)).astype(np.float32)
        _, r_short, *_ = short.step(a)
        _, r_long, *_ = long.step(a)
        assert np.array_equal(r_short, r_long)
    with pytest.raises(ValueError, match="approach_radius"):
        short.set_funnel(8.0, 0.0)
    short.close()
    long.close()
