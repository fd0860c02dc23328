"""The packed state's named fields: a round trip through pack/unpack, and no magic indices."""

import re

import numpy as np

from quadrace_env.dynamics import QuadState, pack_state, unpack_state
from quadrace_env.state import OMEGA, POS, ROT, ROTOR, STATE_SIZE, VEL, layout_slices
from tests.paths import ROOT


def test_the_fields_tile_the_packed_row_and_round_trip():
    fields = (POS, VEL, ROT, OMEGA, ROTOR)
    covered = np.concatenate([np.arange(STATE_SIZE)[f] for f in fields])
    assert np.array_equal(covered, np.arange(STATE_SIZE))
    rng = np.random.default_rng(0)
    s = QuadState(rng.normal(size=(2, 5, 3)), rng.normal(size=(2, 5, 3)),
                  rng.normal(size=(2, 5, 3, 3)), rng.normal(size=(2, 5, 3)),
                  rng.normal(size=(2, 5, 4)))
    y = pack_state(s)
    assert y.shape == (10, STATE_SIZE)
    assert np.array_equal(y[:, ROT].reshape(2, 5, 3, 3), s.rot)  # row-major R
    back = unpack_state(y, (2, 5))
    for a, b in zip(back, s, strict=True):
        assert np.array_equal(a, b)


def test_layout_slices_follow_the_sizes_in_order():
    from quadrace_env.envs.observation import TRACK_OBSERVATION

    sl = layout_slices(TRACK_OBSERVATION)
    assert list(sl) == [n for n, _ in TRACK_OBSERVATION]
    assert sl["position_error"] == slice(0, 3)
    assert sum(s.stop - s.start for s in sl.values()) == sum(n for _, n in TRACK_OBSERVATION)


def test_no_magic_slices_of_the_packed_state():
    """The simulators' packed rows (``y``, ``sim.y``) are read by field name everywhere."""
    magic = re.compile(r"\b(?:sim\.y|self\.y|y)\[[^\]]*\b\d+:\d+")
    found = []
    for package in ("quadrace_env", "controllers", "train"):
        for path in (ROOT / package).rglob("*.py"):
            if path.name == "state.py":
                continue
            for i, line in enumerate(path.read_text().splitlines(), 1):
                if magic.search(line):
                    found.append(f"{path.relative_to(ROOT)}:{i}: {line.strip()}")
    assert not found, "\n".join(found)
