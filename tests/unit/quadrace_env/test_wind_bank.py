"""The wind bank's shortcuts draw the same fields: one factorisation for all, one draw a process."""

from __future__ import annotations

import numpy as np

from quadrace_env import wind
from quadrace_env.wind import TurbulentWindField, WindFieldBank

SMALL = {"duration": 20.0, "nodes": 4}  # 512 frequencies: two blocks of the factorisation


def test_draw_equals_constructor_calls():
    rng_a, rng_b = np.random.default_rng(7), np.random.default_rng(7)
    one_by_one = [TurbulentWindField(4.0, rng=rng_a, **SMALL) for _ in range(3)]
    together = TurbulentWindField.draw(3, 4.0, rng=rng_b, **SMALL)
    for a, b in zip(one_by_one, together, strict=True):
        np.testing.assert_array_equal(a.series, b.series)
    assert rng_a.random() == rng_b.random()  # the generators left in the same state


def test_bank_is_drawn_once_per_process(monkeypatch):
    monkeypatch.setattr(wind, "_BANKS", {})
    first_rng = np.random.default_rng(3)
    first = WindFieldBank(6.0, size=2, rng=first_rng, **SMALL)
    after = first_rng.random()
    calls = []
    monkeypatch.setattr(TurbulentWindField, "draw", lambda *a, **k: calls.append(1))
    again_rng = np.random.default_rng(3)
    again = WindFieldBank(6.0, size=2, rng=again_rng, **SMALL)
    assert not calls and again.series is first.series and not again.series.flags.writeable
    assert again_rng.random() == after  # as if it had drawn the fields itself
