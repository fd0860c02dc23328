"""External disturbances: one protocol, batched, seeded (thesis 7.3).

A disturbance gives the inertial force ``D`` (N) and optionally a body moment (N m) at time
``t`` for the current state; ``reset(rng, batch_shape)`` re-draws any randomness from the
``np.random.Generator`` passed in (no global RNG). ``t`` may be a scalar or a ``B``-shaped
array (each member of a vectorised environment has its own episode clock), and
``reset_members(mask, rngs)`` re-draws only the members where ``mask`` is true, member ``i``
from its own generator ``rngs[i]``; a member reset that way draws exactly what
``reset(rngs[i], ())`` would, so a vectorised environment equals its single copies.

* :class:`NoDisturbance`.
* :class:`SquareWave` — per axis ``A_a sign(sin(2 pi (t - t0_a) / P_a))`` (value ``+A`` on the
  first half period after the offset); defaults are 7.3.1's 2 N / 6 s / 0 s, 0.6 N / 0.7 s /
  2.2 s, 0.8 N / 1.259 s / 3.3 s.
* :class:`Sinusoid` — eq. 7.40: ``[2 sin(0.4330 t), 1 sin(0.2165 t), 0.5 sin(1.7321 t)]`` N.
* :class:`StepGust` — a constant force switched on at ``t0`` (and off at ``t1``).
* :class:`Wind` — drag (eq. 7.41) in a wind from :class:`~quadrace_env.wind.TurbulentWindField`
  (``model="field"``, 7.3.3) or :class:`~quadrace_env.wind.DrydenGust` (``model="dryden"``).
* :class:`BankedWind` — the same drag in turbulent fields from a shared
  :class:`~quadrace_env.wind.WindFieldBank`: per member a realisation, a time offset and
  (optionally randomised) mean speed; cheap to reset, for vectorised environments.
* :class:`MomentStep` — a body moment disturbance (for the rotational observer).
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from quadrace_env.dynamics import QuadState
from quadrace_env.integrator import WindDrag
from quadrace_env.wind import (
    DragParameters,
    DrydenGust,
    TurbulentWindField,
    WindFieldBank,
    drag_force,
)

__all__ = [
    "WithMoment",
    "Disturbance",
    "NoDisturbance",
    "SquareWave",
    "Sinusoid",
    "StepGust",
    "Wind",
    "BankedWind",
    "MomentStep",
    "make_disturbance",
    "DISTURBANCE_NAMES",
]

DISTURBANCE_NAMES = ("none", "square", "sine", "wind", "dryden", "gust")


@runtime_checkable
class Disturbance(Protocol):
    """Force (inertial, N) and moment (body, N m) disturbances."""

    def reset(self, rng: np.random.Generator, batch_shape: tuple[int, ...]) -> None:
        """Re-draw randomness for a new episode."""

    def force(self, t: float, state: QuadState) -> np.ndarray:
        """``B + (3,)`` force at ``t``."""

    def moment(self, t: float, state: QuadState) -> np.ndarray | None:
        """``B + (3,)`` body moment at ``t`` or None."""


def _times(t) -> np.ndarray:
    """``t`` with a trailing axis so per-member clocks broadcast against ``(3,)`` parameters."""
    return np.asarray(t, dtype=float)[..., None]


class _Base:
    def reset(self, rng: np.random.Generator, batch_shape: tuple[int, ...]) -> None:
        self.batch_shape = batch_shape

    def reset_members(self, mask: np.ndarray, rngs) -> None:
        """Nothing to re-draw (deterministic disturbance)."""

    def moment(self, t: float, state: QuadState) -> np.ndarray | None:
        return None


class NoDisturbance(_Base):
    """Still air."""

    def force(self, t: float, state: QuadState) -> np.ndarray:
        """Zero."""
        return np.zeros(state.pos.shape)


class SquareWave(_Base):
    """Per-axis square waves (7.3.1)."""

    def __init__(self, amplitude=(2.0, 0.6, 0.8), period=(6.0, 0.7, 1.259),
                 offset=(0.0, 2.2, 3.3)):
        self.amplitude = np.asarray(amplitude, dtype=float)
        self.period = np.asarray(period, dtype=float)
        self.offset = np.asarray(offset, dtype=float)
        if np.any(self.period <= 0):
            raise ValueError(f"square-wave periods must be > 0 s (got {self.period})")

    def value(self, t: float) -> np.ndarray:
        """``(3,)`` force at time ``t``."""
        phase = np.mod(_times(t) - self.offset, self.period) / self.period
        return np.where(phase < 0.5, self.amplitude, -self.amplitude)

    def force(self, t: float, state: QuadState) -> np.ndarray:
        """Same force for every batch member."""
        return np.broadcast_to(self.value(t), state.pos.shape).copy()


class Sinusoid(_Base):
    """Eq. 7.40 (amplitudes in N, angular frequencies in rad/s)."""

    def __init__(self, amplitude=(2.0, 1.0, 0.5), omega=(0.4330, 0.2165, 1.7321)):
        self.amplitude = np.asarray(amplitude, dtype=float)
        self.omega = np.asarray(omega, dtype=float)

    def value(self, t: float) -> np.ndarray:
        """``(3,)`` force at time ``t``."""
        return self.amplitude * np.sin(self.omega * _times(t))

    def force(self, t: float, state: QuadState) -> np.ndarray:
        """Same force for every batch member."""
        return np.broadcast_to(self.value(t), state.pos.shape).copy()


class StepGust(_Base):
    """Constant force ``value`` (N) on ``[t0, t1)``."""

    def __init__(self, value=(3.0, 0.0, 0.0), t0: float = 1.0, t1: float = np.inf):
        self.value = np.asarray(value, dtype=float)
        self.t0, self.t1 = t0, t1

    def force(self, t: float, state: QuadState) -> np.ndarray:
        """The step."""
        tt = _times(t)
        on = (tt >= self.t0) & (tt < self.t1)
        return np.broadcast_to(self.value * on, state.pos.shape).copy()


class MomentStep(_Base):
    """Constant body moment ``value`` (N m) from ``t0``; no force."""

    def __init__(self, value=(0.02, -0.02, 0.0), t0: float = 1.0):
        self.value = np.asarray(value, dtype=float)
        self.t0 = t0

    def force(self, t: float, state: QuadState) -> np.ndarray:
        """Zero."""
        return np.zeros(state.pos.shape)

    def moment(self, t: float, state: QuadState) -> np.ndarray:
        """The step."""
        return np.broadcast_to(self.value * (_times(t) >= self.t0), state.pos.shape).copy()


class Wind(_Base):
    """Quadratic drag in wind: a turbulent field (7.3.3) or Dryden gusts.

    Each batch member gets its own realisation, drawn in :meth:`reset` (field: one field per
    member, so keep batches of fields small; Dryden: independent filter states).
    """

    def __init__(self, mean_speed: float = 5.0, *, model: str = "field",
                 direction=(1.0, 0.0, 0.0), drag: DragParameters | None = None,
                 dt: float = 0.002, **field_kw):
        if model not in ("field", "dryden"):
            raise ValueError(f"wind model must be 'field' or 'dryden' (got {model!r})")
        if not mean_speed > 0:
            raise ValueError(f"mean wind speed must be > 0 m/s (got {mean_speed})")
        self.mean_speed, self.model = mean_speed, model
        self.drag = drag if drag is not None else DragParameters()
        self.direction = np.asarray(direction, dtype=float)
        self.dt = dt
        self.field_kw = field_kw
        self.fields: list[TurbulentWindField] = []
        self.gust: DrydenGust | None = None
        self._t_last = -np.inf

    def reset(self, rng: np.random.Generator, batch_shape: tuple[int, ...]) -> None:
        """Draw the wind realisations."""
        self.batch_shape = batch_shape
        n = int(np.prod(batch_shape)) if batch_shape else 1
        if self.model == "field":
            self.fields = [TurbulentWindField(self.mean_speed, rng=rng, direction=self.direction,
                                              **self.field_kw) for _ in range(n)]
        else:
            self.gust = DrydenGust(self.mean_speed, rng=rng, batch_shape=batch_shape,
                                   direction=self.direction)
            self._t_last = -np.inf

    def reset_members(self, mask: np.ndarray, rngs) -> None:
        """Draw member ``i``'s field afresh from ``rngs[i]`` (1-D batches, ``model="field"``).

        The Dryden model runs one filter clock and noise stream for the whole batch, so its
        members cannot restart alone: that raises ``ValueError`` (use :class:`BankedWind`, the
        environments' ``wind``, which is cheap to re-draw per member).
        """
        if self.model != "field":
            raise ValueError("the Dryden wind restarts whole batches only (reset); use "
                             "model='field' or BankedWind for per-member resets")
        if not self.fields:
            raise RuntimeError("call reset(rng, batch_shape) before reset_members")
        for i in np.flatnonzero(mask):
            self.fields[i] = TurbulentWindField(self.mean_speed, rng=rngs[i],
                                                direction=self.direction, **self.field_kw)

    def wind_velocity(self, t: float, pos: np.ndarray) -> np.ndarray:
        """``B + (3,)`` wind at the vehicle, m/s."""
        if self.model == "field":
            if not self.fields:
                raise RuntimeError("call reset(rng, batch_shape) before using the wind")
            flat = pos.reshape(-1, 3)
            out = np.stack([f.velocity(t, p) for f, p in zip(self.fields, flat, strict=True)])
            return out.reshape(pos.shape)
        if self.gust is None:
            raise RuntimeError("call reset(rng, batch_shape) before using the wind")
        while self._t_last + self.dt <= t + 1e-12:
            self.gust.step(self.dt)
            self._t_last = t if not np.isfinite(self._t_last) else self._t_last + self.dt
        return np.broadcast_to(self.gust.velocity(), pos.shape)

    def force(self, t: float, state: QuadState) -> np.ndarray:
        """Drag of eq. 7.41 from the relative air velocity."""
        return drag_force(state.vel, self.wind_velocity(t, state.pos), self.drag)


class BankedWind(_Base):
    """Drag (eq. 7.41) in turbulent wind fields drawn once into a :class:`WindFieldBank`.

    Args:
        mean_speed: nominal mean wind speed, m/s (> 0); the bank is drawn at this speed.
        speed_range: ``(lo, hi)`` m/s to draw each member's mean speed uniformly from (domain
            randomisation; ``lo`` may be 0, still air), or None for ``mean_speed``.
        bank_size: realisations in the bank.
        bank_seed: seed of the bank (part of the disturbance's definition, like a map: the
            same seed gives the same fields in every process).
        drag: drag parameters.
        **field_kw: :class:`~quadrace_env.wind.TurbulentWindField` options (direction, ...).

    Per member, :meth:`reset` draws from the episode generator, in this order: the realisation
    (``integers(bank_size)``), the time offset (``uniform(0, period)``) and, with
    ``speed_range``, the mean speed.
    """

    def __init__(self, mean_speed: float = 5.0, *, speed_range: tuple[float, float] | None = None,
                 bank_size: int = 4, bank_seed: int = 0, drag: DragParameters | None = None,
                 **field_kw):
        if not mean_speed > 0:
            raise ValueError(f"mean wind speed must be > 0 m/s (got {mean_speed})")
        if speed_range is not None:
            lo, hi = (float(v) for v in speed_range)
            if not (0 <= lo <= hi and hi > 0):  # lo = 0: some members fly in still air
                raise ValueError("wind speed_range must be 0 <= lo <= hi, hi > 0 m/s (got "
                                 f"{speed_range})")
            speed_range = (lo, hi)
        self.mean_speed = float(mean_speed)
        self.speed_range = speed_range
        self.drag = drag if drag is not None else DragParameters()
        self.bank = WindFieldBank(mean_speed, size=bank_size,
                                  rng=np.random.default_rng(bank_seed), **field_kw)
        self.index = self.offset = self.scale = None

    def _draw(self, rng: np.random.Generator) -> tuple[int, float, float]:
        k = int(rng.integers(self.bank.size))
        off = float(rng.uniform(0.0, self.bank.period))
        speed = self.mean_speed if self.speed_range is None else float(rng.uniform(*self.speed_range))
        return k, off, speed / self.mean_speed

    def reset(self, rng: np.random.Generator, batch_shape: tuple[int, ...]) -> None:
        """Draw every member's realisation, offset and speed from ``rng`` in member order."""
        self.batch_shape = batch_shape
        n = int(np.prod(batch_shape)) if batch_shape else 1
        draws = np.array([self._draw(rng) for _ in range(n)])
        self.index = draws[:, 0].astype(int).reshape(batch_shape)
        self.offset = draws[:, 1].reshape(batch_shape)
        self.scale = draws[:, 2].reshape(batch_shape)

    def reset_members(self, mask: np.ndarray, rngs) -> None:
        """Re-draw members ``i`` where ``mask`` from ``rngs[i]`` (1-D batches)."""
        for i in np.flatnonzero(mask):
            self.index[i], self.offset[i], self.scale[i] = self._draw(rngs[i])

    def wind_velocity(self, t, pos: np.ndarray) -> np.ndarray:
        """``B + (3,)`` wind at the vehicles, m/s."""
        if self.index is None:
            raise RuntimeError("call reset(rng, batch_shape) before using the wind")
        return self.bank.velocity(t, pos, index=self.index, scale=self.scale,
                                  offset=self.offset)

    def force(self, t, state: QuadState) -> np.ndarray:
        """Drag of eq. 7.41 from the relative air velocity."""
        return drag_force(state.vel, self.wind_velocity(t, state.pos), self.drag)

    def integrator_drag(self) -> WindDrag:
        """This drag as :class:`quadrace_env.integrator.WindDrag` (1-D batches).

        For ``integrator.rk4_drag_steps``: a control period's substeps in one call.
        """
        if self.index is None:
            raise RuntimeError("call reset(rng, batch_shape) before using the wind")
        f, g, d = self.bank.field, self.bank.field.grid, self.drag
        return WindDrag(self.bank.series, np.ascontiguousarray(self.index, dtype=np.int64),
                        np.ascontiguousarray(self.scale, dtype=float),
                        np.ascontiguousarray(self.offset, dtype=float), f.e_u, f.e_v, f.e_w,
                        float(f.mean_speed), float(f.dt), int(f.n_t), float(g[0]),
                        float(g[1] - g[0]), len(g), -0.5 * d.rho * d.cd * d.area)


class WithMoment:
    """The force of one disturbance and the body moment of another, acting together."""

    def __init__(self, force_part, moment_part):
        self.f, self.m = force_part, moment_part

    def reset(self, rng: np.random.Generator, batch_shape: tuple[int, ...]) -> None:
        """Both parts, the force's draws first."""
        self.f.reset(rng, batch_shape)
        self.m.reset(rng, batch_shape)

    def force(self, t: float, state: QuadState) -> np.ndarray:
        """The force part's force."""
        return self.f.force(t, state)

    def moment(self, t: float, state: QuadState) -> np.ndarray | None:
        """The moment part's moment."""
        return self.m.moment(t, state)


def make_disturbance(name: str, *, wind_speed: float = 5.0, per_member: bool = False,
                     speed_range: tuple[float, float] | None = None, **kw) -> Disturbance:
    """Disturbance by name: ``none``, ``square``, ``sine``, ``wind``, ``dryden``, ``gust``.

    The one registry of the toolkit (``controllers evaluate``, :func:`~quadrace_env.simulate.
    simulate` and the environments). ``wind`` is drag in the turbulent field of 7.3.3: one
    field for the batch (:class:`Wind`), or with ``per_member`` (vector environments, whose
    members reset alone) a realisation per member from a shared bank (:class:`BankedWind`),
    whose mean speed may be drawn from ``speed_range``.
    """
    if speed_range is not None and not (name == "wind" and per_member):
        raise ValueError("speed_range (a randomised mean wind) needs disturbance 'wind' with "
                         "per_member=True")
    if name == "none":
        return NoDisturbance()
    if name == "square":
        return SquareWave(**kw)
    if name == "sine":
        return Sinusoid(**kw)
    if name == "wind":
        if per_member:
            return BankedWind(wind_speed, speed_range=speed_range, **kw)
        return Wind(wind_speed, model="field", **kw)
    if name == "dryden":
        return Wind(wind_speed, model="dryden", **kw)
    if name == "gust":
        return StepGust(**kw)
    raise ValueError(f"unknown disturbance {name!r}; choose one of {DISTURBANCE_NAMES}")
