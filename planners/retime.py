"""Re-timing: the least factor on a lap's duration that makes it pass a check.

A lap that just misses a limit is flown again on the same path with its time scaled by a
factor ``k`` (``k > 1`` slower). Three places search such a factor, each with the schedule its
check needs, and all through :func:`stretch_until`, the one search loop:

* :func:`geometric_steps` — ``r, r^2, ...`` up to the first at or past ``most``: the staged
  planner's 1 kHz re-check (:func:`planners.planner.plan`, ``x1.005`` up to 1.5), each trial a
  whole re-check.
* :func:`doubling_offsets` — ``1 - d, 1 + d, 1 - 2d, 1 + 2d, ...`` (the faster first) while the
  offset is at most ``most``: the direct method's last violation
  (:func:`planners.direct_recheck.settle`), where near free fall slower is not always safer.
* :func:`bracket` — ``1, r, r^2, ...`` below ``most`` until one passes, then bisection between
  the last that failed and the first that passed: the penalty stage's optimum and a start just
  outside its rows (:mod:`planners.stages`).

A schedule is data (:class:`Schedule`: its trial factors, built once by the same float products
the searches always used, so every lap stays the same to the last bit); the search reads it.

Example:
    >>> result = stretch_until(lambda k: k * k >= 2.0, bracket(1.05, 4.0, bisections=40))
    >>> result.passed, round(result.factor, 6)
    (True, 1.414214)
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

__all__ = ["Retiming", "Schedule", "bracket", "doubling_offsets", "geometric_steps",
           "stretch_until"]


@dataclass(frozen=True)
class Schedule:
    """The factors a re-timing search tries, in order, and what follows the scan.

    Attributes:
        trials: factors tried in turn until one passes.
        bisections: halvings of the bracket ``[last failed, first passed]`` after the scan (0:
            the first factor that passes is the answer).
        low: the bracket's lower end when the first trial passes.
        top: the bracket's upper end when no trial passes, never tried itself (a bracket whose
            cap was reached), or None: then the search has failed.
    """

    trials: tuple[float, ...]
    bisections: int = 0
    low: float = 1.0
    top: float | None = None


@dataclass(frozen=True)
class Retiming:
    """Outcome of :func:`stretch_until`.

    Attributes:
        factor: the least passing factor found; where none passed, the bracket's top
            (``Schedule.top``, after its bisection) or 1.0.
        passed: whether ``feasible(factor)`` held when it was tried (a bracket's top is not).
        trials: calls of ``feasible``.
    """

    factor: float
    passed: bool
    trials: int


def geometric_steps(ratio: float, most: float) -> Schedule:
    """``ratio, ratio^2, ...`` (running products) up to and including the first ``>= most``.

    For a start already known to fail: 1 itself is not tried.
    """
    _check_ratio(ratio, most)
    trials, factor = [], 1.0
    while factor < most:
        factor *= ratio
        trials.append(factor)
    return Schedule(tuple(trials))


def doubling_offsets(first: float, most: float) -> Schedule:
    """``1 - d, 1 + d`` for ``d = first, 2 first, 4 first, ...`` while ``d <= most``.

    The faster factor of each pair is tried first: the least change to the lap either way.
    ``first`` and ``most`` must be > 0 and ``most`` finite (else the doubling never ends).
    """
    if not first > 0.0:
        raise ValueError(f"first must be > 0 (got {first!r})")
    if not 0.0 < most < float("inf"):
        raise ValueError(f"most must be finite and > 0 (got {most!r})")
    trials, delta = [], first
    while delta <= most:
        trials += [1.0 - delta, 1.0 + delta]
        delta *= 2.0
    return Schedule(tuple(trials))


def bracket(ratio: float, most: float, *, bisections: int) -> Schedule:
    """``1, ratio, ratio^2, ...`` below ``most``, then ``bisections`` halvings of the bracket.

    Where none of them passes, the bracket's top is the first running product ``>= most``
    (not tried), so the result is capped near ``most``.
    """
    _check_ratio(ratio, most)
    if bisections < 0:
        raise ValueError(f"bisections must be >= 0 (got {bisections!r})")
    trials, factor = [], 1.0
    while factor < most:
        trials.append(factor)
        factor *= ratio
    return Schedule(tuple(trials), bisections=bisections, top=factor)


def stretch_until(feasible: Callable[[float], bool], schedule: Schedule) -> Retiming:
    """The first factor of ``schedule`` at which ``feasible`` holds, then its bisection.

    ``feasible(k)`` flies the lap re-timed by ``k`` and says whether it passes; a caller that
    needs what it computed at the answer keeps its last call's (with no bisection, the last
    call is the answer's).
    """
    lo, hi, passed, calls = schedule.low, None, False, 0
    for factor in schedule.trials:
        calls += 1
        if feasible(factor):
            hi, passed = factor, True
            break
        lo = factor
    if hi is None:
        if schedule.top is None:
            return Retiming(1.0, False, calls)
        hi = schedule.top
    for _ in range(schedule.bisections):
        mid = 0.5 * (lo + hi)
        calls += 1
        if feasible(mid):
            hi, passed = mid, True
        else:
            lo = mid
    return Retiming(hi, passed, calls)


def _check_ratio(ratio: float, most: float) -> None:
    if not ratio > 1.0:
        raise ValueError(f"ratio must be > 1 (got {ratio!r})")
    if not most < float("inf"):
        raise ValueError(f"most must be finite (got {most!r})")
