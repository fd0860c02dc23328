"""Resets cost what is reset: a partial reset computes the reset members' rows only.

The vector environments' same-step autoreset observes only the members it reset
(``BatchedCore.observe_members``) and Track-v0 refreshes only their base command; both must
give exactly the rows the whole-batch computation gives.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import quadrace_env  # noqa: F401  (registers the ids)

TRACK = {"course": "thesis-6.2", "disturbance": "wind", "start_noise": 0.2}


@pytest.mark.parametrize("env_id,kwargs", [
    ("quadrace/Race-v0", {"disturbance": "wind", "random_start": 0.5}),
    ("quadrace/Track-v0", TRACK),
    ("quadrace/Track-v0", dict(TRACK, base_controller="se3")),
])
def test_partial_reset_rows_equal_the_whole_batch(env_id, kwargs):
    n = 6
    venv = gym.make_vec(env_id, num_envs=n, vectorization_mode="vector_entry_point", **kwargs)
    venv.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(4):
        venv.step(rng.uniform(-0.1, 0.1, (n, 4)).astype(np.float32))
    core = venv.unwrapped.core
    mask = np.array([False, True, False, False, True, False])
    idx = np.flatnonzero(mask)
    core.reset(mask, [np.random.default_rng(100 + i) for i in range(n)], None)
    rows = core.observe_members(idx)
    if env_id == "quadrace/Track-v0":
        wrench, d_hat = core.base_wrench.copy(), core.d_hat.copy()
        core._refresh()  # the whole batch's base command, as before the reset-only refresh
        np.testing.assert_array_equal(wrench, core.base_wrench)
        np.testing.assert_array_equal(d_hat, core.d_hat)
    np.testing.assert_array_equal(rows, core.observe()[idx])


def test_autoreset_patches_only_the_reset_rows():
    """A vector step that resets some members returns their start rows, the others' step rows."""
    n = 4
    venv = gym.make_vec("quadrace/Race-v0", num_envs=n, vectorization_mode="vector_entry_point")
    venv.reset(seed=0)
    falling = np.full((n, 4), -1.0, dtype=np.float32)  # rotors off: every member falls
    for _ in range(400):
        obs, _, te, tr, _ = venv.step(falling)
        done = te | tr
        if done.any():
            break
    assert done.any()
    np.testing.assert_array_equal(obs, venv.unwrapped.core.observe())
