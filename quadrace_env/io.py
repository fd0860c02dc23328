"""Small I/O helpers: atomic writes so a killed job never leaves a half-written file."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

__all__ = ["atomic_write_bytes", "atomic_write_json", "read_json", "read_npz", "npz_meta"]


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temporary file in the same folder and ``os.replace``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_json(path: str | Path, obj: Any) -> None:
    """Atomically write ``obj`` as indented JSON."""
    atomic_write_bytes(path, (json.dumps(obj, indent=2) + "\n").encode())


def read_json(path: str | Path) -> Any:
    """Read a JSON file, with an error naming the file when it is corrupt."""
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: corrupt JSON ({exc}); delete it to start afresh") from exc


def read_npz(path: str | Path, *, what: str = "file", required: tuple[str, ...] = ()):
    """Open an ``.npz`` (no pickles).

    A missing file, an unreadable archive or a missing field raises ``ValueError`` naming the
    file (``what`` says what it should be) and the fields.
    """
    import numpy as np

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{what} {path} does not exist")
    try:
        data = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path}: not a readable .npz ({exc})") from exc
    missing = [k for k in required if k not in data.files]
    if missing:
        raise ValueError(f"{path}: missing field(s) {missing}; a {what} has {list(required)}")
    return data


def npz_meta(data) -> dict:
    """The JSON ``meta`` entry of an opened ``.npz`` (``{}`` when absent)."""
    return json.loads(str(data["meta"])) if "meta" in data.files else {}
