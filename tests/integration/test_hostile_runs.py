"""Hostile run folders and injected faults: markers, damaged checkpoints, a SIGKILL between a
checkpoint's write and its rename, a full disk under each atomic write, a killed plan and
stale temporary files (see tests/integration/test_hostile.py)."""

from __future__ import annotations

import dataclasses
import errno
import json
import os
import re
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

import quadrace_env  # noqa: F401  (registers the ids)
import quadrace_env.io as io_module
from quadrace_env.course import course_from_dict, load_course
from tests.integration.hostile import GATE, FailingOs, course_dict, flip, run_meta
from tests.paths import ROOT
from train.__main__ import main as train_main
from train.fit import RUN_SCHEMA, RunError, find_checkpoint, read_run_meta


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
        path.write_bytes(flip(raw, 1000))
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
    ("schema-1", json.dumps(run_meta()), "run"),
    ("no-meta", None, None),
    ("another-tools-meta", '{"tool": "other", "version": 3}', None),
    ("a-json-list", "[1, 2]", None),
    ("legacy-pretrained", json.dumps({"version": "0.1.0", "git_commit": "abc", "command": ["fit"],
                                      "started": "Mon Dec 14 20:40:04 2026", "resumed": False}),
     "run"),
    ("corrupt", '{"schema": "quadrace-train-run", "sch', r"not a readable run marker"),
    ("newer-schema", json.dumps(run_meta(schema_version=99)),
     r"schema_version 99 is not one this QuadRace reads \(<= 1\)"),
    ("history-not-a-list", json.dumps(run_meta(history={"a": 1})),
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
    monkeypatch.setattr(io_module, "os", FailingOs(os))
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
        course = dataclasses.replace(course_from_dict(course_dict(gates=[GATE])), name=name)
        path = entry_path(course, PlanOptions())
        assert path.parent == tmp_path / "cache" and not path.name.startswith("."), (name, path)
