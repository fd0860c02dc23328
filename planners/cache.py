"""On-disk cache of planned reference trajectories.

Planning takes seconds; environments and evaluations need the same reference many times. A plan
is keyed by the course's content, the planner options and the toolkit version, stored as the
planner's ``.npz`` under ``$QUADRACE_CACHE`` (default ``~/.cache/quadrace/plans``), written
atomically, and loaded as a :class:`~planners.trajectory.SampledTrajectory`.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

from planners.planner import PlanOptions, plan
from planners.trajectory import load_trajectory
from quadrace_env.course import Course, course_digest, course_key, load_course

__all__ = ["cache_dir", "cached_plan", "course_digest"]


def cache_dir() -> Path:
    """The cache folder (``$QUADRACE_CACHE`` or ``~/.cache/quadrace/plans``)."""
    root = os.environ.get("QUADRACE_CACHE")
    return Path(root) if root else Path.home() / ".cache" / "quadrace" / "plans"


def cached_plan(course: str | Course, options: PlanOptions | None = None, *,
                refresh: bool = False):
    """Plan ``course`` with ``options`` once and reuse the saved trajectory afterwards.

    A shipped course (unchanged) with the options of a shipped reference gets the reference that
    ships with the package (:mod:`planners.references`), the same on every machine; anything
    else is planned here and cached as a :class:`~planners.trajectory.SampledTrajectory`.
    ``refresh`` re-plans (and skips the shipped reference).
    """
    from quadrace_env import __version__

    c = course if isinstance(course, Course) else load_course(course)
    opt = options or PlanOptions()
    if not refresh:
        from planners.references import shipped_reference

        shipped = shipped_reference(c, opt.layout, opt.heading, opt)
        if shipped is not None:  # a shipped course and options: the pinned reference
            return shipped
    key = hashlib.sha256(
        (course_key(c) + json.dumps(opt.as_task(), default=str) + __version__).encode()
    ).hexdigest()[:20]
    path = cache_dir() / f"{c.name}-{opt.layout}-{opt.heading}-{key}.npz"
    if path.is_dir():
        raise ValueError(f"plan cache entry {path} is a directory; remove it (or point "
                         "$QUADRACE_CACHE elsewhere)")
    if path.exists() and not refresh:
        try:
            return load_trajectory(path)
        except ValueError:  # truncated, corrupt or incomplete (read_npz reads it all)
            path.unlink(missing_ok=True)  # a corrupt cache entry is re-planned
    result = plan(c, opt)
    result.trajectory.save(path, meta={"course": c.name, "options": opt.as_task()})
    return load_trajectory(path)
