"""Shared data of the hostile-input suites (tests/integration/test_hostile*.py): stand-in
courses, trajectories and run markers, and an ``os`` whose writes hit a full disk."""

from __future__ import annotations

import errno
import os
from pathlib import Path

import numpy as np

import quadrace_env  # noqa: F401  (registers the ids)
from train.fit import RUN_SCHEMA

RAW = ("Traceback", "BadZipFile:", "EOFError", "IsADirectoryError", "FileExistsError",
       "need at least one array", "object is not iterable", "unexpected keyword")

START = {"position": [0.0, 0.0, 0.0]}
FINISH = {"position": [0.0, 2.0, -1.0]}
GATE = {"position": [3.0, 0.0, 0.0], "inner_radius": 0.35, "outer_radius": 1.0, "length": 0.5}
OBSTACLE = {"centre": [3.0, 1.0, -1.0], "radius": 0.5}
#: a 2.2 m gateless hop from rest to rest: plans in under a second
HOP_TOML = ('name = "hop"\n[start]\nposition = [0.0, 0.0, 0.0]\nvelocity = [0.0, 0.0, 0.0]\n'
            'acceleration = [0.0, 0.0, 0.0]\n[finish]\nposition = [0.0, 2.0, -1.0]\n'
            'velocity = [0.0, 0.0, 0.0]\n')


def course_dict(**kw) -> dict:
    return {"name": "hostile", "start": START, "finish": FINISH, **kw}


def run_meta(**kw) -> dict:
    """A schema-1 ``meta.json`` of a run (what ``train fit`` writes)."""
    entry = {"command": ["fit"], "started": "Fri Dec 18 10:00:00 2026", "version": "0.1.0",
             "git_commit": None, "resumed_from_step": None, "checkpoint": None,
             "evaluated_on_resume": False}
    return {"schema": RUN_SCHEMA, "schema_version": 1, "version": "0.1.0", "git_commit": None,
            "command": ["fit"], "started": entry["started"], "history": [entry], **kw}


def trajectory_npz(path: Path, n: int = 41) -> Path:
    """A valid, tiny planner ``.npz``: 1 s of hover at the origin."""
    t = np.linspace(0.0, 1.0, n)
    z3, z1 = np.zeros((n, 3)), np.zeros(n)
    np.savez_compressed(path, t=t, pos=z3, vel=z3, acc=z3, jerk=z3, snap=z3, yaw=z1,
                        yaw_rate=z1, yaw_acc=z1, thrusts=np.full((n, 4), 1.7),
                        meta=np.array('{"course": "hostile"}'))
    return path


def flip(raw: bytes, at: int) -> bytes:
    b = bytearray(raw)
    b[at] ^= 0xFF
    return bytes(b)


class FailingOs:
    """``os`` for quadrace_env.io whose ``fsync`` fails with a full disk (ENOSPC).

    Every atomic write of the toolkit (``atomic_path``, behind ``atomic_write_bytes`` and
    ``atomic_write_json``) flushes its temporary file before the rename: failing there is a
    disk that filled up during the write.
    """

    def __init__(self, real):
        self._real = real

    def __getattr__(self, name):
        return getattr(self._real, name)

    def fsync(self, fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
