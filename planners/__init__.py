"""QuadRace planners: reference trajectories through gate courses (thesis ch. 5).

Pure numpy/scipy; depends only on :mod:`quadrace_env`'s core.

Public API:
    * :func:`solve_path`, :func:`optimise_tau`, :class:`VirtualPath` — virtual-domain paths
      ``P(tau)`` (polynomial as in the thesis, or piecewise C^4+ splines) and the
      waypoint-parameter optimisation of eq. 5.4.
    * :func:`select_waypoints` (Waypoint Selection Algorithm), :func:`simple_waypoints`,
      :func:`centre_waypoints` and :class:`WaypointSet`.
    * :func:`fixed_heading`, :func:`velocity_heading`, :func:`optimise_heading` and
      :class:`HeadingProfile` — heading ``theta(tau)`` with derivatives up to 4.
    * :class:`PlannerError` — failures with a ``status`` code.

Example:
    >>> import numpy as np
    >>> from planners import select_waypoints, optimise_heading
    >>> from quadrace_env import load_course
    >>> ws = select_waypoints(load_course("thesis-5.2-single-gate"))
    >>> ws.collision_free, ws.kinds
    (True, ('start', 'entry', 'gate', 'exit', 'finish'))
    >>> ws.path.derivatives(np.linspace(0, 1, 5)).shape   # P..P'''' at 5 tau values
    (5, 5, 3)
"""

from planners.errors import PlannerError
from planners.heading import (
    HeadingProfile,
    HeadingResult,
    fixed_heading,
    optimise_heading,
    velocity_angle,
    velocity_heading,
)
from planners.tau import TauResult, optimise_tau
from planners.virtual import VirtualPath, solve_path, virtual_conditions
from planners.wsa import WaypointSet, centre_waypoints, select_waypoints, simple_waypoints

__all__ = [
    "HeadingProfile",
    "HeadingResult",
    "PlannerError",
    "TauResult",
    "VirtualPath",
    "WaypointSet",
    "centre_waypoints",
    "fixed_heading",
    "optimise_heading",
    "optimise_tau",
    "select_waypoints",
    "simple_waypoints",
    "solve_path",
    "velocity_angle",
    "velocity_heading",
    "virtual_conditions",
]
