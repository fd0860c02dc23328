"""RRT with the sub-Riemannian single-velocity curves as the local planner (thesis ch. 4).

Each iteration draws a target (the goal with probability ``goal_bias``, else uniformly in the
sampling box), picks the tree node nearest to it in Euclidean distance (eq. 4.3), and connects
them with the parametric optimisation of eq. 3.80 posed in that node's body frame (the curve
leaves the node along its first body axis, so the path's velocity is continuous: C^1 joins, as
the thesis notes). The discretised analytic curve is checked against the spherical obstacles;
a collision-free segment joins the tree and contributes ``nodes_per_segment`` nodes along it.
The search ends when a segment reaches the goal, or after ``max_iterations`` with status
``budget_exhausted`` — never a hang.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from planners.subriemannian import SolveStatus, SRCurve, SRTrajectory, solve_position

__all__ = ["RRTResult", "rrt", "TABLE_4_1"]

#: Table 4.1: sphere centres (m) and radii (m), e^s frame
TABLE_4_1 = np.array([
    [1.6, 4.4, 1.8, 1.0], [1.0, -3.0, 4.0, 1.0], [5.0, 0.0, 3.0, 1.0], [-1.4, 5.0, 2.0, 1.0],
    [-4.0, 1.0, 3.0, 1.0], [-1.0, -2.0, 1.5, 1.0], [1.0, 1.0, 3.1, 1.0], [3.0, 3.0, 3.1, 1.0],
    [-3.0, 1.0, -1.0, 1.0], [1.0, -3.0, -1.0, 1.0],
])


@dataclass(frozen=True, eq=False)
class RRTResult:
    """Outcome of :func:`rrt`.

    Attributes:
        status: ``"reached"``, ``"budget_exhausted"`` or ``"invalid_input"``.
        message: what happened.
        trajectory: the path as an :class:`SRTrajectory` (None unless reached).
        iterations: iterations used.
        segments: segments on the path.
        path_length: m (NaN unless reached).
        tree_segments: segments in the tree.
        solve_time_s: wall time.
        tree: list of tree segments (:class:`SRCurve`, for plotting).
    """

    status: str
    message: str
    trajectory: SRTrajectory | None
    iterations: int
    segments: int
    path_length: float
    tree_segments: int
    solve_time_s: float
    tree: list


def _collision_free(curve: SRCurve, obstacles: np.ndarray, lo, hi, step: float) -> bool:
    n = max(20, int(np.ceil(curve.length / step)) + 1)
    pts = curve.position(np.linspace(0.0, curve.duration, n))
    if np.any(pts < lo) or np.any(pts > hi):
        return False
    if len(obstacles) == 0:
        return True
    d = np.linalg.norm(pts[:, None, :] - obstacles[None, :, :3], axis=-1)
    return not bool(np.any(d <= obstacles[None, :, 3]))


def rrt(goal, obstacles=TABLE_4_1, *, rng: np.random.Generator, start=(0.0, 0.0, 0.0),
        rot0=None, weights: dict | None = None, goal_bias: float = 0.1,
        bounds=((-6.0, -6.0, -3.0), (8.0, 8.0, 8.0)), max_iterations: int = 1000,
        goal_tol: float = 1e-2, nodes_per_segment: int = 4, max_segment_time: float = 15.0,
        collision_step: float = 0.05) -> RRTResult:
    """Plan from ``start`` (attitude ``rot0``, default ``I``) to ``goal`` (see module docstring).

    Args:
        goal: ``(3,)`` goal position, m (``e^s`` frame).
        obstacles: ``(K, 4)`` spheres ``[x1, x2, x3, r]`` (default Table 4.1).
        rng: all sampling comes from this generator.
        start: start position, m.
        rot0: start attitude (default ``I``).
        weights: single-velocity curve weights (``nu1`` m/s, ``c``); default ``nu1 = 1``,
            ``c = 20``.
        goal_bias: probability of drawing the goal as the target.
        bounds: sampling (and allowed) box, m.
        max_iterations: iteration budget.
        goal_tol: distance at which the goal counts as reached, m.
        nodes_per_segment: nodes added along each accepted segment.
        max_segment_time: longest segment, s (bounds the local optimisation).
        collision_step: spacing of the collision check along a segment, m.
    """
    t0 = time.perf_counter()
    weights = dict({"nu1": 1.0, "c": 20.0}, **(weights or {}))
    lo, hi = (np.asarray(b, dtype=float) for b in bounds)
    goal = np.asarray(goal, dtype=float)
    obstacles = np.asarray(obstacles, dtype=float).reshape(-1, 4)
    if not (0.0 <= goal_bias <= 1.0) or max_iterations < 1 or nodes_per_segment < 1:
        return RRTResult("invalid_input", "need 0 <= goal_bias <= 1, max_iterations >= 1 and "
                         "nodes_per_segment >= 1", None, 0, 0, float("nan"), 0, 0.0, [])
    if not (weights.get("c", 1.0) > 0 and weights.get("nu1", 1.0) > 0):
        return RRTResult("invalid_input", f"weights must be > 0 (got {weights})", None, 0, 0,
                         float("nan"), 0, 0.0, [])
    inside = np.linalg.norm(goal - obstacles[:, :3], axis=-1) <= obstacles[:, 3]
    if np.any(inside) or np.any(goal < lo) or np.any(goal > hi):
        return RRTResult("invalid_input", "the goal lies inside an obstacle or outside the box",
                         None, 0, 0, float("nan"), 0, 0.0, [])
    # node arrays: position, attitude, parent segment, time on it
    pos = [np.asarray(start, dtype=float)]
    rot = [np.eye(3) if rot0 is None else np.asarray(rot0, dtype=float)]
    node_seg: list[tuple[int, float]] = [(-1, 0.0)]
    segs: list[SRCurve] = []
    seg_parent: list[int] = []  # node each segment starts from
    for it in range(1, max_iterations + 1):
        to_goal = rng.random() < goal_bias
        target = goal if to_goal else rng.uniform(lo, hi)
        p = np.asarray(pos)
        k = int(np.argmin(np.linalg.norm(p - target, axis=-1)))
        local = rot[k].T @ (target - pos[k])
        res = solve_position(local, kind="single", weights=weights, tol=goal_tol,
                             t_max=max_segment_time)
        if res.status != SolveStatus.CONVERGED:
            continue
        curve = res.curve.moved(pos[k], rot[k])
        if not _collision_free(curve, obstacles, lo, hi, collision_step):
            continue
        segs.append(curve)
        seg_parent.append(k)
        s = len(segs) - 1
        times = curve.duration * np.arange(1, nodes_per_segment + 1) / nodes_per_segment
        for tt, x, r in zip(times, curve.position(times), curve.attitude(times), strict=True):
            pos.append(x)
            rot.append(r)
            node_seg.append((s, float(tt)))
        if np.linalg.norm(curve.position([curve.duration])[0] - goal) <= goal_tol:
            chain = []
            node = len(pos) - 1
            while node_seg[node][0] >= 0:
                si, tt = node_seg[node]
                chain.append((si, tt))
                node = seg_parent[si]
            chain.reverse()
            parts = [_truncate(segs[si], tt) for si, tt in chain]
            traj = SRTrajectory(parts)
            return RRTResult("reached", f"goal reached after {it} iterations", traj, it,
                             len(parts), traj.length, len(segs), time.perf_counter() - t0, segs)
    return RRTResult("budget_exhausted", f"no path to the goal within {max_iterations} "
                     "iterations (raise max_iterations or goal_bias, or check that the goal is "
                     "reachable)", None, max_iterations, 0, float("nan"), len(segs),
                     time.perf_counter() - t0, segs)


def _truncate(curve: SRCurve, t_end: float) -> SRCurve:
    return SRCurve(curve.kind, curve.mu0, float(t_end), curve.inv_mass, curve.inv_inertia,
                   curve.nu0, curve.w, curve.axis, curve.theta_rate, curve.beta, curve.origin,
                   curve.rot0)
