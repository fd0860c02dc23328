"""Gates, spherical obstacles and racing courses (thesis 2.1.6, 2.2.2), loaded from TOML.

Frames and units: inertial NED, metres, degrees only in ``euler_deg``. A gate is a hollow
cylinder (the collision region around a physical hoop): centre ``position``, orientation
``R_h = Rz(phi3) Ry(phi2) Rx(phi1)`` from ``euler_deg = [phi1, phi2, phi3]``, whose first axis
``b_h1`` is the cylinder axis and the passing direction. A point is in the gate's collision
region when, in gate coordinates ``q = R_h^T (p - x_h)``, ``|q1| <= length/2`` and
``inner_radius <= sqrt(q2^2 + q3^2) <= outer_radius``. A path segment passes the gate when it
crosses the gate plane ``q1 = 0`` in the ``+b_h1`` direction at radial distance < inner radius.

Course file format (TOML)::

    name = "thesis-8.1"
    [start]                        # position required; derivatives optional, nan = free axis
    position = [0.0, 0.0, 0.0]
    velocity = [0.0, 0.0, 0.0]     # also acceleration, jerk, snap
    [finish]
    position = [0.0, 2.0, -1.0]
    [[gates]]
    position = [6.0, 0.0, -1.0]
    euler_deg = [0.0, 0.0, 0.0]
    inner_radius = 0.35
    outer_radius = 1.0
    length = 0.5
    [[obstacles]]
    centre = [3.0, 1.0, -1.0]
    radius = 0.5

A course has at most :data:`MAX_GATES` gates and :data:`MAX_OBSTACLES` obstacles, in a file of at
most :data:`MAX_COURSE_BYTES` bytes (checked before it is parsed). A course may have no gates
(a start-to-finish leg); ``quadrace/Race-v0`` needs at least one.

Example:
    >>> from quadrace_env.course import load_course
    >>> c = load_course("thesis-8.1")
    >>> len(c.gates), c.gates[0].inner_radius
    (5, 0.35)
"""

from __future__ import annotations

import hashlib
import json
import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from quadrace_env.rotations import euler_to_matrix

__all__ = [
    "Gate",
    "Sphere",
    "Boundary",
    "Course",
    "CourseError",
    "PassageResult",
    "collision_region_from_hoop",
    "course_from_dict",
    "load_course",
    "available_courses",
    "course_digest",
    "course_key",
    "course_to_toml",
    "MAX_GATES",
    "MAX_OBSTACLES",
    "MAX_COURSE_BYTES",
]

#: most gates a course may have (the thesis's have 1 ... 5); checked before any is built, as
#: the planner's and the environments' arrays grow with the count
MAX_GATES = 1000
#: most spherical obstacles a course may have
MAX_OBSTACLES = 1000
#: largest course file, bytes (a gate table is ~100 bytes: room for the counts above and
#: comments); checked before the TOML is parsed, which takes seconds for a file of megabytes
MAX_COURSE_BYTES = 4 * 1024 * 1024

_COURSES = resources.files("quadrace_env") / "data" / "courses"
_TOP_KEYS = {"name", "description", "start", "finish", "gates", "obstacles"}
_GATE_KEYS = {"position", "euler_deg", "inner_radius", "outer_radius", "length"}
_OBSTACLE_KEYS = {"centre", "radius"}
_BOUNDARY_KEYS = ("position", "velocity", "acceleration", "jerk", "snap")


class CourseError(ValueError):
    """A malformed or invalid course; the message names the file, the entry and the field."""


def _frozen(a: Any) -> np.ndarray:
    arr = np.array(a, dtype=float)
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class Gate:
    """A racing gate's collision region: a hollow cylinder (2.2.2).

    Attributes:
        position: ``(3,)`` centre ``x_h``, m (NED).
        euler_deg: ``(3,)`` ``[phi1, phi2, phi3]`` in degrees, ``R_h = Rz Ry Rx``.
        inner_radius: ``r_h,i`` m, > 0; the opening the vehicle's centre must pass through.
        outer_radius: ``r_h,o`` m, > inner_radius.
        length: ``l_h`` m, > 0, along ``b_h1``.
        rotation: ``(3, 3)`` ``R_h`` (derived); column 0 is the passing direction ``b_h1``.
    """

    position: np.ndarray
    euler_deg: np.ndarray = field(default_factory=lambda: np.zeros(3))
    inner_radius: float = 0.35
    outer_radius: float = 1.0
    length: float = 0.5
    rotation: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        pos = np.asarray(self.position, dtype=float)
        eul = np.asarray(self.euler_deg, dtype=float)
        if pos.shape != (3,) or not np.all(np.isfinite(pos)):
            raise ValueError(f"position must be 3 finite numbers in metres (got {self.position})")
        if eul.shape != (3,) or not np.all(np.isfinite(eul)):
            raise ValueError(f"euler_deg must be 3 finite angles in degrees (got {self.euler_deg})")
        for key in ("inner_radius", "outer_radius", "length"):
            v = getattr(self, key)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"{key} must be a finite number > 0 m (got {v!r})")
        if self.inner_radius >= self.outer_radius:
            raise ValueError(
                f"inner_radius ({self.inner_radius}) must be smaller than outer_radius "
                f"({self.outer_radius})"
            )
        object.__setattr__(self, "position", _frozen(pos))
        object.__setattr__(self, "euler_deg", _frozen(eul))
        object.__setattr__(self, "rotation", _frozen(euler_to_matrix(np.deg2rad(eul))))

    @property
    def axis(self) -> np.ndarray:
        """Passing direction ``b_h1`` (unit, NED)."""
        return self.rotation[:, 0]

    @classmethod
    def from_hoop(
        cls,
        position: np.ndarray,
        euler_deg: np.ndarray,
        *,
        hoop_radius: float,
        hoop_thickness: float,
        d_max: float,
        margin: float = 0.0,
    ) -> Gate:
        """Gate whose collision region clears a physical hoop by ``d_max + margin`` (eq. 2.11)."""
        inner, outer, length = collision_region_from_hoop(
            hoop_radius, hoop_thickness, d_max=d_max, margin=margin
        )
        return cls(position, euler_deg, inner_radius=inner, outer_radius=outer, length=length)

    def local(self, points: np.ndarray) -> np.ndarray:
        """Points ``(..., 3)`` in gate coordinates ``R_h^T (p - x_h)``."""
        return (np.asarray(points, dtype=float) - self.position) @ self.rotation

    def in_collision(self, points: np.ndarray) -> np.ndarray:
        """Boolean ``(...,)``: point inside the annular collision region."""
        q = self.local(points)
        radial = np.hypot(q[..., 1], q[..., 2])
        return (
            (np.abs(q[..., 0]) <= 0.5 * self.length)
            & (radial >= self.inner_radius)
            & (radial <= self.outer_radius)
        )

    def passage(self, p0: np.ndarray, p1: np.ndarray) -> np.ndarray:
        """Boolean ``(...,)``: segment ``p0 -> p1`` passes the gate.

        It must cross the gate plane along ``+b_h1`` at a radial distance below the inner radius.
        """
        q0, q1 = self.local(p0), self.local(p1)
        a0, a1 = q0[..., 0], q1[..., 0]
        crossing = (a0 < 0.0) & (a1 >= 0.0)
        with np.errstate(invalid="ignore", divide="ignore"):
            s = np.where(crossing, -a0 / (a1 - a0), 0.0)
        hit = q0 + s[..., None] * (q1 - q0)
        return crossing & (np.hypot(hit[..., 1], hit[..., 2]) < self.inner_radius)


def collision_region_from_hoop(
    hoop_radius: float, hoop_thickness: float, *, d_max: float, margin: float = 0.0
) -> tuple[float, float, float]:
    """Inner radius, outer radius and length of the collision cylinder (eq. 2.11).

    The hoop is a torus of centre-line radius ``r_h,c = hoop_radius`` with a square cross-section
    of side ``d_h,c = hoop_thickness``. The clearances ``d_h,i = d_h,o = d_h,l = d_max + margin``
    keep a vehicle whose rotor tips reach ``d_max`` from its centre clear of the hoop.
    """
    if hoop_radius <= 0 or hoop_thickness <= 0 or d_max < 0 or margin < 0:
        raise ValueError(
            "hoop_radius and hoop_thickness must be > 0, d_max and margin >= 0 "
            f"(got {hoop_radius}, {hoop_thickness}, {d_max}, {margin})"
        )
    clear = d_max + margin
    inner = hoop_radius - 0.5 * hoop_thickness - clear
    outer = hoop_radius + 0.5 * hoop_thickness + clear
    length = 2.0 * clear + hoop_thickness
    if inner <= 0:
        raise ValueError(
            f"hoop opening {hoop_radius - 0.5 * hoop_thickness:.3f} m is too small for a vehicle "
            f"clearance of {clear:.3f} m (inner radius would be {inner:.3f} m); use a bigger hoop "
            "or a smaller margin"
        )
    return inner, outer, length


@dataclass(frozen=True, eq=False)
class Sphere:
    """Spherical obstacle (2.1.6): ``centre`` ``(3,)`` m and ``radius`` m > 0."""

    centre: np.ndarray
    radius: float

    def __post_init__(self) -> None:
        c = np.asarray(self.centre, dtype=float)
        if c.shape != (3,) or not np.all(np.isfinite(c)):
            raise ValueError(f"centre must be 3 finite numbers in metres (got {self.centre})")
        if not (isinstance(self.radius, int | float) and math.isfinite(self.radius)
                and self.radius > 0):
            raise ValueError(f"radius must be a finite number > 0 m (got {self.radius!r})")
        object.__setattr__(self, "centre", _frozen(c))

    def in_collision(self, points: np.ndarray) -> np.ndarray:
        """Boolean ``(...,)``: point inside (or on) the sphere."""
        d = np.linalg.norm(np.asarray(points, dtype=float) - self.centre, axis=-1)
        return d <= self.radius


@dataclass(frozen=True, eq=False)
class Boundary:
    """Boundary condition: position plus optional derivatives, NaN entries are free axes.

    Attributes:
        position: ``(3,)`` m, finite.
        derivatives: ``(4, 3)`` velocity, acceleration, jerk, snap (SI); NaN = free.
    """

    position: np.ndarray
    derivatives: np.ndarray = field(default_factory=lambda: np.full((4, 3), np.nan))

    def __post_init__(self) -> None:
        object.__setattr__(self, "position", _frozen(self.position))
        object.__setattr__(self, "derivatives", _frozen(self.derivatives))

    @property
    def velocity(self) -> np.ndarray:
        """``(3,)`` m/s, NaN where free."""
        return self.derivatives[0]

    def conditions(self) -> np.ndarray:
        """``(5, 3)`` position and derivatives up to snap; NaN = free."""
        return np.vstack([self.position, self.derivatives])


class PassageResult(NamedTuple):
    """Result of :meth:`Course.passages`.

    Attributes:
        count: gates passed in order (stops at the first gate not passed after its predecessor).
        segments: segment index ``k`` (samples ``k -> k + 1``) of each passage.
    """

    count: int
    segments: list[int]


@dataclass(frozen=True, eq=False)
class Course:
    """A racing course: start and finish conditions, ordered gates, obstacles.

    Attributes:
        name: course name.
        start: :class:`Boundary` at t = 0.
        finish: :class:`Boundary` at the end.
        gates: ordered gates.
        obstacles: spherical obstacles.
        source: file it was loaded from, if any.
    """

    name: str
    start: Boundary
    finish: Boundary
    gates: tuple[Gate, ...] = ()
    obstacles: tuple[Sphere, ...] = ()
    description: str = ""
    source: str | None = None

    @property
    def waypoints(self) -> np.ndarray:
        """``(G + 2, 3)`` start, gate centres, finish."""
        pts = [self.start.position] + [g.position for g in self.gates] + [self.finish.position]
        return np.array(pts)

    def gate_collisions(self, points: np.ndarray) -> np.ndarray:
        """Boolean ``(..., G)``: point in each gate's collision region."""
        if not self.gates:
            return np.zeros(np.shape(points)[:-1] + (0,), dtype=bool)
        return np.stack([g.in_collision(points) for g in self.gates], axis=-1)

    def obstacle_collisions(self, points: np.ndarray) -> np.ndarray:
        """Boolean ``(..., O)``: point inside each obstacle."""
        if not self.obstacles:
            return np.zeros(np.shape(points)[:-1] + (0,), dtype=bool)
        return np.stack([o.in_collision(points) for o in self.obstacles], axis=-1)

    def in_collision(self, points: np.ndarray) -> np.ndarray:
        """Boolean ``(...,)``: point in any gate region or obstacle."""
        return self.gate_collisions(points).any(axis=-1) | self.obstacle_collisions(points).any(
            axis=-1
        )

    def passages(self, path: np.ndarray) -> PassageResult:
        """Gates passed in order along a sampled path ``(N, 3)``.

        Returns:
            :class:`PassageResult`.
        """
        path = np.asarray(path, dtype=float)
        if path.ndim != 2 or path.shape[1] != 3:
            raise ValueError(f"path must have shape (N, 3) (got {path.shape})")
        segs: list[int] = []
        after = -1
        for gate in self.gates:
            hits = np.flatnonzero(gate.passage(path[:-1], path[1:]))
            hits = hits[hits > after]
            if hits.size == 0:
                break
            after = int(hits[0])
            segs.append(after)
        return PassageResult(len(segs), segs)

    def bounds(self, margin: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned box around start, finish and every gate's outer rim, plus ``margin`` m."""
        pts = [self.start.position, self.finish.position]
        for g in self.gates:
            pts += [g.position - g.outer_radius, g.position + g.outer_radius]
        for o in self.obstacles:
            pts += [o.centre - o.radius, o.centre + o.radius]
        arr = np.array(pts)
        return arr.min(axis=0) - margin, arr.max(axis=0) + margin


def available_courses() -> list[str]:
    """Names of the shipped courses."""
    return sorted(p.name[: -len(".toml")] for p in _COURSES.iterdir() if p.name.endswith(".toml"))


def _is_real(x: Any) -> bool:
    """A real number as a course file holds one: int or float (numpy's too), not bool or str."""
    return isinstance(x, int | float | np.integer | np.floating) and not isinstance(x, bool | np.bool_)


def _vector(value: Any, where: str, *, allow_nan: bool) -> np.ndarray:
    numeric = (value.dtype.kind in "iuf" if isinstance(value, np.ndarray)
               else isinstance(value, list | tuple) and all(map(_is_real, value)))
    if not numeric:  # numpy would read "1" or true as a number
        raise CourseError(f"{where}: must be a list of 3 numbers (got {value!r:.60})")
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise CourseError(f"{where}: must be a list of 3 numbers (got {value!r:.60})") from exc
    if arr.shape != (3,):
        raise CourseError(f"{where}: must have exactly 3 entries [x, y, z] (got {value!r})")
    if np.any(np.isinf(arr)) or (not allow_nan and np.any(np.isnan(arr))):
        raise CourseError(
            f"{where}: must be finite (got {value!r})"
            + ("" if allow_nan else "; only derivative conditions may use nan for 'free'")
        )
    return arr


def _number(value: Any, where: str) -> float:
    if not _is_real(value) or not math.isfinite(value) or value <= 0:
        raise CourseError(f"{where}: must be a finite number > 0 m (got {value!r})")
    return float(value)


def _unknown(table: dict, allowed: set[str] | tuple[str, ...], where: str) -> None:
    unknown = set(table) - set(allowed)
    if unknown:
        raise CourseError(f"{where}: unknown key(s) {sorted(unknown)}; allowed: {sorted(allowed)}")


def _boundary(table: Any, where: str) -> Boundary:
    if not isinstance(table, dict):
        raise CourseError(f"{where}: must be a table with at least 'position'")
    _unknown(table, _BOUNDARY_KEYS, where)
    if "position" not in table:
        raise CourseError(f"{where}.position: missing (required, 3 numbers in metres)")
    pos = _vector(table["position"], f"{where}.position", allow_nan=False)
    ders = np.full((4, 3), np.nan)
    for k, key in enumerate(_BOUNDARY_KEYS[1:]):
        if key in table:
            ders[k] = _vector(table[key], f"{where}.{key}", allow_nan=True)
    return Boundary(position=pos, derivatives=ders)


def course_from_dict(data: dict, *, source: str = "<dict>") -> Course:
    """Validate a parsed course table and build a :class:`Course` (errors name the field).

    Raises:
        CourseError: a malformed table or field (named), or more than :data:`MAX_GATES` gates
            or :data:`MAX_OBSTACLES` obstacles (checked before any is built).
    """
    if not isinstance(data, dict):
        raise CourseError(f"{source}: a course must be a table (got {type(data).__name__})")
    _unknown(data, _TOP_KEYS, source)
    for key in ("start", "finish"):
        if key not in data:
            raise CourseError(f"{source}: missing [{key}] table")
    start = _boundary(data["start"], f"{source}: start")
    finish = _boundary(data["finish"], f"{source}: finish")
    gates = []
    raw_gates = data.get("gates", [])
    if not isinstance(raw_gates, list):
        raise CourseError(f"{source}: gates must be an array of tables ([[gates]]) (got "
                          f"{type(raw_gates).__name__} {raw_gates!r:.40})")
    raw_obstacles = data.get("obstacles", [])
    if not isinstance(raw_obstacles, list):
        raise CourseError(f"{source}: obstacles must be an array of tables ([[obstacles]]) (got "
                          f"{type(raw_obstacles).__name__} {raw_obstacles!r:.40})")
    for key, items, most in (("gates", raw_gates, MAX_GATES),
                             ("obstacles", raw_obstacles, MAX_OBSTACLES)):
        if len(items) > most:
            raise CourseError(f"{source}: {len(items)} {key}; a course may have at most {most} "
                              f"(quadrace_env.course.MAX_{key.upper()})")
    for i, g in enumerate(raw_gates):
        where = f"{source}: gates[{i}]"
        if not isinstance(g, dict):
            raise CourseError(f"{where}: must be a table")
        _unknown(g, _GATE_KEYS, where)
        for key in ("position", "inner_radius", "outer_radius", "length"):
            if key not in g:
                raise CourseError(f"{where}.{key}: missing (required)")
        try:
            gates.append(
                Gate(
                    _vector(g["position"], f"{where}.position", allow_nan=False),
                    _vector(g.get("euler_deg", [0.0, 0.0, 0.0]), f"{where}.euler_deg",
                            allow_nan=False),
                    inner_radius=_number(g["inner_radius"], f"{where}.inner_radius"),
                    outer_radius=_number(g["outer_radius"], f"{where}.outer_radius"),
                    length=_number(g["length"], f"{where}.length"),
                )
            )
        except CourseError:
            raise
        except ValueError as exc:
            raise CourseError(f"{where}: {exc}") from exc
    obstacles = []
    for i, o in enumerate(raw_obstacles):
        where = f"{source}: obstacles[{i}]"
        if not isinstance(o, dict):
            raise CourseError(f"{where}: must be a table")
        _unknown(o, _OBSTACLE_KEYS, where)
        for key in _OBSTACLE_KEYS:
            if key not in o:
                raise CourseError(f"{where}.{key}: missing (required)")
        obstacles.append(
            Sphere(
                _vector(o["centre"], f"{where}.centre", allow_nan=False),
                _number(o["radius"], f"{where}.radius"),
            )
        )
    name = data.get("name", Path(source).stem)
    if not isinstance(name, str):
        raise CourseError(f"{source}: name must be a string (got {type(name).__name__} "
                          f"{name!r:.40})")
    description = data.get("description", "")
    if not isinstance(description, str):
        raise CourseError(f"{source}: description must be a string (got "
                          f"{type(description).__name__} {description!r:.40})")
    return Course(
        name=name,
        start=start,
        finish=finish,
        gates=tuple(gates),
        obstacles=tuple(obstacles),
        description=description,
        source=source,
    )


def load_course(name_or_path: str | Path) -> Course:
    """Load a shipped course by name (see :func:`available_courses`) or a TOML file by path.

    Raises:
        CourseError: unknown name, a folder, a file over :data:`MAX_COURSE_BYTES`,
            unreadable/malformed TOML, or an invalid field (the message names the file, the
            gate/obstacle index and the field).
    """
    text = str(name_or_path)
    if not text.strip():  # Path("") is the current folder: "is a directory" would mislead
        raise CourseError(f"course name is empty; give a shipped name {available_courses()} or "
                          "a course TOML file")
    path = Path(text)
    shipped = _COURSES / f"{text}.toml"
    if path.is_file():
        size = path.stat().st_size
        if size > MAX_COURSE_BYTES:
            raise CourseError(f"course file {text!r} is {size / 2**20:.1f} MiB; a course file may "
                              f"be at most {MAX_COURSE_BYTES / 2**20:g} MiB (at most {MAX_GATES} "
                              f"gates and {MAX_OBSTACLES} obstacles)")
        try:
            raw = path.read_bytes()
        except OSError as exc:
            raise CourseError(f"course file {text!r} cannot be read ({exc.strerror or exc})"
                              ) from None
        source = str(path)
    elif "/" not in text and shipped.is_file():
        raw = shipped.read_bytes()
        source = f"{text}.toml (shipped)"
    elif path.is_dir():
        raise CourseError(f"course {text!r} is a directory; give a course TOML file or a shipped "
                          f"name: {available_courses()}")
    elif text.endswith(".toml") or "/" in text:
        raise CourseError(f"course file {text!r} does not exist")
    else:
        raise CourseError(
            f"unknown course {text!r}: not a file and not a shipped course; shipped: "
            f"{available_courses()}"
        )
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise CourseError(f"{source}: not valid TOML: {exc}") from exc
    return course_from_dict(data, source=source)


def course_key(course: Course) -> str:
    """A course's content as canonical JSON: name, boundary conditions, gates, obstacles."""
    parts = [course.name, course.start.conditions().tolist(), course.finish.conditions().tolist()]
    parts += [[g.position.tolist(), g.euler_deg.tolist(), g.inner_radius, g.outer_radius,
               g.length] for g in course.gates]
    parts += [["sphere", o.centre.tolist(), o.radius] for o in course.obstacles]
    return json.dumps(parts, default=str)


def course_digest(course: Course) -> str:
    """sha256 of :func:`course_key`: the identity of a course's content (cache keys, references)."""
    return hashlib.sha256(course_key(course).encode()).hexdigest()


def course_to_toml(course: Course) -> str:
    """The TOML text of ``course`` (the file format above); ``course_from_dict`` reads it back."""
    def vec(a) -> str:
        return "[" + ", ".join("nan" if math.isnan(x) else repr(float(x)) for x in a) + "]"

    lines = [f"name = {json.dumps(course.name)}"]
    if course.description:
        lines.append(f"description = {json.dumps(course.description)}")
    for key, bound in (("start", course.start), ("finish", course.finish)):
        lines += ["", f"[{key}]", f"position = {vec(bound.position)}"]
        for name, row in zip(_BOUNDARY_KEYS[1:], bound.derivatives, strict=True):
            if not np.all(np.isnan(row)):
                lines.append(f"{name} = {vec(row)}")
    for g in course.gates:
        lines += ["", "[[gates]]", f"position = {vec(g.position)}",
                  f"euler_deg = {vec(g.euler_deg)}", f"inner_radius = {g.inner_radius!r}",
                  f"outer_radius = {g.outer_radius!r}", f"length = {g.length!r}"]
    for o in course.obstacles:
        lines += ["", "[[obstacles]]", f"centre = {vec(o.centre)}", f"radius = {o.radius!r}"]
    return "\n".join(lines) + "\n"
