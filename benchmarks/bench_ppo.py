"""Training throughput: env steps per second of a PPO loop (rollout + update), SB3's or the lean one.

The goal is 200 k env steps per second of training; the environments alone run faster
(``bench_envs.py``), so this says where the rest of the loop's time goes. For each env and
batch size (number of envs) it builds the vector env exactly as ``python -m train fit`` does
(``train.fit.make_venv``: the native vector env through ``quadrace_env.envs.sb3``'s adapter,
``VecMonitor``, ``VecNormalize``), runs one warm-up PPO iteration, then times ``--iterations``
more and splits the wall time by timing inside the loop (no profiler):

* ``env``: the ``VecEnv``'s ``step_wait`` and ``reset`` (outermost wrapper), split into
  ``native`` (the batched env itself), ``adapter`` (``SB3VecEnv``'s per-member info dicts) and
  ``wrapper`` (``VecMonitor``, ``VecNormalize``);
* ``policy``: the policy's forward passes during the rollout (features, action sampling, value,
  log-probability) and its ``predict_values`` calls (the last value, the time-limit bootstrap);
* ``update``: PPO's ``train()`` (``n_epochs`` passes of minibatch gradient steps);
* ``other``: the rest (rollout buffer, tensor conversions, the loop's per-member Python).

``--loop lean`` times :class:`train.lean_ppo.LeanPPO` instead: the same algorithm on the native
batched env's arrays (no adapter, no wrappers; its own observation and reward normalisation,
counted in ``policy``), split by its own clock into ``env``, ``policy``, ``update`` and ``other``.

The policy is the freshly initialised one (Gaussian actions with unit standard deviation,
clipped), so members crash and reset as early in training. Usage::

    python benchmarks/bench_ppo.py [--loop sb3|lean] [--sizes 1024 4096 16384]
        [--envs Race-v0 Track-v0] [--iterations 2] [--warmup 1] [--n-steps 128]
        [--batch-size 8192] [--epochs 5] [--net-arch 128 128] [--threads N] [--seed 0] [--json F]
"""

from __future__ import annotations

import os
import time
import warnings
from contextlib import contextmanager

import quadrace_env  # noqa: F401  (registers the ids)
from quadrace_env import kernels
from quadrace_env.cli import ArgumentParser, at_least, output_file
from quadrace_env.io import atomic_write_json

#: the goal for the PPO loop, env steps per second
GOAL = 200_000
TRACK_KW = {"course": "thesis-8.1", "base_controller": "leso", "disturbance": "wind",
            "wind_speed": 5.0}
#: the env kwargs of each id (as bench_envs.py: Race-v0's defaults, Track-v0 in 5 m/s wind)
ENV_KW = {"Race-v0": {}, "Track-v0": TRACK_KW}


class Clock:
    """Accumulated wall time per phase (seconds) and call counts."""

    def __init__(self):
        self.spent: dict[str, float] = {}
        self.calls: dict[str, int] = {}

    def reset(self) -> None:
        self.spent.clear()
        self.calls.clear()

    @contextmanager
    def timing(self, key: str):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.spent[key] = self.spent.get(key, 0.0) + time.perf_counter() - t0
            self.calls[key] = self.calls.get(key, 0) + 1

    def wrap(self, obj, attr: str, key: str) -> None:
        """Time every call of ``obj.attr`` (an instance attribute shadowing the method)."""
        inner = getattr(obj, attr)

        def timed(*a, **kw):
            with self.timing(key):
                return inner(*a, **kw)

        setattr(obj, attr, timed)


def _timed_classes():
    """The SB3 subclasses (imported late: stable-baselines3 pulls in torch)."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecEnvWrapper

    class TimedVecEnv(VecEnvWrapper):
        """Outermost ``VecEnv``: times ``step_wait`` and ``reset`` of everything inside."""

        def __init__(self, venv, clock: Clock):
            super().__init__(venv)
            self.clock = clock

        def reset(self):
            with self.clock.timing("env"):
                return self.venv.reset()

        def step_wait(self):
            with self.clock.timing("env"):
                return self.venv.step_wait()

    class TimedPPO(PPO):
        """PPO whose rollouts and updates are timed into ``self.clock``."""

        clock: Clock

        def collect_rollouts(self, *args, **kwargs):
            with self.clock.timing("rollout"):
                return super().collect_rollouts(*args, **kwargs)

        def train(self):
            with self.clock.timing("update"):
                return super().train()

    return TimedVecEnv, TimedPPO


def measure(env: str, n: int, *, n_steps: int, batch_size: int, epochs: int,
            net_arch: list[int], iterations: int, warmup: int, seed: int) -> dict:
    """One row: build env + PPO as ``train fit`` does, warm up, time ``iterations``."""
    from quadrace_env.envs.sb3 import SB3VecEnv
    from train.config import TrainConfig
    from train.fit import make_venv

    TimedVecEnv, TimedPPO = _timed_classes()
    clock = Clock()
    batch = min(batch_size, n * n_steps)
    algo_kwargs = {"n_steps": n_steps, "batch_size": batch, "n_epochs": epochs,
                   "policy_kwargs": {"net_arch": list(net_arch)}}
    cfg = TrainConfig(env=f"quadrace/{env}", num_envs=n, seed=seed, env_kwargs=ENV_KW[env],
                      algo_kwargs=algo_kwargs, name="bench_ppo")
    inner = make_venv(cfg)
    adapter = inner
    while not isinstance(adapter, SB3VecEnv):  # VecNormalize -> VecMonitor -> the adapter
        adapter = adapter.venv
    native = adapter.venv  # the BatchedVectorEnv
    clock.wrap(native, "step", "native")
    clock.wrap(native, "reset", "native")
    clock.wrap(adapter, "step_wait", "adapter")
    clock.wrap(adapter, "reset", "adapter")
    venv = TimedVecEnv(inner, clock)
    with warnings.catch_warnings():  # a batch that does not divide the rollout: SB3 warns
        warnings.simplefilter("ignore", UserWarning)
        model = TimedPPO("MlpPolicy", venv, seed=seed, device="cpu", verbose=0, **algo_kwargs)
    model.clock = clock
    clock.wrap(model.policy, "forward", "policy")
    clock.wrap(model.policy, "predict_values", "policy")
    per_iteration = n * n_steps
    try:
        if warmup:
            model.learn(total_timesteps=warmup * per_iteration)
        clock.reset()
        t0 = time.perf_counter()
        model.learn(total_timesteps=iterations * per_iteration, reset_num_timesteps=warmup == 0)
        wall = time.perf_counter() - t0
    finally:
        venv.close()
    s = clock.spent
    steps = iterations * per_iteration
    return {
        **_row(env, n, per_iteration, batch, iterations, wall, s),
        # the env's time by layer: the batched core, the adapter's Python around it, and
        # VecMonitor + VecNormalize around that
        "env_layers": {"native": s.get("native", 0.0) / wall,
                       "adapter": (s.get("adapter", 0.0) - s.get("native", 0.0)) / wall,
                       "wrappers": (s.get("env", 0.0) - s.get("adapter", 0.0)) / wall},
        "env_only_steps_per_s": steps / s["env"] if s.get("env") else None,
        "rollout_steps_per_s": steps / s["rollout"] if s.get("rollout") else None,
        "seconds": {k: s.get(k, 0.0) for k in ("env", "adapter", "native", "policy", "rollout",
                                               "update")},
        "policy_calls": clock.calls.get("policy", 0),
        "load_average_after": os.getloadavg()[0],
    }


def measure_lean(env: str, n: int, *, n_steps: int, batch_size: int, epochs: int,
                 net_arch: list[int], iterations: int, warmup: int, seed: int) -> dict:
    """One row of the lean loop: the native vector env and :class:`train.lean_ppo.LeanPPO`."""
    import gymnasium as gym

    from train.lean_ppo import LeanPPO, LeanPPOConfig

    venv = gym.make_vec(f"quadrace/{env}", num_envs=n, vectorization_mode="vector_entry_point",
                        **ENV_KW[env])
    per_iteration = n * n_steps
    batch = min(batch_size, per_iteration)
    learner = LeanPPO(venv, LeanPPOConfig(n_steps=n_steps, epochs=epochs, minibatch=batch,
                                          net_arch=tuple(net_arch)), seed=seed)
    try:
        if warmup:
            learner.learn(warmup * per_iteration)
        learner.clock.spent.clear()
        t0 = time.perf_counter()
        learner.learn(iterations * per_iteration)
        wall = time.perf_counter() - t0
    finally:
        venv.close()
    row = _row(env, n, per_iteration, batch, iterations, wall, learner.clock.spent)
    env_s = learner.clock.spent.get("env", 0.0)
    return {**row, "env_layers": {"native": row["shares"]["env"], "adapter": 0.0, "wrappers": 0.0},
            "env_only_steps_per_s": row["steps"] / env_s if env_s else None,
            "seconds": dict(learner.clock.spent), "load_average_after": os.getloadavg()[0]}


def _row(env: str, n: int, per_iteration: int, batch: int, iterations: int, wall: float,
         spent: dict) -> dict:
    """The fields every row has: sizes, steps per second, the shares of the wall time."""
    steps = iterations * per_iteration
    parts = {k: spent.get(k, 0.0) for k in ("env", "policy", "update")}
    parts["other"] = wall - sum(parts.values())
    return {"env": env, "envs": n, "steps_per_iteration": per_iteration, "batch_size": batch,
            "iterations": iterations, "steps": steps, "wall_s": wall,
            "steps_per_s": steps / wall, "of_goal": steps / wall / GOAL,
            "shares": {k: v / wall for k, v in parts.items()}}


def _fmt(v: float | None) -> str:
    return "-" if v is None else f"{v:,.0f}"


def main(argv: list[str] | None = None) -> dict:
    parser = ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--loop", choices=["sb3", "lean"], default="sb3",
                        help="stable-baselines3's PPO (as train fit) or train.lean_ppo.LeanPPO")
    parser.add_argument("--sizes", type=at_least(1), nargs="+", default=[1024, 4096, 16384],
                        help="numbers of envs (the batch of each env step)")
    parser.add_argument("--envs", nargs="+", default=["Race-v0", "Track-v0"],
                        choices=list(ENV_KW))
    parser.add_argument("--iterations", type=at_least(1), default=2,
                        help="timed PPO iterations per size (after the warm-up)")
    parser.add_argument("--warmup", type=at_least(0), default=1,
                        help="untimed PPO iterations first (reset, compilation, allocations)")
    parser.add_argument("--n-steps", type=at_least(2), default=128,
                        help="rollout steps per env and iteration")
    parser.add_argument("--batch-size", type=at_least(2), default=8192,
                        help="minibatch size (capped at envs x n-steps)")
    parser.add_argument("--epochs", type=at_least(1), default=5, help="PPO epochs per update")
    parser.add_argument("--net-arch", type=at_least(1), nargs="+", default=[128, 128],
                        help="hidden layers of the policy and of the value network")
    parser.add_argument("--threads", type=at_least(1), default=len(os.sched_getaffinity(0)),
                        help="torch.set_num_threads (default: the CPUs this process may use)")
    parser.add_argument("--seed", type=at_least(0), default=0)
    parser.add_argument("--json", type=output_file(".json file"),
                        help="also write the numbers to this JSON file")
    args = parser.parse_args(argv)

    import torch

    threads_before = torch.get_num_threads()
    torch.set_num_threads(args.threads)
    load_start = os.getloadavg()
    machine = {"cpus": os.cpu_count(), "cpus_usable": len(os.sched_getaffinity(0)),
               "torch_threads": torch.get_num_threads(),
               "torch_interop_threads": torch.get_num_interop_threads(),
               "numba_threading": kernels.THREADING,
               "numba_threads": kernels.numba.config.NUMBA_NUM_THREADS,
               "load_average_start": list(load_start)}
    settings = {"n_steps": args.n_steps, "batch_size": args.batch_size, "n_epochs": args.epochs,
                "net_arch": {"pi": args.net_arch, "vf": args.net_arch}, "device": "cpu",
                "iterations": args.iterations, "warmup": args.warmup, "seed": args.seed,
                "loop": args.loop,
                "normalize": "VecNormalize obs + reward (as the train configs)"
                if args.loop == "sb3" else "LeanPPO's own obs + reward normalisation",
                "env_kwargs": {e: ENV_KW[e] for e in args.envs}}
    print(f"machine: {machine['cpus']} CPUs ({machine['cpus_usable']} usable), load average "
          f"{' '.join(f'{x:.2f}' for x in load_start)} at the start; torch "
          f"{torch.__version__}, {machine['torch_threads']} threads "
          f"({machine['torch_interop_threads']} inter-op); numba {kernels.THREADING}, "
          f"{machine['numba_threads']} threads", flush=True)
    print(f"settings: loop {args.loop}, n_steps {args.n_steps}, batch_size {args.batch_size} "
          f"(capped at envs x n_steps), n_epochs {args.epochs}, net arch pi {args.net_arch} vf "
          f"{args.net_arch}, "
          f"{args.warmup} warm-up + {args.iterations} timed iterations, seed {args.seed}, "
          + ("VecMonitor + VecNormalize(obs, reward)" if args.loop == "sb3"
             else "the native env, LeanPPO's own normalisation"), flush=True)
    rows = []
    try:
        for env in args.envs:
            for n in args.sizes:
                print(f"{env} {n} envs ...", flush=True)
                run = measure if args.loop == "sb3" else measure_lean
                rows.append(run(env, n, n_steps=args.n_steps, batch_size=args.batch_size,
                                    epochs=args.epochs, net_arch=args.net_arch,
                                    iterations=args.iterations, warmup=args.warmup,
                                    seed=args.seed))
    finally:
        torch.set_num_threads(threads_before)
    load_end = os.getloadavg()
    machine["load_average_end"] = list(load_end)

    print(f"\nPPO env steps / s (rollout + update) over {args.iterations} iterations, and the "
          f"share of the wall time; load average {load_end[0]:.2f} at the end")
    head = (f"{'env':9s}{'envs':>7s}{'steps/it':>10s}{'batch':>7s}{'steps/s':>10s}"
            + "".join(f"{k:>8s}" for k in ("env", "native", "adapter", "wrapper", "policy",
                                           "update", "other"))
            + f"{'env-only/s':>12s}{'of goal':>9s}{'load':>6s}")
    print(head)
    for r in rows:
        sh, lay = r["shares"], r["env_layers"]
        print(f"{r['env']:9s}{r['envs']:7d}{r['steps_per_iteration']:10d}{r['batch_size']:7d}"
              f"{_fmt(r['steps_per_s']):>10s}"
              + "".join(f"{100 * v:7.1f}%" for v in (sh["env"], lay["native"], lay["adapter"],
                                                      lay["wrappers"], sh["policy"], sh["update"],
                                                      sh["other"]))
              + f"{_fmt(r['env_only_steps_per_s']):>12s}{r['of_goal']:9.3f}"
              f"{r['load_average_after']:6.2f}")
    if args.loop == "sb3":
        print("env: VecEnv step_wait + reset = native (the batched env's step and reset) + "
              "adapter (SB3VecEnv's per-member info dicts around it) + wrapper (VecMonitor, "
              "VecNormalize); policy: forward + predict_values in the rollout; update: PPO "
              "train(); env-only/s: the steps over the env's time alone; load: 1-min load "
              "average after the row")
    else:
        print("env: the native batched env's step and reset (no adapter, no wrappers); policy: "
              "the rollout's forward passes, sampling and the observation and reward "
              "normalisation; update: LeanPPO.update; other: GAE and the batch; env-only/s: the "
              "steps over the env's time alone; load: 1-min load average after the row")
    for r in rows:
        short = GOAL / r["steps_per_s"]
        print(f"goal {GOAL:.0f} steps/s: {r['env']} at {r['envs']} envs reaches "
              f"{100 * r['of_goal']:.1f} % of it ({short:.1f}x short)" if short > 1 else
              f"goal {GOAL:.0f} steps/s: {r['env']} at {r['envs']} envs meets it "
              f"({r['of_goal']:.2f}x)")
    out = {"goal_steps_per_s": GOAL, "machine": machine, "settings": settings, "rows": rows}
    if args.json:
        atomic_write_json(args.json, out)
        print(f"wrote {args.json}")
    return out


if __name__ == "__main__":
    main()
