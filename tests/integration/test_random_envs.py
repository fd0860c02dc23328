"""course="random" in Race-v0 and Track-v0, and the reference bank.

Planning is kept tiny: 4-gate courses and the fast PlanOptions of tests/unit/planners/test_planner.py, in a
plan cache of the test's own (``$QUADRACE_CACHE``).
"""

from __future__ import annotations

import dataclasses
import json
import re

import gymnasium as gym
import numpy as np
import pytest

import planners.cache
import quadrace_env  # noqa: F401  (registers the envs)
from planners.__main__ import main as planners_main
from planners.bank import build_bank, is_banked
from planners.planner import PlanOptions
from quadrace_env.course import course_to_toml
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


def test_train_evaluate_divides_each_lap_by_its_own_courses_limit(tmp_path, monkeypatch):
    """--limits: every episode's lap over the limit of the course it flew (2 courses of other
    limits, seeds in uneven groups); within_share counts the laps within the factor."""
    import train.evaluate as ev

    def fake_fly(files, use_policy, env_id, kw, seeds):  # lap = 10 x course seed + episode seed
        lap = np.array([10.0 * kw["course_seeds"][0] + s for s in seeds])
        if use_policy:
            lap[np.array(seeds) == 3] = np.nan  # a lap the policy did not finish
        n = len(seeds)
        return {"rms_pos_error": np.zeros(n), "max_pos_error": np.zeros(n),
                "gates_passed": np.ones(n), "crashed": np.zeros(n), "success": np.ones(n),
                "lap_time": lap, "episode_reward": np.zeros(n)}

    monkeypatch.setattr(ev, "fly", fake_fly)
    folder = tmp_path / "suite"
    (folder / "courses").mkdir(parents=True)
    entries = {}
    for seed, limit in ((1, 8.0), (2, 20.0)):
        course = random_course(seed, **KW)
        (folder / "courses" / f"random-{seed:02d}.toml").write_text(course_to_toml(course))
        entries[f"random-{seed:02d}"] = {"limit_s": limit, "status": "verified"}
    (folder / "limits.json").write_text(json.dumps(entries))
    res = ev.evaluate_run("train/pretrained/race_dagger", seeds=[1, 2, 3], out=tmp_path / "ev",
                          plot=False, progress=False, course="random", course_seeds="1-2",
                          course_kwargs=KW, seeds_per_task=2, limits=folder / "limits.json",
                          within=1.6)
    # course 1 (limit 8): laps 11, 12, 13; course 2 (limit 20): laps 21, 22, 23
    expect = [11 / 8, 12 / 8, 13 / 8, 21 / 20, 22 / 20, 23 / 20]
    np.testing.assert_allclose(res["leso"]["lap_ratio_episodes"], expect)
    assert res["leso"]["within_share"] == pytest.approx(5 / 6)  # 13 / 8 = 1.625 > 1.6
    assert res["policy"]["lap_ratio_episodes"][2] is None  # no lap: outside, not dropped
    assert res["policy"]["within_share"] == pytest.approx(4 / 6)
    assert [e["course"] for e in res["meta"]["course_limits"]] == ["random-1", "random-2"]


def test_train_evaluate_limits_on_a_shipped_course(tmp_path):
    """The real flight: the planner + LESO lap of thesis-8.1 is slower than its limit."""
    from train.evaluate import evaluate_run

    res = evaluate_run("train/pretrained/race_dagger", seeds=[1000], out=tmp_path / "ev",
                       plot=False, progress=False, course="thesis-8.1",
                       limits="benchmarks/suite/limits.json")
    limit = res["meta"]["course_limits"][0]["limit_s"]
    assert 9.0 < limit < res["leso"]["lap_time"]  # the 10.3 s limit, the 14.9 s reference
    assert res["leso"]["lap_ratio"] == pytest.approx(res["leso"]["lap_time"] / limit)


@pytest.mark.parametrize("entry, courses_file, args, match", [
    (None, True, ["--course", "thesis-6.2"], "has no limit for thesis-6.2"),
    ({"limit_s": 9.0}, True, ["--course", "random", "--course-seeds", "3-3", "--course-kwargs",
                              '{"gates": 4, "obstacles": 1}'], "is not the course its limit"),
    ({"limit_s": 9.0}, True, ["--course", "random", "--course-seeds", "3-3", "--course-kwargs",
                              '{"gates": 4, "hairpin_chance": 1.0}'], "is not the course its"),
    ({"limit_s": 9.0}, False, ["--course", "random", "--course-seeds", "3-3", "--course-kwargs",
                               '{"gates": 4}'], "no course to check random-03"),
    ({"limit_s": None, "status": "failed: boom"}, True,
     ["--course", "random", "--course-seeds", "3-3", "--course-kwargs", '{"gates": 4}'],
     r"solve failed \(failed: boom\).*--refresh --only random-03"),
    ({"limit_s": True}, True, ["--course", "thesis-8.1"], "limit_s must be a finite number"),
    ({"limit_s": 10 ** 400}, True, ["--course", "thesis-8.1"], "limit_s must be a finite"),
    ("not json", True, ["--course", "thesis-8.1"], "cannot be read as JSON"),
])
def test_train_evaluate_bad_limits_fail_before_flying(entry, courses_file, args, match,
                                                      tmp_path, capsys):
    from train.__main__ import main as train_main

    limits = tmp_path / "limits.json"
    if courses_file:
        (tmp_path / "courses").mkdir()
        (tmp_path / "courses" / "random-03.toml").write_text(
            course_to_toml(random_course(3, gates=4)))
    limits.write_text("{" if entry == "not json" else json.dumps(
        {"thesis-8.1": {"limit_s": 10.3}, **({"random-03": entry} if entry else {})}))
    run = ["evaluate", "--run-dir", "train/pretrained/race_dagger", "--episodes", "1",
           "--out", str(tmp_path / "ev")]
    assert train_main([*run, "--limits", str(limits), *args]) == 1
    assert re.search(match, capsys.readouterr().err)
    assert not (tmp_path / "ev").exists()
    assert train_main([*run, "--within", "1.2"]) == 1
    assert "--within needs --limits" in capsys.readouterr().err
    if entry is None:
        assert train_main([*run, "--limits", str(limits), "--course", "thesis-8.1",
                           "--within", "0.9"]) == 1
        assert "--within must be a number >= 1" in capsys.readouterr().err
