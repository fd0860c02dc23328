"""Racing policy by imitation (DAgger) of the planner + LESO on ``quadrace/Race-v0``.

An experiment, not part of the test suite: an MLP maps Race-v0 observations (37 numbers,
relative to the next gates) to rotor-thrust actions. The teacher is the LESO controller
following the planned minimum-time reference of the course, made time-free for the student:
it tracks the reference point ``LOOK`` control steps ahead of the path point nearest to the
vehicle (searched forward from the last one), so its action is a function of the state rather
than of the clock. Iteration 0 rolls the teacher out; every later iteration rolls the student
out (teacher actions mixed in with probability ``0.5^(i+1)``), labels the visited states with
the teacher and retrains on the aggregate (the most recent ``--max-samples``). Each iteration
is evaluated on its own seeds: completion rate, gates passed, lap time (planner + LESO: 14.96 s).

    python studies/race_dagger.py [--iterations 20] [--look 3] [--envs 32] [--seed 0]
        [--out outputs/studies/race_dagger] [--overwrite]

Writes ``metrics.json`` (one row per iteration, with wall time) and ``policy.pt``
(weights + observation normalisation) atomically after every iteration; an earlier run's are
replaced only with ``--overwrite``.
"""

from __future__ import annotations

import io
import json
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

import quadrace_env  # noqa: F401
from controllers.tracking import LESOController
from planners.cache import cached_plan
from planners.planner import PlanOptions
from quadrace_env.cli import ArgumentParser, at_least, output_dir_for, report_errors
from quadrace_env.dynamics import QuadState
from quadrace_env.io import atomic_write_bytes, atomic_write_json

#: what the study writes in --out (each replaced atomically after every iteration)
OUTPUTS = ("metrics.json", "policy.pt")


class Teacher:
    """LESO tracking the planned reference at the nearest path point plus a lookahead."""

    def __init__(self, core, course: str, look: int, dt: float):
        self.core, self.look, self.dt = core, look, dt
        ref = cached_plan(course, PlanOptions())
        self.n_ref = int(np.floor(ref.duration / dt + 1e-9))
        t = np.arange(self.n_ref + 1) * dt
        self.points, self.mids = ref.evaluate(t), ref.evaluate(t + 0.5 * dt)
        self.ctrl = LESOController(core.vehicle)
        self.k = np.zeros(core.num, dtype=int)

    def reset(self, mask=None) -> None:
        self.ctrl.reset(self.core.sim.state, mask)
        if mask is None:
            self.k[:] = 0
        else:
            self.k[mask] = 0

    def label(self):
        """``(state, point, thrusts)`` the teacher would command now."""
        pos = self.core.sim.y[:, 0:3]
        for i in range(len(pos)):
            lo = self.k[i]
            hi = min(lo + 60, self.n_ref)
            d = np.linalg.norm(self.points.pos[lo:hi + 1] - pos[i], axis=1)
            self.k[i] = lo + int(np.argmin(d))
        k = np.minimum(self.k + self.look, self.n_ref)
        s = QuadState(*(np.array(a) for a in self.core.sim.state))
        p = type(self.points)(*(a[k] for a in self.points))
        m = type(self.mids)(*(a[k] for a in self.mids))
        out = self.ctrl.mix(self.ctrl.request(s, p, self.dt, feedforward=m).wrench)
        return s, p, out.thrusts

    def update(self, s, p) -> None:
        self.ctrl.update(s, p, self.core.last_thrusts, self.dt)


def main(argv: list[str] | None = None) -> dict:
    """Run the experiment (see the module docstring)."""
    ap = ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--iterations", type=at_least(1), default=20)
    ap.add_argument("--look", type=at_least(0), default=3)
    ap.add_argument("--envs", type=at_least(1), default=32)
    ap.add_argument("--seed", type=at_least(0), default=0)
    ap.add_argument("--course", default="thesis-8.1")
    ap.add_argument("--max-samples", type=at_least(1), default=600_000)
    ap.add_argument("--out", type=output_dir_for(*OUTPUTS),
                    default=Path("outputs/studies/race_dagger"),
                    help="output folder: " + ", ".join(OUTPUTS))
    ap.add_argument("--overwrite", action="store_true",
                    help="replace the outputs of an earlier run in --out")
    args = ap.parse_args(argv)
    earlier = [f for f in OUTPUTS if (args.out / f).exists()]
    if earlier and not args.overwrite:  # another run's policy, before the minutes of work
        raise ValueError(f"{args.out} holds an earlier run ({', '.join(earlier)}); pass "
                         "--overwrite to replace it, or choose another --out")
    torch.manual_seed(args.seed)
    n, dt, horizon = args.envs, 0.01, 2000
    env = gym.make_vec("quadrace/Race-v0", num_envs=n, vectorization_mode="vector_entry_point",
                       course=args.course, start_noise=0.1, episode_seconds=20.0)
    core = env.core
    teacher = Teacher(core, args.course, args.look, dt)
    net = torch.nn.Sequential(torch.nn.Linear(37, 256), torch.nn.Tanh(), torch.nn.Linear(256, 256),
                              torch.nn.Tanh(), torch.nn.Linear(256, 4))
    norm = {"mu": np.zeros(37), "sd": np.ones(37)}
    rng = np.random.default_rng(args.seed)

    def student(obs):
        with torch.no_grad():
            x = torch.as_tensor((obs - norm["mu"]) / norm["sd"], dtype=torch.float32)
            return np.clip(net(x).numpy(), -1.0, 1.0)

    def rollout(beta: float, seed: int):
        obs, _ = env.reset(seed=seed)
        teacher.reset()
        xs, ys = [], []
        for _ in range(horizon):
            s, p, thr = teacher.label()
            a_t = np.clip(thr / 6.0 - 1.0, -1.0, 1.0).astype(np.float32)
            xs.append(obs.copy())
            ys.append(a_t)
            use = rng.random((n, 1)) < beta
            a = a_t if beta >= 1.0 else np.where(use, a_t, student(obs))
            obs, _, te, tr, _ = env.step(a.astype(np.float32))
            teacher.update(s, p)
            done = te | tr
            if done.any():
                teacher.reset(done)
        return np.concatenate(xs), np.concatenate(ys)

    def fit(x, y, epochs: int) -> float:
        norm["mu"], norm["sd"] = x.mean(0), x.std(0) + 1e-6
        opt = torch.optim.Adam(net.parameters(), lr=1e-3)
        xt = torch.as_tensor((x - norm["mu"]) / norm["sd"], dtype=torch.float32)
        yt = torch.as_tensor(y, dtype=torch.float32)
        loss = torch.tensor(0.0)
        for _ in range(epochs):
            perm = torch.randperm(len(xt))
            for i in range(0, len(xt), 2048):
                idx = perm[i:i + 2048]
                loss = ((net(xt[idx]) - yt[idx]) ** 2).mean()
                opt.zero_grad()
                loss.backward()
                opt.step()
        return float(loss.detach())

    def evaluate(seed: int) -> dict:
        obs, _ = env.reset(seed=seed)
        active = np.ones(n, dtype=bool)
        success, gates, lap = np.zeros(n), np.zeros(n), np.full(n, np.nan)
        for _ in range(horizon):
            obs, _, te, tr, info = env.step(student(obs).astype(np.float32))
            done = (te | tr) & active
            fin = info.get("final_info", {})
            for i in np.flatnonzero(done):
                success[i], gates[i] = fin["success"][i], fin["gates_passed"][i]
                if fin["success"][i]:
                    lap[i] = fin["time"][i]
            active &= ~(te | tr)
            if not active.any():
                break
        return {"completion_rate": float(success.mean()), "gates_passed_mean": float(gates.mean()),
                "lap_time_median": None if np.all(np.isnan(lap)) else float(np.nanmedian(lap))}

    out = args.out
    t0 = time.perf_counter()
    x, y = rollout(1.0, args.seed)
    rows = []
    for it in range(args.iterations):
        loss = fit(x, y, epochs=30 if it < 3 else 10)
        row = {"iteration": it, "samples": int(len(x)), "loss": loss,
               **evaluate(50_000 + it), "wall_s": round(time.perf_counter() - t0, 1)}
        rows.append(row)
        print(json.dumps(row), flush=True)
        atomic_write_json(out / "metrics.json", {"rows": rows,
                                                 "args": {**vars(args), "out": str(out)}})
        buf = io.BytesIO()
        torch.save({"state_dict": net.state_dict(), **norm}, buf)
        atomic_write_bytes(out / "policy.pt", buf.getvalue())
        xn, yn = rollout(0.5 ** (it + 1), args.seed + 100 + it)
        x, y = np.concatenate([x, xn])[-args.max_samples:], np.concatenate([y, yn])[-args.max_samples:]
    print(f"saved {out / 'metrics.json'} and {out / 'policy.pt'}")
    return {"rows": rows}


if __name__ == "__main__":
    raise SystemExit(report_errors("race_dagger", lambda: main() and 0))
