"""Procedural courses by seed: the one builder, seed ranges, kwargs and the courses to fly.

:func:`make_random_course` is :func:`quadrace_env.random_course.random_course` with its kwargs
checked; the environments (``course="random"``), the reference bank (``python -m planners bank``) and the
evaluations (``--course random --course-seeds A-B``) all build their courses through it, so one
seed and one set of kwargs give one course, and one cache key, everywhere.
"""

from __future__ import annotations

import json
from collections.abc import Mapping

import numpy as np

from quadrace_env.course import Course, CourseError, load_course
from quadrace_env.random_course import random_course

__all__ = ["RANDOM", "DEFAULT_COURSE_SEEDS", "COURSE_KWARGS", "MAX_SEEDS", "check_course_seeds",
           "make_random_course", "parse_seed_range", "parse_course_kwargs", "evaluation_courses"]

#: the ``course`` value that selects procedural courses
RANDOM = "random"
#: default ``course_seeds`` range (inclusive): the default bank of ``python -m planners bank``
DEFAULT_COURSE_SEEDS = (0, 999)
#: the kwargs of :func:`~quadrace_env.random_course.random_course` a course may be given
COURSE_KWARGS = ("gates", "obstacles", "hairpin_chance", "max_tilt_deg")
#: most seeds one range may name (a thousand plans take hours already)
MAX_SEEDS = 100_000


def check_course_seeds(course_seeds) -> tuple[int, int]:
    """``(lo, hi)``: an inclusive range of integer seeds ``0 <= lo <= hi``.

    Raises:
        ValueError: naming ``course_seeds`` and the form it takes.
    """
    if course_seeds is None:
        return DEFAULT_COURSE_SEEDS
    try:
        lo, hi = course_seeds
        ok = all(isinstance(v, int | np.integer) and not isinstance(v, bool) for v in (lo, hi))
    except (TypeError, ValueError):
        ok = False
    if not ok or not 0 <= lo <= hi:
        raise ValueError(f"course_seeds must be (lo, hi), integers with 0 <= lo <= hi (got "
                         f"{course_seeds!r}); e.g. course_seeds=(0, 999)")
    return int(lo), int(hi)


def make_random_course(seed: int, course_kwargs: Mapping | None) -> Course:
    """``random_course(seed, **course_kwargs)``; a bad kwarg raises naming ``course_kwargs``."""
    kwargs = dict(course_kwargs or {})
    unknown = sorted(set(kwargs) - set(COURSE_KWARGS))
    if unknown:
        raise ValueError(f"course_kwargs: unknown key(s) {unknown}; allowed: "
                         f"{', '.join(COURSE_KWARGS)} (see "
                         "quadrace_env.random_course.random_course)")
    try:
        return random_course(int(seed), **kwargs)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"course='random', course_kwargs={kwargs}: {exc}") from None


def parse_seed_range(text: str, option: str = "--seeds") -> range:
    """``"A-B"`` (inclusive, ``0 <= A <= B``) or ``"A"`` as a range of seeds.

    Raises:
        ValueError: naming ``option`` and the form it takes.
    """
    try:
        a, _, b = str(text).partition("-")
        lo, hi = int(a), int(b) if b else int(a)
    except ValueError:
        lo, hi = -1, -1
    if not 0 <= lo <= hi:
        raise ValueError(f"{option} {text!r}: give FIRST-LAST, integers with 0 <= FIRST <= LAST "
                         "(e.g. 0-999)")
    if hi - lo + 1 > MAX_SEEDS:
        raise ValueError(f"{option} {text!r} names {hi - lo + 1} seeds; at most "
                         f"{MAX_SEEDS} at once: give a shorter range")
    return range(lo, hi + 1)


def parse_course_kwargs(text: str | None, option: str = "--course-kwargs") -> dict:
    """A JSON object given to ``option`` (``None``: ``{}``): course kwargs, plan options.

    Raises:
        ValueError: not JSON, not an object (naming ``option``).
    """
    if text is None:
        return {}
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{option} {text!r} is not JSON ({exc.msg}); give an object such as "
                         "'{\"gates\": 6, \"obstacles\": 1}'") from None
    if not isinstance(value, dict):
        raise ValueError(f"{option} {text!r} is not a JSON object; give one such as "
                         "'{\"gates\": 6}'")
    return value


def evaluation_courses(course: str | None, course_seeds: str | None,
                       course_kwargs: Mapping | None = None) -> list[dict]:
    """The env kwargs of each course an evaluation flies (``--course``, ``--course-seeds``).

    ``course`` ``None``: ``[{}]`` (the run's or command's own course); a shipped name or a TOML
    file: ``[{"course": course}]``; ``"random"``: one entry per seed of ``course_seeds``
    (``"A-B"``, inclusive), each a ``course="random"`` pool of that seed alone
    (``course_seeds=(s, s)``), so every episode on it flies that course.

    Raises:
        ValueError: a bad ``--course`` or ``--course-seeds`` (naming the option and the fix).
    """
    if course is None or course != RANDOM:
        if course_seeds is not None:
            raise ValueError(f"--course-seeds {course_seeds!r} picks procedural courses; give "
                             "--course random with it (or drop --course-seeds)")
        if course is None:
            return [{}]
        try:
            load_course(course)
        except (CourseError, FileNotFoundError) as exc:
            raise ValueError(f"--course {course!r}: {exc}; give a shipped course name, a course "
                             "TOML file or random") from None
        return [{"course": course}]
    if course_seeds is None:
        raise ValueError("--course random needs --course-seeds FIRST-LAST (e.g. 5000-5019: "
                         "the procedural course seeds to fly)")
    seeds = parse_seed_range(course_seeds, option="--course-seeds")
    make_random_course(seeds[0], course_kwargs)  # checks the kwargs before any episode
    return [{"course": RANDOM, "course_seeds": (s, s), "course_kwargs": dict(course_kwargs or {})}
            for s in seeds]
