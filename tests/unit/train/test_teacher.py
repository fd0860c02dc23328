"""Teachers and distillation (train.teacher): the planner-path teacher and DAgger."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest

import quadrace_env  # noqa: F401
from planners.references import load_reference_file, shipped_reference_path
from train.teacher import PathTeacher, distill, make_teacher

RACE = {"course": "thesis-8.1", "action_mode": "ctbr", "control_hz": 50.0}


def _fly(env, teacher, steps: int):
    """Teacher-flown episodes of every member; ``(success, lap_time, gates)`` per member."""
    n = env.num_envs
    obs, _ = env.reset(seed=list(range(n)))
    done = np.zeros(n, dtype=bool)
    success, lap, gates = np.zeros(n, bool), np.full(n, np.nan), np.zeros(n, int)
    for _ in range(steps):
        obs, _, term, trunc, info = env.step(teacher(obs, env.core))
        end = (term | trunc) & ~done
        for i in np.flatnonzero(end):
            fin = info["final_info"]
            success[i], gates[i] = fin["success"][i], fin["gates_passed"][i]
            if fin["success"][i]:
                lap[i] = fin["lap_time"][i]
        done |= end
        if done.all():
            break
    return success, lap, gates


def test_path_teacher_flies_the_planned_path_from_the_state_alone():
    env = gym.make_vec("quadrace/Race-v0", num_envs=4, vectorization_mode="vector_entry_point",
                       episode_seconds=20.0, **RACE)
    teacher = PathTeacher(env.core)
    success, lap, gates = _fly(env, teacher, env.core.max_steps)
    assert success.all() and (gates == 5).all()
    # the teacher flies the shipped reference, which is within the thesis's Table 8.2 lap;
    # the lookahead runs ahead of the plan's clock: a little faster than its lap
    plan = teacher.ref.duration
    shipped = load_reference_file(shipped_reference_path("thesis-8.1", "standard", "fixed"))
    assert plan == shipped.duration <= 15.18
    assert np.all(lap < plan) and np.all(lap > 0.8 * plan)
    # no clock: the action depends on the state and the next gate only
    env.reset(seed=[0, 1, 2, 3])
    a = teacher(None, env.core)
    env.core.sim.time[:] += 7.0
    np.testing.assert_array_equal(teacher(None, env.core), a)
    # the nearest sample is searched on the leg to the next gate only
    t = teacher.target_times(np.tile(env.core.centres[1], (2, 1)), np.zeros((2, 3)),
                             np.array([1, 2]))
    g = teacher.ref.gate_times
    assert abs(t[0] - teacher.start_lead - teacher.lookahead - g[1]) < 0.05
    assert abs(t[1] - teacher.start_lead - teacher.lookahead - g[1]) < 0.05


def test_teacher_errors_name_the_field():
    env = gym.make_vec("quadrace/Race-v0", num_envs=1, vectorization_mode="vector_entry_point",
                       course="thesis-8.1", action_mode="acceleration")
    with pytest.raises(ValueError, match="action_mode = 'ctbr'"):
        PathTeacher(env.core)
    ctbr = gym.make_vec("quadrace/Race-v0", num_envs=1, vectorization_mode="vector_entry_point",
                        **RACE)
    with pytest.raises(ValueError, match="kx must be a positive"):
        PathTeacher(ctbr.core, kx=-1.0)
    with pytest.raises(ValueError, match="lookahead must be >= 0"):
        PathTeacher(ctbr.core, lookahead=float("nan"))
    with pytest.raises(ValueError, match="allowed: headroom_gain, planner_path"):
        make_teacher({"kind": "oracle"}, RACE, ctbr.core)
    with pytest.raises(ValueError, match="needs the env's core"):
        make_teacher({"kind": "planner_path"}, RACE)


def _model(seed: int):
    from stable_baselines3 import PPO

    from quadrace_env.envs.sb3 import make_sb3_vec_env

    venv = make_sb3_vec_env("quadrace/Race-v0", num_envs=2, seed=seed, episode_seconds=0.5,
                            **RACE)
    return PPO("MlpPolicy", venv, n_steps=16, batch_size=32, seed=seed, device="cpu",
               policy_kwargs={"net_arch": [32, 32]}), venv


def test_dagger_rounds_add_policy_flown_states_labelled_by_the_teacher():
    kw = dict(env_id="quadrace/Race-v0", env_kwargs=dict(RACE, episode_seconds=0.5),
              num_envs=2, seed=3, episodes=1, epochs=3, noise=0.01, progress=False)
    model, venv = _model(3)
    out = distill(model, venv, PathTeacher, dagger_rounds=2, dagger_mix=0.5, **kw)
    rounds = out["rounds"]
    assert [r["actor"] for r in rounds] == ["teacher", "policy", "policy"]
    assert [r["teacher_share"] for r in rounds] == [1.0, 0.5, 0.25]
    assert [r["samples"] for r in rounds] == [50, 100, 150]  # 25 steps x 2 members a round
    assert out["samples"] == 150 and out["final_mse"] == rounds[-1]["mse"]
    # the same seed gives the same policy
    again, venv2 = _model(3)
    distill(again, venv2, PathTeacher, dagger_rounds=2, dagger_mix=0.5, **kw)
    for p, q in zip(model.policy.parameters(), again.policy.parameters(), strict=True):
        np.testing.assert_array_equal(p.detach().numpy(), q.detach().numpy())
    with pytest.raises(ValueError, match="dagger_mix must be in"):
        distill(model, venv, PathTeacher, dagger_rounds=1, dagger_mix=1.0, **kw)


def test_headroom_teacher_distils_through_the_same_path():
    from stable_baselines3 import PPO

    from quadrace_env.envs.sb3 import make_sb3_vec_env

    kw = {"course": "thesis-8.1", "residual_mode": "force", "disturbance": "wind",
          "max_episode_steps": 20}
    venv = make_sb3_vec_env("quadrace/Track-v0", num_envs=2, seed=0, **kw)
    model = PPO("MlpPolicy", venv, n_steps=16, batch_size=32, seed=0, device="cpu",
                policy_kwargs={"net_arch": [32, 32]})
    spec = {"kind": "headroom_gain", "kp": 10.0, "kd": 4.0}
    out = distill(model, venv, lambda core: make_teacher(spec, kw, core), env_id="quadrace/Track-v0",
                  env_kwargs=kw, num_envs=2, seed=0, episodes=1, epochs=300, noise=0.0,
                  progress=False)
    assert [r["actor"] for r in out["rounds"]] == ["teacher"] and out["samples"] == 40
    assert out["final_mse"] < 1e-4  # the teacher's labels are fitted
    assert out["rounds"][0]["crash_rate"] == 0.0


def test_a_race_fit_distils_the_path_teacher_and_keeps_its_obs_statistics(tmp_path):
    from train.config import TrainConfig
    from train.fit import RunError, fit, load_run

    cfg = TrainConfig(
        env="quadrace/Race-v0", timesteps=64, num_envs=2, checkpoint_every=64, eval_every=64,
        eval_seeds=(900, 901), env_kwargs=dict(RACE, episode_seconds=0.5),
        algo_kwargs={"n_steps": 32, "batch_size": 32, "n_epochs": 1,
                     "policy_kwargs": {"net_arch": [16]}},
        teacher={"kind": "planner_path", "episodes": 1, "epochs": 1, "dagger_rounds": 1,
                 "dagger_mix": 0.5, "freeze_obs_stats": True})
    fit(cfg, tmp_path / "r", progress_bar=False)
    rounds = json.loads((tmp_path / "r" / "distill.json").read_text())["behaviour_cloning"]
    assert [r["actor"] for r in rounds["rounds"]] == ["teacher", "policy"]
    _, _, vn_best = load_run(tmp_path / "r", which="best")  # the distilled policy, step 0
    _, model, vn_final = load_run(tmp_path / "r", which="final")
    assert model.num_timesteps == 64
    np.testing.assert_array_equal(vn_best.obs_rms.mean, vn_final.obs_rms.mean)
    np.testing.assert_array_equal(vn_best.obs_rms.var, vn_final.obs_rms.var)
    assert vn_final.obs_rms.count == pytest.approx(50, abs=1e-3)  # the teacher's 50 states
    with pytest.raises(RunError, match="freeze_obs_stats"):
        fit(cfg.with_overrides(teacher={"kind": "planner_path", "freeze_obs_stats": "yes"}),
            tmp_path / "bad", progress_bar=False)
