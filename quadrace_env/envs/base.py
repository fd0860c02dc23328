"""The environments' core contract and their two thin Gymnasium shells.

Every environment is a *core* — a :class:`BatchedCore` that holds ``N`` members' state as
arrays and implements ``reset(mask, rngs, options)``, ``step(actions)`` and ``observe()`` for
all members at once — wrapped by one of two shells:

* :class:`BatchedEnv` (``gymnasium.Env``): a core with one member, seeded from
  ``self.np_random``;
* :class:`BatchedVectorEnv` (``gymnasium.vector.VectorEnv``): a core with ``num_envs`` members,
  member ``i`` seeded with ``seed + i`` (as :class:`gymnasium.vector.SyncVectorEnv` seeds its
  copies), same-step autoreset: a member that ends is reset inside ``step``; its last
  observation is in ``infos["final_obs"]`` and its last info in ``infos["final_info"]``
  (masks ``_final_obs`` / ``_final_info``).

So the physics exists once (:class:`~quadrace_env.batched_sim.BatchedSim`, on the kernels behind
:func:`quadrace_env.dynamics.step`), and member ``i`` of a vector environment equals a single
environment seeded ``seed + i``, step by step
(``tests/unit/quadrace_env/envs/test_envs.py``). The kwargs every
environment takes are checked once (:class:`CommonKwargs`, :mod:`.kwargs`); hostile actions,
states and observations stop in the shells (:mod:`.guard`). A single environment whose
episode ended raises :class:`ResetNeededError` on ``step`` until it is reset (a vector
environment resets its members itself).
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from quadrace_env.batched_sim import BatchedSim, substeps
from quadrace_env.course import Course
from quadrace_env.dynamics import QuadState
from quadrace_env.envs.disturbance import ENV_DISTURBANCES, make_env_disturbance
from quadrace_env.envs.guard import finite_actions, guarded_step, start_observation
from quadrace_env.envs.kwargs import (
    MAX_CONTROL_HZ,
    MAX_SIM_HZ,
    MAX_SUBSTEPS,
    RANDOMIZABLE,
    check_choice,
    check_kwargs,
    check_positive,
    check_range,
    load_env_course,
)
from quadrace_env.vehicle import LAYOUT_NAMES, load_vehicle

__all__ = ["BatchedCore", "BatchedEnv", "BatchedVectorEnv", "CommonKwargs", "ResetNeededError",
           "member_info", "member_infos", "masked_info"]

class ResetNeededError(gym.error.ResetNeeded, RuntimeError):
    """``step`` on a single environment whose episode ended (or that was never reset).

    Gymnasium's ``ResetNeeded`` (what its ``OrderEnforcing`` wrapper raises before the first
    reset) and a ``RuntimeError``, as the vector environment's step-before-reset error.
    """


class BatchedCore(ABC):
    """Interface of an environment core (see the module docstring).

    Info dicts hold ``(N, ...)`` arrays (nested dicts allowed); a key ``k`` may come with a
    boolean mask ``_k`` saying for which members it is defined (``lap_time`` only on success).

    Subclasses set ``observation_space``, ``action_space``, ``control_hz``,
    ``observation_layout`` (``(name, size)`` pairs, named in error messages) and implement
    :meth:`reset`, :meth:`step`, :meth:`observe`; ``render_state`` feeds the renderer. The
    shells step a core through :func:`guarded_step`, which ends non-finite members.
    """

    num: int
    observation_layout: tuple[tuple[str, int], ...]
    observation_space: gym.spaces.Box
    action_space: gym.spaces.Box
    control_hz: float
    course: Course

    @abstractmethod
    def reset(self, mask: np.ndarray, rngs: Sequence[np.random.Generator],
              options: dict | None) -> dict:
        """Reset members ``mask``; returns their info arrays (``(N, ...)``)."""

    @abstractmethod
    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
        """Advance every member: ``reward, terminated, truncated, info`` (``(N, ...)`` arrays)."""

    @abstractmethod
    def observe(self) -> np.ndarray:
        """``(N, obs_dim)`` float32 observations."""

    def observe_members(self, members: np.ndarray) -> np.ndarray:
        """``(K, obs_dim)`` observations of members ``members`` (``(K,)`` indices) only.

        The start observations after an autoreset, so that a reset costs what is reset; the
        cores compute just those rows (this default slices the whole batch's).
        """
        return self.observe()[members]


def member_info(info: dict, i: int) -> dict:
    """Member ``i``'s info; a key with its own mask ``_key`` is left out where it is false."""
    out = {}
    for k, v in info.items():
        if k.startswith("_"):
            continue
        if ("_" + k) in info and not info["_" + k][i]:
            continue
        if isinstance(v, dict):
            out[k] = member_info(v, i)
        else:
            x = v[i]
            out[k] = x.item() if isinstance(x, np.generic) else x
    return out


def member_infos(info: dict, n: int) -> list[dict]:
    """``[member_info(info, i) for i in range(n)]``, built a column at a time.

    What SB3's adapter pays every step for every env: one ``tolist`` per key and one
    ``dict(zip(...))`` per member, instead of a Python loop over keys for each member.
    """
    keys, cols, masks = [], [], []
    for k, v in info.items():
        if k.startswith("_"):
            continue
        keys.append(k)
        if isinstance(v, dict):
            cols.append(member_infos(v, n))
        elif isinstance(v, np.ndarray) and v.ndim == 1:
            cols.append(v.tolist())  # Python scalars, as ``member_info``'s ``.item()``
        else:
            cols.append(list(v))  # rows of an (N, ...) array: views, as ``v[i]``
        masks.append(info.get("_" + k))
    rows = [dict(zip(keys, r, strict=True)) for r in zip(*cols, strict=True)] if keys else [
        {} for _ in range(n)]
    for k, m in zip(keys, masks, strict=True):
        if m is not None:
            for i in np.flatnonzero(~np.asarray(m, dtype=bool)):
                del rows[i][k]
    return rows


def masked_info(info: dict, mask: np.ndarray) -> dict:
    """Gymnasium's vector info layout: ``key`` arrays with ``_key`` masks (own masks kept)."""
    out = {}
    for k, v in info.items():
        if k.startswith("_"):
            continue
        out[k] = masked_info(v, mask) if isinstance(v, dict) else v
        own = info.get("_" + k)
        out["_" + k] = mask if own is None else (mask & own)
    return out


class CommonKwargs:
    """Validation of the kwargs every environment takes (see the environments' docstrings)."""

    def __init__(self, *, course, layout, disturbance, wind_speed, disturbance_kwargs,
                 control_hz, sim_hz, domain_randomization, render_mode, render_modes,
                 course_kwargs=None, course_seeds=None):
        from quadrace_env.procedural import RANDOM, check_course_seeds, make_random_course

        self.random_course = isinstance(course, str) and course == RANDOM
        if not self.random_course and (course_kwargs is not None or course_seeds is not None):
            raise ValueError("course_kwargs and course_seeds apply to course='random' only (got "
                             f"course={getattr(course, 'name', course)!r}); drop them or pass "
                             "course='random'")
        self.course_kwargs = dict(course_kwargs or {})
        self.course_seeds = check_course_seeds(course_seeds)
        if self.random_course:  # the first seed's course: checks course_kwargs now
            course = make_random_course(self.course_seeds[0], self.course_kwargs)
        self.course = load_env_course(course)
        check_choice("layout", layout, LAYOUT_NAMES)
        self.layout = layout
        self.vehicle = load_vehicle(layout)
        self.control_hz = check_positive("control_hz", control_hz)
        self.sim_hz = check_positive("sim_hz", sim_hz)
        for key, value, most in (("control_hz", self.control_hz, MAX_CONTROL_HZ),
                                 ("sim_hz", self.sim_hz, MAX_SIM_HZ)):
            if value > most:
                raise ValueError(f"{key}={value:g} Hz is above MAX_{key[:-3].upper()}_HZ = "
                                 f"{most:g} Hz (quadrace_env.envs.kwargs); give a lower rate")
        with np.errstate(over="ignore"):
            ratio = np.float64(self.sim_hz) / self.control_hz  # inf for a subnormal control_hz
        if ratio > MAX_SUBSTEPS + 0.5:
            raise ValueError(f"sim_hz / control_hz = {ratio:g} physics steps per control step is "
                             f"above MAX_SUBSTEPS = {MAX_SUBSTEPS} (quadrace_env.envs.kwargs); "
                             "raise control_hz or lower sim_hz")
        substeps(self.sim_hz, self.control_hz)
        rnd = dict(domain_randomization or {})
        for key in rnd:
            check_choice("domain_randomization key", key, RANDOMIZABLE)
        self.randomization = {k: check_range(f"domain_randomization[{k!r}]", v,
                                             zero_low=k == "wind_speed")
                              for k, v in rnd.items()}
        self.wind_speed = check_positive("wind_speed", wind_speed)
        if "wind_speed" in self.randomization and disturbance != "wind":
            raise ValueError("domain_randomization['wind_speed'] needs disturbance='wind'")
        self.disturbance_name = check_choice("disturbance", disturbance, ENV_DISTURBANCES)
        self.disturbance_kwargs = dict(disturbance_kwargs or {})
        if render_mode is not None:
            check_choice("render_mode", render_mode, render_modes)
        self.render_mode = render_mode

    def make_sim(self, num: int) -> BatchedSim:
        """The simulator of ``num`` members with these kwargs' vehicle, rates and disturbance."""
        dist = make_env_disturbance(self.disturbance_name, wind_speed=self.wind_speed,
                                    speed_range=self.randomization.get("wind_speed"),
                                    params=self.disturbance_kwargs)
        return BatchedSim(num, vehicle=self.vehicle, disturbance=dist,
                          control_hz=self.control_hz, sim_hz=self.sim_hz,
                          randomization={k: v for k, v in self.randomization.items()
                                         if k in ("mass", "thrust_max")})


def _render(env):
    """Draw member 0 of ``env.core`` with the renderer made on first use (shared by both shells)."""
    if env.render_mode is None:
        gym.logger.warn("render() called without a render_mode; pass render_mode="
                        f"{' or '.join(repr(m) for m in env.metadata['render_modes'])} to the "
                        "constructor")
        return None
    if env._renderer is None:
        from quadrace_env.envs.render import EnvRenderer

        env._renderer = EnvRenderer(env.core, mode=env.render_mode)
    return env._renderer.draw()


def _close_renderer(env) -> None:
    if env._renderer is not None:
        env._renderer.close()
        env._renderer = None


class BatchedEnv(gym.Env):
    """A single environment: the core with one member (see the module docstring).

    Gymnasium's convention, enforced: ``step`` after the episode terminated or was truncated
    (or before the first ``reset``) raises :class:`ResetNeededError` instead of simulating on.
    """

    core_class: type[BatchedCore]
    metadata: dict[str, Any] = {"render_modes": ["human", "rgb_array"], "render_fps": 25}

    def __init__(self, render_mode: str | None = None, **kwargs):
        check_kwargs(type(self), kwargs)
        self.core = self.core_class(1, render_mode=render_mode,
                                    render_modes=self.metadata["render_modes"], **kwargs)
        self.observation_space = self.core.observation_space
        self.action_space = self.core.action_space
        self.render_mode = render_mode
        self.metadata = dict(self.metadata, render_fps=int(round(min(self.core.control_hz, 50))))
        self._renderer = None
        self._ended: str | None = "the environment was never reset"  # why step() must wait

    @property
    def state(self) -> QuadState:
        """The vehicle's true state (arrays without a batch axis)."""
        return self.core.sim.state.index(0).copy()

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start a new episode (see the class docstring's Starting State)."""
        super().reset(seed=seed)
        info = self.core.reset(np.ones(1, dtype=bool), [self.np_random], options)
        obs = start_observation(self.core, np.ones(1, dtype=bool))
        self._ended = None
        if self._renderer is not None:
            self._renderer.clear()
        return obs[0], member_info(info, 0)

    def step(self, action):
        """Advance one control period.

        Raises:
            ResetNeededError: the episode has ended (or ``reset`` was never called).
            ValueError: the action is not finite, has the wrong shape or is outside [-1, 1].
        """
        if self._ended is not None:
            raise ResetNeededError(f"{type(self).__name__}.step(): {self._ended}; call reset() "
                                   "before stepping again (Gymnasium's convention; a vector "
                                   "environment resets its members itself)")
        a = finite_actions(action, self.action_space.shape)
        obs, reward, terminated, truncated, info = guarded_step(self.core, a[None])
        if terminated[0] or truncated[0]:
            how = "terminated" if terminated[0] else "was truncated"
            self._ended = f"the episode {how} at step {int(self.core.sim.steps[0])}"
        if self.render_mode == "human":
            self.render()
        return (obs[0], float(reward[0]), bool(terminated[0]), bool(truncated[0]),
                member_info(info, 0))

    def render(self):
        """``rgb_array``: an ``(H, W, 3)`` uint8 frame; ``human``: draw in a window."""
        return _render(self)

    def close(self):
        """Close the render window, if any."""
        _close_renderer(self)


class BatchedVectorEnv(VectorEnv):
    """``num_envs`` members in one core, same-step autoreset (see the module docstring)."""

    core_class: type[BatchedCore]
    metadata: dict[str, Any] = {"render_modes": ["rgb_array"], "render_fps": 25,
                                "autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(self, num_envs: int = 1, *, render_mode: str | None = None,
                 max_episode_steps: int | None = None, **kwargs):
        if int(num_envs) != num_envs or num_envs < 1:
            raise ValueError(f"num_envs must be an integer >= 1 (got {num_envs!r})")
        check_kwargs(type(self), kwargs, ("num_envs",))
        self.num_envs = int(num_envs)
        self.core = self.core_class(self.num_envs, render_mode=render_mode,
                                    render_modes=self.metadata["render_modes"],
                                    max_episode_steps=max_episode_steps, **kwargs)
        self.single_observation_space = self.core.observation_space
        self.single_action_space = self.core.action_space
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.render_mode = render_mode
        self.metadata = dict(self.metadata, render_fps=int(round(min(self.core.control_hz, 50))))
        self._rngs: list[np.random.Generator] | None = None
        self._renderer = None

    def _member_rngs(self, seed) -> list[np.random.Generator]:
        if seed is None:
            if self._rngs is not None:
                return self._rngs
            return [seeding.np_random(None)[0] for _ in range(self.num_envs)]
        if isinstance(seed, int | np.integer):
            seeds = [int(seed) + i for i in range(self.num_envs)]
        else:
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(f"seed list has {len(seeds)} entries for {self.num_envs} envs")
        return [seeding.np_random(s)[0] for s in seeds]

    def reset(self, *, seed: int | Sequence[int] | None = None, options: dict | None = None):
        """Reset every member; member ``i`` is seeded ``seed + i`` (or ``seed[i]``)."""
        super().reset(seed=seed if isinstance(seed, int | None) else None)
        self._rngs = self._member_rngs(seed)
        mask = np.ones(self.num_envs, dtype=bool)
        info = self.core.reset(mask, self._rngs, options)
        return start_observation(self.core, mask), masked_info(info, mask)

    def step(self, actions):
        """Advance every member; members that end are reset in the same call."""
        if self._rngs is None:
            raise RuntimeError("call reset() before step()")
        a = finite_actions(actions, self.action_space.shape, batched=True)
        obs, reward, terminated, truncated, info = guarded_step(self.core, a)
        done = terminated | truncated
        every = np.ones(self.num_envs, dtype=bool)
        infos = masked_info(info, every)
        if done.any():
            infos["final_obs"] = np.where(done[:, None], obs, obs.dtype.type(0))
            infos["_final_obs"] = done
            infos["final_info"] = masked_info(info, done)
            infos["_final_info"] = done
            reset_info = self.core.reset(done, self._rngs, None)
            obs = start_observation(self.core, done, obs)
            for k, v in reset_info.items():
                if not isinstance(v, dict):
                    infos[k] = np.where(done, v, info[k]) if k in info else v
        return obs, reward, terminated, truncated, infos

    def render(self):
        """An ``(H, W, 3)`` frame of member 0."""
        return _render(self)

    def close_extras(self, **kwargs):
        """Close the renderer."""
        _close_renderer(self)
