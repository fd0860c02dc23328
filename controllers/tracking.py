"""Tracking controllers with explicit, batched internal state.

All controllers share one interface (:class:`TrackingController`): ``reset(state)`` then, at
every control instant, ``command(state, point, dt)`` with a trajectory point (pos ... snap, yaw,
yaw rate, yaw acceleration) returns a :class:`ControlOutput` — rotor thrusts from the mixer,
the requested wrench, a saturation flag and the disturbance estimate (if any).

``command`` is three steps, also available on their own for callers that change the wrench
before it is mixed (the residual-policy environment): ``request`` (the wrench and estimates),
``mix`` (the wrench to rotor thrusts) and ``update`` (advance any internal state — observers,
integrators — with the thrusts actually applied). ``reset(state, mask)`` re-initialises only the
batch members where ``mask`` is true (vectorised environments reset members independently).

* :class:`SE3Controller` — Lee's controller (the thesis's standard controller).
* :class:`LESOController` — the thesis's modified controller: SE(3) plus the translational
  LESO estimate in thrust and ``b3`` (eqs. 7.24-7.28); optionally (beyond the thesis) a
  rotational ESO whose moment-disturbance estimate is subtracted from the moment command.
* :class:`IntegralSE3Controller` — SE(3) with integral action on the position error (anti-windup
  clamp), a fairer baseline than the thesis's.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Protocol, runtime_checkable

import numpy as np

from controllers.leso import ESOState, eso_gains, leso_step, rotational_eso_step
from controllers.mixer import MixPolicy, mix
from controllers.se3 import Reference, SE3Gains, load_gains, reference_feedforward, se3_wrench
from quadrace_env.dynamics import QuadState
from quadrace_env.vehicle import Vehicle

__all__ = [
    "ControlOutput",
    "TrackingController",
    "SE3Controller",
    "LESOController",
    "IntegralSE3Controller",
    "make_controller",
    "default_gains",
    "CONTROLLER_NAMES",
]

CONTROLLER_NAMES = ("se3", "leso", "se3i")


@dataclass(frozen=True, eq=False)
class ControlOutput:
    """Controller output, leading shape ``B``.

    Attributes:
        thrusts: ``B + (4,)`` rotor thrust commands, N (inside the limits).
        wrench: ``B + (4,)`` requested ``[f, M]`` before mixing.
        saturated: ``B`` the mixer had to change the request.
        d_hat: ``B + (3,)`` translational disturbance estimate (N) or None.
        m_hat: ``B + (3,)`` moment disturbance estimate (N m) or None.
    """

    thrusts: np.ndarray
    wrench: np.ndarray
    saturated: np.ndarray
    d_hat: np.ndarray | None = None
    m_hat: np.ndarray | None = None


@runtime_checkable
class TrackingController(Protocol):
    """What the closed-loop simulation and the environments need from a controller."""

    name: str

    def reset(self, state: QuadState, mask: np.ndarray | None = None) -> None:
        """Clear internal state for a new episode starting at ``state`` (``mask`` members)."""

    def command(self, state: QuadState, point, dt: float, feedforward=None) -> ControlOutput:
        """Rotor commands for the next ``dt`` seconds.

        ``point`` is the reference at the measurement time (errors); ``feedforward``, if given,
        the reference at the middle of the hold interval (acceleration and rate feed-forward),
        which removes most of the zero-order-hold lag of a slow control rate. It may be a
        trajectory point or a precomputed :class:`~controllers.se3.Reference` (its flatness
        feed-forward already evaluated, as the environments do for a fixed timeline).
        """


def default_gains() -> SE3Gains:
    """The SE(3) gains of ``controllers/data/gains.toml`` (thesis 7.3)."""
    return SE3Gains(**load_gains("se3"))


class SE3Controller:
    """Lee's SE(3) controller with the prioritised (default) or clipping mixer."""

    name = "se3"

    def __init__(self, vehicle: Vehicle, *, gains: SE3Gains | None = None,
                 mixer: MixPolicy = "prioritised"):
        self.vehicle = vehicle
        self.gains = gains or default_gains()
        self.mixer = mixer

    def reset(self, state: QuadState, mask: np.ndarray | None = None) -> None:
        """No internal state."""

    def mix(self, wrench: np.ndarray, d_hat=None, m_hat=None) -> ControlOutput:
        """Rotor thrusts for ``wrench`` (``B + (4,)``) with this controller's mixer policy."""
        thrusts, sat = mix(wrench, vehicle=self.vehicle, policy=self.mixer)
        return ControlOutput(thrusts, wrench, sat, d_hat, m_hat)

    def request(self, state: QuadState, point, dt: float, feedforward=None, *,
                extra_force: np.ndarray | None = None) -> ControlOutput:
        """The wrench (and estimates) before mixing; ``thrusts`` and ``saturated`` are None.

        ``extra_force`` (N, inertial) is added to the desired force ``A`` before the attitude
        is computed (a residual force command).
        """
        ref = self._reference(point, feedforward)
        wrench, _ = se3_wrench(state, ref, vehicle=self.vehicle, gains=self.gains,
                               extra_force=extra_force)
        return ControlOutput(None, wrench, None)

    def update(self, state: QuadState, point, thrusts: np.ndarray, dt: float) -> None:
        """Advance internal state over ``dt`` with the applied ``thrusts`` (none here)."""

    def command(self, state: QuadState, point, dt: float, feedforward=None) -> ControlOutput:
        """``request``, ``mix``, ``update``: rotor commands for the next ``dt`` seconds."""
        req = self.request(state, point, dt, feedforward)
        out = self.mix(req.wrench, req.d_hat, req.m_hat)
        self.update(state, point, out.thrusts, dt)
        return out

    def _reference(self, point, feedforward):
        if isinstance(feedforward, Reference):  # precomputed flatness feed-forward
            return replace(feedforward, pos=np.asarray(point.pos), vel=np.asarray(point.vel))
        ref = reference_feedforward(point if feedforward is None else feedforward,
                                    vehicle=self.vehicle)
        if feedforward is not None:
            ref = replace(ref, pos=np.asarray(point.pos), vel=np.asarray(point.vel))
        return ref


class LESOController(SE3Controller):
    """The thesis's modified controller (SE(3) + LESO), optionally with a rotational ESO.

    Attributes:
        observer: translational :class:`~controllers.leso.ESOState` (velocity, ``D/m``).
        rot_observer: rotational ESO state or None.
    """

    name = "leso"

    def __init__(self, vehicle: Vehicle, *, gains: SE3Gains | None = None,
                 beta1: float | None = None, beta2: float | None = None,
                 bandwidth: float | None = None, rotational: bool = False,
                 mixer: MixPolicy = "prioritised"):
        super().__init__(vehicle, gains=gains, mixer=mixer)
        if beta1 is None and beta2 is None and bandwidth is None:
            cfg = load_gains("leso")
            beta1, beta2 = cfg["beta1"], cfg["beta2"]
        self.beta1, self.beta2 = eso_gains(beta1=beta1, beta2=beta2, bandwidth=bandwidth)
        self.rotational = rotational
        rc = load_gains("rotational_leso")
        self.rot_beta1, self.rot_beta2 = eso_gains(beta1=rc["beta1"], beta2=rc["beta2"])
        self.observer: ESOState | None = None
        self.rot_observer: ESOState | None = None

    def reset(self, state: QuadState, mask: np.ndarray | None = None) -> None:
        """Start the observers at the measured velocity / rates with zero disturbance.

        With ``mask`` (``B`` booleans) only those members are reset.
        """
        fresh = ESOState(np.array(state.vel, dtype=float), np.zeros_like(state.vel))
        rot = ESOState(np.array(state.omega, dtype=float), np.zeros_like(state.omega))
        if mask is None or self.observer is None:
            self.observer, self.rot_observer = fresh, rot
            return
        m = np.asarray(mask)[..., None]
        self.observer = ESOState(*(np.where(m, a, b) for a, b in zip(fresh, self.observer,
                                                                      strict=True)))
        self.rot_observer = ESOState(*(np.where(m, a, b) for a, b in zip(rot, self.rot_observer,
                                                                         strict=True)))

    def request(self, state: QuadState, point, dt: float, feedforward=None, *,
                extra_force: np.ndarray | None = None) -> ControlOutput:
        """Modified-controller wrench with the current estimates (eqs. 7.24-7.28)."""
        if self.observer is None:
            self.reset(state)
        d_hat = self.vehicle.mass * self.observer.d_hat
        ref = self._reference(point, feedforward)
        wrench, _ = se3_wrench(state, ref, vehicle=self.vehicle, gains=self.gains,
                               disturbance=d_hat, extra_force=extra_force)
        m_hat = None
        if self.rotational:
            m_hat = self.rot_observer.d_hat @ self.vehicle.inertia.T
            wrench = wrench.copy()
            wrench[..., 1:] -= m_hat
        return ControlOutput(None, wrench, None, d_hat, m_hat)

    def update(self, state: QuadState, point, thrusts: np.ndarray, dt: float) -> None:
        """Advance the observers over ``dt`` with the thrust actually commanded."""
        applied = thrusts @ self.vehicle.allocation.T
        self.observer = leso_step(self.observer, state.vel, applied[..., 0], state.rot, dt,
                                  vehicle=self.vehicle, beta1=self.beta1, beta2=self.beta2)
        if self.rotational:
            self.rot_observer = rotational_eso_step(
                self.rot_observer, state.omega, applied[..., 1:], dt, vehicle=self.vehicle,
                beta1=self.rot_beta1, beta2=self.rot_beta2)


class IntegralSE3Controller(SE3Controller):
    """SE(3) plus ``-k_i int e_x dt`` (clamped to ``limit`` N per axis)."""

    name = "se3i"

    def __init__(self, vehicle: Vehicle, *, gains: SE3Gains | None = None,
                 ki_per_kg: float | None = None, limit: float | None = None,
                 mixer: MixPolicy = "prioritised"):
        super().__init__(vehicle, gains=gains, mixer=mixer)
        cfg = load_gains("integral")
        self.ki = (cfg["ki_per_kg"] if ki_per_kg is None else ki_per_kg) * vehicle.mass
        self.limit = cfg["limit"] if limit is None else limit
        self.integral: np.ndarray | None = None

    def reset(self, state: QuadState, mask: np.ndarray | None = None) -> None:
        """Zero the integrator (of the ``mask`` members only, if given)."""
        if mask is None or self.integral is None:
            self.integral = np.zeros_like(state.pos)
        else:
            self.integral = np.where(np.asarray(mask)[..., None], 0.0, self.integral)

    def request(self, state: QuadState, point, dt: float, feedforward=None, *,
                extra_force: np.ndarray | None = None) -> ControlOutput:
        """SE(3) with the integral force."""
        if self.integral is None:
            self.reset(state)
        ref = self._reference(point, feedforward)
        force = np.clip(-self.ki * self.integral, -self.limit, self.limit)
        if extra_force is not None:
            force = force + extra_force
        wrench, _ = se3_wrench(state, ref, vehicle=self.vehicle, gains=self.gains,
                               extra_force=force)
        return ControlOutput(None, wrench, None)

    def update(self, state: QuadState, point, thrusts: np.ndarray, dt: float) -> None:
        """Integrate the position error (clamped)."""
        self.integral = self.integral + (state.pos - np.asarray(point.pos)) * dt
        bound = self.limit / max(self.ki, 1e-12)
        self.integral = np.clip(self.integral, -bound, bound)


def make_controller(name: str, vehicle: Vehicle, **kw) -> TrackingController:
    """Controller by name: ``se3``, ``leso`` or ``se3i``."""
    if name == "se3":
        return SE3Controller(vehicle, **kw)
    if name == "leso":
        return LESOController(vehicle, **kw)
    if name == "se3i":
        return IntegralSE3Controller(vehicle, **kw)
    raise ValueError(f"unknown controller {name!r}; choose one of {CONTROLLER_NAMES}")
