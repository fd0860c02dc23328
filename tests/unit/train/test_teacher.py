"""Teachers and distillation (train.teacher): the planner-path teachers and DAgger."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest

import quadrace_env  # noqa: F401
from planners.references import load_reference_file, shipped_reference_path
from train.teacher import LesoPathTeacher, PathTeacher, distill, make_teacher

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
    with pytest.raises(ValueError, match="allowed: headroom_gain, planner_path, planner_leso"):
        make_teacher({"kind": "oracle"}, RACE, ctbr.core)
    with pytest.raises(ValueError, match="planner_path teacher needs the env's core"):
        make_teacher({"kind": "planner_path"}, RACE)
    with pytest.raises(ValueError, match="action_mode = 'rotor_thrusts'"):
        make_teacher({"kind": "planner_leso"}, RACE, ctbr.core)
    thrusts = gym.make_vec("quadrace/Race-v0", num_envs=1, vectorization_mode="vector_entry_point",
                           course="thesis-8.1")
    with pytest.raises(ValueError, match="look must be an integer >= 0"):
        LesoPathTeacher(thrusts.core, look=-1)
    with pytest.raises(ValueError, match="search must be an integer >= 1"):
        LesoPathTeacher(thrusts.core, search=0.5)


def test_leso_teacher_flies_the_planned_path_and_restarts_with_its_members():
    env = gym.make_vec("quadrace/Race-v0", num_envs=2, vectorization_mode="vector_entry_point",
                       course="thesis-8.1", episode_seconds=20.0)
    teacher = make_teacher({"kind": "planner_leso", "look": 3}, {}, env.core)
    assert isinstance(teacher, LesoPathTeacher)
    success, lap, gates = _fly(env, teacher, env.core.max_steps)
    assert success.all() and (gates == 5).all()
    # the lookahead runs ahead of the plan's clock: a little faster than its lap
    plan = teacher.n_ref * teacher.dt
    assert np.all(lap < plan) and np.all(lap > 0.8 * plan)
    # no step in between: the same command (the observer advances only over a flown step)
    obs, _ = env.reset(seed=[7, 8])
    a = teacher(obs, env.core)
    np.testing.assert_array_equal(teacher(obs, env.core), a)
    # a reset member starts afresh: the command of a new teacher at the same start
    for _ in range(20):
        obs, *_ = env.step(teacher(obs, env.core))
    obs, _ = env.reset(seed=[7, 8])
    fresh = LesoPathTeacher(env.core)
    np.testing.assert_array_equal(teacher(obs, env.core), fresh(obs, env.core))


def test_leso_teacher_finds_a_mid_course_start_on_its_leg_of_the_path():
    """A member started behind a later gate tracks its own part of the path, not the start."""
    env = gym.make_vec("quadrace/Race-v0", num_envs=4, vectorization_mode="vector_entry_point",
                       course="thesis-8.1", random_start=1.0)
    teacher = LesoPathTeacher(env.core)
    obs, _ = env.reset(seed=[0, 1, 2, 3])
    teacher(obs, env.core)
    pos, gate = env.core.sim.state.pos, env.core.next_gate
    assert (gate > 0).all()  # every member starts mid-course
    # the nearest sample lies on the leg to the member's next gate, close to the member
    t = teacher.leg.t[teacher.k]
    assert np.all((t >= teacher.leg.lo[gate]) & (t <= teacher.leg.hi[gate]))
    near = np.linalg.norm(teacher.points.pos[teacher.k] - pos, axis=1)
    from_start = np.linalg.norm(teacher.points.pos[:teacher.search + 1][None] - pos[:, None],
                                axis=-1).min(axis=1)  # the old search, from sample 0
    assert np.all(near < 1.5) and np.all(near < 0.25 * from_start)


def test_path_teachers_refuse_a_random_course():
    for kind, mode in (("planner_path", "ctbr"), ("planner_leso", "rotor_thrusts")):
        env = gym.make_vec("quadrace/Race-v0", num_envs=2,
                           vectorization_mode="vector_entry_point", course="random",
                           action_mode=mode)
        with pytest.raises(ValueError, match=f"the {kind} teacher follows one planned path, "
                                             "but course='random'"):
            make_teacher({"kind": kind}, {}, env.core)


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


def test_distill_keeps_the_newest_states_and_reports_every_round():
    kw = dict(env_id="quadrace/Race-v0", env_kwargs=dict(RACE, episode_seconds=0.5),
              num_envs=2, seed=3, episodes=1, noise=0.0, progress=False)
    model, venv = _model(3)
    seen = []

    def weights():
        return [q.detach().clone() for q in model.policy.parameters()]

    def on_round(r: int, row: dict) -> None:  # after round r's fit: the policy of that round
        seen.append((r, row, weights()))

    before = weights()

    out = distill(model, venv, PathTeacher, dagger_rounds=2, dagger_mix=0.5,
                  epochs=[np.int64(2), 0], batch_size=np.int64(16), max_samples=80,
                  on_round=on_round, **kw)  # numpy integers are integers
    assert [r for r, *_ in seen] == [0, 1, 2] and [row for _, row, _ in seen] == out["rounds"]
    assert [r["samples"] for r in out["rounds"]] == [50, 80, 80]  # 50 a round, the newest 80
    # a round of 0 epochs fits nothing: no error to report
    mse = [r["mse"] for r in out["rounds"]]
    assert np.isfinite(mse[0]) and np.isnan(mse[1:]).all() and np.isnan(out["final_mse"])
    # epochs [2, 0]: round 0 fits twice, the later rounds (the last entry) not at all
    assert any((a != b).any() for a, b in zip(before, seen[0][2], strict=True))
    for _, _, later in seen[1:]:
        assert all((a == b).all() for a, b in zip(seen[0][2], later, strict=True))
    for bad, match in (({"epochs": []}, "epochs must be an integer >= 0 or a list"),
                       ({"epochs": 1.5}, "epochs must be"), ({"epochs": True}, "epochs must be"),
                       ({"epochs": [2, False]}, "epochs must be"), ({"batch_size": 0}, "batch_size"),
                       ({"batch_size": True}, "batch_size"), ({"dagger_rounds": True}, "dagger_rounds"),
                       ({"max_samples": 0}, "max_samples must be an integer >= 1")):
        with pytest.raises(ValueError, match=match):
            distill(model, venv, PathTeacher, **bad, **kw)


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


def test_the_race_dagger_study_runs_through_distill_and_writes_its_outputs(tmp_path, monkeypatch,
                                                                           capsys):
    """``studies/race_dagger.py`` is distill with the LESO teacher: two tiny iterations."""
    import torch

    import studies.race_dagger as study
    from train.episodes import SB3Policy

    calls = []

    def spy(model, venv, build_teacher, **kw):
        calls.append((model, venv, kw))
        return distill(model, venv, build_teacher, **kw)

    monkeypatch.setattr(study, "distill", spy)
    monkeypatch.setitem(study.ENV_KWARGS, "episode_seconds", 0.3)  # 30 steps a member
    out = tmp_path / "dagger"
    study.main(["--iterations", "2", "--envs", "2", "--look", "2", "--out", str(out)])
    (model, venv, kw), = calls
    assert kw["dagger_rounds"] == 1 and kw["env_kwargs"]["action_mode"] == "rotor_thrusts"
    rows = json.loads((out / "metrics.json").read_text())["rows"]
    assert [r["iteration"] for r in rows] == [0, 1] and [r["samples"] for r in rows] == [60, 120]
    assert [r["rollout"]["actor"] for r in rows] == ["teacher", "policy"]
    assert [r["rollout"]["teacher_share"] for r in rows] == [1.0, 0.5]
    printed = capsys.readouterr().out
    assert printed.count('"iteration"') == 2 and f"saved {out / 'metrics.json'}" in printed
    # policy.pt is the final policy: net(clip((obs - mu) / sd)) is the model's mean action
    saved = torch.load(out / "policy.pt", weights_only=True)
    net = torch.nn.Sequential(torch.nn.Linear(37, 256), torch.nn.Tanh(), torch.nn.Linear(256, 256),
                              torch.nn.Tanh(), torch.nn.Linear(256, 4))
    net.load_state_dict(saved["state_dict"])
    obs = np.random.default_rng(0).normal(size=(5, 37)).astype(np.float32)
    x = torch.clamp((torch.as_tensor(obs) - saved["mu"]) / saved["sd"], -saved["clip_obs"],
                    saved["clip_obs"])
    with torch.no_grad():
        mine = np.clip(net(x).numpy(), -1.0, 1.0)
    np.testing.assert_allclose(mine, SB3Policy(model, venv)(obs), atol=1e-5)


def test_the_residual_headroom_study_measures_shares_and_ratios(tmp_path, capsys):
    import studies.residual_headroom as study

    row = study.course_row("thesis-8.1", {"course": "thesis-8.1"}, 5.0, 2)
    for key in ("collective_at_least_1.0", "collective_at_least_1.08"):
        assert 0.0 <= row[key] <= 1.0
    assert row["collective_at_least_1.08"] <= row["collective_at_least_1.0"]
    assert len(row["teachers"]) == len(study.TEACHERS)
    shipped = row["teachers"][0]
    assert shipped["rms_m"] < row["leso_rms_m"]  # the shipped teacher helps on its own course
    assert shipped["vs_leso"] == pytest.approx(shipped["rms_m"] / row["leso_rms_m"])
    assert "x LESO" in capsys.readouterr().out
    assert study.main(["--course-seeds", "5-1", "--out", str(tmp_path / "h.json")]) == 1
    assert "--course-seeds '5-1': give FIRST-LAST" in capsys.readouterr().err
    assert not (tmp_path / "h.json").exists()


def test_the_residual_headroom_study_refuses_to_resume_other_settings(tmp_path, capsys):
    import json

    import studies.residual_headroom as study

    out = tmp_path / "h.json"
    out.write_text(json.dumps({"settings": {"wind": 5.0, "episodes": 10, "seed": 2000,
                                            "course_seeds": [0, 9]}, "rows": []}))
    assert study.main(["--wind", "3", "--resume", "--out", str(out)]) == 1
    assert "resume with those options, or --overwrite" in capsys.readouterr().err
    # references planned with headroom are other settings too
    assert study.main(["--plan-thrust-limit", "11.4", "--resume", "--out", str(out)]) == 1
    assert "'plan_thrust_limit': 11.4}: resume with those options" in capsys.readouterr().err


def test_the_residual_headroom_study_plans_with_the_rotor_limit_it_is_given(tmp_path, capsys,
                                                                            monkeypatch):
    import studies.residual_headroom as study

    flown = []
    monkeypatch.setattr(study, "course_row", lambda name, kw, *a: flown.append(kw) or {
        "course": name})
    out = tmp_path / "h.json"
    assert study.main(["--plan-thrust-limit", "11.4", "--out", str(out)]) == 0
    assert [kw["plan_options"] for kw in flown] == [{"thrust_max": 11.4}] * 2
    assert [kw["course"] for kw in flown] == ["thesis-8.1", "random"]
    # a limit the vehicle cannot hover with is named before anything flies
    assert study.main(["--plan-thrust-limit", "10", "--overwrite", "--out", str(out)]) == 1
    assert "--plan-thrust-limit 10 N: give a rotor limit above the hover thrust" in \
        capsys.readouterr().err
