"""stable-baselines3 ``VecEnv`` view of the native batched vector environments.

SB3 cannot consume ``gymnasium.vector.VectorEnv`` directly: it wants ``reset() -> obs``,
``step_wait() -> (obs, rewards, dones, infos)`` with one info dict per env, the last
observation of an ended episode in ``infos[i]["terminal_observation"]`` and
``infos[i]["TimeLimit.truncated"]``. :class:`SB3VecEnv` translates the same-step autoreset of
:class:`~quadrace_env.envs.base.BatchedVectorEnv` into that contract without stepping anything
twice; ``tests/unit/quadrace_env/envs/test_envs.py`` checks it step by step against SB3's
``DummyVecEnv`` over the single environments.

This module imports stable-baselines3 (the training layer's dependency), so nothing in the
environments imports it; use::

    from quadrace_env.envs.sb3 import make_sb3_vec_env
    venv = make_sb3_vec_env("quadrace/Track-v0", num_envs=16, seed=0, disturbance="wind")
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env import VecEnv

from quadrace_env.envs.base import BatchedVectorEnv, member_info, member_infos

__all__ = ["SB3VecEnv", "make_sb3_vec_env"]

#: the vector env's keys for ended episodes, which SB3's contract carries otherwise
_FINAL = ("final_obs", "_final_obs", "final_info", "_final_info")


class SB3VecEnv(VecEnv):
    """Adapter of a :class:`BatchedVectorEnv` to SB3's ``VecEnv`` (see module docstring)."""

    def __init__(self, venv: BatchedVectorEnv):
        if not isinstance(venv, BatchedVectorEnv):
            raise TypeError("SB3VecEnv wraps a quadrace BatchedVectorEnv (gym.make_vec(..., "
                            f"vectorization_mode='vector_entry_point')), got {type(venv).__name__}")
        self.venv = venv
        self.render_mode = venv.render_mode
        super().__init__(venv.num_envs, venv.single_observation_space, venv.single_action_space)
        self._actions: np.ndarray | None = None

    def reset(self):
        """Reset every env (with the seeds / options set by ``seed`` / ``set_options``)."""
        seeds = None if all(s is None for s in self._seeds) else [
            s if s is not None else int(np.random.SeedSequence().generate_state(1)[0])
            for s in self._seeds]
        options = self._options[0] if self._options and self._options[0] else None
        obs, info = self.venv.reset(seed=seeds, options=options)
        self.reset_infos = [member_info(info, i) for i in range(self.num_envs)]
        self._reset_seeds()
        self._reset_options()
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        """Store the actions for :meth:`step_wait`."""
        self._actions = np.asarray(actions)

    def step_wait(self):
        """Step every env; ended episodes are reset in the same call (SB3's convention)."""
        obs, reward, terminated, truncated, infos = self.venv.step(self._actions)
        dones = terminated | truncated
        final_info = infos.get("final_info")
        out = member_infos({k: v for k, v in infos.items()
                            if k not in _FINAL}, self.num_envs)
        for i in np.flatnonzero(dones):  # an ended episode's info is its last step's
            if final_info is not None:
                out[i] = member_info(final_info, i)
            out[i]["terminal_observation"] = infos["final_obs"][i]
        for d, t in zip(out, (truncated & ~terminated).tolist(), strict=True):
            d["TimeLimit.truncated"] = t
        return obs, reward.astype(np.float32), dones, out

    def close(self) -> None:
        """Close the vector environment."""
        self.venv.close()

    def get_images(self):
        """Member 0's frame (the native vector env renders one member)."""
        return [self.venv.render()]

    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        """The vector environment's attribute, once per selected index."""
        return [getattr(self.venv, attr_name) for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        """Set an attribute of the (shared) vector environment."""
        setattr(self.venv, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs):
        """Call a method of the vector environment once."""
        return [getattr(self.venv, method_name)(*method_args, **method_kwargs)]

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices=None) -> list[bool]:
        """No member is wrapped (one batched core)."""
        return [False for _ in self._get_indices(indices)]


def make_sb3_vec_env(env_id: str, num_envs: int = 1, *, seed: int | None = None,
                     **kwargs) -> SB3VecEnv:
    """The native vector env of ``env_id`` as an SB3 ``VecEnv``.

    It is ``gym.make_vec(env_id, num_envs, vectorization_mode="vector_entry_point", **kwargs)``,
    seeded ``seed + i`` on its first reset.
    """
    venv = gym.make_vec(env_id, num_envs=num_envs, vectorization_mode="vector_entry_point",
                        **kwargs)
    out = SB3VecEnv(venv)
    if seed is not None:
        out.seed(seed)
    return out
