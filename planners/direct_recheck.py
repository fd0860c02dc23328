"""The direct method's independent re-check and the cuts it feeds back.

Each round's trajectory is re-checked at ``check_hz`` (numpy inverse dynamics, limits,
heading cone and floor, collisions); the worst instant of every violating run becomes a new
sample (:func:`sample_cuts`) and every colliding run a half-space cut (:func:`wall_cuts`).
:func:`settle` re-times a lap the cuts left slightly infeasible and :func:`verify` says what
still fails.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from planners.direct_nlp import WALLS, planar_split, speed_floor
from planners.errors import PlannerError
from planners.feasibility import Feasibility, Limits
from planners.retime import doubling_offsets, stretch_until
from planners.spline_trajectory import SplineTrajectory
from quadrace_env.course import Course

__all__ = ["Recheck", "heading_violation", "recheck", "sample_cuts", "settle", "verify",
           "wall_cuts", "worst_violations"]

NEAR_JOINT = 0.2  # s: a collision this close to a leg's own gate passage is the tube's wall
HEADING_CHECK_TOL = 1e-6  # m/s: the re-check's tolerance on the heading cone and floor
SETTLE_STRETCH = 1.02  # the most a lap is re-timed to clear a re-check violation the cuts left
#: :func:`settle`'s factors: 1 -+ 1e-6 2^k, the faster first, up to SETTLE_STRETCH either way
SETTLE_RETIMING = doubling_offsets(1e-6, SETTLE_STRETCH - 1.0)


class Recheck(NamedTuple):
    """One independent re-check of a round's trajectory at ``check_hz``.

    Computed once per round and shared by the thrust cuts, the collision cuts and the final
    verification (and returned as the plan's check).
    """

    feasibility: Feasibility
    violation: np.ndarray  # (N,) worst of rotor limits (N), speed, acceleration, heading cone
    # and floor (m/s); inf if singular
    hits: np.ndarray  # (N, gates + obstacles) collision flags

    @property
    def t(self) -> np.ndarray:
        """``(N,)`` the re-check's times, s."""
        return self.feasibility.states.t

    @property
    def pos(self) -> np.ndarray:
        """``(N, 3)`` the positions at those times, m (NED)."""
        return self.feasibility.states.x[0]


def heading_violation(traj, *, tol: float, min_planar_speed: float, speed_ramp: float,
                      t: np.ndarray) -> np.ndarray:
    """``(N,)`` how far the heading at ``t`` is outside the cone or below the speed floor, m/s.

    ``max(|side| - tan(tol) fwd, floor(t) - fwd)`` with ``side``/``fwd`` the planar velocity
    across/along ``b1d`` and ``floor(t) = min_planar_speed min(1, t / speed_ramp)^5``: positive
    where violated.
    """
    p = traj.evaluate(t)
    fwd, side = planar_split(np.cos(p.yaw), np.sin(p.yaw), p.vel[:, 0], p.vel[:, 1])
    floor = speed_floor(t, min_planar_speed, speed_ramp)
    return np.maximum(np.abs(side) - np.tan(tol) * fwd, floor - fwd)


def recheck(traj: SplineTrajectory, course: Course, limits: Limits, check_hz: float,
            cone: dict | None = None) -> Recheck:
    """``traj`` re-checked at ``check_hz``: limits, heading cone and floor, collisions.

    Independent of the NLP's samples (numpy inverse dynamics); a singular instant reads as
    violated (inf), so the cuts and :func:`verify` see it.
    """
    f = traj.feasibility(limits=limits, check_hz=check_hz)
    pos = f.states.x[0]
    hits = np.concatenate([course.gate_collisions(pos), course.obstacle_collisions(pos)], axis=1)
    viol = [f.thrust_violation, f.speed_violation, f.accel_violation]
    if cone is not None:
        viol.append(heading_violation(traj, tol=cone["tol"], min_planar_speed=cone["floor"],
                                      speed_ramp=cone["ramp"], t=f.states.t)
                    - HEADING_CHECK_TOL)
    viol = np.maximum.reduce(viol)
    return Recheck(f, np.where(np.isnan(viol), np.inf, viol), hits)  # singular: infeasible


def worst_violations(traj: SplineTrajectory, check: Recheck, cone: dict | None) -> str:
    """The re-check's worst violations, for the verbose log: what the cuts are repairing."""
    viol = np.nan_to_num(check.feasibility.thrust_violation, nan=np.inf)
    k = int(np.argmax(viol))
    at = traj.evaluate(check.t[k:k + 1])
    out = (f"worst thrust {max(float(viol[k]), 0.0):.3g} N at t = {check.t[k]:.3f} s, planar "
           f"speed {float(np.hypot(*at.vel[0, :2])):.3g} m/s")
    if cone is not None:
        head = heading_violation(traj, tol=cone["tol"], min_planar_speed=cone["floor"],
                                 speed_ramp=cone["ramp"], t=check.t)
        out += f", heading {max(float(np.max(head)), 0.0):.3g} m/s"
    return out + f", {int(check.hits.any(axis=1).sum())} colliding samples"


def _runs(bad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """First and last index of every run of ``True`` in ``bad``."""
    return (np.flatnonzero(bad & ~np.r_[False, bad[:-1]]),
            np.flatnonzero(bad & ~np.r_[bad[1:], False]))


def sample_cuts(traj: SplineTrajectory, legs: list[dict], check: Recheck) -> int:
    """Add the worst re-check violation of each violating run as a sample; how many."""
    t, viol = check.t, check.violation
    bad = viol > 0
    if not bad.any():
        return 0
    edges, leg = traj.edges, traj.leg_at(t)
    starts, ends = _runs(bad)
    for a, b in zip(starts, ends, strict=True):
        j = a + int(np.argmax(viol[a:b + 1]))
        i = leg[j]
        legs[i]["cuts"].append((t[j] - edges[i]) / traj.durations[i])
    return len(starts)


def wall_cuts(traj: SplineTrajectory, legs: list[dict], course: Course, check: Recheck,
              margin: float) -> int:
    """Half-space cuts ``n . x >= d`` that push the deepest point of each colliding run out.

    For a gate's ring: out through the nearer of its faces or its outer rim, or, within
    ``NEAR_JOINT`` s of the plane crossing of the gate a leg ends or starts in (the tube being
    passed), in towards its axis; for a sphere: out along the radius. Returns how many cuts
    were added.
    """
    t, pos, hits = check.t, check.pos, check.hits
    bad = hits.any(axis=1)
    if not bad.any():
        return 0
    edges, leg_of = traj.edges, traj.leg_at(t)
    starts, ends = _runs(bad)
    n_gates = len(course.gates)
    for a, b in zip(starts, ends, strict=True):
        best = None
        for j in range(a, b + 1):
            i, q = int(leg_of[j]), pos[j]
            for k in np.flatnonzero(hits[j]):
                if k < n_gates:
                    gate = course.gates[k]
                    ax, y, z = gate.local(q)
                    rad = float(np.hypot(y, z))
                    radial = gate.rotation @ np.array([0.0, y, z]) / max(rad, 1e-9)
                    near = ((k == i - 1 and t[j] - edges[i] < NEAR_JOINT)
                            or (k == i and edges[i + 1] - t[j] < NEAR_JOINT))
                    if near:  # in the tube being passed: towards the axis
                        cands = [(rad - (gate.inner_radius - margin), -radial,
                                  float(-radial @ gate.position) - gate.inner_radius + margin)]
                    else:
                        face = np.sign(ax) if ax != 0 else 1.0
                        nrm = face * gate.axis
                        cands = [(0.5 * gate.length + margin - abs(ax), nrm,
                                  float(nrm @ gate.position) + 0.5 * gate.length + margin),
                                 (gate.outer_radius + margin - rad, radial,
                                  float(radial @ gate.position) + gate.outer_radius + margin)]
                else:
                    sph = course.obstacles[k - n_gates]
                    d = q - sph.centre
                    nrm = d / max(float(np.linalg.norm(d)), 1e-9)
                    cands = [(sph.radius + margin - float(np.linalg.norm(d)), nrm,
                              float(nrm @ sph.centre) + sph.radius + margin)]
                depth, nrm, off = min(cands, key=lambda c: c[0])
                if best is None or depth > best[0]:
                    best = (depth, i, (t[j] - edges[i]) / traj.durations[i], nrm, off)
        _, i, s_cut, nrm, off = best
        if len(legs[i]["walls"]) >= WALLS:
            raise PlannerError(f"the direct refinement keeps entering a collision region near "
                               f"t = {t[a]:.2f} s; raise gate_margin or plan with method "
                               "'bspline'", status="collision")
        legs[i]["walls"].append((float(s_cut), np.asarray(nrm, float), float(off)))
    return len(starts)


def verify(course: Course, check: Recheck) -> None:
    """Raise unless the last re-check is within every limit, in gate order, collision free."""
    t, viol = check.t, check.violation
    if np.any(viol > 0):
        k = int(np.argmax(viol))
        raise PlannerError(f"the direct refinement still violates a limit at t = {t[k]:.3f} s "
                           f"(by {viol[k]:.3g}) after its re-solves; allow more cuts or a larger "
                           "thrust_margin, or plan with method 'bspline'", status="infeasible")
    passed = course.passages(check.pos).count
    if passed < len(course.gates):
        raise PlannerError(f"the direct refinement misses gate {passed + 1}; raise gate_margin or "
                           "plan with method 'bspline'", status="gates")
    hit = check.hits.any(axis=1)
    if hit.any():
        raise PlannerError(f"the direct refinement enters a collision region at t = "
                           f"{t[np.argmax(hit)]:.3f} s; raise gate_margin or plan with method "
                           "'bspline'", status="collision")


def settle(traj: SplineTrajectory, course: Course, limits: Limits, check_hz: float,
           cone: dict | None, check: Recheck) -> tuple[SplineTrajectory, Recheck, float]:
    """The same path re-timed by the least factor ``1 -+ 1e-6 * 2^k`` that passes the re-check.

    Used when the cuts left a violation and no collision; of each pair the faster is tried
    first, up to ``SETTLE_STRETCH - 1`` away. The path, so the gates and collisions, stays.
    Slower is not always safer: near free fall (collective ~ 0, ``b3`` turning fast) the rotor
    thrusts can change by thousands of N per unit of the factor either way; where the worst
    instant is such a point no factor may pass. Returns ``(traj, check, 1.0)`` unchanged when
    none passes (the caller's check then raises).
    """
    timed, again = traj, check

    def passes(factor: float) -> bool:
        nonlocal timed, again
        timed = traj.stretched(factor)
        again = recheck(timed, course, limits, check_hz, cone)
        return not np.any(again.violation > 0)

    found = stretch_until(passes, SETTLE_RETIMING)
    if not found.passed:
        return traj, check, 1.0
    return timed, again, found.factor  # no bisection: the last trial is the answer
