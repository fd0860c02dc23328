"""A reference bank: the minimum-time plan of each procedural course seed, planned once.

Track-v0 with ``course="random"`` flies, for each member, the reference of the course
:func:`quadrace_env.random_course.random_course` makes from that member's course seed. Each
reference is planned once by :func:`planners.planner.plan` and kept by the plan cache
(:func:`planners.cache.cached_plan`: an atomic write, keyed by the course's content, the plan
options and the toolkit version), so every member, environment and process that meets the seed
shares the file. The bank's folder is the plan cache (``$QUADRACE_CACHE``) unless ``root``
names another.

Planning takes 10-30 s a course here; pre-plan a bank with::

    python -m planners bank --seeds 0-999 [--course-kwargs '{"gates": 6}'] \
        [--plan-options '{"n_values": 8}'] [--out DIR]

which prints a line per seed and skips the seeds whose entry exists (so it resumes).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path

from planners.cache import cached_plan, entry_path
from planners.planner import PlanOptions
from quadrace_env.procedural import make_random_course

__all__ = ["bank_reference", "build_bank", "is_banked"]


def is_banked(seed: int, *, course_kwargs: Mapping | None = None,
              options: PlanOptions | None = None, root: str | Path | None = None) -> bool:
    """Whether the bank holds ``seed``'s reference already (its cache entry exists)."""
    path = entry_path(make_random_course(seed, course_kwargs), options or PlanOptions(), root=root)
    return path.is_file()


def bank_reference(seed: int, *, course_kwargs: Mapping | None = None,
                   options: PlanOptions | None = None, root: str | Path | None = None):
    """``seed``'s reference, from the bank or planned now and banked (a trajectory)."""
    return cached_plan(make_random_course(seed, course_kwargs), options or PlanOptions(), root=root)


def build_bank(seeds: Iterable[int], *, course_kwargs: Mapping | None = None,
               options: PlanOptions | None = None, root: str | Path | None = None,
               log: Callable[[str], None] = print) -> dict[str, int]:
    """Plan every seed of ``seeds`` not banked yet; one progress line per seed.

    Returns:
        ``{"planned": n, "skipped": n}``.
    """
    seeds = list(seeds)
    opt = options or PlanOptions()
    counts = {"planned": 0, "skipped": 0}
    start = time.perf_counter()
    for j, seed in enumerate(seeds, 1):
        head = f"[{j}/{len(seeds)}] seed {seed}:"
        if is_banked(seed, course_kwargs=course_kwargs, options=opt, root=root):
            counts["skipped"] += 1
            log(f"{head} banked already, skipped")
            continue
        t0 = time.perf_counter()
        ref = bank_reference(seed, course_kwargs=course_kwargs, options=opt, root=root)
        counts["planned"] += 1
        log(f"{head} planned, lap {float(ref.duration):.3f} s in {time.perf_counter() - t0:.1f} s"
            f" (elapsed {time.perf_counter() - start:.0f} s)")
    return counts
