"""Hostile input: every bad argument, file or kwarg gets a clear error, never a raw traceback.

The cases are data, in the spirit of toppra's robustness suite: each names what it feeds in,
the error type it must raise (or, for a command line, a non-zero exit) and a regex of the
message, which must name the field or option and say what to give. A raw ``TypeError``,
``KeyError``, ``BadZipFile``, ``EOFError``, ``IsADirectoryError``, ``FileExistsError`` or numpy's
internal messages fail the case, as a hang or a silently wrong result would.

No case plans a real trajectory except the 2 m gateless hop (under a second); the plan cache
is tested with a stand-in planner.
"""

from __future__ import annotations

import ast
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import quadrace_env  # noqa: F401  (registers the ids)
from controllers.__main__ import main as controllers_main
from planners.__main__ import main as planners_main
from quadrace_env.__main__ import main as quadrace_main
from quadrace_env.course import MAX_GATES, MAX_OBSTACLES, CourseError, course_from_dict, load_course
from quadrace_env.envs.__main__ import main as envs_main
from quadrace_env.envs.base import EnvKwargError
from quadrace_env.io import read_npz
from train.__main__ import main as train_main
from train.config import CONFIG_DIR, ConfigError, check_kwargs, load_config
from train.evaluate import parse_seeds
from train.fit import RunError

ROOT = Path(__file__).resolve().parent.parent
RAW = ("Traceback", "BadZipFile:", "EOFError", "IsADirectoryError", "FileExistsError",
       "need at least one array", "object is not iterable", "unexpected keyword")

START = {"position": [0.0, 0.0, 0.0]}
FINISH = {"position": [0.0, 2.0, -1.0]}
GATE = {"position": [3.0, 0.0, 0.0], "inner_radius": 0.35, "outer_radius": 1.0, "length": 0.5}
OBSTACLE = {"centre": [3.0, 1.0, -1.0], "radius": 0.5}


def _course(**kw) -> dict:
    return {"name": "hostile", "start": START, "finish": FINISH, **kw}


def _trajectory_npz(path: Path, n: int = 41) -> Path:
    """A valid, tiny planner ``.npz``: 1 s of hover at the origin."""
    t = np.linspace(0.0, 1.0, n)
    z3, z1 = np.zeros((n, 3)), np.zeros(n)
    np.savez_compressed(path, t=t, pos=z3, vel=z3, acc=z3, jerk=z3, snap=z3, yaw=z1,
                        yaw_rate=z1, yaw_acc=z1, thrusts=np.full((n, 4), 1.7),
                        meta=np.array('{"course": "hostile"}'))
    return path


def _flip(raw: bytes, at: int) -> bytes:
    b = bytearray(raw)
    b[at] ^= 0xFF
    return bytes(b)


@pytest.fixture
def files(tmp_path):
    """Named paths the argv templates use: ``{dir}``, ``{file}``, ``{trunc}``, ..."""
    good = _trajectory_npz(tmp_path / "good.npz")
    raw = good.read_bytes()
    (tmp_path / "trunc.npz").write_bytes(raw[: len(raw) // 2])
    (tmp_path / "flip.npz").write_bytes(_flip(raw, len(raw) // 3))
    (tmp_path / "empty.npz").write_bytes(b"")
    (tmp_path / "text.npz").write_text("not an archive\n")
    (tmp_path / "a_dir").mkdir()
    (tmp_path / "a_file").write_text("x")
    (tmp_path / "garbage.toml").write_bytes(b"\x00\xff\xfe not toml")
    smoke = (CONFIG_DIR / "smoke.toml").read_text()
    (tmp_path / "env_typo.toml").write_text(smoke.replace("[env_kwargs]\n",
                                                          "[env_kwargs]\nbogus_kwarg = 1\n"))
    (tmp_path / "algo_typo.toml").write_text(smoke.replace("n_steps = 256", "n_step = 256"))
    (tmp_path / "no_env.toml").write_text(smoke.replace('env = "quadrace/Track-v0"',
                                                        'env = "quadrace/Nope-v9"'))
    (tmp_path / "nogates.toml").write_text(
        'name = "nogates"\ngates = []\n[start]\nposition = [0.0, 0.0, 0.0]\n'
        '[finish]\nposition = [0.0, 2.0, -1.0]\n')
    return {p.stem if p.is_file() else p.name: str(p) for p in tmp_path.iterdir()} | {
        "tmp": str(tmp_path), "dir": str(tmp_path / "a_dir"), "file": str(tmp_path / "a_file"),
        "missing": str(tmp_path / "missing.npz")}


# ------------------------------------------------------------------------------------------
# command lines: (name, main, argv template, regex of stderr); each must exit non-zero
# ------------------------------------------------------------------------------------------
CLI_CASES = [
    # 1. no abbreviated options (argparse's default took --plan for --plan-thrust-limit)
    ("abbrev-controllers-plan", controllers_main,
     ["evaluate", "--course", "thesis-8.1", "--controller", "se3", "--plan", "5", "--out",
      "{tmp}/r.json"], r"unrecognized arguments: --plan 5"),
    ("abbrev-planners-ou", planners_main, ["plan", "--course", "thesis-8.1", "--ou", "{tmp}/x"],
     r"required: --out|unrecognized arguments: --ou"),
    ("abbrev-train-run", train_main, ["fit", "--config", "smoke", "--run", "{tmp}/r"],
     r"required: --run-dir|unrecognized arguments: --run"),
    ("abbrev-sr-rrt", planners_main, ["sr-examples", "--rrt", "3"],
     r"unrecognized arguments: --rrt 3"),
    # 2. outputs checked before any work
    ("plan-out-is-a-directory", planners_main, ["plan", "--course", "thesis-8.1", "--out", "{dir}"],
     r"argument --out: .*a_dir is a directory; give a \.npz file path"),
    ("optimal-out-is-a-directory", planners_main,
     ["optimal", "--course", "thesis-8.1", "--out", "{dir}"], r"--out: .*is a directory"),
    ("animate-out-is-a-directory", planners_main, ["animate", "{good}", "--out", "{dir}"],
     r"--out: .*is a directory; give a \.gif, \.mp4 or \.png file path"),
    ("evaluate-out-is-a-directory", controllers_main,
     ["evaluate", "--course", "thesis-8.1", "--controller", "se3", "--out", "{dir}"],
     r"--out: .*is a directory; give a \.json file path"),
    ("quadrace-demo-out-is-a-file", quadrace_main, ["demo", "--out", "{file}"],
     r"--out: .*a_file is an existing file, not a folder; give a folder path"),
    ("planners-demo-out-is-a-file", planners_main, ["demo", "--out", "{file}"],
     r"--out: .*is an existing file, not a folder"),
    ("controllers-demo-out-is-a-file", controllers_main, ["demo", "--out", "{file}"],
     r"--out: .*is an existing file, not a folder"),
    ("envs-demo-out-is-a-file", envs_main, ["demo", "--out", "{file}"],
     r"--out: .*is an existing file, not a folder"),
    ("train-run-dir-is-a-file", train_main, ["fit", "--config", "smoke", "--run-dir", "{file}"],
     r"--run-dir: .*a_file is an existing file, not a folder"),
    ("train-evaluate-out-is-a-file", train_main,
     ["evaluate", "--run-dir", "{tmp}", "--out", "{file}"], r"--out: .*is an existing file"),
    ("plan-out-under-a-file", planners_main,
     ["plan", "--course", "thesis-8.1", "--out", "{file}/sub/x.npz"],
     r"--out: .*a_file is a file, so no folder can be made there"),
    ("demo-out-under-a-file", quadrace_main, ["demo", "--out", "{file}/sub"],
     r"--out: .*a_file is a file, so no folder can be made there"),
    # 3. a --plan that is missing is an error naming it, not the cached plan flown instead
    ("controllers-demo-missing-plan", controllers_main, ["demo", "--plan", "{missing}",
                                                         "--out", "{tmp}/d"],
     r"--plan: trajectory file .*missing\.npz does not exist"),
    ("envs-demo-missing-plan", envs_main, ["demo", "--plan", "{missing}", "--out", "{tmp}/d"],
     r"reference=.*missing\.npz.*no such file"),
    # 4. counts >= 1, seeds >= 0
    ("sr-rrt-seeds-negative", planners_main, ["sr-examples", "--rrt-seeds", "-1"],
     r"--rrt-seeds: must be an integer >= 1 \(got -1\)"),
    ("sr-rrt-seeds-zero", planners_main, ["sr-examples", "--rrt-seeds", "0"],
     r"--rrt-seeds: must be an integer >= 1 \(got 0\)"),
    ("sr-seed-negative", planners_main, ["sr-examples", "--seed", "-3"],
     r"--seed: must be an integer >= 0 \(got -3\)"),
    ("animate-frames-zero", planners_main, ["animate", "{good}", "--frames", "0", "--out",
                                            "{tmp}/a.gif"], r"--frames: must be an integer >= 1"),
    ("animate-fps-nan", planners_main, ["animate", "{good}", "--fps", "nan", "--out",
                                        "{tmp}/a.gif"], r"--fps: must be a finite number > 0"),
    ("envs-demo-frames-zero", envs_main, ["demo", "--frames", "0"],
     r"--frames: must be an integer >= 1"),
    ("train-timesteps-zero", train_main, ["fit", "--config", "smoke", "--timesteps", "0",
                                          "--run-dir", "{tmp}/r"], r"--timesteps: must be an"),
    # 5. truncated / corrupt .npz
    ("animate-truncated", planners_main, ["animate", "{trunc}", "--out", "{tmp}/a.png"],
     r"trunc\.npz: not a readable \.npz .*truncated or corrupt"),
    ("animate-bit-flipped", planners_main, ["animate", "{flip}", "--out", "{tmp}/a.png"],
     r"flip\.npz: not a readable \.npz"),
    ("animate-directory", planners_main, ["animate", "{dir}", "--out", "{tmp}/a.png"],
     r"a_dir is a directory"),
    ("controllers-demo-truncated-plan", controllers_main, ["demo", "--plan", "{trunc}",
                                                           "--out", "{tmp}/d"],
     r"--plan: .*trunc\.npz: not a readable \.npz"),
    ("controllers-demo-empty-plan", controllers_main, ["demo", "--plan", "{empty}",
                                                       "--out", "{tmp}/d"],
     r"--plan: .*empty\.npz: not a readable \.npz"),
    # 7. misleading messages
    ("train-evaluate-episodes-zero", train_main, ["evaluate", "--run-dir", "{tmp}",
                                                  "--episodes", "0"],
     r"--episodes: must be an integer >= 1 \(got 0\)"),
    ("plan-heading-tol-deg-range", planners_main,
     ["plan", "--course", "thesis-8.1", "--heading-tol-deg", "200", "--out", "{tmp}/x.npz"],
     r"--heading-tol-deg must be in \(0, 180\] degrees \(got 200\)"),
    ("plan-heading-tol-deg-direct", planners_main,
     ["plan", "--course", "thesis-8.1", "--heading", "optimised", "--method", "direct",
      "--heading-tol-deg", "120", "--out", "{tmp}/x.npz"],
     r"needs --heading-tol-deg < 90 degrees \(got 120\)"),
    ("plan-heading-tol-deg-nan", planners_main,
     ["plan", "--course", "thesis-8.1", "--heading-tol-deg", "nan", "--out", "{tmp}/x.npz"],
     r"--heading-tol-deg must be in \(0, 180\] degrees"),
    ("train-garbage-config", train_main, ["fit", "--config", "{garbage}", "--run-dir", "{tmp}/r"],
     r"config .*garbage\.toml: not valid TOML"),
    ("train-env-kwargs-typo", train_main, ["fit", "--config", "{env_typo}", "--run-dir",
                                           "{tmp}/r"],
     r"env_typo\.toml: \[env_kwargs\]: unknown key\(s\) \['bogus_kwarg'\].*allowed: .*course"),
    ("train-algo-kwargs-typo", train_main, ["fit", "--config", "{algo_typo}", "--run-dir",
                                            "{tmp}/r"],
     r"\[algo_kwargs\]: unknown key\(s\) \['n_step'\].*allowed: .*n_steps"),
    ("train-unregistered-env", train_main, ["fit", "--config", "{no_env}", "--run-dir", "{tmp}/r"],
     r"env 'quadrace/Nope-v9' is not a registered environment.*quadrace/Track-v0"),
    ("train-env-kwargs-json-typo", train_main,
     ["fit", "--config", "smoke", "--env-kwargs", '{{"corse": "thesis-8.1"}}', "--run-dir",
      "{tmp}/r"], r"\[env_kwargs\]: unknown key\(s\) \['corse'\]"),
    # 6. courses on the command line
    ("plan-course-is-a-directory", planners_main, ["plan", "--course", "{dir}", "--out",
                                                   "{tmp}/x.npz"],
     r"course '.*a_dir' is a directory; give a course TOML file"),
]


def _run_cli(main, argv):
    try:
        return main(argv)
    except SystemExit as exc:  # argparse's errors
        return exc.code


@pytest.mark.parametrize("name, main, argv, message", CLI_CASES, ids=[c[0] for c in CLI_CASES])
def test_cli_rejects_hostile_input_clearly(name, main, argv, message, files, capsys):
    rc = _run_cli(main, [a.format(**files) for a in argv])
    err = capsys.readouterr().err
    assert rc not in (0, None), f"{name}: exit status {rc}, stderr {err!r}"
    assert re.search(message, err), f"{name}: stderr {err!r} does not match {message!r}"
    assert not any(r in err for r in RAW), err


def test_cli_checks_outputs_before_any_work_in_a_subprocess(files):
    """The real ``python -m planners plan --out DIR`` fails at once (it used to plan first)."""
    t0 = time.perf_counter()
    out = subprocess.run([sys.executable, "-m", "planners", "plan", "--course", "thesis-8.1",
                          "--out", files["dir"]], capture_output=True, text=True, timeout=60,
                         cwd=ROOT)
    assert out.returncode == 2
    assert "is a directory; give a .npz file path" in out.stderr
    assert time.perf_counter() - t0 < 30  # the import alone, not the ~20 s plan


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0,
                    reason="root writes in any folder whatever its mode")
def test_unwritable_output_folder_is_a_clear_error(tmp_path, capsys):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        assert _run_cli(planners_main, ["plan", "--course", "thesis-8.1", "--out",
                                        str(locked / "x.npz")]) == 2
        assert "cannot write in" in capsys.readouterr().err
    finally:
        locked.chmod(0o700)


def test_every_parser_refuses_abbreviations():
    """Every ``ArgumentParser`` of the toolkit is quadrace_env.cli's or says allow_abbrev=False."""
    offenders = []
    for folder in ("quadrace_env", "planners", "controllers", "train", "studies", "benchmarks"):
        for path in (ROOT / folder).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text())):
                if not (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
                        and node.func.attr == "ArgumentParser"
                        and isinstance(node.func.value, ast.Name)
                        and node.func.value.id == "argparse"):
                    continue
                if not any(k.arg == "allow_abbrev" and isinstance(k.value, ast.Constant)
                           and k.value.value is False for k in node.keywords):
                    offenders.append(f"{path.relative_to(ROOT)}:{node.lineno}")
    assert offenders == [], offenders


# ------------------------------------------------------------------------------------------
# the library: (name, callable(files), expected error type, regex of the message)
# ------------------------------------------------------------------------------------------
def _gates(n):
    return _course(gates=[GATE] * n)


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
    ("trajectory-one-sample", lambda f: _load_trajectory(_trajectory_npz(
        Path(f["tmp"]) / "one.npz", n=1)), ValueError, r"field 't' must be a 1-D array of >= 2"),
    # 6. courses
    ("course-obstacles-int", lambda f: course_from_dict(_course(obstacles=5)), CourseError,
     r"obstacles must be an array of tables \(\[\[obstacles\]\]\) \(got int 5\)"),
    ("course-gates-int", lambda f: course_from_dict(_course(gates=5)), CourseError,
     r"gates must be an array of tables"),
    ("course-obstacles-table", lambda f: course_from_dict(_course(obstacles=OBSTACLE)),
     CourseError, r"obstacles must be an array of tables .*got dict"),
    ("course-not-a-table", lambda f: course_from_dict([1, 2]), CourseError,
     r"a course must be a table \(got list\)"),
    ("course-200k-gates", lambda f: course_from_dict(_gates(200_000)), CourseError,
     rf"200000 gates; a course may have at most {MAX_GATES} .*MAX_GATES"),
    ("course-200k-obstacles", lambda f: course_from_dict(_course(obstacles=[OBSTACLE] * 200_000)),
     CourseError, rf"200000 obstacles; a course may have at most {MAX_OBSTACLES}"),
    ("course-file-too-big", lambda f: load_course(_big_course_file(f)), CourseError,
     r"big\.toml' is 4\.\d MiB; a course file may be at most 4 MiB"),
    ("course-directory", lambda f: load_course(f["dir"]), CourseError, r"is a directory"),
    ("race-no-gates", lambda f: gym.make("quadrace/Race-v0", course=f["nogates"]), ValueError,
     r"has no gates; Race-v0 needs at least one"),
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
    ("train-eval-env-typo", lambda f: check_kwargs(load_config("smoke").with_overrides(
        eval_env_kwargs={"wind_sped": 3.0})), ConfigError,
     r"\[eval_env_kwargs\]: unknown key\(s\) \['wind_sped'\]"),
    ("train-fit-run-dir-is-a-file", lambda f: _fit(load_config("smoke"), f["file"]), RunError,
     r"run_dir .*a_file is an existing file, not a folder"),
    ("train-seeds-empty", lambda f: parse_seeds(",", 3), ValueError,
     r"--seeds ',': give at least one seed"),
    ("train-episodes-zero", lambda f: parse_seeds(None, 0), ValueError,
     r"--episodes must be an integer >= 1 \(got 0\)"),
]


def _load_trajectory(path):
    from planners.trajectory import load_trajectory

    return load_trajectory(path)


def _load_flight_log(path):
    from quadrace_env.flightlog import load_flight_log

    return load_flight_log(path)


def _load_reference(path):
    from planners.references import load_reference_file

    return load_reference_file(path)


def _fit(cfg, run_dir):
    from train.fit import fit

    return fit(cfg, run_dir, progress_bar=False)


def _strings_npz(f) -> Path:
    path = _trajectory_npz(Path(f["tmp"]) / "strings.npz")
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
    raw = _trajectory_npz(tmp_path / "good.npz").read_bytes()
    at = int(frac * len(raw))
    (tmp_path / "bad.npz").write_bytes(raw[:at] if damage == "truncate" else _flip(raw, at))
    try:
        data = read_npz(tmp_path / "bad.npz", required=("t", "pos"))
    except ValueError as exc:
        assert "bad.npz" in str(exc)
    else:  # a flip in a field's padding or a name can leave the arrays readable
        assert damage == "flip" and len(data["t"]) == 41


def test_plan_cache_replans_a_corrupt_entry(tmp_path, monkeypatch):
    """planners.cache promises to re-plan a corrupt entry; a stand-in planner counts the calls."""
    import planners.cache as cache
    from planners.trajectory import SampledTrajectory

    monkeypatch.setenv("QUADRACE_CACHE", str(tmp_path / "cache"))
    calls = []

    class _Result:
        class trajectory:  # noqa: N801 - stands in for a PlanResult's attribute
            @staticmethod
            def save(path, meta=None):
                _trajectory_npz(Path(path))

    def fake_plan(course, options):
        calls.append(course.name)
        Path(cache.cache_dir()).mkdir(parents=True, exist_ok=True)
        return _Result

    monkeypatch.setattr(cache, "plan", fake_plan)
    course = course_from_dict(_course(gates=[GATE]))  # not a shipped course: planned
    assert isinstance(cache.cached_plan(course), SampledTrajectory) and len(calls) == 1
    cache.cached_plan(course)
    assert len(calls) == 1  # the entry is reused
    (entry,) = (tmp_path / "cache").glob("*.npz")
    raw = entry.read_bytes()
    for damaged in (raw[: len(raw) // 2], _flip(raw, len(raw) // 3), b""):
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
