"""Hostile input: every bad argument, file or kwarg gets a clear error, never a raw traceback.

The cases are data, in the spirit of toppra's robustness suite: each names what it feeds in,
the error type it must raise (or, for a command line, a non-zero exit) and a regex of the
message, which must name the field or option and say what to give. A raw ``TypeError``,
``KeyError``, ``BadZipFile``, ``EOFError``, ``IsADirectoryError``, ``FileExistsError`` or numpy's
internal messages fail the case, as a hang or a silently wrong result would.

This file holds the command lines: bad options, every command's outputs in an unwritable
folder or replaced atomically, saved pictures, Ray cluster addresses, resume options and the
abbreviation scan. The other suites: the library's functions (test_hostile_library.py), run
folders and injected faults such as a SIGKILL between a checkpoint's write and its rename or a
full disk under each atomic write (test_hostile_runs.py), non-finite values at run time in the
envs (test_hostile_envs.py) and generated inputs (hypothesis, test_hostile_properties.py);
their shared data is tests/integration/hostile.py, the ``files`` fixture conftest.py.

No case plans a real trajectory except the 2 m gateless hop (under a second); the corrupt
cache entries are tested with a stand-in planner. The training faults run a 128-step fit
(marked slow: tens of seconds).
"""

from __future__ import annotations

import argparse
import ast
import errno
import importlib.util
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import quadrace_env  # noqa: F401  (registers the ids)
import quadrace_env.io as io_module
from controllers.__main__ import main as controllers_main
from planners.__main__ import main as planners_main
from quadrace_env.__main__ import main as quadrace_main
from quadrace_env.cli import report_errors
from quadrace_env.course import (
    load_course,
)
from quadrace_env.envs.__main__ import main as envs_main
from studies.__main__ import main as studies_main
from tests.integration.hostile import RAW, FailingOs
from tests.paths import ROOT
from train.__main__ import main as train_main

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
    ("make-suite-starts-nan", lambda a: _bench("make_suite").main(a),
     ["--starts", "nan", "--dir", "{dir}/suite"], "--starts must be finite headings"),
    ("make-suite-dir-is-a-file", lambda a: _bench("make_suite").main(a),
     ["--dir", "{file}"], "is a file; give a folder"),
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
        monkeypatch.setattr(io_module, "os", FailingOs(os))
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
        monkeypatch.setattr(io_module, "os", FailingOs(os))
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


