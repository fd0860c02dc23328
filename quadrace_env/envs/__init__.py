"""Gymnasium environments: ``quadrace/Race-v0`` and ``quadrace/Track-v0``.

Registered on ``import quadrace_env`` (string entry points, so nothing heavy is imported until
an environment is made)::

    import gymnasium as gym
    import quadrace_env  # noqa: F401  (registers the ids)

    env = gym.make("quadrace/Race-v0", layout="cross")
    venv = gym.make_vec("quadrace/Track-v0", num_envs=64, disturbance="wind")

Both ids have a native batched ``vector_entry_point`` (one batched core, no per-copy Python
loop); :mod:`quadrace_env.envs.sb3` adapts it to stable-baselines3's ``VecEnv``.
"""

from quadrace_env.registration import ENV_IDS, register_envs

__all__ = ["ENV_IDS", "register_envs"]
