"""Errors and status codes shared by the planners."""

from __future__ import annotations

__all__ = ["PlannerError", "BudgetExceeded", "require_casadi"]


class PlannerError(ValueError):
    """A planning step failed; ``status`` is a short machine-readable code.

    Codes used: ``ill_conditioned`` (linear system), ``wsa_limit`` (Waypoint Selection Algorithm
    gave up on a gate), ``heading_infeasible`` (no heading inside the tolerance band),
    ``infeasible`` (constraints cannot be met), ``unbounded`` (no lower bound on the lap),
    ``unconverged`` (a direct refinement asked
    to stop at an unconverged first solve), ``obstacle`` (a sphere no path avoids),
    ``collision`` (the lap enters a gate ring or a sphere), ``budget`` (the plan's time budget
    ran out; the message names the stage).
    """

    def __init__(self, message: str, *, status: str = "failed", gate: int | None = None):
        super().__init__(message)
        self.status = status
        self.gate = gate


class BudgetExceeded(Exception):
    """Raised inside a stage when the plan's time budget is spent.

    Deliberately not a :class:`PlannerError`: the stages catch those to try another step, and
    this one must reach :func:`planners.planner.plan`, which reports it as a ``PlannerError``
    with ``status="budget"`` naming the stage.
    """

    def __init__(self, stage: str):
        super().__init__(stage)
        self.stage = stage


def require_casadi():
    """Import CasADi (the ``direct`` method and the time-optimal solver) or name the extra."""
    from quadrace_env.symbolic import require_casadi as core_require

    try:
        return core_require()
    except ModuleNotFoundError as exc:
        raise PlannerError(str(exc), status="missing_dependency") from exc
