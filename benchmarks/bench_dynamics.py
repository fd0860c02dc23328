"""Integrator throughput: RK4 steps per second (and vehicle-steps per second) by batch size.

Run: ``python benchmarks/bench_dynamics.py [--seconds 1.0] [--batches 1 64 1024 16384]``.
Prints one table and the machine it ran on.
"""

from __future__ import annotations

import os
import platform
import time

import numpy as np

from quadrace_env.cli import ArgumentParser, at_least, positive_float
from quadrace_env.dynamics import hover_state, step
from quadrace_env.vehicle import load_vehicle


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return (f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, "
            f"numpy {np.__version__}")


def bench(batch: int, seconds: float, dt: float = 2e-3) -> tuple[float, int]:
    v = load_vehicle("standard")
    rng = np.random.default_rng(0)
    s = hover_state(vehicle=v, batch_shape=(batch,))
    cmd = v.hover_thrust + rng.uniform(-0.2, 0.2, size=(batch, 4))
    step(s, cmd, dt, vehicle=v)  # warm-up
    n, t0 = 0, time.perf_counter()
    while True:
        s = step(s, cmd, dt, vehicle=v)
        n += 1
        elapsed = time.perf_counter() - t0
        if elapsed >= seconds and n >= 3:
            return n / elapsed, n


def main(argv: list[str] | None = None) -> None:
    ap = ArgumentParser(description=__doc__)
    ap.add_argument("--seconds", type=positive_float, default=1.0,
                    help="time per batch size (finite, > 0)")
    ap.add_argument("--batches", type=at_least(1), nargs="+", default=[1, 64, 1024, 16384])
    args = ap.parse_args(argv)
    print(f"machine: {machine()}")
    print(f"{'batch':>7} {'steps/s':>12} {'vehicle-steps/s':>16} {'us/step':>10}")
    for b in args.batches:
        rate, _ = bench(b, args.seconds)
        print(f"{b:>7} {rate:>12.1f} {rate * b:>16.3e} {1e6 / rate:>10.1f}")


if __name__ == "__main__":
    main()
