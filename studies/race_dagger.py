"""Racing policy by imitation (DAgger) of the planner + LESO on ``quadrace/Race-v0``.

An experiment, not part of the test suite: an MLP (256 x 256, tanh) maps Race-v0 observations
(37 numbers, relative to the next gates) to rotor-thrust actions. The teacher is
:class:`train.teacher.LesoPathTeacher`: the LESO controller following the planned minimum-time
reference of the course, made time-free for the student: it tracks the reference point
``--look`` control steps ahead of the path point nearest to the vehicle (searched on the leg
to the next gate at a start, then forward from the last one), so its action is a function of
the state rather than of the clock. The loop is
:func:`train.teacher.distill`, the one ``train fit`` runs for a ``[teacher]`` table: iteration 0
rolls the teacher out; every later iteration rolls the student out (its action mixed with the
teacher's, the teacher's share ``0.5^i``), labels the visited states with the teacher and
retrains on the aggregate (the most recent ``--max-samples``). Each iteration is evaluated on its
own seeds through :func:`train.episodes.run_episodes`: completion rate, gates passed, lap time.

Since it runs on :func:`~train.teacher.distill`, its DAgger differs from the earlier version of
this study, whose numbers therefore do not reproduce: the rollout action is a blend
``share * teacher + (1 - share) * student`` for every member, not a per-member Bernoulli choice
of who flies; the observations are normalised with ``VecNormalize`` statistics gathered in
round 0 (the teacher's states) only; and one Adam optimiser is kept across all rounds.

    python studies/race_dagger.py [--iterations 20] [--look 3] [--envs 32] [--seed 0]
        [--course thesis-8.1] [--max-samples 600000]
        [--out outputs/studies/race_dagger] [--overwrite]

Writes ``metrics.json`` (one row per iteration: the fit, the rollout it was fitted after, the
evaluation and the wall time) and ``policy.pt`` (``state_dict`` of the actor as a
``torch.nn.Sequential``, and the observation normalisation ``mu``, ``sd``, ``clip_obs``: the
action is ``net(clip((obs - mu) / sd, -clip_obs, clip_obs))`` clipped to [-1, 1]) atomically
after every iteration; an earlier run's are replaced only with ``--overwrite``.
"""

from __future__ import annotations

import io
import json
import time
from functools import partial
from pathlib import Path

import numpy as np
import torch

import quadrace_env  # noqa: F401
from quadrace_env.cli import ArgumentParser, at_least, output_dir_for, report_errors
from quadrace_env.io import atomic_write_bytes, atomic_write_json
from train.episodes import SB3Policy, run_episodes, summarise
from train.teacher import LesoPathTeacher, distill

#: what the study writes in --out (each replaced atomically after every iteration)
OUTPUTS = ("metrics.json", "policy.pt")
ENV = "quadrace/Race-v0"
#: the task (with --course): rotor-thrust actions, a noisy start, 20 s episodes
ENV_KWARGS = {"action_mode": "rotor_thrusts", "start_noise": 0.1, "episode_seconds": 20.0}
#: epochs of the fit after iteration i (entry i; the last one for the later iterations)
EPOCHS = (30, 30, 30, 10)
#: the first evaluation seed (iteration i: the num_envs seeds from EVAL_SEED + i * num_envs)
EVAL_SEED = 50_000


def _student(env_kwargs: dict, seed: int):
    """``(model, venv)``: the student as ``train fit`` makes one, an SB3 ``MlpPolicy``.

    So that :func:`distill` fits it and ``train.episodes`` evaluates it as any run's policy;
    PPO only holds the policy and ``VecNormalize`` the observation statistics (no RL step).
    """
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecNormalize

    from quadrace_env.envs.sb3 import make_sb3_vec_env

    venv = VecNormalize(make_sb3_vec_env(ENV, num_envs=1, seed=seed, **env_kwargs),
                        norm_reward=False)
    model = PPO("MlpPolicy", venv, seed=seed, device="cpu",
                policy_kwargs={"net_arch": [256, 256]})
    return model, venv


def _policy_bytes(model, venv) -> bytes:
    """``policy.pt``: the actor's weights and the observation normalisation (module docstring)."""
    policy = model.policy
    actor = torch.nn.Sequential(*policy.mlp_extractor.policy_net, policy.action_net)
    rms = venv.obs_rms
    buf = io.BytesIO()
    torch.save({"state_dict": actor.state_dict(),
                "mu": torch.as_tensor(rms.mean, dtype=torch.float32),
                "sd": torch.as_tensor(np.sqrt(rms.var + venv.epsilon), dtype=torch.float32),
                "clip_obs": float(venv.clip_obs)}, buf)
    return buf.getvalue()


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
    n, out = args.envs, args.out
    env_kwargs = {"course": args.course, **ENV_KWARGS}
    model, venv = _student(env_kwargs, args.seed)
    rows: list[dict] = []
    t0 = time.perf_counter()

    def record(it: int, fitted: dict) -> None:
        """Evaluate the policy fitted in iteration ``it``; write the outputs; print the row."""
        seeds = range(EVAL_SEED + it * n, EVAL_SEED + (it + 1) * n)
        ev = summarise(run_episodes(SB3Policy(model, venv), ENV, env_kwargs, seeds))
        lap = ev["lap_time"]
        row = {"iteration": it, "samples": fitted["samples"], "loss": fitted["mse"],
               "rollout": {k: fitted[k] for k in ("actor", "teacher_share", "completion_rate",
                                                  "crash_rate", "gates_passed_mean")},
               "completion_rate": ev["completion_rate"],
               "gates_passed_mean": ev["gates_passed_mean"],
               "lap_time_median": None if np.isnan(lap) else lap,
               "wall_s": round(time.perf_counter() - t0, 1)}
        rows.append(row)
        print(json.dumps(row), flush=True)
        atomic_write_json(out / "metrics.json", {"rows": rows,
                                                 "args": {**vars(args), "out": str(out)}})
        atomic_write_bytes(out / "policy.pt", _policy_bytes(model, venv))

    try:
        distill(model, venv, partial(LesoPathTeacher, look=args.look), env_id=ENV,
                env_kwargs=env_kwargs, num_envs=n, seed=args.seed, episodes=1, epochs=EPOCHS,
                noise=0.0, dagger_rounds=args.iterations - 1, dagger_mix=0.5, batch_size=2048,
                max_samples=args.max_samples, on_round=record, progress=False)
    finally:
        venv.close()
    print(f"saved {out / 'metrics.json'} and {out / 'policy.pt'}")
    return {"rows": rows}


if __name__ == "__main__":
    raise SystemExit(report_errors("race_dagger", lambda: main() and 0))
