"""The training layer: fit / evaluate / resume on CI-sized runs."""

from __future__ import annotations

import json
import re
import shutil

import numpy as np
import pytest

import train.fit as fit_module
from planners.references import load_reference_file, shipped_reference_path
from tests.paths import ROOT
from train.__main__ import main as train_main
from train.config import ConfigError, TrainConfig, load_config
from train.episodes import SB3Policy, ZeroPolicy, run_episodes
from train.evaluate import evaluate_run, parse_seeds
from train.fit import RUN_SCHEMA, RunError, check_init_from, fit, load_run


def _smoke(**kw) -> TrainConfig:
    return load_config("smoke").with_overrides(**kw)


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    run = tmp_path_factory.mktemp("runs") / "smoke"
    fit(_smoke(), run, progress_bar=False)
    return run


def test_fit_writes_a_complete_run_folder(smoke_run):
    for name in ("config.json", "meta.json", "metrics.json", "learning_curve.png",
                 "final/model.zip", "final/vecnormalize.pkl", "best/model.zip",
                 "checkpoints/latest.json"):
        assert (smoke_run / name).is_file(), name
    meta = json.loads((smoke_run / "meta.json").read_text())
    assert meta["version"] and "git_commit" in meta
    assert meta["schema"] == RUN_SCHEMA and meta["schema_version"] == 1  # the run's marker
    assert [h["resumed_from_step"] for h in meta["history"]] == [None]
    metrics = json.loads((smoke_run / "metrics.json").read_text())
    assert metrics["num_timesteps"] == 2048
    assert [row["timesteps"] for row in metrics["learning_curve"]] == [1024, 2048, 2048]
    assert (smoke_run / "tb").is_dir()
    cfg = TrainConfig.from_dict(json.loads((smoke_run / "config.json").read_text()))
    assert cfg == _smoke()


def test_evaluate_compares_se3_leso_and_policy_on_the_same_seeds(smoke_run, tmp_path):
    out = tmp_path / "eval"
    payload = evaluate_run(smoke_run, seeds=[1000, 1001, 1002], out=out, plot=True)
    for name in ("se3", "leso", "policy"):
        row = payload[name]
        for key in ("rms_pos_error", "max_pos_error", "crash_rate", "gates_passed_mean"):
            assert np.isfinite(row[key])
        assert len(row["rms_pos_error_episodes"]) == 3
    assert payload["leso"]["rms_pos_error"] < payload["se3"]["rms_pos_error"]  # wind: 7.3.3
    for f in ("evaluation.json", "evaluation.csv", "evaluation.png"):
        assert (out / f).is_file()
    assert json.loads((out / "evaluation.json").read_text())["meta"]["seeds"] == [1000, 1001, 1002]


def test_zero_residual_policy_evaluates_exactly_like_leso(smoke_run, tmp_path):
    import torch

    cfg, model, _ = load_run(smoke_run, which="final")
    with torch.no_grad():
        for p in model.policy.action_net.parameters():
            p.zero_()
    run = tmp_path / "zero"
    (run / "best").mkdir(parents=True)
    (run / "config.json").write_text((smoke_run / "config.json").read_text())
    model.save(run / "best" / "model.zip")
    payload = evaluate_run(run, seeds=[1000, 1001], out=tmp_path / "e", plot=False)
    assert payload["policy"]["rms_pos_error_episodes"] == payload["leso"]["rms_pos_error_episodes"]
    direct = run_episodes(ZeroPolicy(), "quadrace/Track-v0", dict(cfg.env_kwargs), [1000, 1001])
    np.testing.assert_array_equal(direct["rms_pos_error"],
                                  payload["leso"]["rms_pos_error_episodes"])


def test_init_from_starts_from_the_runs_best_model(smoke_run, tmp_path):
    """init_from: the weights and normaliser statistics of the run's best model; bad ones fail
    before a run folder is made."""
    from train.config import algo_class
    from train.fit import init_from_run, make_venv

    cfg = _smoke(init_from=str(smoke_run), seed=7)
    venv = make_venv(cfg)
    model = algo_class(cfg.algo)("MlpPolicy", venv, seed=7, device="cpu", **cfg.algo_kwargs)
    _, src, vn = load_run(smoke_run)
    assert not all(np.array_equal(model.policy.state_dict()[k].numpy(), v.numpy())
                   for k, v in src.policy.state_dict().items())  # seed 7 drew other weights
    assert not np.array_equal(venv.obs_rms.mean, vn.obs_rms.mean)
    init_from_run(model, venv, cfg)
    mine = model.policy.state_dict()
    for k, v in src.policy.state_dict().items():
        assert np.array_equal(mine[k].numpy(), v.numpy()), k
    np.testing.assert_array_equal(venv.obs_rms.mean, vn.obs_rms.mean)
    np.testing.assert_array_equal(venv.ret_rms.var, vn.ret_rms.var)
    venv.close()
    out = fit(_smoke(init_from=str(smoke_run), timesteps=1024), tmp_path / "b",
              progress_bar=False)
    assert json.loads((tmp_path / "b" / "config.json").read_text())["init_from"] == str(smoke_run)
    assert out["learning_curve"][0]["timesteps"] == 0  # the initial policy, held out first
    for kw, match in (({"init_from": str(tmp_path / "nope")}, "no run folder there"),
                      ({"init_from": str(smoke_run),
                        "algo_kwargs": {"policy_kwargs": {"net_arch": [16, 16]}}},
                       "its network differs"),
                      ({"init_from": str(smoke_run), "normalize_reward": False},
                       r"normalises \(obs, reward\)")):
        with pytest.raises(RunError, match=match):
            fit(_smoke(**kw), tmp_path / "c", progress_bar=False)
        assert not (tmp_path / "c").exists()
    other = tmp_path / "other"  # the run with other settings in its config.json
    shutil.copytree(smoke_run, other)
    stored = json.loads((other / "config.json").read_text())
    for change, match in (({"env_kwargs": {**stored["env_kwargs"], "control_hz": 50.0}},
                           "ran with control_hz=50.0, this config has None"),
                          ({"algo": "sac"}, "is a sac run; this one is ppo")):
        (other / "config.json").write_text(json.dumps({**stored, **change}))
        with pytest.raises(RunError, match=match):
            fit(_smoke(init_from=str(other)), tmp_path / "c", progress_bar=False)
        assert not (tmp_path / "c").exists()
    with pytest.raises(ConfigError, match="keep one"):
        _smoke(init_from=str(smoke_run), teacher={"kind": "headroom_gain"})
    with pytest.raises(ConfigError, match="init_from must be"):
        _smoke(init_from="  ")


def test_same_seed_twice_gives_identical_runs(tmp_path):
    cfg = _smoke(timesteps=1024)
    a = fit(cfg, tmp_path / "a", progress_bar=False)
    b = fit(cfg, tmp_path / "b", progress_bar=False)
    assert a["learning_curve"][-1]["episode_reward"] == b["learning_curve"][-1]["episode_reward"]
    pa = load_run(tmp_path / "a", which="final")[1].policy.state_dict()
    pb = load_run(tmp_path / "b", which="final")[1].policy.state_dict()
    for k in pa:
        assert np.array_equal(pa[k].numpy(), pb[k].numpy()), k


def test_resume_continues_steps_and_normaliser(tmp_path):
    run = tmp_path / "r"
    fit(_smoke(timesteps=1024), run, progress_bar=False)
    count = load_run(run, which="latest")[2].obs_rms.count
    out = fit(_smoke(timesteps=2048), run, resume=True, progress_bar=False)
    assert out["num_timesteps"] == 2048
    assert out["learning_curve"][0]["timesteps"] == 1024  # the earlier curve is kept
    assert load_run(run, which="latest")[2].obs_rms.count > count
    with pytest.raises(RunError, match="already holds a run"):
        fit(_smoke(timesteps=2048), run, progress_bar=False)


def test_corrupt_or_missing_checkpoint_is_a_clear_error_and_leaves_the_folder(tmp_path):
    run = tmp_path / "c"
    fit(_smoke(timesteps=1024), run, progress_bar=False)
    latest = json.loads((run / "checkpoints" / "latest.json").read_text())["dir"]
    (run / "checkpoints" / latest / "model.zip").write_bytes(b"not a zip")
    before = sorted(str(p.relative_to(run)) for p in run.rglob("*"))
    with pytest.raises(RunError, match="cannot be loaded.*left as it is"):
        fit(_smoke(timesteps=2048), run, resume=True, progress_bar=False)
    assert sorted(str(p.relative_to(run)) for p in run.rglob("*")) == before
    (run / "checkpoints" / "latest.json").unlink()
    with pytest.raises(RunError, match="no checkpoint to resume"):
        fit(_smoke(timesteps=2048), run, resume=True, progress_bar=False)
    assert train_main(["fit", "--config", "smoke", "--run-dir", str(run), "--resume",
                       "--no-progress"]) == 1


def test_config_errors_name_the_field(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text('env = "quadrace/Track-v0"\nlearning_rate = 3e-4\n')
    with pytest.raises(ConfigError, match="unknown field.*learning_rate"):
        load_config(bad)
    bad.write_text('env = "quadrace/Track-v0"\nalgo = "dqn"\n')
    with pytest.raises(ConfigError, match="algo='dqn'.*ppo, sac"):
        load_config(bad)
    with pytest.raises(ConfigError, match="shipped"):
        load_config("nonexistent")
    assert train_main(["fit", "--config", "nonexistent", "--run-dir", str(tmp_path / "x")]) == 1
    assert "shipped" in capsys.readouterr().err
    assert parse_seeds("1000-1002", 5) == [1000, 1001, 1002]
    assert parse_seeds(None, 3) == [1000, 1001, 1002]
    with pytest.raises(ValueError, match="--seeds"):
        parse_seeds("9-1", 3)


def test_eval_env_kwargs_override_the_training_kwargs_for_evaluation(tmp_path):
    cfg = load_config("race_ppo")
    assert cfg.env_kwargs["random_start"] == 0.5 and cfg.evaluation_kwargs["random_start"] == 0.0
    assert cfg.evaluation_kwargs["action_mode"] == cfg.env_kwargs["action_mode"]
    moved = cfg.with_overrides(env_kwargs={"episode_seconds": 2.0})
    assert moved.evaluation_kwargs["random_start"] == 0.0  # the override survives
    assert moved.evaluation_kwargs["episode_seconds"] == 2.0
    asked = cfg.with_overrides(env_kwargs={"random_start": 0.2})  # an explicit override wins
    assert asked.evaluation_kwargs["random_start"] == 0.2
    assert TrainConfig.from_dict(cfg.to_dict()) == cfg  # round trip through config.json
    bad = tmp_path / "bad.toml"
    bad.write_text('env = "quadrace/Race-v0"\neval_env_kwargs = 3\n')
    with pytest.raises(ConfigError, match="eval_env_kwargs must be a table"):
        load_config(bad)


def test_curriculum_schedule_and_validation(tmp_path):
    cfg = load_config("race_ppo")
    c = cfg.curriculum
    assert cfg.opening(0) == c["opening_from"]
    mid = cfg.opening(c["until_step"] // 2)
    assert mid == pytest.approx(0.5 * (c["opening_from"] + c["opening_to"]), rel=1e-6)
    assert cfg.opening(c["until_step"]) is None  # the gates' own from then on
    assert load_config("smoke").opening(0) is None
    bad = tmp_path / "bad.toml"
    bad.write_text('env = "quadrace/Race-v0"\n[curriculum]\nopening_from = 1.0\n')
    with pytest.raises(ConfigError, match="curriculum needs exactly"):
        load_config(bad)
    bad.write_text('env = "quadrace/Race-v0"\n[curriculum]\nopening_from = -1.0\n'
                   'opening_to = 0.35\nuntil_step = 10\n')
    with pytest.raises(ConfigError, match="opening_from > 0"):
        load_config(bad)
    assert cfg.funnel(10**9) is None  # no funnel step: the env kwargs' funnel throughout
    opening = 'env = "quadrace/Race-v0"\n[curriculum]\nopening_from = 1.0\nopening_to = 0.3\n'
    bad.write_text(opening + "until_step = 10\nfunnel_at_step = 5\n")
    with pytest.raises(ConfigError, match="optionally with all of"):
        load_config(bad)
    for at, d, r, key in (("0", "8.0", "3.0", "funnel_at_step"),
                          ("5", "-1.0", "3.0", "funnel_distance"),
                          ("5", "8.0", "0.0", "funnel_radius"),
                          ("5.5", "8.0", "3.0", "funnel_at_step"),
                          ("5", "true", "3.0", "funnel_distance")):
        bad.write_text(opening + f"until_step = 10\nfunnel_at_step = {at}\n"
                       f"funnel_distance = {d}\nfunnel_radius = {r}\n")
        with pytest.raises(ConfigError, match=f"curriculum: {key} must be"):
            load_config(bad)
    bad.write_text(opening + "until_step = 10\nfunnel_at_step = 5\nfunnel_distance = 8\n"
                   "funnel_radius = 3.0\n")
    staged = load_config(bad)
    assert [staged.funnel(n) for n in (0, 4, 5, 10**9)] == [None, None, (8.0, 3.0), (8.0, 3.0)]


def test_shipped_configs_load():
    from train.config import CONFIG_DIR, check_kwargs

    names = sorted(p.stem for p in CONFIG_DIR.glob("*.toml"))
    assert {"smoke", "track_residual", "race_ppo", "race_dagger", "race_lean_ppo"} <= set(names)
    for name in names:
        cfg = load_config(name)
        assert cfg.env in ("quadrace/Track-v0", "quadrace/Race-v0")
        check_kwargs(cfg)  # env, algorithm and teacher kwargs all known
        if cfg.init_from is not None:  # a shipped run of the same env, algorithm and spaces
            src, _ = check_init_from(cfg)
            assert src.resolve().is_relative_to((ROOT / "train" / "pretrained").resolve())


def test_shipped_pretrained_residual_loads_and_its_table_is_complete():

    run = ROOT / "train" / "pretrained" / "track_residual"
    cfg, model, vn = load_run(run)
    assert cfg.name == "track_residual" and vn is not None
    assert model.num_timesteps >= 100_000  # the best held-out checkpoint
    assert json.loads((run / "metrics.json").read_text())["num_timesteps"] == 200_704
    payload = json.loads((run / "evaluation" / "evaluation.json").read_text())
    for name in ("se3", "leso", "policy"):
        for key in ("rms_pos_error", "max_pos_error", "crash_rate", "gates_passed_mean"):
            assert np.isfinite(payload[name][key])
        assert len(payload[name]["rms_pos_error_episodes"]) == 60  # 20 seeds x 3 winds
    meta = json.loads((run / "meta.json").read_text())
    assert len(meta["git_commit"]) == 40
    # the goal, as measured on the test seeds: >= 20 % better pooled, no wind > 5 % worse
    assert payload["policy"]["rms_pos_error"] <= 0.8 * payload["leso"]["rms_pos_error"]
    for cond, row in payload["policy"]["conditions"].items():
        assert row["rms_pos_error"] <= 1.05 * payload["leso"]["conditions"][cond]["rms_pos_error"]


@pytest.mark.parametrize("name", ["track_residual_generalist",
                                  "track_residual_generalist_headroom"])
def test_shipped_generalist_residual_flies_an_unseen_course_as_its_table_says(tmp_path, name):
    run = ROOT / "train" / "pretrained" / name
    cfg, model, vn = load_run(run)
    assert cfg.env_kwargs["course"] == "random" and vn is not None
    headroom = name.endswith("headroom")
    assert cfg.env_kwargs.get("plan_options") == ({"thrust_max": 11.4} if headroom else None)
    tables = {c: json.loads((run / "evaluation" / c / "evaluation.json").read_text())
              for c in ("thesis-8.1", "thesis-6.2", "random-1000-1019")}
    for course, payload in tables.items():
        n = 120 if course.startswith("random") else 60  # (20 courses x 2 | 20) seeds x 3 winds
        for ctrl in ("se3", "leso", "policy"):
            assert len(payload[ctrl]["rms_pos_error_episodes"]) == n, (course, ctrl)
        for cond, row in payload["policy"]["conditions"].items():  # the crash goal, per cell
            leso = payload["leso"]["conditions"][cond]
            assert row["crash_rate"] <= leso["crash_rate"]
            if headroom:  # issue 33's rms goals: 0.5x LESO at 3 and 5 m/s, 0.7x at 8 m/s
                goal = 0.7 if cond == "wind_8" else 0.5
                assert row["rms_pos_error"] <= goal * leso["rms_pos_error"], (course, cond)
    assert tables["random-1000-1019"]["meta"]["course_seeds"] == "1000-1019"
    # flown again here: thesis-6.2 (never trained on), seed 1000, 3 m/s
    again = evaluate_run(run, seeds=[1000], disturbance="wind", wind_speeds=[3.0],
                         course="thesis-6.2", out=tmp_path / "e", plot=False, progress=False)
    shipped = tables["thesis-6.2"]["policy"]["conditions"]["wind_3"]["rms_pos_error_episodes"][0]
    assert again["policy"]["crash_rate"] == 0.0
    # the same episode: equal on this machine; 5 % leaves room for another CPU's BLAS kernel
    assert again["policy"]["rms_pos_error"] == pytest.approx(shipped, rel=0.05)
    assert again["policy"]["rms_pos_error"] < again["leso"]["rms_pos_error"]


def test_race_run_smoke_fit_and_evaluate_against_planner_plus_leso(tmp_path, monkeypatch):
    from quadrace_env.envs.race import RaceCore

    calls = []
    original = RaceCore.set_opening

    def record(core, radius):
        calls.append((core.num, radius))
        original(core, radius)

    monkeypatch.setattr(RaceCore, "set_opening", record)
    funnels = []
    monkeypatch.setattr(RaceCore, "set_funnel", lambda core, d, r: funnels.append((d, r)))
    cfg = load_config("race_ppo").with_overrides(
        timesteps=1024, num_envs=4, checkpoint_every=1024, eval_every=1024, eval_seeds=(900, 902),
        curriculum={"opening_from": 1.0, "opening_to": 0.35, "until_step": 2048},
        env_kwargs={"episode_seconds": 2.0},
        algo_kwargs={"n_steps": 256, "batch_size": 256, "n_epochs": 1,
                     "policy_kwargs": {"net_arch": [16]}})
    fit(cfg, tmp_path / "race", progress_bar=False)
    # the training envs (4 members) went from 1.0 m down in 5 mm steps; evaluation untouched
    radii = [r for n, r in calls if n == 4]
    assert radii[0] == pytest.approx(1.0) and all(n == 4 for n, _ in calls)
    assert np.all(np.diff(radii) < 0) and radii[-1] == pytest.approx(1.0 - 0.65 * 1024 / 2048,
                                                                   abs=0.006)
    assert funnels == []  # no funnel step in the curriculum
    payload = evaluate_run(tmp_path / "race", seeds=[1000], out=tmp_path / "e", plot=False)
    assert payload["leso"]["completion_rate"] == 1.0  # the planned lap, flown by LESO
    # LESO flies the shipped reference's lap (to a few control steps)
    shipped = load_reference_file(shipped_reference_path("thesis-8.1", "standard", "fixed"))
    assert payload["leso"]["lap_time"] == pytest.approx(shipped.duration, abs=0.05)
    assert payload["policy"]["completion_rate"] == 0.0  # 1k steps of PPO cannot race yet


def test_shipped_pretrained_racer_completes_thesis_8_1_and_its_table_meets_the_goal():

    run = ROOT / "train" / "pretrained" / "race_dagger"
    cfg, model, vn = load_run(run)
    assert cfg.name == "race_dagger" and cfg.env_kwargs["action_mode"] == "ctbr"
    payload = json.loads((run / "evaluation" / "evaluation.json").read_text())
    assert payload["meta"]["seeds"] == list(range(1000, 1020))
    # the goal on the test seeds: >= 90 % of laps complete, within 15 % of planner + LESO
    assert payload["policy"]["completion_rate"] >= 0.9
    assert payload["policy"]["lap_time"] <= 1.15 * payload["leso"]["lap_time"]
    assert len(json.loads((run / "meta.json").read_text())["git_commit"]) == 40
    # and it flies: two of the test seeds, from the course start through the real gates
    out = run_episodes(SB3Policy(model, vn), cfg.env, cfg.evaluation_kwargs, [1000, 1001])
    assert np.all(out["success"] == 1.0) and np.all(out["gates_passed"] == 5)
    expected = payload["policy"]["lap_time_episodes"][:2]
    # the same laps (to a control step or two: another CPU's float kernels may move the
    # finish crossing by a step)
    np.testing.assert_allclose(out["lap_time"], expected, atol=0.05)


def test_shipped_reward_only_racer_completes_its_laps_without_a_teacher():
    run = ROOT / "train" / "pretrained" / "race_lean_ppo"
    cfg, model, vn = load_run(run)
    assert cfg.algo == "lean_ppo" and not cfg.teacher  # from reward alone
    assert cfg.curriculum["funnel_at_step"] == 30_000_000
    payload = json.loads((run / "evaluation" / "evaluation.json").read_text())
    assert payload["meta"]["seeds"] == list(range(1000, 1020))
    assert payload["policy"]["completion_rate"] >= 0.95  # the share of laps
    assert payload["policy"]["lap_time"] <= 1.2 * payload["leso"]["lap_time"]
    out = run_episodes(SB3Policy(model, vn), cfg.env, cfg.evaluation_kwargs, [1000, 1001])
    assert np.all(out["success"] == 1.0) and np.all(out["gates_passed"] == 5)
    # the same laps, to a control step or two (another CPU's float kernels)
    np.testing.assert_allclose(out["lap_time"], payload["policy"]["lap_time_episodes"][:2],
                               atol=0.09)


class _Killed(Exception):
    """Stands in for a SIGKILL at a chosen point of a run."""


def _kill_at_first_evaluation(monkeypatch):
    """Make the first held-out evaluation kill the run (just after its checkpoint)."""

    def killed(*args, **kwargs):
        raise _Killed

    monkeypatch.setattr(fit_module, "run_episodes", killed)


def test_resume_after_a_kill_runs_the_skipped_evaluation_and_appends_to_the_history(
        tmp_path, monkeypatch):
    run = tmp_path / "k"
    _kill_at_first_evaluation(monkeypatch)
    with pytest.raises(_Killed):
        fit(_smoke(), run, progress_bar=False)
    monkeypatch.undo()
    assert (run / "checkpoints" / "step_000001024").is_dir()
    assert not (run / "metrics.json").exists()  # killed between the checkpoint and its evaluation
    first = json.loads((run / "meta.json").read_text())
    out = fit(_smoke(), run, resume=True, progress_bar=False)
    # the evaluation due at step 1024 runs on resume (it used to be skipped)
    assert [row["timesteps"] for row in out["learning_curve"]] == [1024, 2048, 2048]
    meta = json.loads((run / "meta.json").read_text())
    assert meta["started"] == first["started"] and meta["command"] == first["command"]
    assert meta["history"][0] == first["history"][0]  # appended, not replaced
    resumed = meta["history"][1]
    assert (resumed["resumed_from_step"], resumed["checkpoint"],
            resumed["evaluated_on_resume"]) == (1024, "step_000001024", True)


def test_resume_rebuilds_a_corrupt_index_from_the_newest_complete_checkpoint(
        smoke_run, tmp_path, capsys):
    run = tmp_path / "copy"
    shutil.copytree(smoke_run, run)
    ck = run / "checkpoints"
    assert sorted(p.name for p in ck.iterdir() if p.is_dir()) == ["step_000001024",
                                                                  "step_000002048"]
    (ck / "latest.json").write_text('{"dir": "step_0')
    newest = ck / "step_000002048" / "model.zip"
    newest.write_bytes(newest.read_bytes()[:1000])  # the newest checkpoint is damaged too
    assert load_run(run, which="latest")[1].num_timesteps == 1024
    out = fit(_smoke(), run, resume=True, progress_bar=False)
    err = capsys.readouterr().err
    assert re.search(r"latest\.json is corrupt .*rebuilt it from the checkpoint folders: "
                     r"resuming from step_000001024", err), err
    assert out["num_timesteps"] == 2048
    # the rows after step 1024 (the discarded model's) are replaced by the resumed run's
    assert [row["timesteps"] for row in out["learning_curve"]] == [1024, 2048, 2048]
    assert json.loads((ck / "latest.json").read_text())["dir"] == "step_000002048"
    history = json.loads((run / "meta.json").read_text())["history"]
    assert [h["resumed_from_step"] for h in history] == [None, 1024]
    assert history[1]["evaluated_on_resume"] is False  # step 1024's evaluation was recorded


def test_overwrite_starts_afresh_and_keeps_files_that_are_not_fits(smoke_run, tmp_path,
                                                                    monkeypatch):
    run = tmp_path / "o"
    shutil.copytree(smoke_run, run)
    (run / "README.md").write_text("my notes\n")
    argv = ["fit", "--config", "smoke", "--timesteps", "1024", "--run-dir", str(run),
            "--no-progress"]
    assert train_main(argv) == 1  # already a run: refused without --overwrite
    assert sorted(p.name for p in (run / "checkpoints").iterdir() if p.is_dir())[-1] == \
        "step_000002048"
    _kill_at_first_evaluation(monkeypatch)
    with pytest.raises(_Killed):
        train_main(argv + ["--overwrite"])
    assert (run / "README.md").read_text() == "my notes\n"
    # the old run's outputs are gone: its checkpoint at 2048 would have been resumed from
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["latest.json",
                                                                        "step_000001024"]
    for name in ("best", "final", "metrics.json"):
        assert not (run / name).exists(), name
    meta = json.loads((run / "meta.json").read_text())
    assert [h["resumed_from_step"] for h in meta["history"]] == [None]


def test_fit_says_when_whole_rollouts_run_past_timesteps(tmp_path, capsys):
    result = fit(_smoke(timesteps=1500, eval_every=4096, checkpoint_every=4096), tmp_path / "r",
                 progress_bar=False)
    assert result["num_timesteps"] == 2048  # two rollouts of 256 x 4
    assert ("collects whole rollouts of n_steps x num_envs = 1024 env steps, so training runs "
            "to 2048 steps (timesteps = 1500)") in capsys.readouterr().err


def test_the_curriculum_funnel_step_reaches_the_training_envs_once(tmp_path, monkeypatch):
    from quadrace_env.envs.race import RaceCore

    calls = []
    original = RaceCore.set_funnel

    def record(core, distance, radius):
        calls.append((core.num, distance, radius, core.reward.approach_distance))
        original(core, distance, radius)

    monkeypatch.setattr(RaceCore, "set_funnel", record)
    cfg = load_config("race_ppo").with_overrides(
        timesteps=2048, num_envs=4, checkpoint_every=2048, eval_every=2048, eval_seeds=(900, 901),
        curriculum={"opening_from": 1.0, "opening_to": 0.35, "until_step": 2048,
                    "funnel_at_step": 1024, "funnel_distance": 8.0, "funnel_radius": 3.0},
        env_kwargs={"episode_seconds": 2.0},
        algo_kwargs={"n_steps": 128, "batch_size": 256, "n_epochs": 1,
                     "policy_kwargs": {"net_arch": [16]}})
    fit(cfg, tmp_path / "race", progress_bar=False)
    assert calls == [(4, 8.0, 3.0, cfg.env_kwargs["approach_distance"])]  # once, when due
