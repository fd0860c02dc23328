"""Hostile values at run time in the envs: a non-finite value ends only its member with
info["error"], and an ended single env refuses to step until reset (Gymnasium's
convention) (see tests/integration/test_hostile.py)."""

from __future__ import annotations

import re

import gymnasium as gym
import numpy as np
import pytest

import quadrace_env  # noqa: F401  (registers the ids)
from quadrace_env.envs.base import ResetNeededError


# ------------------------------------------------------------------------------------------
# non-finite values at run time: the member ends with info["error"], nothing NaN comes out
# ------------------------------------------------------------------------------------------
def _set_state(col: int, value: float):
    def inject(core, i, mp):
        core.sim.y[i, col] = value
    return inject


def _bad_disturbance(which: str):
    def inject(core, i, mp):
        dist = core.sim.disturbance
        original = getattr(dist, which)

        def bad(t, s):
            out = original(t, s)
            out = np.array(np.broadcast_to(0.0 if out is None else out, (core.num, 3)))
            out[i] = np.nan
            return out

        mp.setattr(dist, which, bad)
    return inject


def _bad_rotor_command(core, i, mp):
    """A controller gone NaN: member ``i``'s rotor command (held or per physics step)."""
    original = core.sim.advance

    def poison(t):
        t = np.array(t, dtype=float)
        t[i] = np.nan
        return t

    def advance(thrusts):
        if callable(thrusts):
            return original(lambda s: poison(thrusts(s)))
        return original(poison(thrusts))

    mp.setattr(core.sim, "advance", advance)


def _bad_observation(column: int):
    def inject(core, i, mp):
        original = core.observe
        calls = []

        def observe():
            obs = original()
            if not calls:  # once: the step's observation, not the next start's
                obs[i, column] = np.nan
                calls.append(1)
            return obs

        mp.setattr(core, "observe", observe)
    return inject


def _infinite_weight(key: str):
    def inject(core, i, mp):
        mp.setitem(core.reward.weights, key, np.inf)
    return inject


RACE = ("quadrace/Race-v0", {})
TRACK = ("quadrace/Track-v0", {"course": "thesis-6.2", "disturbance": "sine"})
# (name, (env id, kwargs), injection, member only (else every member), regex of info["error"])
FAULT_CASES = [
    ("race-nan-velocity", RACE, _set_state(3, np.nan), True,
     r"^non-finite state \(velocity\); non-finite observation \(velocity_in_gate\)"),
    ("race-inf-position", RACE, _set_state(0, np.inf), True,
     r"^non-finite state \(position\); non-finite observation \(position_in_gate\)"),
    ("race-nan-body-rates", RACE, _set_state(16, np.nan), True,
     r"^non-finite state \(body_rates\); non-finite observation \(body_rates\); non-finite "
     r"reward \(rate\)$"),
    ("track-nan-attitude", TRACK, _set_state(7, np.nan), True,
     r"non-finite state \(attitude\); non-finite observation \(.*attitude_error"),
    ("race-nan-disturbance-force", RACE, _bad_disturbance("force"), True,
     r"^non-finite disturbance force$"),
    ("track-nan-disturbance-moment", TRACK, _bad_disturbance("moment"), True,
     r"^non-finite disturbance moment"),
    ("race-nan-rotor-command", RACE, _bad_rotor_command, True, r"^non-finite rotor command$"),
    ("race-ctbr-nan-rotor-command", ("quadrace/Race-v0", {"action_mode": "ctbr"}),
     _bad_rotor_command, True, r"^non-finite rotor command$"),
    ("track-nan-rotor-command", TRACK, _bad_rotor_command, True, r"^non-finite rotor command"),
    ("race-nan-observation", RACE, _bad_observation(16), True,
     r"^non-finite observation \(gate1_position\)$"),
    ("track-nan-observation", TRACK, _bad_observation(23), True,
     r"^non-finite observation \(disturbance_estimate\)$"),
    ("race-infinite-reward", RACE, _infinite_weight("rate"), False,
     r"^non-finite reward \(rate\)$"),
    ("track-infinite-reward", TRACK, _infinite_weight("position"), False,
     r"^non-finite reward \(position\)$"),
    # finite, but past the observation space's bounds (1e3 m/s; Track 2e3 m/s): ended too
    ("race-velocity-beyond-the-space", RACE, _set_state(3, 5e3), True,
     r"^observation outside the observation space \(velocity_in_gate"),
    ("track-velocity-beyond-the-space", TRACK, _set_state(3, 5e3), True,
     r"^observation outside the observation space \(.*velocity"),
]


def _check_finite_outputs(obs, reward, space):
    assert np.all(np.isfinite(obs)) and np.all(np.isfinite(reward))
    assert np.all(obs >= space.low) and np.all(obs <= space.high)


# an infinite reward weight (the constructor refuses one; injected) times zero warns in numpy
NO_INF_TIMES_ZERO_WARNING = pytest.mark.filterwarnings(
    "ignore:invalid value encountered in multiply:RuntimeWarning")


@NO_INF_TIMES_ZERO_WARNING
@pytest.mark.parametrize("name, env, inject, member_only, message", FAULT_CASES,
                         ids=[c[0] for c in FAULT_CASES])
def test_a_non_finite_value_ends_the_episode_with_an_error(name, env, inject, member_only,
                                                           message, monkeypatch):
    env_id, kwargs = env
    single = gym.make(env_id, **kwargs)
    obs, _ = single.reset(seed=0)
    inject(single.unwrapped.core, 0, monkeypatch)
    obs, reward, terminated, truncated, info = single.step(np.zeros(4, np.float32))
    assert terminated and not truncated
    assert re.search(message, info["error"]), info["error"]
    _check_finite_outputs(obs, reward, single.observation_space)
    assert single.observation_space.contains(obs)
    assert all(np.isfinite(v) for v in info["reward_terms"].values())  # the terms sum to it
    assert reward == pytest.approx(sum(info["reward_terms"].values()))
    with pytest.raises(ResetNeededError):  # the episode is over
        single.step(np.zeros(4, np.float32))


@NO_INF_TIMES_ZERO_WARNING
@pytest.mark.parametrize("name, env, inject, member_only, message", FAULT_CASES,
                         ids=[c[0] for c in FAULT_CASES])
def test_a_non_finite_value_ends_only_that_vector_member(name, env, inject, member_only,
                                                         message, monkeypatch):
    env_id, kwargs = env
    venv = gym.make_vec(env_id, num_envs=3, vectorization_mode="vector_entry_point", **kwargs)
    venv.reset(seed=0)
    inject(venv.unwrapped.core, 1, monkeypatch)
    obs, reward, terminated, truncated, info = venv.step(np.zeros((3, 4), np.float32))
    expected = np.array([not member_only, True, not member_only])
    np.testing.assert_array_equal(terminated, expected)
    assert not truncated.any()
    np.testing.assert_array_equal(info["_error"], expected)
    final = info["final_info"]
    assert re.search(message, final["error"][1]), final["error"][1]
    assert final["error"][0] == ("" if member_only else final["error"][1])
    _check_finite_outputs(obs, reward, venv.single_observation_space)  # the new starts
    _check_finite_outputs(info["final_obs"], reward, venv.single_observation_space)
    monkeypatch.undo()
    obs, reward, terminated, truncated, info = venv.step(np.zeros((3, 4), np.float32))
    assert not terminated.any() and "error" not in info  # the reset member flies on


@pytest.mark.parametrize("num_envs", [None, 3], ids=["single", "vector"])
def test_a_non_finite_start_is_refused_not_returned(num_envs, monkeypatch):
    env = (gym.make("quadrace/Race-v0") if num_envs is None else
           gym.make_vec("quadrace/Race-v0", num_envs=num_envs))
    core = env.unwrapped.core
    member = 0 if num_envs is None else 2
    original = core.observe

    def observe():
        obs = original()
        obs[member, 25] = np.inf
        return obs

    monkeypatch.setattr(core, "observe", observe)
    with pytest.raises(RuntimeError, match=rf"the start observation of member\(s\) \[{member}\] "
                                           r"is not finite \(gate2_position\)"):
        env.reset(seed=0)


# ------------------------------------------------------------------------------------------
# Gymnasium's convention: an ended single env raises on step until reset
# ------------------------------------------------------------------------------------------
def _leave_the_box(env):
    env.unwrapped.core.sim.y[0, 0] = env.unwrapped.core.gates.hi[0] + 1.0


@pytest.mark.parametrize("env_id, kwargs", [RACE, TRACK], ids=["race", "track"])
@pytest.mark.parametrize("end", ["terminated", "truncated"])
def test_stepping_an_ended_single_env_raises_until_reset(env_id, kwargs, end):
    env = gym.make(env_id, **kwargs, episode_seconds=0.02)  # truncated after 2 steps
    cls = type(env.unwrapped).__name__
    for _ in range(2):  # the same after a reset
        env.reset(seed=0)
        if end == "terminated":
            _leave_the_box(env)
        done, steps = False, 0
        while not done:
            _, _, terminated, truncated, info = env.step(np.zeros(4, np.float32))
            done, steps = terminated or truncated, steps + 1
        assert (terminated, truncated) == (end == "terminated", end == "truncated")
        how = "terminated" if end == "terminated" else "was truncated"
        for _ in range(2):  # it stays refused, and nothing is simulated meanwhile
            with pytest.raises(ResetNeededError, match=rf"{cls}\.step\(\): the episode {how} "
                               rf"at step {steps}; call reset\(\) before stepping again"):
                env.step(np.zeros(4, np.float32))
        assert int(env.unwrapped.core.sim.steps[0]) == steps
    assert issubclass(ResetNeededError, gym.error.ResetNeeded)
    assert issubclass(ResetNeededError, RuntimeError)


def test_an_env_never_reset_refuses_to_step():
    from quadrace_env.envs.race import RaceEnv

    with pytest.raises(ResetNeededError, match=r"RaceEnv\.step\(\): the environment was never "
                                               r"reset; call reset\(\)"):
        RaceEnv().step(np.zeros(4, np.float32))


def test_vector_envs_still_autoreset_ended_members():
    venv = gym.make_vec("quadrace/Race-v0", num_envs=2, episode_seconds=0.02)
    venv.reset(seed=0)
    ends = 0
    for _ in range(7):
        _, _, terminated, truncated, _ = venv.step(np.zeros((2, 4), np.float32))
        ends += int((terminated | truncated).sum())
    assert ends == 6  # every member, every 2 steps (the 7th step is a new episode's first)


