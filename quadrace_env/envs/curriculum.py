"""A training curriculum on the gates: openings widened, then narrowed back to the real ones.

``env.set_opening(radius)`` (both Race-v0 shells; ``train``'s ``[curriculum]`` schedules it)
widens every gate's opening to at least ``radius`` m: the pass test and the collision tube's
inner wall use ``max(own, radius)`` (the tube vanishes where that reaches the outer radius).
``None`` restores the course's gates.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from quadrace_env.course import Course

__all__ = ["check_opening", "widen_openings"]


def check_opening(radius: float | None) -> float | None:
    """``radius`` if ``None`` or a positive number of m, else a ``ValueError``."""
    if radius is not None:
        r = float(radius)
        if not (np.isfinite(r) and r > 0):
            raise ValueError(f"opening radius must be a positive number of m (got {radius!r})")
    return radius


def widen_openings(courses: Sequence[Course], monitors: Sequence, radius: float | None,
                   table=None) -> None:
    """Set each course's monitor's inner radii to ``max(own, radius)`` (``None``: its own).

    ``table``: a :class:`~quadrace_env.envs.courses.CourseTable` whose padded ``inner`` array
    mirrors the monitors (``course="random"``).
    """
    for course, mon in zip(courses, monitors, strict=True):
        own = np.array([g.inner_radius for g in course.gates])
        mon.inner[:-1] = own if radius is None else np.maximum(own, float(radius))
    if table is not None:
        for s, mon in enumerate(monitors):
            table.inner[s, :mon.inner.size] = mon.inner
