"""Closed-loop simulation: reference -> controller -> dynamics, batched over seeds.

The controller runs at ``control_hz`` and its rotor commands are held over the simulation steps
(``sim_hz``), flown by the environments' simulator, :class:`~quadrace_env.batched_sim.BatchedSim`
(the compiled RK4 kernels, the batch axes flattened to members). The controller sees a
measurement: the state ``latency`` seconds ago plus Gaussian position/velocity noise from the
generator passed in. Disturbance forces and moments are evaluated at every simulation step. A
member whose state diverges (non-finite or runaway) keeps its last finite state for that step,
and one whose rotor command is not finite holds hover thrust for that period; both are marked
diverged and crashed. One that enters a gate's
collision region or a spherical obstacle anywhere along a control step's chord, or leaves the
course box, is marked crashed too (and keeps flying, so the log stays rectangular). That is the
environments' crash rule, the same compiled pass (:class:`~quadrace_env.course_events.
CourseMonitor`, collision samples every ``CHORD_STEP`` m, the box ``BOUNDS_MARGIN`` m around
the course).

Anything with ``evaluate(t) -> point`` (pos ... snap, yaw, yaw rate, yaw acc) and ``duration``
is a reference; anything with ``reset(state)`` and ``command(state, point, dt, feedforward)``
returning an object with ``thrusts``, ``saturated`` and ``d_hat`` is a controller. The
feed-forward point is the reference half a control period ahead (the middle of the interval
over which the command is held).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from quadrace_env.batched_sim import BatchedSim, substeps
from quadrace_env.course import Course
from quadrace_env.course_events import BOUNDS_MARGIN, CourseMonitor
from quadrace_env.disturbances import NoDisturbance
from quadrace_env.dynamics import QuadState
from quadrace_env.flatness import inverse_dynamics
from quadrace_env.vehicle import Vehicle

__all__ = ["SimLog", "simulate", "tracking_metrics", "initial_state"]


@dataclass(frozen=True, eq=False)
class SimLog:
    """Logs at the control instants ``t`` (K,), leading axes ``(K,) + B``.

    Row ``k`` holds the true state at ``t[k]`` (beside the reference at ``t[k]``), the command
    computed there and held until ``t[k + 1]``, and the disturbance at ``t[k]``.

    Attributes:
        t: ``(K,)`` s.
        pos, vel, omega: ``(K,) + B + (3,)`` true states.
        rot: ``(K,) + B + (3, 3)``.
        ref_pos, ref_vel: ``(K, 3)`` reference.
        thrusts: ``(K,) + B + (4,)`` commanded rotor thrusts, N.
        saturated: ``(K,) + B`` mixer saturation flags.
        d_hat: ``(K,) + B + (3,)`` disturbance estimate (NaN for controllers without one).
        force: ``(K,) + B + (3,)`` true disturbance force, N.
        crashed: ``B`` diverged, entered a gate collision region or an obstacle.
        diverged: ``B``.
    """

    t: np.ndarray
    pos: np.ndarray
    vel: np.ndarray
    rot: np.ndarray
    omega: np.ndarray
    ref_pos: np.ndarray
    ref_vel: np.ndarray
    thrusts: np.ndarray
    saturated: np.ndarray
    d_hat: np.ndarray
    force: np.ndarray
    crashed: np.ndarray
    diverged: np.ndarray

    def save(self, path, *, member: tuple[int, ...] | int = (), meta: dict | None = None) -> None:
        """Write batch member ``member`` as a flight log ``.npz`` (:mod:`quadrace_env.flightlog`)."""
        from quadrace_env.flightlog import save_flight_log

        idx = (slice(None),) + (member if isinstance(member, tuple) else (member,))
        save_flight_log(path, t=self.t, pos=self.pos[idx], vel=self.vel[idx], rot=self.rot[idx],
                        omega=self.omega[idx], thrusts=self.thrusts[idx], ref_pos=self.ref_pos,
                        meta=dict(meta or {}, source="simulate"))


def initial_state(reference, *, vehicle: Vehicle, batch_shape: tuple[int, ...] = ()) -> QuadState:
    """The reference's state at ``t = 0`` (attitude and rates from the inverse dynamics)."""
    p = reference.evaluate(np.array([0.0]))
    flat = inverse_dynamics(p.acc, p.jerk, p.snap, p.yaw, p.yaw_rate, p.yaw_acc,
                            vehicle=vehicle, on_singular="nan")
    thr = np.clip(np.nan_to_num(flat.thrusts[0], nan=vehicle.hover_thrust), vehicle.thrust_min,
                  vehicle.thrust_max)

    def b(a):
        return np.broadcast_to(a, batch_shape + a.shape).copy()

    return QuadState(b(p.pos[0]), b(p.vel[0]), b(np.nan_to_num(flat.rot[0])),
                     b(np.nan_to_num(flat.omega[0])), b(thr))


def simulate(
    reference,
    controller,
    *,
    vehicle: Vehicle,
    disturbance=None,
    rng: np.random.Generator | None = None,
    batch_shape: tuple[int, ...] = (),
    sim_hz: float = 500.0,
    control_hz: float = 100.0,
    duration: float | None = None,
    position_noise: float = 0.0,
    velocity_noise: float = 0.0,
    latency: float = 0.0,
    course: Course | None = None,
    state: QuadState | None = None,
) -> SimLog:
    """Fly ``reference`` with ``controller`` on :class:`BatchedSim` (see module docstring)."""
    if sim_hz <= 0 or control_hz <= 0:
        raise ValueError("sim_hz and control_hz must be > 0")
    substeps(sim_hz, control_hz)  # before the reference is evaluated
    if latency < 0 or position_noise < 0 or velocity_noise < 0:
        raise ValueError("latency and noise levels must be >= 0")
    if (position_noise or velocity_noise) and rng is None:
        raise ValueError("sensor noise needs an rng (np.random.Generator)")
    dt_ctrl = 1.0 / control_hz
    total = reference.duration if duration is None else duration
    n_ctrl = int(np.floor(total * control_hz + 1e-9))
    s = state if state is not None else initial_state(reference, vehicle=vehicle,
                                                      batch_shape=batch_shape)
    members = int(np.prod(batch_shape)) if batch_shape else 1
    if state is not None and state.batch_shape != tuple(batch_shape):
        raise ValueError(f"state has batch shape {state.batch_shape} but batch_shape is "
                         f"{tuple(batch_shape)}; pass batch_shape=state.batch_shape")
    if disturbance is not None:
        disturbance.reset(rng if rng is not None else np.random.default_rng(0), batch_shape)
    sim = BatchedSim(members, vehicle=vehicle, control_hz=control_hz, sim_hz=sim_hz,
                     randomization={}, disturbance=NoDisturbance() if disturbance is None
                     else _OneClock(disturbance, batch_shape))
    # nothing is drawn at this reset (no randomisation; the disturbance was reset above)
    sim.reset(np.ones(members, dtype=bool), [rng] * members, _flat(s, members))
    controller.reset(s)
    delay = int(round(latency * sim_hz))
    history = deque([QuadState(*(np.array(a) for a in sim.state))] * (delay + 1),
                    maxlen=delay + 1)

    def record(flat: QuadState) -> np.ndarray:  # every physics step's state, for the latency
        history.append(QuadState(*(np.array(a) for a in flat)))
        return held

    crashed = np.zeros(members, dtype=bool)
    diverged = np.zeros(members, dtype=bool)
    monitor = None if course is None else CourseMonitor(course, members, margin=BOUNDS_MARGIN)
    t_ctrl = np.arange(n_ctrl) * dt_ctrl
    points = reference.evaluate(t_ctrl)
    mids = reference.evaluate(t_ctrl + 0.5 * dt_ctrl)
    logs = {k: [] for k in ("pos", "vel", "rot", "omega", "thrusts", "saturated", "d_hat",
                            "force")}
    for k in range(n_ctrl):
        meas = _shaped(history[0], batch_shape)
        if position_noise or velocity_noise:
            meas = meas._replace(
                pos=meas.pos + position_noise * rng.standard_normal(meas.pos.shape),
                vel=meas.vel + velocity_noise * rng.standard_normal(meas.vel.shape))
        point = type(points)(*(np.broadcast_to(a[k], batch_shape + a[k].shape) for a in points))
        mid = type(mids)(*(np.broadcast_to(a[k], batch_shape + a[k].shape) for a in mids))
        out = controller.command(meas, point, dt_ctrl, feedforward=mid)
        now = _shaped(sim.state, batch_shape)
        for key in ("pos", "vel", "rot", "omega"):
            logs[key].append(np.array(getattr(now, key)))  # the state at t, beside ref(t)
        p_start = sim.state.pos.copy()
        held = np.reshape(np.broadcast_to(out.thrusts, batch_shape + (4,)), (members, 4))
        if delay:
            history.pop()  # the period's first state comes back through record()
            diverged |= sim.advance(record)
        else:
            diverged |= sim.advance(held)
        history.append(QuadState(*(np.array(a) for a in sim.state)))
        if monitor is not None:
            _, hit, outside = monitor.update(p_start, sim.state.pos)
            crashed |= hit | outside
        force = sim.start_force  # set on every period: the disturbance is stepped, not fused
        for key, val in (("thrusts", out.thrusts), ("saturated", out.saturated),
                         ("force", np.reshape(force, batch_shape + (3,)))):
            logs[key].append(np.array(val, copy=True))
        d_hat = out.d_hat if out.d_hat is not None else np.full(batch_shape + (3,), np.nan)
        logs["d_hat"].append(np.array(d_hat, copy=True))
    crashed |= diverged
    arr = {k: np.stack(v) if v else np.zeros((0,)) for k, v in logs.items()}
    return SimLog(t_ctrl, arr["pos"], arr["vel"], arr["rot"], arr["omega"], points.pos,
                  points.vel, arr["thrusts"], arr["saturated"], arr["d_hat"], arr["force"],
                  crashed.reshape(batch_shape), diverged.reshape(batch_shape))


class _OneClock:
    """``simulate``'s disturbance as :class:`BatchedSim` calls it: ``(N,)`` members, one clock.

    The simulator passes per-member clocks (all equal here) and flat states; the disturbance
    sees one time and ``batch_shape`` states, as it was reset. Resets are ``simulate``'s own.
    """

    def __init__(self, disturbance, batch_shape: tuple[int, ...]):
        self.inner, self.batch_shape = disturbance, batch_shape

    def reset(self, rng, batch_shape) -> None:
        """Nothing: ``simulate`` resets the disturbance itself, with its own rng."""

    def reset_members(self, mask, rngs) -> None:
        """Nothing: the members share one episode."""

    def force(self, t, state: QuadState) -> np.ndarray:
        """The inner disturbance's force at the members' (common) time, flat."""
        f = self.inner.force(float(np.ravel(t)[0]), _shaped(state, self.batch_shape))
        return np.reshape(f, state.pos.shape)

    def moment(self, t, state: QuadState) -> np.ndarray | None:
        """The inner disturbance's moment (or None), flat."""
        m = self.inner.moment(float(np.ravel(t)[0]), _shaped(state, self.batch_shape))
        return None if m is None else np.reshape(m, state.pos.shape)


def _flat(state: QuadState, members: int) -> QuadState:
    """``state`` with its batch axes flattened to ``(members,)``."""
    return QuadState(*(np.reshape(a, (members,) + shape)
                       for a, shape in zip(state, _FIELD_SHAPES, strict=True)))


def _shaped(state: QuadState, batch_shape: tuple[int, ...]) -> QuadState:
    """A flat ``(N,)`` state with its batch axes back to ``batch_shape``."""
    return QuadState(*(np.reshape(a, batch_shape + shape)
                       for a, shape in zip(state, _FIELD_SHAPES, strict=True)))


#: the trailing shape of each QuadState field (pos, vel, rot, omega, rotor)
_FIELD_SHAPES = ((3,), (3,), (3, 3), (3,), (4,))


def tracking_metrics(log: SimLog, course: Course | None = None) -> dict:
    """Scalar metrics per batch member (arrays ``B``) and overall.

    Keys: ``rms_pos_error``, ``max_pos_error`` (m), ``rms_pos_error_axes``,
    ``max_pos_error_axes`` (per axis), ``max_vel_error`` (m/s), ``rms_estimate_error`` (N, NaN
    without an observer), ``saturation_fraction``, ``gates_passed``, ``crashed``.
    """
    ref_p = log.ref_pos.reshape(log.ref_pos.shape[:1] + (1,) * (log.pos.ndim - 2) + (3,))
    ref_v = log.ref_vel.reshape(ref_p.shape)
    err = log.pos - ref_p
    dist = np.linalg.norm(err, axis=-1)
    out = {
        "rms_pos_error": np.sqrt(np.mean(dist**2, axis=0)),
        "max_pos_error": dist.max(axis=0),
        "rms_pos_error_axes": np.sqrt(np.mean(err**2, axis=0)),
        "max_pos_error_axes": np.abs(err).max(axis=0),
        "max_vel_error": np.linalg.norm(log.vel - ref_v, axis=-1).max(axis=0),
        "saturation_fraction": log.saturated.mean(axis=0),
        "crashed": log.crashed,
    }
    est = np.linalg.norm(log.d_hat - log.force, axis=-1)
    out["rms_estimate_error"] = np.sqrt(np.mean(est**2, axis=0))
    if course is not None:
        flat = log.pos.reshape(log.pos.shape[0], -1, 3)
        passed = np.array([course.passages(flat[:, i]).count for i in range(flat.shape[1])])
        out["gates_passed"] = passed.reshape(log.pos.shape[1:-1])
    return out
