"""Command line of the training layer.

``python -m train fit --env quadrace/Track-v0 --algo ppo|sac --config NAME_OR_TOML
[--timesteps N] [--seed S] [--env-kwargs JSON] --run-dir runs/NAME [--resume | --overwrite]``

``fit`` starts only in a new or empty folder and ``--resume`` only in a run folder (one with
fit's ``meta.json``); ``--overwrite`` starts afresh in any folder, removing fit's earlier
outputs there first (shipped ``train/pretrained/*`` folders included).

``python -m train evaluate --run-dir runs/NAME [--episodes 20] [--seeds 1000-1019]
[--disturbance wind --wind-speed 3 5 8] [--out DIR] [--workers N [--address auto|HOST:PORT]]
[--seeds-per-task K] [--course NAME|FILE|random [--course-seeds A-B] [--course-kwargs JSON]]``:
the episodes on N Ray workers (``--workers 1``, the default: serially
here, without Ray; the same numbers either way).

``python -m train curve --run-dir runs/NAME [--out FILE.png]``: the run's learning curve
(:mod:`train.curve`; ``fit`` draws it at the end of training).

``python -m train sweep --spec sweeps/NAME.toml [--out DIR] [--workers N] [--address ...]
[--resume] [--dry-run]``: a grid or random search of ``fit`` on Ray Tune (:mod:`train.sweep`).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from quadrace_env.cli import (
    ArgumentParser,
    at_least,
    os_error_message,
    output_dir,
    output_dir_for,
    output_file,
)
from train.config import ALGOS, ConfigError, check_kwargs, load_config
from train.evaluate import OUTPUTS as EVALUATION_OUTPUTS
from train.fit import RunError


def main(argv: list[str] | None = None) -> int:
    """Entry point."""
    ap = ArgumentParser(prog="python -m train", description=__doc__,
                        formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="command", required=True)
    f = sub.add_parser("fit", help="train a policy (SB3) on a QuadRace environment")
    f.add_argument("--config", required=True, help="train/configs/NAME.toml name or a TOML file")
    f.add_argument("--env", default=None, help="environment id (default: the config's)")
    f.add_argument("--algo", default=None, choices=list(ALGOS))
    f.add_argument("--timesteps", type=at_least(1), default=None)
    f.add_argument("--seed", type=at_least(0), default=None)
    f.add_argument("--num-envs", type=at_least(1), default=None)
    f.add_argument("--env-kwargs", default=None, help="JSON object merged into env_kwargs")
    f.add_argument("--run-dir", required=True, type=output_dir, help="run folder (made if missing)")
    again = f.add_mutually_exclusive_group()
    again.add_argument("--resume", action="store_true",
                       help="continue the run in --run-dir from its newest complete checkpoint")
    again.add_argument("--overwrite", action="store_true",
                       help="start afresh in a non-empty --run-dir: fit's earlier outputs there "
                            "(checkpoints/, best/, final/, tb/, *.json) are removed first")
    f.add_argument("--no-progress", action="store_true", help="no progress bar")
    e = sub.add_parser("evaluate", help="compare a run's policy with SE(3) and LESO")
    e.add_argument("--run-dir", required=True)
    e.add_argument("--episodes", type=at_least(1), default=20,
                   help="episodes (seeds 1000, 1001, ...) when --seeds is not given")
    e.add_argument("--seeds", default=None, help="FIRST-LAST (inclusive) or a comma list")
    e.add_argument("--disturbance", default=None, choices=["none", "square", "sine", "wind"])
    e.add_argument("--wind-speed", type=float, nargs="+", default=None)
    e.add_argument("--model", default="best", choices=["best", "final", "latest"])
    e.add_argument("--out", type=output_dir_for(*EVALUATION_OUTPUTS), default=None,
                   help="output folder (default RUN_DIR/evaluation)")
    e.add_argument("--workers", type=at_least(1), default=1,
                   help="tasks at once; 1 = serially in this process without Ray (default 1)")
    e.add_argument("--address", default=None,
                   help="a running Ray cluster: 'auto' or HOST:PORT (default: start Ray here "
                        "when --workers > 1)")
    e.add_argument("--seeds-per-task", type=at_least(1), default=None,
                   help="seeds flown together in one task (default: all; the same value gives "
                        "the same numbers for any --workers)")
    e.add_argument("--no-progress", action="store_true", help="no progress bar")
    e.add_argument("--course", default=None,
                   help="course flown: a shipped name, a TOML file or random (default: the run's)")
    e.add_argument("--course-seeds", default=None,
                   help="with --course random: procedural course seeds FIRST-LAST, each flown "
                        "on every episode seed")
    e.add_argument("--course-kwargs", default=None,
                   help="with --course random: JSON object of random_course kwargs (default: "
                        "the run's course_kwargs)")
    e.add_argument("--limits", default=None,
                   help="a planner suite's limits.json (benchmarks/make_suite.py): each lap is "
                        "also divided by its course's time-optimal limit")
    e.add_argument("--within", type=float, default=None,
                   help="with --limits: report the share of episodes with a lap at most this "
                        "times the limit (default 1.3)")
    w = sub.add_parser("sweep", help="a grid or random search of fit on Ray Tune")
    w.add_argument("--spec", required=True, help="sweeps/NAME.toml, or a shipped sweep's NAME")
    w.add_argument("--out", type=output_dir, default=None,
                   help="output folder: the trials' run folders, Tune's state and the summary "
                        "(default runs/sweeps/NAME)")
    w.add_argument("--workers", type=at_least(1), default=None,
                   help="trials at once (default: the spec's workers)")
    w.add_argument("--address", default=None,
                   help="a running Ray cluster: 'auto' or HOST:PORT (default: start Ray here)")
    w.add_argument("--resume", action="store_true",
                   help="continue the sweep in --out: finished trials are not run again")
    w.add_argument("--dry-run", action="store_true", help="list the trials and stop")
    c = sub.add_parser("curve", help="draw a run's learning curve (RUN/learning_curve.png)")
    c.add_argument("--run-dir", required=True)
    c.add_argument("--out", type=output_file(".png file"), default=None,
                   help="the PNG to write (default RUN_DIR/learning_curve.png)")
    args = ap.parse_args(argv)
    try:
        if args.command == "curve":
            from train.curve import plot_learning_curve

            print(f"saved {plot_learning_curve(args.run_dir, args.out)}")
            return 0
        if args.command == "sweep":
            from train.sweep import load_spec, run_sweep, trial_table

            spec = load_spec(args.spec)
            if args.dry_run:
                print("\n".join(trial_table(spec)))
                return 0
            out = args.out if args.out is not None else Path("runs") / "sweeps" / spec.name
            run_sweep(spec, out, workers=args.workers, address=args.address, resume=args.resume)
            return 0
        if args.command == "fit":
            from train.fit import fit

            cfg = load_config(args.config)
            try:
                extra = json.loads(args.env_kwargs) if args.env_kwargs else None
            except json.JSONDecodeError as exc:
                raise ConfigError(f"--env-kwargs {args.env_kwargs!r} is not JSON ({exc.msg} at "
                                  f"character {exc.pos}); give an object, e.g. "
                                  "'{\"wind_speed\": 5}'") from None
            if extra is not None and not isinstance(extra, dict):
                raise ConfigError("--env-kwargs must be a JSON object")
            cfg = cfg.with_overrides(env=args.env, algo=args.algo, timesteps=args.timesteps,
                                     seed=args.seed, num_envs=args.num_envs, env_kwargs=extra)
            check_kwargs(cfg, source=f"config {args.config}")  # before any folder or env
            fit(cfg, args.run_dir, resume=args.resume, overwrite=args.overwrite,
                progress_bar=not args.no_progress)
            return 0
        from quadrace_env.procedural import parse_course_kwargs
        from train.evaluate import evaluate_run, parse_seeds

        kwargs = (None if args.course_kwargs is None
                  else parse_course_kwargs(args.course_kwargs))
        evaluate_run(args.run_dir, seeds=parse_seeds(args.seeds, args.episodes),
                     disturbance=args.disturbance, wind_speeds=args.wind_speed, out=args.out,
                     which=args.model, workers=args.workers, address=args.address,
                     seeds_per_task=args.seeds_per_task, progress=not args.no_progress,
                     course=args.course, course_seeds=args.course_seeds, course_kwargs=kwargs,
                     limits=args.limits, within=args.within)
        return 0
    except (ConfigError, RunError, ValueError, ImportError, json.JSONDecodeError) as exc:
        print(f"{args.command} failed: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:  # a write that fit does not name itself (evaluate's outputs)
        print(f"{args.command} failed: {os_error_message(exc)}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
