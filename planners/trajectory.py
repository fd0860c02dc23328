"""The planner's exact trajectory: the virtual path, heading and mapping composed in time.

The trajectory type, its protocol and the ``.npz`` file format are the core's
(:mod:`quadrace_env.trajectory`); this adds the implementation the staged planner returns.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from planners.heading import HeadingProfile
from planners.mapping import Mapping, time_derivatives
from planners.virtual import VirtualPath
from quadrace_env.course import Course
from quadrace_env.trajectory import TrajectoryBase, TrajectoryPoint
from quadrace_env.vehicle import Vehicle

__all__ = ["MappedTrajectory"]


@dataclass(frozen=True, eq=False)
class MappedTrajectory(TrajectoryBase):
    """The planner's exact trajectory: ``x(t) = P(tau(t))`` with ``dt/dtau = lambda(tau)``."""

    path: VirtualPath
    heading: HeadingProfile
    mapping: Mapping
    vehicle: Vehicle
    course: Course | None = None
    meta: dict = field(default_factory=dict)

    @property
    def duration(self) -> float:
        """Lap time T, s."""
        return self.mapping.duration

    def evaluate(self, t: np.ndarray) -> TrajectoryPoint:
        """States at ``t`` (s), exact through the chain rule (eqs. 6.3-6.7)."""
        t = np.clip(np.atleast_1d(np.asarray(t, dtype=float)), 0.0, self.duration)
        tau = self.mapping.tau_at(t)
        lam = self.mapping.derivatives(tau, 3)
        x = time_derivatives(self.path.derivatives(tau, 4), lam)
        y = time_derivatives(self.heading.derivatives(tau, 2), lam)
        return TrajectoryPoint(*x, *y)
