"""Argument types shared by the command lines (``python -m planners``, ``controllers``, ...).

Each is an ``argparse`` ``type=`` callable: a bad value stops the command while its arguments
are parsed — before any planning, flying or training — with exit status 2 and a message that
names the option and says what to give, e.g.
``argument --out: plan.npz/ is a directory; give a .npz file path``.

The commands write every output atomically (:mod:`quadrace_env.io`: a temporary file renamed
over the old one) and print the paths they wrote.

Every parser of the toolkit is an :class:`ArgumentParser`: ``argparse``'s with
``allow_abbrev=False``, for its subcommands too, so a misspelt or shortened option (``--plan``
for ``--plan-thrust-limit``) is an error rather than silently taken for a longer one.

Example:
    >>> import argparse
    >>> from quadrace_env.cli import ArgumentParser, at_least
    >>> ap = ArgumentParser(prog="demo")
    >>> _ = ap.add_argument("--episodes", type=at_least(1), default=20)
    >>> ap.parse_args(["--episodes", "3"]).episodes
    3
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from quadrace_env.io import check_output_dir, check_output_file

__all__ = ["ArgumentParser", "at_least", "positive_float", "output_file", "output_dir",
           "output_dir_for", "add_resume_options", "add_run_folder", "os_error_message",
           "report_errors"]


class ArgumentParser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` that takes no abbreviated options (nor do its subcommands).

    ``add_subparsers`` makes its subcommands' parsers of this class too, so the default holds
    for them.
    """

    def __init__(self, *args, allow_abbrev: bool = False, **kwargs):
        super().__init__(*args, allow_abbrev=allow_abbrev, **kwargs)


def at_least(low: int) -> Callable[[str], int]:
    """An integer option's type: an ``int`` >= ``low`` (counts: 1; seeds: 0)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an integer >= {low} (got {text!r})") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"must be an integer >= {low} (got {value})")
        return value

    parse.__name__ = f"integer >= {low}"
    return parse


def positive_float(text: str) -> float:
    """A float option's type: a finite number > 0 (rates, speeds, durations)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number > 0 (got {text!r})") from None
    if not (value > 0 and value < float("inf")):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0 (got {text})")
    return value


def output_file(kind: str = "file") -> Callable[[str], Path]:
    """An output file option's type: not a directory, in a folder that can be written.

    ``kind`` names what to give instead of a directory (``".npz file"``, ``".json file"``).
    """

    def parse(text: str) -> Path:
        try:
            return check_output_file(text, kind=kind)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    parse.__name__ = f"{kind} path"
    return parse


def output_dir(text: str) -> Path:
    """An output folder option's type: not an existing file, and it can be made and written."""
    try:
        return check_output_dir(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def output_dir_for(*files: str) -> Callable[[str], Path]:
    """:func:`output_dir` for a command that writes ``files`` there: none may be a folder.

    Example: ``type=output_dir_for("step_response.png", "step_response.json")``.
    """

    def parse(text: str) -> Path:
        try:
            return check_output_dir(text, files=files)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    parse.__name__ = "folder path"
    return parse


def add_resume_options(ap: argparse.ArgumentParser, *, saved_in: str = "--out") -> None:
    """Add ``--resume`` and ``--overwrite``, exclusive, to a command that checkpoints its run.

    ``--resume`` continues the run saved in ``saved_in`` (an option, or words naming where the
    checkpoint is: ``"--plot's .json"``); ``--overwrite`` starts afresh over it. The command
    passes both to :func:`quadrace_env.io.resume_checkpoint` before any work, which refuses a
    fresh start over an earlier run when neither is given.

    Example:
        >>> ap = ArgumentParser(prog="study")
        >>> add_resume_options(ap)
        >>> vars(ap.parse_args(["--resume"]))
        {'resume': True, 'overwrite': False}
    """
    again = ap.add_mutually_exclusive_group()  # continue an earlier run, or replace it
    again.add_argument("--resume", action="store_true", help=f"continue the run saved in {saved_in}")
    again.add_argument("--overwrite", action="store_true",
                       help=f"start afresh where {saved_in} holds an earlier run (replaced)")


def add_run_folder(ap: argparse.ArgumentParser, default: str | Path, files: Sequence[str]) -> None:
    """Add ``--out``, a resumable command's output folder holding ``files``, and its restarts.

    ``--out`` is checked while parsing (:func:`output_dir_for`: none of ``files`` may be a
    folder) and defaults to ``default``; ``--resume`` / ``--overwrite`` are
    :func:`add_resume_options`' about the run saved there.

    Example:
        >>> ap = ArgumentParser(prog="study")
        >>> add_run_folder(ap, "outputs/study", ["runs.json", "summary.json"])
        >>> args = ap.parse_args(["--overwrite"])
        >>> args.out.as_posix(), args.resume, args.overwrite
        ('outputs/study', False, True)
    """
    ap.add_argument("--out", type=output_dir_for(*files), default=Path(default),
                    help="output folder: " + ", ".join(files))
    add_resume_options(ap)


def os_error_message(exc: OSError) -> str:
    """``PATH: cause`` of a failed read or write (a full disk, a folder made read-only, ...)."""
    where = exc.filename2 if exc.filename2 is not None else exc.filename  # a rename's target
    cause = exc.strerror or str(exc) or type(exc).__name__
    return f"{where}: {cause}" if where is not None else cause


def report_errors(label: str, command: Callable[..., int], *args) -> int:
    """Run ``command(*args)``; a ``ValueError`` or ``OSError`` is one line and status 1.

    The toolkit's errors (``CourseError``, ``PlannerError`` among them) are ``ValueError``s that
    name what to change, so the command line prints them instead of a traceback; an
    ``OSError`` (a full disk, say) is printed as the path and the cause
    (:func:`os_error_message`). Outputs are written atomically, so none is left half-written.
    """
    try:
        return command(*args)
    except ValueError as exc:
        print(f"{label} failed: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:
        print(f"{label} failed: {os_error_message(exc)}", file=sys.stderr)
        return 1
