"""Seeded racing courses that can be flown: the generator of the planner suite and the envs.

:func:`random_course` draws gates along a random walk (legs, turns, hairpins, climbs, tilts) and
spherical obstacles across its legs, keeping every spacing rule below; only
``numpy.random.default_rng(seed)`` draws, so a seed is one course on every machine.
:mod:`quadrace_env.procedural` checks its kwargs for the envs, the bank and the evaluations.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from quadrace_env.course import MAX_GATES, MAX_OBSTACLES, Boundary, Course, Gate, Sphere

__all__ = ["random_course", "LEG_RANGE", "MAX_SLOPE", "ALTITUDE_BAND", "CLEARANCE"]

#: shortest and longest distance between neighbouring gates of :func:`random_course`, m
LEG_RANGE = (5.0, 10.0)
#: steepest climb or descent between neighbouring gates (rise over planar run): the thesis
#: vehicle's thrust-to-weight ratio is 1.13, so it climbs at about 1.25 m/s^2 at most
MAX_SLOPE = 0.35
#: the altitude band of the gates, m above the start (NED: ``-x3``)
ALTITUDE_BAND = (1.0, 7.0)
#: clearance kept between any two gates' outer rims, and between an obstacle and a gate's rim, m
CLEARANCE = 1.5


def random_course(seed: int, *, gates: int | None = None, obstacles: int = 0,
                  hairpin_chance: float = 0.25, max_tilt_deg: float = 20.0,
                  attempts: int = 1000) -> Course:
    """A seeded racing course that can be flown: 4-10 gates, tilts, climbs, hairpins, spheres.

    The gates follow a random walk from a start at rest at the origin facing ``e1``: legs of
    :data:`LEG_RANGE` m, planar turns of up to 60 deg (``hairpin_chance``: 120-165 deg, then the
    gate faces the way it was reached, so the turn comes after it), climbs within
    :data:`MAX_SLOPE` and the :data:`ALTITUDE_BAND`. Each gate faces the bisector of its legs,
    pitched by the leg's slope plus up to ``max_tilt_deg`` of noise. A walk is kept only when
    every two gates keep :data:`CLEARANCE` m between their rims and no leg's straight line
    crosses a third gate's ring; the finish lies 4 m beyond the last gate along its axis, its
    derivatives free. Each of the ``obstacles`` spheres (radius 0.4-0.8 m) sits across the
    straight line of a random leg, :data:`CLEARANCE` m clear of every gate's rim and of the
    start and finish, so a plan must bend round it. Only ``numpy.random.default_rng(seed)``
    draws: the same seed gives the same course on every machine.

    Raises:
        ValueError: a bad argument, or no walk met the rules within ``attempts`` tries.
    """
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise ValueError(f"seed must be an integer >= 0 (got {seed!r})")
    if gates is not None and (isinstance(gates, bool) or not isinstance(gates, int | np.integer)
                              or not 1 <= gates <= MAX_GATES):
        raise ValueError(f"gates must be an integer in [1, {MAX_GATES}] or None for 4-10 "
                         f"(got {gates!r})")
    if isinstance(obstacles, bool) or not isinstance(obstacles, int | np.integer) or not (
            0 <= obstacles <= MAX_OBSTACLES):
        raise ValueError(f"obstacles must be an integer in [0, {MAX_OBSTACLES}] (got "
                         f"{obstacles!r})")
    if not 0.0 <= hairpin_chance <= 1.0:
        raise ValueError(f"hairpin_chance must be in [0, 1] (got {hairpin_chance!r})")
    if not 0.0 <= max_tilt_deg <= 45.0:
        raise ValueError(f"max_tilt_deg must be in [0, 45] degrees (got {max_tilt_deg!r})")
    rng = np.random.default_rng(int(seed))
    count = int(gates) if gates is not None else int(rng.integers(4, 11))
    for _ in range(int(attempts)):
        course = _random_walk(rng, count, int(obstacles), hairpin_chance, max_tilt_deg)
        if course is not None:
            return replace(course, name=f"random-{int(seed)}", description=(
                f"random_course(seed={int(seed)}, gates={count}, obstacles={int(obstacles)})"))
    raise ValueError(f"random_course(seed={seed}): no course with {count} gates and "
                     f"{obstacles} obstacles met the spacing rules in {attempts} tries; ask for "
                     "fewer gates or obstacles")


_GATE = {"inner_radius": 0.35, "outer_radius": 1.0, "length": 0.5}


def _random_walk(rng: np.random.Generator, count: int, n_obstacles: int, hairpin_chance: float,
                 max_tilt_deg: float) -> Course | None:
    """One try of :func:`random_course`, or None when it breaks a spacing rule."""
    heading = 0.0
    points = [np.zeros(3)]
    hairpin = []
    for i in range(count):
        if i == 0:
            turn = float(rng.uniform(-0.3, 0.3))
            hairpin.append(False)
        elif rng.random() < hairpin_chance:
            turn = float(rng.choice([-1.0, 1.0]) * rng.uniform(np.deg2rad(120), np.deg2rad(165)))
            hairpin.append(True)
        else:
            turn = float(rng.uniform(-np.pi / 3, np.pi / 3))
            hairpin.append(False)
        heading += turn
        run = float(rng.uniform(*LEG_RANGE))
        up = -points[-1][2]
        rise = float(rng.uniform(-MAX_SLOPE, MAX_SLOPE) * run)
        if not ALTITUDE_BAND[0] <= up + rise <= ALTITUDE_BAND[1]:
            rise = -rise  # reflected back into the band (a clip would pile gates on its edge)
        rise = float(np.clip(rise, ALTITUDE_BAND[0] - up, ALTITUDE_BAND[1] - up))
        planar = math.sqrt(max(run ** 2 - rise ** 2, 1.0))
        step = np.array([planar * math.cos(heading), planar * math.sin(heading), -rise])
        points.append(points[-1] + step)
    pts = np.array(points)
    built = []
    for i in range(1, count + 1):
        d_in = pts[i] - pts[i - 1]
        d_out = pts[i + 1] - pts[i] if i < count else d_in
        # a hairpin's sharp turn comes after its gate, which faces the way it was reached
        axis = d_in / np.linalg.norm(d_in)
        if i < count and not hairpin[i]:
            axis = axis + d_out / np.linalg.norm(d_out)
        yaw = math.degrees(math.atan2(axis[1], axis[0]))
        slope = math.degrees(math.atan2(-axis[2], math.hypot(axis[0], axis[1])))
        pitch = float(np.clip(slope + rng.uniform(-max_tilt_deg, max_tilt_deg), -40.0, 40.0))
        built.append(Gate(pts[i], np.array([0.0, pitch, yaw]), **_GATE))
    finish = built[-1].position + 4.0 * built[-1].axis
    centres = np.array([g.position for g in built])
    gap = 2 * _GATE["outer_radius"] + CLEARANCE
    dist = np.linalg.norm(centres[:, None] - centres[None], axis=-1)
    if np.any(dist[np.triu_indices(count, 1)] < gap):
        return None
    if np.min(np.linalg.norm(centres - finish, axis=-1)) < gap / 2 or (
            np.min(np.linalg.norm(centres, axis=-1)) < gap / 2):
        return None
    ends = np.vstack([pts, finish])
    for g, gate in enumerate(built):
        for k in range(len(ends) - 1):
            if k in (g, g + 1):  # the legs into and out of this gate
                continue
            if _segment_distance(gate.position, ends[k], ends[k + 1]) < gap / 2:
                return None
    spheres = []
    for _ in range(n_obstacles):
        for _try in range(50):
            k = int(rng.integers(0, len(ends) - 1))
            a, b = ends[k], ends[k + 1]
            radius = float(rng.uniform(0.4, 0.8))
            side = rng.normal(size=3)
            side -= side @ (b - a) / ((b - a) @ (b - a)) * (b - a)
            side /= max(np.linalg.norm(side), 1e-9)
            centre = a + rng.uniform(0.35, 0.65) * (b - a) + rng.uniform(0.0, 0.5) * radius * side
            keep = radius + _GATE["outer_radius"] + CLEARANCE
            if (np.min(np.linalg.norm(centres - centre, axis=-1)) >= keep
                    and np.linalg.norm(centre) >= radius + CLEARANCE
                    and np.linalg.norm(centre - finish) >= radius + CLEARANCE
                    and all(np.linalg.norm(centre - s.centre) >= radius + s.radius + CLEARANCE
                            for s in spheres)):
                spheres.append(Sphere(centre, radius))
                break
        else:
            return None
    rest = np.zeros((4, 3))
    return Course(name="random", start=Boundary(np.zeros(3), rest),
                  finish=Boundary(finish), gates=tuple(built), obstacles=tuple(spheres))


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """Distance from point ``p`` to the segment ``a``-``b``."""
    ab = b - a
    u = float(np.clip((p - a) @ ab / max(ab @ ab, 1e-12), 0.0, 1.0))
    return float(np.linalg.norm(p - (a + u * ab)))
