"""Shipped reference trajectories: compact exact files, the set the envs fly, and their maker.

A plan is decided by round-off wherever its optimiser stops early, so a default reference that
each machine re-plans is a task that moves with the CPU. The default references are therefore
data: planned once by ``python -m planners references --out quadrace_env/data/references``,
re-checked at 1 kHz, and shipped. ``quadrace/Track-v0`` and the racer's teacher fly them; a
custom course (or custom planner options) is still planned and cached on disk.

A reference file (``.npz``, no pickles) stores the exact trajectory as spline coefficients, not
samples, so it is a few kB and evaluates to the plan itself:

* ``format`` ``"quadrace-reference/1"``; ``kind`` ``"mapped"`` (the staged methods:
  ``x(t) = P(tau(t))``) or ``"legs"`` (method ``direct``);
* ``mapped``: ``path_t``/``path_c``/``path_k`` the virtual path's B-spline ``P(tau)``,
  ``map_t``/``map_c``/``map_k`` the mapping ``lambda(tau)``, ``map_values`` its unique values,
  ``heading_t``/``heading_c``/``heading_k`` the heading spline (absent for a fixed heading);
* ``legs``: ``leg{i}_t``/``leg{i}_c``/``leg{i}_k`` each leg's B-spline in normalised time,
  ``durations``, optional ``yaw{i}_t``/``yaw{i}_c``/``yaw{i}_k`` headings;
* ``meta``: JSON with the course name and content digest, layout, heading, lap time, stages, the
  1 kHz re-check and the machine that planned it.

Changing a shipped reference changes the env's task, so the folder's digest is pinned per env
version (:data:`quadrace_env.registration.TRACK_REFERENCE_DIGEST`); a new set is a new
version (``Track-v1``), as Gymnasium versions its envs.
"""

from __future__ import annotations

import fnmatch
import hashlib
import io
import json
import platform
import sys
import time
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np
from scipy.interpolate import BSpline

from planners.errors import PlannerError
from planners.heading import HeadingProfile, fixed_heading
from planners.mapping import Mapping
from planners.trajectory import MappedTrajectory
from planners.virtual import VirtualPath
from quadrace_env.course import Course, course_digest, load_course
from quadrace_env.io import atomic_write_bytes, atomic_write_json, npz_meta, read_npz
from quadrace_env.trajectory import Trajectory
from quadrace_env.vehicle import LAYOUT_NAMES, Vehicle, load_vehicle

__all__ = [
    "FORMAT",
    "REFERENCE_SET",
    "ReferenceSpec",
    "check_reference",
    "load_reference_file",
    "make_references",
    "references_digest",
    "save_reference",
    "shipped_reference",
    "shipped_reference_path",
]

FORMAT = "quadrace-reference/1"
_HEADING_MODES = ("fixed", "velocity", "optimised")
_MAPPING_KINDS = ("bspline", "polynomial")
#: meta fields that define the task (hashed with the arrays into the digest; the rest, such as
#: the planning wall time and the machine, is provenance)
_TASK_FIELDS = ("format", "course", "course_digest", "layout", "vehicle_digest", "heading",
                "options")


def vehicle_digest(vehicle: Vehicle) -> str:
    """sha256 of the parameters a trajectory's rotor thrusts depend on."""
    parts = [vehicle.layout.name, vehicle.mass, vehicle.gravity,
             np.asarray(vehicle.inertia, float).tolist(), vehicle.torque_coefficient,
             vehicle.thrust_min, vehicle.thrust_max,
             np.asarray(vehicle.allocation, float).tolist()]
    return hashlib.sha256(json.dumps(parts).encode()).hexdigest()


@dataclass(frozen=True)
class ReferenceSpec:
    """One shipped reference: a shipped course, layout, heading and planner option overrides."""

    course: str
    layout: str
    heading: str
    options: tuple[tuple[str, object], ...] = ()
    tag: str = ""

    @property
    def name(self) -> str:
        """File stem: ``course-layout-heading`` (``-tag`` for option overrides)."""
        return "-".join([self.course, self.layout, self.heading] + ([self.tag] if self.tag else []))

    def plan_options(self):
        """The :class:`~planners.planner.PlanOptions` it is planned with."""
        from planners.planner import PlanOptions

        return PlanOptions(layout=self.layout, heading=self.heading, **dict(self.options))


#: every shipped reference: each shipped course and layout with the fixed heading, thesis-8.1
#: (Table 8.2's course) with the other two headings, and the racer's teacher plan (thesis-8.1
#: re-planned with 11.5 N rotors so the teacher's feedback keeps headroom)
REFERENCE_SET: tuple[ReferenceSpec, ...] = tuple(
    [ReferenceSpec(c, lay, "fixed") for c in ("thesis-8.1", "thesis-6.2", "thesis-5.2-three-gates",
                                              "thesis-5.2-single-gate") for lay in LAYOUT_NAMES]
    + [ReferenceSpec("thesis-8.1", lay, h) for h in ("optimised", "velocity")
       for lay in LAYOUT_NAMES]
    + [ReferenceSpec("thesis-8.1", "standard", "fixed", (("thrust_max", 11.5),), "rotor11.5")]
)


def _data_dir() -> Path:
    return Path(str(resources.files("quadrace_env") / "data" / "references"))


def shipped_reference_path(course: str, layout: str, heading: str, tag: str = "") -> Path:
    """Where the shipped reference of ``(course, layout, heading[, tag])`` lives (may not exist)."""
    return _data_dir() / f"{ReferenceSpec(course, layout, heading, tag=tag).name}.npz"


def _spline_arrays(prefix: str, spl: BSpline) -> dict[str, np.ndarray]:
    return {f"{prefix}_t": np.asarray(spl.t, float), f"{prefix}_c": np.asarray(spl.c, float),
            f"{prefix}_k": np.array(int(spl.k))}


def _spline(data, prefix: str, path: Path) -> BSpline:
    try:
        t, c, k = (np.asarray(data[f"{prefix}_{s}"]) for s in "tck")
    except KeyError as exc:
        raise ValueError(f"{path}: reference file lacks field {exc.args[0]!r}; re-make it with "
                         "`python -m planners references`") from None
    k = int(k)
    if t.ndim != 1 or c.shape[:1] != (len(t) - k - 1,) or not np.all(np.isfinite(c)) \
            or np.any(np.diff(t) < 0):
        raise ValueError(f"{path}: field {prefix!r} is not a valid B-spline (knots {t.shape}, "
                         f"coefficients {c.shape}, degree {k})")
    return BSpline(t.astype(float), c.astype(float), k)


def save_reference(traj: Trajectory, path: str | Path, *, meta: dict | None = None) -> Path:
    """Write ``traj`` (a plan's trajectory) as a compact reference file, atomically.

    The vehicle must be the shipped one of its layout (the file names the layout and the
    vehicle's digest; a loader rebuilds it), and a trajectory with a course records its digest.

    Raises:
        ValueError: a trajectory this format cannot hold exactly (a polynomial-kind path, or a
            vehicle that is not the shipped one of its layout).
    """
    from planners.spline_trajectory import SplineTrajectory

    vehicle = traj.vehicle
    if vehicle_digest(vehicle) != vehicle_digest(load_vehicle(vehicle.layout.name)):
        raise ValueError("a reference file holds trajectories of the shipped vehicle; this one "
                         f"has other parameters than load_vehicle({vehicle.layout.name!r})")
    info = dict(getattr(traj, "meta", {}) or {})
    info.update(meta or {})
    info.update(format=FORMAT, lap_time=float(traj.duration), layout=vehicle.layout.name,
                vehicle_digest=vehicle_digest(vehicle))
    course = getattr(traj, "course", None)
    if course is not None:
        info.update(course=course.name, course_digest=course_digest(course))
    arrays: dict[str, np.ndarray] = {}
    if isinstance(traj, MappedTrajectory):
        if traj.path.kind != "piecewise":
            raise ValueError("a reference file holds piecewise virtual paths (path_kind "
                             f"'piecewise'), got {traj.path.kind!r}")
        arrays.update(kind=np.array("mapped"), map_values=np.asarray(traj.mapping.values, float),
                      map_kind=np.array(traj.mapping.kind),
                      heading_mode=np.array(traj.heading.mode),
                      heading_value=np.array(float(traj.heading.value)))
        arrays.update(_spline_arrays("path", traj.path.splines[0]))
        arrays.update(_spline_arrays("map", traj.mapping.spline))
        if traj.heading.spline is not None:
            arrays.update(_spline_arrays("heading", traj.heading.spline))
    elif isinstance(traj, SplineTrajectory):
        arrays.update(kind=np.array("legs"), durations=np.asarray(traj.durations, float),
                      yaw_angle=np.array(float(traj.yaw_angle)),
                      velocity_heading=np.array(bool(traj.velocity_heading)))
        for i, spl in enumerate(traj.splines):
            arrays.update(_spline_arrays(f"leg{i}", spl))
        for i, spl in enumerate(traj.headings or ()):
            arrays.update(_spline_arrays(f"yaw{i}", spl))
    else:
        raise ValueError(f"cannot save a {type(traj).__name__} as a reference file")
    buf = io.BytesIO()
    np.savez_compressed(buf, meta=np.array(json.dumps(info, default=str)), **arrays)
    atomic_write_bytes(path, buf.getvalue())
    return Path(path)


def is_reference_file(path: str | Path) -> bool:
    """Whether ``path`` is an ``.npz`` in this format (rather than a sampled planner file).

    Reads only the ``kind`` and ``meta`` fields; a missing, unreadable or corrupt file is not
    one (its loader then says why).
    """
    from quadrace_env.io import NPZ_READ_ERRORS

    try:
        data = np.load(path, allow_pickle=False)
    except (OSError, *NPZ_READ_ERRORS):
        return False
    if not isinstance(data, np.lib.npyio.NpzFile):
        return False
    try:
        with data:
            return "kind" in data.files and npz_meta(data).get("format") == FORMAT
    except (OSError, *NPZ_READ_ERRORS):
        return False


def load_reference_file(path: str | Path, *, course: Course | None = None) -> Trajectory:
    """Load a reference file as the exact trajectory it stores.

    Args:
        path: the ``.npz``.
        course: the course it will be flown on; its content must be the one planned
            (otherwise ``ValueError``: a reference planned for another course).

    Raises:
        ValueError: missing or corrupt file or field (named), another format, another course
            or vehicle.
    """
    path = Path(path)
    data = read_npz(path, what="reference file", required=("meta", "kind"))
    meta = npz_meta(data)  # a ValueError naming the file if it is not JSON
    if meta.get("format") != FORMAT:
        raise ValueError(f"{path}: not a {FORMAT} file (format {meta.get('format')!r}); re-make "
                         "it with `python -m planners references`")
    if course is not None and meta.get("course_digest") != course_digest(course):
        raise ValueError(f"{path} was planned for course {meta.get('course')!r}, not for the "
                         f"content of course {course.name!r}; plan this course instead")
    try:
        vehicle = load_vehicle(meta["layout"])
    except (KeyError, ValueError) as exc:
        raise ValueError(f"{path}: field 'layout' is missing or unknown ({exc})") from None
    if meta.get("vehicle_digest") != vehicle_digest(vehicle):
        raise ValueError(f"{path} was planned for another vehicle than the shipped "
                         f"{meta['layout']!r} one; re-make it with `python -m planners references`")
    try:
        traj = _build(data, path, meta, vehicle, course)
    except KeyError as exc:
        raise ValueError(f"{path}: reference file lacks field {exc.args[0]!r}; re-make it with "
                         "`python -m planners references`") from None
    if not (np.isfinite(traj.duration) and traj.duration > 0):
        raise ValueError(f"{path}: its lap time {traj.duration!r} is not a positive number")
    return traj


def _build(data, path: Path, meta: dict, vehicle: Vehicle, course: Course | None) -> Trajectory:
    """The trajectory of an opened reference file (a missing field raises ``KeyError``)."""
    from planners.spline_trajectory import SplineTrajectory

    kind = str(data["kind"])
    if kind == "mapped":
        mode, map_kind = str(data["heading_mode"]), str(data["map_kind"])
        if mode not in _HEADING_MODES or map_kind not in _MAPPING_KINDS:
            raise ValueError(f"{path}: fields 'heading_mode' {mode!r} / 'map_kind' {map_kind!r} "
                             f"must be one of {_HEADING_MODES} / {_MAPPING_KINDS}")
        path_spl, map_spl = _spline(data, "path", path), _spline(data, "map", path)
        values = np.array(data["map_values"], dtype=float)
        values.setflags(write=False)
        if mode == "fixed":
            heading = fixed_heading(float(data["heading_value"]))
        else:
            heading = HeadingProfile(mode, _spline(data, "heading", path))
        empty = np.zeros((0, 3))
        vpath = VirtualPath("piecewise", np.array([0.0, 1.0]), empty, empty, empty, "spline",
                            np.zeros(3), float("nan"), (), (path_spl,))
        mapping = Mapping(map_kind, values, map_spl, map_spl.antiderivative())
        return MappedTrajectory(path=vpath, heading=heading, mapping=mapping, vehicle=vehicle,
                                course=course, meta=meta)
    if kind == "legs":
        durations = np.asarray(data["durations"], float)
        if durations.ndim != 1 or not len(durations) or not np.all(durations > 0):
            raise ValueError(f"{path}: field 'durations' must be positive leg durations")
        legs = tuple(_spline(data, f"leg{i}", path) for i in range(len(durations)))
        yaws = tuple(_spline(data, f"yaw{i}", path) for i in range(len(durations))
                     if f"yaw{i}_t" in data.files) or None
        return SplineTrajectory(legs, durations, vehicle, float(data["yaw_angle"]), course, meta,
                                yaws, bool(data["velocity_heading"]))
    raise ValueError(f"{path}: field 'kind' must be 'mapped' or 'legs' (got {kind!r})")


def shipped_reference(course: Course, layout: str, heading: str,
                      options=None) -> Trajectory | None:
    """The shipped reference of ``course`` planned with ``options``, or None.

    ``options`` (a :class:`~planners.planner.PlanOptions`; None: the defaults of ``layout`` and
    ``heading``) must equal a shipped entry's, and ``course`` must be the shipped course of that
    name with unchanged content.
    """
    from planners.planner import PlanOptions

    opt = options if options is not None else PlanOptions(layout=layout, heading=heading)
    spec = next((r for r in REFERENCE_SET if r.course == course.name and r.layout == layout
                 and r.heading == heading and r.plan_options() == opt), None)
    if spec is None:
        return None
    p = _data_dir() / f"{spec.name}.npz"
    if not p.is_file():
        return None
    try:
        shipped = load_course(course.name)
    except ValueError:
        return None
    if course_digest(shipped) != course_digest(course):
        return None  # a course file that shares a shipped name: plan it
    return load_reference_file(p, course=course)


def check_reference(traj: Trajectory, course: Course, *, thrust_max: float | None = None,
                    hz: float = 1000.0) -> dict:
    """The 1 kHz re-check: rotor thrusts within the limits, every gate passed, no collision.

    ``thrust_max`` is the plan's rotor limit (default the vehicle's); the thrusts come from the
    inverse dynamics of the trajectory's vehicle at the instants ``k / hz`` and the end (those
    of the planner's own re-check), the gates and collisions from the course.
    """
    v = traj.vehicle
    top = float(v.thrust_max if thrust_max is None else thrust_max)
    t = np.append(np.arange(0.0, traj.duration, 1.0 / hz), traj.duration)  # the planner's grid
    pos = traj.evaluate(t).pos
    thr = traj.thrusts(t)
    finite = bool(np.isfinite(thr).all())
    lo = float(np.nanmin(thr)) if finite else float("nan")
    hi = float(np.nanmax(thr)) if finite else float("nan")
    gates = int(course.passages(pos).count)
    collision = bool(course.in_collision(pos).any())
    ok = (finite and lo >= v.thrust_min - 1e-9 and hi <= top + 1e-9
          and gates == len(course.gates) and not collision)
    return {"hz": hz, "min_rotor_thrust": lo, "max_rotor_thrust": hi,
            "thrust_limits": [float(v.thrust_min), top], "gates_passed": gates,
            "gates_total": len(course.gates), "collision": collision, "passed": bool(ok)}


def references_digest(folder: str | Path | None = None) -> str:
    """sha256 over the reference files' tasks (names, arrays, task fields): the env's identity.

    Provenance (planning wall time, machine) is left out, so re-making the same plans keeps it.
    """
    folder = Path(folder) if folder is not None else _data_dir()
    h = hashlib.sha256()
    for p in sorted(folder.glob("*.npz")):
        h.update(p.name.encode() + b"\0")
        data = read_npz(p, what="reference file")
        meta = npz_meta(data)
        task = {k: meta.get(k) for k in _TASK_FIELDS}
        h.update(json.dumps(task, sort_keys=True, default=str).encode())
        for k in sorted(f for f in data.files if f != "meta"):
            a = np.ascontiguousarray(data[k])
            h.update(k.encode() + str(a.dtype).encode() + str(a.shape).encode() + a.tobytes())
    return h.hexdigest()


def _machine() -> dict:
    try:
        from threadpoolctl import threadpool_info

        blas = [{k: i.get(k) for k in ("internal_api", "architecture", "version")}
                for i in threadpool_info() if i.get("user_api") == "blas"]
    except Exception:  # noqa: BLE001 - informative only
        blas = []
    return {"python": sys.version.split()[0], "numpy": np.__version__,
            "platform": platform.platform(), "blas": blas}


def _print(line: str) -> None:
    print(line, flush=True)


def make_references(out: str | Path, *, only: tuple[str, ...] = (), refresh: bool = False,
                    echo=_print) -> dict:
    """Plan, re-check at 1 kHz and save every reference of :data:`REFERENCE_SET` into ``out``.

    Resumable: an existing valid file is kept unless ``refresh``. ``only`` restricts the set to
    names (``course-layout-heading[-tag]``) or prefixes of them. Writes ``manifest.json`` (lap
    times, re-checks, the folder digest) and returns it.
    """
    from planners.planner import plan

    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} is a file; give a folder")
    todo = [r for r in REFERENCE_SET if not only or any(fnmatch.fnmatchcase(r.name, o)
                                                        for o in only)]
    if not todo:
        raise ValueError(f"--only {list(only)} matches no reference; names (shell patterns) are "
                         f"course-layout-heading[-tag], e.g. {REFERENCE_SET[0].name} or "
                         "'thesis-8.1-*-fixed'")
    out.mkdir(parents=True, exist_ok=True)
    entries = {}
    for i, spec in enumerate(todo, 1):
        target = out / f"{spec.name}.npz"
        course = load_course(spec.course)
        t0 = time.perf_counter()
        traj = None
        wanted = json.loads(json.dumps(spec.plan_options().as_task(), default=str))
        if target.is_file() and not refresh:
            try:
                traj = load_reference_file(target, course=course)
                status = "kept"
                if traj.meta.get("options") != wanted or traj.meta.get("heading") != spec.heading:
                    traj = None  # planned with other options: plan it again
            except ValueError:
                traj = None
        if traj is None:
            result = plan(course, spec.plan_options())
            check = check_reference(result.trajectory, course,
                                    thrust_max=result.options.thrust_max)
            if not check["passed"]:
                raise PlannerError(f"{spec.name}: the plan failed its 1 kHz re-check: {check}",
                                   status="infeasible")
            meta = {"heading": spec.heading, "method": result.options.method,
                    "options": wanted,
                    "stages": {f"{j}:{s.name}": round(s.lap_time, 6)
                               for j, s in enumerate(result.stages, 1)},
                    "stage_messages": [s.message for s in result.stages],
                    "planning_wall_time": result.wall_time, "check": check,
                    "planned_on": _machine()}
            save_reference(result.trajectory, target, meta=meta)
            traj = load_reference_file(target, course=course)
            status = "planned"
        check = check_reference(traj, course, thrust_max=dict(spec.options).get("thrust_max"))
        entries[spec.name] = {"lap_time": traj.duration, "check": check,
                              "bytes": target.stat().st_size}
        echo(f"[{i}/{len(todo)}] {spec.name}: {status}, lap {traj.duration:.3f} s, rotor thrusts "
             f"{check['min_rotor_thrust']:.3f}..{check['max_rotor_thrust']:.3f} N, gates "
             f"{check['gates_passed']}/{check['gates_total']}, re-check "
             f"{'passed' if check['passed'] else 'FAILED'} ({time.perf_counter() - t0:.1f} s)")
    old = out / "manifest.json"
    if old.is_file():
        try:
            kept = json.loads(old.read_text()).get("references", {})
        except (ValueError, AttributeError):
            kept = {}
        entries = {**{k: v for k, v in kept.items() if (out / f"{k}.npz").is_file()}, **entries}
    manifest = {"format": FORMAT, "digest": references_digest(out),
                "references": dict(sorted(entries.items()))}
    atomic_write_json(out / "manifest.json", manifest)
    echo(f"wrote {len(entries)} references to {out}; digest {manifest['digest']}")
    return manifest
