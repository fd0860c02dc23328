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
from dataclasses import asdict
from pathlib import Path

from planners.planner import PlanOptions, plan
from planners.trajectory import SampledTrajectory, load_trajectory
from quadrace_env.course import Course, load_course

__all__ = ["cache_dir", "cached_plan"]


def cache_dir() -> Path:
    """The cache folder (``$QUADRACE_CACHE`` or ``~/.cache/quadrace/plans``)."""
    root = os.environ.get("QUADRACE_CACHE")
    return Path(root) if root else Path.home() / ".cache" / "quadrace" / "plans"


def _course_key(course: Course) -> str:
    parts = [course.name, course.start.conditions().tolist(), course.finish.conditions().tolist()]
    parts += [[g.position.tolist(), g.euler_deg.tolist(), g.inner_radius, g.outer_radius,
               g.length] for g in course.gates]
    return json.dumps(parts, default=str)


def cached_plan(course: str | Course, options: PlanOptions | None = None, *,
                refresh: bool = False) -> SampledTrajectory:
    """Plan ``course`` with ``options`` once and reuse the saved trajectory afterwards."""
    from quadrace_env import __version__

    c = course if isinstance(course, Course) else load_course(course)
    opt = options or PlanOptions()
    key = hashlib.sha256(
        (_course_key(c) + json.dumps(asdict(opt), default=str) + __version__).encode()
    ).hexdigest()[:20]
    path = cache_dir() / f"{c.name}-{opt.layout}-{opt.heading}-{key}.npz"
    if path.exists() and not refresh:
        try:
            return load_trajectory(path)
        except ValueError:
            path.unlink(missing_ok=True)  # a corrupt cache entry is re-planned
    result = plan(c, opt)
    result.trajectory.save(path, meta={"course": c.name, "options": asdict(opt)})
    return load_trajectory(path)
