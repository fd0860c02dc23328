"""The batched physics: ``N`` members' packed states, advanced under a disturbance.

:class:`BatchedSim` holds the packed states ``(N, STATE_SIZE)`` (:mod:`quadrace_env.state`),
per-member mass and thrust limit (domain randomisation), per-member episode clocks and the
disturbance, advanced ``sim_hz / control_hz`` RK4 steps per control step with the disturbance
re-evaluated at every step, in the compiled kernels of :mod:`quadrace_env.integrator`. It is the
one closed-loop simulator: the environments and :func:`quadrace_env.simulate.simulate` (and so
``controllers evaluate``) both step it.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from quadrace_env.disturbances import BankedWind, NoDisturbance
from quadrace_env.dynamics import QuadState, pack_state, saturate, unpack_state
from quadrace_env.integrator import rk4_drag_steps, rk4_step
from quadrace_env.state import ROT, STATE_SIZE
from quadrace_env.vehicle import Vehicle

__all__ = ["BatchedSim", "substeps"]


def substeps(sim_hz: float, control_hz: float) -> int:
    """Physics steps per control step; ``ValueError`` unless ``sim_hz`` is a multiple of it."""
    n_sub = int(round(sim_hz / control_hz))
    if n_sub < 1 or abs(n_sub * control_hz - sim_hz) > 1e-6 * sim_hz:
        raise ValueError(f"sim_hz ({sim_hz}) must be an integer multiple of control_hz "
                         f"({control_hz})")
    return n_sub


class BatchedSim:
    """Physics of ``N`` members: packed states, randomised parameters, clocks, disturbance.

    Args:
        num: members.
        vehicle: nominal vehicle.
        disturbance: a disturbance (reset per member with ``reset_members``).
        control_hz: control rate, Hz.
        sim_hz: physics rate, Hz (an integer multiple of ``control_hz``).
        randomization: ``{"mass": (lo, hi), "thrust_max": (lo, hi)}`` multiplicative ranges.
    """

    def __init__(self, num: int, *, vehicle: Vehicle, disturbance, control_hz: float,
                 sim_hz: float, randomization: dict[str, tuple[float, float]]):
        self.num = num
        self.vehicle = vehicle
        self.disturbance = disturbance
        self.n_sub = substeps(sim_hz, control_hz)
        self.dt_sim = 1.0 / sim_hz
        self.dt_ctrl = 1.0 / control_hz
        self.randomization = randomization
        self.y = np.zeros((num, STATE_SIZE))
        self.y[:, ROT] = np.eye(3).ravel()
        self.mass = np.full(num, vehicle.mass)
        self.thrust_max = np.full(num, vehicle.thrust_max)
        self.steps = np.zeros(num, dtype=np.int64)
        self._zeros = np.zeros((num, 3))
        #: after :meth:`advance`: None, or ``(N,)`` strings naming a non-finite input ("": none)
        self.fault: np.ndarray | None = None
        #: after :meth:`advance`: the ``(N, 3)`` disturbance force at the period's start, or
        #: None where the fused banked-wind call sampled it inside the kernel
        self.start_force: np.ndarray | None = None
        self._kernel = {NoDisturbance: "steady", BankedWind: "drag"}.get(type(disturbance),
                                                                         "loop")
        disturbance.reset(np.random.default_rng(0), (num,))

    @property
    def period_kernel(self) -> str:
        """How a held command's period is integrated, fixed by the disturbance's exact type.

        ``"steady"`` (still air: one kernel call), ``"drag"`` (banked wind: one call that
        samples the wind before each step) or ``"loop"`` (a step at a time; also a subclass,
        which may override ``force``).
        """
        return self._kernel

    @property
    def state(self) -> QuadState:
        """The members' state as views into the packed array (``(N, ...)``)."""
        return unpack_state(self.y)

    @property
    def time(self) -> np.ndarray:
        """``(N,)`` episode time of each member, s."""
        return self.steps * self.dt_ctrl

    def reset(self, mask: np.ndarray, rngs: Sequence[np.random.Generator], state: QuadState
              ) -> None:
        """Put members ``mask`` at ``state`` and draw their parameters.

        ``state`` holds the reset members only: ``(K, ...)`` arrays for the ``K`` members of
        ``mask``, in member order (so a reset costs what is reset, not the batch size).
        Draw order per member (from ``rngs[i]``): the disturbance's draws, then the mass scale,
        then the thrust-limit scale (each only when randomised).
        """
        idx = np.flatnonzero(mask)
        if state.batch_shape != (idx.size,):
            raise ValueError(f"reset state has batch shape {state.batch_shape}; expected "
                             f"({idx.size},), one row per reset member")
        self.y[idx] = pack_state(state)
        self.steps[idx] = 0
        self.disturbance.reset_members(mask, rngs)
        for i in idx:
            for key, arr, nominal in (("mass", self.mass, self.vehicle.mass),
                                      ("thrust_max", self.thrust_max, self.vehicle.thrust_max)):
                if key in self.randomization:
                    arr[i] = nominal * rngs[i].uniform(*self.randomization[key])

    def advance(self, thrusts: np.ndarray | Callable[[QuadState], np.ndarray]) -> np.ndarray:
        """One control period; returns the ``(N,)`` mask of members that diverged (frozen).

        ``thrusts`` is the ``(N, 4)`` rotor command held over the period, or a callable
        ``state -> (N, 4)`` evaluated at every physics step (an inner rate loop). A member
        with a non-finite rotor command, or that diverged on a non-finite disturbance, counts
        as diverged and has the cause named in :attr:`fault` (looked for only then, so it
        costs nothing otherwise).
        """
        v = self.vehicle
        inv_m = 1.0 / self.mass
        hi = self.thrust_max[:, None]
        diverged = np.zeros(self.num, dtype=bool)
        self.fault = None
        self.start_force = None
        held = None if callable(thrusts) else self._command(thrusts, hi, diverged)
        t0 = self.time
        if held is not None and self._kernel == "drag":  # banked wind: one call
            self.y, bad = rk4_drag_steps(
                self.y, held, inv_m, self.dt_sim, t0, self.disturbance.integrator_drag(),
                steps=self.n_sub, inertia=v.inertia, inertia_inv=v.inertia_inv,
                allocation=v.allocation, motor_time_constant=v.motor_time_constant,
                gravity=v.gravity, freeze=True)
            if bad.any():  # name a non-finite drag as the stepped loop does
                self._blame(bad, (("disturbance force", self.disturbance.force(t0, self.state)),))
            self.steps += 1
            return diverged | bad
        fused = held is not None and self._kernel == "steady"
        for j in range(1 if fused else self.n_sub):
            s = self.state
            t = t0 + j * self.dt_sim
            force = self.disturbance.force(t, s)
            moment = self.disturbance.moment(t, s)
            if j == 0:
                self.start_force = force
            cmd = held if held is not None else self._command(thrusts(s), hi, diverged)
            new, bad = rk4_step(
                self.y, cmd, np.ascontiguousarray(force, dtype=float),
                self._zeros if moment is None else np.ascontiguousarray(moment, dtype=float),
                inv_m, self.dt_sim, inertia=v.inertia, inertia_inv=v.inertia_inv,
                allocation=v.allocation, motor_time_constant=v.motor_time_constant,
                gravity=v.gravity, freeze=True, steps=self.n_sub if fused else 1)
            diverged |= bad
            if bad.any():
                self._blame(bad, (("disturbance force", force), ("disturbance moment", moment)))
            self.y = new
        self.steps += 1
        return diverged

    def _command(self, thrusts: np.ndarray, hi: np.ndarray, diverged: np.ndarray) -> np.ndarray:
        """Saturated rotor command; a member's non-finite command ends that member only.

        Such a member is marked in ``diverged`` and :attr:`fault` and holds hover thrust for the
        rest of the period (the others fly on); found from ``saturate``'s own check, so the
        finite case costs nothing extra.
        """
        try:
            return np.ascontiguousarray(saturate(thrusts, vehicle=self.vehicle, thrust_max=hi))
        except ValueError:
            t = np.asarray(thrusts, dtype=float)
            if t.shape != (self.num, 4):
                raise
            ok = np.isfinite(t).all(axis=1)
            self._blame(~ok, (("rotor command", t),))
            diverged |= ~ok
            t = np.where(ok[:, None], t, self.vehicle.hover_thrust)
            return np.ascontiguousarray(saturate(t, vehicle=self.vehicle, thrust_max=hi))

    def _blame(self, bad: np.ndarray, inputs: tuple) -> None:
        """Name in :attr:`fault` the first non-finite input of each member of ``bad``."""
        for name, value in inputs:
            if value is None:
                continue
            finite = np.isfinite(np.asarray(value, dtype=float))
            ok = (finite.reshape(self.num, -1).all(axis=1) if finite.ndim >= 2
                  else np.full(self.num, finite.all()))
            hit = bad & ~ok
            if hit.any():
                if self.fault is None:
                    self.fault = np.full(self.num, "", dtype=object)
                hit &= self.fault == ""
                self.fault[hit] = f"non-finite {name}"
