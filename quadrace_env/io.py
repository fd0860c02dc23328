"""Small I/O helpers: atomic writes so a killed job never leaves a half-written file.

Every output is written to a temporary file beside it and renamed over it (``os.replace``):
bytes with :func:`atomic_write_bytes`, JSON with :func:`atomic_write_json`, and anything a
library writes by file name (matplotlib's ``savefig``, Pillow, an encoder) inside
:func:`atomic_path`.

Also the up-front checks of output paths (:func:`check_output_file`, :func:`check_output_dir`)
that the command lines run before any long work, :func:`read_npz`, which reads a whole
``.npz`` at once so that a truncated or corrupt archive is one ``ValueError`` naming the file,
:func:`save_figure` (a matplotlib figure saved through :func:`atomic_path`) and
:func:`remove_stale_temporaries`, which clears the temporary files of writes killed before
their rename (a SIGKILL leaves one behind; no reader ever takes it for the file itself), and
:func:`resume_checkpoint`, which a resumable command (the studies) calls before any work so that
a fresh start never overwrites an earlier run's checkpoint unasked.
"""

from __future__ import annotations

import json
import os
import re
import tempfile
import time
import zipfile
import zlib
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

__all__ = ["atomic_path", "atomic_write_bytes", "atomic_write_json", "read_json", "read_npz", "npz_meta",
           "NpzContents", "NPZ_READ_ERRORS", "check_output_file", "check_output_dir", "save_figure",
           "is_temporary", "remove_stale_temporaries", "STALE_AFTER_S", "resume_checkpoint"]

#: how long (seconds since its last change) a temporary file of :func:`atomic_path` must have
#: lain untouched before :func:`remove_stale_temporaries` takes it for a killed write's: a live
#: write renames its file within seconds, so an hour leaves every live one alone
STALE_AFTER_S = 3600.0

#: what reading a damaged ``.npz`` raises, by layer: the zip container (truncated: no central
#: directory; a flipped bit: bad CRC), the deflate stream, a member cut short (numpy's header
#: or array reader), a member the directory names but the archive lacks
NPZ_READ_ERRORS = (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error, KeyError,
                   NotImplementedError)


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """A temporary file beside ``path`` (same suffix) that replaces ``path`` when the block ends.

    For writers that take a file name: the block writes the temporary file; when it ends
    normally the file is flushed to disk and renamed over ``path``, and on any error (a full
    disk included) it is removed, so ``path`` is either the old file or the whole new one.
    An ``OSError`` is re-raised with ``path`` as its file name (and the cause's errno and text).
    The suffix is kept so that writers that pick the format from it (``savefig``) still can.

    Example:
        >>> import tempfile
        >>> from pathlib import Path
        >>> out = Path(tempfile.mkdtemp()) / "a.txt"
        >>> with atomic_path(out) as tmp:
        ...     _ = tmp.write_text("whole")
        >>> out.read_text(), sorted(p.name for p in out.parent.iterdir())
        ('whole', ['a.txt'])
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}",
                                dir=path.parent)
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # a new file's mode (mkstemp makes it 0600)
        os.replace(tmp, path)
    except OSError as exc:  # named by the path the caller gave, not the temporary file's
        tmp.unlink(missing_ok=True)
        if exc.filename == str(path) and exc.filename2 is None:
            raise
        raise OSError(exc.errno, exc.strerror or str(exc), str(path)) from exc
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def is_temporary(path: str | Path) -> bool:
    """Whether ``path``'s name is one :func:`atomic_path` gives its temporary files.

    ``.<stem>.<random>.tmp<.suffix>``: hidden, so no name a writer is asked for (the plan
    cache's entries, a run's files) is ever one.
    """
    return re.fullmatch(r"\..+\.tmp(\.\w+)?", Path(path).name) is not None


def remove_stale_temporaries(folder: str | Path, *, older_than: float = STALE_AFTER_S
                             ) -> list[Path]:
    """Remove the temporary files of writes killed before their rename; returns those removed.

    A file of ``folder`` (not its subfolders) counts when its name is :func:`atomic_path`'s
    (:func:`is_temporary`) and it is unchanged for ``older_than`` seconds, so that a folder
    several processes write at once (the plan cache) keeps every live write's file. A file that
    vanishes meanwhile (another process's cleanup) or cannot be removed is skipped.
    """
    folder = Path(folder)
    now = time.time()
    removed = []
    try:
        entries = list(folder.iterdir())
    except OSError:  # missing, or unreadable: nothing of ours to clean
        return removed
    for p in entries:
        if not is_temporary(p):
            continue
        try:
            if p.is_file() and now - p.stat().st_mtime >= older_than:
                p.unlink()
                removed.append(p)
        except OSError:
            continue
    return removed


def save_figure(fig: Any, path: str | Path, **kwargs: Any) -> Path:
    """``fig.savefig`` (matplotlib) to ``path`` atomically; ``kwargs`` go to ``savefig``.

    The format follows ``path``'s suffix (the temporary file keeps it); returns ``path``.
    """
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, **kwargs)
    return path


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temporary file in the same folder and ``os.replace``."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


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


class NpzContents(Mapping):
    """The arrays of a read ``.npz``: ``data[name]``, ``name in data``, ``data.files``."""

    def __init__(self, arrays: dict, path: Path | None = None):
        self._arrays = arrays
        self.path = path

    @property
    def files(self) -> list[str]:
        """The field names, in the archive's order (as ``numpy.lib.npyio.NpzFile.files``)."""
        return list(self._arrays)

    def __getitem__(self, key: str):
        return self._arrays[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._arrays)

    def __len__(self) -> int:
        return len(self._arrays)


def read_npz(path: str | Path, *, what: str = "file", required: tuple[str, ...] = ()
             ) -> NpzContents:
    """Read a whole ``.npz`` (no pickles) into memory.

    Every member is read here, so a missing file, a folder, a truncated, bit-flipped or
    otherwise unreadable archive (:data:`NPZ_READ_ERRORS`) or a missing field raises one
    ``ValueError`` naming the file (``what`` says what it should be) and the fields, never a
    ``BadZipFile`` or ``EOFError`` later at the first access.
    """
    import numpy as np

    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{what} {path} is a directory; give the .npz file's path")
    if not path.is_file():
        raise ValueError(f"{what} {path} does not exist")
    try:
        data = np.load(path, allow_pickle=False)
    except NPZ_READ_ERRORS as exc:
        raise ValueError(f"{path}: not a readable .npz {what} ({exc or type(exc).__name__}); "
                         "the file is truncated or corrupt (or pickled): re-create it") from None
    if not isinstance(data, np.lib.npyio.NpzFile):  # a bare .npy array, not an archive
        raise ValueError(f"{path}: a single .npy array, not an .npz {what} archive")
    try:
        with data:
            arrays = {k: data[k] for k in data.files}
    except NPZ_READ_ERRORS as exc:
        raise ValueError(f"{path}: not a readable .npz {what} ({exc or type(exc).__name__}); "
                         "the file is truncated or corrupt (or holds pickled objects): re-create "
                         "it") from None
    missing = [k for k in required if k not in arrays]
    if missing:
        raise ValueError(f"{path}: missing field(s) {missing}; a {what} has {list(required)}")
    return NpzContents(arrays, path)


def npz_meta(data) -> dict:
    """The JSON ``meta`` entry of an opened ``.npz`` (``{}`` when absent).

    Raises:
        ValueError: ``meta`` is not a JSON object (the message names the file when ``data``
            came from :func:`read_npz`).
    """
    if "meta" not in data.files:
        return {}
    where = f"{data.path}: " if getattr(data, "path", None) is not None else ""
    try:
        meta = json.loads(str(data["meta"]))
    except json.JSONDecodeError as exc:
        raise ValueError(f"{where}field 'meta' is not JSON ({exc})") from None
    if not isinstance(meta, dict):
        raise ValueError(f"{where}field 'meta' must be a JSON object (got "
                         f"{type(meta).__name__})")
    return meta


def _writable_folder(folder: Path, name: str, option: str) -> None:
    """``folder`` exists or can be made, and a file can be created in it (else ``ValueError``)."""
    probe = folder.absolute()
    try:
        while not probe.exists():
            probe = probe.parent
        if not probe.is_dir():
            raise ValueError(f"{name}: {probe} is a file, so no folder can be made there; "
                             f"choose another {option}")
        with tempfile.TemporaryFile(dir=probe):
            pass
    except OSError as exc:
        raise ValueError(f"{name}: cannot write in {probe} ({exc.strerror or exc}); choose a "
                         f"writable {option}") from None


def check_output_file(path: str | Path, *, option: str = "", kind: str = "file") -> Path:
    """Check, before any work, that ``path`` can be written as a file; returns it as a ``Path``.

    Raises:
        ValueError: ``path`` is a directory or another non-regular file (``/dev/null``: the
            atomic rename would replace the device), or its folder can neither be made nor written
            (the message names ``option``, e.g. ``"--out"``, and says what to give instead;
            ``kind``: e.g. ``".npz file"``).
    """
    path = Path(path)
    name = f"{option} {path}" if option else str(path)
    if path.is_dir():
        raise ValueError(f"{name} is a directory; give a {kind} path")
    if path.exists() and not path.is_file():  # the rename would replace a device or a pipe
        raise ValueError(f"{name} is not a regular file (a device, pipe or socket); give a "
                         f"{kind} path")
    _writable_folder(path.parent, name, option or "path")
    return path


def check_output_dir(path: str | Path, *, option: str = "", files: Sequence[str] = ()) -> Path:
    """Check, before any work, that ``path`` is or can be made a writable folder.

    ``files`` are the names the command writes in it: none may be a folder there (the write
    would fail after the work).

    Raises:
        ValueError: ``path`` is an existing file, the folder can neither be made nor written,
            or one of ``files`` is a folder in it (the message names ``option``, e.g.
            ``"--run-dir"``, and the path).
    """
    path = Path(path)
    name = f"{option} {path}" if option else str(path)
    if path.exists() and not path.is_dir():
        raise ValueError(f"{name} is an existing file, not a folder; give a folder path (it is "
                         "created if missing)")
    _writable_folder(path, name, option or "folder")
    for file in files:
        if (path / file).is_dir():
            raise ValueError(f"{name}: {path / file} is a directory, where this command writes "
                             f"its file {file!r}; remove it or choose another {option or 'folder'}")
    return path


def resume_checkpoint(path: str | Path, *, resume: bool, overwrite: bool = False,
                      keys: Sequence[str] = (), option: str = "--out") -> dict | None:
    """The checkpoint at ``path`` to resume from, or None to start afresh; call before any work.

    With ``resume`` the file (when there is one) must be a JSON object holding ``keys``.
    Without it an existing checkpoint is refused unless ``overwrite``: a fresh start would
    replace the earlier run's items with the new run's first one (hours of work, say).

    Raises:
        ValueError: ``path`` is a folder, or the checkpoint is corrupt, not the command's
            (a key missing) or would be overwritten; the message names the file and says
            which option to give (``option`` names the one that chose the path).
    """
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{path} is a directory, where the checkpoint goes; remove it or "
                         f"choose another {option}")
    if not path.exists():
        return None
    remove_stale_temporaries(path.parent)  # a killed write's temporary files (never read)
    if not resume:
        if overwrite:
            print(f"note: --overwrite: {path} (an earlier run) is replaced as this one goes",
                  flush=True)
            return None
        raise ValueError(f"{path} holds an earlier run; pass --resume to continue it, "
                         f"--overwrite to start afresh (replacing it), or choose another {option}")
    saved = read_json(path)
    missing = [k for k in keys if not isinstance(saved, dict) or k not in saved]
    if missing:
        raise ValueError(f"{path} is not this command's checkpoint (no {', '.join(missing)}); "
                         f"choose another {option}, or --overwrite to start afresh there")
    return saved
