"""Per-step course events for a batch: gate passages in order, collisions, leaving the box.

:class:`CourseMonitor` keeps each member's next gate and, after every control step, evaluates
for the segment ``p0 -> p1`` of every member, in one compiled pass:

* passage of the member's next gate, as :meth:`quadrace_env.course.Gate.passage` (crossing the
  gate plane along ``+b_h1`` inside the inner radius); the member's next gate then advances;
* a miss of the member's next gate (its plane crossed along ``+b_h1`` outside the opening);
* collision with any gate's hollow cylinder or any spherical obstacle, as
  :meth:`quadrace_env.course.Course.in_collision`, at points every ``CHORD_STEP`` m along the
  chord ``p0 -> p1`` (so a slow control rate cannot step over a gate wall) and at ``p1``;
* ``p1`` outside the axis-aligned box ``[lo, hi]``.

``tests/unit/quadrace_env/envs/test_envs.py`` checks the compiled pass against those
:class:`~quadrace_env.course.Course` methods on random segments (it is the large-batch form of
the same geometry; in numpy the ``(N, 3, 3)`` gathers and per-gate transforms were a third of a
16k-member step).
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from quadrace_env.course import Course
from quadrace_env.kernels import BatchKernel

__all__ = ["CourseMonitor", "CHORD_STEP", "BOUNDS_MARGIN"]

#: spacing (m) of the collision samples along each control step's chord
CHORD_STEP = 0.05
#: default margin (m) of the course box around the course's bounds (the envs' ``bounds_margin``)
BOUNDS_MARGIN = 3.0


@njit(cache=True, inline="always")
def _events_member(b, p0, p1, next_gate, centres, rotations, inner, outer, length, n_gates,
                   obs_c, obs_r, lo, hi, chord_step, passed, collision, outside, missed
                   ):  # pragma: no cover - compiled
    g = next_gate[b]
    passed[b] = False
    missed[b] = False
    if g < n_gates:
        r = rotations[g]
        u0 = p0[b, 0] - centres[g, 0]
        u1 = p0[b, 1] - centres[g, 1]
        u2 = p0[b, 2] - centres[g, 2]
        w0 = p1[b, 0] - centres[g, 0]
        w1 = p1[b, 1] - centres[g, 1]
        w2 = p1[b, 2] - centres[g, 2]
        a0 = u0 * r[0, 0] + u1 * r[1, 0] + u2 * r[2, 0]
        a1 = w0 * r[0, 0] + w1 * r[1, 0] + w2 * r[2, 0]
        if a0 < 0.0 and a1 >= 0.0:
            s = -a0 / (a1 - a0)
            y0 = u0 * r[0, 1] + u1 * r[1, 1] + u2 * r[2, 1]
            z0 = u0 * r[0, 2] + u1 * r[1, 2] + u2 * r[2, 2]
            y1 = w0 * r[0, 1] + w1 * r[1, 1] + w2 * r[2, 1]
            z1 = w0 * r[0, 2] + w1 * r[1, 2] + w2 * r[2, 2]
            if np.hypot(y0 + s * (y1 - y0), z0 + s * (z1 - z0)) < inner[g]:
                passed[b] = True
                next_gate[b] = g + 1
            else:
                missed[b] = True
    # collision regions along the chord p0 -> p1, sampled every <= CHORD_STEP m (a slow
    # control rate at speed would otherwise step over a 0.5 m gate wall); a gate or obstacle
    # whose bounding sphere the whole chord misses (by more than 1 um, far above round-off)
    # is skipped, so only the near ones are sampled
    d0 = p1[b, 0] - p0[b, 0]
    d1 = p1[b, 1] - p0[b, 1]
    d2 = p1[b, 2] - p0[b, 2]
    dd = d0 * d0 + d1 * d1 + d2 * d2
    seg = np.sqrt(dd)
    n_sub = max(1, int(np.ceil(seg / chord_step)))
    hit = False
    for k in range(n_gates + obs_c.shape[0]):
        gate = k < n_gates
        if gate:
            c0, c1, c2 = centres[k, 0], centres[k, 1], centres[k, 2]
            reach = np.sqrt(0.25 * length[k] * length[k] + outer[k] * outer[k]) + 1e-6
        else:
            c0, c1, c2 = obs_c[k - n_gates, 0], obs_c[k - n_gates, 1], obs_c[k - n_gates, 2]
            reach = obs_r[k - n_gates] + 1e-6
        s = 0.0
        if dd > 0.0:
            s = min(1.0, max(0.0, ((c0 - p0[b, 0]) * d0 + (c1 - p0[b, 1]) * d1
                                   + (c2 - p0[b, 2]) * d2) / dd))
        e0 = p0[b, 0] + s * d0 - c0
        e1 = p0[b, 1] + s * d1 - c1
        e2 = p0[b, 2] + s * d2 - c2
        if e0 * e0 + e1 * e1 + e2 * e2 > reach * reach:
            continue
        for j in range(1, n_sub + 1):
            f = j / n_sub
            q0 = p0[b, 0] + f * (p1[b, 0] - p0[b, 0])
            q1 = p0[b, 1] + f * (p1[b, 1] - p0[b, 1])
            q2 = p0[b, 2] + f * (p1[b, 2] - p0[b, 2])
            if gate:
                r = rotations[k]
                u0 = q0 - centres[k, 0]
                u1 = q1 - centres[k, 1]
                u2 = q2 - centres[k, 2]
                ax = u0 * r[0, 0] + u1 * r[1, 0] + u2 * r[2, 0]
                y = u0 * r[0, 1] + u1 * r[1, 1] + u2 * r[2, 1]
                z = u0 * r[0, 2] + u1 * r[1, 2] + u2 * r[2, 2]
                rad = np.hypot(y, z)
                if abs(ax) <= 0.5 * length[k] and rad >= inner[k] and rad <= outer[k]:
                    hit = True
            else:
                u0 = q0 - obs_c[k - n_gates, 0]
                u1 = q1 - obs_c[k - n_gates, 1]
                u2 = q2 - obs_c[k - n_gates, 2]
                if np.sqrt(u0 * u0 + u1 * u1 + u2 * u2) <= obs_r[k - n_gates]:
                    hit = True
    collision[b] = hit
    out = False
    for j in range(3):
        if p1[b, j] < lo[j] or p1[b, j] > hi[j]:
            out = True
    outside[b] = out


# serial and threaded variants, picked by batch size (quadrace_env.kernels)
@njit(cache=True)
def _events_serial(p0, p1, next_gate, centres, rotations, inner, outer, length, n_gates, obs_c,
                   obs_r, lo, hi, chord_step, passed, collision, outside, missed
                   ):  # pragma: no cover - compiled
    for b in range(p0.shape[0]):
        _events_member(b, p0, p1, next_gate, centres, rotations, inner, outer, length, n_gates,
                       obs_c, obs_r, lo, hi, chord_step, passed, collision, outside, missed)


@njit(cache=True, parallel=True)
def _events_parallel(p0, p1, next_gate, centres, rotations, inner, outer, length, n_gates, obs_c,
                     obs_r, lo, hi, chord_step, passed, collision, outside, missed
                     ):  # pragma: no cover - compiled
    for b in prange(p0.shape[0]):
        _events_member(b, p0, p1, next_gate, centres, rotations, inner, outer, length, n_gates,
                       obs_c, obs_r, lo, hi, chord_step, passed, collision, outside, missed)


_EVENTS = BatchKernel("events.update", _events_serial, _events_parallel)


class CourseMonitor:
    """Each member's next gate and the per-step events (see the module docstring).

    Index ``G`` (the number of gates) is the finish, a pseudo-gate with ``R = I`` that is never
    "passed". Attributes: ``centres`` ``(G + 1, 3)``, ``rotations`` ``(G + 1, 3, 3)``,
    ``next_gate`` ``(N,)``, ``lo``/``hi`` the box (course bounds plus ``margin`` m).
    """

    def __init__(self, course: Course, num: int, *, margin: float):
        gates = course.gates
        self.n_gates = len(gates)
        self.centres = np.array([g.position for g in gates] + [course.finish.position])
        self.rotations = np.array([g.rotation for g in gates] + [np.eye(3)])
        self.inner = np.array([g.inner_radius for g in gates] + [np.inf])
        self.outer = np.array([g.outer_radius for g in gates] + [np.inf])
        self.length = np.array([g.length for g in gates] + [0.0])
        self.obstacle_centres = np.array([o.centre for o in course.obstacles]).reshape(-1, 3)
        self.obstacle_radii = np.array([o.radius for o in course.obstacles], dtype=float)
        self.lo, self.hi = course.bounds(margin)
        self.next_gate = np.zeros(num, dtype=np.int64)
        self.missed = np.zeros(num, dtype=bool)

    def update(self, p0: np.ndarray, p1: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(passed, collision, outside)`` masks for segments ``p0 -> p1`` (``(N, 3)``).

        Also sets :attr:`missed`: the segment crossed the next gate's plane, in its passing
        direction, outside the opening (around the gate or through its wall).
        """
        n = p0.shape[0]
        passed = np.empty(n, dtype=bool)
        collision = np.empty(n, dtype=bool)
        outside = np.empty(n, dtype=bool)
        _EVENTS.select(n)(np.ascontiguousarray(p0), np.ascontiguousarray(p1), self.next_gate,
                          self.centres, self.rotations, self.inner, self.outer, self.length,
                          self.n_gates, self.obstacle_centres, self.obstacle_radii, self.lo,
                          self.hi, CHORD_STEP, passed, collision, outside, self.missed)
        return passed, collision, outside
