"""Flight logs: the flown states of a closed-loop simulation or an environment episode, as ``.npz``.

A flight log holds, at times ``t`` (``(K,)`` s): ``pos``, ``vel`` (``(K, 3)``, NED, SI),
``rot`` (``(K, 3, 3)``, body FRD -> NED), ``omega`` (``(K, 3)`` rad/s, body), ``thrusts``
(``(K, 4)`` N, the rotor commands) and optionally ``ref_pos`` (``(K, 3)``, the reference at the
same instants), plus a JSON ``meta`` (``kind = "flight"``, course, layout, source). The planner's
trajectory files (:mod:`quadrace_env.trajectory`) are the other input of the trajectory analyser;
a flight log is told apart by its ``rot`` field. Files are written atomically.
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from quadrace_env.io import atomic_write_bytes, npz_meta, read_npz

__all__ = ["FlightLog", "save_flight_log", "load_flight_log", "FLIGHT_FIELDS"]

FLIGHT_FIELDS = ("t", "pos", "vel", "rot", "omega", "thrusts")
_SHAPES = {"pos": (3,), "vel": (3,), "rot": (3, 3), "omega": (3,), "thrusts": (4,),
           "ref_pos": (3,)}


@dataclass(frozen=True, eq=False)
class FlightLog:
    """A loaded flight log (fields as in the module docstring; ``ref_pos`` may be None)."""

    t: np.ndarray
    pos: np.ndarray
    vel: np.ndarray
    rot: np.ndarray
    omega: np.ndarray
    thrusts: np.ndarray
    ref_pos: np.ndarray | None = None
    meta: dict = field(default_factory=dict)


def _check(arrays: dict, where: str) -> None:
    t = np.asarray(arrays["t"], dtype=float)
    if t.ndim != 1 or len(t) < 2 or np.any(np.diff(t) <= 0):
        raise ValueError(f"{where}: field 't' must be a strictly increasing 1-D array of >= 2 times")
    for k, tail in _SHAPES.items():
        if k in arrays and arrays[k] is not None:
            shape = np.shape(arrays[k])
            if shape != (len(t),) + tail:
                raise ValueError(f"{where}: field {k!r} must have shape {(len(t),) + tail}, got "
                                 f"{shape}")


def save_flight_log(path: str | Path, *, t, pos, vel, rot, omega, thrusts, ref_pos=None,
                    meta: dict | None = None) -> None:
    """Write a flight log ``.npz`` atomically; shapes are checked (``ValueError`` naming the field)."""
    arrays = {"t": t, "pos": pos, "vel": vel, "rot": rot, "omega": omega, "thrusts": thrusts}
    if ref_pos is not None:
        arrays["ref_pos"] = ref_pos
    arrays = {k: np.asarray(v, dtype=float) for k, v in arrays.items()}
    _check(arrays, str(path))
    info = {"kind": "flight"}
    info.update(meta or {})
    buf = io.BytesIO()
    np.savez_compressed(buf, meta=np.array(json.dumps(info)), **arrays)
    atomic_write_bytes(path, buf.getvalue())


def load_flight_log(path: str | Path) -> FlightLog:
    """Load a flight log; a missing field or bad shape raises ``ValueError`` naming it."""
    path = Path(path)
    data = read_npz(path, what="flight log", required=FLIGHT_FIELDS)
    arrays = {k: np.asarray(data[k], dtype=float) for k in data.files if k != "meta"}
    _check(arrays, str(path))
    meta = npz_meta(data)
    return FlightLog(arrays["t"], arrays["pos"], arrays["vel"], arrays["rot"], arrays["omega"],
                     arrays["thrusts"], arrays.get("ref_pos"), meta)
