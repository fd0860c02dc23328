"""The environments' kwargs: types, ranges and the bounds every environment shares.

A bad kwarg is refused when the environment is built, with a ``ValueError`` naming it and what
to give (or :class:`EnvKwargError`, a ``TypeError`` too, for an unknown kwarg or one of the
wrong type). The bounds keep every episode finite and its observations inside their spaces.
"""

from __future__ import annotations

import inspect
import numbers
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from quadrace_env.course import Course, CourseError, load_course
from quadrace_env.integrator import MAX_POSITION

__all__ = ["MAX_COURSE_EXTENT", "MAX_CONTROL_HZ", "MAX_SIM_HZ", "MAX_SUBSTEPS", "RANDOMIZABLE",
           "EnvKwargError", "check_kwargs", "core_kwargs", "check_choice", "check_positive",
           "check_distance", "check_range", "check_course_extent", "episode_steps",
           "load_env_course"]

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


def check_kwargs(env_class: type, kwargs: dict, extra: tuple[str, ...] = ()) -> None:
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
                         "quadrace_env.envs.kwargs.MAX_COURSE_EXTENT)")
    return v


def check_range(kwarg: str, value: Any, *, zero_low: bool = False) -> tuple[float, float]:
    """``(low, high)``: two finite numbers ``0 < low <= high``, else a ``ValueError``.

    ``zero_low``: ``low`` may be 0 (a wind speed range reaching still air; ``high`` > 0).
    """
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"{kwarg} must be a (low, high) pair of numbers (got {value!r})") from None
    ok = (0 <= lo <= hi and hi > 0) if zero_low else 0 < lo <= hi
    if not (np.isfinite(lo) and np.isfinite(hi) and ok):
        rule = "0 <= low <= high, high > 0" if zero_low else "0 < low <= high"
        raise ValueError(f"{kwarg} must satisfy {rule} (got {value!r})")
    return lo, hi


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
                              "(quadrace_env.envs.kwargs.MAX_COURSE_EXTENT): move it nearer the "
                              "origin")
    return course


def load_env_course(course: str | Course) -> Course:
    """A course by name, file or object, finite and within :data:`MAX_COURSE_EXTENT`."""
    if not isinstance(course, Course):
        try:
            course = load_course(course)
        except (FileNotFoundError, CourseError) as exc:
            raise ValueError(f"course={str(course)!r}: {exc}") from None
    return check_course_extent(course)
