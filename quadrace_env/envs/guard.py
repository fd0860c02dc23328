"""Hostile values stop here: actions checked before a step, states and observations after.

:func:`finite_actions` refuses an action that is not real, finite, of the space's shape and in
[-1, 1]. :func:`guarded_step` steps a core and, after every step, terminates any member whose
state, observation or reward is not finite (or whose rotor command or disturbance was not), or
whose observation left the observation space, with ``info["error"]`` naming the cause; so no NaN
or out-of-space observation leaves an environment and no such episode runs on. ``core`` is a
:class:`~quadrace_env.envs.base.BatchedCore` (not imported: the shells there import this).
:func:`start_observation` does the same for the first observation after a reset.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from quadrace_env.state import OMEGA, POS, ROT, ROTOR, VEL, layout_slices

__all__ = ["finite_actions", "guarded_step", "start_observation"]

#: names of the packed state's fields (:mod:`quadrace_env.state`), for error messages
_STATE_FIELDS = {"position": POS, "velocity": VEL, "attitude": ROT, "body_rates": OMEGA,
                 "rotor_thrusts": ROTOR}


def finite_actions(actions: np.ndarray, shape: tuple[int, ...], *, batched: bool = False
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


def _names(fields: dict[str, slice], bad_columns: np.ndarray) -> list[str]:
    """The names of the ``fields`` (:func:`~quadrace_env.state.layout_slices`) with a bad column."""
    return [name for name, sl in fields.items() if bad_columns[sl].any()]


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


def guarded_step(core, actions: np.ndarray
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
    observed_fields = layout_slices(core.observation_layout)
    errors = np.full(core.num, "", dtype=object)
    for i in np.flatnonzero(bad):  # the messages, for the bad members only
        causes = [fault[i]] if fault is not None and fault[i] else []
        state = _names(_STATE_FIELDS, bad_y[i])
        if state:
            causes.append(f"non-finite state ({', '.join(state)})")
        observed = _names(observed_fields, bad_obs[i])
        if observed:
            causes.append(f"non-finite observation ({', '.join(observed)})")
        beyond = _names(observed_fields, outside[i])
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


def start_observation(core, mask: np.ndarray,
                      obs: np.ndarray | None = None) -> np.ndarray:
    """The observations after members ``mask`` were reset; a non-finite start raises.

    Without ``obs``: ``core.observe()``, the whole batch. With ``obs`` (the step's
    observations): only the reset members' rows are computed
    (:meth:`~quadrace_env.envs.base.BatchedCore.observe_members`) and written into it.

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
            fields = _names(layout_slices(core.observation_layout), (~np.isfinite(rows[bad])).any(axis=0))
            raise RuntimeError(f"the start observation of member(s) {idx[bad][:5].tolist()} is "
                               f"not finite ({', '.join(fields)}); the course or reference gives "
                               "no valid start state")
    outside = (rows < space.low) | (rows > space.high)
    if outside.any():
        bad = outside.any(axis=1)
        fields = _names(layout_slices(core.observation_layout), outside.any(axis=0))
        raise RuntimeError(f"the start observation of member(s) {idx[bad][:5].tolist()} is "
                           f"outside the observation space ({', '.join(fields)}); the course or "
                           "reference gives no valid start state")
    return obs
