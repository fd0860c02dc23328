"""Command line: ``python -m quadrace_env.envs demo [--plan PLAN.npz] [--out DIR]`` and ``warm``.

``demo`` flies the planned thesis-8.1 lap in ``quadrace/Track-v0`` with the LESO base controller
in turbulent wind (zero residual), prints the lap time, the tracking error and the gates passed,
and saves a rendered frame ``DIR/track_env.png`` and a short animation ``DIR/track_env.gif``.

``warm`` compiles every numba kernel the environments use, in both variants (serial and
threaded, :mod:`quadrace_env.kernels`), into numba's on-disk cache, so that the first
``make`` + ``reset`` + ``step`` of a fresh process loads them instead of compiling them
(seconds each); ``make setup`` runs it once after installing.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

import quadrace_env  # noqa: F401  (registers the ids)
from quadrace_env.cli import ArgumentParser, at_least, output_dir_for, report_errors
from quadrace_env.io import atomic_path, atomic_write_json

#: the files ``demo`` writes in its output folder (each replaced atomically)
OUTPUTS = ("track_env.png", "track_env.gif", "track_env.json")


def demo(args: argparse.Namespace) -> int:
    """Run the demo (see the module docstring); returns the exit status."""
    kw = {"course": args.course, "base_controller": "leso", "disturbance": "wind",
          "wind_speed": args.wind_speed, "render_mode": "rgb_array"}
    if args.plan is not None:  # a missing file is the env's error naming it, not the cached plan
        kw["reference"] = args.plan
    t0 = time.perf_counter()
    env = gym.make("quadrace/Track-v0", **kw)
    env.reset(seed=args.seed)
    core = env.unwrapped.core
    print(f"Track-v0: {core.course.name}, reference lap {core.duration:.2f} s, LESO base, "
          f"{args.wind_speed:g} m/s turbulent wind (seed {args.seed}), zero residual")
    errors, frames = [], []
    every = max(1, int(round(core.control_hz * core.duration / args.frames)))
    k = 0
    while True:
        _, _, terminated, truncated, info = env.step(np.zeros(4, np.float32))
        errors.append(info["position_error"])
        k += 1
        if k % every == 0:
            frames.append(env.render())
        if terminated or truncated:
            break
    frames.append(env.render())
    err = np.array(errors)
    result = {"course": core.course.name, "lap_time_s": float(info["time"]),
              "reference_lap_s": core.duration, "success": bool(info["success"]),
              "rms_pos_error_m": float(np.sqrt(np.mean(err**2))),
              "max_pos_error_m": float(err.max()), "gates_passed": int(info["gates_passed"]),
              "gates": len(core.course.gates), "wall_s": time.perf_counter() - t0}
    print(f"  lap {result['lap_time_s']:.2f} s (success {result['success']}), rms position "
          f"error {100 * result['rms_pos_error_m']:.1f} cm, max {100 * result['max_pos_error_m']:.1f}"
          f" cm, gates passed {result['gates_passed']}/{result['gates']}")
    out = Path(args.out)
    from PIL import Image

    with atomic_path(out / "track_env.png") as tmp:
        Image.fromarray(frames[len(frames) // 2]).save(tmp, format="PNG")
    imgs = [Image.fromarray(f) for f in frames]
    with atomic_path(out / "track_env.gif") as tmp:
        imgs[0].save(tmp, format="GIF", save_all=True, append_images=imgs[1:], duration=120,
                     loop=0)
    atomic_write_json(out / "track_env.json", result)
    print(f"  saved {out / 'track_env.png'}, {out / 'track_env.gif'} ({len(frames)} frames), "
          f"{out / 'track_env.json'}")
    env.close()
    return 0 if result["success"] else 1


def warm(args: argparse.Namespace) -> int:
    """Make, reset and step both environments at 1 and PARALLEL_THRESHOLD members."""
    from quadrace_env.kernels import PARALLEL_THRESHOLD

    t0 = time.perf_counter()
    # still air and wind, held commands and the rate loop: every kernel the envs call
    for env_id, kw in (("quadrace/Race-v0", {}),
                       ("quadrace/Race-v0", {"disturbance": "wind", "action_mode": "ctbr"}),
                       ("quadrace/Track-v0", {"disturbance": "wind"})):
        for n in (1, PARALLEL_THRESHOLD):
            env = gym.make_vec(env_id, num_envs=n, vectorization_mode="vector_entry_point",
                               **kw)
            env.reset(seed=0)
            env.step(np.zeros((n, 4), np.float32))
            env.close()
    print(f"numba kernels compiled and cached ({time.perf_counter() - t0:.1f} s)")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point."""
    ap = ArgumentParser(prog="python -m quadrace_env.envs", description=__doc__)
    sub = ap.add_subparsers(dest="command", required=True)
    d = sub.add_parser("demo", help="fly the planned lap in Track-v0 (LESO, wind), render it")
    d.add_argument("--course", default="thesis-8.1")
    d.add_argument("--plan", default=None, help="planner .npz (default: plan and cache)")
    d.add_argument("--wind-speed", type=float, default=5.0)
    d.add_argument("--seed", type=at_least(0), default=0)
    d.add_argument("--frames", type=at_least(1), default=30, help="animation frames")
    d.add_argument("--out", type=output_dir_for(*OUTPUTS), default="outputs/demo",
                   help="output folder")
    sub.add_parser("warm", help="compile the environments' numba kernels into the cache")
    args = ap.parse_args(argv)
    if args.command == "warm":
        return warm(args)
    return report_errors("demo", demo, args)  # a bad --plan or --course, named by the env


if __name__ == "__main__":
    sys.exit(main())
