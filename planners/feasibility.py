"""Time-domain states, rotor thrusts and feasibility of a mapped trajectory (thesis 6.2.1, 8.3).

A trajectory is feasible when every rotor thrust from the inverse dynamics of the chosen layout
stays in ``[f_min, f_max]`` throughout (eq. 6.11), and, optionally, the speed and acceleration
magnitudes stay below given limits (8.3), globally or on a tau interval.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planners.mapping import Mapping, time_derivatives
from quadrace_env.flatness import inverse_dynamics
from quadrace_env.vehicle import Vehicle

__all__ = ["Limits", "States", "time_states", "mapped_derivatives", "rotor_thrusts",
           "Feasibility", "evaluate"]


@dataclass(frozen=True)
class Limits:
    """Feasibility limits.

    Attributes:
        thrust_min: lowest rotor thrust, N (default the vehicle's).
        thrust_max: highest rotor thrust, N (default the vehicle's).
        max_speed: ``||v||`` bound, m/s, or None.
        max_accel: ``||a||`` bound, m/s^2, or None.
        interval: ``(tau_lo, tau_hi)`` where the speed/acceleration bounds apply.
        margin: thrust margin kept inside the limits while optimising, N.
    """

    thrust_min: float
    thrust_max: float
    max_speed: float | None = None
    max_accel: float | None = None
    interval: tuple[float, float] = (0.0, 1.0)
    margin: float = 0.0

    @classmethod
    def for_vehicle(cls, vehicle: Vehicle, **kw) -> Limits:
        """Limits from the vehicle's thrust range plus keyword extras.

        ``thrust_max``: a planning cap below the rotors' (:meth:`Vehicle.with_rotor_limit`).
        """
        thrust_max = kw.pop("thrust_max", None)
        if thrust_max is not None:
            vehicle = vehicle.with_rotor_limit(thrust_max, "thrust_max")
        for key in ("max_speed", "max_accel"):
            if kw.get(key) is not None and not kw[key] > 0:
                raise ValueError(f"{key} must be > 0 (got {kw[key]})")
        return cls(vehicle.thrust_min, vehicle.thrust_max, **kw)


@dataclass(frozen=True, eq=False)
class States:
    """Time-domain states at a set of tau samples.

    Attributes:
        tau: ``(N,)``.
        t: ``(N,)`` seconds.
        x: ``(5, N, 3)`` position, velocity, acceleration, jerk, snap (NED, SI).
        yaw: ``(3, N)`` yaw, yaw rate, yaw acceleration.
    """

    tau: np.ndarray
    t: np.ndarray
    x: np.ndarray
    yaw: np.ndarray


def time_states(
    path_ders: np.ndarray, heading_ders: np.ndarray, mapping: Mapping, tau: np.ndarray
) -> States:
    """Chain rule for path (``(5, N, 3)``) and heading (``(3, N)``) derivatives at ``tau``."""
    x, yaw = mapped_derivatives(path_ders, heading_ders, mapping.derivatives(tau, 3))
    return States(tau, mapping.time(tau), x, yaw)


def mapped_derivatives(path_ders: np.ndarray, heading_ders: np.ndarray, lam: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Time-domain ``(5, B.., N, 3)`` path and ``(3, B.., N)`` heading derivatives.

    ``lam`` is ``(4, B.., N)``: ``lambda`` and its derivatives at the samples, for a batch
    ``B`` of mappings of the same path (the planner's batched finite differences) or none.
    """
    batch = lam.shape[1:-1]
    p = np.broadcast_to(path_ders[(slice(None),) + (None,) * len(batch)],
                        path_ders.shape[:1] + batch + path_ders.shape[1:])
    h = np.broadcast_to(heading_ders[(slice(None),) + (None,) * len(batch)],
                        heading_ders.shape[:1] + batch + heading_ders.shape[1:])
    return time_derivatives(p, lam), time_derivatives(h, lam)


def rotor_thrusts(x: np.ndarray, yaw: np.ndarray, *, vehicle: Vehicle) -> np.ndarray:
    """``(..., 4)`` rotor thrusts by inverse dynamics (NaN at flatness singularities)."""
    return inverse_dynamics(x[2], x[3], x[4], yaw[0], yaw[1], yaw[2], vehicle=vehicle,
                            on_singular="nan").thrusts


@dataclass(frozen=True, eq=False)
class Feasibility:
    """Feasibility of a trajectory on a tau grid.

    Attributes:
        states: the :class:`States`.
        thrusts: ``(N, 4)`` rotor thrusts, N (NaN at flatness singularities).
        thrust_violation: ``(N,)`` ``max(f_min - min f, max f - f_max)`` per sample (N, <= 0 ok).
        speed_violation: ``(N,)`` ``||v|| - v_max`` inside the interval (m/s), -inf elsewhere.
        accel_violation: ``(N,)`` ``||a|| - a_max`` likewise (m/s^2).
        duration: ``T`` seconds.
    """

    states: States
    thrusts: np.ndarray
    thrust_violation: np.ndarray
    speed_violation: np.ndarray
    accel_violation: np.ndarray
    duration: float

    @property
    def cost(self) -> float:
        """``J_f``: the largest violation (eq. 6.11 extended by 8.3), 0 when feasible."""
        worst = max(float(np.max(self.thrust_violation)), float(np.max(self.speed_violation)),
                    float(np.max(self.accel_violation)))
        return max(worst, 0.0) if np.isfinite(worst) else np.inf

    def half_costs(self) -> tuple[float, float]:
        """``J_f`` on ``t <= T/2`` and on ``t >= T/2`` (6.2.2)."""
        first = self.states.t <= 0.5 * self.duration
        viol = np.maximum.reduce([self.thrust_violation, self.speed_violation,
                                  self.accel_violation])
        viol = np.where(np.isfinite(viol), viol, np.inf)
        return (max(float(viol[first].max(initial=-np.inf)), 0.0),
                max(float(viol[~first].max(initial=-np.inf)), 0.0))


def evaluate(
    path_ders: np.ndarray,
    heading_ders: np.ndarray,
    mapping: Mapping,
    tau: np.ndarray,
    *,
    vehicle: Vehicle,
    limits: Limits,
) -> Feasibility:
    """Rotor thrusts and violations on ``tau`` for precomputed path/heading derivatives."""
    return check_states(time_states(path_ders, heading_ders, mapping, tau), mapping.duration,
                        vehicle=vehicle, limits=limits)


def check_states(st: States, duration: float, *, vehicle: Vehicle, limits: Limits
                 ) -> Feasibility:
    """Rotor thrusts (inverse dynamics) and every limit's violation at time-domain states."""
    tau = st.tau
    f = rotor_thrusts(st.x, st.yaw, vehicle=vehicle)
    with np.errstate(invalid="ignore"):
        tv = np.maximum(limits.thrust_min + limits.margin - f.min(axis=1),
                        f.max(axis=1) - (limits.thrust_max - limits.margin))
    tv = np.where(np.isnan(tv), np.inf, tv)
    inside = (tau >= limits.interval[0]) & (tau <= limits.interval[1])
    sv = np.full(len(tau), -np.inf)
    av = np.full(len(tau), -np.inf)
    if limits.max_speed is not None:
        sv = np.where(inside, np.linalg.norm(st.x[1], axis=-1) - limits.max_speed, -np.inf)
    if limits.max_accel is not None:
        av = np.where(inside, np.linalg.norm(st.x[2], axis=-1) - limits.max_accel, -np.inf)
    return Feasibility(st, f, tv, sv, av, duration)
