"""The shared machinery of the environments: batched simulation core and the Gymnasium shells.

Every environment is a *core* — a class that holds ``N`` members' state as arrays and
implements ``reset(mask, rngs, options)``, ``step(actions)`` and ``observe()`` for all members
at once — wrapped by one of two thin shells:

* :class:`BatchedEnv` (``gymnasium.Env``): a core with one member, seeded from
  ``self.np_random``;
* :class:`BatchedVectorEnv` (``gymnasium.vector.VectorEnv``): a core with ``num_envs`` members,
  member ``i`` seeded with ``seed + i`` (as :class:`gymnasium.vector.SyncVectorEnv` seeds its
  copies), same-step autoreset: a member that ends is reset inside ``step``; its last
  observation is in ``infos["final_obs"]`` and its last info in ``infos["final_info"]``
  (masks ``_final_obs`` / ``_final_info``).

So the physics exists once (:mod:`quadrace_env.integrator`, the kernel behind
:func:`quadrace_env.dynamics.step`), and member ``i`` of a vector environment equals a single
environment seeded ``seed + i``, step by step (``tests/test_envs.py``).

:class:`BatchedSim` is the physical part of a core: packed states ``(N, STATE_SIZE)``
(:mod:`quadrace_env.state`), per-member mass and thrust limit (domain randomisation),
per-member episode clocks and the disturbance, advanced
``sim_hz / control_hz`` RK4 steps per control step with the disturbance re-evaluated at every
step (as :func:`quadrace_env.simulate.simulate` does).

Hostile values stop at the shells, in one place for both tasks: a course that is not finite or
reaches beyond :data:`MAX_COURSE_EXTENT` is refused when the environment is built, and after
every step a member whose state, observation or reward is not finite (or whose rotor command
or disturbance was not), or whose observation left the observation space, is terminated with
``info["error"]`` naming the cause (:func:`guarded_step`), so no NaN or out-of-space
observation leaves an environment and no such episode runs on. Kwargs of the wrong type are
refused naming the kwarg (:class:`EnvKwargError`), and so are rates, distances and speeds past
the bounds stated here and in the environments' docstrings (:data:`MAX_SIM_HZ`, ...).
A single environment whose episode ended raises :class:`ResetNeededError` on ``step`` until it
is reset (a vector environment resets its members itself).
"""

from __future__ import annotations

import inspect
import numbers
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space
from numba import njit

from quadrace_env.course import Course, CourseError, load_course
from quadrace_env.disturbances import BankedWind, NoDisturbance, Sinusoid, SquareWave
from quadrace_env.dynamics import QuadState, pack_state, saturate, unpack_state
from quadrace_env.integrator import MAX_POSITION, rk4_drag_steps, rk4_step
from quadrace_env.simulate import substeps
from quadrace_env.state import OMEGA, POS, ROT, ROTOR, STATE_SIZE, VEL
from quadrace_env.vehicle import LAYOUT_NAMES, Vehicle, load_vehicle

__all__ = [
    "ENV_DISTURBANCES",
    "MAX_COURSE_EXTENT",
    "MAX_CONTROL_HZ",
    "MAX_SIM_HZ",
    "MAX_SUBSTEPS",
    "RANDOMIZABLE",
    "BatchedSim",
    "BatchedCore",
    "BatchedEnv",
    "BatchedVectorEnv",
    "EnvKwargError",
    "ResetNeededError",
    "check_choice",
    "check_course_extent",
    "check_distance",
    "guarded_step",
    "episode_steps",
    "make_env_disturbance",
]

#: the ``disturbance`` kwarg's values
ENV_DISTURBANCES = ("none", "square", "sine", "wind")
#: the keys of the ``domain_randomization`` kwarg
RANDOMIZABLE = ("mass", "thrust_max", "wind_speed")
#: how far (m, along any NED axis from the origin) an environment's course may reach: its start,
#: finish, gate rims and obstacles. A tenth of the simulator's divergence bound
#: (:data:`quadrace_env.integrator.MAX_POSITION`, 1e4 m), so that every vector between course
#: points, or from a vehicle inside the course box to a gate, lies inside the observation
#: bounds (1e4 m) and a vehicle far off the course leaves the box before it diverges.
MAX_COURSE_EXTENT = MAX_POSITION / 10
#: highest physics rate ``sim_hz``, Hz (200 times the default 500 Hz)
MAX_SIM_HZ = 1e5
#: highest control rate ``control_hz``, Hz (100 times the default): Track-v0 tabulates its
#: reference at every control instant
MAX_CONTROL_HZ = 1e4
#: most physics steps per control step (``sim_hz / control_hz``; default 5): with the rates
#: above, the bound on one ``step``'s work, so that no pair of rates makes it run for hours
MAX_SUBSTEPS = 1000
#: names of the packed state's fields (:mod:`quadrace_env.state`), for error messages
_STATE_FIELDS = (("position", POS), ("velocity", VEL), ("attitude", ROT),
                 ("body_rates", OMEGA), ("rotor_thrusts", ROTOR))


class ResetNeededError(gym.error.ResetNeeded, RuntimeError):
    """``step`` on a single environment whose episode ended (or that was never reset).

    Gymnasium's ``ResetNeeded`` (what its ``OrderEnforcing`` wrapper raises before the first
    reset) and a ``RuntimeError``, as the vector environment's step-before-reset error.
    """


class EnvKwargError(TypeError, ValueError):
    """An unknown environment kwarg (the message lists the allowed ones), or one of the wrong type.

    A ``TypeError``, as Python's own unexpected-keyword error, and a ``ValueError``, as the
    environments' other bad-kwarg errors (which the command lines report).
    """


def core_kwargs(core_class: type) -> tuple[str, ...]:
    """The kwargs a core takes from the environment's caller (its keyword-only parameters)."""
    params = inspect.signature(core_class.__init__).parameters.values()
    return tuple(p.name for p in params if p.kind is p.KEYWORD_ONLY and p.name != "render_modes")


def _is_real(v: Any) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, bool | np.bool_)


def _is_integer(v: Any) -> bool:
    return isinstance(v, numbers.Integral) and not isinstance(v, bool | np.bool_)


#: the checks of a core's annotated kwargs, by annotation: (test, what to give)
_KWARG_TYPES: dict[str, tuple[Callable[[Any], bool], str]] = {
    "float": (_is_real, "a number"),
    "int": (_is_integer, "an integer"),
    "bool": (lambda v: isinstance(v, bool | np.bool_), "True or False"),
    "str": (lambda v: isinstance(v, str), "a string"),
    "dict": (lambda v: isinstance(v, Mapping), "a table (dict)"),
}


def _check_kwargs(env_class: type, kwargs: dict, extra: tuple[str, ...] = ()) -> None:
    """Refuse unknown kwargs of ``env_class`` and kwargs of the wrong type (``EnvKwargError``).

    The message of an unknown kwarg lists the allowed ones. A kwarg the core annotates as
    ``float``, ``int``, ``bool``, ``str`` or ``dict`` (``| None`` allowed) must be one: a
    string, a list or ``True`` where a number is due names the kwarg here, instead of a
    ``float()`` error without it (or a silent ``True == 1``).
    """
    allowed = core_kwargs(env_class.core_class) + extra
    unknown = sorted(set(kwargs) - set(allowed))
    if unknown:
        raise EnvKwargError(f"{env_class.__name__}: unknown kwarg(s) {unknown}; allowed: "
                            f"{', '.join(sorted(allowed))}")
    params = inspect.signature(env_class.core_class.__init__).parameters
    for key, value in kwargs.items():
        if key not in params:
            continue
        note = params[key].annotation
        note = note if isinstance(note, str) else getattr(note, "__name__", "")
        kinds = [k.strip() for k in note.split("|")]
        if value is None and "None" in kinds:
            continue
        checks = [_KWARG_TYPES[k] for k in kinds if k in _KWARG_TYPES]
        if checks and not any(test(value) for test, _ in checks):
            want = " or ".join([w for _, w in checks] + (["None"] if "None" in kinds else []))
            raise EnvKwargError(f"{env_class.__name__}: {key} must be {want} (got "
                                f"{type(value).__name__} {value!r:.60})")


def episode_steps(max_episode_steps: int | None, episode_seconds: float | None,
                  control_hz: float) -> int:
    """Control steps before truncation: ``max_episode_steps``, else ``episode_seconds`` s.

    Raises:
        ValueError: naming the kwarg that was given: ``max_episode_steps`` < 1, or
            ``episode_seconds`` not positive or shorter than one control period.
    """
    if max_episode_steps is not None:
        if int(max_episode_steps) != max_episode_steps or max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be an integer >= 1 (got "
                             f"{max_episode_steps!r})")
        return int(max_episode_steps)
    seconds = check_positive("episode_seconds", episode_seconds)
    steps = int(round(seconds * control_hz))
    if steps < 1:
        raise ValueError(f"episode_seconds={episode_seconds!r} s is shorter than one control "
                         f"period (1/control_hz = {1.0 / control_hz:g} s); give at least "
                         f"{1.0 / control_hz:g} s")
    return steps


def check_choice(kwarg: str, value: Any, allowed: Sequence[Any]) -> Any:
    """``value`` if it is one of ``allowed``, else a ``ValueError`` naming the kwarg."""
    if value not in allowed:
        raise ValueError(f"{kwarg}={value!r} is not valid; allowed values: "
                         f"{', '.join(repr(a) for a in allowed)}")
    return value


def check_positive(kwarg: str, value: Any) -> float:
    """``float(value)`` if finite and > 0, else a ``ValueError`` naming the kwarg."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        v = float("nan")
    if not (np.isfinite(v) and v > 0):
        raise ValueError(f"{kwarg} must be a finite number > 0 (got {value!r})")
    return v


def check_distance(kwarg: str, value: Any, *, positive: bool = False,
                   signed: bool = False) -> float:
    """``float(value)``: a distance in m, finite, within :data:`MAX_COURSE_EXTENT` in size.

    ``positive``: > 0 (else >= 0); ``signed``: any sign. Starts, margins and offsets beyond
    the bound would put a vehicle or a target outside the observation bounds.

    Raises:
        ValueError: naming the kwarg, the value and the allowed range.
    """
    v = float(value)  # a number: the shells checked the kwarg's type
    most = MAX_COURSE_EXTENT
    if signed:
        ok, span = abs(v) <= most, f"[-{most:g}, {most:g}]"
    elif positive:
        ok, span = 0.0 < v <= most, f"(0, {most:g}]"
    else:
        ok, span = 0.0 <= v <= most, f"[0, {most:g}]"
    if not ok:  # (NaN compares false)
        raise ValueError(f"{kwarg} must be a distance in {span} m (got {value!r}; the bound is "
                         "quadrace_env.envs.base.MAX_COURSE_EXTENT)")
    return v


def _range(kwarg: str, value: Any) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"{kwarg} must be a (low, high) pair of numbers (got {value!r})") from None
    if not (np.isfinite(lo) and np.isfinite(hi) and 0 < lo <= hi):
        raise ValueError(f"{kwarg} must satisfy 0 < low <= high (got {value!r})")
    return lo, hi


def make_env_disturbance(name: str, *, wind_speed: float, speed_range=None,
                         params: dict | None = None):
    """The disturbance of the ``disturbance`` kwarg (``none``, ``square``, ``sine``, ``wind``)."""
    check_choice("disturbance", name, ENV_DISTURBANCES)
    params = dict(params or {})
    try:
        if name == "none":
            return NoDisturbance()
        if name == "square":
            return SquareWave(**params)
        if name == "sine":
            return Sinusoid(**params)
        return BankedWind(wind_speed, speed_range=speed_range, **params)
    except (TypeError, ValueError) as exc:  # an unknown key, or a value float() refuses
        raise ValueError(f"disturbance_kwargs {params} do not fit disturbance={name!r}: "
                         f"{exc}") from None


def _finite_actions(actions: np.ndarray, shape: tuple[int, ...], *, batched: bool = False
                    ) -> np.ndarray:
    """``actions`` as floats, if real, finite, of ``shape`` and in [-1, 1].

    Raises:
        TypeError: not an array of real numbers (strings, complex numbers, objects, booleans,
            ragged lists): nothing is coerced, so a ``"0.5"`` or the real part of ``0.5+1j``
            is not flown silently.
        ValueError: another shape, a NaN or infinite entry, or an entry outside [-1, 1]
            (``batched``: the message names the members).
    """
    try:
        a = np.asarray(actions)
    except (TypeError, ValueError):  # ragged nesting, or an object numpy cannot take
        a = np.empty(0, dtype=object)
    if a.dtype.kind not in "iuf":
        raise TypeError(f"action must be real numbers (floats in [-1, 1]); got an array of dtype "
                        f"{a.dtype} from {type(actions).__name__} {actions!r:.60}")
    a = a.astype(float, copy=False)
    if a.shape != shape:
        raise ValueError(f"action must have shape {shape} (got {a.shape})")
    if not np.all(np.isfinite(a)):
        if batched:
            bad = np.flatnonzero(~np.all(np.isfinite(a.reshape(shape[0], -1)), axis=-1))
            where = f"for env index {bad[:5].tolist()}"
        else:
            where = f"at entry {np.flatnonzero(~np.isfinite(a))[:5].tolist()}"
        raise ValueError(f"action is NaN or infinite {where}; actions must be finite numbers "
                         "in [-1, 1]")
    if np.any(np.abs(a) > 1.0 + 1e-6):
        raise ValueError(f"action outside [-1, 1] (max |a| = {np.abs(a).max():.3g}); actions are "
                         "normalised, scale them into the action space")
    return a


class BatchedSim:
    """Physics of ``N`` members: packed states, randomised parameters, clocks, disturbance.

    Args:
        num: members.
        vehicle: nominal vehicle.
        disturbance: a disturbance (reset per member with ``reset_members``).
        control_hz: control rate, Hz.
        sim_hz: physics rate, Hz (an integer multiple of ``control_hz``).
        randomization: ``{"mass": (lo, hi), "thrust_max": (lo, hi)}`` multiplicative ranges.
    """

    def __init__(self, num: int, *, vehicle: Vehicle, disturbance, control_hz: float,
                 sim_hz: float, randomization: dict[str, tuple[float, float]]):
        self.num = num
        self.vehicle = vehicle
        self.disturbance = disturbance
        self.n_sub = substeps(sim_hz, control_hz)
        self.dt_sim = 1.0 / sim_hz
        self.dt_ctrl = 1.0 / control_hz
        self.randomization = randomization
        self.y = np.zeros((num, STATE_SIZE))
        self.y[:, ROT] = np.eye(3).ravel()
        self.mass = np.full(num, vehicle.mass)
        self.thrust_max = np.full(num, vehicle.thrust_max)
        self.steps = np.zeros(num, dtype=np.int64)
        self._zeros = np.zeros((num, 3))
        #: after :meth:`advance`: None, or ``(N,)`` strings naming a non-finite input ("": none)
        self.fault: np.ndarray | None = None
        # how a held command's period is integrated, fixed here by the disturbance's exact
        # type (a subclass may override ``force``): "steady" (still air: one kernel call),
        # "drag" (banked wind: one call that samples the wind before each step) or "loop"
        self._period = {NoDisturbance: "steady", BankedWind: "drag"}.get(type(disturbance),
                                                                          "loop")
        disturbance.reset(np.random.default_rng(0), (num,))

    @property
    def state(self) -> QuadState:
        """The members' state as views into the packed array (``(N, ...)``)."""
        return unpack_state(self.y)

    @property
    def time(self) -> np.ndarray:
        """``(N,)`` episode time of each member, s."""
        return self.steps * self.dt_ctrl

    def reset(self, mask: np.ndarray, rngs: Sequence[np.random.Generator], state: QuadState
              ) -> None:
        """Put members ``mask`` at ``state`` and draw their parameters.

        ``state`` holds the reset members only: ``(K, ...)`` arrays for the ``K`` members of
        ``mask``, in member order (so a reset costs what is reset, not the batch size).
        Draw order per member (from ``rngs[i]``): the disturbance's draws, then the mass scale,
        then the thrust-limit scale (each only when randomised).
        """
        idx = np.flatnonzero(mask)
        if state.batch_shape != (idx.size,):
            raise ValueError(f"reset state has batch shape {state.batch_shape}; expected "
                             f"({idx.size},), one row per reset member")
        self.y[idx] = pack_state(state)
        self.steps[idx] = 0
        self.disturbance.reset_members(mask, rngs)
        for i in idx:
            for key, arr, nominal in (("mass", self.mass, self.vehicle.mass),
                                      ("thrust_max", self.thrust_max, self.vehicle.thrust_max)):
                if key in self.randomization:
                    arr[i] = nominal * rngs[i].uniform(*self.randomization[key])

    def advance(self, thrusts: np.ndarray | Callable[[QuadState], np.ndarray]) -> np.ndarray:
        """One control period; returns the ``(N,)`` mask of members that diverged (frozen).

        ``thrusts`` is the ``(N, 4)`` rotor command held over the period, or a callable
        ``state -> (N, 4)`` evaluated at every physics step (an inner rate loop). A member
        with a non-finite rotor command, or that diverged on a non-finite disturbance, counts
        as diverged and has the cause named in :attr:`fault` (looked for only then, so it
        costs nothing otherwise).
        """
        v = self.vehicle
        inv_m = 1.0 / self.mass
        hi = self.thrust_max[:, None]
        diverged = np.zeros(self.num, dtype=bool)
        self.fault = None
        held = None if callable(thrusts) else self._command(thrusts, hi, diverged)
        t0 = self.time
        if held is not None and self._period == "drag":  # banked wind: the period in one call
            self.y, bad = rk4_drag_steps(
                self.y, held, inv_m, self.dt_sim, t0, self.disturbance.integrator_drag(),
                steps=self.n_sub, inertia=v.inertia, inertia_inv=v.inertia_inv,
                allocation=v.allocation, motor_time_constant=v.motor_time_constant,
                gravity=v.gravity, freeze=True)
            if bad.any():  # name a non-finite drag as the stepped loop does
                self._blame(bad, (("disturbance force", self.disturbance.force(t0, self.state)),))
            self.steps += 1
            return diverged | bad
        fused = held is not None and self._period == "steady"
        for j in range(1 if fused else self.n_sub):
            s = self.state
            t = t0 + j * self.dt_sim
            force = self.disturbance.force(t, s)
            moment = self.disturbance.moment(t, s)
            cmd = held if held is not None else self._command(thrusts(s), hi, diverged)
            new, bad = rk4_step(
                self.y, cmd, np.ascontiguousarray(force, dtype=float),
                self._zeros if moment is None else np.ascontiguousarray(moment, dtype=float),
                inv_m, self.dt_sim, inertia=v.inertia, inertia_inv=v.inertia_inv,
                allocation=v.allocation, motor_time_constant=v.motor_time_constant,
                gravity=v.gravity, freeze=True, steps=self.n_sub if fused else 1)
            diverged |= bad
            if bad.any():
                self._blame(bad, (("disturbance force", force), ("disturbance moment", moment)))
            self.y = new
        self.steps += 1
        return diverged

    def _command(self, thrusts: np.ndarray, hi: np.ndarray, diverged: np.ndarray) -> np.ndarray:
        """Saturated rotor command; a member's non-finite command ends that member only.

        Such a member is marked in ``diverged`` and :attr:`fault` and holds hover thrust for the
        rest of the period (the others fly on); found from ``saturate``'s own check, so the
        finite case costs nothing extra.
        """
        try:
            return np.ascontiguousarray(saturate(thrusts, vehicle=self.vehicle, thrust_max=hi))
        except ValueError:
            t = np.asarray(thrusts, dtype=float)
            if t.shape != (self.num, 4):
                raise
            ok = np.isfinite(t).all(axis=1)
            self._blame(~ok, (("rotor command", t),))
            diverged |= ~ok
            t = np.where(ok[:, None], t, self.vehicle.hover_thrust)
            return np.ascontiguousarray(saturate(t, vehicle=self.vehicle, thrust_max=hi))

    def _blame(self, bad: np.ndarray, inputs: tuple) -> None:
        """Name in :attr:`fault` the first non-finite input of each member of ``bad``."""
        for name, value in inputs:
            if value is None:
                continue
            finite = np.isfinite(np.asarray(value, dtype=float))
            ok = (finite.reshape(self.num, -1).all(axis=1) if finite.ndim >= 2
                  else np.full(self.num, finite.all()))
            hit = bad & ~ok
            if hit.any():
                if self.fault is None:
                    self.fault = np.full(self.num, "", dtype=object)
                hit &= self.fault == ""
                self.fault[hit] = f"non-finite {name}"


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


def _names(layout: Sequence[tuple[str, int]], bad_columns: np.ndarray) -> list[str]:
    """The names of ``layout``'s slices (``(name, size)`` in order) holding a bad column."""
    out, start = [], 0
    for name, size in layout:
        if bad_columns[start:start + size].any():
            out.append(name)
        start += size
    return out


@njit(cache=True)
def _inside(obs: np.ndarray, low: np.ndarray, high: np.ndarray) -> bool:  # pragma: no cover
    """Every entry of ``obs`` ``(N, D)`` finite and within ``[low, high]`` ``(D,)``.

    One compiled pass that stops at the first bad entry (a NaN compares false): the common
    case of :func:`guarded_step` costs well under a microsecond for one member.
    """
    for i in range(obs.shape[0]):
        for j in range(obs.shape[1]):
            v = obs[i, j]
            if not (low[j] <= v <= high[j]):
                return False
    return True


def guarded_step(core: BatchedCore, actions: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
    """``core.step(actions)`` then ``core.observe()``, ending the members that went non-finite.

    A member whose state, observation or reward is not finite, or whose rotor command or
    disturbance was not (:attr:`BatchedSim.fault`), is terminated (not truncated), with
    ``info["error"]`` (mask ``info["_error"]``) naming the cause and the fields, e.g.
    ``"non-finite observation (position_in_gate, gate1_position)"``. Its observation is made
    finite (NaN entries 0, the rest clipped into the observation space) and its reward is the
    sum of its finite reward terms (the non-finite ones, in ``info["reward_terms"]`` too, are
    set to 0), so a learner never sees a NaN. A member whose (finite) observation left the
    observation space ends the same way (``"observation outside the observation space
    (velocity_in_gate)"``): a vehicle pushed past the bounds the spaces state. The check is a
    sum per array and one compiled pass over the observations: free unless a value is bad.

    Returns:
        ``obs, reward, terminated, truncated, info`` as ``(N, ...)`` arrays.
    """
    reward, terminated, truncated, info = core.step(actions)
    obs = core.observe()
    y = core.sim.y
    fault = core.sim.fault
    space = core.observation_space
    with np.errstate(invalid="ignore", over="ignore"):
        fine = np.isfinite(y.sum()) and np.isfinite(reward.sum())
    if fine and fault is None and _inside(obs, space.low, space.high):
        return obs, reward, terminated, truncated, info
    bad_y, bad_obs, bad_reward = ~np.isfinite(y), ~np.isfinite(obs), ~np.isfinite(reward)
    outside = ~bad_obs & ((obs < space.low) | (obs > space.high))
    bad = bad_y.any(axis=1) | bad_obs.any(axis=1) | outside.any(axis=1) | bad_reward
    if fault is not None:
        bad |= fault != ""
    if not bad.any():  # a sum overflowed, no value is bad
        return obs, reward, terminated, truncated, info
    terms = info.get("reward_terms", {})
    state_layout = [(n, sl.stop - sl.start) for n, sl in _STATE_FIELDS]
    errors = np.full(core.num, "", dtype=object)
    for i in np.flatnonzero(bad):  # the messages, for the bad members only
        causes = [fault[i]] if fault is not None and fault[i] else []
        state = _names(state_layout, bad_y[i])
        if state:
            causes.append(f"non-finite state ({', '.join(state)})")
        observed = _names(core.observation_layout, bad_obs[i])
        if observed:
            causes.append(f"non-finite observation ({', '.join(observed)})")
        beyond = _names(core.observation_layout, outside[i])
        if beyond:
            causes.append(f"observation outside the observation space ({', '.join(beyond)})")
        if bad_reward[i]:
            bad_terms = [k for k, v in terms.items() if not np.isfinite(v[i])]
            causes.append(f"non-finite reward ({', '.join(bad_terms) or 'sum of the terms'})")
        errors[i] = "; ".join(causes)
    obs[bad] = np.where(np.isnan(obs[bad]), 0.0, np.clip(obs[bad], space.low, space.high))
    reward = np.array(reward, dtype=float)
    for v in terms.values():
        v[bad & ~np.isfinite(v)] = 0.0
    if terms:
        reward[bad] = sum(v[bad] for v in terms.values())
    reward[bad & ~np.isfinite(reward)] = 0.0
    terminated = terminated | bad
    truncated = truncated & ~bad
    info = dict(info, error=errors, _error=bad)
    return obs, reward, terminated, truncated, info


def _start_observation(core: BatchedCore, mask: np.ndarray,
                       obs: np.ndarray | None = None) -> np.ndarray:
    """The observations after members ``mask`` were reset; a non-finite start raises.

    Without ``obs``: ``core.observe()``, the whole batch. With ``obs`` (the step's
    observations): only the reset members' rows are computed
    (:meth:`BatchedCore.observe_members`) and written into it.

    Raises:
        RuntimeError: a reset member's observation is not finite (the message names the
            members and the observation fields): there is no valid episode to start.
    """
    idx = np.flatnonzero(mask)
    if obs is None:
        obs = core.observe()
        rows = obs[idx]
    else:
        rows = core.observe_members(idx)
        obs[idx] = rows
    space = core.observation_space
    with np.errstate(invalid="ignore", over="ignore"):
        fine = np.isfinite(rows.sum())
    if not fine:
        bad = ~np.isfinite(rows).all(axis=1)
        if bad.any():
            fields = _names(core.observation_layout, (~np.isfinite(rows[bad])).any(axis=0))
            raise RuntimeError(f"the start observation of member(s) {idx[bad][:5].tolist()} is "
                               f"not finite ({', '.join(fields)}); the course or reference gives "
                               "no valid start state")
    outside = (rows < space.low) | (rows > space.high)
    if outside.any():
        bad = outside.any(axis=1)
        fields = _names(core.observation_layout, outside.any(axis=0))
        raise RuntimeError(f"the start observation of member(s) {idx[bad][:5].tolist()} is "
                           f"outside the observation space ({', '.join(fields)}); the course or "
                           "reference gives no valid start state")
    return obs


def _member(info: dict, i: int) -> dict:
    """Member ``i``'s info; a key with its own mask ``_key`` is left out where it is false."""
    out = {}
    for k, v in info.items():
        if k.startswith("_"):
            continue
        if ("_" + k) in info and not info["_" + k][i]:
            continue
        if isinstance(v, dict):
            out[k] = _member(v, i)
        else:
            x = v[i]
            out[k] = x.item() if isinstance(x, np.generic) else x
    return out


def _members(info: dict, n: int) -> list[dict]:
    """``[_member(info, i) for i in range(n)]``, built a column at a time.

    What SB3's adapter pays every step for every env: one ``tolist`` per key and one
    ``dict(zip(...))`` per member, instead of a Python loop over keys for each member.
    """
    keys, cols, masks = [], [], []
    for k, v in info.items():
        if k.startswith("_"):
            continue
        keys.append(k)
        if isinstance(v, dict):
            cols.append(_members(v, n))
        elif isinstance(v, np.ndarray) and v.ndim == 1:
            cols.append(v.tolist())  # Python scalars, as ``_member``'s ``.item()``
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


def _masked(info: dict, mask: np.ndarray) -> dict:
    """Gymnasium's vector info layout: ``key`` arrays with ``_key`` masks (own masks kept)."""
    out = {}
    for k, v in info.items():
        if k.startswith("_"):
            continue
        out[k] = _masked(v, mask) if isinstance(v, dict) else v
        own = info.get("_" + k)
        out["_" + k] = mask if own is None else (mask & own)
    return out


def check_course_extent(course: Course) -> Course:
    """``course`` if it is finite and within :data:`MAX_COURSE_EXTENT` of the origin.

    Checked: the start and finish positions (and their derivatives: finite or NaN), each
    gate's centre widened by its outer radius, each obstacle's centre widened by its radius
    (the points of the course box).

    Raises:
        CourseError: a non-finite or absurd value, naming the course, the field and the bound.
    """
    points = [("start.position", course.start.position, None),
              ("finish.position", course.finish.position, None)]
    points += [(f"gates[{i}].position", g.position, ("outer_radius", g.outer_radius))
               for i, g in enumerate(course.gates)]
    points += [(f"obstacles[{i}].centre", o.centre, ("radius", o.radius))
               for i, o in enumerate(course.obstacles)]
    for name, end in (("start", course.start), ("finish", course.finish)):
        if np.isinf(end.derivatives).any():
            raise CourseError(f"course {course.name!r}: the {name}'s velocity, acceleration, jerk "
                              "or snap is infinite; give finite numbers (NaN: a free axis)")
    for field, centre, size in points:
        c = np.asarray(centre, dtype=float)
        with np.errstate(over="ignore", invalid="ignore"):
            extent = np.abs(c).max() + (0.0 if size is None else float(size[1]))
        shown = "[" + ", ".join(f"{x:g}" for x in c.ravel()) + "]"
        if size is not None:
            shown += f" ({size[0]} {float(size[1]):g} m)"
        if not np.isfinite(extent):
            raise CourseError(f"course {course.name!r}: {field} {shown} is not finite; give "
                              "finite numbers")
        if extent > MAX_COURSE_EXTENT:
            raise CourseError(f"course {course.name!r}: {field} {shown} reaches {extent:.4g} m "
                              f"from the origin; an environment's course must lie within "
                              f"{MAX_COURSE_EXTENT:g} m along each axis "
                              "(quadrace_env.envs.base.MAX_COURSE_EXTENT): move it nearer the "
                              "origin")
    return course


def _load_course(course: str | Course) -> Course:
    """A course by name, file or object, finite and within :data:`MAX_COURSE_EXTENT`."""
    if not isinstance(course, Course):
        try:
            course = load_course(course)
        except (FileNotFoundError, CourseError) as exc:
            raise ValueError(f"course={str(course)!r}: {exc}") from None
    return check_course_extent(course)


class _Common:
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
        self.course = _load_course(course)
        check_choice("layout", layout, LAYOUT_NAMES)
        self.layout = layout
        self.vehicle = load_vehicle(layout)
        self.control_hz = check_positive("control_hz", control_hz)
        self.sim_hz = check_positive("sim_hz", sim_hz)
        for key, value, most in (("control_hz", self.control_hz, MAX_CONTROL_HZ),
                                 ("sim_hz", self.sim_hz, MAX_SIM_HZ)):
            if value > most:
                raise ValueError(f"{key}={value:g} Hz is above MAX_{key[:-3].upper()}_HZ = "
                                 f"{most:g} Hz (quadrace_env.envs.base); give a lower rate")
        with np.errstate(over="ignore"):
            ratio = np.float64(self.sim_hz) / self.control_hz  # inf for a subnormal control_hz
        if ratio > MAX_SUBSTEPS + 0.5:
            raise ValueError(f"sim_hz / control_hz = {ratio:g} physics steps per control step is "
                             f"above MAX_SUBSTEPS = {MAX_SUBSTEPS} (quadrace_env.envs.base); "
                             "raise control_hz or lower sim_hz")
        substeps(self.sim_hz, self.control_hz)
        rnd = dict(domain_randomization or {})
        for key in rnd:
            check_choice("domain_randomization key", key, RANDOMIZABLE)
        self.randomization = {k: _range(f"domain_randomization[{k!r}]", v)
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
        _check_kwargs(type(self), kwargs)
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
        obs = _start_observation(self.core, np.ones(1, dtype=bool))
        self._ended = None
        if self._renderer is not None:
            self._renderer.clear()
        return obs[0], _member(info, 0)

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
        a = _finite_actions(action, self.action_space.shape)
        obs, reward, terminated, truncated, info = guarded_step(self.core, a[None])
        if terminated[0] or truncated[0]:
            how = "terminated" if terminated[0] else "was truncated"
            self._ended = f"the episode {how} at step {int(self.core.sim.steps[0])}"
        if self.render_mode == "human":
            self.render()
        return (obs[0], float(reward[0]), bool(terminated[0]), bool(truncated[0]),
                _member(info, 0))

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
        _check_kwargs(type(self), kwargs, ("num_envs",))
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
        return _start_observation(self.core, mask), _masked(info, mask)

    def step(self, actions):
        """Advance every member; members that end are reset in the same call."""
        if self._rngs is None:
            raise RuntimeError("call reset() before step()")
        a = _finite_actions(actions, self.action_space.shape, batched=True)
        obs, reward, terminated, truncated, info = guarded_step(self.core, a)
        done = terminated | truncated
        every = np.ones(self.num_envs, dtype=bool)
        infos = _masked(info, every)
        if done.any():
            infos["final_obs"] = np.where(done[:, None], obs, obs.dtype.type(0))
            infos["_final_obs"] = done
            infos["final_info"] = _masked(info, done)
            infos["_final_info"] = done
            reset_info = self.core.reset(done, self._rngs, None)
            obs = _start_observation(self.core, done, obs)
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
