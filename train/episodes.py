"""Run one episode per seed in the native vector environment and collect per-episode metrics.

Every evaluation — the held-out checks during training, ``python -m train evaluate`` and the
baselines (SE(3), LESO with a zero residual) — goes through :func:`run_episodes`, so all of them
see the same seeds, hence the same disturbance realisations and starts.

Policies are callables ``obs (N, obs_dim) -> actions (N, 4)``: :class:`ZeroPolicy` (the base
controller alone) and :class:`SB3Policy` (a trained model, with its ``VecNormalize`` statistics).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import gymnasium as gym
import numpy as np

import quadrace_env  # noqa: F401  (registers the ids)

__all__ = ["ZeroPolicy", "SB3Policy", "run_episodes", "summarise", "METRICS"]

#: per-episode metrics (Track-v0 and Race-v0 share the names; NaN where one does not apply)
METRICS = ("rms_pos_error", "max_pos_error", "gates_passed", "crashed", "success", "lap_time",
           "episode_reward")


class ZeroPolicy:
    """Zero action: in ``Track-v0`` the base controller alone."""

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """Zeros of shape ``(N, 4)``."""
        return np.zeros((obs.shape[0], 4), dtype=np.float32)


class SB3Policy:
    """A stable-baselines3 model's deterministic action, observations normalised as in training.

    Args:
        model: an SB3 algorithm (``predict``).
        vecnormalize: the training ``VecNormalize`` wrapper (its statistics), or None.
    """

    def __init__(self, model, vecnormalize=None):
        self.model = model
        self.vecnormalize = vecnormalize

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """Deterministic, clipped actions."""
        if self.vecnormalize is not None:
            obs = self.vecnormalize.normalize_obs(obs)
        act, _ = self.model.predict(obs, deterministic=True)
        return np.clip(np.asarray(act, dtype=np.float32), -1.0, 1.0)


def run_episodes(policy: Callable[[np.ndarray], np.ndarray], env_id: str, env_kwargs: dict,
                 seeds: Sequence[int], *, options: dict | None = None) -> dict[str, np.ndarray]:
    """One episode per seed (member ``i`` seeded ``seeds[i]``); ``{metric: (len(seeds),)}``.

    ``options``: the first reset's options (e.g. ``{"course_seed": [...]}``, one per seed).
    """
    seeds = [int(s) for s in seeds]
    n = len(seeds)
    venv = gym.make_vec(env_id, num_envs=n, vectorization_mode="vector_entry_point",
                        **env_kwargs)
    obs, _ = venv.reset(seed=seeds, options=options)
    active = np.ones(n, dtype=bool)
    sq_err = np.zeros(n)
    max_err = np.zeros(n)
    steps = np.zeros(n)
    total = np.zeros(n)
    out = {k: np.full(n, np.nan) for k in METRICS}
    while active.any():
        obs, reward, terminated, truncated, info = venv.step(policy(obs))
        total[active] += reward[active]
        steps[active] += 1
        if "position_error" in info:
            e = np.where(active, info["position_error"], 0.0)
            sq_err += e**2
            max_err = np.maximum(max_err, e)
        done = (terminated | truncated) & active
        if done.any():
            fin = info["final_info"]
            for i in np.flatnonzero(done):
                out["gates_passed"][i] = fin["gates_passed"][i]
                out["success"][i] = float(fin["success"][i])
                out["crashed"][i] = float(terminated[i] and not fin["success"][i])
                if fin.get("_lap_time", np.zeros(n, bool))[i]:
                    out["lap_time"][i] = fin["lap_time"][i]
                elif fin["success"][i]:
                    out["lap_time"][i] = fin["time"][i]
            active &= ~done
    out["episode_reward"] = total
    if env_id.startswith("quadrace/Track"):
        out["rms_pos_error"] = np.sqrt(sq_err / np.maximum(steps, 1))
        out["max_pos_error"] = max_err
    venv.close()
    return out


def summarise(per_episode: dict[str, np.ndarray]) -> dict:
    """Medians, quartiles and the per-episode values (lists) of each metric."""
    out = {}
    for k, v in per_episode.items():
        v = np.asarray(v, dtype=float)
        finite = v[np.isfinite(v)]
        q = np.percentile(finite, [25, 50, 75]) if finite.size else [np.nan] * 3
        out[k] = float(q[1])
        out[f"{k}_iqr"] = [float(q[0]), float(q[2])]
        out[f"{k}_episodes"] = [None if not np.isfinite(x) else float(x) for x in v]
    out["crash_rate"] = float(np.nanmean(per_episode["crashed"]))
    out["completion_rate"] = float(np.nanmean(per_episode["success"]))
    out["gates_passed_mean"] = float(np.nanmean(per_episode["gates_passed"]))
    return out
