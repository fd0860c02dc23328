"""The one re-timing search against the three loops it replaced (kept here as references)."""

import numpy as np
import pytest

from planners.retime import bracket, doubling_offsets, geometric_steps, stretch_until


def _old_steps(feasible, ratio=1.005, most=1.5):
    """The staged planner's re-check loop: scale *= ratio while it fails and scale < most."""
    scale, ok, calls = 1.0, False, 0
    while not ok and scale < most:
        scale *= ratio
        ok = feasible(scale)
        calls += 1
    return (scale if ok else None), calls


def _old_offsets(feasible, first=1e-6, most=1.02 - 1.0):
    """direct_recheck's settle loop: 1 -+ first 2^k, the faster first."""
    delta, calls = first, 0
    while delta <= most:
        for factor in (1.0 - delta, 1.0 + delta):
            calls += 1
            if feasible(factor):
                return factor, calls
        delta *= 2.0
    return None, calls


def _old_bracket(feasible, most=4.0):
    """stages' _stretch: bracket x1.05 below most, then 20 bisections."""
    calls = [0]

    def f(k):
        calls[0] += 1
        return feasible(k)

    lo = hi = 1.0
    while hi < most and not f(hi):
        lo, hi = hi, hi * 1.05
    for _ in range(20):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if f(mid) else (mid, hi)
    return hi, calls[0]


def _predicates():
    """Thresholds of each kind (slower passes, faster passes, none, every), and ragged sets."""
    rng = np.random.default_rng(0)
    out = [lambda k, c=c: k >= c for c in (1.0, 1.0 + 3e-7, 1.0000049, 1.013, 1.2, 1.49, 1.5,
                                           1.51, 2.0, 3.99, 4.0, 5.0)]
    out += [lambda k, c=c: k <= c for c in (1.0 - 3e-6, 0.99, 0.5)]
    out += [lambda k: False, lambda k: True]
    for _ in range(20):  # not monotone: passes inside random windows
        windows = np.sort(rng.uniform(0.97, 4.5, size=(3, 2)), axis=1)
        out.append(lambda k, w=windows: bool(np.any((w[:, 0] <= k) & (k <= w[:, 1]))))
    return out


@pytest.mark.parametrize("feasible", _predicates())
def test_the_three_schedules_find_what_the_old_loops_found_bit_for_bit(feasible):
    ref, calls = _old_steps(feasible)
    res = stretch_until(feasible, geometric_steps(1.005, 1.5))
    assert (res.factor if res.passed else None, res.trials) == (ref, calls)
    ref, calls = _old_offsets(feasible)
    res = stretch_until(feasible, doubling_offsets(1e-6, 1.02 - 1.0))
    assert (res.factor if res.passed else None, res.trials) == (ref, calls)
    if not res.passed:
        assert res.factor == 1.0
    ref, calls = _old_bracket(feasible)
    res = stretch_until(feasible, bracket(1.05, 4.0, bisections=20))
    assert (res.factor, res.trials) == (ref, calls)
    assert not res.passed or feasible(res.factor)  # a bracket's top is not tried


def test_schedules_are_the_running_products_and_check_their_arguments():
    steps = geometric_steps(1.005, 1.5).trials
    assert steps[0] == 1.005 and steps[-2] < 1.5 <= steps[-1]
    assert all(b == a * 1.005 for a, b in zip(steps, steps[1:], strict=False))
    offsets = doubling_offsets(1e-6, 0.02).trials
    assert offsets[:4] == (1.0 - 1e-6, 1.0 + 1e-6, 1.0 - 2e-6, 1.0 + 2e-6)
    assert max(abs(np.subtract(offsets, 1.0))) <= 0.02 < 2 * max(abs(np.subtract(offsets, 1.0)))
    b = bracket(1.05, 4.0, bisections=20)
    assert b.trials[0] == 1.0 and b.trials[-1] < 4.0 <= b.top == b.trials[-1] * 1.05
    for bad in (lambda: geometric_steps(1.0, 2.0), lambda: bracket(0.9, 2.0, bisections=1),
                lambda: bracket(1.1, 2.0, bisections=-1), lambda: doubling_offsets(0.0, 0.1),
                lambda: geometric_steps(1.1, float("inf"))):
        with pytest.raises(ValueError):
            bad()
    # an unbounded or empty range of offsets: the doubling would never end, or try nothing
    for most in (float("inf"), float("nan"), 0.0, -0.1):
        with pytest.raises(ValueError, match="most must be finite and > 0"):
            doubling_offsets(1e-6, most)
