"""Time-domain reference trajectories: the protocol, the sampled trajectory and ``.npz`` I/O.

A trajectory gives, at any times ``t`` (s, vectorised), position ... snap (NED, SI) and yaw, yaw
rate, yaw acceleration (rad, rad/s, rad/s^2) as a :class:`TrajectoryPoint`. The type and its
file format live in the core, so controllers and environments read a reference without
importing the planners. Implementations: the planners' exact ones
(:class:`planners.trajectory.MappedTrajectory`, the B-spline of the direct method, the
sub-Riemannian curve) and :class:`SampledTrajectory`, from a saved ``.npz``: each quantity is
interpolated by a cubic Hermite spline that uses the next derivative as its slope (snap and yaw
acceleration linearly).

``.npz`` fields (written by :meth:`TrajectoryBase.save`, read by :func:`load_trajectory`):
``t`` (N,) s from 0 with steps <= 0.01 s (1 ms by default); ``pos``, ``vel``, ``acc``, ``jerk``,
``snap`` (N, 3); ``yaw``, ``yaw_rate``, ``yaw_acc`` (N,); ``thrusts`` (N, 4) N; ``gate_times``
(G,) s; ``meta`` a JSON string (course, layout, lap time, options).
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple, Protocol, runtime_checkable

import numpy as np
from scipy.interpolate import CubicHermiteSpline

from quadrace_env.course import Course
from quadrace_env.flatness import inverse_dynamics
from quadrace_env.io import atomic_write_bytes, npz_meta, read_npz

__all__ = [
    "TrajectoryPoint",
    "Trajectory",
    "TrajectoryBase",
    "SampledTrajectory",
    "load_trajectory",
    "NPZ_FIELDS",
]

NPZ_FIELDS = ("t", "pos", "vel", "acc", "jerk", "snap", "yaw", "yaw_rate", "yaw_acc", "thrusts")


class TrajectoryPoint(NamedTuple):
    """Reference states at times ``t``: ``(N, 3)`` vectors and ``(N,)`` yaw terms."""

    pos: np.ndarray
    vel: np.ndarray
    acc: np.ndarray
    jerk: np.ndarray
    snap: np.ndarray
    yaw: np.ndarray
    yaw_rate: np.ndarray
    yaw_acc: np.ndarray


@runtime_checkable
class Trajectory(Protocol):
    """What controllers and environments need from a reference."""

    @property
    def duration(self) -> float:
        """Lap time, s."""

    def evaluate(self, t: np.ndarray) -> TrajectoryPoint:
        """States at times ``t`` (clipped to ``[0, duration]``)."""


def _gate_times(course: Course | None, t: np.ndarray, pos: np.ndarray) -> np.ndarray:
    if course is None or not course.gates:
        return np.zeros(0)
    res = course.passages(pos)
    times = []
    for k, g in zip(res.segments, course.gates, strict=False):
        a0 = g.local(pos[k])[0]
        a1 = g.local(pos[k + 1])[0]
        s = -a0 / (a1 - a0) if a1 != a0 else 0.0
        times.append(t[k] + s * (t[k + 1] - t[k]))
    return np.array(times)


class TrajectoryBase:
    """Sampling, rotor thrusts, gate times and ``.npz`` saving on top of ``evaluate``.

    Subclasses provide ``duration``, ``evaluate(t)`` and the attributes ``vehicle``, ``course``
    (or None) and ``meta`` (a dict).
    """

    def thrusts(self, t: np.ndarray) -> np.ndarray:
        """``(N, 4)`` rotor thrusts (N) from the inverse dynamics of this layout."""
        p = self.evaluate(t)
        return inverse_dynamics(p.acc, p.jerk, p.snap, p.yaw, p.yaw_rate, p.yaw_acc,
                                vehicle=self.vehicle, on_singular="nan").thrusts

    def sample(self, dt: float = 1e-3) -> dict[str, np.ndarray]:
        """Arrays of the ``.npz`` contract at steps of ``dt`` (<= 0.01 s) plus the last instant."""
        if not 0 < dt <= 0.01:
            raise ValueError(f"dt must be in (0, 0.01] s (got {dt})")
        t = np.arange(0.0, self.duration, dt)
        if self.duration - t[-1] > 1e-12:
            t = np.append(t, self.duration)
        p = self.evaluate(t)
        thr = inverse_dynamics(p.acc, p.jerk, p.snap, p.yaw, p.yaw_rate, p.yaw_acc,
                               vehicle=self.vehicle, on_singular="nan").thrusts
        out = dict(zip(NPZ_FIELDS[1:9], p, strict=True))
        out["t"] = t
        out["thrusts"] = thr
        out["gate_times"] = _gate_times(self.course, t, p.pos)
        return out

    @property
    def gate_times(self) -> np.ndarray:
        """Times at which the centre of mass crosses each gate plane, s."""
        t = np.linspace(0.0, self.duration, int(self.duration * 1000) + 2)
        return _gate_times(self.course, t, self.evaluate(t).pos)

    def save(self, path: str | Path, *, dt: float = 1e-3, meta: dict | None = None) -> None:
        """Write the ``.npz`` atomically (never a partial file under ``path``)."""
        arrays = self.sample(dt)
        info = {k: v for k, v in self.meta.items() if k != "format"}  # a sampled file
        info.update(meta or {})
        info.setdefault("lap_time", self.duration)
        info.setdefault("layout", self.vehicle.layout.name)
        if self.course is not None:
            info.setdefault("course", self.course.name)
        buf = io.BytesIO()
        np.savez_compressed(buf, meta=np.array(json.dumps(info)), **arrays)
        atomic_write_bytes(path, buf.getvalue())


@dataclass(frozen=True, eq=False)
class SampledTrajectory:
    """A trajectory from samples (e.g. a loaded ``.npz``)."""

    t: np.ndarray
    arrays: dict
    meta: dict = field(default_factory=dict)

    @property
    def duration(self) -> float:
        """Last sample time, s."""
        return float(self.t[-1])

    def __post_init__(self) -> None:
        chain = ["pos", "vel", "acc", "jerk", "snap"]
        splines = {}
        for a, b in zip(chain[:-1], chain[1:], strict=True):
            splines[a] = CubicHermiteSpline(self.t, self.arrays[a], self.arrays[b], axis=0)
        yaw_chain = ["yaw", "yaw_rate", "yaw_acc"]
        for a, b in zip(yaw_chain[:-1], yaw_chain[1:], strict=True):
            splines[a] = CubicHermiteSpline(self.t, self.arrays[a], self.arrays[b], axis=0)
        object.__setattr__(self, "_splines", splines)

    def evaluate(self, t: np.ndarray) -> TrajectoryPoint:
        """Interpolated states at ``t`` (s)."""
        t = np.clip(np.atleast_1d(np.asarray(t, dtype=float)), 0.0, self.duration)
        sp = self._splines  # type: ignore[attr-defined]

        def lin(name):
            a = self.arrays[name]
            if a.ndim == 1:
                return np.interp(t, self.t, a)
            return np.stack([np.interp(t, self.t, a[:, i]) for i in range(a.shape[1])], axis=-1)

        return TrajectoryPoint(sp["pos"](t), sp["vel"](t), sp["acc"](t), sp["jerk"](t),
                               lin("snap"), sp["yaw"](t), sp["yaw_rate"](t), lin("yaw_acc"))

    @property
    def gate_times(self) -> np.ndarray:
        """Gate passage times saved with the trajectory, s."""
        return np.asarray(self.arrays.get("gate_times", np.zeros(0)))


def load_trajectory(path: str | Path) -> SampledTrajectory:
    """Load a planner ``.npz``; a missing field or bad shape raises ``ValueError`` naming it."""
    path = Path(path)
    data = read_npz(path, what="trajectory file", required=NPZ_FIELDS)
    arrays = {}
    for k in data.files:
        if k == "meta":
            continue
        try:
            arrays[k] = np.asarray(data[k], dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"{path}: field {k!r} must be numbers (got dtype "
                             f"{data[k].dtype})") from None
    if arrays["t"].ndim != 1 or len(arrays["t"]) < 2:
        raise ValueError(f"{path}: field 't' must be a 1-D array of >= 2 times, got shape "
                         f"{arrays['t'].shape}")
    n = len(arrays["t"])
    for k in ("pos", "vel", "acc", "jerk", "snap"):
        if arrays[k].shape != (n, 3):
            raise ValueError(f"{path}: field {k!r} must have shape ({n}, 3), got {arrays[k].shape}")
    for k in ("yaw", "yaw_rate", "yaw_acc"):
        if arrays[k].shape[:1] != (n,):
            raise ValueError(f"{path}: field {k!r} must have {n} samples, got shape "
                             f"{arrays[k].shape}")
    for k in ("t", "pos", "vel", "acc", "jerk", "snap", "yaw", "yaw_rate", "yaw_acc"):
        if not np.all(np.isfinite(arrays[k])):
            raise ValueError(f"{path}: field {k!r} has non-finite values (NaN or inf); re-plan "
                             "the trajectory")
    if not np.all(np.diff(arrays["t"]) > 0):
        raise ValueError(f"{path}: field 't' must strictly increase")
    meta = npz_meta(data)
    return SampledTrajectory(arrays["t"], arrays, meta)
