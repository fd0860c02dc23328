"""Training: ``python -m train fit`` (see :func:`fit`).

A run folder (never inside the package) holds::

    meta.json          the marker: schema, package version, git commit, and the history of
                       every start and resume (see RUN_SCHEMA)
    config.json        the resolved config (file + command-line overrides)
    checkpoints/       step_<N>/ {model.zip, vecnormalize.pkl, state.json}, latest.json
    best/              best model on the held-out seeds (+ its vecnormalize.pkl)
    final/             the model at the end of training
    metrics.json       learning curve (env steps, wall time, held-out metrics) and final numbers
    learning_curve.png the learning curve drawn (:mod:`train.curve`), at the end of training
    distill.json       with a [teacher]: the distillation's rounds (samples, fit error, laps)
    tb/                TensorBoard logs

A folder is a run by its ``meta.json`` (:func:`read_run_meta`); ``fit`` starts only in a new
or empty folder and ``--resume`` only in a run, so nothing else is ever overwritten (shipped
folders such as ``train/pretrained/*`` included) unless ``--overwrite`` is given, which first
removes the outputs listed above and leaves any other file.

Checkpoints are written into a fresh folder that is renamed into place, and every file is
replaced atomically (temporary file + ``os.replace``), so a killed run always leaves a
complete previous checkpoint. A write that fails (a full disk) stops the run with a
:class:`RunError` naming the path, the cause and the newest complete checkpoint, which is left
intact, and removes its temporary files. ``--resume`` first tidies what a killed write left
(:func:`tidy_interrupted_writes`); ``checkpoints/latest.json`` is only an index: it
continues from the newest *complete* checkpoint (every file its ``state.json`` lists there and
readable, :func:`find_checkpoint`), rebuilding the index when it is missing, corrupt or out of
date; it restores the step count, the model and the normaliser statistics, appends to
``meta.json``'s history, and runs a held-out evaluation that fell due at or before the resumed
step but was not recorded (a run killed between a checkpoint and its evaluation).
"""

from __future__ import annotations

import json
import os
import pickle
import re
import shutil
import subprocess
import sys
import time
import zipfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from quadrace_env.io import atomic_write_json, check_output_dir, read_json
from train.config import ConfigError, TrainConfig, algo_class, check_kwargs
from train.episodes import SB3Policy, run_episodes, summarise

__all__ = ["fit", "load_run", "run_model_dir", "RunError", "git_commit", "read_run_meta", "find_checkpoint",
           "tidy_interrupted_writes", "RUN_SCHEMA", "RUN_SCHEMA_VERSION", "RUN_OUTPUTS", "make_venv",
           "save_model_dir"]

#: ``meta.json``'s ``schema`` field, the marker of a run folder of ``train fit``. Schema 1 is
#: ``{"schema", "schema_version": 1, "version", "git_commit", "command", "started", "history"}``:
#: the top-level fields are those of the first start; ``history`` has one entry per start or
#: resume, ``{"command", "started", "version", "git_commit", "resumed_from_step",
#: "checkpoint", "evaluated_on_resume"}`` (the last three null / false for a fresh start).
RUN_SCHEMA = "quadrace-train-run"
RUN_SCHEMA_VERSION = 1
#: what ``fit`` writes in a run folder: what ``--overwrite`` removes before a fresh start
RUN_OUTPUTS = ("checkpoints", "best", "final", "tb", "metrics.json", "distill.json",
               "learning_curve.png", "config.json", "meta.json")
#: the keys of the ``meta.json`` that fit wrote before ``schema`` (the shipped pretrained runs)
_LEGACY_META = {"version", "git_commit", "command", "started", "resumed"}
_PRETRAINED = Path(__file__).resolve().parent / "pretrained"


class RunError(RuntimeError):
    """A run folder that cannot be used (the message says what is wrong and what to do)."""


def git_commit() -> str | None:
    """The commit of the checkout the package runs from, or None outside a git checkout."""
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).parent,
                             capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None


def make_venv(cfg: TrainConfig):
    """The training vector env of ``cfg``: the native batched env, SB3's adapter, monitor, norm."""
    from stable_baselines3.common.vec_env import VecMonitor, VecNormalize

    from quadrace_env.envs.sb3 import make_sb3_vec_env

    venv = VecMonitor(make_sb3_vec_env(cfg.env, num_envs=cfg.num_envs, seed=cfg.seed,
                                       **cfg.env_kwargs))
    if cfg.normalize_obs or cfg.normalize_reward:
        venv = VecNormalize(venv, norm_obs=cfg.normalize_obs, norm_reward=cfg.normalize_reward,
                            gamma=cfg.algo_kwargs.get("gamma", 0.99))
    return venv


def _vecnormalize(venv):
    from stable_baselines3.common.vec_env import VecNormalize

    return venv if isinstance(venv, VecNormalize) else None


def save_model_dir(target: Path, model, venv, state: dict) -> None:
    """Write ``model.zip`` (+ normaliser, ``state.json``) into ``target`` atomically (rename).

    ``state.json`` lists the folder's other files, so a scan can tell a complete checkpoint.
    The files go into ``.<name>.tmp-<pid>``, which replaces ``target`` by two renames (the old
    folder to ``.<name>.old-<pid>``, then the new one into place); a kill between them leaves
    both, for :func:`tidy_interrupted_writes`. A failed write (``OSError``) removes the
    temporary folder, puts the old one back, and re-raises: ``target`` is as it was. Public
    because every model folder of a run (checkpoints, ``best``, ``final``) is written this way,
    and a run folder made elsewhere (a test's untrained run) must look the same to
    :func:`load_run`.
    """
    tmp = target.parent / f".{target.name}.tmp-{os.getpid()}"
    old = target.parent / f".{target.name}.old-{os.getpid()}"
    try:
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        model.save(tmp / "model.zip")
        files = ["model.zip"]
        vn = _vecnormalize(venv)
        if vn is not None:
            vn.save(str(tmp / "vecnormalize.pkl"))
            files.append("vecnormalize.pkl")
        atomic_write_json(tmp / "state.json", {**state, "files": files})  # last: it is whole
        if target.exists():
            target.rename(old)
        tmp.rename(target)
    except OSError:
        if old.exists() and not target.exists():
            old.rename(target)
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    shutil.rmtree(old, ignore_errors=True)


@contextmanager
def _writing(run: Path, path: Path) -> Iterator[None]:
    """Turn a failed write of ``path`` (``OSError``: a full disk, ...) into a clear RunError.

    The message names the path, the cause and the newest complete checkpoint (left intact by
    the atomic writes), and says how to go on.
    """
    try:
        yield
    except OSError as exc:
        cause = exc.strerror or str(exc) or type(exc).__name__
        try:
            kept = f"the newest complete checkpoint, {find_checkpoint(run).name}, is intact"
        except RunError:
            kept = "no complete checkpoint was written before it"
        raise RunError(f"{path}: cannot write ({cause}); training stopped and {kept}: free "
                       "space (or make the folder writable) and continue with --resume") from None


def tidy_interrupted_writes(run: str | Path) -> list[str]:
    """Clear what a killed run left half-done in ``run``; returns one line per fix.

    ``.<name>.old-<pid>`` folders (a kill between :func:`save_model_dir`'s two renames) are
    renamed back when ``<name>`` is missing, else removed; ``.<name>.tmp-<pid>`` folders and
    ``.<name>.<random>.tmp<.suffix>`` files (writes killed before their rename; never read)
    are removed. Run folders are written by one ``fit`` at a time, so no live write is hit.
    """
    run = Path(run)
    done = []
    for folder in (run, run / "checkpoints"):
        if not folder.is_dir():
            continue
        for p in sorted(folder.iterdir()):
            old = re.fullmatch(r"\.(.+)\.old-\d+", p.name)
            if old and p.is_dir() and not (folder / old.group(1)).exists():
                p.rename(folder / old.group(1))
                done.append(f"restored {folder / old.group(1)} from {p.name} (a kill between the "
                            "two renames that replace it)")
            elif (old and p.is_dir()) or (re.fullmatch(r"\..+\.tmp-\d+", p.name) and p.is_dir()):
                shutil.rmtree(p)
                done.append(f"removed {p} (left by a killed write)")
            elif re.fullmatch(r"\..+\.tmp(\.\w+)?", p.name) and p.is_file():
                p.unlink()
                done.append(f"removed {p} (left by a killed write)")
    return done


def _checkpoint(run: Path, model, venv, t0_wall: float, keep: int = 2) -> Path:
    ck = run / "checkpoints"
    name = f"step_{model.num_timesteps:09d}"
    with _writing(run, ck / name):
        ck.mkdir(parents=True, exist_ok=True)
        save_model_dir(ck / name, model, venv, {"num_timesteps": int(model.num_timesteps),
                                                "wall_s": time.perf_counter() - t0_wall})
    with _writing(run, ck / "latest.json"):
        atomic_write_json(ck / "latest.json", {"dir": name,
                                               "num_timesteps": int(model.num_timesteps)})
    for old in sorted(p for p in ck.glob("step_*") if p.is_dir())[:-keep]:
        shutil.rmtree(old, ignore_errors=True)
    return ck / name


def _write_json(run: Path, path: Path, obj) -> None:
    """:func:`atomic_write_json`, a failure being :func:`_writing`'s RunError."""
    with _writing(run, path):
        atomic_write_json(path, obj)


def _rewards(rows: list) -> list[float]:
    """The held-out episode rewards of learning-curve rows (None: non-finite, left out)."""
    return [r["episode_reward"] for r in rows
            if isinstance(r, dict) and isinstance(r.get("episode_reward"), int | float)]


def _callbacks(cfg: TrainConfig, run: Path, venv, history: list, t_start: float,
               wall_offset: float, start_steps: int, best: float, on_evaluation=None):
    from stable_baselines3.common.callbacks import BaseCallback

    class Periodic(BaseCallback):
        """Atomic checkpoints and held-out evaluations every K env steps."""

        def __init__(self):
            super().__init__()
            self.next_ck = (start_steps // cfg.checkpoint_every + 1) * cfg.checkpoint_every
            self.next_ev = (start_steps // cfg.eval_every + 1) * cfg.eval_every
            self.best = best  # the best held-out reward so far (best/ holds its model)
            self.opening: float | None = -1.0  # the curriculum's radius in the envs (-1: unset)
            self.funnel: tuple[float, float] | None = None  # the curriculum's funnel, once set

        def _on_step(self) -> bool:
            n = self.model.num_timesteps
            if cfg.curriculum:  # the gate-opening curriculum, in 5 mm steps
                r = cfg.opening(n)
                r = None if r is None else round(r / 0.005) * 0.005
                if r != self.opening:
                    venv.env_method("set_opening", r)
                    self.opening = r
                funnel = cfg.funnel(n)
                if funnel is not None and funnel != self.funnel:
                    venv.env_method("set_funnel", *funnel)
                    self.funnel = funnel
            if n >= self.next_ck:
                _checkpoint(run, self.model, venv, t_start - wall_offset)
                self.next_ck += cfg.checkpoint_every
            if n >= self.next_ev:
                self.evaluate()
                self.next_ev += cfg.eval_every
            return True

        def evaluate(self) -> None:
            m = summarise(run_episodes(SB3Policy(self.model, _vecnormalize(venv)), cfg.env,
                                       cfg.evaluation_kwargs, range(*cfg.eval_seeds)))
            row = {"timesteps": int(self.model.num_timesteps),
                   "wall_s": round(time.perf_counter() - t_start + wall_offset, 2),
                   **{k: m[k] for k in ("episode_reward", "rms_pos_error", "max_pos_error",
                                        "crash_rate", "completion_rate", "gates_passed_mean",
                                        "lap_time")}}
            row = {k: (None if isinstance(v, float) and not np.isfinite(v) else v)
                   for k, v in row.items()}
            history.append(row)
            if getattr(self.model, "_logger", None) is not None:  # set up by learn()
                for k, v in row.items():
                    if k != "timesteps" and isinstance(v, float) and np.isfinite(v):
                        self.logger.record(f"heldout/{k}", v)
            if row["episode_reward"] is not None and row["episode_reward"] > self.best:
                self.best = row["episode_reward"]
                with _writing(run, run / "best"):
                    save_model_dir(run / "best", self.model, venv, row)
            _write_json(run, run / "metrics.json", {"learning_curve": history})
            if on_evaluation is not None:  # last: the run folder already holds the row
                on_evaluation(row)

    return Periodic()


def _new_meta(history: list) -> dict:
    """A schema-1 ``meta.json`` whose top-level fields are those of ``history[0]``."""
    first = history[0]
    return {"schema": RUN_SCHEMA, "schema_version": RUN_SCHEMA_VERSION,
            **{k: first.get(k) for k in ("version", "git_commit", "command", "started")},
            "history": history}


def _history_entry(*, resumed_from: Path | None = None, steps: int | None = None,
                   evaluated: bool = False) -> dict:
    """This start's (or resume's) entry of ``meta.json``'s history."""
    from quadrace_env import __version__

    return {"command": sys.argv, "started": time.ctime(), "version": __version__,
            "git_commit": git_commit(), "resumed_from_step": steps,
            "checkpoint": None if resumed_from is None else resumed_from.name,
            "evaluated_on_resume": evaluated}


def read_run_meta(run: str | Path) -> dict | None:
    """``run``'s ``meta.json`` in schema 1, or None when ``run`` is not a run of ``train fit``.

    The marker is ``meta.json`` with ``"schema": RUN_SCHEMA``. A ``meta.json`` with exactly the
    keys fit wrote before the schema (the shipped pretrained runs) is read as a run with one
    start in its history; the next resume writes it back in schema 1. Any other ``meta.json``
    (another tool's) is not a marker.

    Raises:
        RunError: ``meta.json`` is unreadable or corrupt, or a newer schema version.
    """
    path = Path(run) / "meta.json"
    if not path.is_file():
        return None
    fix = (f"restore it to resume the run, or pass --overwrite to start a new run in "
           f"{path.parent}")
    try:
        meta = json.loads(path.read_text())
    except (ValueError, OSError) as exc:  # (a bad encoding is a ValueError too)
        raise RunError(f"{path} is not a readable run marker ({type(exc).__name__}: {exc}); "
                       f"{fix}") from None
    if not isinstance(meta, dict):
        return None
    if meta.get("schema") == RUN_SCHEMA:
        version = meta.get("schema_version")
        if not isinstance(version, int) or version > RUN_SCHEMA_VERSION:
            raise RunError(f"{path}: schema_version {version!r} is not one this QuadRace reads "
                           f"(<= {RUN_SCHEMA_VERSION}); use the version that wrote it")
        if not (isinstance(meta.get("history"), list) and meta["history"]
                and all(isinstance(h, dict) for h in meta["history"])):
            raise RunError(f"{path}: field 'history' must be a non-empty list of objects; {fix}")
        return meta
    if set(meta) == _LEGACY_META:
        entry = {k: meta[k] for k in ("command", "started", "version", "git_commit")}
        entry.update(resumed_from_step=None, checkpoint=None, evaluated_on_resume=False)
        if meta["resumed"]:  # a resume that replaced the original start's record
            entry["note"] = "a resume's record; the start before it was not kept"
        return _new_meta([entry])
    return None


def _step_number(d: Path) -> int | None:
    m = re.fullmatch(r"step_(\d+)", d.name)
    return int(m.group(1)) if m and d.is_dir() else None


def _file_problem(path: Path) -> str | None:
    """Why a checkpoint file cannot be used (None: it is there and reads back)."""
    if not path.is_file():
        return f"{path.name} is missing"
    try:
        if path.suffix == ".zip":
            with zipfile.ZipFile(path) as z:
                bad = z.testzip()
            if bad is not None:
                return f"{path.name} cannot be loaded (member {bad!r} fails its CRC check)"
        elif path.suffix == ".pkl":
            with path.open("rb") as fh:
                pickle.load(fh)  # noqa: S301 - the run's own normaliser, as resume loads it
        elif path.suffix == ".json":
            json.loads(path.read_text())
    except Exception as exc:  # noqa: BLE001 - zip, pickle and JSON readers raise many types
        return f"{path.name} cannot be loaded ({type(exc).__name__}: {exc})"
    return None


def _checkpoint_problem(d: Path, needs_normaliser: bool) -> str | None:
    """Why checkpoint folder ``d`` is incomplete (None: complete, it can be resumed from).

    Complete: ``state.json`` readable with an integer ``num_timesteps``, and every file it
    lists (``model.zip``, plus ``vecnormalize.pkl`` when ``needs_normaliser`` for a
    checkpoint written before ``state.json`` listed its files) there and readable.
    """
    problem = _file_problem(d / "state.json")
    if problem is not None:
        return problem
    state = read_json(d / "state.json")
    if not (isinstance(state, dict) and isinstance(state.get("num_timesteps"), int)):
        return "state.json has no integer num_timesteps"
    files = state.get("files", ["model.zip"] + (["vecnormalize.pkl"] if needs_normaliser else []))
    if not (isinstance(files, list) and all(isinstance(f, str) and f == Path(f).name
                                            for f in files)):
        return f"state.json's files {files!r} is not a list of file names"
    for name in files:
        problem = _file_problem(d / name)
        if problem is not None:
            return problem
    return None


def find_checkpoint(run: str | Path, *, needs_normaliser: bool = False) -> Path:
    """The newest complete checkpoint folder of ``run`` (``checkpoints/step_<N>``).

    ``checkpoints/latest.json`` is only an index: the folders are scanned, most steps first,
    and the first complete one (:func:`_checkpoint_problem`) is taken, whatever the index says.

    Raises:
        RunError: no complete checkpoint; the message names each folder's problem (nothing
            in the run folder is changed).
    """
    ck = Path(run) / "checkpoints"
    found = sorted((p for p in ck.glob("step_*") if _step_number(p) is not None),
                   key=_step_number, reverse=True) if ck.is_dir() else []
    problems = []
    for d in found:
        problem = _checkpoint_problem(d, needs_normaliser)
        if problem is None:
            return d
        problems.append(f"{d.name}: {problem}")
    what = "; ".join(problems) if problems else f"{ck} holds no step_<N> checkpoint folder"
    raise RunError(f"{run}: no checkpoint to resume from ({what}); the run folder was left as "
                   "it is: restore a checkpoint, or pass --overwrite to start the run afresh")


def _index_problem(run: Path, d: Path) -> str | None:
    """Why ``checkpoints/latest.json`` does not name checkpoint ``d`` (None: it does)."""
    pointer = run / "checkpoints" / "latest.json"
    if not pointer.is_file():
        return f"{pointer} is missing"
    try:
        named = json.loads(pointer.read_text())["dir"]
    except (ValueError, OSError, KeyError, TypeError) as exc:
        return f"{pointer} is corrupt ({type(exc).__name__}: {exc})"
    if named != d.name:
        return f"{pointer} names {named!r}, not the newest complete checkpoint"
    return None


def run_model_dir(run_dir: str | Path, *, which: str = "best") -> tuple[TrainConfig, Path]:
    """``(config, folder of model.zip)`` of a run's ``best``, ``final`` or ``latest`` model.

    ``best`` falls back to ``final`` (a run whose held-out reward never improved); ``latest``
    is the newest complete checkpoint.

    Raises:
        RunError: not a run folder (no ``config.json``), or no such model.
    """
    run = Path(run_dir)
    if not (run / "config.json").is_file():
        raise RunError(f"{run}: not a run folder (no config.json); train one with "
                       "`python -m train fit`")
    cfg = TrainConfig.from_dict(read_json(run / "config.json"), source=str(run / "config.json"))
    if which == "latest":
        return cfg, find_checkpoint(run, needs_normaliser=cfg.normalize_obs or cfg.normalize_reward)
    d = run / which
    if not (d / "model.zip").is_file():
        d = run / "final" if which == "best" else d
    if not (d / "model.zip").is_file():
        raise RunError(f"{run}: no {which} model ({d / 'model.zip'} is missing)")
    return cfg, d


#: env kwargs that give the observations and actions their meaning: ``init_from`` needs them equal
SPACE_KWARGS = ("action_mode", "control_hz", "layout", "base_controller", "residual_mode",
                "residual_scale")


def check_init_from(cfg: TrainConfig) -> tuple[Path, TrainConfig]:
    """``cfg.init_from``'s run folder and config, checked against ``cfg`` (no model loaded).

    A relative path is looked up in the working folder, then in the repository (so
    ``train/pretrained/NAME`` works from anywhere).

    Raises:
        RunError: no run there, or another env id, algorithm family or :data:`SPACE_KWARGS`
            value than ``cfg``'s.
    """
    src = Path(cfg.init_from)
    if not src.is_absolute() and not src.exists():
        src = Path(__file__).resolve().parents[1] / src
    what = f"init_from {cfg.init_from!r}"
    if not (src / "config.json").is_file():
        raise RunError(f"{what}: no run folder there (no config.json); give a train fit run "
                       "folder, e.g. train/pretrained/race_lean_ppo")
    src_cfg, _ = run_model_dir(src)
    if {src_cfg.algo, cfg.algo} - {"ppo", "lean_ppo"} and src_cfg.algo != cfg.algo:
        raise RunError(f"{what} is a {src_cfg.algo} run; this one is {cfg.algo}")
    if src_cfg.env != cfg.env:
        raise RunError(f"{what} is a {src_cfg.env} run; this one is {cfg.env}")
    for key in SPACE_KWARGS:  # what the observations and actions mean, beyond their shapes
        if src_cfg.env_kwargs.get(key) != cfg.env_kwargs.get(key):
            raise RunError(f"{what} ran with {key}={src_cfg.env_kwargs.get(key)!r}, this config "
                           f"has {cfg.env_kwargs.get(key)!r}; give the same")
    return src, src_cfg


def init_from_run(model, venv, cfg: TrainConfig,
                  source: tuple[Path, TrainConfig] | None = None) -> None:
    """Start ``model`` from ``cfg.init_from``'s best model (see :mod:`train.config`).

    The weights (log std included) and, where both normalise, the observation and return
    statistics as plain running statistics that go on updating (a frozen source's too), with
    the source's sample count, so they move as slowly as they would have in the source run;
    the optimiser is new.

    ``source``: :func:`check_init_from`'s result where the caller has it already.

    Raises:
        RunError: as :func:`check_init_from`, or another space shape, network size or
            normalisation.
    """
    from stable_baselines3.common.running_mean_std import RunningMeanStd
    from stable_baselines3.common.vec_env import VecNormalize

    src, src_cfg = source or check_init_from(cfg)
    what = f"init_from {cfg.init_from!r}"
    _, src_model, src_vn = load_run(src)
    for space in ("observation_space", "action_space"):
        a, b = getattr(src_model, space), getattr(model, space)
        if a.shape != b.shape:
            raise RunError(f"{what}: its {space} has shape {a.shape}, this env's {b.shape}; "
                           "start from a run of the same env settings (action_mode, ...)")
    try:
        model.policy.load_state_dict(src_model.policy.state_dict())
    except RuntimeError:
        raise RunError(f"{what}: its network differs from [algo_kwargs] policy_kwargs; give "
                       f"the same net_arch as its config.json") from None
    mine = venv if isinstance(venv, VecNormalize) else None
    if ((mine is None) != (src_vn is None) or (src_cfg.normalize_obs, src_cfg.normalize_reward)
            != (cfg.normalize_obs, cfg.normalize_reward)):
        raise RunError(f"{what}: it normalises (obs, reward) = "
                       f"{(src_cfg.normalize_obs, src_cfg.normalize_reward)}, this config "
                       f"{(cfg.normalize_obs, cfg.normalize_reward)}; give the same")
    if mine is not None:  # plain statistics that go on updating (a frozen source's too)
        for name in ("obs_rms", "ret_rms"):
            theirs = getattr(src_vn, name)
            ours = RunningMeanStd(shape=np.shape(getattr(mine, name).mean))
            ours.mean, ours.var = np.array(theirs.mean, copy=True), np.array(theirs.var, copy=True)
            ours.count = float(theirs.count)
            setattr(mine, name, ours)


def load_run(run_dir: str | Path, *, which: str = "best"):
    """``(config, model, vecnormalize or None)`` of a run (``best``, ``final`` or ``latest``)."""
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    cfg, d = run_model_dir(run_dir, which=which)
    try:
        model = algo_class(cfg.algo).load(d / "model.zip", device="cpu")
    except Exception as exc:  # noqa: BLE001 - SB3 raises many types for a bad zip
        raise RunError(f"{d / 'model.zip'} cannot be loaded ({type(exc).__name__}: {exc}); the "
                       "file is corrupt — retrain or resume from another checkpoint") from None
    vn = None
    if (d / "vecnormalize.pkl").is_file():
        import gymnasium as gym

        dummy = DummyVecEnv([lambda: gym.make(cfg.env, **cfg.env_kwargs)])
        try:
            vn = VecNormalize.load(str(d / "vecnormalize.pkl"), dummy)
        except Exception as exc:  # noqa: BLE001
            raise RunError(f"{d / 'vecnormalize.pkl'} cannot be loaded ({exc})") from None
        vn.training = False
        vn.norm_reward = False
    return cfg, model, vn


#: the config fields a resume must keep: the saved model, normaliser and env are made of them
RESUME_FIXED = ("seed", "num_envs", "normalize_obs", "normalize_reward", "env_kwargs",
                "algo_kwargs", "teacher")


def _check_fresh(run: Path) -> None:
    """Refuse a fresh start in a non-empty folder (``RunError`` saying what it holds)."""
    if not run.is_dir() or not any(run.iterdir()):
        return
    if run.resolve().is_relative_to(_PRETRAINED):
        raise RunError(f"{run} is a pretrained run shipped with the package; a fresh fit would "
                       "replace its model and metrics: choose another --run-dir, or pass "
                       "--overwrite to retrain it in place")
    if read_run_meta(run) is not None:
        raise RunError(f"{run} already holds a run (its meta.json); pass --resume to continue "
                       "it, --overwrite to start it afresh, or choose another --run-dir")
    raise RunError(f"{run} is not empty and is not a run folder of `python -m train fit` (no "
                   "meta.json marker); choose a new or empty --run-dir, or pass --overwrite to "
                   f"write the run there (fit's outputs {', '.join(RUN_OUTPUTS)} are replaced, "
                   "other files kept)")


def _remove_outputs(run: Path) -> None:
    """``--overwrite``: remove what fit writes (:data:`RUN_OUTPUTS`), the marker last."""
    for name in RUN_OUTPUTS:
        path = run / name
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        elif path.exists() or path.is_symlink():
            path.unlink()


def fit(cfg: TrainConfig, run_dir: str | Path, *, resume: bool = False, overwrite: bool = False,
        progress_bar: bool = True, on_evaluation: Callable[[dict], None] | None = None) -> dict:
    """Train ``cfg`` into ``run_dir`` (see the module docstring); returns the final metrics.

    A fresh start needs a new or empty ``run_dir`` unless ``overwrite``; ``resume`` continues
    the run there from its newest complete checkpoint. ``on_evaluation`` is called with each
    row of the learning curve once it is in ``metrics.json`` (on a resume, first with the rows
    kept from before it): a sweep reports them to Ray Tune.

    Raises:
        RunError: ``run_dir`` cannot be used (inside the package, a file, not empty and not a
            run, already a run, no complete checkpoint to resume from, ...); checked before any
            environment is made, and nothing in the folder is changed (but for what
            :func:`tidy_interrupted_writes` clears on a resume). Later, a write that fails
            (a full disk): the message names the path, the cause and the newest complete
            checkpoint, which is intact.
        ConfigError: ``cfg``'s kwargs are not the environment's or the algorithm's.
    """
    from stable_baselines3.common.vec_env import VecNormalize

    run = Path(run_dir)
    pkg = Path(__file__).resolve().parent.parent
    if run.resolve().is_relative_to(pkg / "train") and "pretrained" not in run.parts:
        raise RunError(f"run_dir {run} is inside the package; write runs elsewhere (e.g. runs/)")
    if resume and overwrite:
        raise RunError("--resume continues the run in run_dir and --overwrite starts one afresh "
                       "there; give one of them")
    try:  # before any environment is made or folder created
        check_output_dir(run, option="run_dir")
    except ValueError as exc:
        raise RunError(str(exc)) from None
    check_kwargs(cfg)
    history: list = []
    best = -np.inf
    wall_offset = 0.0
    eval_due = False
    if resume:  # everything checked before any environment is made
        meta = read_run_meta(run)
        if meta is None:
            raise RunError(f"{run}: not a run folder of `python -m train fit` (no meta.json "
                           "marker), so there is nothing to resume; start without --resume")
        if not (run / "config.json").is_file():
            raise RunError(f"{run}: the run has no config.json; pass --overwrite to start it "
                           "afresh")
        stored = read_json(run / "config.json")
        if not isinstance(stored, dict) or stored.get("env") != cfg.env or \
                stored.get("algo") != cfg.algo:
            stored = stored if isinstance(stored, dict) else {}
            raise RunError(f"{run}: was trained with env={stored.get('env')!r}, "
                           f"algo={stored.get('algo')!r}; resume with the same config")
        now = json.loads(json.dumps(cfg.to_dict()))
        for key in RESUME_FIXED:  # what the saved model and env already are (timesteps may grow)
            if stored.get(key) != now.get(key):
                raise RunError(f"{run}: was trained with {key}={stored.get(key)!r}, not "
                               f"{now.get(key)!r}; resume with the run's own values (its "
                               "config.json), or pass --overwrite to start afresh with these")
        with _writing(run, run):  # what a killed write left: put back or removed, then scan
            for line in tidy_interrupted_writes(run):
                print(line, file=sys.stderr)
        d = find_checkpoint(run, needs_normaliser=cfg.normalize_obs or cfg.normalize_reward)
    elif not overwrite:
        _check_fresh(run)
    # the source run's config, checked before any environment is made
    source = check_init_from(cfg) if cfg.init_from is not None and not resume else None
    venv = make_venv(cfg)
    algo = algo_class(cfg.algo)
    if resume:
        try:
            model = algo.load(d / "model.zip", env=venv, device="cpu")
        except Exception as exc:  # noqa: BLE001
            venv.close()
            raise RunError(f"{d / 'model.zip'} cannot be loaded ({type(exc).__name__}); the run "
                           "folder was left as it is") from None
        if (d / "vecnormalize.pkl").is_file():
            inner = venv.venv if isinstance(venv, VecNormalize) else venv
            venv = VecNormalize.load(str(d / "vecnormalize.pkl"), inner)
            model.set_env(venv)
        steps = int(model.num_timesteps)
        if (run / "metrics.json").is_file():
            metrics = read_json(run / "metrics.json")
            curve = metrics.get("learning_curve", []) if isinstance(metrics, dict) else []
            curve = curve if isinstance(curve, list) else []
            best = max(_rewards(curve), default=-np.inf)  # best/ may hold a later model
            # rows after the checkpoint describe a model the resumed run no longer has
            history = [r for r in curve if isinstance(r, dict)
                       and isinstance(r.get("timesteps"), int) and r["timesteps"] <= steps]
        wall_offset = float(read_json(d / "state.json").get("wall_s", 0.0))
        # the evaluation scheduled at or before the checkpoint, if a kill skipped it
        due = steps // cfg.eval_every * cfg.eval_every
        eval_due = (due > 0 and steps < cfg.timesteps
                    and not any(r["timesteps"] >= due for r in history))
        why = _index_problem(run, d)
        if why is not None:  # latest.json is only an index: rebuilt from the scan
            _write_json(run, run / "checkpoints" / "latest.json",
                        {"dir": d.name, "num_timesteps": steps})
            print(f"{why}; rebuilt it from the checkpoint folders: resuming from {d.name}",
                  file=sys.stderr)
        meta["history"].append(_history_entry(resumed_from=d, steps=steps, evaluated=eval_due))
        _write_json(run, run / "meta.json", _new_meta(meta["history"]))
    else:
        tb = None
        try:
            import tensorboard  # noqa: F401

            tb = str(run / "tb")
        except ImportError:  # pragma: no cover - tensorboard is a dependency
            print("tensorboard not installed: no TensorBoard logs", file=sys.stderr)
        try:  # made before the run folder, so a bad value leaves no empty folder behind
            model = algo("MlpPolicy", venv, seed=cfg.seed, device="cpu", tensorboard_log=tb,
                         verbose=0, **cfg.algo_kwargs)
        except (TypeError, ValueError, AssertionError) as exc:  # SB3 asserts some values
            venv.close()
            raise ConfigError(f"{cfg.name}: [algo_kwargs] {cfg.algo_kwargs} with {cfg.num_envs} "
                              f"envs rejected by SB3's {algo.__name__} ({type(exc).__name__}: "
                              f"{exc})") from None
        freeze = (cfg.teacher or {}).get("freeze_obs_stats", False)
        if not isinstance(freeze, bool) or (freeze and not cfg.normalize_obs):
            venv.close()
            raise RunError(f"teacher freeze_obs_stats={freeze!r}: give true (with "
                           "normalize_obs = true) or false")
        if cfg.init_from is not None:
            try:
                init_from_run(model, venv, cfg, source)
            except BaseException:
                venv.close()
                raise
        with _writing(run, run):
            if overwrite and run.is_dir():
                _remove_outputs(run)
            run.mkdir(parents=True, exist_ok=True)
        _write_json(run, run / "meta.json", _new_meta([_history_entry()]))  # the marker first
        if cfg.teacher:
            from train.teacher import DISTILL_KEYS, distill, freeze_obs_stats, make_teacher

            t_bc = time.perf_counter()
            spec = cfg.teacher
            bc = distill(model, venv, lambda core: make_teacher(spec, cfg.env_kwargs, core),
                         env_id=cfg.env, env_kwargs=cfg.env_kwargs, num_envs=cfg.num_envs,
                         seed=cfg.seed,
                         **{k: spec[k] for k in DISTILL_KEYS if k in spec})
            if freeze:
                freeze_obs_stats(venv)
            wall_offset = time.perf_counter() - t_bc
            record = {"behaviour_cloning": bc, "wall_s": round(wall_offset, 2)}
            _write_json(run, run / "distill.json", record)
            print(json.dumps(record))
    _write_json(run, run / "config.json", cfg.to_dict())
    t_start = time.perf_counter()
    cb = _callbacks(cfg, run, venv, history, t_start, wall_offset, int(model.num_timesteps), best,
                    on_evaluation)
    for row in history if on_evaluation is not None else ():  # the rows kept on a resume
        on_evaluation(row)
    if ((cfg.teacher or cfg.init_from) and not resume) or eval_due:
        cb.init_callback(model)
        cb.evaluate()  # the distilled or initial policy before any RL step, or a skipped one
    remaining = cfg.timesteps - int(model.num_timesteps)
    rollout = getattr(model, "n_steps", 0) * cfg.num_envs  # on-policy: whole rollouts only
    if remaining > 0 and rollout and remaining % rollout:
        end = int(model.num_timesteps) + -(-remaining // rollout) * rollout
        print(f"note: {cfg.algo} collects whole rollouts of n_steps x num_envs = {rollout} env "
              f"steps, so training runs to {end} steps (timesteps = {cfg.timesteps})",
              file=sys.stderr)
    at = (cfg.curriculum or {}).get("funnel_at_step")
    if at is not None and at >= cfg.timesteps:
        print(f"note: the curriculum's funnel_at_step = {at} is not reached by timesteps = "
              f"{cfg.timesteps}: the funnel stays [env_kwargs]'", file=sys.stderr)
    if remaining > 0:
        model.learn(total_timesteps=remaining, callback=cb, reset_num_timesteps=False,
                    progress_bar=progress_bar, tb_log_name="run")
    else:
        cb.init_callback(model)
    _checkpoint(run, model, venv, t_start - wall_offset)
    cb.evaluate()
    with _writing(run, run / "final"):
        save_model_dir(run / "final", model, venv, {"num_timesteps": int(model.num_timesteps)})
    result = {"learning_curve": history, "num_timesteps": int(model.num_timesteps),
              "train_wall_s": round(time.perf_counter() - t_start + wall_offset, 2),
              "final": history[-1] if history else None}
    _write_json(run, run / "metrics.json", result)
    if history:  # the picture is a convenience: a failure to draw it is a warning
        from train.curve import plot_learning_curve

        try:
            plot_learning_curve(run)
        except (OSError, ValueError) as exc:
            print(f"warning: no learning_curve.png ({exc}); the run is complete: draw it with "
                  f"python -m train curve --run-dir {run}", file=sys.stderr)
    print(json.dumps({"run_dir": str(run), "num_timesteps": result["num_timesteps"],
                      "train_wall_s": result["train_wall_s"], "final": result["final"]}))
    venv.close()
    return result
