"""The threading policy of the compiled batch kernels (quadrace_env.kernels).

Each kernel's serial and threaded variants run the same per-member body, so they must return
identical numbers; small batches must take the serial one (a threaded call waits for every
thread of numba's pool, milliseconds when another process holds a core).
"""

from __future__ import annotations

import importlib
import pkgutil

import gymnasium as gym
import numba
import numpy as np
import pytest
from numba.core.registry import CPUDispatcher

import quadrace_env
from quadrace_env import course_events as events
from quadrace_env import kernels
from quadrace_env.course import load_course
from quadrace_env.course_events import CHORD_STEP, CourseMonitor
from quadrace_env.envs import observation
from quadrace_env.vehicle import load_vehicle
from quadrace_env.wind import TurbulentWindField

N = 37  # a small batch; both variants are called directly, whatever the threshold


def _rk4_args(rng):
    v = load_vehicle("standard")
    y = np.zeros((N, 22))
    y[:, 0:3] = rng.normal(0.0, 2.0, (N, 3))
    y[:, 3:6] = rng.normal(0.0, 1.0, (N, 3))
    q, _ = np.linalg.qr(rng.normal(size=(N, 3, 3)))
    y[:, 6:15] = (q * np.sign(np.linalg.det(q))[:, None, None]).reshape(N, 9)
    y[:, 15:18] = rng.normal(0.0, 1.0, (N, 3))
    y[:, 18:22] = rng.uniform(2.0, 11.0, (N, 4))
    y[:3, 15] = 2e3  # members beyond the rate bound: frozen
    cmd = rng.uniform(0.0, 12.0, (N, 4))
    return (y, cmd, rng.normal(size=(N, 3)), 0.1 * rng.normal(size=(N, 3)),
            1.0 / rng.uniform(4.0, 5.0, N), 0.002, 3, v.inertia, v.inertia_inv, v.allocation,
            0.02, v.gravity, True)


def _monitor():
    return CourseMonitor(load_course("thesis-8.1"), N, margin=1.0)


def _observation_args(rng):
    mon = _monitor()
    y = rng.normal(size=(N, 22))
    gate = rng.integers(0, mon.n_gates + 1, N)
    return (y, gate, mon.centres, mon.rotations, rng.uniform(-1.0, 1.0, (N, 4)), mon.n_gates,
            np.zeros((N, 37), dtype=np.float32))


def _events_args(rng):
    mon = _monitor()
    gate = rng.integers(0, mon.n_gates + 1, N)
    p0 = mon.centres[gate] + rng.normal(0.0, 0.8, (N, 3))
    p1 = p0 + rng.normal(0.0, 0.5, (N, 3))
    gate[:10] = rng.integers(0, mon.n_gates, 10)  # ten chords through their gate's opening
    axis = mon.rotations[gate[:10], :, 0]
    p0[:10] = mon.centres[gate[:10]] - 0.3 * axis
    p1[:10] = mon.centres[gate[:10]] + 0.3 * axis
    return (p0, p1, gate, mon.centres, mon.rotations, mon.inner, mon.outer, mon.length,
            mon.n_gates, mon.obstacle_centres, mon.obstacle_radii, mon.lo, mon.hi, CHORD_STEP,
            np.zeros(N, bool), np.zeros(N, bool), np.zeros(N, bool), np.zeros(N, bool))


def _sample_args(rng):
    f = TurbulentWindField(5.0, rng=rng, duration=20.0, nodes=4)
    bank = np.stack([f.series, -f.series])
    g = f.grid
    return (bank, rng.integers(0, 2, N), rng.uniform(0.0, 30.0, N),
            rng.normal(0.0, 10.0, (N, 3)), f.e_u, f.e_v, f.e_w, f.mean_speed, f.dt, f.n_t,
            float(g[0]), float(g[1] - g[0]), len(g))


#: inputs of every registered kernel (each a fresh set of arrays: some kernels write in place)
def _drag_args(rng):
    from quadrace_env.disturbances import BankedWind

    y, cmd, _, _, inv_m, dt, _, jm, jinv, alloc, tau, g, freeze = _rk4_args(rng)
    wind = BankedWind(5.0, speed_range=(3.0, 8.0), bank_size=2)
    wind.reset(np.random.default_rng(0), (N,))
    return (y, cmd, inv_m, dt, 3, rng.uniform(0.0, 20.0, N), wind.integrator_drag(), jm, jinv,
            alloc, tau, g, freeze)


ARGS = {"integrator.rk4_step": _rk4_args, "integrator.rk4_drag_steps": _drag_args,
        "race.observe": _observation_args, "events.update": _events_args,
        "wind.sample": _sample_args}


def _package_dispatchers():
    """Every numba dispatcher defined in a quadrace_env module, with its module name."""
    out = []
    for info in pkgutil.walk_packages(quadrace_env.__path__, "quadrace_env."):
        if info.name.endswith("__main__"):
            continue
        mod = importlib.import_module(info.name)
        out += [(info.name, obj) for obj in vars(mod).values()
                if isinstance(obj, CPUDispatcher) and obj.__module__ == info.name]
    return out


def test_every_parallel_kernel_goes_through_the_policy():
    found = _package_dispatchers()
    threaded = {d for _, d in found if d.targetoptions.get("parallel")}
    assert threaded, "no parallel kernel found: the scan is broken"
    assert threaded == {k.parallel for k in kernels.KERNELS.values()}
    assert set(ARGS) == set(kernels.KERNELS)
    for k in kernels.KERNELS.values():
        assert not k.serial.targetoptions.get("parallel"), k.name


@pytest.mark.parametrize("name", sorted(ARGS))
def test_serial_and_parallel_variants_agree_exactly(name):
    _package_dispatchers()  # imports every module, so each kernel is registered
    kernel = kernels.KERNELS[name]
    results = []
    for variant in (kernel.serial, kernel.parallel):
        args = ARGS[name](np.random.default_rng(11))
        ret = variant(*args)
        written = [a for a in args if isinstance(a, np.ndarray)]  # in-place outputs included
        results.append((ret, written))
    (ret_s, arr_s), (ret_p, arr_p) = results
    for a, b in zip(arr_s, arr_p, strict=True):
        np.testing.assert_array_equal(a, b)
    ret_s = () if ret_s is None else ret_s if isinstance(ret_s, tuple) else (ret_s,)
    ret_p = () if ret_p is None else ret_p if isinstance(ret_p, tuple) else (ret_p,)
    for a, b in zip(ret_s, ret_p, strict=True):
        np.testing.assert_array_equal(a, b)
    if name.startswith("integrator."):
        assert ret_s[1][:3].all() and not ret_s[1][3:].any()  # the frozen path ran too
    if name == "events.update":
        assert arr_s[-4].any() and arr_s[-3].any()  # passages and collisions both occur


def test_dispatch_picks_serial_below_the_threshold():
    _package_dispatchers()
    t = kernels.PARALLEL_THRESHOLD
    for k in kernels.KERNELS.values():
        assert k.select(1) is k.serial
        assert k.select(t - 1) is k.serial
        assert k.select(t) is k.parallel


def test_environment_calls_pick_by_batch_size(monkeypatch):
    """A small Race batch (with wind) runs every kernel serially, a large one threaded."""
    import quadrace_env.integrator as integrator
    import quadrace_env.wind as wind

    picked = []

    class Spy:
        def __init__(self, kernel):
            self.kernel = kernel

        def select(self, n):
            variant = self.kernel.select(n)
            picked.append((self.kernel.name, n, variant is self.kernel.parallel))
            return variant

    for mod, attr in ((integrator, "_RK4"), (integrator, "_DRAG"), (observation, "_OBSERVATION"),
                      (events, "_EVENTS"), (wind, "_SAMPLE")):
        monkeypatch.setattr(mod, attr, Spy(getattr(mod, attr)))
    for n in (3, kernels.PARALLEL_THRESHOLD):
        picked.clear()
        # held rotor commands: the period in one drag kernel call; the rate loop's commands
        # change every physics step: the wind sampled and one RK4 step at a time
        for mode in ("rotor_thrusts", "ctbr"):
            venv = gym.make_vec("quadrace/Race-v0", num_envs=n, disturbance="wind",
                                action_mode=mode)
            venv.reset(seed=0)
            venv.step(np.zeros((n, 4), dtype=np.float32))
        assert {name for name, _, _ in picked} == set(kernels.KERNELS)
        assert all(m == n and par == (n >= kernels.PARALLEL_THRESHOLD) for _, m, par in picked)


def test_idle_threads_sleep_unless_the_user_chose(monkeypatch):
    """OMP_WAIT_POLICY=PASSIVE before libgomp loads; the workqueue layer once it is loaded."""
    assert kernels.THREADING in ("user", "passive", "workqueue")
    environ: dict[str, str] = {}  # a bare environment, not this process's
    monkeypatch.setattr(kernels.os, "environ", environ)
    monkeypatch.setattr(numba.config, "THREADING_LAYER", "default")
    monkeypatch.setattr(kernels, "_libgomp_loaded", lambda: True)
    assert kernels.configure_threading() == "workqueue"  # too late for OpenMP's own setting
    assert numba.config.THREADING_LAYER == "workqueue"
    monkeypatch.setattr(numba.config, "THREADING_LAYER", "default")
    monkeypatch.setattr(kernels, "_libgomp_loaded", lambda: False)
    assert kernels.configure_threading() == "passive"
    assert environ == {"OMP_WAIT_POLICY": "PASSIVE"}
    assert kernels.configure_threading() == "user"  # set now: left alone
