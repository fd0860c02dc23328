"""Procedural courses for the environments: ``course="random"``, one course per member.

With ``course="random"`` each member flies a course of
:func:`quadrace_env.random_course.random_course` (``course_kwargs``: ``gates``, ``obstacles``,
``hairpin_chance``, ``max_tilt_deg``) whose seed it draws, at every reset, from its episode
generator: the first draw of the episode is ``course_seed = lo + integers(hi - lo + 1)`` over
the ``course_seeds`` range ``(lo, hi)`` (inclusive; default ``(0, 999)``, the default bank of
``python -m planners bank``). ``reset(options={"course_seed": s})`` picks the course instead
(an int for every reset member, or one per member of a vector env). No global RNG is used: the
same episode seed gives the same course everywhere.

The observation and action spaces do not depend on the course: both tasks observe gates
relative to the vehicle (Race-v0: the next gate and the two after it, the finish repeated past
the last gate) or tracking errors (Track-v0), never a per-gate table, so a course of 1 gate
and one of :data:`~quadrace_env.course.MAX_GATES` share the spaces.

:class:`CourseTable` holds every course met so far (a slot each, kept for reuse) as
:class:`~quadrace_env.course_events.CourseMonitor` arrays, plus those arrays padded to the
longest course for the numpy gathers of the tasks (``(S, G + 1, ...)``, index ``[slot,
gate]``). The compiled kernels run once per distinct course among the members (members
grouped by slot), so a step costs about one kernel call per distinct course in the batch:
train on a modest ``course_seeds`` range for large batches.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from quadrace_env.course import Course
from quadrace_env.course_events import CourseMonitor
from quadrace_env.procedural import make_random_course

__all__ = ["DEFAULT_COURSE", "CourseTable", "course_table", "draw_course_seeds"]

#: the course both tasks fly when none is given (thesis Table 8.1)
DEFAULT_COURSE = "thesis-8.1"



def draw_course_seeds(idx: np.ndarray, rngs, options: dict | None,
                      seeds: tuple[int, int]) -> np.ndarray:
    """The course seed of each reset member ``idx`` (``(K,)``), see the module docstring.

    Raises:
        ValueError: ``options["course_seed"]`` is not an integer >= 0 (or a list of one per
            member).
    """
    forced = (options or {}).get("course_seed")
    if forced is None:
        lo, hi = seeds
        return np.array([lo + int(rngs[i].integers(hi - lo + 1)) for i in idx], dtype=np.int64)
    values = np.atleast_1d(np.asarray(forced))
    if values.size == 1:
        values = np.full(len(rngs), values.item())
    if (values.shape != (len(rngs),) or values.dtype.kind not in "iu"
            or np.any(values < 0)):
        raise ValueError(f"options['course_seed'] must be an integer >= 0, or one per member "
                         f"({len(rngs)}) (got {forced!r})")
    return values[idx].astype(np.int64)


def course_table(common, num: int, margin: float) -> tuple[CourseTable | None, np.ndarray]:
    """A core's :class:`CourseTable` (``None`` for a fixed course) and its members' course seeds.

    ``common`` is the cores' validated kwargs (:class:`quadrace_env.envs.base.CommonKwargs`); with
    ``course="random"`` its course (that of the first seed) takes slot 0, and every member
    starts on it until its first reset; a fixed course's members have course seed ``-1``.
    """
    seeds = np.full(num, -1, dtype=np.int64)
    if not common.random_course:
        return None, seeds
    table = CourseTable(num, margin=margin, course_kwargs=common.course_kwargs)
    table.seed_slot[common.course_seeds[0]] = table.add(common.course)
    seeds[:] = common.course_seeds[0]
    return table, seeds


class CourseTable:
    """Every course the members have flown, a slot each (see the module docstring).

    Attributes: ``monitors`` (a :class:`CourseMonitor` per slot, batch size 0: only its
    arrays are used), ``slot`` ``(N,)`` each member's slot, padded ``centres``
    ``(S, G + 1, 3)``, ``rotations`` ``(S, G + 1, 3, 3)``, ``inner`` ``(S, G + 1)``,
    ``n_gates`` ``(S,)``, ``lo``/``hi`` ``(S, 3)``; a padded gate past a course's finish
    repeats its finish.
    """

    def __init__(self, num: int, *, margin: float, course_kwargs: Mapping | None):
        self.margin = margin
        self.course_kwargs = dict(course_kwargs or {})
        self.courses: list[Course] = []
        self.monitors: list[CourseMonitor] = []
        self.seed_slot: dict[int, int] = {}
        self.slot = np.zeros(num, dtype=np.int64)
        self.next_gate = np.zeros(num, dtype=np.int64)
        self.missed = np.zeros(num, dtype=bool)

    def slot_of(self, seed: int) -> int:
        """The slot of course seed ``seed`` (the course generated on first use)."""
        s = self.seed_slot.get(int(seed))
        if s is None:
            course = make_random_course(int(seed), self.course_kwargs)
            s = self.add(course)
            self.seed_slot[int(seed)] = s
        return s

    def add(self, course: Course) -> int:
        """Give ``course`` a slot and re-pad the tables; returns the slot."""
        self.courses.append(course)
        self.monitors.append(CourseMonitor(course, 0, margin=self.margin))
        g = max(m.n_gates for m in self.monitors) + 1
        def pad(name, shape_tail):
            out = np.empty((len(self.monitors), g) + shape_tail)
            for s, m in enumerate(self.monitors):
                a = getattr(m, name)
                out[s, :a.shape[0]] = a
                out[s, a.shape[0]:] = a[-1]
            return out
        self.centres = pad("centres", (3,))
        self.rotations = pad("rotations", (3, 3))
        self.inner = pad("inner", ())
        self.n_gates = np.array([m.n_gates for m in self.monitors], dtype=np.int64)
        self.lo = np.array([m.lo for m in self.monitors])
        self.hi = np.array([m.hi for m in self.monitors])
        return len(self.monitors) - 1

    def groups(self):
        """``(monitor, members)`` for each slot that members fly now (members ``(K,)``)."""
        order = np.argsort(self.slot, kind="stable")
        slots, starts = np.unique(self.slot[order], return_index=True)
        for s, part in zip(slots, np.split(order, starts[1:]), strict=True):
            yield self.monitors[s], part

    def update(self, p0: np.ndarray, p1: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`CourseMonitor.update` for every member on its own course (grouped by slot)."""
        n = p0.shape[0]
        passed = np.empty(n, dtype=bool)
        collision = np.empty(n, dtype=bool)
        outside = np.empty(n, dtype=bool)
        for mon, part in self.groups():
            mon.next_gate = self.next_gate[part]
            mon.missed = np.zeros(part.size, dtype=bool)
            passed[part], collision[part], outside[part] = mon.update(p0[part], p1[part])
            self.next_gate[part] = mon.next_gate
            self.missed[part] = mon.missed
        return passed, collision, outside


