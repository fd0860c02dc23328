"""Environment throughput in interleaved rounds: hover and random actions, quiet and under load.

Prints env steps per second (median over ``--rounds`` rounds, and the range) of

* ``quadrace/Race-v0`` (rotor-thrust actions, 100 Hz control, 5 RK4 steps at 500 Hz per env
  step) as a single env (``gym.make``, with Gymnasium's default wrappers) and as the native
  vector env at each batch size;
* ``quadrace/Track-v0`` (LESO base controller, 5 m/s turbulent wind, residual actions, same
  rates), single and vectorised;
* the peers a user would pick instead, when installed (the optional ``bench`` extra,
  ``pip install -e '.[bench]'``): rotorpy's ``Quadrotor-v0`` (single env) and crazyflow's
  vectorised ``DroneReachPos-v0`` (JAX CPU) at its default rate and at ours; else one line
  says they were skipped.

Actions: ``hover`` (Race: every rotor at hover thrust; Track: zero residual), and with
``--random`` uniformly random actions in [-1, 1] (Race's vehicles then tumble out of the course
box within about a second, so members end and are reset all the time, as early in training).
Every case is built once; then each round measures every case for ``--seconds``, in an order
that reverses from round to round (A B ... B A), so a change of background load touches all
cases alike. ``--load`` starts one CPU burner process (a busy loop, the stand-in for a learner
beside the environments) and measures each case once quiet and once with the burner running
(it is paused with SIGSTOP in between), so the ratio under load is taken within one run.

After the rounds, one instrumented pass per vector case gives the share of the step time
spent in ``reset`` (the cores' autoresets), ``physics`` (``BatchedSim.advance``: disturbance
and RK4), ``observation`` (``observe`` and ``observe_members``) and ``events``
(``CourseMonitor.update``); ``other`` is the rest (action checks, rewards, controllers, the
non-finite guard).

``--rss`` measures the peak resident memory of make + reset + 50 random steps at the largest
size, each env in a fresh process; ``--cold`` the first make + reset + step in a fresh process
with an empty numba cache (``NUMBA_CACHE_DIR``) and again with that cache filled. Usage::

    python benchmarks/bench_envs.py [--sizes 1 64 1024 4096 16384] [--random] [--load]
        [--rounds 5] [--seconds 0.5] [--envs Race-v0 Track-v0] [--rss] [--cold] [--json F]
"""

from __future__ import annotations

import os

# crazyflow (JAX) needs scipy's array-API mode, which must be set before scipy is imported; for
# numpy arrays scipy behaves the same with it.
os.environ.setdefault("SCIPY_ARRAY_API", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import signal  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from collections.abc import Callable  # noqa: E402
from pathlib import Path  # noqa: E402

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

import quadrace_env  # noqa: E402  (registers the ids)
from quadrace_env import kernels  # noqa: E402

TRACK_KW = {"course": "thesis-8.1", "base_controller": "leso", "disturbance": "wind",
            "wind_speed": 5.0}
ENV_KW = {"Race-v0": {}, "Track-v0": TRACK_KW}
#: what one env step of each is (printed with the table)
STEP_MEANS = {
    "Race-v0": "100 Hz control: 5 RK4 steps at 500 Hz, gate events on the chord, 37 obs",
    "Track-v0": "as Race-v0 + LESO base controller and wind-field drag at every RK4 step, 29 obs",
    "rotorpy": "rotorpy Quadrotor-v0, its default 100 Hz, motor-thrust commands (single env)",
    "CF500": "crazyflow DroneReachPos-v0 (JAX CPU), its default: one 500 Hz step per env step",
    "CF100": "crazyflow DroneReachPos-v0 at our rates: 100 Hz control, 500 Hz physics",
}
SHARES = ("reset", "physics", "observation", "events")
BURNER = "while True:\n    pass\n"


class Case:
    """One measured configuration: a built environment and a ``step()`` callable."""

    def __init__(self, name: str, n: int, step: Callable[[], None], core=None):
        self.name, self.n, self.step, self.core = name, n, step, core
        self.rates: dict[str, list[float]] = {"quiet": [], "load": []}

    def measure(self, seconds: float) -> float:
        steps = 0
        t0 = time.perf_counter()
        while steps < 3 or time.perf_counter() - t0 < seconds:
            self.step()
            steps += 1
        return steps * self.n / (time.perf_counter() - t0)


def _actions(space_shape: tuple[int, ...], kind: str, hover: float, seed: int) -> list:
    if kind == "hover":
        return [np.full(space_shape, hover, dtype=np.float32)]
    rng = np.random.default_rng(seed)
    return [rng.uniform(-1.0, 1.0, space_shape).astype(np.float32) for _ in range(16)]


def _ours(env: str, n: int | None, kind: str, warmup: int) -> Case:
    """``n`` None: the single env through ``gym.make``; else the native vector env."""
    hover = quadrace_env.load_vehicle().hover_thrust / 6.0 - 1.0 if env == "Race-v0" else 0.0
    size = 1 if n is None else n
    if n is None:
        e = gym.make(f"quadrace/{env}", **ENV_KW[env])
        e.reset(seed=0)
        acts = _actions((4,), kind, hover, 0)
        k = [0]

        def step():
            k[0] += 1
            _, _, te, tr, _ = e.step(acts[k[0] % len(acts)])
            if te or tr:
                e.reset()
    else:
        e = gym.make_vec(f"quadrace/{env}", num_envs=n, vectorization_mode="vector_entry_point",
                         **ENV_KW[env])
        e.reset(seed=0)
        acts = _actions((n, 4), kind, hover, n)
        k = [0]

        def step():
            k[0] += 1
            e.step(acts[k[0] % len(acts)])  # the vector env resets ended members itself
    for _ in range(warmup if kind == "random" else 3):  # spread the first wave of episodes
        step()
    return Case(f"{env} {kind}", size, step, None if n is None else e.unwrapped.core)


def _rotorpy() -> Case | str:
    try:
        import torch
        from rotorpy.learning.quadrotor_environments import make_default_vec_env
        from rotorpy.vehicles.crazyflie_params import quad_params
    except Exception as exc:  # noqa: BLE001 - any import failure means "not installed here"
        return f"skipped ({type(exc).__name__}: {exc}; pip install -e '.[bench]')"
    env = make_default_vec_env(1, quad_params, "cmd_motor_thrusts", torch.device("cpu"))
    env.reset()
    a = np.zeros((1, 4))
    return Case("rotorpy hover", 1, lambda: env.step(a))


def _crazyflow(n: int, ours: bool) -> Case | str:
    try:
        import crazyflow  # noqa: F401  (registers DroneReachPos-v0)
    except Exception as exc:  # noqa: BLE001
        return f"skipped ({type(exc).__name__}: {exc}; pip install -e '.[bench]')"
    kw = {"freq": 100, "sim_freq": 500} if ours else {}
    try:
        env = gym.make_vec("DroneReachPos-v0", num_envs=n, device="cpu", **kw)
    except TypeError as exc:  # another crazyflow version names its rates otherwise
        return f"skipped ({exc})"
    env.reset(seed=0)
    a = np.zeros(env.action_space.shape, dtype=np.float32)

    def step():
        np.asarray(env.step(a)[0]["pos"])  # wait for JAX's asynchronous dispatch

    return Case(f"{'CF100' if ours else 'CF500'} hover", n, step)


def _instrument(core) -> dict[str, float]:
    """Wrap ``core``'s phases (instance attributes) to accumulate their wall time."""
    spent = dict.fromkeys(SHARES, 0.0)

    def timed(obj, attr: str, key: str) -> None:
        inner = getattr(obj, attr)

        def wrapper(*a, **kw):
            t0 = time.perf_counter()
            try:
                return inner(*a, **kw)
            finally:
                spent[key] += time.perf_counter() - t0

        setattr(obj, attr, wrapper)

    timed(core, "reset", "reset")
    timed(core.sim, "advance", "physics")
    timed(core, "observe", "observation")
    timed(core, "observe_members", "observation")
    timed(core.gates, "update", "events")
    return spent


def _shares(case: Case, seconds: float) -> dict[str, float]:
    spent = _instrument(case.core)
    t0 = time.perf_counter()
    case.measure(seconds)
    total = time.perf_counter() - t0
    out = {k: v / total for k, v in spent.items()}
    out["other"] = 1.0 - sum(out.values())
    for obj in (case.core, case.core.sim, case.core.gates):  # drop the wrappers
        for attr in ("reset", "advance", "observe", "observe_members", "update"):
            obj.__dict__.pop(attr, None)
    return out


class Burner:
    """One busy-loop process, paused (SIGSTOP) except while a loaded measurement runs."""

    def __init__(self):
        self.proc = subprocess.Popen([sys.executable, "-c", BURNER])
        self.pause()

    def pause(self):
        self.proc.send_signal(signal.SIGSTOP)

    def resume(self):
        self.proc.send_signal(signal.SIGCONT)
        time.sleep(0.05)  # let the scheduler see it

    def close(self):
        self.proc.kill()
        self.proc.wait()


def _subprocess_probe(code: str, env: dict | None = None) -> dict:
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env=env, cwd=Path(__file__).resolve().parents[1], check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


RSS_PROBE = """
import json, warnings, numpy as np, gymnasium as gym, quadrace_env
warnings.filterwarnings("ignore")
env = gym.make_vec("quadrace/{env}", num_envs={n}, vectorization_mode="vector_entry_point",
                   **{kw!r})
env.reset(seed=0)
rng = np.random.default_rng(0)
for _ in range(50):
    env.step(rng.uniform(-1, 1, ({n}, 4)).astype(np.float32))
# VmHWM, not ru_maxrss: Linux carries ru_maxrss over from the forked parent across exec
hwm = [ln for ln in open("/proc/self/status") if ln.startswith("VmHWM")][0]
print(json.dumps({{"rss_mb": int(hwm.split()[1]) / 1024}}))
"""

COLD_PROBE = """
import time
t0 = time.perf_counter()
import json, warnings, numpy as np, gymnasium as gym, quadrace_env
warnings.filterwarnings("ignore")
t1 = time.perf_counter()
env = gym.make_vec("quadrace/{env}", num_envs={n}, vectorization_mode="vector_entry_point",
                   **{kw!r})
env.reset(seed=0)
env.step(np.zeros(({n}, 4), np.float32))
t2 = time.perf_counter()
print(json.dumps({{"import_s": t1 - t0, "make_reset_step_s": t2 - t1}}))
"""


def _fmt(v: float) -> str:
    return f"{v:.3g}"


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0], allow_abbrev=False)
    parser.add_argument("--sizes", type=int, nargs="+", default=[1, 64, 1024, 4096, 16384])
    parser.add_argument("--envs", nargs="+", default=["Race-v0", "Track-v0"],
                        choices=["Race-v0", "Track-v0"])
    parser.add_argument("--random", action="store_true", help="random actions as well as hover")
    parser.add_argument("--load", action="store_true",
                        help="each case also with a CPU burner process running beside it")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--seconds", type=float, default=0.5, help="time per measurement")
    parser.add_argument("--warmup", type=int, default=100,
                        help="random-action steps before the rounds (spreads the episodes)")
    parser.add_argument("--no-single", action="store_true", help="leave out the gym.make rows")
    parser.add_argument("--no-shares", action="store_true", help="leave out the time shares")
    parser.add_argument("--rss", action="store_true",
                        help="peak RSS at the largest size, each env in a fresh process")
    parser.add_argument("--cold", action="store_true",
                        help="first make + reset + step with an empty and a warm numba cache")
    parser.add_argument("--json", help="also write the numbers to this JSON file")
    args = parser.parse_args(argv)
    if args.rounds < 1 or args.seconds <= 0 or any(n < 1 for n in args.sizes):
        parser.error("--rounds and --sizes must be >= 1 and --seconds > 0")
    warnings.filterwarnings("ignore")
    kinds = ["hover", "random"] if args.random else ["hover"]
    conditions = ["quiet", "load"] if args.load else ["quiet"]
    print(f"machine: {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f} at the start; "
          f"threading: {kernels.THREADING} (numba {kernels.numba.config.NUMBA_NUM_THREADS} "
          f"threads, parallel from {kernels.PARALLEL_THRESHOLD} members)", flush=True)
    cases: list[Case] = []
    skipped: list[str] = []
    for env in args.envs:
        for kind in kinds:
            print(f"building {env} {kind} ...", flush=True)
            if not args.no_single:
                cases.append(_ours(env, None, kind, args.warmup))
            cases += [_ours(env, n, kind, args.warmup) for n in args.sizes]
    peers = [_rotorpy()] + [_crazyflow(n, ours) for ours in (False, True) for n in args.sizes]
    for p in peers:
        if isinstance(p, str):
            if p not in skipped:
                skipped.append(p)
        else:
            cases.append(p)
    burner = Burner() if args.load else None
    try:
        for r in range(args.rounds):
            order = cases if r % 2 == 0 else cases[::-1]
            for case in order:
                for cond in (conditions if r % 2 == 0 else conditions[::-1]):
                    if cond == "load":
                        burner.resume()
                    case.rates[cond].append(case.measure(args.seconds))
                    if cond == "load":
                        burner.pause()
            print(f"round {r + 1}/{args.rounds} done (load average "
                  f"{os.getloadavg()[0]:.2f})", flush=True)
        shares = {}
        if not args.no_shares:
            for case in cases:
                if case.core is not None and case.n == max(args.sizes):
                    shares[case.name] = _shares(case, max(args.seconds, 1.0))
    finally:
        if burner is not None:
            burner.close()
    end_load = os.getloadavg()[0]

    print(f"\nenv steps / s, median of {args.rounds} interleaved rounds [min - max]; "
          f"load average {end_load:.2f} at the end")
    head = f"{'case':22s}{'envs':>7s}" + "".join(f"{c:>28s}" for c in conditions)
    if args.load:
        head += f"{'load / quiet':>14s}"
    print(head)
    rows = []
    for case in cases:
        size = "single" if (case.core is None and case.n == 1 and "CF" not in case.name
                            and "rotorpy" not in case.name) else str(case.n)
        line = f"{case.name:22s}{size:>7s}"
        row = {"case": case.name, "envs": size}
        for cond in conditions:
            v = np.array(case.rates[cond])
            line += f"{_fmt(np.median(v)):>12s} [{_fmt(v.min())} - {_fmt(v.max())}]".rjust(28)
            row[cond] = {"median": float(np.median(v)), "min": float(v.min()),
                         "max": float(v.max())}
        if args.load:
            ratio = float(np.median(np.array(case.rates["load"]) / np.array(case.rates["quiet"])))
            line += f"{ratio:14.2f}"
            row["load_over_quiet"] = ratio
        print(line)
        rows.append(row)
    for line in skipped:
        print(f"peers: {line}")
    print("\nwhat one env step is:")
    for k, v in STEP_MEANS.items():
        print(f"  {k:9s} {v}")
    if shares:
        print(f"\nshare of the step time at {max(args.sizes)} envs (one instrumented pass, quiet)")
        print(f"{'case':22s}" + "".join(f"{k:>13s}" for k in (*SHARES, "other")))
        for name, sh in shares.items():
            print(f"{name:22s}" + "".join(f"{100 * sh[k]:12.1f}%" for k in (*SHARES, "other")))
    out: dict = {"rows": rows, "shares": shares, "skipped": skipped,
                 "load_average": {"end": end_load}, "threading": kernels.THREADING}
    big = max(args.sizes)
    if args.rss:
        out["rss_mb"] = {}
        print(f"\npeak RSS at {big} envs (make + reset + 50 random steps, fresh process)")
        for env in args.envs:
            mb = _subprocess_probe(RSS_PROBE.format(env=env, n=big, kw=ENV_KW[env]))["rss_mb"]
            out["rss_mb"][env] = mb
            print(f"  {env:9s} {mb:7.0f} MB (goal <= 300)")
    if args.cold:
        out["cold"] = {}
        print("\nfirst make + reset + step in a fresh process (import separately)")
        with tempfile.TemporaryDirectory() as cache:
            env_vars = dict(os.environ, NUMBA_CACHE_DIR=cache)
            for label in ("empty numba cache", "warm numba cache"):
                for env in args.envs:
                    for n in (1, big):
                        t = _subprocess_probe(COLD_PROBE.format(env=env, n=n, kw=ENV_KW[env]),
                                              env_vars)
                        out["cold"][f"{label} {env} {n}"] = t
                        print(f"  {label:18s} {env:9s} {n:6d} envs: import {t['import_s']:.2f} s,"
                              f" make + reset + step {t['make_reset_step_s']:.2f} s")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=2)
    return out


if __name__ == "__main__":
    main()
