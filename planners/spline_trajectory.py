"""The direct method's trajectory: per-leg clamped B-splines in normalised time, and their heading.

Each leg ``i`` is ``x(t) = C_i^T B_i((t - t_i) / T_i)``; the heading is fixed, a scalar
B-spline per leg, or the planar velocity angle. :func:`planners.direct.refine_min_time`
returns one; :mod:`planners.references` stores it exactly.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from functools import cached_property

import numpy as np

from planners.feasibility import Feasibility, Limits, States, check_states
from planners.heading import planar_angle, planar_moving, velocity_angle_rates
from quadrace_env.course import Course
from quadrace_env.trajectory import TrajectoryBase, TrajectoryPoint
from quadrace_env.vehicle import Vehicle

__all__ = ["SplineTrajectory"]

# "is it moving": a planar speed under MOVING_REL of the lap's largest (of at least
# MOVING_FLOOR / MOVING_REL = 1 m/s) is evaluation round-off, as at a start at rest
MOVING_REL = 1e-9
MOVING_FLOOR = 1e-9  # m/s


@dataclass(frozen=True, eq=False)
class SplineTrajectory(TrajectoryBase):
    """Legs ``x(t) = C_i^T B_i((t - t_i) / T_i)``, clamped B-splines, and their heading.

    Attributes:
        splines: one :class:`scipy.interpolate.BSpline` per leg, in the leg's normalised time.
        durations: ``(L,)`` leg durations ``T_i``, s.
        vehicle: vehicle parameters (for the rotor thrusts).
        yaw_angle: the fixed heading, rad (when ``headings`` is None).
        course: the course, if any (gate times).
        meta: free-form metadata saved with the ``.npz``.
        headings: one scalar ``BSpline`` ``psi`` per leg (normalised time), or None: fixed
            (or the velocity heading).
        velocity_heading: the heading is the planar velocity angle ``atan2(v2, v1)`` (eq. 5.17),
            its rates from the planar acceleration and jerk; unwrapped along the lap, and held
            where the planar speed is zero (the next moving angle at a start at rest, as in
            :func:`planners.heading.hold_angle`).
    """

    splines: tuple
    durations: np.ndarray
    vehicle: Vehicle
    yaw_angle: float = 0.0
    course: Course | None = None
    meta: dict = field(default_factory=dict)
    headings: tuple | None = None
    velocity_heading: bool = False

    @property
    def duration(self) -> float:
        """Lap time T, s."""
        return float(np.sum(self.durations))

    @property
    def edges(self) -> np.ndarray:
        """``(L + 1,)`` leg start times and the end, s."""
        return np.concatenate([[0.0], np.cumsum(self.durations)])

    def evaluate(self, t: np.ndarray) -> TrajectoryPoint:
        """States at ``t`` (s, clipped to ``[0, T]``); a fixed heading has zero yaw rates."""
        t = np.clip(np.atleast_1d(np.asarray(t, dtype=float)), 0.0, self.duration)
        edges, leg = self.edges, self.leg_at(t)
        n = t.shape[0]
        d = [np.empty((n, 3)) for _ in range(5)]
        yaw = [np.full(n, self.yaw_angle), np.zeros(n), np.zeros(n)]
        for i, (spl, dur) in enumerate(zip(self.splines, self.durations, strict=True)):
            m = leg == i
            if m.any():
                s = np.clip((t[m] - edges[i]) / dur, 0.0, 1.0)
                for r in range(5):
                    d[r][m] = spl(s, nu=r) / dur**r
                if self.headings is not None:
                    for r in range(3):
                        yaw[r][m] = self.headings[i](s, nu=r) / dur**r
        if self.velocity_heading:
            yaw = self._velocity_yaw(t, d[1], d[2], d[3])
        return TrajectoryPoint(*d, *yaw)

    def _velocity_yaw(self, t, vel, acc, jerk) -> list[np.ndarray]:
        """``atan2(v2, v1)`` and its first two time derivatives.

        Where the planar speed is 0: the held angle and no rates; elsewhere on the branch of
        the unwrapped lap reference.
        """
        moving = planar_moving(vel, rel=MOVING_REL, floor=MOVING_FLOOR)
        rate, accel = velocity_angle_rates(vel, acc, jerk, moving)
        ref_t, ref = self._yaw_reference
        near = np.interp(t, ref_t, ref)
        wrapped = np.arctan2(vel[:, 1], vel[:, 0])
        ang = np.where(moving, wrapped + 2 * np.pi * np.round((near - wrapped) / (2 * np.pi)), near)
        return [ang, rate, accel]

    @cached_property
    def _yaw_reference(self) -> tuple[np.ndarray, np.ndarray]:
        """The unwrapped velocity angle on a 1 kHz grid (held where the planar speed is 0)."""
        t = np.linspace(0.0, self.duration, int(self.duration * 1000) + 2)
        vel = replace(self, velocity_heading=False).evaluate(t).vel
        return t, planar_angle(vel, planar_moving(vel, rel=MOVING_REL, floor=MOVING_FLOOR))

    def leg_at(self, t: np.ndarray) -> np.ndarray:
        """Index of the leg flown at each time ``t`` (s)."""
        return np.clip(np.searchsorted(self.edges, t, side="right") - 1, 0,
                       len(self.splines) - 1)

    def feasibility(self, *, limits: Limits, check_hz: float = 1000.0) -> Feasibility:
        """Rotor thrusts and limit violations on a ``check_hz`` grid over the lap."""
        t = np.linspace(0.0, self.duration, int(self.duration * check_hz) + 2)
        p = self.evaluate(t)
        st = States(t / self.duration, t, np.stack(p[:5]), np.stack(p[5:]))
        return check_states(st, self.duration, vehicle=self.vehicle, limits=limits)

    def stretched(self, factor: float) -> SplineTrajectory:
        """The same path flown ``factor`` times slower."""
        return replace(self, durations=self.durations * factor, meta=dict(self.meta))
