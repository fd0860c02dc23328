"""Evaluation: ``python -m train evaluate`` (see :func:`evaluate_run`).

On the same episode seeds (hence the same wind realisations and starts) it flies, for each
disturbance condition:

* ``se3`` — Lee's SE(3) controller alone (``Track-v0``, zero residual),
* ``leso`` — the thesis's LESO-modified controller alone,
* ``policy`` — the run's policy (for a ``Track-v0`` run: the residual on top of its base;
  for a ``Race-v0`` run: the racing policy itself, next to the planner + LESO lap above),

and reports per controller the medians (and interquartile ranges) of the rms and max position
error, gates passed, crash rate and, for racing, lap time and completion rate, with the
per-episode values. With ``limits`` (a planner-suite ``limits.json``, see
``benchmarks/make_suite.py``) each lap is also divided by its course's time-optimal limit
(``lap_ratio``), and ``within_share`` is the share of episodes with a lap at most ``within``
times the limit (a crash or a missed gate counts as outside). It prints a table and writes
``evaluation.json``, ``evaluation.csv`` and a box plot per metric ``evaluation.png`` into
``--out`` (default ``RUN_DIR/evaluation``).

The episodes are independent tasks of :func:`quadrace_env.distributed.map_tasks`: one per
condition, controller and group of ``seeds_per_task`` seeds (default: all seeds in one group,
one vector env). ``workers=1`` flies them in this process; ``workers=N`` on N Ray workers on
this machine, or on a cluster given by ``address``. A task is the env id, its kwargs and its
seeds, and the policy's ``model.zip`` and ``vecnormalize.pkl`` as bytes (:class:`PolicyFiles`,
sent once per evaluation), so the nodes need no copy of the run folder. Every task flies with
one BLAS and one torch thread, so the JSON is the same for any worker count; the grouping of
seeds does change the last digits (a batch of N members is not N batches of one for the
policy's matrix products), so compare runs with the same ``seeds_per_task``.
"""

from __future__ import annotations

import csv
import io
import json
import math
import pickle
from dataclasses import dataclass, replace
from functools import partial
from pathlib import Path

import numpy as np

from quadrace_env.course import CourseError, course_to_toml, load_course
from quadrace_env.distributed import check_workers, map_tasks
from quadrace_env.envs.courses import DEFAULT_COURSE
from quadrace_env.io import atomic_write_bytes, atomic_write_json, check_output_dir
from quadrace_env.procedural import RANDOM, evaluation_courses, make_random_course
from train.config import algo_class, is_number
from train.episodes import SB3Policy, ZeroPolicy, run_episodes, summarise
from train.fit import load_run, run_model_dir

__all__ = ["evaluate_run", "parse_seeds", "read_limits", "course_limits", "PolicyFiles",
           "TABLE_METRICS", "OUTPUTS"]

#: the files :func:`evaluate_run` writes in its output folder (each replaced atomically)
OUTPUTS = ("evaluation.json", "evaluation.csv", "evaluation.png")

TABLE_METRICS = ("rms_pos_error", "max_pos_error", "gates_passed_mean", "crash_rate",
                 "completion_rate", "lap_time")


#: most episodes one evaluation flies (a million seeds would take days and their list GBs)
MAX_EPISODES = 100_000


def parse_seeds(text: str | None, episodes: int, start: int = 1000) -> list[int]:
    """``"1000-1019"`` (inclusive) or ``"1,5,9"``; default ``start .. start + episodes - 1``.

    Raises:
        ValueError: ``episodes < 1`` or above :data:`MAX_EPISODES` (without ``text``), or
            ``text`` is malformed, names no seed, a negative one or more than
            :data:`MAX_EPISODES` (the message names ``--episodes`` / ``--seeds``).
    """
    if not text:
        if not (isinstance(episodes, int) and 1 <= episodes <= MAX_EPISODES):
            raise ValueError(f"--episodes must be an integer in [1, {MAX_EPISODES}] (got "
                             f"{episodes!r})")
        return list(range(start, start + episodes))
    try:
        if "-" in text:
            a, b = (int(x) for x in text.split("-", 1))
            if b < a:
                raise ValueError
            if b - a + 1 > MAX_EPISODES:
                raise ValueError(f"--seeds {text!r} names {b - a + 1} seeds; at most "
                                 f"{MAX_EPISODES} per evaluation: split the range")
            seeds = list(range(a, b + 1))
        else:
            seeds = [int(x) for x in text.split(",") if x]
    except ValueError as exc:
        if "at most" in str(exc):
            raise
        raise ValueError(f"--seeds {text!r}: give FIRST-LAST (inclusive) or a comma list") from None
    if not seeds or min(seeds) < 0:
        raise ValueError(f"--seeds {text!r}: give at least one seed, each >= 0 (FIRST-LAST or a "
                         "comma list)")
    return seeds


def _baseline_kwargs(kw: dict, race: bool) -> dict:
    """Track-v0 kwargs of the baselines.

    The run's own (same episode length, weights, ...), or for a racing run its course and
    conditions flown as the planned reference (at Track-v0's own control and physics rates:
    the baseline is the planner + LESO lap, whatever rate the racing policy acts at).
    """
    if not race:
        return dict(kw)
    keep = ("course", "course_kwargs", "course_seeds", "layout", "disturbance", "wind_speed",
            "disturbance_kwargs")
    return {k: v for k, v in kw.items() if k in keep}


def _with_course(kw: dict, course_kw: dict) -> dict:
    """``kw`` flying the course of ``course_kw`` (``{}``: its own course, unchanged)."""
    if not course_kw:
        return kw
    drop = ("course", "course_kwargs", "course_seeds", "reference")  # a file is one course's
    out = {k: v for k, v in kw.items() if k not in drop}
    return dict(out, **course_kw)


def read_limits(path: str | Path) -> dict[str, tuple[str, dict]]:
    """Course key -> (its name in the file, its entry) of a planner suite's ``limits.json``.

    Suite names ``random-07`` and a procedural course's ``random-7`` are the same key. An
    entry's ``limit_s`` is a float, or None where its solve failed (``status`` says why).

    Raises:
        ValueError: the file cannot be read, is not the suite's form, names one course twice or
            holds a limit that is not a finite number > 0.
    """
    where = f"--limits {str(path)!r}"
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise ValueError(f"{where} cannot be read as JSON ({exc}); give a planner suite's "
                         "limits.json (benchmarks/make_suite.py)") from None
    if not isinstance(data, dict):
        raise ValueError(f"{where} is not a JSON object of course entries")
    out: dict[str, tuple[str, dict]] = {}
    for name, entry in data.items():
        lap = entry.get("limit_s") if isinstance(entry, dict) else None
        if lap is not None:
            try:
                ok = not isinstance(lap, bool) and math.isfinite(float(lap)) and float(lap) > 0
            except (TypeError, ValueError, OverflowError):
                ok = False
            if not ok:
                raise ValueError(f"{where}: {name}'s limit_s must be a finite number > 0 "
                                 f"(got {str(lap)[:40]!r}); solve it again with "
                                 f"benchmarks/make_suite.py --refresh --only {name}")
        key = _course_key(name)
        if key in out:
            raise ValueError(f"{where} names one course twice ({out[key][0]} and {name}); keep "
                             "one")
        out[key] = (name, entry if isinstance(entry, dict) else {})
    return out


def _course_key(name: str) -> str:
    head, sep, tail = name.rpartition("-")
    return f"{head}-{int(tail)}" if sep and head == "random" and tail.isdigit() else name


def _geometry(course) -> str:
    """A course's TOML without its name and description: what its limit depends on."""
    return course_to_toml(replace(course, name="", description=""))


def course_limits(limits: str | Path, courses: list[dict], run_kwargs: dict) -> list[dict]:
    """Each evaluation course's limit entry (``evaluation_courses``' entries, in order).

    The course flown must be the one the limit was solved for: a shipped course by its name,
    a suite course by its file ``courses/NAME.toml`` beside ``limits``, compared gate by gate
    (so other ``course_kwargs``, or a file that reuses a name, are refused).

    Raises:
        ValueError: a course without a limit (or whose solve failed) in the file, or not the
            course its limit was solved for.
    """
    where = f"--limits {str(limits)!r}"
    table = read_limits(limits)
    out = []
    for course_kw in courses:
        kw = course_kw or run_kwargs
        course = kw.get("course", DEFAULT_COURSE)
        if course == RANDOM:
            seeds = kw.get("course_seeds")
            if seeds is None or seeds[0] != seeds[1]:
                raise ValueError("--limits needs one course per group: give --course NAME|FILE, "
                                 "or --course random with --course-seeds FIRST-LAST")
            flown = make_random_course(int(seeds[0]), kw.get("course_kwargs"))
        else:
            flown = load_course(course)  # evaluation_courses has checked it loads
        name, entry = table.get(_course_key(flown.name), (None, None))
        if entry is None:
            raise ValueError(f"{where} has no limit for {flown.name}; solve it first "
                             "(benchmarks/make_suite.py) or fly other courses")
        if entry.get("limit_s") is None:
            raise ValueError(f"{where}: {name}'s solve failed ({entry.get('status')}); solve "
                             f"it again with benchmarks/make_suite.py --refresh --only {name}")
        solved = Path(limits).parent / "courses" / f"{name}.toml"
        try:
            ref = load_course(str(solved)) if solved.is_file() else load_course(name)
        except (CourseError, FileNotFoundError):
            raise ValueError(f"{where}: no course to check {name}'s limit against ({solved} is "
                             "missing and it is no shipped course)") from None
        if _geometry(ref) != _geometry(flown):
            raise ValueError(f"{where}: the {flown.name} flown is not the course its limit was "
                             f"solved for ({solved if solved.is_file() else name}); give the "
                             "--course-kwargs the limits were solved with, or another course")
        out.append({"course": flown.name, "limit_s": float(entry["limit_s"]),
                    "status": entry.get("status")})
    return out


@dataclass(frozen=True)
class PolicyFiles:
    """A run's model as bytes: what an evaluation sends to its workers (see the module docstring).

    Attributes:
        algo: ``ppo`` or ``sac``.
        model_zip: the SB3 ``model.zip``.
        vecnormalize_pkl: the ``VecNormalize`` statistics (``vecnormalize.pkl``), or None.
    """

    algo: str
    model_zip: bytes
    vecnormalize_pkl: bytes | None = None

    @classmethod
    def read(cls, algo: str, folder: Path) -> PolicyFiles:
        """The model of ``folder`` (``model.zip`` and, when there, ``vecnormalize.pkl``)."""
        vn = folder / "vecnormalize.pkl"
        return cls(algo, (folder / "model.zip").read_bytes(),
                   vn.read_bytes() if vn.is_file() else None)

    def policy(self) -> SB3Policy:
        """The deterministic policy, observations normalised as in training (as :func:`load_run`)."""
        model = algo_class(self.algo).load(io.BytesIO(self.model_zip), device="cpu")
        vn = None
        if self.vecnormalize_pkl is not None:
            vn = pickle.loads(self.vecnormalize_pkl)  # noqa: S301 - the run's own normaliser
            vn.training = False
            vn.norm_reward = False
        return SB3Policy(model, vn)


def fly(files: PolicyFiles, use_policy: bool, env_id: str, env_kwargs: dict,
        seeds: list[int]) -> dict[str, np.ndarray]:
    """One evaluation task: :func:`run_episodes` on ``seeds`` of a policy or a zero action.

    ``use_policy``: the policy in ``files``; else a zero action (the base controller alone).
    With one torch thread (as on a one-CPU Ray worker), so the numbers do not depend on where
    the task runs; :func:`quadrace_env.distributed.map_tasks` limits BLAS to one thread.
    """
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return run_episodes(files.policy() if use_policy else ZeroPolicy(), env_id, env_kwargs,
                            seeds)
    finally:
        torch.set_num_threads(threads)


def evaluate_run(run_dir: str | Path, *, seeds: list[int], disturbance: str | None = None,
                 wind_speeds: list[float] | None = None, out: str | Path | None = None,
                 which: str = "best", plot: bool = True, workers: int = 1,
                 address: str | None = None, seeds_per_task: int | None = None,
                 progress: bool = True, course: str | None = None,
                 course_seeds: str | None = None, course_kwargs: dict | None = None,
                 limits: str | Path | None = None, within: float | None = None) -> dict:
    """Evaluate a run against the SE(3) and LESO baselines (see the module docstring).

    Args:
        run_dir: the run folder (``config.json`` and the model).
        seeds: the episode seeds (the same for every controller and condition).
        disturbance: the disturbance flown (default: the run's).
        wind_speeds: one condition per mean wind speed, m/s (default: the run's).
        out: the output folder (default ``RUN_DIR/evaluation``).
        which: the model, ``best``, ``final`` or ``latest`` (checkpoint).
        plot: write the box plot too.
        workers: tasks at once; 1 flies them in this process without Ray.
        address: a running Ray cluster (``"auto"`` or ``"HOST:PORT"``); None starts Ray on
            this machine when ``workers > 1``.
        seeds_per_task: seeds flown together in one task (one vector env); None: all of them.
        progress: show a progress bar over the tasks.
        course: the course flown (default: the run's): a shipped name, a TOML file or
            ``"random"``. See :func:`quadrace_env.procedural.evaluation_courses`.
        course_seeds: with ``course="random"``, ``"A-B"``: every episode seed is flown on each
            of those procedural courses, pooled per condition.
        course_kwargs: with ``course="random"``, the ``random_course`` kwargs (default the
            run's ``course_kwargs``).
        limits: a planner-suite ``limits.json``: adds ``lap_ratio`` (lap / the course's limit)
            and ``within_share`` (laps at most ``within`` times their limit, of all episodes).
        within: the factor of ``within_share`` (default 1.3; only with ``limits``).

    Raises:
        ValueError: no seeds, a course without a limit in ``limits`` (or whose gates and
            spheres differ from the limit's course), a bad ``workers``, ``address`` or
            ``seeds_per_task``, or ``out`` (default ``RUN_DIR/evaluation``) cannot take the
            outputs (a file, unwritable, one of :data:`OUTPUTS` a folder): checked before any
            episode is flown.
        ImportError: Ray is needed but not installed (the message names the ``cluster`` extra).
    """
    if not seeds:
        raise ValueError("seeds: give at least one episode seed")
    if seeds_per_task is not None and (not isinstance(seeds_per_task, int) or seeds_per_task < 1):
        raise ValueError(f"--seeds-per-task must be an integer >= 1 (got {seeds_per_task!r})")
    check_workers(workers, address)
    out = Path(out) if out is not None else Path(run_dir) / "evaluation"
    check_output_dir(out, option="--out", files=OUTPUTS if plot else OUTPUTS[:2])
    cfg, _, _ = load_run(run_dir, which=which)  # checks that the model loads, here
    if course_kwargs is None:
        course_kwargs = cfg.env_kwargs.get("course_kwargs")
    courses = evaluation_courses(course, course_seeds, course_kwargs)
    race = cfg.env.startswith("quadrace/Race")
    limit_entries = None
    if within is not None and limits is None:
        raise ValueError("--within needs --limits (the limits it compares each lap with)")
    if limits is not None:
        within = 1.3 if within is None else within
        if not (is_number(within) and within >= 1):
            raise ValueError(f"--within must be a number >= 1 (got {within!r})")
        limit_entries = course_limits(limits, courses, cfg.evaluation_kwargs)
    conditions = wind_speeds or [cfg.env_kwargs.get("wind_speed")]
    size = seeds_per_task or len(seeds)
    # each course (its env kwargs) times each group of seeds, pooled per condition
    groups = [(k, c, list(seeds[i:i + size])) for k, c in enumerate(courses)
              for i in range(0, len(seeds), size)]
    tasks: dict = {}
    for speed in conditions:
        kw = dict(cfg.evaluation_kwargs)
        if disturbance is not None:
            kw["disturbance"] = disturbance
        if speed is not None:
            kw["wind_speed"] = float(speed)
        kw.pop("domain_randomization", None)  # evaluate at the stated condition
        key = "default" if speed is None else f"wind_{float(speed):g}"
        for g, (_, course_kw, group) in enumerate(groups):
            ckw = _with_course(kw, course_kw)
            base_kw = _baseline_kwargs(ckw, race)
            for name in ("se3", "leso"):  # a zero action: the base alone in either residual mode
                tasks[key, name, g] = (False, "quadrace/Track-v0",
                                       dict(base_kw, base_controller=name), group)
            tasks[key, "policy", g] = (True, cfg.env, ckw, group)
    files = PolicyFiles.read(cfg.algo, run_model_dir(run_dir, which=which)[1])
    # (the model goes with the function: Ray stores it once, not once per task)
    done = dict(map_tasks(partial(fly, files), tasks, workers=workers, address=address,
                          desc="evaluate", progress=progress))
    results: dict = {}
    for key, name, _ in tasks:  # in order: condition, controller, then the seed groups
        rows = results.setdefault(key, {})
        if name not in rows:
            parts = [done[key, name, g] for g in range(len(groups))]
            per_episode = {m: np.concatenate([p[m] for p in parts]) for m in parts[0]}
            if limit_entries is not None:
                per_episode["lap_ratio"] = np.concatenate([
                    np.asarray(p["lap_time"], dtype=float) / limit_entries[k]["limit_s"]
                    for p, (k, _, _) in zip(parts, groups, strict=True)])
            rows[name] = summarise(per_episode)
            if limit_entries is not None:
                ratio = np.asarray(per_episode["lap_ratio"], dtype=float)
                ok = np.isfinite(ratio) & (ratio <= within)
                rows[name]["within_share"] = float(ok.mean())
    if len(results) == 1:
        payload = dict(next(iter(results.values())))
    else:
        payload = {name: {"conditions": {c: r[name] for c, r in results.items()}}
                   for name in ("se3", "leso", "policy")}
        for name in ("se3", "leso", "policy"):  # pooled medians over the conditions
            pooled = {}
            for m in ("rms_pos_error", "max_pos_error", "gates_passed", "crashed", "success",
                      "lap_time", "episode_reward"):
                vals = sum((r[name][f"{m}_episodes"] for r in results.values()), [])
                pooled[m] = np.array([np.nan if v is None else v for v in vals], dtype=float)
            payload[name].update(summarise(pooled))
    payload["meta"] = {"run_dir": str(run_dir), "env": cfg.env, "seeds": seeds,
                       "disturbance": disturbance or cfg.env_kwargs.get("disturbance"),
                       "wind_speeds": conditions, "model": which, "seeds_per_task": size,
                       "course": course or cfg.env_kwargs.get("course"),
                       "course_seeds": course_seeds,
                       **({"limits": str(limits), "within": within, "course_limits": limit_entries}
                          if limit_entries is not None else {})}
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / "evaluation.json", payload)
    buf = io.StringIO()
    w = csv.writer(buf)
    metrics = TABLE_METRICS + (("lap_ratio", "within_share") if limit_entries is not None
                               else ())
    w.writerow(["condition", "controller"] + list(metrics))
    lines = [f"{'condition':12s}{'controller':12s}" + "".join(f"{m:>18s}" for m in metrics)]
    for cond, rows in results.items():
        for name, r in rows.items():
            vals = [r.get(m, float("nan")) for m in metrics]
            w.writerow([cond, name] + vals)
            lines.append(f"{cond:12s}{name:12s}" + "".join(f"{v:18.4g}" for v in vals))
    atomic_write_bytes(out / "evaluation.csv", buf.getvalue().encode())
    print("\n".join(lines))
    written = [out / name for name in OUTPUTS[:2]]
    if plot:
        _boxplot(results, out / "evaluation.png")
        written.append(out / "evaluation.png")
    print("saved " + ", ".join(map(str, written)))
    return payload


def _boxplot(results: dict, path: Path) -> None:
    from quadrace_env.plotting import pyplot

    plt = pyplot()
    metrics = ("rms_pos_error", "max_pos_error", "gates_passed", "lap_time")
    fig, axes = plt.subplots(1, len(metrics), figsize=(4 * len(metrics), 3.6))
    for ax, m in zip(axes, metrics, strict=True):
        data, labels = [], []
        for cond, rows in results.items():
            for name, r in rows.items():
                v = [x for x in r[f"{m}_episodes"] if x is not None]
                data.append(v if v else [np.nan])
                labels.append(f"{name}\n{cond}")
        ax.boxplot(data, tick_labels=labels)
        ax.set_title(m.replace("_", " "))
        ax.tick_params(axis="x", labelsize=7)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
