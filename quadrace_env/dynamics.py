"""Batched rigid-body quadrotor dynamics (thesis eqs. 2.3-2.6) and a fixed-step integrator.

Frames and units: inertial NED frame (``e3`` points down, gravity ``+g e3``), body FRD frame,
SI units. The state is a :class:`QuadState` of arrays with a common leading batch shape ``B``:

    ============  ===========  ===============================================
    field         shape        meaning
    ============  ===========  ===============================================
    ``pos``       ``B + (3,)``  centre-of-mass position x, m (NED)
    ``vel``       ``B + (3,)``  velocity v, m/s (NED)
    ``rot``       ``B + (3,3)`` attitude R in SO(3), body -> inertial
    ``omega``     ``B + (3,)``  body angular velocity Omega, rad/s
    ``rotor``     ``B + (4,)``  actual rotor thrusts f_i, N (each along -b3)
    ============  ===========  ===============================================

Equations of motion (eqs. 2.3-2.6)::

    x' = v,   m v' = m g e3 - f R e3 + D,   R' = R hat(Omega),   J Omega' + Omega x J Omega = M + M_d

with ``[f, M] = L f_rotor`` from the layout's allocation. The rotor thrust is a state so an
optional first-order motor lag ``tau f_i' = f_cmd,i - f_i`` can be modelled; with ``tau = 0``
(the thesis model) the rotor thrust equals the saturated command. Commands are saturated at the
vehicle's ``[thrust_min, thrust_max]`` (the physical limit, not an input check); non-finite
commands raise ``ValueError``.

The integrator is classical RK4 on ``(x, v, R, Omega, f)`` with the attitude projected back to
SO(3) after each step (:func:`quadrace_env.rotations.orthonormalize`), so ``R`` stays orthonormal
to machine precision over any number of steps. Inputs (rotor commands, disturbance force and
moment) are held constant over a step. :func:`step` runs the compiled kernel of
:mod:`quadrace_env.integrator`; :func:`reference_step` is the same step in broadcast numpy over
:func:`derivative`, kept as the kernel's test reference.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from quadrace_env.integrator import MAX_POSITION, MAX_RATE, MAX_SPEED, rk4_step
from quadrace_env.rotations import cross, orthonormalize
from quadrace_env.state import OMEGA, POS, ROT, ROTOR, STATE_SIZE, VEL
from quadrace_env.vehicle import Vehicle

__all__ = [
    "QuadState",
    "DivergenceError",
    "hover_state",
    "derivative",
    "saturate",
    "step",
    "reference_step",
    "pack_state",
    "unpack_state",
    "divergence_mask",
    "rollout",
]


_ZERO4 = np.zeros(4)


class QuadState(NamedTuple):
    """Batched vehicle state; see the module docstring for shapes and units."""

    pos: np.ndarray
    vel: np.ndarray
    rot: np.ndarray
    omega: np.ndarray
    rotor: np.ndarray

    @property
    def batch_shape(self) -> tuple[int, ...]:
        """Leading batch shape ``B``."""
        return self.pos.shape[:-1]

    def index(self, idx) -> QuadState:
        """The sub-batch ``idx`` of every field."""
        return QuadState(*(a[idx] for a in self))

    def copy(self) -> QuadState:
        """A deep copy."""
        return QuadState(*(np.array(a, copy=True) for a in self))


class DivergenceError(RuntimeError):
    """The simulation produced a non-finite or runaway state.

    Attributes:
        step: integration step at which divergence was detected.
        indices: batch indices (tuples) that diverged.
    """

    def __init__(self, step: int, indices: list[tuple[int, ...]]):
        self.step = step
        self.indices = indices
        shown = indices[:5]
        more = f" and {len(indices) - 5} more" if len(indices) > 5 else ""
        super().__init__(
            f"simulation diverged at step {step} for batch index {shown}{more}: state is "
            "non-finite or beyond the divergence bounds (reduce the time step, check the "
            "controller gains or the disturbance magnitude)"
        )


def hover_state(
    *, vehicle: Vehicle, batch_shape: tuple[int, ...] = (), position: np.ndarray | None = None
) -> QuadState:
    """Level hover at ``position`` (default origin) with every rotor at ``m g / 4``."""
    pos = np.zeros(batch_shape + (3,))
    if position is not None:
        pos = pos + np.asarray(position, dtype=float)
    return QuadState(
        pos=pos,
        vel=np.zeros(batch_shape + (3,)),
        rot=np.broadcast_to(np.eye(3), batch_shape + (3, 3)).copy(),
        omega=np.zeros(batch_shape + (3,)),
        rotor=np.full(batch_shape + (4,), vehicle.hover_thrust),
    )


def saturate(thrusts: np.ndarray, *, vehicle: Vehicle,
             thrust_max: np.ndarray | float | None = None) -> np.ndarray:
    """Clip rotor thrusts to ``[thrust_min, thrust_max]``; non-finite input raises ``ValueError``.

    ``thrust_max`` (broadcastable to the thrusts) overrides the vehicle's upper limit.
    """
    thrusts = np.asarray(thrusts, dtype=float)
    if thrusts.shape[-1:] != (4,):
        raise ValueError(f"rotor thrusts must have a last dimension of 4 (got {thrusts.shape})")
    if not np.all(np.isfinite(thrusts)):
        bad = np.argwhere(~np.all(np.isfinite(thrusts), axis=-1))
        raise ValueError(
            f"rotor thrust command is NaN or infinite at batch index {bad[:5].tolist()}; "
            "commands must be finite newtons"
        )
    return np.clip(thrusts, vehicle.thrust_min,
                   vehicle.thrust_max if thrust_max is None else thrust_max)


def derivative(
    state: QuadState,
    command: np.ndarray,
    *,
    vehicle: Vehicle,
    force: np.ndarray | None = None,
    moment: np.ndarray | None = None,
) -> QuadState:
    """Time derivative of ``state`` under saturated rotor commands ``command`` (``B + (4,)``).

    Args:
        state: current state.
        command: saturated rotor thrust commands, N. Used directly when the vehicle has no motor
            lag; otherwise they drive ``rotor`` through the first-order lag.
        vehicle: vehicle parameters.
        force: external force ``D`` in the inertial frame, N, broadcastable to ``B + (3,)``.
        moment: external moment in the body frame, N m, broadcastable to ``B + (3,)``.

    Returns:
        A :class:`QuadState` holding the derivatives of each field.
    """
    tau = vehicle.motor_time_constant
    if tau > 0.0:
        thrusts = state.rotor
        rotor_dot = (command - state.rotor) / tau
    else:
        thrusts = command
        rotor_dot = _ZERO4
    wrench = thrusts @ vehicle.allocation.T
    collective = wrench[..., 0:1]
    torque = wrench[..., 1:]
    if moment is not None:
        torque = torque + moment
    b3 = state.rot[..., :, 2]
    acc = -(collective / vehicle.mass) * b3
    acc[..., 2] += vehicle.gravity
    if force is not None:
        acc = acc + np.asarray(force) / vehicle.mass
    rot_dot = np.empty_like(state.rot)
    w = state.omega
    r = state.rot
    # R hat(w), written out column by column: columns are R @ (e_k x ...)
    rot_dot[..., :, 0] = r[..., :, 1] * w[..., 2:3] - r[..., :, 2] * w[..., 1:2]
    rot_dot[..., :, 1] = r[..., :, 2] * w[..., 0:1] - r[..., :, 0] * w[..., 2:3]
    rot_dot[..., :, 2] = r[..., :, 0] * w[..., 1:2] - r[..., :, 1] * w[..., 0:1]
    jw = w @ vehicle.inertia.T
    omega_dot = (torque - cross(w, jw)) @ vehicle.inertia_inv.T
    return QuadState(state.vel, acc, rot_dot, omega_dot, rotor_dot)


def pack_state(state: QuadState) -> np.ndarray:
    """``(N, STATE_SIZE)`` rows, the fields of :mod:`quadrace_env.state`."""
    batch = state.batch_shape
    n = int(np.prod(batch)) if batch else 1
    y = np.empty((n, STATE_SIZE))
    y[:, POS] = np.reshape(state.pos, (n, 3))
    y[:, VEL] = np.reshape(state.vel, (n, 3))
    y[:, ROT] = np.reshape(state.rot, (n, 9))
    y[:, OMEGA] = np.reshape(state.omega, (n, 3))
    y[:, ROTOR] = np.reshape(state.rotor, (n, 4))
    return y


def unpack_state(y: np.ndarray, batch_shape: tuple[int, ...] | None = None) -> QuadState:
    """The :class:`QuadState` of packed rows ``y`` (views), reshaped to ``batch_shape``."""
    b = (y.shape[0],) if batch_shape is None else batch_shape
    return QuadState(y[:, POS].reshape(b + (3,)), y[:, VEL].reshape(b + (3,)),
                     y[:, ROT].reshape(b + (3, 3)), y[:, OMEGA].reshape(b + (3,)),
                     y[:, ROTOR].reshape(b + (4,)))


def _check_dt(dt: float, vehicle: Vehicle) -> None:
    if not dt > 0:
        raise ValueError(f"dt must be > 0 seconds (got {dt})")
    tau = vehicle.motor_time_constant
    if 0.0 < tau and dt > 2.5 * tau:
        raise ValueError(
            f"dt={dt} s is too long for the motor time constant {tau} s (RK4 is unstable past "
            "2.78 tau); use dt <= 2.5 * motor_time_constant"
        )


def _member_array(value, batch_shape: tuple[int, ...], tail: tuple[int, ...], n: int,
                  name: str) -> np.ndarray:
    try:
        arr = np.broadcast_to(np.asarray(value, dtype=float), batch_shape + tail)
    except ValueError as exc:
        raise ValueError(f"{name} of shape {np.shape(value)} does not broadcast to the batch "
                         f"shape {batch_shape + tail}") from exc
    return np.ascontiguousarray(arr).reshape((n,) + tail)


def step(
    state: QuadState,
    command: np.ndarray,
    dt: float,
    *,
    vehicle: Vehicle,
    force: np.ndarray | None = None,
    moment: np.ndarray | None = None,
    mass: np.ndarray | float | None = None,
    thrust_max: np.ndarray | float | None = None,
) -> QuadState:
    """One RK4 step of length ``dt`` seconds under rotor commands ``command`` (N, ``B + (4,)``).

    Commands are saturated to the vehicle's thrust limits; ``force`` (inertial, N) and ``moment``
    (body, N m) are held constant over the step. The attitude is re-projected onto SO(3). The
    step runs in the compiled kernel of :mod:`quadrace_env.integrator` (threaded from
    :data:`quadrace_env.kernels.PARALLEL_THRESHOLD` members on); :func:`reference_step` is the
    same step in broadcast numpy.

    Args:
        state: current state, batch shape ``B``.
        command: rotor thrust commands, N, broadcastable to ``B + (4,)``.
        dt: step, s.
        vehicle: vehicle parameters.
        force: inertial disturbance force, N, broadcastable to ``B + (3,)``.
        moment: body disturbance moment, N m, broadcastable to ``B + (3,)``.
        mass: per-member mass, kg, broadcastable to ``B`` (domain randomisation); default the
            vehicle's.
        thrust_max: per-member rotor thrust limit, N, broadcastable to ``B``; default the
            vehicle's.
    """
    _check_dt(dt, vehicle)
    batch = state.batch_shape
    n = int(np.prod(batch)) if batch else 1
    hi = None if thrust_max is None else np.asarray(thrust_max, dtype=float)[..., None]
    cmd = saturate(command, vehicle=vehicle, thrust_max=hi)
    zeros = np.zeros((n, 3))
    out, _ = rk4_step(
        pack_state(state),
        _member_array(cmd, batch, (4,), n, "command"),
        zeros if force is None else _member_array(force, batch, (3,), n, "force"),
        zeros if moment is None else _member_array(moment, batch, (3,), n, "moment"),
        np.full(n, 1.0 / vehicle.mass) if mass is None
        else 1.0 / _member_array(mass, batch, (), n, "mass"),
        dt,
        inertia=vehicle.inertia,
        inertia_inv=vehicle.inertia_inv,
        allocation=vehicle.allocation,
        motor_time_constant=vehicle.motor_time_constant,
        gravity=vehicle.gravity,
    )
    return unpack_state(out, batch)


def reference_step(
    state: QuadState,
    command: np.ndarray,
    dt: float,
    *,
    vehicle: Vehicle,
    force: np.ndarray | None = None,
    moment: np.ndarray | None = None,
) -> QuadState:
    """:func:`step` written with the broadcast :func:`derivative` (the kernel's test reference)."""
    _check_dt(dt, vehicle)
    cmd = saturate(command, vehicle=vehicle)
    cmd = np.broadcast_to(cmd, state.batch_shape + (4,))
    if vehicle.motor_time_constant <= 0.0:
        state = state._replace(rotor=np.array(cmd, dtype=float))

    def f(s: QuadState) -> QuadState:
        return derivative(s, cmd, vehicle=vehicle, force=force, moment=moment)

    def add(s: QuadState, k: QuadState, h: float) -> QuadState:
        return QuadState(*(a + h * b for a, b in zip(s, k, strict=True)))

    k1 = f(state)
    k2 = f(add(state, k1, 0.5 * dt))
    k3 = f(add(state, k2, 0.5 * dt))
    k4 = f(add(state, k3, dt))
    new = QuadState(
        *(
            a + (dt / 6.0) * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
            for a, b1, b2, b3, b4 in zip(state, k1, k2, k3, k4, strict=True)
        )
    )
    return new._replace(rot=orthonormalize(new.rot))


def divergence_mask(
    state: QuadState, *, max_position: float = MAX_POSITION, max_speed: float = MAX_SPEED,
    max_rate: float = MAX_RATE
) -> np.ndarray:
    """``B``-shaped boolean: non-finite state or beyond the runaway bounds (m, m/s, rad/s)."""
    finite = np.ones(state.batch_shape, dtype=bool)
    for a in state:
        axes = tuple(range(len(state.batch_shape), a.ndim))
        finite &= np.all(np.isfinite(a), axis=axes)
    with np.errstate(invalid="ignore"):
        runaway = (
            (np.abs(state.pos).max(axis=-1) > max_position)
            | (np.abs(state.vel).max(axis=-1) > max_speed)
            | (np.abs(state.omega).max(axis=-1) > max_rate)
        )
    return ~finite | runaway


class Rollout(NamedTuple):
    """Logged rollout: ``t`` ``(T+1,)`` s, ``states`` with a leading time axis, ``commands``."""

    t: np.ndarray
    states: QuadState
    commands: np.ndarray


def rollout(
    state: QuadState,
    control: Callable[[float, QuadState], np.ndarray],
    *,
    vehicle: Vehicle,
    dt: float,
    steps: int,
    force: Callable[[float, QuadState], np.ndarray] | None = None,
    moment: Callable[[float, QuadState], np.ndarray] | None = None,
) -> Rollout:
    """Integrate ``steps`` RK4 steps with commands ``control(t, state)``; log every state.

    ``force`` and ``moment`` are optional callables ``(t, state) -> array`` evaluated at the
    start of each step. Raises :class:`DivergenceError` naming the step and batch indices as soon
    as any batch member diverges.
    """
    if steps < 0:
        raise ValueError(f"steps must be >= 0 (got {steps})")
    logs = [state]
    cmds = []
    for k in range(steps):
        t = k * dt
        cmd = saturate(control(t, state), vehicle=vehicle)
        cmds.append(np.broadcast_to(cmd, state.batch_shape + (4,)))
        state = step(
            state,
            cmd,
            dt,
            vehicle=vehicle,
            force=None if force is None else force(t, state),
            moment=None if moment is None else moment(t, state),
        )
        bad = divergence_mask(state)
        if np.any(bad):
            raise DivergenceError(k + 1, [tuple(int(i) for i in ix) for ix in np.argwhere(bad)])
        logs.append(state)
    stacked = QuadState(*(np.stack(f) for f in zip(*logs, strict=True)))
    commands = np.stack(cmds) if cmds else np.zeros((0,) + state.batch_shape + (4,))
    return Rollout(t=np.arange(steps + 1) * dt, states=stacked, commands=commands)
