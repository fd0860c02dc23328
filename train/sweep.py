"""Hyperparameter and seed sweeps of ``train fit`` on Ray Tune: ``python -m train sweep``.

A sweep is TOML data (``sweeps/NAME.toml``)::

    config = "smoke"          # the base experiment: train/configs/NAME.toml or a TOML file
    search = "grid"           # grid: every combination | random: `samples` draws
    samples = 4               # random only: how many points to draw
    search_seed = 0           # random only: the draws' seed (the same points on every run)
    seeds = [0, 1]            # every point is trained once on each of these seeds
    metric = "episode_reward" # the held-out metric that ranks the trials (and that ASHA uses)
    mode = "max"              # max | min
    workers = 2               # trials at once (--workers overrides it)

    [fit]                     # overrides of the config's fields (timesteps, num_envs, ...)
    timesteps = 2048

    [algo_kwargs]             # merged over the config's [algo_kwargs]; a plain value is fixed
    learning_rate = { grid = [1e-4, 3e-4] }       # grid search: the values to try
    # gamma = { uniform = [0.95, 0.999] }         # random search: choice = [...],
    #                                             # uniform / loguniform = [lo, hi],
    #                                             # randint = [lo, hi] (both included)
    [env_kwargs]              # merged over the config's [env_kwargs], the same forms
    wind_speed = { grid = [3.0, 5.0] }

    [asha]                    # optional: ASHA early stopping on `metric` at each held-out
    grace_period = 1024       # evaluation; env steps a trial runs before it can be stopped
    reduction_factor = 2      # keep the best 1/reduction_factor at each rung

Each trial (a point and a seed) is an ordinary ``train fit`` run folder,
``OUT/trials/pNN-sSEED`` (``meta.json``, ``config.json``, checkpoints, ``metrics.json``; see
:mod:`train.fit`), so it can be evaluated, resumed or continued like any other run. Ray Tune
runs the trials (at most ``workers`` at once, one CPU each) and keeps its own state in
``OUT/tune``; every held-out evaluation of a trial is reported to it (``tune.report``), which
is what ASHA stops on. At the end ``OUT/summary.json``, ``summary.md`` (a table of the trials
and of the points over their seeds, ranked by ``metric``) and ``summary.png`` (the learning
curves) are written atomically, from the run folders.

A trial whose worker dies (or that raises) is started again, up to twice, and continues from
its newest complete checkpoint (Tune's ``FailureConfig(max_failures=2)``).

``--resume`` continues a killed sweep: Tune's restore (``Tuner.restore``) runs only the trials
that had not finished, and each of those continues from its run folder's newest complete
checkpoint (``fit --resume``); a trial whose run folder is complete is not trained again.

Every trial's numbers are those of ``train fit`` with the trial's config (the points are drawn
here, with ``search_seed``, not by Tune), whatever the number of workers.
"""

from __future__ import annotations

import io
import itertools
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from quadrace_env.io import atomic_write_bytes, atomic_write_json, check_output_dir, read_json
from train.config import ConfigError, TrainConfig, check_kwargs, is_int, is_number, load_config, read_toml
from train.curve import read_learning_curve

__all__ = ["SweepSpec", "Trial", "SweepError", "load_spec", "run_sweep", "SWEEP_DIR",
           "SWEEP_OUTPUTS", "SAMPLERS", "init_ray"]

SWEEP_DIR = Path(__file__).resolve().parent.parent / "sweeps"
#: what a sweep writes in its output folder (``sweep.json`` is its marker, written first)
SWEEP_OUTPUTS = ("sweep.json", "trials", "tune", "summary.json", "summary.md", "summary.png")
#: the forms of a searched value: ``{grid = [...]}`` for grid search, the others for random
SAMPLERS = ("grid", "choice", "uniform", "loguniform", "randint")
_TOP = ("config", "search", "samples", "search_seed", "seeds", "metric", "mode", "workers",
        "fit", "algo_kwargs", "env_kwargs", "asha")
#: held-out metrics of a learning-curve row (train.fit) that a sweep can rank by
METRICS = ("episode_reward", "rms_pos_error", "max_pos_error", "crash_rate", "completion_rate",
           "gates_passed_mean", "lap_time")
#: TrainConfig fields that [fit] may not set (the sweep's own tables and keys set them)
_NOT_FIT = ("seed", "name", "env_kwargs", "algo_kwargs")


class SweepError(ConfigError):
    """A malformed sweep spec or output folder (the message names the field and the fix)."""


@dataclass(frozen=True)
class Trial:
    """One trial: a point of the search space trained on one seed.

    Attributes:
        name: ``pNN-sSEED``, its run folder's name under ``OUT/trials``.
        point: the point's index (points are numbered in the order they are generated).
        seed: the training seed.
        params: the searched values, ``{"algo_kwargs.learning_rate": 3e-4, ...}``.
        config: the resolved :class:`~train.config.TrainConfig`.
    """

    name: str
    point: int
    seed: int
    params: dict
    config: TrainConfig


@dataclass(frozen=True)
class SweepSpec:
    """A parsed sweep (fields as in the module docstring); ``trials`` in run order."""

    name: str
    source: str
    search: str
    metric: str
    mode: str
    workers: int
    trials: tuple[Trial, ...]
    asha: dict | None

    @property
    def timesteps(self) -> int:
        """The trials' training length (the same for all: ``[fit]`` sets it)."""
        return self.trials[0].config.timesteps

    def identity(self) -> list[dict]:
        """The trials as data (``sweep.json``): a resume must find the same ones."""
        return [{"name": t.name, "point": t.point, "seed": t.seed, "params": t.params,
                 "config": t.config.to_dict()} for t in self.trials]


def _fail(source: str, field: str, problem: str, fix: str) -> SweepError:
    return SweepError(f"{source}: {field}: {problem}; {fix}")


def _dimension(source: str, field: str, value, search: str):
    """``(sampler, args)`` of a searched value, or None for a fixed one."""
    if not (isinstance(value, dict) and len(value) == 1 and next(iter(value)) in SAMPLERS):
        if isinstance(value, dict) and set(value) & set(SAMPLERS):
            raise _fail(source, field, f"{value!r} mixes a search form with other keys",
                        f"give exactly one of {', '.join(SAMPLERS)}, e.g. {{ grid = [1, 2] }}")
        return None
    kind, args = next(iter(value.items()))
    if search == "grid" and kind != "grid":
        raise _fail(source, field, f"{kind!r} is a random-search form and search = 'grid'",
                    "give { grid = [values] }, or set search = 'random' with samples = N")
    if search == "random" and kind == "grid":
        raise _fail(source, field, "'grid' is a grid-search form and search = 'random'",
                    "give { choice = [values] } (or uniform / loguniform / randint), or set "
                    "search = 'grid'")
    if kind in ("grid", "choice"):
        if not (isinstance(args, list) and args):
            raise _fail(source, field, f"{kind} = {args!r} is not a non-empty list",
                        f"give the values to try, e.g. {{ {kind} = [1e-4, 3e-4] }}")
        return kind, list(args)
    if not (isinstance(args, list) and len(args) == 2 and all(map(is_number, args))
            and args[0] <= args[1]):
        raise _fail(source, field, f"{kind} = {args!r} is not [lo, hi] with lo <= hi",
                    f"give two finite numbers, e.g. {{ {kind} = [0.9, 0.99] }}")
    if kind == "loguniform" and args[0] <= 0:
        raise _fail(source, field, f"loguniform = {args!r} needs lo > 0",
                    "give a positive range, e.g. { loguniform = [1e-5, 1e-3] }")
    if kind == "randint" and not all(map(is_int, args)):
        raise _fail(source, field, f"randint = {args!r} needs integers",
                    "give whole numbers, e.g. { randint = [64, 256] }")
    return kind, [float(a) if kind != "randint" else a for a in args]


def _draw(kind: str, args: list, rng: np.random.Generator):
    """One random value (plain Python, for JSON and SB3)."""
    if kind == "choice":
        return args[int(rng.integers(len(args)))]
    if kind == "uniform":
        return float(rng.uniform(*args))
    if kind == "loguniform":
        return float(np.exp(rng.uniform(np.log(args[0]), np.log(args[1]))))
    return int(rng.integers(args[0], args[1] + 1))


def _table(data: dict, key: str, source: str) -> dict:
    value = data.get(key, {})
    if not isinstance(value, dict):
        raise _fail(source, key, f"{value!r} is not a table", f"write it as [{key}] with keys "
                    "under it")
    return value


def load_spec(path: str | Path) -> SweepSpec:
    """Parse and check a sweep spec (``sweeps/NAME.toml``, by path or name).

    Every trial's config is resolved and checked (:func:`train.config.check_kwargs`: the env
    and algorithm take its kwargs) here, before any folder is made or Ray is started.

    Raises:
        SweepError: the spec is missing, not TOML, or a field is wrong: the message names the
            file, the field and what to give instead.
    """
    p = Path(path)
    if not p.is_file() and (SWEEP_DIR / f"{path}.toml").is_file():
        p = SWEEP_DIR / f"{path}.toml"
    source = str(p)
    if not p.is_file():
        shipped = sorted(q.stem for q in SWEEP_DIR.glob("*.toml"))
        raise SweepError(f"--spec {str(path)!r}: not a file and not a shipped sweep; give a "
                         f"TOML file (shipped: {', '.join(shipped)})")
    data = read_toml(p, source, SweepError)
    unknown = sorted(set(data) - set(_TOP))
    if unknown:
        raise SweepError(f"{source}: unknown field(s) {unknown}; allowed: {', '.join(_TOP)}")
    if "config" not in data:
        raise _fail(source, "config", "missing", "name the base experiment, e.g. config = "
                    "\"smoke\" (train/configs/NAME.toml) or a TOML path")
    try:
        base = load_config(str(data["config"]))
    except ConfigError as exc:
        raise SweepError(f"{source}: config: {exc}") from None
    search = data.get("search", "grid")
    if search not in ("grid", "random"):
        raise _fail(source, "search", f"{search!r} is not a search", "give 'grid' or 'random'")
    if search == "grid" and ("samples" in data or "search_seed" in data):
        raise _fail(source, "samples / search_seed", "they are for search = 'random'",
                    "remove them (a grid runs every combination), or set search = 'random'")
    samples = data.get("samples")
    if search == "random" and not (is_int(samples) and samples >= 1):
        raise _fail(source, "samples", f"{samples!r} is not an integer >= 1",
                    "random search needs the number of points to draw, e.g. samples = 8")
    search_seed = data.get("search_seed", 0)
    if not (is_int(search_seed) and search_seed >= 0):
        raise _fail(source, "search_seed", f"{search_seed!r} is not an integer >= 0",
                    "give e.g. search_seed = 0")
    seeds = data.get("seeds", [base.seed])
    if not (isinstance(seeds, list) and seeds and all(is_int(s) and s >= 0 for s in seeds)
            and len(set(seeds)) == len(seeds)):
        raise _fail(source, "seeds", f"{seeds!r} is not a list of distinct integers >= 0",
                    "give the training seeds, e.g. seeds = [0, 1]")
    metric = data.get("metric", "episode_reward")
    if metric not in METRICS:
        raise _fail(source, "metric", f"{metric!r} is not a held-out metric",
                    f"give one of {', '.join(METRICS)}")
    mode = data.get("mode", "min" if metric in ("rms_pos_error", "max_pos_error", "crash_rate",
                                                "lap_time") else "max")
    if mode not in ("max", "min"):
        raise _fail(source, "mode", f"{mode!r} is not a mode", "give 'max' or 'min'")
    workers = data.get("workers", 1)
    if not (is_int(workers) and workers >= 1):
        raise _fail(source, "workers", f"{workers!r} is not an integer >= 1",
                    "give how many trials run at once, e.g. workers = 2")
    fixed = _table(data, "fit", source)
    bad = sorted(k for k in fixed if k in _NOT_FIT or k not in TrainConfig.__dataclass_fields__)
    if bad:
        allowed = sorted(set(TrainConfig.__dataclass_fields__) - set(_NOT_FIT))
        raise _fail(source, "[fit]", f"{bad} cannot be set there",
                    f"give only {', '.join(allowed)} (seeds: the top-level seeds = [...]; "
                    "kwargs: the [algo_kwargs] and [env_kwargs] tables)")
    dims, fixed_kw = [], {"algo_kwargs": {}, "env_kwargs": {}}
    for table in ("algo_kwargs", "env_kwargs"):
        for key, value in _table(data, table, source).items():
            dim = _dimension(source, f"[{table}] {key}", value, search)
            if dim is None:
                fixed_kw[table][key] = value
            else:
                dims.append((f"{table}.{key}", *dim))
    rng = np.random.default_rng(search_seed)
    if search == "grid":
        points = [dict(zip([d[0] for d in dims], combo, strict=True))
                  for combo in itertools.product(*(d[2] for d in dims))]
    else:
        points = [{name: _draw(kind, args, rng) for name, kind, args in dims}
                  for _ in range(samples)]
    try:
        cfg = base.with_overrides(**fixed)
        if "eval_seeds" in fixed:
            cfg = TrainConfig.from_dict(cfg.to_dict(), source="[fit]")
    except (ConfigError, TypeError) as exc:
        raise SweepError(f"{source}: [fit]: {exc}") from None
    trials = []
    for i, point in enumerate(points):
        kw = {t: dict(fixed_kw[t]) for t in fixed_kw}
        for name, value in point.items():
            table, key = name.split(".", 1)
            kw[table][key] = value
        for seed in seeds:
            tcfg = cfg.with_overrides(seed=seed, name=f"{p.stem}-p{i:02d}-s{seed}",
                                      algo_kwargs=kw["algo_kwargs"], env_kwargs=kw["env_kwargs"])
            try:
                check_kwargs(tcfg, source=source)
            except ConfigError as exc:
                raise SweepError(str(exc)) from None
            trials.append(Trial(f"p{i:02d}-s{seed}", i, seed, point, tcfg))
    asha = None
    if "asha" in data:
        asha = dict(_table(data, "asha", source))
        unknown = sorted(set(asha) - {"grace_period", "reduction_factor"})
        if unknown:
            raise _fail(source, "[asha]", f"unknown key(s) {unknown}",
                        "give grace_period (env steps) and reduction_factor")
        asha.setdefault("grace_period", cfg.eval_every)
        asha.setdefault("reduction_factor", 2)
        g = asha["grace_period"]
        if not (is_int(g) and 1 <= g <= cfg.timesteps):
            raise _fail(source, "[asha] grace_period", f"{g!r} is not an integer in "
                        f"[1, timesteps = {cfg.timesteps}]", "give the env steps a trial runs "
                        f"before it can be stopped, e.g. grace_period = {cfg.eval_every}")
        r = asha["reduction_factor"]
        if not (is_number(r) and r > 1):
            raise _fail(source, "[asha] reduction_factor", f"{r!r} is not a number > 1",
                        "give e.g. reduction_factor = 2 (keep the best half at each rung)")
    return SweepSpec(p.stem, source, search, metric, mode, workers, tuple(trials), asha)


# --- running on Tune ---------------------------------------------------------------------------

def _complete(run: Path, timesteps: int) -> bool:
    """Whether ``run`` holds a finished ``train fit`` run of ``timesteps`` steps."""
    metrics = run / "metrics.json"
    if not ((run / "final" / "model.zip").is_file() and metrics.is_file()):
        return False
    try:
        data = read_json(metrics)
    except ValueError:
        return False
    return isinstance(data, dict) and isinstance(data.get("num_timesteps"), int) \
        and data["num_timesteps"] >= timesteps


def _tune_row(row: dict) -> dict:
    """A learning-curve row as Tune metrics (None, a non-finite value, as NaN)."""
    return {k: (float("nan") if v is None else v) for k, v in row.items()}


def train_trial(config: dict) -> None:
    """Tune's trainable: fit one trial into its run folder, reporting each evaluation.

    A complete run folder is not trained again (its learning curve is reported); one with a
    complete checkpoint is resumed from it; anything else (a trial killed before its first
    checkpoint) starts afresh there.
    """
    from ray import tune

    from train.fit import RunError, find_checkpoint, fit, read_run_meta

    trial = config["trial"]
    cfg = TrainConfig.from_dict(trial["config"], source=trial["name"])
    run = Path(trial["run_dir"])
    sys.argv = [*trial["command"], f"(trial {trial['name']})"]  # meta.json's command

    def report(row: dict) -> None:
        # the rows of the end of training wait until fit has written final/: a scheduler stops
        # a trial at a report (ASHA at max_t), which must not cut the run folder short
        if row["timesteps"] < cfg.timesteps:
            tune.report(_tune_row(row))

    if not _complete(run, cfg.timesteps):
        resume = False
        try:
            resume = read_run_meta(run) is not None and find_checkpoint(run) is not None
        except RunError:  # no complete checkpoint (killed before the first): afresh
            pass
        fit(cfg, run, resume=resume, overwrite=not resume, progress_bar=False,
            on_evaluation=report)
    # (a trial finished before a kill that came before Tune recorded it: its last row only,
    # since an earlier one could have a scheduler stop it again, and it is not trained again)
    tune.report(_tune_row(_curve(run)[-1]))


def _trial_dirname(trial) -> str:
    return trial.config["trial"]["name"]


def _progress(metric: str, runs: list[str], timesteps: int):
    """A Tune callback: a tqdm bar over the trials, and a line per trial as it ends.

    It is pickled with the experiment (a restored sweep brings it back), so it holds plain
    data; the bar is made in ``setup``, counting the trials whose run folder is complete.
    """
    from ray.tune import Callback

    class TrialBar(Callback):
        def __init__(self):
            self.bar = None

        def __getstate__(self):
            return {**self.__dict__, "bar": None}

        def setup(self, **info):
            from tqdm import tqdm

            done = sum(_complete(Path(run), timesteps) for run in runs)
            self.bar = tqdm(total=len(runs), initial=done, desc="sweep trials", file=sys.stderr)

        def ended(self, trial, status: str | None) -> None:
            last = trial.last_result or {}
            steps = last.get("timesteps", 0)
            status = status or ("finished" if steps >= timesteps else "stopped early")
            self.bar.write(f"{trial.config['trial']['name']}: {status} at step {steps}, "
                           f"{metric} {last.get(metric)}")
            self.bar.update(1)

        def on_trial_complete(self, iteration, trials, trial, **info):
            self.ended(trial, None)

        def on_trial_error(self, iteration, trials, trial, **info):
            self.ended(trial, "error")

        def on_experiment_end(self, trials, **info):
            self.bar.close()

    return TrialBar()


def init_ray(ray, workers: int, address: str | None) -> bool:
    """Start Ray (embedded with ``workers`` CPUs, or joined to ``address``); True if started.

    Does nothing (False) when Ray is already running. Public so that callers sharing one Ray
    (the tests, a notebook) start it the way sweeps do and shut it down only if they started it.
    """
    from quadrace_env.distributed import ray_runtime_env

    if ray.is_initialized():
        return False
    # the trials' own output stays in Tune's trial folders (a trial that ASHA stops is ended
    # by a signal, which Ray logs as a traceback); what counts is in the progress lines
    quiet = {"logging_level": "WARNING", "log_to_driver": False}
    if address is None:
        ray.init(address="local", num_cpus=workers, include_dashboard=False,
                 runtime_env=ray_runtime_env(train_trial, None), **quiet)
    else:
        ray.init(address=address, runtime_env=ray_runtime_env(train_trial, address), **quiet)
    return True


def _check_out(out: Path, spec: SweepSpec, resume: bool) -> None:
    """Refuse a fresh sweep in a used folder, or a resume of another (or no) sweep."""
    try:
        check_output_dir(out, option="--out")
    except ValueError as exc:
        raise SweepError(str(exc)) from None
    marker = out / "sweep.json"
    if resume:
        if not marker.is_file():
            raise SweepError(f"--out {out}: no sweep.json, so there is no sweep to resume; start "
                             "it without --resume")
        try:
            stored = read_json(marker)
        except ValueError as exc:
            raise SweepError(f"--out {out}: {exc}") from None
        if not isinstance(stored, dict) or stored.get("trials") != spec.identity():
            raise SweepError(f"--out {out}: its sweep.json holds other trials than {spec.source} "
                             "makes (the spec changed since the sweep started); resume with the "
                             "same spec, or start the new one in another --out")
    elif out.is_dir() and any(out.iterdir()):
        what = "holds a sweep (sweep.json)" if marker.is_file() else "is not empty"
        raise SweepError(f"--out {out} {what}; pass --resume to continue it, or choose a new "
                         "or empty --out")


def run_sweep(spec: SweepSpec, out: str | Path, *, workers: int | None = None,
              address: str | None = None, resume: bool = False) -> dict:
    """Run (or with ``resume`` continue) the sweep into ``out``; returns the summary.

    Raises:
        SweepError: ``out`` cannot take it (see :func:`_check_out`).
        ImportError: Ray Tune is not installed (the message names the ``cluster`` extra).
    """
    from quadrace_env.distributed import check_workers, require_ray

    workers = spec.workers if workers is None else workers
    check_workers(workers, address)
    out = Path(out).resolve()
    _check_out(out, spec, resume)
    ray = require_ray()
    try:
        from ray import tune
        from ray.tune.schedulers import ASHAScheduler
    except ImportError as exc:
        from quadrace_env.distributed import CLUSTER_EXTRA

        raise ImportError(f"a sweep needs Ray Tune, in the optional 'cluster' extra: "
                          f"{CLUSTER_EXTRA}") from exc
    if not resume:
        atomic_write_json(out / "sweep.json", {"spec": spec.source, "trials": spec.identity()})
    trials = [{"name": t.name, "run_dir": str(out / "trials" / t.name),
               "config": t.config.to_dict(), "command": list(sys.argv)} for t in spec.trials]
    param_space = {"trial": tune.grid_search(trials)}
    progress = _progress(spec.metric, [t["run_dir"] for t in trials], spec.timesteps)
    scheduler = None
    if spec.asha is not None:
        scheduler = ASHAScheduler(time_attr="timesteps", metric=spec.metric, mode=spec.mode,
                                  max_t=spec.timesteps, **spec.asha)
    trainable = tune.with_resources(train_trial, {"cpu": 1})
    started = init_ray(ray, workers, address)
    try:
        storage = out / "tune"
        if resume and tune.Tuner.can_restore(str(storage / spec.name)):
            tuner = tune.Tuner.restore(str(storage / spec.name), trainable, resume_unfinished=True,
                                       resume_errored=True, param_space=param_space)
        else:
            tuner = tune.Tuner(
                trainable, param_space=param_space,
                tune_config=tune.TuneConfig(max_concurrent_trials=workers, scheduler=scheduler,
                                            trial_dirname_creator=_trial_dirname),
                run_config=tune.RunConfig(name=spec.name, storage_path=str(storage), verbose=0,
                                          log_to_file=True, callbacks=[progress],
                                          failure_config=tune.FailureConfig(max_failures=2)))
        grid = tuner.fit()
        errors = {r.config["trial"]["name"]: f"{type(r.error).__name__}: {r.error}"
                  for r in grid if r.error is not None and r.config}
        for name, error in errors.items():
            print(f"trial {name} failed: {error}", file=sys.stderr)
    finally:
        if started:
            ray.shutdown()
    summary = summarise_sweep(spec, out, errors)
    write_summary(summary, out)
    return summary


# --- the summary ---------------------------------------------------------------------------------

def _curve(run: Path) -> list[dict]:
    """A trial's learning curve (:func:`train.curve.read_learning_curve`; none: empty)."""
    try:
        return read_learning_curve(run)
    except ValueError:  # not trained (yet)
        return []


def summarise_sweep(spec: SweepSpec, out: Path, errors: dict | None = None) -> dict:
    """The sweep's table, from the trials' run folders: per trial, then per point over seeds.

    A trial's ``final`` is ``metric`` at its last held-out evaluation (the end of training, or
    where ASHA stopped it); ``status`` is ``finished``, ``stopped`` (early, by ASHA), ``error``
    (Tune's error text in ``error``) or ``not run``. Points are ranked by the median ``final``
    over their seeds (``mode`` decides which end is best).
    """
    errors = errors or {}
    rows = []
    for t in spec.trials:
        run = out / "trials" / t.name
        curve = _curve(run)
        values = [r.get(spec.metric) for r in curve if is_number(r.get(spec.metric))]
        status = ("finished" if _complete(run, t.config.timesteps) else
                  "error" if t.name in errors else "stopped" if curve else "not run")
        pick = max if spec.mode == "max" else min
        rows.append({"trial": t.name, "point": t.point, "seed": t.seed, "params": t.params,
                     "status": status, "timesteps": curve[-1]["timesteps"] if curve else 0,
                     "final": values[-1] if values else None,
                     "best": pick(values) if values else None,
                     "wall_s": curve[-1].get("wall_s") if curve else None,
                     "run_dir": str(run), **({"error": errors[t.name]} if t.name in errors
                                             else {})})
    points = []
    for i, group in itertools.groupby(rows, key=lambda r: r["point"]):
        group = list(group)
        finals = [r["final"] for r in group if r["final"] is not None]
        points.append({"point": i, "params": group[0]["params"],
                       "median_final": float(np.median(finals)) if finals else None,
                       "seeds": [r["seed"] for r in group],
                       "finals": [r["final"] for r in group]})
    sign = -1.0 if spec.mode == "max" else 1.0
    points.sort(key=lambda p: (p["median_final"] is None, sign * (p["median_final"] or 0.0),
                               p["point"]))
    return {"sweep": spec.name, "spec": spec.source, "metric": spec.metric, "mode": spec.mode,
            "search": spec.search, "timesteps": spec.timesteps, "trials": rows, "points": points,
            "best_point": points[0] if points and points[0]["median_final"] is not None else None}


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return "-" if v is None else str(v)


def summary_markdown(summary: dict) -> str:
    """The summary's two tables (points ranked, then trials) as Markdown."""
    m = summary["metric"]
    names = list(summary["points"][0]["params"]) if summary["points"] else []
    lines = [f"# Sweep {summary['sweep']} ({summary['search']} search, {summary['timesteps']} "
             f"steps, {m} {summary['mode']})", "",
             "| rank | point | " + " | ".join(names) + f" | median final {m} | seeds |",
             "|---" * (4 + len(names)) + "|"]
    for rank, p in enumerate(summary["points"], 1):
        lines.append(f"| {rank} | p{p['point']:02d} | " + " | ".join(_fmt(p["params"][n])
                                                                     for n in names)
                     + f" | {_fmt(p['median_final'])} | {', '.join(map(str, p['seeds']))} |")
    lines += ["", f"| trial | status | steps | final {m} | best {m} | wall s |",
              "|---|---|---|---|---|---|"]
    for r in summary["trials"]:
        lines.append(f"| {r['trial']} | {r['status']} | {r['timesteps']} | {_fmt(r['final'])} | "
                     f"{_fmt(r['best'])} | {_fmt(r['wall_s'])} |")
    return "\n".join(lines) + "\n"


def write_summary(summary: dict, out: Path) -> None:
    """``summary.json``, ``summary.md`` and ``summary.png`` (learning curves), each atomically."""
    from quadrace_env.plotting import pyplot

    atomic_write_json(out / "summary.json", summary)
    atomic_write_bytes(out / "summary.md", summary_markdown(summary).encode())
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 4))
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    styles = ("-", "--", ":", "-.")
    seeds = sorted({r["seed"] for r in summary["trials"]})
    for r in summary["trials"]:
        curve = [(row["timesteps"], row.get(summary["metric"])) for row in
                 _curve(Path(r["run_dir"])) if is_number(row.get(summary["metric"]))]
        if curve:
            x, y = zip(*curve, strict=True)
            ax.plot(x, y, styles[seeds.index(r["seed"]) % len(styles)],
                    color=colours[r["point"] % len(colours)], marker=".", label=r["trial"])
    ax.set_xlabel("env steps")
    ax.set_ylabel(f"held-out {summary['metric'].replace('_', ' ')}")
    ax.set_title(f"sweep {summary['sweep']}: colour = point, line = seed")
    ax.grid(alpha=0.3)
    if summary["trials"]:
        ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    atomic_write_bytes(out / "summary.png", buf.getvalue())
    print(f"saved {out / 'summary.json'}, {out / 'summary.md'}, {out / 'summary.png'}")


def trial_table(spec: SweepSpec) -> Iterator[str]:
    """One line per trial (for ``--dry-run``): its name and searched values."""
    for t in spec.trials:
        yield f"{t.name}  seed={t.seed}  " + "  ".join(f"{k}={v!r}" for k, v in t.params.items())
