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
        core.refresh()  # the whole batch's base command, as before the reset-only refresh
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


@pytest.mark.parametrize("kind", ["none", "wind", "wind-subclass"])
@pytest.mark.parametrize("n", [6, 600])  # 600: the threaded kernels
def test_held_period_in_one_call_equals_the_stepped_loop(kind, n):
    # BatchedSim.advance integrates a held command in still air or banked wind in one kernel
    # call; the same command through the stepped loop (a callable, evaluated every physics
    # step) gives the same states to the bit. A subclass that adds a force keeps the loop.
    from quadrace_env.batched_sim import BatchedSim
    from quadrace_env.disturbances import BankedWind, NoDisturbance
    from quadrace_env.vehicle import load_vehicle

    class Gusty(BankedWind):
        def force(self, t, state):
            return super().force(t, state) + np.array([50.0, 0.0, 0.0])

    v = load_vehicle()
    make = {"none": NoDisturbance, "wind": lambda: BankedWind(6.0, bank_size=2),
            "wind-subclass": lambda: Gusty(6.0, bank_size=2)}[kind]
    rng = np.random.default_rng(4)
    cmd = rng.uniform(0.5, 1.5, (n, 4)) * v.hover_thrust
    sims = []
    for _ in range(2):
        sim = BatchedSim(n, vehicle=v, disturbance=make(), control_hz=100.0, sim_hz=500.0,
                         randomization={"mass": (0.8, 1.2)})
        sim.reset(np.ones(n, bool), [np.random.default_rng(i) for i in range(n)], sim.state)
        sim.y[:, 3:6] = np.random.default_rng(1).normal(0.0, 3.0, (n, 3))
        sims.append(sim)
    held, stepped = sims
    for _ in range(4):
        a = held.advance(cmd)
        b = stepped.advance(lambda s: cmd)
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(held.y, stepped.y)
    assert held.period_kernel == {"none": "steady", "wind": "drag", "wind-subclass": "loop"}[kind]


def test_non_finite_drag_is_named_on_the_one_call_path():
    from quadrace_env.batched_sim import BatchedSim
    from quadrace_env.disturbances import BankedWind
    from quadrace_env.vehicle import load_vehicle
    from quadrace_env.wind import DragParameters

    v = load_vehicle()
    sim = BatchedSim(3, vehicle=v, disturbance=BankedWind(5.0, bank_size=2,
                                                          drag=DragParameters(rho=np.nan)),
                     control_hz=100.0, sim_hz=500.0, randomization={})
    sim.reset(np.ones(3, bool), [np.random.default_rng(i) for i in range(3)], sim.state)
    diverged = sim.advance(np.full((3, 4), v.hover_thrust))
    assert diverged.all() and list(sim.fault) == ["non-finite disturbance force"] * 3
