"""Environment throughput, ours beside the peers a user would pick instead, in one run.

Prints one table of env steps per second:

* ``quadrace/Race-v0`` (rotor-thrust actions near hover, 100 Hz control, 500 Hz physics) as a
  single env (``gym.make``, with Gymnasium's default wrappers) and as the native vector env
  at each batch size;
* ``quadrace/Track-v0`` (LESO base controller, 5 m/s turbulent wind, zero residual, 100 Hz
  control, 500 Hz physics), single and vectorised;
* rotorpy's ``Quadrotor-v0`` environment (single env, motor-thrust commands, its default
  100 Hz) and crazyflow's vectorised ``DroneReachPos-v0`` (JAX, its default 500 Hz) at the
  same batch sizes, when the optional ``bench`` extra is installed
  (``pip install -e '.[bench]'``), else a line saying they were skipped;

then the ratios the environment issue asks for. Usage::

    python benchmarks/bench_envs.py [--sizes 1 64 1024 4096 16384] [--seconds 2] [--json F]
"""

from __future__ import annotations

import os

# crazyflow (JAX) needs scipy's array-API mode, which must be set before scipy is imported; for
# numpy arrays scipy behaves the same with it.
os.environ.setdefault("SCIPY_ARRAY_API", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

import quadrace_env  # noqa: F401, E402  (registers the ids)

TRACK_KW = {"course": "thesis-8.1", "base_controller": "leso", "disturbance": "wind",
            "wind_speed": 5.0}


def _rate(step, reset, n_envs: int, seconds: float) -> float:
    for _ in range(3):
        step()
    n = 0
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        if step():
            reset()
        n += 1
    return n * n_envs / (time.perf_counter() - t0)


def _single(env_id: str, action: np.ndarray, seconds: float, **kw) -> float:
    env = gym.make(env_id, **kw)
    env.reset(seed=0)

    def step():
        _, _, te, tr, _ = env.step(action)
        return te or tr

    return _rate(step, lambda: env.reset(), 1, seconds)


def _vector(env_id: str, action: np.ndarray, n: int, seconds: float, **kw) -> float:
    env = gym.make_vec(env_id, num_envs=n, vectorization_mode="vector_entry_point", **kw)
    env.reset(seed=0)
    acts = np.broadcast_to(action, (n, 4)).astype(np.float32)

    def step():
        env.step(acts)  # the vector env resets ended members itself
        return False

    return _rate(step, lambda: None, n, seconds)


def _rotorpy(seconds: float) -> float | str:
    try:
        import torch
        from rotorpy.learning.quadrotor_environments import make_default_vec_env
        from rotorpy.vehicles.crazyflie_params import quad_params
    except Exception as exc:  # noqa: BLE001 - any import failure means "not installed here"
        return f"skipped ({type(exc).__name__}: {exc}; pip install -e '.[bench]')"
    env = make_default_vec_env(1, quad_params, "cmd_motor_thrusts", torch.device("cpu"))
    env.reset()
    a = np.zeros((1, 4))

    def step():
        env.step(a)
        return False

    return _rate(step, lambda: None, 1, seconds)


def _crazyflow(n: int, seconds: float) -> float | str:
    try:
        import crazyflow  # noqa: F401  (registers DroneReachPos-v0)
    except Exception as exc:  # noqa: BLE001
        return f"skipped ({type(exc).__name__}: {exc}; pip install -e '.[bench]')"
    env = gym.make_vec("DroneReachPos-v0", num_envs=n, device="cpu")
    env.reset(seed=0)
    a = np.zeros(env.action_space.shape, dtype=np.float32)

    def step():
        obs = env.step(a)[0]
        np.asarray(obs["pos"])  # wait for JAX's asynchronous dispatch
        return False

    return _rate(step, lambda: None, n, seconds)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0], allow_abbrev=False)
    parser.add_argument("--sizes", type=int, nargs="+", default=[1, 64, 1024, 4096, 16384])
    parser.add_argument("--seconds", type=float, default=2.0, help="time per measurement")
    parser.add_argument("--json", help="also write the numbers to this JSON file")
    args = parser.parse_args(argv)
    warnings.filterwarnings("ignore")
    hover = np.full(4, quadrace_env.load_vehicle().hover_thrust / 6.0 - 1.0, np.float32)
    zero = np.zeros(4, np.float32)
    rows: dict[str, dict] = {}
    print("measuring Race-v0 ...", flush=True)
    rows["Race-v0"] = {"single": _single("quadrace/Race-v0", hover, args.seconds)}
    for n in args.sizes:
        rows["Race-v0"][n] = _vector("quadrace/Race-v0", hover, n, args.seconds)
    print("measuring Track-v0 (LESO, wind) ...", flush=True)
    rows["Track-v0"] = {"single": _single("quadrace/Track-v0", zero, args.seconds, **TRACK_KW)}
    for n in args.sizes:
        rows["Track-v0"][n] = _vector("quadrace/Track-v0", zero, n, args.seconds, **TRACK_KW)
    print("measuring peers ...", flush=True)
    rows["rotorpy Quadrotor-v0"] = {"single": _rotorpy(args.seconds)}
    rows["crazyflow DroneReachPos-v0"] = {}
    for n in args.sizes:
        r = _crazyflow(n, args.seconds)
        rows["crazyflow DroneReachPos-v0"][n] = r
        if isinstance(r, str):
            break
    cols = ["single"] + args.sizes
    print(f"\n{'env steps / s':28s}" + "".join(f"{str(c):>12s}" for c in cols))
    skipped = []
    for name, row in rows.items():
        cells = []
        for c in cols:
            v = row.get(c)
            if isinstance(v, str):
                skipped.append(f"{name}: {v}")
                v = None
            cells.append(f"{v:12.3g}" if v is not None else f"{'-':>12s}")
        print(f"{name:28s}" + "".join(cells))
    for line in skipped:
        print(line)
    ratios = {}
    big = max(args.sizes)
    cf = rows["crazyflow DroneReachPos-v0"].get(big)
    if isinstance(cf, float):
        ratios[f"Race-v0 / crazyflow at {big} envs (goal >= 0.5)"] = rows["Race-v0"][big] / cf
    rp = rows["rotorpy Quadrotor-v0"]["single"]
    if isinstance(rp, float):
        ratios["Race-v0 single / rotorpy single (goal >= 10)"] = rows["Race-v0"]["single"] / rp
    if 4096 in rows["Track-v0"]:
        ratios["Track-v0 at 4096 envs / 200,000 steps/s (goal >= 1)"] = (
            rows["Track-v0"][4096] / 2e5)
    print()
    for k, v in ratios.items():
        print(f"{k:55s} {v:8.2f}")
    out = {"rows": {k: {str(c): v for c, v in r.items()} for k, r in rows.items()},
           "ratios": ratios}
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=2)
    return out


if __name__ == "__main__":
    main()
