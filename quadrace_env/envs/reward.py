"""The tasks' rewards: sums of named terms, each also returned in ``info["reward_terms"]``.

:class:`RaceReward` (Race-v0): progress (the decrease of a distance-to-go potential, optionally
through an approach funnel), a bonus per gate and at the finish, a crash penalty, a body-rate
penalty and a time penalty. :class:`TrackReward` (Track-v0): quadratic penalties on the
tracking errors and the residual action, and a crash penalty. The weights are the envs'
``*_weight`` kwargs; a weight must be a finite number >= 0.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from quadrace_env.envs.kwargs import check_distance, check_positive
from quadrace_env.rotations import norm

__all__ = ["RaceReward", "TrackReward"]


def _weights(**named: float) -> dict[str, float]:
    out = {k: float(v) for k, v in named.items()}
    for k, v in out.items():
        if not (np.isfinite(v) and v >= 0):
            raise ValueError(f"{k}_weight must be a finite number >= 0 (got {v})")
    return out


def _check_funnel_distance(distance: float) -> float:
    return check_distance("approach_distance (0: no approach funnel)", distance)


def _dot(a: np.ndarray) -> np.ndarray:
    return np.einsum("ni,ni->n", a, a)


@dataclass(frozen=True, eq=False)
class RaceReward:
    """Race-v0's reward terms and the potential its progress term differences.

    ``weights``: ``progress``, ``gate``, ``crash``, ``rate``, ``time``. ``finish_radius`` (m):
    how near the finish target a lap ends. ``target_offset`` (m): the progress target beyond
    each gate's centre along its axis. ``approach_distance`` (0: off) and ``approach_radius``
    (m): the approach funnel of :meth:`potential`.
    """

    weights: dict
    finish_radius: float = 1.0
    target_offset: float = 0.0
    approach_distance: float = 0.0
    approach_radius: float = 1.0

    @classmethod
    def from_kwargs(cls, *, progress_weight: float, gate_weight: float, crash_weight: float,
                    rate_weight: float, time_weight: float, finish_radius: float,
                    target_offset: float, approach_distance: float,
                    approach_radius: float) -> RaceReward:
        """The env kwargs of the same names, checked (``ValueError`` naming the kwarg)."""
        return cls(_weights(progress=progress_weight, gate=gate_weight, crash=crash_weight,
                            rate=rate_weight, time=time_weight),
                   check_positive("finish_radius", finish_radius),
                   check_distance("target_offset", target_offset, signed=True),
                   _check_funnel_distance(approach_distance),
                   check_positive("approach_radius", approach_radius))

    def with_funnel(self, approach_distance: float, approach_radius: float) -> RaceReward:
        """A copy whose approach funnel is ``approach_distance`` m long (0: off).

        Its mouth is ``approach_radius`` m; both are checked as the env kwargs are.
        """
        return replace(self, approach_distance=_check_funnel_distance(approach_distance),
                       approach_radius=check_positive("approach_radius", approach_radius))

    def potential(self, p: np.ndarray, at: Callable[[np.ndarray], np.ndarray], *,
                  targets: np.ndarray, approach_points: np.ndarray, centres: np.ndarray,
                  rotations: np.ndarray, inner: np.ndarray, last: np.ndarray) -> np.ndarray:
        """``(N,)`` distance to go, m: the progress reward is its decrease over a step.

        ``at(arr)`` gathers a per-gate array at each member's gate; ``last`` marks members
        flying to the finish. Without an approach funnel (``approach_distance = 0``) the
        distance from ``p`` to the gate's progress target. With one, the funnel is the cone on
        the gate's axis from the approach point (``approach_distance`` m before the centre,
        radius ``approach_radius``) to the opening; inside it the distance to the target,
        outside it the distance to the approach point plus the approach point's distance to
        the target. The same function of position is used before and after each step, so
        flying in and out of the funnel earns nothing.
        """
        target = at(targets)
        to_target = norm(p - target)
        a = self.approach_distance
        if a == 0.0:
            return to_target
        d = p - at(centres)
        axis = at(rotations)[:, :, 0]
        ax = np.einsum("ni,ni->n", d, axis)
        lat = norm(d - ax[:, None] * axis)
        opening = np.minimum(at(inner), self.approach_radius)
        inside = ((ax >= -a) & (ax <= 0.0)
                  & (lat <= opening + (self.approach_radius - opening) * (-ax / a)))
        pre = at(approach_points)
        around = norm(p - pre) + norm(pre - target)
        return np.where(inside | last, to_target, around)

    def terms(self, *, progress: np.ndarray, passed: np.ndarray, success: np.ndarray,
              crash: np.ndarray, omega: np.ndarray, control_hz: float
              ) -> dict[str, np.ndarray]:
        """The named terms of one step (``progress``: the potential's decrease, m)."""
        w = self.weights
        return {
            "progress": w["progress"] * progress,
            "gate": w["gate"] * (passed.astype(float) + success),
            "crash": -w["crash"] * crash,
            "rate": -w["rate"] * _dot(omega),
            "time": np.full(progress.shape, -w["time"] / control_hz),
        }


@dataclass(frozen=True, eq=False)
class TrackReward:
    """Track-v0's reward terms; ``max_position_error`` (m) beyond which a member is lost.

    ``weights``: ``position``, ``velocity``, ``attitude``, ``rate``, ``effort``, ``crash``.
    """

    weights: dict
    max_position_error: float = 2.0

    @classmethod
    def from_kwargs(cls, *, position_weight: float, velocity_weight: float,
                    attitude_weight: float, rate_weight: float, effort_weight: float,
                    crash_weight: float, max_position_error: float) -> TrackReward:
        """The env kwargs of the same names, checked (``ValueError`` naming the kwarg)."""
        return cls(_weights(position=position_weight, velocity=velocity_weight,
                            attitude=attitude_weight, rate=rate_weight, effort=effort_weight,
                            crash=crash_weight),
                   check_positive("max_position_error", max_position_error))

    def terms(self, errors: dict, actions: np.ndarray, crash: np.ndarray
              ) -> dict[str, np.ndarray]:
        """The named terms of one step from the tracking ``errors`` (pos, vel, rot, omega)."""
        w = self.weights
        return {
            "position": -w["position"] * norm(errors["pos"]) ** 2,
            "velocity": -w["velocity"] * _dot(errors["vel"]),
            "attitude": -w["attitude"] * _dot(errors["rot"]),
            "rate": -w["rate"] * _dot(errors["omega"]),
            "effort": -w["effort"] * _dot(actions),
            "crash": -w["crash"] * crash,
        }
