"""Clearance rows of the waypoint-parameter path stage: out of the gates' rings and the spheres.

Thesis 2.1.6 and 2.2.2: a gate's collision region is the ring between its inner and outer radius
over its length, an obstacle a sphere. In the gate's frame a point ``q`` is clear of the ring
when ``(q1, |(q2, q3)|)`` lies outside the rectangle ``[-length/2, length/2] x [r_in, r_out]``:
in the opening, beside the slab or outside the outer radius. The signed distance to that
(convex) rectangle is continuously differentiable outside it, so one smooth row per sample,
``distance >= margin``, covers the three ways round without choosing one. A sphere's row is
``|p - c|^2 - (r + margin)^2 >= 0``. The margin is at most the start's own clearance, so the
start meets every row.

Samples are placed by their fraction of the segment between two waypoints, ``tau_i + f
(tau_{i+1} - tau_i)``, so they move with the waypoint parameters and stay near the part of the
course they guard (a gate's waypoint is its centre, whatever its parameter).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planners.path_sensitivity import tau_derivatives
from planners.virtual import VirtualPath
from quadrace_env.course import Course

__all__ = ["Clearance", "GATE_MARGIN", "OBSTACLE_MARGIN", "ring_distance"]

GATE_MARGIN = 0.05  # m kept clear of each gate's ring
OBSTACLE_MARGIN = 0.05  # m kept outside each sphere
NEAR = 0.5  # m: a sample of the starting path this close to a ring or a sphere gets a row
SAMPLES = 1001  # tau samples of the starting path searched for those (10 cm apart on 100 m)
_RADIAL_EPS = 1e-3  # m: |(q2, q3)| smoothed at the gate's axis, where the path crosses it


@dataclass(frozen=True, eq=False)
class Clearance:
    """Rows that keep a path clear of rings and spheres, at segment-relative samples.

    Attributes:
        segment: ``(S,)`` the segment ``i`` of each sample (between waypoints ``i`` and ``i + 1``).
        fraction: ``(S,)`` its place in the segment, ``f`` in ``[0, 1]``.
        ring: ``(S,)`` True for a gate's ring, False for a sphere.
        rotation: ``(S, 3, 3)`` the gate's frame (identity for a sphere).
        centre: ``(S, 3)`` the gate's or sphere's centre.
        size: ``(S, 3)`` half length, inner and outer radius (sphere: radius, 0, 0).
        margin: ``(S,)`` the clearance each row asks for.
    """

    segment: np.ndarray
    fraction: np.ndarray
    ring: np.ndarray
    rotation: np.ndarray
    centre: np.ndarray
    size: np.ndarray
    margin: np.ndarray

    @classmethod
    def around(cls, path: VirtualPath, course: Course, tau: np.ndarray | None = None,
               near: float = NEAR, gates=None, spheres=None) -> Clearance:
        """Rows for the samples of ``path`` within ``near`` of each ring or sphere.

        ``tau`` (default :data:`SAMPLES` even ones) are the samples searched; ``gates`` and
        ``spheres`` (default all) the indices of the gates and obstacles they guard against.
        With ``near`` infinite every sample gets a row, with the full margin (a cut).
        """
        cut = not np.isfinite(near)
        tau = np.linspace(0.0, 1.0, SAMPLES) if tau is None else np.asarray(tau, float)
        pts = path(tau)
        parts: list[tuple] = []  # (samples, ring, rotation, centre, size, margin)
        for g in range(len(course.gates)) if gates is None else gates:
            gate = course.gates[g]
            size = np.array([0.5 * gate.length, gate.inner_radius, gate.outer_radius])
            dist = ring_distance(gate.local(pts), size)[0]
            i = np.arange(len(tau)) if cut else np.flatnonzero((dist > 0.0) & (dist <= near))
            parts.append((i, True, gate.rotation, gate.position, size,
                          GATE_MARGIN if cut else np.minimum(GATE_MARGIN, dist[i])))
        for o in range(len(course.obstacles)) if spheres is None else spheres:
            sph = course.obstacles[o]
            dist = np.linalg.norm(pts - sph.centre, axis=1) - sph.radius
            i = np.arange(len(tau)) if cut else np.flatnonzero((dist > 0.0) & (dist <= near))
            parts.append((i, False, np.eye(3), sph.centre, np.array([sph.radius, 0.0, 0.0]),
                          OBSTACLE_MARGIN if cut else np.minimum(OBSTACLE_MARGIN, dist[i])))
        seg, frac = _segment_fraction(path.tau, tau)
        index = np.concatenate([np.zeros(0, int)] + [p[0] for p in parts])
        count = [len(p[0]) for p in parts]

        def stack(j, shape, dtype=float):
            return np.concatenate([np.zeros((0,) + shape, dtype)]
                                  + [np.broadcast_to(p[j], (n,) + shape)
                                     for p, n in zip(parts, count, strict=True)])

        return cls(seg[index], frac[index], stack(1, (), bool), stack(2, (3, 3)),
                   stack(3, (3,)), stack(4, (3,)), stack(5, ()))

    def __len__(self) -> int:
        return len(self.segment)

    def extend(self, other: Clearance) -> Clearance:
        """These rows and ``other``'s."""
        return Clearance(*(np.concatenate([getattr(self, f), getattr(other, f)])
                           for f in ("segment", "fraction", "ring", "rotation", "centre", "size",
                                     "margin")))

    def cut(self, path: VirtualPath, course: Course) -> Clearance:
        """These rows and one at each sample where ``path`` enters a ring or a sphere."""
        tau = np.linspace(0.0, 1.0, 4 * SAMPLES)
        pts = path(tau)
        out = self
        for hits, ring in ((course.gate_collisions(pts), True),
                           (course.obstacle_collisions(pts), False)):
            for k in np.flatnonzero(hits.any(axis=0)):
                out = out.extend(Clearance.around(path, course, tau[hits[:, k]], near=np.inf,
                                                  gates=[k] if ring else [],
                                                  spheres=[] if ring else [k]))
        return out

    def samples(self, path: VirtualPath) -> np.ndarray:
        """``(S,)``: where the rows read ``path`` (its waypoint parameters place them)."""
        t = path.tau
        return t[self.segment] + self.fraction * (t[self.segment + 1] - t[self.segment])

    def rows(self, path: VirtualPath) -> np.ndarray:
        """``(S,)``: each row's value, ``>= 0`` where clear by its margin."""
        return self._value_and_gradient(path(self.samples(path)))[0]

    def jacobian(self, path: VirtualPath) -> np.ndarray:
        """``(S, W - 2)``: the rows' exact derivatives in the interior waypoint parameters.

        ``d p(s) / d tau_j`` is the path's move at fixed ``s`` plus ``P'(s) d s / d tau_j``.
        """
        s = self.samples(path)
        nt = len(path.tau) - 2
        if not len(s):
            return np.zeros((0, nt))
        d_pos = tau_derivatives(path, s, max_order=0)[:, 0]  # (nt, S, 3)
        slope = path(s, 1)
        for end, weight in ((self.segment, 1.0 - self.fraction),
                            (self.segment + 1, self.fraction)):
            j = end - 1  # interior parameters only: tau_0 and tau_W-1 stay at 0 and 1
            ok = (j >= 0) & (j < nt)
            d_pos[j[ok], np.flatnonzero(ok)] += slope[ok] * weight[ok, None]
        return self.moves(path(s), d_pos).T

    def moves(self, pos: np.ndarray, d_pos: np.ndarray) -> np.ndarray:
        """``(C, S)``: the rows' moves under ``C`` moves ``d_pos`` ``(C, S, 3)`` of the positions."""
        grad = self._value_and_gradient(pos)[1]  # (S, 3) in the world frame
        return np.einsum("sa,csa->cs", grad, d_pos)

    def _value_and_gradient(self, pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        q = np.einsum("sab,sa->sb", self.rotation, pos - self.centre)  # R^T (p - c)
        dist, g_local = ring_distance(q, self.size)
        value = np.where(self.ring, dist - self.margin,
                         np.sum(q**2, axis=1) - (self.size[:, 0] + self.margin) ** 2)
        g_local = np.where(self.ring[:, None], g_local, 2.0 * q)
        return value, np.einsum("sab,sb->sa", self.rotation, g_local)


def ring_distance(q: np.ndarray, size: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Signed distance of gate-frame points ``q`` to the ring, and its gradient in ``q``.

    The ring is the rectangle ``|q1| <= size_0``, ``size_1 <= rho <= size_2`` in ``(q1, rho)``;
    outside a convex set the distance is C^1, inside it is minus the depth.
    """
    rho = np.sqrt(q[..., 1] ** 2 + q[..., 2] ** 2 + _RADIAL_EPS**2)
    size = np.broadcast_to(size, q.shape)
    half, r_in, r_out = size[..., 0], size[..., 1], size[..., 2]
    mid, width = 0.5 * (r_in + r_out), 0.5 * (r_out - r_in)
    z = np.stack([q[..., 0], rho - mid], axis=-1)
    d = np.abs(z) - np.stack(np.broadcast_arrays(half, width), axis=-1)
    sign = np.where(z >= 0.0, 1.0, -1.0)
    out = np.maximum(d, 0.0)
    norm = np.linalg.norm(out, axis=-1)
    outside = norm > 0.0
    depth = d.max(axis=-1)
    g2 = np.where(outside[..., None], out / np.where(outside, norm, 1.0)[..., None],
                  np.eye(2)[np.argmax(d, axis=-1)]) * sign
    dist = np.where(outside, norm, depth)
    grad = np.stack([g2[..., 0], g2[..., 1] * q[..., 1] / rho, g2[..., 1] * q[..., 2] / rho],
                    axis=-1)
    return dist, grad


def _segment_fraction(knots: np.ndarray, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    seg = np.clip(np.searchsorted(knots, tau, side="right") - 1, 0, len(knots) - 2)
    return seg, (tau - knots[seg]) / (knots[seg + 1] - knots[seg])
