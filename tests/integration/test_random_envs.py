"""course="random" in Race-v0 and Track-v0, and the reference bank.

Planning is kept tiny: 4-gate courses and the fast PlanOptions of tests/unit/planners/test_planner.py, in a
plan cache of the test's own (``$QUADRACE_CACHE``).
"""

from __future__ import annotations

import dataclasses
import json

import gymnasium as gym
import numpy as np
import pytest

import planners.cache
import quadrace_env  # noqa: F401  (registers the envs)
from planners.__main__ import main as planners_main
from planners.bank import build_bank, is_banked
from planners.planner import PlanOptions
from quadrace_env.procedural import parse_seed_range
from quadrace_env.random_course import random_course

FAST = dict(n_values=8, samples=200, path_rounds=1, max_iter=60)
KW = {"gates": 4}


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("QUADRACE_CACHE", str(tmp_path / "plans"))
    return tmp_path / "plans"


def test_race_random_course_per_member_from_its_seed():
    default = gym.make("quadrace/Race-v0")
    env = gym.make("quadrace/Race-v0", course="random", course_kwargs=KW, course_seeds=(0, 4))
    assert env.observation_space == default.observation_space
    assert env.action_space == default.action_space
    venv = gym.make_vec("quadrace/Race-v0", num_envs=4, course="random", course_kwargs=KW,
                        course_seeds=(0, 4))
    obs_v, info_v = venv.reset(seed=10)
    for i in range(4):  # member i equals a single env seeded 10 + i, course included
        obs, info = env.reset(seed=10 + i)
        assert info["course_seed"] == info_v["course_seed"][i]
        np.testing.assert_array_equal(obs, obs_v[i])
        core = env.unwrapped.core
        expected = random_course(int(info["course_seed"]), **KW)
        np.testing.assert_array_equal(core.course.gates[0].position, expected.gates[0].position)
    rng = np.random.default_rng(0)
    for _ in range(200):
        obs_v, *_ = venv.step(rng.uniform(-1, 1, (4, 4)).astype(np.float32))
        assert np.isfinite(obs_v).all()
    _, info = venv.reset(seed=0, options={"course_seed": 3})
    assert (info["course_seed"] == 3).all()


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"course": "random", "course_kwargs": {"gate": 4}}, "course_kwargs: unknown"),
    ({"course": "random", "course_kwargs": {"gates": 0}}, "course_kwargs"),
    ({"course": "random", "course_seeds": (5, 2)}, "course_seeds"),
    ({"course_kwargs": KW}, "course='random' only"),
    ({"course": "random", "replay_start": 0.5}, "replay_start needs a fixed course"),
])
def test_bad_random_course_kwargs_name_the_kwarg(kwargs, match):
    with pytest.raises(ValueError, match=match):
        gym.make("quadrace/Race-v0", **kwargs)


def test_track_random_courses_fly_banked_references(cache, monkeypatch):
    kwargs = dict(course="random", course_kwargs=KW, course_seeds=(0, 1), plan_options=FAST)
    venv = gym.make_vec("quadrace/Track-v0", num_envs=2, **kwargs)
    obs, info = venv.reset(seed=0, options={"course_seed": [0, 1]})
    assert obs.shape == (2, 29)
    core = venv.unwrapped.core
    assert list(info["course_seed"]) == [0, 1] and core.reference_steps.size == 2
    options = PlanOptions(**FAST)
    assert all(is_banked(s, course_kwargs=KW, options=options) for s in (0, 1))

    def no_plan(*a, **k):
        raise AssertionError("a banked course was planned again")

    monkeypatch.setattr(planners.cache, "plan", no_plan)
    env = gym.make("quadrace/Track-v0", **kwargs)  # both courses from the bank, none planned
    _, info = env.reset(seed=3, options={"course_seed": 1})
    ended = False
    for _ in range(int(core.reference_steps.max()) + 2):  # zero residual: LESO flies the lap
        _, _, terminated, truncated, info = env.step(np.zeros(4, np.float32))
        if terminated or truncated:
            ended = True
            break
    assert ended and info["success"], info


def test_bank_plans_once_and_resumes(cache, tmp_path, monkeypatch, capsys):
    lines = []
    counts = build_bank([0], course_kwargs=KW, options=PlanOptions(**FAST),
                        root=tmp_path / "bank", log=lines.append)
    assert counts == {"planned": 1, "skipped": 0} and "planned" in lines[0]
    counts = build_bank([0], course_kwargs=KW, options=PlanOptions(**FAST),
                        root=tmp_path / "bank", log=lines.append)
    assert counts == {"planned": 0, "skipped": 1} and "skipped" in lines[1]
    real = planners.cache.plan
    monkeypatch.setattr(planners.cache, "plan",
                        lambda c, opt: real(c, dataclasses.replace(opt, **FAST)))
    out = str(tmp_path / "cli")
    args = ["bank", "--seeds", "2-2", "--course-kwargs", '{"gates": 4}', "--out", out]
    assert planners_main(args) == 0
    assert planners_main(args) == 0
    text = capsys.readouterr().out
    assert "1 planned, 0 banked already" in text and "0 planned, 1 banked already" in text


@pytest.mark.parametrize(("args", "match"), [
    (["--seeds", "9-3"], "--seeds '9-3'"),
    (["--seeds", "x"], "FIRST-LAST"),
    (["--course-kwargs", "{gates"], "is not JSON"),
    (["--course-kwargs", "[4]"], "not a JSON object"),
    (["--course-kwargs", '{"gate": 4}'], "unknown key(s) ['gate']"),
    (["--plan-options", '{"nope": 1}'], "--plan-options"),
    (["--plan-options", "[1]"], "--plan-options"),
])
def test_bank_bad_options_are_one_line(args, match, capsys, cache):
    assert planners_main(["bank", *args]) == 1
    assert match in capsys.readouterr().err


def test_parse_seed_range():
    assert parse_seed_range("3-5") == range(3, 6)
    assert parse_seed_range("7") == range(7, 8)


def _fast_plans(monkeypatch):
    real = planners.cache.plan
    monkeypatch.setattr(planners.cache, "plan",
                        lambda c, opt: real(c, dataclasses.replace(opt, **FAST)))


def test_controllers_evaluate_random_courses(cache, tmp_path, monkeypatch, capsys):
    from controllers.__main__ import main as controllers_main

    _fast_plans(monkeypatch)
    out = tmp_path / "r.json"
    base = ["evaluate", "--course", "random", "--controller", "leso", "--out", str(out)]
    assert controllers_main([*base, "--course-seeds", "0-1", "--course-kwargs",
                             '{"gates": 4}']) == 0
    res = json.loads(out.read_text())
    assert [r["course"] for r in res["courses"]] == ["random-0", "random-1"]
    assert res["crashed"] == 0 and res["rms_pos_error"] > 0


@pytest.mark.parametrize(("args", "match"), [
    (["--course", "random"], "--course random needs --course-seeds"),
    (["--course", "thesis-8.1", "--course-seeds", "0-1"], "give --course random"),
    (["--course", "thesis-8.1", "--course-kwargs", "{}"], "give --course random"),
    (["--course", "random", "--course-seeds", "0-1", "--log", "f.npz"], "save one flight"),
    (["--course", "random", "--course-seeds", "1-0"], "--course-seeds '1-0'"),
])
def test_controllers_evaluate_bad_course_options(args, match, tmp_path, capsys):
    from controllers.__main__ import main as controllers_main

    argv = ["evaluate", "--controller", "leso", "--out", str(tmp_path / "r.json"), *args]
    assert controllers_main(argv) == 1
    assert match in capsys.readouterr().err


def test_train_evaluate_course_options_are_checked(capsys):
    from train.__main__ import main as train_main

    run = ["evaluate", "--run-dir", "train/pretrained/track_residual", "--episodes", "1"]
    assert train_main([*run, "--course", "random"]) == 1
    assert "--course random needs --course-seeds" in capsys.readouterr().err
    assert train_main([*run, "--course", "nope"]) == 1
    assert "--course 'nope'" in capsys.readouterr().err


def test_train_evaluate_divides_each_lap_by_its_limit(tmp_path):
    """--limits: lap_ratio is each lap over its course's stored limit; within_share counts them."""
    from train.evaluate import evaluate_run, read_limits

    limits = tmp_path / "limits.json"
    suite = read_limits("benchmarks/suite/limits.json")
    limits.write_text(json.dumps({"thesis-8.1": suite["thesis-8.1"]}))
    res = evaluate_run("train/pretrained/race_dagger", seeds=[1000, 1001], out=tmp_path / "ev",
                       plot=False, progress=False, course="thesis-8.1", limits=limits,
                       within=1.5)
    limit = suite["thesis-8.1"]["limit_s"]
    assert res["meta"]["course_limits_s"] == [limit]
    for name in ("leso", "policy"):
        laps = np.array(res[name]["lap_time_episodes"], dtype=float)
        ratios = np.array(res[name]["lap_ratio_episodes"], dtype=float)
        np.testing.assert_allclose(ratios, laps / limit)
        assert res[name]["within_share"] == np.mean(np.nan_to_num(ratios, nan=np.inf) <= 1.5)
    assert np.all(np.array(res["leso"]["lap_ratio_episodes"], dtype=float) > 1.0)


@pytest.mark.parametrize("entry, args, match", [
    (None, ["--course", "thesis-6.2"], "has no limit for thesis-6.2"),
    ({"limit_s": 9.0, "gates": 4, "obstacles": 0},
     ["--course", "random", "--course-seeds", "3-3", "--course-kwargs",
      '{"gates": 4, "obstacles": 1}'], "0 spheres, the one flown 4 and 1"),
    ("not json", ["--course", "thesis-8.1"], "cannot be read as JSON"),
])
def test_train_evaluate_bad_limits_fail_before_flying(entry, args, match, tmp_path, capsys):
    from train.__main__ import main as train_main

    limits = tmp_path / "limits.json"
    limits.write_text("{" if entry == "not json" else json.dumps(
        {"thesis-8.1": {"limit_s": 10.3, "gates": 5, "obstacles": 0},
         **({"random-03": entry} if entry else {})}))
    run = ["evaluate", "--run-dir", "train/pretrained/race_dagger", "--episodes", "1",
           "--out", str(tmp_path / "ev"), "--limits", str(limits), *args]
    assert train_main(run) == 1
    assert match in capsys.readouterr().err
    assert not (tmp_path / "ev").exists()
    assert train_main([*run[:-len(args)], "--course", "thesis-8.1", "--within", "0.9"]) == 1
    assert "--within must be a number >= 1" in capsys.readouterr().err
