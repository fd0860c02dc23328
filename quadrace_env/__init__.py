"""QuadRace core: vehicle model, batched rigid-body dynamics, flatness, gates and courses.

A pure numpy math core (thesis: Jamieson 2018, ch. 2 and 7.1). Frames: inertial NED (``e3``
down), body FRD, thrust along ``-b3``; SI units. The Gymnasium environments build on this core;
importing the package registers ``quadrace/Race-v0`` and ``quadrace/Track-v0``
(:mod:`quadrace_env.envs`).
"""

from quadrace_env.course import (
    Boundary,
    Course,
    CourseError,
    Gate,
    Sphere,
    available_courses,
    collision_region_from_hoop,
    load_course,
)
from quadrace_env.dynamics import DivergenceError, QuadState, hover_state, rollout, step
from quadrace_env.flatness import FlatnessSingularityError, FlatOutput, inverse_dynamics
from quadrace_env.registration import register_envs
from quadrace_env.vehicle import LAYOUT_NAMES, Layout, Vehicle, load_layouts, load_vehicle

__version__ = "0.1.0"

register_envs()

__all__ = [
    "Boundary",
    "Course",
    "CourseError",
    "DivergenceError",
    "FlatOutput",
    "FlatnessSingularityError",
    "Gate",
    "LAYOUT_NAMES",
    "Layout",
    "QuadState",
    "Sphere",
    "Vehicle",
    "available_courses",
    "collision_region_from_hoop",
    "hover_state",
    "inverse_dynamics",
    "load_course",
    "load_layouts",
    "load_vehicle",
    "rollout",
    "step",
]
