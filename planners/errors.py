"""Errors and status codes shared by the planners."""

from __future__ import annotations

__all__ = ["PlannerError"]


class PlannerError(ValueError):
    """A planning step failed; ``status`` is a short machine-readable code.

    Codes used: ``ill_conditioned`` (linear system), ``wsa_limit`` (Waypoint Selection Algorithm
    gave up on a gate), ``heading_infeasible`` (no heading inside the tolerance band),
    ``infeasible`` (constraints cannot be met), ``unconverged`` (a direct refinement asked
    to stop at an unconverged first solve).
    """

    def __init__(self, message: str, *, status: str = "failed", gate: int | None = None):
        super().__init__(message)
        self.status = status
        self.gate = gate
