"""Waypoints through gates: the Waypoint Selection Algorithm (thesis 5.2.1, Figure 5.3).

Gate centres become waypoints. For each gate in order, the part of the virtual path between the
neighbouring gates (or the start/finish) is checked densely against the gate's collision region;
a collision before the gate centre asks for an *entry* correction waypoint, one after it for an
*exit* waypoint. A correction waypoint sits at ``x_h -/+ r d(sigma)``, where the direction
``d(sigma)`` starts at the path's velocity direction ``v`` at the gate centre (sigma = 0, the
smallest change of shape) and rotates about ``b_W3 = b_h1 x v`` towards the gate axis ``b_h1``,
reaching it at ``sigma_max = acos(v . b_h1)`` (eq. 5.16). Each collision advances sigma by
``sigma_max / sigma_steps``; past ``sigma_max`` sigma resets to zero and the offset ``r`` grows by
``offset_step``, up to ``max_offset``, beyond which a :class:`~planners.errors.PlannerError`
names the gate. After every change the waypoint parameters are re-optimised (warm started).
A path that passes a gate backwards (``v . b_h1 <= 0``) is treated as an entry collision.

Spherical obstacles (2.1.6) get the same treatment after each sweep over the gates: where the
path enters a sphere, a *detour* waypoint goes at the deepest sample pushed out sideways (across
the path's direction) to ``radius + clearance``; each further hit of the same sphere next to it
moves it out by another ``clearance``, up to ``max_offset`` beyond the radius, beyond which a
:class:`~planners.errors.PlannerError` names the obstacle. A sphere over the start, the finish
or a gate's centre is refused before any path is solved (:func:`check_obstacles`).

The "simple approach" of 5.2.3 puts an entry and an exit waypoint on every gate's axis at a
fixed offset, for comparison.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from planners.errors import PlannerError
from planners.tau import optimise_tau
from planners.threads import single_threaded
from planners.virtual import Basis, Kind, VirtualPath
from quadrace_env.course import Course

__all__ = ["WaypointSet", "select_waypoints", "simple_waypoints", "centre_waypoints",
           "path_collisions", "check_obstacles"]

#: detour waypoints placed or moved per obstacle and sweep before the WSA gives up on it
MAX_DETOUR_MOVES = 24


@dataclass(frozen=True, eq=False)
class WaypointSet:
    """Waypoints chosen for a course and the virtual path through them.

    Attributes:
        positions: ``(W, 3)`` waypoint positions, m (NED).
        kinds: per waypoint ``"start"``, ``"gate"``, ``"entry"``, ``"exit"``, ``"obstacle"`` (a
            detour round a sphere) or ``"finish"``.
        gate_index: ``(W,)`` gate each waypoint belongs to (-1 for start, finish and detours).
        path: the optimised :class:`~planners.virtual.VirtualPath`.
        method: ``"wsa"``, ``"simple"`` or ``"centres"``.
        iterations: path solves the method needed (1 for a single solve).
        collision_free: dense check of the final path against every gate region and obstacle.
        wall_time: seconds.
    """

    positions: np.ndarray
    kinds: tuple[str, ...]
    gate_index: np.ndarray
    path: VirtualPath
    method: str
    iterations: int
    collision_free: bool
    wall_time: float

    @property
    def gate_tau(self) -> np.ndarray:
        """``(G,)`` virtual-domain parameter of each gate centre."""
        return self.path.tau[np.array([k == "gate" for k in self.kinds])]


def path_collisions(path: VirtualPath, course: Course, samples: int = 4001) -> np.ndarray:
    """``(samples, G + O)`` boolean: dense samples of ``path`` in gate regions, then spheres."""
    pts = path(np.linspace(0.0, 1.0, samples))
    return np.concatenate([course.gate_collisions(pts), course.obstacle_collisions(pts)], axis=1)


def check_obstacles(course: Course) -> None:
    """Refuse a course whose obstacles no path can avoid.

    That is a sphere over the start, the finish or a gate's centre.

    Raises:
        PlannerError: ``status="obstacle"``, naming the obstacle and what it covers.
    """
    for o, sph in enumerate(course.obstacles):
        where = (f"obstacle {o} (centre {np.round(sph.centre, 3).tolist()} m, radius "
                 f"{sph.radius:g} m)")
        for name, point in (("the start", course.start.position),
                            ("the finish", course.finish.position)):
            if np.linalg.norm(point - sph.centre) <= sph.radius:
                raise PlannerError(f"{where} covers {name} {np.round(point, 3).tolist()}; no "
                                   "path can avoid it: move or shrink the obstacle",
                                   status="obstacle")
        for g, gate in enumerate(course.gates):
            gap = np.linalg.norm(gate.position - sph.centre)
            if gap <= sph.radius:
                raise PlannerError(f"{where} covers gate {g}'s opening (centre "
                                   f"{np.round(gate.position, 3).tolist()} m); no path can pass "
                                   "the gate: move or shrink the obstacle", status="obstacle",
                                   gate=g)


def _solve(positions, start, end, tau0, kind, basis) -> VirtualPath:
    return optimise_tau(positions, start, end, tau0=tau0, kind=kind, basis=basis).path


def _base(course: Course):
    pos = [course.start.position] + [g.position for g in course.gates] + [course.finish.position]
    kinds = ["start"] + ["gate"] * len(course.gates) + ["finish"]
    gidx = [-1] + list(range(len(course.gates))) + [-1]
    return pos, kinds, gidx


def _conditions(course: Course, start, end):
    s = course.start.derivatives if start is None else start
    e = course.finish.derivatives if end is None else end
    return s, e


@single_threaded
def centre_waypoints(
    course: Course,
    *,
    start: np.ndarray | None = None,
    end: np.ndarray | None = None,
    kind: Kind = "polynomial",
    basis: Basis = "chebyshev",
) -> WaypointSet:
    """Only the gate centres as waypoints (the first iteration of the WSA)."""
    t0 = time.perf_counter()
    pos, kinds, gidx = _base(course)
    s, e = _conditions(course, start, end)
    path = _solve(np.array(pos), s, e, None, kind, basis)
    free = not path_collisions(path, course).any()
    return WaypointSet(np.array(pos), tuple(kinds), np.array(gidx), path, "centres", 1, free,
                       time.perf_counter() - t0)


@single_threaded
def simple_waypoints(
    course: Course,
    *,
    offset: float | None = None,
    start: np.ndarray | None = None,
    end: np.ndarray | None = None,
    kind: Kind = "polynomial",
    basis: Basis = "chebyshev",
) -> WaypointSet:
    """The 'simple approach' (5.2.3): entry/exit waypoints on each gate's axis at ``offset``.

    ``offset`` defaults to each gate's length (m from the centre).
    """
    t0 = time.perf_counter()
    pos, kinds, gidx = [course.start.position], ["start"], [-1]
    for i, g in enumerate(course.gates):
        r = g.length if offset is None else offset
        pos += [g.position - r * g.axis, g.position, g.position + r * g.axis]
        kinds += ["entry", "gate", "exit"]
        gidx += [i, i, i]
    pos.append(course.finish.position)
    kinds.append("finish")
    gidx.append(-1)
    s, e = _conditions(course, start, end)
    path = _solve(np.array(pos), s, e, None, kind, basis)
    free = not path_collisions(path, course).any()
    return WaypointSet(np.array(pos), tuple(kinds), np.array(gidx), path, "simple", 1, free,
                       time.perf_counter() - t0)


def _direction(v_hat: np.ndarray, axis: np.ndarray, sigma: float) -> np.ndarray:
    """``d(sigma)``: ``v_hat`` rotated by ``sigma`` towards ``axis`` about ``axis x v_hat``."""
    rot_axis = np.cross(axis, v_hat)
    n = np.linalg.norm(rot_axis)
    if n < 1e-9:  # already along (or against) the gate axis: go straight to the axis
        return axis.copy()
    sigma_max = float(np.arccos(np.clip(v_hat @ axis, -1.0, 1.0)))
    # rotating ``axis`` by +angle about axis x v moves it towards v; use the remaining angle
    return Rotation.from_rotvec(rot_axis / n * (sigma_max - sigma)).apply(np.array(axis))


@single_threaded
def select_waypoints(
    course: Course,
    *,
    start: np.ndarray | None = None,
    end: np.ndarray | None = None,
    kind: Kind = "polynomial",
    basis: Basis = "chebyshev",
    sigma_steps: int = 3,
    offset: float | None = None,
    offset_step: float | None = None,
    max_offset: float | None = None,
    samples: int = 4001,
    max_passes: int = 3,
) -> WaypointSet:
    """Waypoint Selection Algorithm (5.2.1).

    Args:
        course: the course (gates in order).
        start: ``(4, 3)`` virtual-domain derivative conditions at tau = 0; default the course's
            time-domain ones (equal for rest-to-rest; see :func:`planners.virtual.virtual_conditions`).
        end: same at tau = 1.
        kind: path kind (``"polynomial"`` or ``"piecewise"``).
        basis: polynomial basis.
        sigma_steps: rotation steps from the velocity direction to the gate axis.
        offset: first correction offset ``r`` (m); default the gate length.
        offset_step: offset increment (m); default half the gate length (an obstacle's detour:
            half its radius).
        max_offset: largest offset before giving up (m); default 6 x the outer radius (an
            obstacle's detour: 6 x its radius beyond its surface).
        samples: dense samples of tau for the collision checks.
        max_passes: sweeps over all gates (a later correction can disturb an earlier gate).

    Raises:
        PlannerError: ``status="wsa_limit"`` naming the gate whose correction exceeded
            ``max_offset``; ``status="obstacle"`` naming an obstacle no detour clears.
    """
    t0 = time.perf_counter()
    if sigma_steps < 1:
        raise ValueError(f"sigma_steps must be >= 1 (got {sigma_steps})")
    check_obstacles(course)
    s_cond, e_cond = _conditions(course, start, end)
    pos, kinds, gidx = _base(course)
    pos = [np.asarray(p, dtype=float) for p in pos]
    owner = [-1] * len(pos)  # the obstacle a detour waypoint goes round
    tau = np.linspace(0.0, 1.0, len(pos))
    path = _solve(np.array(pos), s_cond, e_cond, tau, kind, basis)
    iterations = 1
    tau_grid = np.linspace(0.0, 1.0, samples)

    def gate_row(g: int) -> int:
        return next(i for i, (k, j) in enumerate(zip(kinds, gidx, strict=True)) if k == "gate" and j == g)

    for _ in range(max_passes):
        for g, gate in enumerate(course.gates):
            for side in ("entry", "exit"):
                state = None  # (v_hat, sigma_index, offset)
                while True:
                    row = gate_row(g)
                    t_gate = path.tau[row]
                    gates_tau = [path.tau[i] for i, k in enumerate(kinds) if k == "gate"]
                    prev_t = gates_tau[g - 1] if g > 0 else 0.0
                    next_t = gates_tau[g + 1] if g + 1 < len(gates_tau) else 1.0
                    lo, hi = (prev_t, t_gate) if side == "entry" else (t_gate, next_t)
                    window = tau_grid[(tau_grid >= lo) & (tau_grid <= hi)]
                    hit = gate.in_collision(path(window)).any() if window.size else False
                    vel = path(t_gate, 1)
                    speed = np.linalg.norm(vel)
                    backwards = speed > 0 and vel @ gate.axis <= 0
                    if not hit and not (side == "entry" and backwards):
                        break
                    r0 = gate.length if offset is None else offset
                    dr = 0.5 * gate.length if offset_step is None else offset_step
                    r_max = 6.0 * gate.outer_radius if max_offset is None else max_offset
                    if state is None:
                        v_hat = vel / speed if speed > 0 else gate.axis.copy()
                        state = [v_hat, 0, r0]
                        has = any(k == side and j == g for k, j in zip(kinds, gidx, strict=True))
                        if has:  # an earlier pass placed one: keep moving it
                            state[1] = 1
                    else:
                        state[1] += 1
                        if state[1] > sigma_steps:
                            state[1] = 0
                            state[2] += dr
                    if state[2] > r_max:
                        raise PlannerError(
                            f"gate {g}: the Waypoint Selection Algorithm found no collision-free "
                            f"{side} waypoint within an offset of {r_max:.2f} m; check the gate's "
                            "position and orientation against its neighbours",
                            status="wsa_limit",
                            gate=g,
                        )
                    v_hat, k_sigma, r = state
                    sigma_max = float(np.arccos(np.clip(v_hat @ gate.axis, -1.0, 1.0)))
                    d = _direction(v_hat, gate.axis, sigma_max * k_sigma / sigma_steps)
                    point = gate.position - r * d if side == "entry" else gate.position + r * d
                    existing = [i for i, (k, j) in enumerate(zip(kinds, gidx, strict=True))
                                if k == side and j == g]
                    tau_list = list(path.tau)
                    if existing:
                        pos[existing[0]] = point
                    else:
                        at = row if side == "entry" else row + 1
                        nb = tau_list[at - 1] if side == "entry" else tau_list[at]
                        new_t = t_gate - 0.3 * (t_gate - nb) if side == "entry" else (
                            t_gate + 0.3 * (nb - t_gate))
                        pos.insert(at, point)
                        kinds.insert(at, side)
                        owner.insert(at, -1)
                        gidx.insert(at, g)
                        tau_list.insert(at, new_t)
                    path = _solve(np.array(pos), s_cond, e_cond, np.array(tau_list), kind, basis)
                    iterations += 1
        for o, sph in enumerate(course.obstacles):
            reach = 6.0 * sph.radius if max_offset is None else max_offset
            clear = 0.5 * sph.radius if offset_step is None else offset_step
            for _fix in range(MAX_DETOUR_MOVES + 1):
                pts = path(tau_grid)
                depth = sph.radius - np.linalg.norm(pts - sph.centre, axis=1)
                k = int(np.argmax(depth))
                if depth[k] < 0.0:
                    break
                if _fix == MAX_DETOUR_MOVES:
                    raise PlannerError(
                        f"obstacle {o} (centre {np.round(sph.centre, 3).tolist()} m, radius "
                        f"{sph.radius:g} m): the path still enters it after "
                        f"{MAX_DETOUR_MOVES} detour moves; move or shrink it, or give the gates "
                        "near it more room", status="obstacle")
                tau_list = list(path.tau)
                at = int(np.searchsorted(path.tau, tau_grid[k]))
                near = [i for i in (at - 1, at) if kinds[i] == "obstacle" and owner[i] == o]
                if near:  # a detour of this sphere beside the hit: move it further out
                    i = near[0]
                    out = pos[i] - sph.centre
                    dist = np.linalg.norm(out) + clear
                    if dist > sph.radius + reach:
                        raise PlannerError(
                            f"obstacle {o} (centre {np.round(sph.centre, 3).tolist()} m, radius "
                            f"{sph.radius:g} m): the Waypoint Selection Algorithm found no path "
                            f"round it within {reach:.2f} m of its surface; move or shrink it, "
                            "or give the gates near it more room", status="obstacle")
                    pos[i] = sph.centre + dist * out / np.linalg.norm(out)
                else:
                    pos.insert(at, sph.centre + (sph.radius + clear) * _sideways(
                        pts[k] - sph.centre, path(tau_grid[k], 1)))
                    kinds.insert(at, "obstacle")
                    gidx.insert(at, -1)
                    owner.insert(at, o)
                    tau_list.insert(at, float(np.clip(tau_grid[k], tau_list[at - 1] + 1e-3,
                                                      tau_list[at] - 1e-3)))
                path = _solve(np.array(pos), s_cond, e_cond, np.array(tau_list), kind, basis)
                iterations += 1
        if not path_collisions(path, course, samples).any():
            break
    free = not path_collisions(path, course, samples).any()
    return WaypointSet(np.array(pos), tuple(kinds), np.array(gidx), path, "wsa", iterations, free,
                       time.perf_counter() - t0)


def _sideways(offset: np.ndarray, velocity: np.ndarray) -> np.ndarray:
    """Unit direction of ``offset`` (centre to path sample) across ``velocity``.

    A path through the centre turns to the horizontal side (or any side of a vertical path).
    """
    v = velocity / max(np.linalg.norm(velocity), 1e-12)
    across = offset - (offset @ v) * v
    if np.linalg.norm(across) < 1e-6:
        across = np.cross(v, [0.0, 0.0, 1.0])
        if np.linalg.norm(across) < 1e-6:
            across = np.array([1.0, 0.0, 0.0])
    return across / np.linalg.norm(across)
