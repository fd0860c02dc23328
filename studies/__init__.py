"""The thesis studies: Monte Carlo runs and reproductions, each also a script of its own.

``python -m studies run NAME --workers N`` runs one of them, spreading its independent items over
N processes with Ray where it has such items (:mod:`studies.__main__` lists which do).

Every study checks its outputs before any work (a folder where a file goes, a file where its
folder goes, a path it cannot write), writes each file atomically (:mod:`quadrace_env.io`: a
temporary file renamed over the old one) and prints what it wrote. A study that checkpoints its
items refuses to start afresh over an earlier run's checkpoint (hours of work, say): give
``--resume`` to continue that run or ``--overwrite`` to start a new one there.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from quadrace_env.cli import output_dir_for
from quadrace_env.io import read_json

__all__ = ["add_output_options", "add_restart_options", "resumed_checkpoint"]


def add_restart_options(ap: argparse.ArgumentParser, what: str) -> None:
    """``--resume`` (continue the run saved in ``what``) and ``--overwrite``, one of them."""
    again = ap.add_mutually_exclusive_group()
    again.add_argument("--resume", action="store_true", help=f"continue the run saved in {what}")
    again.add_argument("--overwrite", action="store_true",
                       help=f"start afresh even where {what} holds an earlier run (replaced)")


def add_output_options(ap: argparse.ArgumentParser, default: str | Path, files: Sequence[str],
                       *, resumable: bool = True) -> None:
    """``--out`` and, for a study that checkpoints, :func:`add_restart_options`.

    ``--out`` is a folder, checked while its arguments are parsed: not a file, writable, and
    none of ``files`` (what the study writes there) a folder in it.
    """
    ap.add_argument("--out", type=output_dir_for(*files), default=Path(default),
                    help=f"output folder (default {default}): {', '.join(files)}")
    if resumable:
        add_restart_options(ap, "--out")
    else:
        ap.add_argument("--overwrite", action="store_true",
                        help="replace the outputs of an earlier run in --out")


def resumed_checkpoint(path: Path, args: argparse.Namespace, keys: Sequence[str], *,
                       option: str = "--out") -> dict[str, Any] | None:
    """The checkpoint at ``path`` to resume from, or None to start afresh; checked before work.

    With ``args.resume`` the file (if any) must be a JSON object with ``keys``; without it an
    existing checkpoint is refused unless ``args.overwrite`` (starting afresh would replace the
    earlier run's items with the new run's first one).

    Raises:
        ValueError: the checkpoint is corrupt or not this study's, or it would be overwritten
            (the message names the file and says which option to give).
    """
    if path.is_dir():
        raise ValueError(f"{path} is a directory, where the study keeps its checkpoint; remove "
                         f"it or choose another {option}")
    if not path.exists():
        return None
    if not args.resume:
        if getattr(args, "overwrite", False):
            print(f"note: --overwrite: {path} (an earlier run) is replaced as this one goes",
                  flush=True)
            return None
        raise ValueError(f"{path} holds an earlier run; pass --resume to continue it, "
                         f"--overwrite to start afresh (replacing it), or choose another {option}")
    saved = read_json(path)
    missing = [k for k in keys if not isinstance(saved, dict) or k not in saved]
    if missing:
        raise ValueError(f"{path} is not this study's checkpoint (no {', '.join(missing)}); "
                         f"choose another {option}, or --overwrite to start afresh there")
    return saved
