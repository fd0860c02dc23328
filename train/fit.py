"""Training: ``python -m train fit`` (see :func:`fit`).

A run folder (never inside the package) holds::

    config.json        the resolved config (file + command-line overrides)
    meta.json          package version, git commit, command, start time
    checkpoints/       step_<N>/ {model.zip, vecnormalize.pkl, state.json}, latest.json
    best/              best model on the held-out seeds (+ its vecnormalize.pkl)
    final/             the model at the end of training
    metrics.json       learning curve (env steps, wall time, held-out metrics) and final numbers
    distill.json       with a [teacher]: the distillation's rounds (samples, fit error, laps)
    tb/                TensorBoard logs

Checkpoints are written into a fresh folder that is renamed into place, and ``latest.json`` is
replaced atomically, so a killed run always leaves a complete previous checkpoint. ``--resume``
continues from ``latest.json``: the step count, the model and the normaliser statistics.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from quadrace_env.io import atomic_write_json, check_output_dir, read_json
from train.config import ConfigError, TrainConfig, check_kwargs
from train.episodes import SB3Policy, run_episodes, summarise

__all__ = ["fit", "load_run", "RunError", "git_commit"]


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


def _algo_class(name: str):
    from stable_baselines3 import PPO, SAC

    return {"ppo": PPO, "sac": SAC}[name]


def _make_venv(cfg: TrainConfig):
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


def _save_model_dir(target: Path, model, venv, state: dict) -> None:
    """Write ``model.zip`` (+ normaliser, ``state.json``) into ``target`` atomically (rename)."""
    tmp = target.parent / f".{target.name}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    model.save(tmp / "model.zip")
    vn = _vecnormalize(venv)
    if vn is not None:
        vn.save(str(tmp / "vecnormalize.pkl"))
    atomic_write_json(tmp / "state.json", state)
    old = target.parent / f".{target.name}.old-{os.getpid()}"
    if target.exists():
        target.rename(old)
    tmp.rename(target)
    shutil.rmtree(old, ignore_errors=True)


def _checkpoint(run: Path, model, venv, t0_wall: float, keep: int = 2) -> Path:
    ck = run / "checkpoints"
    ck.mkdir(parents=True, exist_ok=True)
    name = f"step_{model.num_timesteps:09d}"
    _save_model_dir(ck / name, model, venv, {"num_timesteps": int(model.num_timesteps),
                                             "wall_s": time.perf_counter() - t0_wall})
    atomic_write_json(ck / "latest.json", {"dir": name, "num_timesteps": int(model.num_timesteps)})
    for old in sorted(p for p in ck.glob("step_*") if p.is_dir())[:-keep]:
        shutil.rmtree(old, ignore_errors=True)
    return ck / name


def _callbacks(cfg: TrainConfig, run: Path, venv, history: list, t_start: float,
               wall_offset: float, start_steps: int):
    from stable_baselines3.common.callbacks import BaseCallback

    class Periodic(BaseCallback):
        """Atomic checkpoints and held-out evaluations every K env steps."""

        def __init__(self):
            super().__init__()
            self.next_ck = (start_steps // cfg.checkpoint_every + 1) * cfg.checkpoint_every
            self.next_ev = (start_steps // cfg.eval_every + 1) * cfg.eval_every
            self.best = max((h["episode_reward"] for h in history), default=-np.inf)
            self.opening: float | None = -1.0  # the curriculum's radius in the envs (-1: unset)

        def _on_step(self) -> bool:
            n = self.model.num_timesteps
            if cfg.curriculum:  # the gate-opening curriculum, in 5 mm steps
                r = cfg.opening(n)
                r = None if r is None else round(r / 0.005) * 0.005
                if r != self.opening:
                    venv.env_method("set_opening", r)
                    self.opening = r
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
            if row["episode_reward"] > self.best:
                self.best = row["episode_reward"]
                _save_model_dir(run / "best", self.model, venv, row)
            atomic_write_json(run / "metrics.json", {"learning_curve": history})

    return Periodic()


def _latest(run: Path) -> Path:
    pointer = run / "checkpoints" / "latest.json"
    if not pointer.is_file():
        raise RunError(f"{run}: no checkpoint to resume from ({pointer} is missing); start "
                       "without --resume")
    try:
        d = run / "checkpoints" / read_json(pointer)["dir"]
    except (ValueError, KeyError, TypeError) as exc:
        raise RunError(f"{pointer} is corrupt ({exc}); delete it to resume from an older "
                       "checkpoint folder or start afresh") from None
    if not (d / "model.zip").is_file():
        raise RunError(f"checkpoint {d} has no model.zip; the run folder was left as it is")
    return d


def load_run(run_dir: str | Path, *, which: str = "best"):
    """``(config, model, vecnormalize or None)`` of a run (``best``, ``final`` or ``latest``)."""
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    run = Path(run_dir)
    if not (run / "config.json").is_file():
        raise RunError(f"{run}: not a run folder (no config.json); train one with "
                       "`python -m train fit`")
    cfg = TrainConfig.from_dict(read_json(run / "config.json"), source=str(run / "config.json"))
    if which == "latest":
        d = _latest(run)
    else:
        d = run / which
        if not (d / "model.zip").is_file():
            d = run / "final" if which == "best" else d
        if not (d / "model.zip").is_file():
            raise RunError(f"{run}: no {which} model ({d / 'model.zip'} is missing)")
    try:
        model = _algo_class(cfg.algo).load(d / "model.zip", device="cpu")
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


def fit(cfg: TrainConfig, run_dir: str | Path, *, resume: bool = False,
        progress_bar: bool = True) -> dict:
    """Train ``cfg`` into ``run_dir`` (see the module docstring); returns the final metrics."""
    from stable_baselines3.common.vec_env import VecNormalize

    run = Path(run_dir)
    pkg = Path(__file__).resolve().parent.parent
    if run.resolve().is_relative_to(pkg / "train") and "pretrained" not in run.parts:
        raise RunError(f"run_dir {run} is inside the package; write runs elsewhere (e.g. runs/)")
    try:  # before any environment is made or folder created
        check_output_dir(run, option="run_dir")
    except ValueError as exc:
        raise RunError(str(exc)) from None
    check_kwargs(cfg)
    history: list = []
    wall_offset = 0.0
    venv = _make_venv(cfg)
    algo = _algo_class(cfg.algo)
    if resume:
        d = _latest(run)
        stored = read_json(run / "config.json")
        if stored.get("env") != cfg.env or stored.get("algo") != cfg.algo:
            raise RunError(f"{run}: was trained with env={stored.get('env')!r}, "
                           f"algo={stored.get('algo')!r}; resume with the same config")
        try:
            model = algo.load(d / "model.zip", env=venv, device="cpu")
        except Exception as exc:  # noqa: BLE001
            raise RunError(f"{d / 'model.zip'} cannot be loaded ({type(exc).__name__}); the run "
                           "folder was left as it is") from None
        if (d / "vecnormalize.pkl").is_file():
            inner = venv.venv if isinstance(venv, VecNormalize) else venv
            venv = VecNormalize.load(str(d / "vecnormalize.pkl"), inner)
            model.set_env(venv)
        if (run / "metrics.json").is_file():
            history = read_json(run / "metrics.json").get("learning_curve", [])
        wall_offset = float(read_json(d / "state.json").get("wall_s", 0.0))
    else:
        if (run / "checkpoints").exists():
            raise RunError(f"{run} already holds a run; pass --resume to continue it or choose "
                           "another --run-dir")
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
        run.mkdir(parents=True, exist_ok=True)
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
            atomic_write_json(run / "distill.json", record)
            print(json.dumps(record))
    from quadrace_env import __version__

    atomic_write_json(run / "config.json", cfg.to_dict())
    atomic_write_json(run / "meta.json", {"version": __version__, "git_commit": git_commit(),
                                          "command": sys.argv, "started": time.ctime(),
                                          "resumed": resume})
    t_start = time.perf_counter()
    cb = _callbacks(cfg, run, venv, history, t_start, wall_offset, int(model.num_timesteps))
    if cfg.teacher and not resume:
        cb.init_callback(model)
        cb.evaluate()  # the distilled policy, before any RL step
    remaining = cfg.timesteps - int(model.num_timesteps)
    if remaining > 0:
        model.learn(total_timesteps=remaining, callback=cb, reset_num_timesteps=False,
                    progress_bar=progress_bar, tb_log_name="run")
    else:
        cb.init_callback(model)
    _checkpoint(run, model, venv, t_start - wall_offset)
    cb.evaluate()
    _save_model_dir(run / "final", model, venv, {"num_timesteps": int(model.num_timesteps)})
    result = {"learning_curve": history, "num_timesteps": int(model.num_timesteps),
              "train_wall_s": round(time.perf_counter() - t_start + wall_offset, 2),
              "final": history[-1] if history else None}
    atomic_write_json(run / "metrics.json", result)
    print(json.dumps({"run_dir": str(run), "num_timesteps": result["num_timesteps"],
                      "train_wall_s": result["train_wall_s"], "final": result["final"]}))
    venv.close()
    return result
