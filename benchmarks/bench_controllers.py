"""Controller + observer updates per second at batch 1 and 1024.

Run: ``python benchmarks/bench_controllers.py [--seconds 1.0]``.
"""

from __future__ import annotations

import time

import numpy as np

from controllers.tracking import make_controller
from quadrace_env.cli import ArgumentParser, positive_float
from quadrace_env.dynamics import hover_state
from quadrace_env.trajectory import TrajectoryPoint
from quadrace_env.vehicle import load_vehicle


def bench(name: str, batch: int, seconds: float) -> float:
    v = load_vehicle("standard")
    ctl = make_controller(name, v)
    s = hover_state(vehicle=v, batch_shape=(batch,))
    s = s._replace(pos=s.pos + np.random.default_rng(0).normal(0, 0.05, s.pos.shape))
    z = np.zeros((batch, 3))
    zz = np.zeros(batch)
    point = TrajectoryPoint(z, z, z, z, z, zz, zz, zz)
    ctl.reset(s)
    ctl.command(s, point, 0.01)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds or n < 3:
        ctl.command(s, point, 0.01)
        n += 1
    return n / (time.perf_counter() - t0)


def main(argv: list[str] | None = None) -> None:
    ap = ArgumentParser(description=__doc__)
    ap.add_argument("--seconds", type=positive_float, default=1.0,
                    help="time per controller and batch size (finite, > 0)")
    args = ap.parse_args(argv)
    print(f"{'controller':<12}{'batch':>7}{'updates/s':>12}{'vehicle-updates/s':>19}")
    for name in ("se3", "se3i", "leso"):
        for b in (1, 1024):
            r = bench(name, b, args.seconds)
            print(f"{name:<12}{b:>7}{r:>12.0f}{r * b:>19.3e}")


if __name__ == "__main__":
    main()
