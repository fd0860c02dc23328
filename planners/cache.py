"""On-disk cache of planned reference trajectories.

Planning takes seconds; environments and evaluations need the same reference many times. A plan
is keyed by the course's content, the planner options and the toolkit version, stored as the
planner's ``.npz`` under ``$QUADRACE_CACHE`` (default ``~/.cache/quadrace/plans``), and loaded
as a :class:`~quadrace_env.trajectory.SampledTrajectory`.

An entry is written atomically (a hidden temporary file renamed into place), so a plan killed
at any moment leaves either no entry or a whole one, never a half-written file under the
entry's name; an entry that does not read back whole (truncated, corrupt) is re-planned. A
write that fails (a full disk, a read-only cache) is a warning, and the plan is used uncached.

A write killed between its temporary file and the rename (a SIGKILL, a power cut) leaves the
hidden temporary file (``.<entry>.<random>.tmp.npz``). It is never read: entry names never start
with a dot, and a lookup opens only its entry's exact name. Each plan that misses the cache
removes those older than :data:`~quadrace_env.io.STALE_AFTER_S` (an hour untouched: a live
write by another process, a Ray worker sharing the cache, renames its file within seconds).
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import warnings
from pathlib import Path

from planners.planner import PlanOptions, plan
from quadrace_env.course import Course, course_digest, course_key, load_course
from quadrace_env.io import remove_stale_temporaries
from quadrace_env.trajectory import SampledTrajectory, Trajectory, load_trajectory

__all__ = ["cache_dir", "cached_plan", "course_digest", "entry_path", "plan_reference"]


def cache_dir() -> Path:
    """The cache folder (``$QUADRACE_CACHE`` or ``~/.cache/quadrace/plans``)."""
    root = os.environ.get("QUADRACE_CACHE")
    return Path(root) if root else Path.home() / ".cache" / "quadrace" / "plans"


def entry_path(course: Course, options: PlanOptions, *, root: str | Path | None = None) -> Path:
    """Where the plan of ``course`` with ``options`` is cached.

    The name starts with the course's name made safe for a file name (a name such as
    ``"../x"`` stays in the cache folder) and ends with a digest of the course's content, the
    options and the toolkit version. ``root``: another folder than :func:`cache_dir` (a
    reference bank's, :mod:`planners.bank`).
    """
    from quadrace_env import __version__

    key = hashlib.sha256(
        (course_key(course) + json.dumps(options.as_task(), default=str) + __version__).encode()
    ).hexdigest()[:20]
    label = re.sub(r"[^A-Za-z0-9_.-]+", "_", course.name).lstrip(".")[:60] or "course"
    folder = cache_dir() if root is None else Path(root)
    return folder / f"{label}-{options.layout}-{options.heading}-{key}.npz"


def cached_plan(course: str | Course, options: PlanOptions | None = None, *,
                refresh: bool = False, root: str | Path | None = None):
    """Plan ``course`` with ``options`` once and reuse the saved trajectory afterwards.

    A shipped course (unchanged) with the options of a shipped reference gets the reference that
    ships with the package (:mod:`planners.references`), the same on every machine; anything
    else is planned here and cached as a :class:`~quadrace_env.trajectory.SampledTrajectory`.
    ``refresh`` re-plans (and skips the shipped reference); ``root`` caches in that folder
    instead of :func:`cache_dir`.

    Raises:
        ValueError: the entry's path is a folder (the message says to remove it).
    """
    c = course if isinstance(course, Course) else load_course(course)
    opt = options or PlanOptions()
    if not refresh:
        from planners.references import shipped_reference

        shipped = shipped_reference(c, opt.layout, opt.heading, opt)
        if shipped is not None:  # a shipped course and options: the pinned reference
            return shipped
    path = entry_path(c, opt, root=root)
    if path.is_dir():
        raise ValueError(f"plan cache entry {path} is a directory; remove it (or point "
                         "$QUADRACE_CACHE elsewhere)")
    if path.exists() and not refresh:
        try:
            return load_trajectory(path)
        except ValueError:  # truncated, corrupt or incomplete (read_npz reads it all)
            path.unlink(missing_ok=True)  # a corrupt cache entry is re-planned
    remove_stale_temporaries(path.parent)  # what killed writes left (never read)
    result = plan(c, opt)
    meta = {"course": c.name, "options": opt.as_task()}
    try:
        result.trajectory.save(path, meta=meta)
    except OSError as exc:  # the plan is good; only the cache cannot keep it
        cause = (f"{path.parent} is a file, not a folder" if path.parent.is_file()
                 else exc.strerror or exc)  # mkdir's "File exists" would not say which
        warnings.warn(f"plan cache: cannot write {path} ({cause}); the plan is "
                      "used without caching it (free space, or point $QUADRACE_CACHE at a "
                      "writable folder)", RuntimeWarning, stacklevel=2)
        arrays = result.trajectory.sample(1e-3)  # what the entry would hold
        return SampledTrajectory(arrays["t"], arrays, {**meta, "lap_time": result.lap_time})
    return load_trajectory(path)


def plan_reference(course: str | Course, *, layout: str = "standard", heading: str = "fixed",
                   thrust_max: float | None = None) -> Trajectory:
    """:func:`cached_plan` with the default options but these three.

    What a tracking evaluation needs: this package's entry in the core's extension point
    :data:`quadrace_env.registration.REFERENCE_PLANNERS` (``pyproject.toml``).
    """
    return cached_plan(course, PlanOptions(layout=layout, heading=heading,
                                           thrust_max=thrust_max))
