"""Build the planner's robustness suite: ``benchmarks/suite/`` (the planner issue, item 3).

Run: ``python benchmarks/make_suite.py [--seeds 0-23] [--refresh] [--only NAME ...]``.

The racers' held-out set (the generalist racer of docs/results.md is scored against these
limits) is another folder of the same form, without spheres (the race observation does not see
them) and without the thesis courses: ``python benchmarks/make_suite.py --seeds 1000-1019
--obstacles 0 --no-thesis --starts 0 --dir benchmarks/suite/race``.

The suite is the shipped thesis courses plus courses from
:func:`quadrace_env.random_course.random_course` (seed ``s`` with ``s % 3`` spherical obstacles),
each written to ``suite/courses/random-SS.toml``. For every course the full-model time-optimal lap
with free yaw (:func:`planners.optimal.solve_multistart`, the ceiling the planner is measured
against) is solved once and stored in ``suite/limits.json`` with its status, starts and wall
time. The file is rewritten atomically after every course (merged with what other runs wrote
there meanwhile, under a lock), so a killed run resumes where it stopped and two runs with
different ``--only`` lists can share it; ``--refresh`` solves the named courses again.
Courses are data: the TOML files, not the seeds, are what ``bench_planner.py --suite`` reads.
"""

from __future__ import annotations

import argparse
import fcntl
import json
import math
import os
import sys
import time
from pathlib import Path

from quadrace_env.course import MAX_OBSTACLES, course_to_toml, load_course
from quadrace_env.random_course import random_course

SUITE = Path(__file__).resolve().parent / "suite"
THESIS = ("thesis-8.1", "thesis-6.2")
STARTS = (0.0, 180.0)


def seed_range(text: str) -> list[int]:
    """``"0-23"`` or ``"3,5,8"`` as a list of seeds."""
    out: list[int] = []
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        out += list(range(int(lo), int(hi or lo) + 1))
    return out


def course_file(name: str, suite: Path = SUITE) -> str:
    """A suite entry's course: a shipped name, or the TOML under ``suite/courses``."""
    return name if name in THESIS else str(suite / "courses" / f"{name}.toml")


def write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def store_entry(store: Path, name: str, entry: dict) -> dict:
    """Add ``entry`` under ``name`` to the JSON at ``store`` (read again under a lock)."""
    with open(store.with_name(store.name + ".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        limits = json.loads(store.read_text()) if store.exists() else {}
        limits[name] = entry
        write_atomic(store, json.dumps(limits, indent=1, sort_keys=True) + "\n")
    return limits


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0], allow_abbrev=False)
    ap.add_argument("--seeds", type=seed_range, default=seed_range("0-23"))
    ap.add_argument("--only", nargs="+", default=None, help="suite names to (re)solve")
    ap.add_argument("--refresh", action="store_true", help="solve stored limits again")
    ap.add_argument("--obstacles", type=int, default=None,
                    help="spheres on every course (default: seed %% 3)")
    ap.add_argument("--thesis", action=argparse.BooleanOptionalAction, default=True,
                    help="include the thesis courses (default: yes)")
    ap.add_argument("--starts", type=float, nargs="+", default=list(STARTS),
                    help="initial headings of the multi-start, deg (default 0 180)")
    ap.add_argument("--dir", type=Path, default=SUITE,
                    help="suite folder: courses/ and limits.json (default benchmarks/suite)")
    ap.add_argument("--store", type=Path, default=None,
                    help="limits JSON (default DIR/limits.json)")
    args = ap.parse_args(argv)
    from planners.optimal import solve_multistart

    if args.obstacles is not None and not 0 <= args.obstacles <= MAX_OBSTACLES:
        ap.error(f"--obstacles must be in 0-{MAX_OBSTACLES} (got {args.obstacles})")
    if not all(math.isfinite(s) for s in args.starts):
        ap.error(f"--starts must be finite headings in degrees (got {args.starts})")
    if args.dir.exists() and not args.dir.is_dir():
        ap.error(f"--dir {str(args.dir)!r} is a file; give a folder")
    store = args.store or args.dir / "limits.json"
    texts = {}  # every course drawn before anything is written
    for seed in args.seeds:
        name = f"random-{seed:02d}"
        try:
            course = random_course(seed, obstacles=seed % 3 if args.obstacles is None
                                   else args.obstacles)
        except ValueError as exc:
            ap.error(str(exc))
        texts[name] = course_to_toml(course).replace(f'"random-{seed}"', f'"{name}"', 1)
    (args.dir / "courses").mkdir(parents=True, exist_ok=True)
    for name, text in texts.items():
        path = args.dir / "courses" / f"{name}.toml"
        if not path.exists() or path.read_text() != text:
            write_atomic(path, text)
    names = (list(THESIS) if args.thesis else []) + list(texts)
    limits = json.loads(store.read_text()) if store.exists() else {}
    todo = [n for n in names if (args.only is None or n in args.only)
            and (args.refresh or n not in limits)]
    for i, name in enumerate(todo, 1):
        course = load_course(course_file(name, args.dir))
        t0 = time.perf_counter()
        print(f"[{i}/{len(todo)}] {name}: {len(course.gates)} gates, {len(course.obstacles)} "
              "obstacles ...", file=sys.stderr, flush=True)
        try:
            res = solve_multistart(course, initial_yaws_deg=tuple(args.starts))
            entry = {"limit_s": float(res.lap_time), "status": res.status,
                     "starts": res.check.get("starts", []), "iterations": res.iterations}
        except Exception as exc:  # noqa: BLE001 - stored as the entry's status, never dropped
            entry = {"limit_s": None, "status": f"failed: {type(exc).__name__}: {exc}"}
        entry["wall_s"] = round(time.perf_counter() - t0, 1)
        entry["gates"], entry["obstacles"] = len(course.gates), len(course.obstacles)
        limits = store_entry(store, name, entry)
        print(f"    {entry['status']}, limit {entry['limit_s']}, {entry['wall_s']} s",
              file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
