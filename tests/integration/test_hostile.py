"""Hostile input: every bad argument, file or kwarg gets a clear error, never a raw traceback.

The cases are data, in the spirit of toppra's robustness suite: each names what it feeds in,
the error type it must raise (or, for a command line, a non-zero exit) and a regex of the
message, which must name the field or option and say what to give. A raw ``TypeError``,
``KeyError``, ``BadZipFile``, ``EOFError``, ``IsADirectoryError``, ``FileExistsError`` or numpy's
internal messages fail the case, as a hang or a silently wrong result would.

Faults are injected too: every command's outputs in an unwritable folder, a full disk under
each atomic write (the earlier file is kept whole), a SIGKILL between a checkpoint's write and
its rename (the run resumes, losing no complete checkpoint), a failing checkpoint write (a
clear error; the last complete checkpoint intact) and a plan killed before its cache entry's
rename (no entry; the next call plans again). A Ray cluster address where nothing answers
fails in seconds, before Ray's minutes of connection retries. Generated inputs (hypothesis) are in
tests/integration/test_hostile_properties.py.

No case plans a real trajectory except the 2 m gateless hop (under a second); the corrupt
cache entries are tested with a stand-in planner. The training faults run a 128-step fit
(marked slow: tens of seconds).
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import errno
import importlib.util
import json
import os
import re
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import quadrace_env  # noqa: F401  (registers the ids)
import quadrace_env.io as io_module
from controllers.__main__ import main as controllers_main
from planners.__main__ import main as planners_main
from quadrace_env.__main__ import main as quadrace_main
from quadrace_env.cli import report_errors
from quadrace_env.course import (
    MAX_GATES,
    MAX_OBSTACLES,
    Boundary,
    CourseError,
    course_from_dict,
    load_course,
)
from quadrace_env.envs.__main__ import main as envs_main
from quadrace_env.envs.base import ResetNeededError
from quadrace_env.envs.kwargs import MAX_COURSE_EXTENT, EnvKwargError
from quadrace_env.io import read_npz
from studies.__main__ import main as studies_main
from tests.paths import ROOT
from train.__main__ import main as train_main
from train.config import CONFIG_DIR, ConfigError, check_kwargs, load_config
from train.evaluate import parse_seeds
from train.fit import RUN_SCHEMA, RunError, find_checkpoint, read_run_meta

RAW = ("Traceback", "BadZipFile:", "EOFError", "IsADirectoryError", "FileExistsError",
       "need at least one array", "object is not iterable", "unexpected keyword")

START = {"position": [0.0, 0.0, 0.0]}
FINISH = {"position": [0.0, 2.0, -1.0]}
GATE = {"position": [3.0, 0.0, 0.0], "inner_radius": 0.35, "outer_radius": 1.0, "length": 0.5}
OBSTACLE = {"centre": [3.0, 1.0, -1.0], "radius": 0.5}
#: a 2.2 m gateless hop from rest to rest: plans in under a second
HOP_TOML = ('name = "hop"\n[start]\nposition = [0.0, 0.0, 0.0]\nvelocity = [0.0, 0.0, 0.0]\n'
            'acceleration = [0.0, 0.0, 0.0]\n[finish]\nposition = [0.0, 2.0, -1.0]\n'
            'velocity = [0.0, 0.0, 0.0]\n')


def _course(**kw) -> dict:
    return {"name": "hostile", "start": START, "finish": FINISH, **kw}


def _run_meta(**kw) -> dict:
    """A schema-1 ``meta.json`` of a run (what ``train fit`` writes)."""
    entry = {"command": ["fit"], "started": "Fri Dec 18 10:00:00 2026", "version": "0.1.0",
             "git_commit": None, "resumed_from_step": None, "checkpoint": None,
             "evaluated_on_resume": False}
    return {"schema": RUN_SCHEMA, "schema_version": 1, "version": "0.1.0", "git_commit": None,
            "command": ["fit"], "started": entry["started"], "history": [entry], **kw}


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
    (tmp_path / "far.toml").write_text(  # loads (finite numbers), refused by the envs
        'name = "far"\n[start]\nposition = [0.0, 0.0, 0.0]\n[finish]\nposition = [0.0, 2.0, '
        '-1.0]\n[[gates]]\nposition = [1e300, 0.0, 0.0]\ninner_radius = 0.35\n'
        'outer_radius = 1.0\nlength = 0.5\n')
    # run folders: not a run (a stray file; another tool's or a corrupt meta.json), a run
    for name, meta in (("stray_dir", None), ("foreign_meta", '{"tool": "other"}\n'),
                       ("corrupt_meta", '{"schema": "quadr'), ("a_run", json.dumps(_run_meta()))):
        (tmp_path / name).mkdir()
        (tmp_path / name / ("notes.txt" if meta is None else "meta.json")).write_text(meta or "x")
    (tmp_path / "a_run" / "config.json").write_text(json.dumps(load_config("smoke").to_dict()))
    # a folder where every file a command writes in its output folder is a folder instead
    for name in ("step_response.png", "track_env.png", "flight.png", "reproduce.json",
                 "plan.npz", "evaluation.json", "runs.json", "reachable_sets.png", "policy.pt",
                 "reproducibility.json"):
        (tmp_path / "blocked" / name).mkdir(parents=True)
    # study outputs: an earlier run's checkpoint, a corrupt one, one of another shape
    for name, text in (("a_study", json.dumps({"config": {}, "runs": {}})),
                       ("corrupt_study", '{"config": '), ("list_study", "[]")):
        (tmp_path / name).mkdir()
        (tmp_path / name / "runs.json").write_text(text)
    (tmp_path / "a_study" / "policy.pt").write_text("an earlier policy")
    (tmp_path / "list_study" / "reproducibility.json").write_text("[]")
    (tmp_path / "plans.json").write_text(json.dumps({"rows": [{"heading": "velocity",
                                                               "scale": 1.0}]}))
    (tmp_path / "bad_rows.json").write_text(json.dumps({"rows": 5}))
    (tmp_path / "grid.json").write_text(json.dumps({"config": {}, "rows": {}}))
    (tmp_path / "run_eval_file").mkdir()  # train evaluate's default output is a file there
    (tmp_path / "run_eval_file" / "config.json").write_text((tmp_path / "a_run" / "config.json")
                                                            .read_text())
    (tmp_path / "run_eval_file" / "evaluation").write_text("x")
    (tmp_path / "hop.toml").write_text(HOP_TOML)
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
    ("abbrev-studies-work", studies_main, ["run", "heading_knots", "--work", "2"],
     r"unrecognized arguments: --work 2"),  # not --workers: it goes to the study, which refuses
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
    # 2b. the files a command writes in its output folder: none may be a folder there
    ("quadrace-demo-output-is-a-directory", quadrace_main, ["demo", "--out", "{blocked}"],
     r"--out: .*blocked/step_response\.png is a directory, where this command writes its file "
     r"'step_response\.png'; remove it or choose another"),
    ("envs-demo-output-is-a-directory", envs_main, ["demo", "--out", "{blocked}"],
     r"--out: .*blocked/track_env\.png is a directory, where this command writes"),
    ("controllers-demo-output-is-a-directory", controllers_main, ["demo", "--out", "{blocked}"],
     r"--out: .*blocked/flight\.png is a directory"),
    ("controllers-reproduce-output-is-a-directory", controllers_main,
     ["reproduce", "--out", "{blocked}"], r"--out: .*blocked/reproduce\.json is a directory"),
    ("planners-demo-output-is-a-directory", planners_main, ["demo", "--out", "{blocked}"],
     r"--out: .*blocked/plan\.npz is a directory"),
    ("planners-reproduce-output-is-a-directory", planners_main,
     ["reproduce", "--out", "{blocked}"], r"--out: .*blocked/reproduce\.json is a directory"),
    ("train-evaluate-output-is-a-directory", train_main,
     ["evaluate", "--run-dir", "{tmp}", "--out", "{blocked}"],
     r"--out: .*blocked/evaluation\.json is a directory"),
    ("train-evaluate-default-out-is-a-file", train_main, ["evaluate", "--run-dir",
                                                          "{run_eval_file}"],
     r"--out .*run_eval_file/evaluation is an existing file, not a folder"),  # before load_run
    ("evaluate-plot-is-a-directory", controllers_main,
     ["evaluate", "--course", "thesis-8.1", "--controller", "se3", "--plot", "{dir}", "--out",
      "{tmp}/r.json"], r"--plot: .*a_dir is a directory; give a \.png file path"),
    ("evaluate-log-is-a-directory", controllers_main,
     ["evaluate", "--course", "thesis-8.1", "--controller", "se3", "--log", "{dir}", "--out",
      "{tmp}/r.json"], r"--log: .*a_dir is a directory; give a \.npz file path"),
    ("plan-out-is-a-device", planners_main, ["plan", "--course", "thesis-8.1", "--out",
                                             os.devnull],  # as root the rename replaced it
     r"--out: /dev/null is not a regular file \(a device, pipe or socket\); give a \.npz file"),
    ("evaluate-log-is-a-device", controllers_main,
     ["evaluate", "--course", "thesis-8.1", "--controller", "se3", "--log", os.devnull, "--out",
      "{tmp}/r.json"], r"--log: /dev/null is not a regular file"),
    ("animate-out-suffix", planners_main, ["animate", "{good}", "--out", "{tmp}/a.txt"],
     r"--out must end in \.gif, \.mp4 or \.png \(got 'a\.txt'\)"),  # its name, not a temporary's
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
    ("plan-path-variables-unknown", planners_main,
     ["plan", "--course", "thesis-8.1", "--path-variables", "knots", "--out", "{tmp}/x.npz"],
     r"--path-variables: invalid choice: 'knots'"),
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
    ("train-env-kwargs-not-json", train_main,
     ["fit", "--config", "smoke", "--env-kwargs", "{{nope", "--run-dir", "{tmp}/r"],
     r"--env-kwargs '\{nope' is not JSON \(Expecting property name"),
    # 8. run folders: fit starts only in a new or empty folder, --resume only in a run
    ("train-fit-non-empty-folder", train_main,
     ["fit", "--config", "smoke", "--run-dir", "{stray_dir}"],
     r"stray_dir is not empty and is not a run folder .*no meta\.json marker.*--overwrite"),
    ("train-fit-foreign-meta", train_main,
     ["fit", "--config", "smoke", "--run-dir", "{foreign_meta}"],
     r"foreign_meta is not empty and is not a run folder"),
    ("train-fit-corrupt-meta", train_main,
     ["fit", "--config", "smoke", "--run-dir", "{corrupt_meta}"],
     r"corrupt_meta/meta\.json is not a readable run marker .*restore it .*--overwrite"),
    ("train-fit-existing-run", train_main, ["fit", "--config", "smoke", "--run-dir", "{a_run}"],
     r"a_run already holds a run \(its meta\.json\); pass --resume .*--overwrite"),
    ("train-fit-shipped-pretrained", train_main,
     ["fit", "--config", "track_residual", "--run-dir",
      str(ROOT / "train" / "pretrained" / "track_residual")],
     r"is a pretrained run shipped with the package.*--overwrite to retrain it in place"),
    ("train-resume-not-a-run", train_main,
     ["fit", "--config", "smoke", "--run-dir", "{stray_dir}", "--resume"],
     r"not a run folder .*nothing to resume; start without --resume"),
    ("train-resume-no-checkpoint", train_main,
     ["fit", "--config", "smoke", "--run-dir", "{a_run}", "--resume"],
     r"no checkpoint to resume from \(.*holds no step_<N> checkpoint folder\).*--overwrite"),
    ("train-resume-shipped-pretrained", train_main,
     ["fit", "--config", "track_residual", "--run-dir",
      str(ROOT / "train" / "pretrained" / "track_residual"), "--resume"],
     r"no checkpoint to resume from .*left as it is"),
    ("train-resume-and-overwrite", train_main,
     ["fit", "--config", "smoke", "--run-dir", "{a_run}", "--resume", "--overwrite"],
     r"argument --overwrite: not allowed with argument --resume"),
    # 6. courses on the command line
    ("plan-course-is-a-directory", planners_main, ["plan", "--course", "{dir}", "--out",
                                                   "{tmp}/x.npz"],
     r"course '.*a_dir' is a directory; give a course TOML file"),
    # 6b. numbers the option types let through (a NaN, a latency of years, a time off the input)
    ("optimal-ground-nan", planners_main, ["optimal", "--course", "thesis-8.1", "--ground", "nan",
                                           "--out", "{tmp}/o.npz"],
     r"--ground: must be a finite number \(got nan\)"),  # was a CasADi RuntimeError traceback
    ("optimal-max-rate-zero", planners_main, ["optimal", "--course", "thesis-8.1", "--max-rate",
                                              "0", "--out", "{tmp}/o.npz"],
     r"--max-rate: must be a finite number > 0"),  # was 160 s of IPOPT to its iteration limit
    ("optimal-starts-nan", planners_main, ["optimal", "--course", "thesis-8.1", "--starts", "0",
                                           "nan", "--out", "{tmp}/o.npz"],
     r"--starts: must be a finite number \(got nan\)"),  # was scipy's "zero norm quaternions"
    ("optimal-thrust-limit-above-the-rotor", planners_main, ["optimal", "--course",
                                                            "thesis-8.1", "--thrust-limit",
                                                            "13", "--out", "{tmp}/o.npz"],
     r"--thrust-limit 13 N: give a rotor limit above the hover thrust 10.644 N and at most"),
    ("plan-thrust-limit-below-hover", planners_main, ["plan", "--course", "thesis-8.1",
                                                     "--thrust-limit", "10", "--out",
                                                     "{tmp}/p.npz"],
     r"thrust_max 10 N: give a rotor limit above the hover thrust"),  # was stage 1's failure
    ("optimal-thrust-limit-below-hover", planners_main, ["optimal", "--course", "thesis-8.1",
                                                        "--thrust-limit", "10", "--out",
                                                        "{tmp}/o.npz"],
     r"--thrust-limit 10 N: give a rotor limit above the hover thrust"),
    ("animate-time-nan", planners_main, ["animate", "{good}", "--time", "nan", "--out",
                                         "{tmp}/a.png"], r"--time: must be a finite number"),
    ("animate-time-beyond-the-input", planners_main,
     ["animate", "{good}", "--course", "thesis-8.1", "--time", "99", "--out", "{tmp}/a.png"],
     r"--time 99 s is outside the first input \(.*good\.npz: 0 to 1 s\)"),  # drawn at its end
    ("animate-time-negative", planners_main,
     ["animate", "{good}", "--course", "thesis-8.1", "--time", "-5", "--out", "{tmp}/a.png"],
     r"--time -5 s is outside the first input"),
    ("animate-time-with-a-gif", planners_main,
     ["animate", "{good}", "--course", "thesis-8.1", "--time", "0.5", "--out", "{tmp}/a.gif"],
     r"--time picks the instant of a \.png snapshot"),  # was ignored
    ("plan-course-empty", planners_main, ["plan", "--course", "", "--out", "{tmp}/x.npz"],
     r"course name is empty; give a shipped name"),  # was "course '' is a directory"
    ("evaluate-noise-nan", controllers_main,
     ["evaluate", "--course", "thesis-6.2", "--controller", "se3", "--position-noise", "nan",
      "--out", "{tmp}/r.json"],
     r"--position-noise must be a finite number >= 0 m \(got nan\)"),  # "wrench contains NaN"
    ("evaluate-latency-nan", controllers_main,
     ["evaluate", "--course", "thesis-6.2", "--controller", "se3", "--latency", "nan", "--out",
      "{tmp}/r.json"], r"--latency must be in \[0, 1\] s \(got nan\)"),  # "float NaN to integer"
    ("evaluate-latency-huge", controllers_main,
     ["evaluate", "--course", "thesis-6.2", "--controller", "se3", "--latency", "1e9", "--out",
      "{tmp}/r.json"], r"--latency must be in \[0, 1\] s"),  # was a MemoryError traceback
    ("evaluate-moment-nan", controllers_main,
     ["evaluate", "--course", "thesis-6.2", "--controller", "leso", "--moment-disturbance", "nan",
      "0", "0", "--out", "{tmp}/r.json"],
     r"--moment-disturbance must be finite numbers, N m \(got \[nan, 0\.0, 0\.0\]\)"),  # flown to a crash
    ("evaluate-plot-suffix", controllers_main,
     ["evaluate", "--course", "thesis-6.2", "--controller", "se3", "--plot", "{tmp}/r.txt",
      "--out", "{tmp}/r.json"],
     r"--plot must end in \.png, \.pdf, \.svg \(got 'r\.txt'\)"),  # matplotlib's, after flying
    ("controllers-demo-wind-nan", controllers_main, ["demo", "--wind-speed", "nan", "--out",
                                                     "{tmp}/d"],
     r"--wind-speed: must be a finite number > 0"),
    ("controllers-demo-plan-of-another-course", controllers_main,
     ["demo", "--course", "thesis-6.2", "--plan", "{good}", "--out", "{tmp}/d"],
     r"--plan .*good\.npz was planned for course 'hostile', not --course 'thesis-6\.2'"),  # flown
    # 10. the studies: outputs checked before any work, an earlier run never overwritten
    ("study-out-is-a-file", studies_main, ["run", "heading_knots", "--out", "{file}"],
     r"--out: .*a_file is an existing file, not a folder"),
    ("study-checkpoint-is-a-directory", studies_main, ["run", "mapping_values", "--out",
                                                       "{blocked}"],
     r"--out: .*blocked/runs\.json is a directory, where this command writes its file"),
    ("study-over-an-earlier-run", studies_main, ["run", "heading_knots", "--out", "{a_study}"],
     r"a_study/runs\.json holds an earlier run; pass --resume to continue it, --overwrite to "
     r"start afresh"),
    ("study-over-an-earlier-run-wind", studies_main, ["run", "controller_wind", "--out",
                                                      "{a_study}"],
     r"a_study/runs\.json holds an earlier run; pass --resume"),
    ("study-resume-and-overwrite", studies_main, ["run", "heading_knots", "--out", "{a_study}",
                                                  "--resume", "--overwrite"],
     r"argument --overwrite: not allowed with argument --resume"),
    ("study-resume-corrupt", studies_main, ["run", "heading_knots", "--out", "{corrupt_study}",
                                            "--resume"],
     r"corrupt_study/runs\.json: corrupt JSON"),
    ("study-resume-not-a-checkpoint", studies_main, ["run", "mapping_values", "--out",
                                                     "{list_study}", "--resume"],
     r"list_study/runs\.json is not this command's checkpoint \(no seed, runs\)"),
    ("study-resume-other-settings", studies_main, ["run", "heading_knots", "--out", "{a_study}",
                                                   "--resume"],
     r"a_study/runs\.json was made with other settings \{\}; use another --out"),
    ("study-trajectories-zero", studies_main, ["run", "heading_knots", "--trajectories", "0"],
     r"--trajectories: must be an integer >= 1 \(got 0\)"),
    ("study-seed-negative", studies_main, ["run", "mapping_values", "--seed", "-1"],
     r"--seed: must be an integer >= 0 \(got -1\)"),  # was SeedSequence's error, mid-run
    ("study-tolerance-zero", studies_main, ["run", "heading_knots", "--tols", "0.3", "0"],
     r"--tols: must be a finite number > 0 \(got 0\)"),  # every heading failed, silently
    ("study-knots-one", studies_main, ["run", "heading_knots", "--knots", "1"],
     r"--knots: must be an integer >= 2 \(got 1\)"),
    ("study-iterations-zero", studies_main, ["run", "mapping_values", "--iterations", "0"],
     r"--iterations: must be an integer >= 1"),
    ("study-wind-negative", studies_main, ["run", "controller_wind", "--speeds", "-3"],
     r"--speeds: must be a finite number > 0 \(got -3\)"),  # was flown at 0.001 m/s, silently
    ("study-wind-seeds-zero", studies_main, ["run", "controller_wind", "--seeds", "0"],
     r"--seeds: must be an integer >= 1"),
    ("study-wind-missing-course", studies_main, ["run", "controller_wind", "--course",
                                                 "{tmp}/nope.toml", "--out", "{tmp}/cw"],
     r"controller_wind failed: course file .*nope\.toml' does not exist"),
    ("study-grid-plot-suffix", studies_main, ["run", "boundary_search", "--plot", "{tmp}/g.json"],
     r"--plot must end in \.png, \.pdf, \.svg \(got 'g\.json'\)"),  # was its own checkpoint
    ("study-grid-plot-is-a-directory", studies_main, ["run", "boundary_search", "--plot",
                                                      "{dir}"],
     r"--plot: .*a_dir is a directory; give a \.png file path"),
    ("study-grid-over-an-earlier-run", studies_main, ["run", "boundary_search", "--plot",
                                                      "{tmp}/grid.png"],
     r"grid\.json holds an earlier run; pass --resume .* or choose another --plot"),
    ("study-grid-size-zero", studies_main, ["run", "boundary_search", "--max-lambda", "0"],
     r"--max-lambda: must be an integer >= 1"),
    ("study-curves-zero", studies_main, ["run", "reachable_sets", "--n", "0"],
     r"--n: must be an integer >= 1 \(got 0\)"),  # was an IndexError
    ("study-curves-out-blocked", studies_main, ["run", "reachable_sets", "--out", "{blocked}"],
     r"blocked/reachable_sets\.png is a directory"),
    ("study-yaw-out-is-a-directory", studies_main, ["run", "yaw_authority", "--out", "{dir}"],
     r"--out: .*a_dir is a directory; give a \.json file path"),
    ("study-yaw-over-an-earlier-run", studies_main, ["run", "yaw_authority", "--out",
                                                     "{plans}"],
     r"plans\.json holds an earlier run; pass --resume"),
    ("study-yaw-resume-bad-rows", studies_main, ["run", "yaw_authority", "--out", "{bad_rows}",
                                                 "--resume"],
     r"bad_rows\.json: 'rows' must be a list of plans"),  # was a TypeError
    ("study-dagger-over-an-earlier-run", studies_main, ["run", "race_dagger", "--out",
                                                        "{a_study}"],
     r"a_study holds an earlier run \(policy\.pt\); pass --overwrite to replace it"),
    ("study-dagger-envs-zero", studies_main, ["run", "race_dagger", "--envs", "0"],
     r"--envs: must be an integer >= 1"),
    ("study-dagger-out-blocked", studies_main, ["run", "race_dagger", "--out", "{blocked}"],
     r"blocked/policy\.pt is a directory"),
    # 11. the benchmarks' scripts
    ("bench-controllers-seconds-inf", lambda a: _bench("bench_controllers").main(a),
     ["--seconds", "inf"], r"--seconds: must be a finite number > 0 \(got inf\)"),  # hung
    ("make-suite-obstacles-negative", lambda a: _bench("make_suite").main(a),
     ["--obstacles", "-1", "--dir", "{dir}/suite"], "--obstacles must be in 0-"),
    ("make-suite-obstacles-too-many", lambda a: _bench("make_suite").main(a),
     ["--seeds", "1", "--obstacles", "900", "--dir", "{dir}/suite"], "ask for fewer gates"),
    ("bench-dynamics-batch-zero", lambda a: _bench("bench_dynamics").main(a), ["--batches", "0"],
     r"--batches: must be an integer >= 1 \(got 0\)"),
    ("bench-dynamics-seconds-nan", lambda a: _bench("bench_dynamics").main(a),
     ["--seconds", "nan"], r"--seconds: must be a finite number > 0"),
    ("bench-repro-out-blocked", lambda a: _bench("bench_reproducibility").main(a),
     ["--out", "{blocked}"], r"blocked/reproducibility\.json is a directory"),
    ("bench-repro-docs-is-a-directory", lambda a: _bench("bench_reproducibility").main(a),
     ["--update-docs", "{dir}"], r"--update-docs: .*a_dir is a directory; give a \.md file"),
    ("bench-repro-docs-not-text", lambda a: _bench("bench_reproducibility").main(a),
     ["--update-docs", "{garbage}"], r"--update-docs .*garbage\.toml: cannot be read as text"),
    ("bench-repro-jobs-zero", lambda a: _bench("bench_reproducibility").main(a),
     ["--jobs", "0"], r"--jobs: must be an integer >= 1"),
    ("bench-repro-timeout-nan", lambda a: _bench("bench_reproducibility").main(a),
     ["--timeout", "nan"], r"--timeout: must be a finite number > 0"),
    ("bench-repro-resume-not-a-checkpoint",
     lambda a: report_errors("bench_reproducibility", _bench("bench_reproducibility").main, a),
     ["--out", "{list_study}", "--resume", "--kernels", "Nope"],
     r"list_study/reproducibility\.json: not a reproducibility\.json \(no 'runs' table\)"),
]


def test_a_resumed_checkpoint_clears_what_a_killed_write_left(tmp_path, capsys):
    ckpt = tmp_path / "runs.json"
    ckpt.write_text(json.dumps({"config": {}, "runs": {}}))
    stale = tmp_path / ".runs.k2j4.tmp.json"  # a kill between the write and its rename
    stale.write_text('{"config": {}, "ru')
    os.utime(stale, (time.time() - 7200, time.time() - 7200))
    assert io_module.resume_checkpoint(ckpt, resume=True, keys=("runs",)) == {"config": {},
                                                                              "runs": {}}
    assert sorted(tmp_path.iterdir()) == [ckpt]
    assert io_module.resume_checkpoint(ckpt, resume=False, overwrite=True) is None
    assert f"note: --overwrite: {ckpt} (an earlier run) is replaced" in capsys.readouterr().out


def test_every_study_runs_as_a_script_of_its_own():
    """``python studies/NAME.py`` (the README's commands): ``studies`` is not an installed
    package, so no study may import from it (its folder, not the root, is on ``sys.path``)."""
    for path in sorted((ROOT / "studies").glob("*.py")):
        if path.stem in ("__init__", "__main__"):
            continue
        tree = ast.parse(path.read_text())
        imported = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import)
                    for a in n.names}
        imported |= {n.module.split(".")[0] for n in ast.walk(tree)
                     if isinstance(n, ast.ImportFrom) and n.module and n.level == 0}
        assert "studies" not in imported, path.name


def _bench(name: str):
    """The module of ``benchmarks/<name>.py`` (a folder of scripts, not a package)."""
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        sys.modules[name] = module
    return sys.modules[name]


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


class _LockedTempfile:
    """``tempfile`` for quadrace_env.io, where no file can be made under ``locked``.

    What a read-only folder does for a user who is not root (the tests may run as root, whom
    no folder mode stops); the check of a writable folder is a temporary file made in it.
    """

    def __init__(self, real, locked: Path):
        self._real, self._locked = real, str(locked)

    def __getattr__(self, name):
        return getattr(self._real, name)

    def TemporaryFile(self, *args, dir=None, **kwargs):  # noqa: N802 - tempfile's name
        if dir is not None and str(Path(dir).absolute()).startswith(self._locked):
            raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(dir))
        return self._real.TemporaryFile(*args, dir=dir, **kwargs)


# (name, main, argv template): every output option of every command, pointed into a folder
# that cannot be written ({locked}, which exists); each must stop while its arguments are parsed
UNWRITABLE_CASES = [
    ("plan-out", planners_main, ["plan", "--course", "thesis-8.1", "--out", "{locked}/x.npz"]),
    ("optimal-out", planners_main, ["optimal", "--course", "thesis-8.1", "--out",
                                    "{locked}/x.npz"]),
    ("animate-out", planners_main, ["animate", "{good}", "--out", "{locked}/a.gif"]),
    ("planners-demo-out", planners_main, ["demo", "--out", "{locked}/d"]),
    ("references-out", planners_main, ["references", "--out", "{locked}/refs"]),
    ("planners-reproduce-out", planners_main, ["reproduce", "--out", "{locked}"]),
    ("evaluate-out", controllers_main, ["evaluate", "--course", "thesis-8.1", "--controller",
                                        "se3", "--out", "{locked}/r.json"]),
    ("evaluate-plot", controllers_main, ["evaluate", "--course", "thesis-8.1", "--controller",
                                         "se3", "--plot", "{locked}/r.png", "--out",
                                         "{tmp}/r.json"]),
    ("evaluate-log", controllers_main, ["evaluate", "--course", "thesis-8.1", "--controller",
                                        "se3", "--log", "{locked}/r.npz", "--out",
                                        "{tmp}/r.json"]),
    ("controllers-demo-out", controllers_main, ["demo", "--out", "{locked}"]),
    ("controllers-reproduce-out", controllers_main, ["reproduce", "--out", "{locked}/r"]),
    ("quadrace-demo-out", quadrace_main, ["demo", "--out", "{locked}"]),
    ("envs-demo-out", envs_main, ["demo", "--out", "{locked}/e"]),
    ("train-fit-run-dir", train_main, ["fit", "--config", "smoke", "--run-dir", "{locked}/r"]),
    ("train-evaluate-out", train_main, ["evaluate", "--run-dir", "{tmp}", "--out",
                                        "{locked}/e"]),
    ("study-out", studies_main, ["run", "controller_wind", "--out", "{locked}/w"]),
    ("study-plot", studies_main, ["run", "boundary_search", "--plot", "{locked}/g.png"]),
    ("study-json-out", studies_main, ["run", "yaw_authority", "--out", "{locked}/y.json"]),
    ("bench-repro-out", lambda a: _bench("bench_reproducibility").main(a),
     ["--out", "{locked}/r"]),
    ("bench-repro-docs", lambda a: _bench("bench_reproducibility").main(a),
     ["--update-docs", "{locked}/results.md"]),
]


@pytest.mark.parametrize("name, main, argv", UNWRITABLE_CASES, ids=[c[0] for c in UNWRITABLE_CASES])
def test_an_unwritable_output_is_refused_before_any_work(name, main, argv, files, monkeypatch,
                                                         capsys):
    locked = Path(files["tmp"]) / "locked"
    locked.mkdir()
    monkeypatch.setattr(io_module, "tempfile", _LockedTempfile(io_module.tempfile, locked))
    t0 = time.perf_counter()
    rc = _run_cli(main, [a.format(locked=locked, **files) for a in argv])
    err = capsys.readouterr().err
    assert rc == 2, f"{name}: exit status {rc}, stderr {err!r}"
    assert re.search(r"cannot write in .*locked \(Permission denied\); choose a writable", err), err
    assert not any(r in err for r in RAW), err
    assert time.perf_counter() - t0 < 10  # refused while parsing, before any plan or flight
    assert list(locked.iterdir()) == []


class _FailingOs:
    """``os`` for quadrace_env.io whose ``fsync`` fails with a full disk (ENOSPC).

    Every atomic write of the toolkit (``atomic_path``, behind ``atomic_write_bytes`` and
    ``atomic_write_json``) flushes its temporary file before the rename: failing there is a
    disk that filled up during the write.
    """

    def __init__(self, real):
        self._real = real

    def __getattr__(self, name):
        return getattr(self._real, name)

    def fsync(self, fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


# (name, main, argv template, the files it writes in {out}): cheap runs of the commands that
# write files, each of which must replace an existing output atomically and print its path
REPLACE_CASES = [
    ("plan", planners_main, ["plan", "--course", "{hop}", "--n-values", "8", "--quiet", "--out",
                             "{out}/hop.npz"], ["hop.npz"]),
    ("animate", planners_main, ["animate", "{good}", "--course", "thesis-8.1", "--out",
                                "{out}/a.png"], ["a.png"]),
    ("envs-demo", envs_main, ["demo", "--course", "thesis-5.2-single-gate", "--frames", "1",
                              "--out", "{out}"], ["track_env.png", "track_env.gif",
                                                  "track_env.json"]),
    ("controllers-evaluate", controllers_main,
     ["evaluate", "--course", "thesis-5.2-single-gate", "--controller", "se3", "--out",
      "{out}/r.json", "--plot", "{out}/r.png", "--log", "{out}/r.npz"],
     ["r.json", "r.npz", "r.png"]),
    ("study-heading-knots", studies_main,  # --overwrite: its runs.json is an earlier run's
     ["run", "heading_knots", "--trajectories", "1", "--tols", "0.35", "--knots", "10", "15",
      "--methods", "qp", "--out", "{out}", "--overwrite"],
     ["runs.json", "summary.json", "heading_knots.png"]),
    ("study-reachable-sets", studies_main, ["run", "reachable_sets", "--n", "3", "--out", "{out}"],
     ["reachable_sets.png"]),
]


def _inodes(folder: Path) -> dict:
    return {p.name: (p.stat().st_ino, p.read_bytes()) for p in folder.iterdir()}


@pytest.mark.parametrize("fails", [False, True], ids=["replaced", "disk-full"])
@pytest.mark.parametrize("name, main, argv, outputs", REPLACE_CASES,
                         ids=[c[0] for c in REPLACE_CASES])
def test_an_existing_output_is_replaced_atomically_and_named(name, main, argv, outputs, fails,
                                                             files, monkeypatch, capsys):
    """Replaced by a rename (a new inode), printed; a failed write keeps the old file whole."""
    out = Path(files["tmp"]) / "out"
    out.mkdir()
    for file in outputs:
        (out / file).write_bytes(b"an earlier output")
    before = _inodes(out)
    if fails:
        monkeypatch.setattr(io_module, "os", _FailingOs(os))
    rc = _run_cli(main, [a.format(out=out, **files) for a in argv])
    printed = capsys.readouterr()
    assert sorted(p.name for p in out.iterdir()) == sorted(outputs)  # no temporary file left
    if fails:
        assert rc == 1, printed.err
        assert re.search(r"failed: .*out/[a-z_]+\.[a-z]+: No space left on device", printed.err), \
            printed.err
        assert not any(r in printed.err for r in RAW), printed.err
        assert _inodes(out) == before  # every earlier output untouched
        return
    assert rc == 0, printed.err
    after = _inodes(out)
    for file in outputs:
        assert after[file][1] != b"an earlier output", file
        assert after[file][0] != before[file][0], f"{file} was rewritten in place, not renamed"
        assert str(out / file) in printed.out, f"{file} not named in {printed.out!r}"


# ------------------------------------------------------------------------------------------
# pictures saved by library functions (no command prints them): replaced by a rename, and a
# failed save keeps the earlier picture whole; stand-in data, no planning
# ------------------------------------------------------------------------------------------
def _samples(n: int = 21) -> dict:
    """What ``Trajectory.sample`` returns, for a 1 s straight line (stand-in data)."""
    t = np.linspace(0.0, 1.0, n)
    pos = np.outer(t, [2.0, 0.0, -1.0])
    return {"t": t, "pos": pos, "vel": np.gradient(pos, t, axis=0), "acc": np.zeros((n, 3)),
            "thrusts": np.full((n, 4), 2.7)}


def _plot_plan(out: Path) -> None:
    from quadrace_env.plotting import plot_plan

    s = _samples()
    plot_plan(load_course("thesis-5.2-single-gate"), s["t"], s["pos"], s["thrusts"],
              out / "plan.png", waypoints=s["pos"][::5])


def _reproduce_figures(out: Path) -> None:
    from types import SimpleNamespace

    from planners.reproduce import figures

    s = _samples()
    traj = SimpleNamespace(course=load_course("thesis-5.2-single-gate"), sample=lambda dt: s)
    figures(SimpleNamespace(trajectory=traj, lap_time=1.0, mapping=SimpleNamespace(
        spline=lambda tau: 1.0 + tau), waypoints=SimpleNamespace(positions=s["pos"][::5])), out)


# (name, function of the output folder, the pictures it saves there)
FIGURE_CASES = [
    ("planners-plot-plan", _plot_plan, ["plan.png"]),
    ("planners-reproduce-figures", _reproduce_figures,
     ["thesis-8.1_plan.png", "thesis-8.1_states.png"]),
]


@pytest.mark.parametrize("fails", [False, True], ids=["replaced", "disk-full"])
@pytest.mark.parametrize("name, save, outputs", FIGURE_CASES, ids=[c[0] for c in FIGURE_CASES])
def test_a_saved_picture_is_replaced_atomically(name, save, outputs, fails, tmp_path,
                                                monkeypatch):
    """Through ``io.save_figure``: a new inode, never a half-written or emptied picture."""
    for file in outputs:
        (tmp_path / file).write_bytes(b"an earlier picture")
    before = _inodes(tmp_path)
    if fails:
        monkeypatch.setattr(io_module, "os", _FailingOs(os))
        with pytest.raises(OSError, match=r"No space left on device") as exc:
            save(tmp_path)
        assert Path(exc.value.filename).name in outputs  # the picture's path, not the temporary
        assert _inodes(tmp_path) == before
        return
    save(tmp_path)
    after = _inodes(tmp_path)
    assert sorted(after) == sorted(outputs)  # no temporary file left
    for file in outputs:
        assert after[file][1].startswith(b"\x89PNG"), file
        assert after[file][0] != before[file][0], f"{file} was rewritten in place, not renamed"


# ------------------------------------------------------------------------------------------
# a Ray cluster address: probed (a TCP connection, seconds) before Ray's minutes of retries
# ------------------------------------------------------------------------------------------
#: (name, --address, error, regex): each must fail at once, without Ray started
ADDRESS_CASES = [
    ("no-cluster", "127.0.0.1:1", ConnectionError,
     r"^--address 127\.0\.0\.1:1: no Ray cluster answers there \(Connection refused\); start one "
     r"there with `ray start --head --port=1` \(other nodes join with `ray start "
     r"--address=127\.0\.0\.1:1`\), or leave --address out to start Ray on this machine$"),
    ("no-client-server", "ray://127.0.0.1:1", ConnectionError,
     r"no Ray cluster answers there .*`ray start --head --ray-client-server-port=1`"),
    ("no-port", "127.0.0.1", ValueError,
     r"--address must be 'auto' or HOST:PORT with a port from 1 to 65535.*got '127\.0\.0\.1'"),
    ("port-zero", "127.0.0.1:0", ValueError, r"port from 1 to 65535.*got '127\.0\.0\.1:0'"),
    ("port-too-big", "127.0.0.1:70000", ValueError, r"port from 1 to 65535"),
    ("port-not-a-number", "head:port", ValueError, r"HOST:PORT.*got 'head:port'"),
    ("space-in-host", "a b:6379", ValueError, r"HOST:PORT.*got 'a b:6379'"),
]


@pytest.mark.parametrize("name, address, error, message", ADDRESS_CASES,
                         ids=[c[0] for c in ADDRESS_CASES])
def test_a_bad_cluster_address_is_a_clear_error_at_once(name, address, error, message):
    from quadrace_env.distributed import check_address

    start = time.perf_counter()
    with pytest.raises(error, match=message):
        check_address(address)
    assert time.perf_counter() - start < 2.0  # a refused port answers in microseconds


#: (name, what fails in ``socket``, its error, regex): a probe that hangs or finds no host
ADDRESS_FAULT_CASES = [
    ("no-answer", "create_connection", TimeoutError("timed out"),
     r"--address head:6379: no Ray cluster answers there \(no answer within 5 s\); start one "
     r"there with `ray start --head --port=6379`"),
    ("unknown-host", "getaddrinfo", OSError(-2, "Name or service not known"),
     r"--address head:6379: unknown host 'head' \(Name or service not known\); give the head "
     r"node's name or IP, or leave --address out"),
]


@pytest.mark.parametrize("name, where, fault, message", ADDRESS_FAULT_CASES,
                         ids=[c[0] for c in ADDRESS_FAULT_CASES])
def test_an_unreachable_cluster_host_is_named(name, where, fault, message, monkeypatch):
    import socket

    from quadrace_env.distributed import check_address

    def fail(*args, **kwargs):
        raise fault

    if where == "create_connection":  # the host resolves; its port never answers
        monkeypatch.setattr(socket, "getaddrinfo", lambda *a, **k: [])
    monkeypatch.setattr(socket, where, fail)
    with pytest.raises(ConnectionError, match=message):
        check_address("head:6379")


#: (--address, the (host, port) probed; None: Ray resolves it, nothing probed)
ADDRESS_FORMS = [("127.0.0.1:6379", ("127.0.0.1", 6379)), ("head-node:6380", ("head-node", 6380)),
                 ("[::1]:6379", ("::1", 6379)), ("ray://head:10002", ("head", 10002)),
                 ("ray://head", ("head", 10001)), ("auto", None), ("local", None),
                 ("anyscale://cluster", None)]


@pytest.mark.parametrize("address, probed", ADDRESS_FORMS, ids=[a for a, _ in ADDRESS_FORMS])
def test_an_address_ray_accepts_is_probed_where_it_names_a_port(address, probed, monkeypatch):
    import socket

    from quadrace_env.distributed import check_address

    seen = []

    class Connection:
        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return False

    monkeypatch.setattr(socket, "getaddrinfo", lambda *a, **k: [])
    monkeypatch.setattr(socket, "create_connection",
                        lambda where, timeout: seen.append(where) or Connection())
    check_address(address)
    assert seen == ([] if probed is None else [probed])


def test_a_listening_address_passes_the_probe():
    import socket

    from quadrace_env.distributed import check_address

    with socket.create_server(("127.0.0.1", 0)) as server:
        check_address(f"127.0.0.1:{server.getsockname()[1]}", timeout=2.0)


@pytest.mark.parametrize("address", ["127.0.0.1:1", "127.0.0.1"])
def test_a_dead_cluster_address_stops_the_study_before_ray_starts(address, tmp_path, capsys):
    """What hung for 2 minutes in Ray's retries: now one line, status 1, in seconds."""
    ray = pytest.importorskip("ray")
    start = time.perf_counter()
    rc = studies_main(["run", "heading_knots", "--workers", "2", "--address", address,
                       "--trajectories", "1", "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert rc == 1, err
    assert re.match(rf"studies run heading_knots: --address (must be|{re.escape(address)}: no Ray)",
                    err), err
    assert "leave --address out" in err and not any(r in err for r in RAW), err
    assert time.perf_counter() - start < 10.0  # the import of Ray included, on a loaded machine
    assert not ray.is_initialized() and not (tmp_path / "out").exists()


def test_auto_without_a_cluster_names_the_option_and_the_fix(monkeypatch):
    """``auto`` is Ray's to resolve (no probe); its "no running instance" says what to do."""
    ray = pytest.importorskip("ray")
    from quadrace_env.distributed import map_tasks

    def no_cluster(*args, **kwargs):
        raise ConnectionError("Could not find any running Ray instance.")

    monkeypatch.setattr(ray, "is_initialized", lambda: False)
    monkeypatch.setattr(ray, "init", no_cluster)
    results = map_tasks(divmod, {0: (7, 2)}, workers=2, address="auto", progress=False)
    with pytest.raises(ConnectionError, match=r"^--address auto: Could not find any running Ray "
                       r"instance\. Start one with `ray start --head`, or leave --address out"):
        next(results)


# ------------------------------------------------------------------------------------------
# the resumable studies share one --resume / --overwrite (quadrace_env.cli.add_resume_options)
# ------------------------------------------------------------------------------------------
#: (study, where its checkpoint is, as its --help says)
RESTART_CASES = [("heading_knots", "--out"), ("mapping_values", "--out"),
                 ("controller_wind", "--out"), ("yaw_authority", "--out"),
                 ("boundary_search", "--plot's .json")]


@pytest.mark.parametrize("study, saved_in", RESTART_CASES, ids=[c[0] for c in RESTART_CASES])
def test_every_resumable_study_refuses_resume_with_overwrite(study, saved_in, capsys):
    assert _run_cli(studies_main, ["run", study, "--resume", "--overwrite"]) == 2
    assert "argument --overwrite: not allowed with argument --resume" in capsys.readouterr().err
    assert _run_cli(studies_main, ["run", study, "--help"]) == 0
    out = " ".join(capsys.readouterr().out.split())
    assert f"continue the run saved in {saved_in}" in out, out
    assert f"start afresh where {saved_in} holds an earlier run (replaced)" in out, out


def _abbreviation_offenders(source: str) -> list[int]:
    """Lines of ``source`` that make a parser taking abbreviated options.

    A call of argparse's ``ArgumentParser`` however it was imported (``argparse.X``, an
    ``import argparse as ap`` alias, ``from argparse import ArgumentParser [as AP]``) without a
    literal ``allow_abbrev=False``, and any call (``add_parser`` included) passing
    ``allow_abbrev`` anything but a literal ``False`` outside a subclass's ``super().__init__``.
    quadrace_env.cli's ``ArgumentParser`` (False by default) is not argparse's and passes.
    """
    tree = ast.parse(source)
    modules, names = set(), set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            modules |= {a.asname or a.name for a in node.names if a.name == "argparse"}
        elif isinstance(node, ast.ImportFrom) and node.module == "argparse":
            names |= {a.asname or a.name for a in node.names if a.name == "ArgumentParser"}
    lines = []
    for node in ast.walk(tree):
        if not isinstance(node, ast.Call):
            continue
        f = node.func
        argparse_parser = ((isinstance(f, ast.Attribute) and f.attr == "ArgumentParser"
                            and isinstance(f.value, ast.Name) and f.value.id in modules)
                           or (isinstance(f, ast.Name) and f.id in names))
        flag = [k.value for k in node.keywords if k.arg == "allow_abbrev"]
        literal_false = bool(flag) and isinstance(flag[0], ast.Constant) and flag[0].value is False
        super_init = (isinstance(f, ast.Attribute) and f.attr == "__init__"
                      and isinstance(f.value, ast.Call) and isinstance(f.value.func, ast.Name)
                      and f.value.func.id == "super")
        if (argparse_parser and not literal_false) or (flag and not literal_false
                                                       and not super_init):
            lines.append(node.lineno)
    return lines


# (name, source, offending lines): the scan itself must catch each way of making a parser
SCAN_CASES = [
    ("attribute", "import argparse\nargparse.ArgumentParser(prog='x')\n", [2]),
    ("module-alias", "import argparse as ap\nap.ArgumentParser()\n", [2]),
    ("from-import", "from argparse import ArgumentParser\nArgumentParser(description='d')\n",
     [2]),
    ("from-import-alias", "from argparse import ArgumentParser as AP\nAP()\n", [2]),
    ("splatted-kwargs", "import argparse\nargparse.ArgumentParser(**options)\n", [2]),
    ("abbrev-true", "import argparse\nargparse.ArgumentParser(allow_abbrev=True)\n", [2]),
    ("subparser-abbrev-true", "sub.add_parser('run', allow_abbrev=True)\n", [1]),
    ("said-false", "import argparse\nargparse.ArgumentParser(allow_abbrev=False)\n", []),
    ("toolkit-parser", "from quadrace_env.cli import ArgumentParser\nArgumentParser(prog='x')\n",
     []),
    ("toolkit-subclass", "import argparse\nclass P(argparse.ArgumentParser):\n    def __init__"
     "(self, *a, allow_abbrev=False, **k):\n        super().__init__(*a, allow_abbrev="
     "allow_abbrev, **k)\n", []),
]


@pytest.mark.parametrize("name, source, lines", SCAN_CASES, ids=[c[0] for c in SCAN_CASES])
def test_the_abbreviation_scan_catches_every_way_of_making_a_parser(name, source, lines):
    assert _abbreviation_offenders(source) == lines


def test_every_parser_refuses_abbreviations():
    """Every parser of the toolkit's folders (studies' and benchmarks' scripts included)."""
    offenders, scanned = [], set()
    for folder in ("quadrace_env", "planners", "controllers", "train", "studies", "benchmarks"):
        for path in (ROOT / folder).rglob("*.py"):
            source = path.read_text()
            if "ArgumentParser" in source or "add_parser" in source:
                scanned.add(str(path.relative_to(ROOT)))
            offenders += [f"{path.relative_to(ROOT)}:{n}" for n in _abbreviation_offenders(source)]
    assert offenders == [], offenders
    assert {"studies/__main__.py", "studies/heading_knots.py", "benchmarks/bench_planner.py",
            "planners/__main__.py", "quadrace_env/cli.py"} <= scanned


@pytest.mark.parametrize("main", [planners_main, controllers_main, quadrace_main, envs_main,
                                  train_main, studies_main],
                         ids=["planners", "controllers", "quadrace_env", "envs", "train", "studies"])
def test_every_command_lines_parsers_refuse_abbreviations_when_run(main, monkeypatch, capsys):
    """The parsers each command builds (subcommands too), caught as they parse ``--help``."""
    seen = []
    for method in ("parse_args", "parse_known_args"):
        original = getattr(argparse.ArgumentParser, method)

        def spy(self, *args, _original=original, **kwargs):
            seen.append(self)
            return _original(self, *args, **kwargs)

        monkeypatch.setattr(argparse.ArgumentParser, method, spy)
    with pytest.raises(SystemExit):
        main(["--help"])
    capsys.readouterr()
    parsers, todo = [], list(seen)
    while todo:  # the parsers and their subcommands' parsers
        ap = todo.pop()
        parsers.append(ap)
        for action in ap._actions:
            if isinstance(action, argparse._SubParsersAction):
                todo += list(action.choices.values())
    assert len(parsers) >= 2  # the command and at least one subcommand
    assert [ap.prog for ap in parsers if ap.allow_abbrev] == []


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
    ("course-position-strings", lambda f: course_from_dict(_course(
        start={"position": ["1", "2", "3"]})), CourseError,
     r"start\.position: must be a list of 3 numbers \(got \['1', '2', '3'\]\)"),
    ("course-gate-position-bools", lambda f: course_from_dict(_course(
        gates=[dict(GATE, position=[True, 0.0, 0.0])])), CourseError,
     r"gates\[0\]\.position: must be a list of 3 numbers \(got \[True"),
    ("course-velocity-string-nan", lambda f: course_from_dict(_course(
        start={"position": [0.0, 0.0, 0.0], "velocity": ["nan", 0.0, 0.0]})), CourseError,
     r"start\.velocity: must be a list of 3 numbers"),
    ("course-obstacle-centre-strings", lambda f: course_from_dict(_course(
        obstacles=[dict(OBSTACLE, centre=["3", "1", "-1"])])), CourseError,
     r"obstacles\[0\]\.centre: must be a list of 3 numbers"),
    ("course-description-int", lambda f: course_from_dict(_course(description=5)), CourseError,
     r"description must be a string \(got int 5\)"),
    ("course-description-table", lambda f: course_from_dict(_course(description={"a": 1})),
     CourseError, r"description must be a string \(got dict"),
    ("course-name-list", lambda f: course_from_dict(_course(name=["x"])), CourseError,
     r"name must be a string \(got list"),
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
    # 9. non-finite or absurd courses and references: refused when the env is built
    ("race-gate-at-1e300", lambda f: gym.make("quadrace/Race-v0", course=course_from_dict(
        _course(gates=[GATE, dict(GATE, position=[1e300, 0.0, 0.0])]))), CourseError,
     r"course 'hostile': gates\[1\]\.position \[1e\+300, 0, 0\] \(outer_radius 1 m\) reaches "
     r"1e\+300 m from the origin; .*within 1000 m along each axis .*MAX_COURSE_EXTENT"),
    ("race-course-file-gate-at-1e300", lambda f: gym.make("quadrace/Race-v0", course=f["far"]),
     CourseError, r"course 'far': gates\[0\]\.position \[1e\+300, 0, 0\]"),
    ("race-vector-gate-beyond-bound", lambda f: gym.make_vec(
        "quadrace/Race-v0", num_envs=2,
        course=course_from_dict(_course(gates=[dict(GATE, position=[0.0, 1500.0, 0.0])]))),
     CourseError, r"gates\[0\]\.position \[0, 1500, 0\] \(outer_radius 1 m\) reaches 1501 m"),
    ("race-gate-rim-beyond-bound", lambda f: gym.make("quadrace/Race-v0", course=course_from_dict(
        _course(gates=[dict(GATE, outer_radius=2e3)]))), CourseError,
     r"gates\[0\]\.position \[3, 0, 0\] \(outer_radius 2000 m\) reaches 2003 m"),
    ("race-obstacle-beyond-bound", lambda f: gym.make("quadrace/Race-v0", course=course_from_dict(
        _course(gates=[GATE], obstacles=[dict(OBSTACLE, radius=5e3)]))), CourseError,
     r"obstacles\[0\]\.centre \[3, 1, -1\] \(radius 5000 m\) reaches 5003 m"),
    ("race-start-beyond-bound", lambda f: gym.make("quadrace/Race-v0", course=course_from_dict(
        _course(gates=[GATE], start={"position": [0.0, 0.0, -2e3]}))), CourseError,
     r"start\.position \[0, 0, -2000\] reaches 2000 m"),
    ("race-finish-nan", lambda f: gym.make("quadrace/Race-v0", course=dataclasses.replace(
        course_from_dict(_course(gates=[GATE])), finish=Boundary(np.array([np.nan, 0.0, 0.0])))),
     CourseError, r"finish\.position \[nan, 0, 0\] is not finite; give finite numbers"),
    ("race-start-velocity-inf", lambda f: gym.make("quadrace/Race-v0", course=dataclasses.replace(
        course_from_dict(_course(gates=[GATE])), start=Boundary(
            np.zeros(3), np.vstack([[np.inf, 0.0, 0.0], np.full((3, 3), np.nan)])))),
     CourseError, r"the start's velocity, acceleration, jerk or snap is infinite"),
    ("track-gate-beyond-bound", lambda f: gym.make("quadrace/Track-v0", course=course_from_dict(
        _course(gates=[dict(GATE, position=[3.0, 0.0, 5e3])]))), CourseError,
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
    path = _trajectory_npz(Path(f["tmp"]) / "hover.npz")
    data = dict(np.load(path))
    data["pos"] = np.tile(np.asarray(position, dtype=float), (len(data["t"]), 1))
    np.savez(path, **data)
    return path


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
    from quadrace_env.trajectory import SampledTrajectory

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
    edge = MAX_COURSE_EXTENT - GATE["outer_radius"]  # a rim exactly at the bound is accepted
    far = course_from_dict(_course(gates=[GATE, dict(GATE, position=[edge, 0.0, 0.0])]))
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


# ------------------------------------------------------------------------------------------
# run folders: the marker and the checkpoint scan (no training; stand-in checkpoint files)
# ------------------------------------------------------------------------------------------
def _fake_checkpoint(ck: Path, steps: int, *, files=("model.zip", "vecnormalize.pkl"),
                     listed: bool = True) -> Path:
    """A checkpoint folder as ``train.fit`` writes it, with stand-in (readable) files."""
    import pickle
    import zipfile

    d = ck / f"step_{steps:09d}"
    d.mkdir(parents=True)
    for name in files:
        if name.endswith(".zip"):
            with zipfile.ZipFile(d / name, "w", zipfile.ZIP_DEFLATED) as z:
                z.writestr("data", np.random.default_rng(steps).bytes(4000))  # incompressible
        else:
            (d / name).write_bytes(pickle.dumps({"obs_rms": list(range(100))}))
    state = {"num_timesteps": steps, "wall_s": 1.0}
    if listed:
        state["files"] = list(files)
    (d / "state.json").write_text(json.dumps(state))
    return d


def _damage(path: Path, how: str) -> None:
    raw = path.read_bytes()
    if how == "truncate":
        path.write_bytes(raw[: len(raw) // 2])
    elif how == "flip":  # inside the deflated data: the zip's CRC check catches it
        path.write_bytes(_flip(raw, 1000))
    elif how == "delete":
        path.unlink()
    else:
        path.write_text("{not json")


# (name, damage to the newest of step 1000 / 2000 / 3000, the checkpoint taken or an error)
CHECKPOINT_CASES = [
    ("all-complete", [], "step_000003000"),
    ("model-truncated", [("model.zip", "truncate")], "step_000002000"),
    ("model-bit-flipped", [("model.zip", "flip")], "step_000002000"),
    ("model-missing", [("model.zip", "delete")], "step_000002000"),
    ("normaliser-truncated", [("vecnormalize.pkl", "truncate")], "step_000002000"),
    ("normaliser-missing", [("vecnormalize.pkl", "delete")], "step_000002000"),
    ("state-corrupt", [("state.json", "garble")], "step_000002000"),
    ("state-missing", [("state.json", "delete")], "step_000002000"),
]


@pytest.mark.parametrize("name, damage, expected", CHECKPOINT_CASES,
                         ids=[c[0] for c in CHECKPOINT_CASES])
@pytest.mark.parametrize("index", ["valid", "missing", "corrupt", "stale"])
def test_resume_takes_the_newest_complete_checkpoint_whatever_the_index(
        tmp_path, name, damage, expected, index):
    """``latest.json`` is only an index: the scan finds the newest complete checkpoint."""
    ck = tmp_path / "run" / "checkpoints"
    for steps in (1000, 2000, 3000):
        newest = _fake_checkpoint(ck, steps)
    (ck / ".step_000004000.tmp-123").mkdir()  # a write killed before its rename: ignored
    for file, how in damage:
        _damage(newest / file, how)
    pointer = ck / "latest.json"
    if index == "valid":
        pointer.write_text(json.dumps({"dir": newest.name, "num_timesteps": 3000}))
    elif index == "corrupt":
        pointer.write_text('{"dir": "step_0000')
    elif index == "stale":
        pointer.write_text(json.dumps({"dir": "step_000001000", "num_timesteps": 1000}))
    before = {p: p.read_bytes() for p in ck.rglob("*") if p.is_file()}
    assert find_checkpoint(tmp_path / "run", needs_normaliser=True).name == expected
    assert {p: p.read_bytes() for p in ck.rglob("*") if p.is_file()} == before  # only read


def test_no_complete_checkpoint_names_each_folders_problem(tmp_path):
    ck = tmp_path / "run" / "checkpoints"
    _damage(_fake_checkpoint(ck, 1000) / "model.zip", "truncate")
    _damage(_fake_checkpoint(ck, 2000) / "state.json", "garble")
    _fake_checkpoint(ck, 3000, files=("model.zip",), listed=False)  # pre-"files": needs a .pkl
    with pytest.raises(RunError) as info:
        find_checkpoint(tmp_path / "run", needs_normaliser=True)
    msg = str(info.value)
    assert re.search(r"no checkpoint to resume from \(step_000003000: vecnormalize\.pkl is "
                     r"missing; step_000002000: state\.json cannot be loaded .*; step_000001000: "
                     r"model\.zip cannot be loaded .*\); the run folder was left as it is: "
                     r"restore a checkpoint, or pass --overwrite", msg), msg
    # without a normaliser in the config, the checkpoint from before "files" is complete
    assert find_checkpoint(tmp_path / "run").name == "step_000003000"


# (name, meta.json text or None for none, what read_run_meta gives: "run", None or an error)
META_CASES = [
    ("schema-1", json.dumps(_run_meta()), "run"),
    ("no-meta", None, None),
    ("another-tools-meta", '{"tool": "other", "version": 3}', None),
    ("a-json-list", "[1, 2]", None),
    ("legacy-pretrained", json.dumps({"version": "0.1.0", "git_commit": "abc", "command": ["fit"],
                                      "started": "Mon Dec 14 20:40:04 2026", "resumed": False}),
     "run"),
    ("corrupt", '{"schema": "quadrace-train-run", "sch', r"not a readable run marker"),
    ("newer-schema", json.dumps(_run_meta(schema_version=99)),
     r"schema_version 99 is not one this QuadRace reads \(<= 1\)"),
    ("history-not-a-list", json.dumps(_run_meta(history={"a": 1})),
     r"field 'history' must be a non-empty list of objects"),
]


@pytest.mark.parametrize("name, text, expected", META_CASES, ids=[c[0] for c in META_CASES])
def test_a_run_folder_is_recognised_by_its_marker(tmp_path, name, text, expected):
    if text is not None:
        (tmp_path / "meta.json").write_text(text)
    if expected is None or expected == "run":
        meta = read_run_meta(tmp_path)
        assert (meta is None) == (expected is None)
        if meta is not None:  # a legacy marker reads as schema 1, with its start in the history
            assert meta["schema"] == RUN_SCHEMA and meta["schema_version"] == 1
            assert meta["history"][0]["started"] == meta["started"]
            assert meta["history"][0]["resumed_from_step"] is None
    else:
        with pytest.raises(RunError, match=expected):
            read_run_meta(tmp_path)


def _snapshot(folder: Path) -> dict:
    return {str(p.relative_to(folder)): (p.stat().st_size, p.stat().st_mtime_ns)
            for p in sorted(folder.rglob("*"))}


@pytest.mark.parametrize("name", ["track_residual", "race_dagger", "track_residual_generalist",
                                  "track_residual_generalist_headroom", "race_lean_ppo"])
def test_fit_never_touches_a_shipped_pretrained_run(name, capsys):
    """The README's retrain command used to replace the shipped model; now it needs --overwrite."""
    run = ROOT / "train" / "pretrained" / name
    before = _snapshot(run)
    for extra in ([], ["--resume"]):
        assert train_main(["fit", "--config", name, "--run-dir", str(run), "--no-progress",
                           *extra]) == 1
    err = capsys.readouterr().err
    assert "pretrained run shipped with the package" in err and "no checkpoint to resume" in err
    assert _snapshot(run) == before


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


# ------------------------------------------------------------------------------------------
# fault injection: a killed or failing write leaves a run that resumes, and no cache entry
# ------------------------------------------------------------------------------------------
#: a training run of seconds: checkpoints at steps 32, 64, 96 and 128 (twice: the last one is
#: rewritten at the end), one held-out evaluation, at the end; a rollout is 32 steps, so a
#: resume from any checkpoint ends at 128 (SB3 finishes the rollout it is in)
TINY_CONFIG = """\
env = "quadrace/Track-v0"
algo = "ppo"
timesteps = 128
seed = 0
num_envs = 2
normalize_obs = true
normalize_reward = true
checkpoint_every = 32
eval_every = 1000000
eval_seeds = [900, 901]

[env_kwargs]
course = "thesis-6.2"
base_controller = "leso"
disturbance = "wind"
episode_seconds = 0.3

[algo_kwargs]
n_steps = 16
batch_size = 32
n_epochs = 1
policy_kwargs = { net_arch = [8] }
"""

#: ``python -c`` script: ``train fit`` (argv[3:]) that SIGKILLs itself at the argv[2]-th
#: checkpoint rename of kind argv[1]: ``tmp-to-target``, just before the finished temporary
#: folder is renamed into place; ``target-to-old``, just after an existing checkpoint was moved
#: aside to be replaced (so before the new one is in place)
_KILL_FIT = r"""
import os, signal, sys
from pathlib import Path

kind, at = sys.argv[1], int(sys.argv[2])
seen = []
rename = Path.rename

def killing_rename(self, target):
    target = Path(target)
    if kind == "tmp-to-target" and ".tmp-" in self.name and target.name.startswith("step_"):
        seen.append(self.name)
        if len(seen) == at:
            os.kill(os.getpid(), signal.SIGKILL)
    out = rename(self, target)
    if kind == "target-to-old" and self.name.startswith("step_") and ".old-" in target.name:
        seen.append(self.name)
        if len(seen) == at:
            os.kill(os.getpid(), signal.SIGKILL)
    return out

Path.rename = killing_rename
from train.__main__ import main
sys.exit(main(sys.argv[3:]))
"""


def _fit_argv(cfg: Path, run: Path, *extra: str) -> list[str]:
    return ["fit", "--config", str(cfg), "--run-dir", str(run), "--no-progress", *extra]


def _steps(run: Path) -> int:
    return json.loads((run / "metrics.json").read_text())["num_timesteps"]


# (name, rename killed, at which one, what the kill leaves, the step the resume starts from)
SIGKILL_CASES = [
    ("between-write-and-rename", "tmp-to-target", 2,
     [".step_000000064.tmp-", "step_000000032"], 32),
    ("between-the-two-renames", "target-to-old", 1,  # the last checkpoint, rewritten at the end
     [".step_000000128.old-", ".step_000000128.tmp-", "step_000000096"], 128),
]


@pytest.mark.slow
@pytest.mark.parametrize("name, kind, at, left, resumed_from", SIGKILL_CASES,
                         ids=[c[0] for c in SIGKILL_CASES])
def test_a_sigkill_during_a_checkpoint_leaves_a_resumable_run(name, kind, at, left, resumed_from,
                                                              tmp_path, capsys):
    cfg, run = tmp_path / "tiny.toml", tmp_path / "run"
    cfg.write_text(TINY_CONFIG)
    killed = subprocess.run([sys.executable, "-c", _KILL_FIT, kind, str(at),
                             *_fit_argv(cfg, run)], capture_output=True, text=True, timeout=300,
                            cwd=ROOT)
    assert killed.returncode == -signal.SIGKILL, killed.stderr
    names = sorted(p.name for p in (run / "checkpoints").iterdir())
    for prefix in left:
        assert any(n.startswith(prefix) for n in names), (prefix, names)
    assert not (run / "final").exists()
    assert train_main(_fit_argv(cfg, run, "--resume")) == 0
    err = capsys.readouterr().err
    assert "left by a killed write" in err, err
    assert _steps(run) == 128
    history = json.loads((run / "meta.json").read_text())["history"]
    assert [h["resumed_from_step"] for h in history] == [None, resumed_from]  # no step lost
    leftovers = [p.name for p in run.rglob(".*") if ".tmp" in p.name or ".old-" in p.name]
    assert leftovers == []
    assert find_checkpoint(run).name == "step_000000128"


def _fail_at(monkeypatch, name: str, at: int) -> None:
    """Make the ``at``-th write of a file called ``name`` run out of disk half-way."""
    seen = []
    if name == "model.zip":  # SB3's own writer (model.save), into the checkpoint's folder
        import stable_baselines3.common.base_class as base_class

        original = base_class.save_to_zip_file

        def save(path, *args, **kwargs):
            if ".step_" in str(path):
                seen.append(path)
                if len(seen) == at:
                    Path(path).write_bytes(b"PK\x03\x04 half a zip")
                    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            return original(path, *args, **kwargs)

        monkeypatch.setattr(base_class, "save_to_zip_file", save)
        return
    original = Path.write_bytes
    stem, suffix = name.split(".")

    def write_bytes(self, data):  # the temporary file of an atomic write of `name`
        if self.name.startswith(f".{stem}.") and self.name.endswith(f".tmp.{suffix}"):
            seen.append(self)
            if len(seen) == at:
                original(self, data[: len(data) // 2])
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return original(self, data)

    monkeypatch.setattr(Path, "write_bytes", write_bytes)


# (name, the file whose write fails, at which write, the path the error names, the newest
# complete checkpoint it leaves)
DISK_FULL_CASES = [
    ("checkpoint-model", "model.zip", 2, "checkpoints/step_000000064", "step_000000032"),
    ("checkpoint-state", "state.json", 2, "checkpoints/step_000000064", "step_000000032"),
    ("checkpoint-index", "latest.json", 2, "checkpoints/latest.json", "step_000000064"),
    ("metrics", "metrics.json", 1, "metrics.json", "step_000000128"),
]


@pytest.mark.slow
@pytest.mark.parametrize("name, file, at, where, kept", DISK_FULL_CASES,
                         ids=[c[0] for c in DISK_FULL_CASES])
def test_a_failing_write_keeps_the_last_checkpoint_and_is_a_clear_error(
        name, file, at, where, kept, tmp_path, monkeypatch, capsys):
    cfg, run = tmp_path / "tiny.toml", tmp_path / "run"
    cfg.write_text(TINY_CONFIG)
    _fail_at(monkeypatch, file, at)
    assert train_main(_fit_argv(cfg, run)) == 1
    monkeypatch.undo()
    err = capsys.readouterr().err
    assert re.search(rf"^fit failed: {re.escape(str(run / where))}: cannot write \(No space left "
                     rf"on device\); training stopped and the newest complete checkpoint, {kept}, "
                     r"is intact: free space .* --resume$", err.strip()), err
    assert "Traceback" not in err
    assert find_checkpoint(run, needs_normaliser=True).name == kept
    assert [p.name for p in run.rglob(".*")] == []  # the failed write's temporary files are gone
    assert train_main(_fit_argv(cfg, run, "--resume")) == 0
    assert _steps(run) == 128


#: ``python -c`` script: ``cached_plan`` of the course file argv[1] that SIGKILLs itself just
#: before the cache entry's rename (the temporary file whole, the entry not yet there)
_KILL_PLAN = r"""
import os, signal, sys
from pathlib import Path

rename = os.replace

def killing_replace(src, dst, *args, **kwargs):
    if Path(dst).parent == Path(os.environ["QUADRACE_CACHE"]) and str(dst).endswith(".npz"):
        os.kill(os.getpid(), signal.SIGKILL)
    return rename(src, dst, *args, **kwargs)

os.replace = killing_replace
from planners.cache import cached_plan
from planners.planner import PlanOptions
cached_plan(sys.argv[1], PlanOptions(n_values=8, samples=200, path_rounds=1, max_iter=60))
"""
FAST_PLAN = {"n_values": 8, "samples": 200, "path_rounds": 1, "max_iter": 60}


def _counting_plans(monkeypatch) -> list:
    import planners.cache as cache

    calls, original = [], cache.plan

    def counted(course, options):
        calls.append(course.name)
        return original(course, options)

    monkeypatch.setattr(cache, "plan", counted)
    return calls


def test_a_killed_plan_leaves_no_cache_entry_and_the_next_call_replans(files, tmp_path,
                                                                       monkeypatch):
    from planners.cache import cached_plan, entry_path
    from planners.planner import PlanOptions

    monkeypatch.setenv("QUADRACE_CACHE", str(tmp_path / "cache"))
    killed = subprocess.run([sys.executable, "-c", _KILL_PLAN, files["hop"]], capture_output=True,
                            text=True, timeout=120, cwd=ROOT)
    assert killed.returncode == -signal.SIGKILL, killed.stderr
    course, options = load_course(files["hop"]), PlanOptions(**FAST_PLAN)
    entry = entry_path(course, options)
    assert not entry.exists()
    left = list((tmp_path / "cache").iterdir())
    assert len(left) == 1 and left[0].name.startswith(".") and left[0].name.endswith(".tmp.npz")
    an_hour_ago = time.time() - io_module.STALE_AFTER_S - 1
    os.utime(left[0], (an_hour_ago, an_hour_ago))  # the killed write's file, long untouched
    live = tmp_path / "cache" / f".{entry.stem}.live.tmp.npz"  # another process writing now
    live.write_bytes(b"half")
    calls = _counting_plans(monkeypatch)
    traj = cached_plan(course, options)
    assert calls == ["hop"] and entry.is_file()  # planned again, not taken from the temporary
    assert 0.5 < traj.duration < 5.0
    assert sorted((tmp_path / "cache").iterdir()) == sorted([entry, live])  # the stale one gone
    cached_plan(course, options)
    assert calls == ["hop"]  # and now reused


# (name, file name, seconds since its last change, removed): only atomic_path's temporary
# files, and only those a live write cannot own any more
STALE_CASES = [
    ("stale-temporary", ".plan-x.k2j4.tmp.npz", 7200, True),
    ("stale-temporary-no-suffix", ".notes.a1b2.tmp", 7200, True),
    ("live-temporary", ".plan-x.k2j4.tmp.npz", 5, False),
    ("an-entry", "plan-x.npz", 7200, False),
    ("hidden-not-temporary", ".keep", 7200, False),
    ("tmp-in-the-middle", ".plan.tmp.npz.bak", 7200, False),
]


@pytest.mark.parametrize("name, file, age, removed", STALE_CASES, ids=[c[0] for c in STALE_CASES])
def test_only_stale_temporary_files_are_removed(tmp_path, name, file, age, removed):
    path = tmp_path / file
    path.write_bytes(b"x")
    os.utime(path, (time.time() - age, time.time() - age))
    assert io_module.remove_stale_temporaries(tmp_path) == ([path] if removed else [])
    assert path.exists() != removed
    folder = tmp_path / ".a_folder.k2j4.tmp"  # a folder is never removed
    folder.mkdir()
    os.utime(folder, (time.time() - 7200, time.time() - 7200))
    assert io_module.remove_stale_temporaries(tmp_path) == [] and folder.is_dir()
    assert io_module.remove_stale_temporaries(tmp_path / "missing") == []  # nothing to clean


def test_a_failing_cache_write_warns_and_uses_the_plan(files, tmp_path, monkeypatch):
    from planners.cache import cached_plan, entry_path
    from planners.planner import PlanOptions
    from quadrace_env.trajectory import SampledTrajectory

    monkeypatch.setenv("QUADRACE_CACHE", str(tmp_path / "cache"))
    course, options = load_course(files["hop"]), PlanOptions(**FAST_PLAN)
    calls = _counting_plans(monkeypatch)
    monkeypatch.setattr(io_module, "os", _FailingOs(os))
    with pytest.warns(RuntimeWarning, match=r"plan cache: cannot write .*hop-standard-fixed-.*"
                                            r"\.npz \(No space left on device\); the plan is used "
                                            r"without caching it"):
        traj = cached_plan(course, options)
    monkeypatch.setattr(io_module, "os", os)
    assert isinstance(traj, SampledTrajectory) and 0.5 < traj.duration < 5.0
    assert list((tmp_path / "cache").iterdir()) == []  # no entry, no temporary file
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        again = cached_plan(course, options)  # the disk has room again: planned and cached
    assert calls == ["hop", "hop"] and entry_path(course, options).is_file()
    t = np.linspace(0.0, traj.duration, 50)
    np.testing.assert_array_equal(again.evaluate(t).pos, traj.evaluate(t).pos)  # the same plan


def test_a_cache_folder_that_is_a_file_is_named_in_the_warning(files, tmp_path, monkeypatch):
    from planners.cache import cached_plan
    from planners.planner import PlanOptions

    monkeypatch.setenv("QUADRACE_CACHE", files["file"])  # was "(File exists)"
    with pytest.warns(RuntimeWarning, match=r"plan cache: cannot write .*a_file/hop-.*\.npz "
                                            r"\(.*a_file is a file, not a folder\)"):
        traj = cached_plan(load_course(files["hop"]), PlanOptions(**FAST_PLAN))
    assert 0.5 < traj.duration < 5.0 and Path(files["file"]).read_text() == "x"


def test_a_course_name_cannot_put_a_cache_entry_outside_the_cache(tmp_path, monkeypatch):
    from planners.cache import entry_path
    from planners.planner import PlanOptions

    monkeypatch.setenv("QUADRACE_CACHE", str(tmp_path / "cache"))
    for name in ("../../escape", "/abs/path", "..", "a\x00b", ""):
        course = dataclasses.replace(course_from_dict(_course(gates=[GATE])), name=name)
        path = entry_path(course, PlanOptions())
        assert path.parent == tmp_path / "cache" and not path.name.startswith("."), (name, path)
