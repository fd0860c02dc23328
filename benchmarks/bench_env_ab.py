"""Race-v0 step and reset time of this tree against another commit, interleaved A/B in one run.

The other commit (``--before``, default ``HEAD~1``) is exported with ``git archive`` into a
temporary folder; each tree runs in its own worker process, with the environments of every
batch size built once. The measurements then alternate between the two workers (``A B``, then
``B A``, ...), so a change of background load touches both alike, and the table gives medians
and the ratio before / after (> 1: this tree is faster). Measured:

* ``step``: a vector ``quadrace/Race-v0`` step with uniformly random rotor-thrust actions (the
  vehicles fall out of the course box within about a second, so members end and are reset by
  the same-step autoreset all the time; ``resets/step`` is the mean number per step);
* ``reset1``: resetting a single member of the batch (``core.reset`` with a one-member mask).

``--burner`` runs a busy-loop process beside the workers for the whole run (a core taken by
another job, where a threaded kernel's call waits for its descheduled second thread). Usage::

    python benchmarks/bench_env_ab.py [--before HEAD~1] [--sizes 1 64 1024 4096]
        [--reset-sizes 4096 16384] [--rounds 7] [--seconds 0.3] [--warmup 200] [--burner]
"""

from __future__ import annotations

import argparse
import io
import json
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("quadrace_env", "controllers", "planners")


def _worker(root: str, sizes: list[int], reset_sizes: list[int], warmup: int) -> None:
    """Serve ``{"kind", "n", "seconds"}`` requests on stdin with the tree at ``root``."""
    sys.path.insert(0, root)
    import warnings

    import gymnasium as gym

    import quadrace_env

    warnings.filterwarnings("ignore")
    assert Path(quadrace_env.__file__).resolve().is_relative_to(Path(root).resolve())
    envs, actions, rngs = {}, {}, {}
    for n in sorted(set(sizes) | set(reset_sizes)):
        rngs[n] = [np.random.default_rng(i) for i in range(n)]
        env = gym.make_vec("quadrace/Race-v0", num_envs=n,
                           vectorization_mode="vector_entry_point")
        env.reset(seed=0)
        rng = np.random.default_rng(n)
        actions[n] = rng.uniform(-1.0, 1.0, (16, n, 4)).astype(np.float32)
        # compiles every kernel variant this size uses; the warm-up spreads the episodes (all
        # start together, so the first crashes come in one wave)
        for k in range(warmup if n in sizes else 3):
            env.step(actions[n][k % 16])
        envs[n] = env
    print(json.dumps({"ready": True}), flush=True)
    for line in sys.stdin:
        req = json.loads(line)
        env, n = envs[req["n"]], req["n"]
        calls, resets = 0, 0
        t0 = time.perf_counter()
        if req["kind"] == "step":
            while calls < 3 or time.perf_counter() - t0 < req["seconds"]:
                _, _, te, tr, _ = env.step(actions[n][calls % 16])
                resets += int(np.count_nonzero(te | tr))
                calls += 1
        else:
            core = env.unwrapped.core
            mask = np.zeros(n, dtype=bool)
            while calls < 3 or time.perf_counter() - t0 < req["seconds"]:
                mask[:] = False
                mask[calls % n] = True
                core.reset(mask, rngs[n], None)
                calls += 1
        dt = time.perf_counter() - t0
        print(json.dumps({"per_call": dt / calls, "calls": calls, "resets": resets}), flush=True)


def _export(rev: str, dest: Path) -> None:
    data = subprocess.run(["git", "-C", str(ROOT), "archive", "--format=tar", rev, *PACKAGES],
                          check=True, capture_output=True).stdout
    with tarfile.open(fileobj=io.BytesIO(data)) as tar:
        tar.extractall(dest, filter="data")


def _start(root: Path, args) -> subprocess.Popen:
    cmd = [sys.executable, __file__, "--worker", str(root), "--warmup", str(args.warmup),
           "--sizes", *map(str, args.sizes), "--reset-sizes", *map(str, args.reset_sizes)]
    return subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)


def _ask(proc: subprocess.Popen, req: dict) -> dict:
    proc.stdin.write(json.dumps(req) + "\n")
    proc.stdin.flush()
    return json.loads(proc.stdout.readline())


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(allow_abbrev=False, description=__doc__.splitlines()[0])
    parser.add_argument("--before", default="HEAD~1", help="the commit to compare against")
    parser.add_argument("--sizes", type=int, nargs="*", default=[1, 64, 1024, 4096])
    parser.add_argument("--reset-sizes", type=int, nargs="*", default=[4096, 16384])
    parser.add_argument("--rounds", type=int, default=7, help="A/B pairs per measurement")
    parser.add_argument("--seconds", type=float, default=0.3, help="time per measurement")
    parser.add_argument("--warmup", type=int, default=200, help="steps before measuring")
    parser.add_argument("--burner", action="store_true", help="a busy loop beside the run")
    parser.add_argument("--json", help="also write the numbers to this JSON file")
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        _worker(args.worker, args.sizes, args.reset_sizes, args.warmup)
        return {}
    rev = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", args.before],
                         check=True, capture_output=True, text=True).stdout.strip()
    burner = None
    with tempfile.TemporaryDirectory(prefix="bench_ab_") as tmp:
        _export(rev, Path(tmp))
        print(f"building both trees' environments (before = {rev}; first use compiles) ...",
              flush=True)
        procs = {"before": _start(Path(tmp), args), "after": _start(ROOT, args)}
        try:
            for p in procs.values():
                if not json.loads(p.stdout.readline()).get("ready"):
                    raise RuntimeError("a worker failed to start")
            if args.burner:
                burner = subprocess.Popen([sys.executable, "-c", "while True: pass"])
            cases = [("step", n) for n in args.sizes] + [("reset1", n) for n in args.reset_sizes]
            samples = {c: {"before": [], "after": []} for c in cases}
            resets = {c: [0, 0] for c in cases}  # members reset, steps (after's run)
            for r in range(args.rounds):
                order = ("before", "after") if r % 2 == 0 else ("after", "before")
                for kind, n in cases:
                    for who in order:
                        out = _ask(procs[who], {"kind": kind, "n": n, "seconds": args.seconds})
                        samples[kind, n][who].append(out["per_call"])
                        if who == "after":
                            resets[kind, n][0] += out["resets"]
                            resets[kind, n][1] += out["calls"]
        finally:
            if burner is not None:
                burner.terminate()
                burner.wait()
            for p in procs.values():
                p.stdin.close()
                p.wait()
    load = "with a busy-loop process beside it" if args.burner else "no burner"
    print(f"\nRace-v0, random actions, {args.rounds} interleaved rounds, {load}; "
          f"before = {rev}, after = this tree")
    print(f"{'case':>14s} {'before ms':>10s} {'after ms':>10s} {'before/after':>13s} "
          f"{'resets/step':>12s}")
    rows = {}
    for (kind, n), s in samples.items():
        b, a = float(np.median(s["before"])), float(np.median(s["after"]))
        rows[f"{kind} {n}"] = {"before_s": b, "after_s": a, "ratio": b / a}
        extra = (f"{resets[kind, n][0] / resets[kind, n][1]:12.2f}" if kind == "step"
                 else f"{'-':>12s}")
        print(f"{kind + ' ' + str(n):>14s} {1e3 * b:10.3f} {1e3 * a:10.3f} {b / a:13.2f} {extra}")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    return rows


if __name__ == "__main__":
    main()
