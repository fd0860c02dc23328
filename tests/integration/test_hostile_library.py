"""Hostile input to the library: every bad argument, file or kwarg of a public function is a
clear error of the documented type naming the field (see tests/integration/test_hostile.py)."""

from __future__ import annotations

import dataclasses
import re
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import quadrace_env  # noqa: F401  (registers the ids)
from quadrace_env.course import (
    MAX_GATES,
    MAX_OBSTACLES,
    Boundary,
    CourseError,
    course_from_dict,
    load_course,
)
from quadrace_env.envs.kwargs import MAX_COURSE_EXTENT, EnvKwargError
from quadrace_env.io import read_npz
from tests.integration.hostile import FINISH, GATE, OBSTACLE, RAW, START, course_dict, flip, trajectory_npz
from train.__main__ import main as train_main
from train.config import CONFIG_DIR, ConfigError, check_kwargs, load_config
from train.evaluate import parse_seeds
from train.fit import RunError


# ------------------------------------------------------------------------------------------
# the library: (name, callable(files), expected error type, regex of the message)
# ------------------------------------------------------------------------------------------
def _gates(n):
    return course_dict(gates=[GATE] * n)


API_CASES = [
    # 5. damaged .npz files: one ValueError naming the file, whatever the damage
    ("read-truncated", lambda f: read_npz(f["trunc"]), ValueError,
     r"trunc\.npz: not a readable \.npz file \(File is not a zip file\)"),
    ("read-bit-flipped", lambda f: read_npz(f["flip"]), ValueError, r"flip\.npz: not a readable"),
    ("read-empty", lambda f: read_npz(f["empty"]), ValueError, r"empty\.npz: not a readable"),
    ("read-text", lambda f: read_npz(f["text"]), ValueError, r"text\.npz: not a readable"),
    ("read-directory", lambda f: read_npz(f["dir"], what="trajectory file"), ValueError,
     r"trajectory file .*a_dir is a directory"),
    ("read-missing", lambda f: read_npz(f["missing"]), ValueError, r"missing\.npz does not exist"),
    ("trajectory-truncated", lambda f: _load_trajectory(f["trunc"]), ValueError,
     r"trunc\.npz: not a readable \.npz trajectory file"),
    ("flight-log-flipped", lambda f: _load_flight_log(f["flip"]), ValueError,
     r"flip\.npz: not a readable \.npz flight log"),
    ("reference-truncated", lambda f: _load_reference(f["trunc"]), ValueError,
     r"trunc\.npz: not a readable \.npz reference file"),
    ("track-env-truncated-reference",
     lambda f: gym.make("quadrace/Track-v0", course="thesis-6.2", reference=f["trunc"]),
     ValueError, r"trunc\.npz: not a readable \.npz trajectory file"),
    ("trajectory-strings", lambda f: _load_trajectory(_strings_npz(f)), ValueError,
     r"field 'pos' must be numbers"),
    ("trajectory-one-sample", lambda f: _load_trajectory(trajectory_npz(
        Path(f["tmp"]) / "one.npz", n=1)), ValueError, r"field 't' must be a 1-D array of >= 2"),
    # 6. courses
    ("course-obstacles-int", lambda f: course_from_dict(course_dict(obstacles=5)), CourseError,
     r"obstacles must be an array of tables \(\[\[obstacles\]\]\) \(got int 5\)"),
    ("course-gates-int", lambda f: course_from_dict(course_dict(gates=5)), CourseError,
     r"gates must be an array of tables"),
    ("course-obstacles-table", lambda f: course_from_dict(course_dict(obstacles=OBSTACLE)),
     CourseError, r"obstacles must be an array of tables .*got dict"),
    ("course-position-strings", lambda f: course_from_dict(course_dict(
        start={"position": ["1", "2", "3"]})), CourseError,
     r"start\.position: must be a list of 3 numbers \(got \['1', '2', '3'\]\)"),
    ("course-gate-position-bools", lambda f: course_from_dict(course_dict(
        gates=[dict(GATE, position=[True, 0.0, 0.0])])), CourseError,
     r"gates\[0\]\.position: must be a list of 3 numbers \(got \[True"),
    ("course-velocity-string-nan", lambda f: course_from_dict(course_dict(
        start={"position": [0.0, 0.0, 0.0], "velocity": ["nan", 0.0, 0.0]})), CourseError,
     r"start\.velocity: must be a list of 3 numbers"),
    ("course-obstacle-centre-strings", lambda f: course_from_dict(course_dict(
        obstacles=[dict(OBSTACLE, centre=["3", "1", "-1"])])), CourseError,
     r"obstacles\[0\]\.centre: must be a list of 3 numbers"),
    ("course-description-int", lambda f: course_from_dict(course_dict(description=5)), CourseError,
     r"description must be a string \(got int 5\)"),
    ("course-description-table", lambda f: course_from_dict(course_dict(description={"a": 1})),
     CourseError, r"description must be a string \(got dict"),
    ("course-name-list", lambda f: course_from_dict(course_dict(name=["x"])), CourseError,
     r"name must be a string \(got list"),
    ("course-not-a-table", lambda f: course_from_dict([1, 2]), CourseError,
     r"a course must be a table \(got list\)"),
    ("course-200k-gates", lambda f: course_from_dict(_gates(200_000)), CourseError,
     rf"200000 gates; a course may have at most {MAX_GATES} .*MAX_GATES"),
    ("course-200k-obstacles", lambda f: course_from_dict(course_dict(obstacles=[OBSTACLE] * 200_000)),
     CourseError, rf"200000 obstacles; a course may have at most {MAX_OBSTACLES}"),
    ("course-file-too-big", lambda f: load_course(_big_course_file(f)), CourseError,
     r"big\.toml' is 4\.\d MiB; a course file may be at most 4 MiB"),
    ("course-directory", lambda f: load_course(f["dir"]), CourseError, r"is a directory"),
    ("race-no-gates", lambda f: gym.make("quadrace/Race-v0", course=f["nogates"]), ValueError,
     r"has no gates; Race-v0 needs at least one"),
    # 9. non-finite or absurd courses and references: refused when the env is built
    ("race-gate-at-1e300", lambda f: gym.make("quadrace/Race-v0", course=course_from_dict(
        course_dict(gates=[GATE, dict(GATE, position=[1e300, 0.0, 0.0])]))), CourseError,
     r"course 'hostile': gates\[1\]\.position \[1e\+300, 0, 0\] \(outer_radius 1 m\) reaches "
     r"1e\+300 m from the origin; .*within 1000 m along each axis .*MAX_COURSE_EXTENT"),
    ("race-course-file-gate-at-1e300", lambda f: gym.make("quadrace/Race-v0", course=f["far"]),
     CourseError, r"course 'far': gates\[0\]\.position \[1e\+300, 0, 0\]"),
    ("race-vector-gate-beyond-bound", lambda f: gym.make_vec(
        "quadrace/Race-v0", num_envs=2,
        course=course_from_dict(course_dict(gates=[dict(GATE, position=[0.0, 1500.0, 0.0])]))),
     CourseError, r"gates\[0\]\.position \[0, 1500, 0\] \(outer_radius 1 m\) reaches 1501 m"),
    ("race-gate-rim-beyond-bound", lambda f: gym.make("quadrace/Race-v0", course=course_from_dict(
        course_dict(gates=[dict(GATE, outer_radius=2e3)]))), CourseError,
     r"gates\[0\]\.position \[3, 0, 0\] \(outer_radius 2000 m\) reaches 2003 m"),
    ("race-obstacle-beyond-bound", lambda f: gym.make("quadrace/Race-v0", course=course_from_dict(
        course_dict(gates=[GATE], obstacles=[dict(OBSTACLE, radius=5e3)]))), CourseError,
     r"obstacles\[0\]\.centre \[3, 1, -1\] \(radius 5000 m\) reaches 5003 m"),
    ("race-start-beyond-bound", lambda f: gym.make("quadrace/Race-v0", course=course_from_dict(
        course_dict(gates=[GATE], start={"position": [0.0, 0.0, -2e3]}))), CourseError,
     r"start\.position \[0, 0, -2000\] reaches 2000 m"),
    ("race-finish-nan", lambda f: gym.make("quadrace/Race-v0", course=dataclasses.replace(
        course_from_dict(course_dict(gates=[GATE])), finish=Boundary(np.array([np.nan, 0.0, 0.0])))),
     CourseError, r"finish\.position \[nan, 0, 0\] is not finite; give finite numbers"),
    ("race-start-velocity-inf", lambda f: gym.make("quadrace/Race-v0", course=dataclasses.replace(
        course_from_dict(course_dict(gates=[GATE])), start=Boundary(
            np.zeros(3), np.vstack([[np.inf, 0.0, 0.0], np.full((3, 3), np.nan)])))),
     CourseError, r"the start's velocity, acceleration, jerk or snap is infinite"),
    ("track-gate-beyond-bound", lambda f: gym.make("quadrace/Track-v0", course=course_from_dict(
        course_dict(gates=[dict(GATE, position=[3.0, 0.0, 5e3])]))), CourseError,
     r"gates\[0\]\.position \[3, 0, 5000\] .*reaches 5001 m"),  # before any plan is made
    ("track-reference-nan", lambda f: gym.make("quadrace/Track-v0", course="thesis-6.2",
                                               reference=_hover_npz(f, [np.nan, 0.0, 0.0])),
     ValueError, r"reference=.*hover\.npz' has non-finite samples in \['pos'"),
    ("track-reference-far", lambda f: gym.make("quadrace/Track-v0", course="thesis-6.2",
                                               reference=_hover_npz(f, [0.0, 5e3, 0.0])),
     ValueError, r"hover\.npz' reaches 5000 m from the origin, beyond MAX_COURSE_EXTENT = 1000 m"),
    ("train-resume-and-overwrite", lambda f: _fit(load_config("smoke"), f["a_run"], resume=True,
                                                  overwrite=True),
     RunError, r"--resume continues the run .*--overwrite starts one afresh .*give one of them"),
    # 7. env kwargs
    ("race-episode-seconds", lambda f: gym.make("quadrace/Race-v0", episode_seconds=0.001),
     ValueError, r"episode_seconds=0\.001 s is shorter than one control period \(1/control_hz"),
    ("track-episode-seconds",
     lambda f: gym.make("quadrace/Track-v0", course="thesis-6.2", episode_seconds=0.001),
     ValueError, r"episode_seconds=0\.001 s is shorter than one control period"),
    ("race-vector-episode-seconds",
     lambda f: gym.make_vec("quadrace/Race-v0", num_envs=2, episode_seconds=0.004),
     ValueError, r"episode_seconds=0\.004 s is shorter"),
    ("race-unknown-kwarg", lambda f: gym.make("quadrace/Race-v0", bogus=1), EnvKwargError,
     r"RaceEnv: unknown kwarg\(s\) \['bogus'\]; allowed: .*course.*episode_seconds"),
    ("track-unknown-kwarg", lambda f: gym.make("quadrace/Track-v0", corse="thesis-6.2"),
     EnvKwargError, r"TrackEnv: unknown kwarg\(s\) \['corse'\]; allowed: .*base_controller"),
    ("race-vector-unknown-kwarg", lambda f: gym.make_vec("quadrace/Race-v0", num_envs=2, bogus=1),
     EnvKwargError, r"RaceVectorEnv: unknown kwarg\(s\) \['bogus'\]; allowed: .*num_envs"),
    ("train-garbage-config", lambda f: load_config(f["garbage"]), ConfigError,
     r"config .*garbage\.toml: not valid TOML"),
    ("train-config-is-a-directory", lambda f: load_config(f["dir"]), ConfigError,
     r"not a file and not a shipped config"),
    ("train-algo-typo", lambda f: check_kwargs(load_config(f["algo_typo"])), ConfigError,
     r"algo_typo: \[algo_kwargs\]: unknown key\(s\) \['n_step'\] \(not an argument of SB3's PPO"),
    ("train-ppo-string-ent-coef", lambda f: check_kwargs(load_config("smoke").with_overrides(
        algo_kwargs={"ent_coef": "auto"})), ConfigError,
     r"\[algo_kwargs\] ent_coef must be a finite number for ppo \(got 'auto'; .*give a number"),
    ("train-eval-env-typo", lambda f: check_kwargs(load_config("smoke").with_overrides(
        eval_env_kwargs={"wind_sped": 3.0})), ConfigError,
     r"\[eval_env_kwargs\]: unknown key\(s\) \['wind_sped'\]"),
    ("train-fit-run-dir-is-a-file", lambda f: _fit(load_config("smoke"), f["file"]), RunError,
     r"run_dir .*a_file is an existing file, not a folder"),
    ("train-seeds-empty", lambda f: parse_seeds(",", 3), ValueError,
     r"--seeds ',': give at least one seed"),
    ("train-episodes-zero", lambda f: parse_seeds(None, 0), ValueError,
     r"--episodes must be an integer in \[1, 100000\] \(got 0\)"),
    ("train-episodes-huge", lambda f: parse_seeds(None, 10**12), ValueError,
     r"--episodes must be an integer in \[1, 100000\]"),
    ("train-seeds-huge-range", lambda f: parse_seeds("0-1000000000000", 3), ValueError,
     r"names 1000000000001 seeds; at most 100000 per evaluation"),
]


def _load_trajectory(path):
    from quadrace_env.trajectory import load_trajectory

    return load_trajectory(path)


def _load_flight_log(path):
    from quadrace_env.flightlog import load_flight_log

    return load_flight_log(path)


def _load_reference(path):
    from planners.references import load_reference_file

    return load_reference_file(path)


def _fit(cfg, run_dir, **kw):
    from train.fit import fit

    return fit(cfg, run_dir, progress_bar=False, **kw)


def _hover_npz(f, position) -> Path:
    """A 1 s hover reference at ``position`` (a planner ``.npz``)."""
    path = trajectory_npz(Path(f["tmp"]) / "hover.npz")
    data = dict(np.load(path))
    data["pos"] = np.tile(np.asarray(position, dtype=float), (len(data["t"]), 1))
    np.savez(path, **data)
    return path


def _strings_npz(f) -> Path:
    path = trajectory_npz(Path(f["tmp"]) / "strings.npz")
    data = dict(np.load(path))
    data["pos"] = np.full(data["pos"].shape, "x")
    np.savez(path, **data)
    return path


def _big_course_file(f) -> Path:
    path = Path(f["tmp"]) / "big.toml"
    path.write_text('name = "big"\n' + "# padding\n" * (450 * 1024))  # ~4.4 MiB
    return path


@pytest.mark.parametrize("name, call, error, message", API_CASES, ids=[c[0] for c in API_CASES])
def test_library_rejects_hostile_input_clearly(name, call, error, message, files):
    t0 = time.perf_counter()
    with pytest.raises(error) as info:
        call(files)
    assert re.search(message, str(info.value)), f"{name}: {info.value!s} !~ {message!r}"
    assert not any(r in str(info.value) for r in RAW[1:]), str(info.value)
    assert time.perf_counter() - t0 < 10, f"{name} took {time.perf_counter() - t0:.1f} s"


def test_unknown_env_kwarg_is_both_a_type_and_a_value_error():
    with pytest.raises(TypeError, match="allowed"):
        gym.make("quadrace/Race-v0", bogus=1)
    with pytest.raises(ValueError, match="allowed"):
        gym.make("quadrace/Race-v0", bogus=1)


@pytest.mark.parametrize("damage", ["truncate", "flip"])
@pytest.mark.parametrize("frac", [0.05, 0.2, 0.35, 0.5, 0.65, 0.8, 0.95, 0.999])
def test_any_damage_to_an_npz_is_the_one_value_error(tmp_path, damage, frac):
    """Wherever the archive is cut or a byte flipped: ValueError (or, rarely, intact data)."""
    raw = trajectory_npz(tmp_path / "good.npz").read_bytes()
    at = int(frac * len(raw))
    (tmp_path / "bad.npz").write_bytes(raw[:at] if damage == "truncate" else flip(raw, at))
    try:
        data = read_npz(tmp_path / "bad.npz", required=("t", "pos"))
    except ValueError as exc:
        assert "bad.npz" in str(exc)
    else:  # a flip in a field's padding or a name can leave the arrays readable
        assert damage == "flip" and len(data["t"]) == 41


def test_plan_cache_replans_a_corrupt_entry(tmp_path, monkeypatch):
    """planners.cache promises to re-plan a corrupt entry; a stand-in planner counts the calls."""
    import planners.cache as cache
    from quadrace_env.trajectory import SampledTrajectory

    monkeypatch.setenv("QUADRACE_CACHE", str(tmp_path / "cache"))
    calls = []

    class _Result:
        class trajectory:  # noqa: N801 - stands in for a PlanResult's attribute
            @staticmethod
            def save(path, meta=None):
                trajectory_npz(Path(path))

    def fake_plan(course, options):
        calls.append(course.name)
        Path(cache.cache_dir()).mkdir(parents=True, exist_ok=True)
        return _Result

    monkeypatch.setattr(cache, "plan", fake_plan)
    course = course_from_dict(course_dict(gates=[GATE]))  # not a shipped course: planned
    assert isinstance(cache.cached_plan(course), SampledTrajectory) and len(calls) == 1
    cache.cached_plan(course)
    assert len(calls) == 1  # the entry is reused
    (entry,) = (tmp_path / "cache").glob("*.npz")
    raw = entry.read_bytes()
    for damaged in (raw[: len(raw) // 2], flip(raw, len(raw) // 3), b""):
        entry.write_bytes(damaged)
        traj = cache.cached_plan(course)
        assert traj.duration == 1.0
    assert len(calls) == 4  # each damaged entry re-planned, none crashed
    entry.unlink()
    entry.mkdir()
    with pytest.raises(ValueError, match="cache entry .* is a directory; remove it"):
        cache.cached_plan(course)


def test_a_course_without_gates_plans_instead_of_a_numpy_error():
    """The path stage has no waypoint to move (it used to stack an empty list)."""
    from planners.planner import PlanOptions, plan

    course = course_from_dict({"name": "hop", "start": {**START, "velocity": [0.0] * 3,
                                                        "acceleration": [0.0] * 3},
                               "finish": {**FINISH, "velocity": [0.0] * 3}})
    res = plan(course, PlanOptions(n_values=8, samples=200, path_rounds=1, max_iter=60))
    assert 0.5 < res.lap_time < 5.0  # a 2.2 m hop from rest to rest
    path_stage = next(s for s in res.stages if s.name == "path")
    assert "no interior waypoint" in path_stage.message
    end = res.trajectory.evaluate(np.array([res.lap_time])).pos[0]
    np.testing.assert_allclose(end, FINISH["position"], atol=1e-6)  # it ends at the finish


def test_valid_input_is_still_accepted(files, tmp_path):
    """The checks turn down none of what the toolkit ships or documents."""
    for cfg in sorted(CONFIG_DIR.glob("*.toml")):
        check_kwargs(load_config(cfg))  # every shipped config's kwargs are known
    assert parse_seeds("0,5", 3) == [0, 5] and parse_seeds(None, 1) == [1000]
    assert read_npz(files["good"], required=("t",)).files[0] == "t"
    env = gym.make("quadrace/Race-v0", episode_seconds=0.01, render_mode=None)
    assert env.unwrapped.core.max_steps == 1
    assert len(course_from_dict(_gates(MAX_GATES)).gates) == MAX_GATES
    edge = MAX_COURSE_EXTENT - GATE["outer_radius"]  # a rim exactly at the bound is accepted
    far = course_from_dict(course_dict(gates=[GATE, dict(GATE, position=[edge, 0.0, 0.0])]))
    assert gym.make("quadrace/Race-v0", course=far).unwrapped.core.n_gates == 2
    assert load_course(files["nogates"]).gates == ()
    # an output folder that does not exist yet is fine (it is made), as is an existing one
    from quadrace_env.io import check_output_dir, check_output_file

    assert check_output_dir(tmp_path / "new" / "deeper") == tmp_path / "new" / "deeper"
    assert not (tmp_path / "new").exists()  # checking makes nothing
    assert check_output_file(tmp_path / "a_dir" / "x.npz", option="--out").name == "x.npz"


@pytest.mark.parametrize("typo", ["n_steps = 256|n_step = 256",
                                  "net_arch = [32, 32]|net_arc = [32, 32]"])
def test_a_bad_algo_kwarg_leaves_no_run_folder(tmp_path, capsys, typo):
    """Checked (or the model made) before the run folder: nothing is left behind."""
    old, new = typo.split("|")
    cfg = tmp_path / "typo.toml"
    cfg.write_text((CONFIG_DIR / "smoke.toml").read_text().replace(old, new))
    run = tmp_path / "runs" / "r"
    assert train_main(["fit", "--config", str(cfg), "--run-dir", str(run), "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert re.search(r"\[algo_kwargs\].*(n_step|net_arc)", err), err
    assert not (tmp_path / "runs").exists()


