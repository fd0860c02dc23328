"""``quadrace/Race-v0``: fly a gate course from the start through every gate to the finish."""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence

import numpy as np
from gymnasium import spaces
from numba import njit, prange

from controllers.mixer import mix
from controllers.se3 import Reference, se3_wrench
from controllers.tracking import default_gains
from quadrace_env.dynamics import QuadState
from quadrace_env.envs.base import (
    BatchedCore,
    BatchedEnv,
    BatchedVectorEnv,
    _Common,
    check_choice,
    check_distance,
    check_positive,
    episode_steps,
)
from quadrace_env.envs.courses import course_table, draw_course_seeds
from quadrace_env.envs.events import CourseMonitor
from quadrace_env.kernels import BatchKernel
from quadrace_env.rotations import euler_to_matrix, norm
from quadrace_env.state import OMEGA, OMEGA0, POS, POS0, ROT, ROT0, VEL, VEL0

__all__ = ["RaceCore", "RaceEnv", "RaceVectorEnv", "ACTION_MODES", "ACCELERATION_CLIPS",
           "MAX_REPLAY_RECORDS", "MAX_START_SPEED", "RACE_OBSERVATION"]

ACTION_MODES = ("rotor_thrusts", "ctbr", "acceleration")
#: top speed of a random start (``start_speed``), m/s: a tenth of the velocity observations
#: bound, so that a start is inside the observation space
MAX_START_SPEED = 100.0
#: most replay-start records (``replay_capacity`` x gates; 256 x 5 by default): the buffers
#: are allocated when the environment is built, 208 bytes a record
MAX_REPLAY_RECORDS = 1_000_000
#: how an acceleration command is made reachable (see RaceCore.feasible_acceleration)
ACCELERATION_CLIPS = ("vertical_first", "direction")

#: observation layout: (name, size); see the RaceEnv docstring for frames and units
RACE_OBSERVATION = (
    ("position_in_gate", 3),
    ("velocity_in_gate", 3),
    ("attitude_in_gate", 6),
    ("body_rates", 3),
    ("gate1_position", 3),
    ("gate1_attitude", 6),
    ("gate2_position", 3),
    ("gate2_attitude", 6),
    ("previous_action", 4),
)
_OBS_DIM = sum(n for _, n in RACE_OBSERVATION)
# bounds: positions within the divergence bound (1e4 m), speeds and rates (1e3), unit entries
_OBS_BOUND = np.concatenate([np.full(3, 1e4), np.full(3, 1e3), np.ones(6), np.full(3, 1e3),
                             np.full(3, 1e4), np.ones(6), np.full(3, 1e4), np.ones(6),
                             np.ones(4)]).astype(np.float32)


@njit(cache=True, inline="always")
def _observe_member(b, y, gate, centres, rotations, prev_action, n_gates, out
                    ):  # pragma: no cover - compiled
    """Fill row ``b`` of ``out`` (``(N, 37)``) as the RaceEnv docstring's table.

    Compiled: in numpy, with its ``(N, 3, 3)`` gathers, the observation was most of a large
    batch's step time.
    """
    g = gate[b]
    rg = rotations[g]
    for i in range(3):  # R_g^T (x - c), R_g^T v
        out[b, i] = (rg[0, i] * (y[b, POS0] - centres[g, 0])
                     + rg[1, i] * (y[b, POS0 + 1] - centres[g, 1])
                     + rg[2, i] * (y[b, POS0 + 2] - centres[g, 2]))
        out[b, 3 + i] = (rg[0, i] * y[b, VEL0] + rg[1, i] * y[b, VEL0 + 1]
                         + rg[2, i] * y[b, VEL0 + 2])
    for c in range(2):  # columns 0, 1 of R_g^T R (R row-major: R[i, j] at ROT0 + 3 i + j)
        for i in range(3):
            out[b, 6 + 3 * c + i] = (rg[0, i] * y[b, ROT0 + c] + rg[1, i] * y[b, ROT0 + 3 + c]
                                     + rg[2, i] * y[b, ROT0 + 6 + c])
    for i in range(3):
        out[b, 12 + i] = y[b, OMEGA0 + i]
    col = 15
    for k in (1, 2):
        gk = min(g + k, n_gates)
        for i in range(3):
            out[b, col + i] = (rg[0, i] * (centres[gk, 0] - centres[g, 0])
                               + rg[1, i] * (centres[gk, 1] - centres[g, 1])
                               + rg[2, i] * (centres[gk, 2] - centres[g, 2]))
        rk = rotations[gk]
        for c in range(2):
            for i in range(3):
                out[b, col + 3 + 3 * c + i] = (rg[0, i] * rk[0, c] + rg[1, i] * rk[1, c]
                                               + rg[2, i] * rk[2, c])
        col += 9
    for i in range(4):
        out[b, 33 + i] = prev_action[b, i]


# serial and threaded variants, picked by batch size (quadrace_env.kernels)
@njit(cache=True)
def _race_observation_serial(y, gate, centres, rotations, prev_action, n_gates, out
                             ):  # pragma: no cover - compiled
    for b in range(y.shape[0]):
        _observe_member(b, y, gate, centres, rotations, prev_action, n_gates, out)


@njit(cache=True, parallel=True)
def _race_observation_parallel(y, gate, centres, rotations, prev_action, n_gates, out
                               ):  # pragma: no cover - compiled
    for b in prange(y.shape[0]):
        _observe_member(b, y, gate, centres, rotations, prev_action, n_gates, out)


_OBSERVATION = BatchKernel("race.observe", _race_observation_serial, _race_observation_parallel)


class RaceCore(BatchedCore):
    """Batched state, observation, reward and termination of ``Race-v0`` (see :class:`RaceEnv`)."""

    observation_layout = RACE_OBSERVATION

    def __init__(self, num: int, *, course="thesis-8.1", course_kwargs: dict | None = None,
                 course_seeds=None, layout: str = "standard",
                 action_mode: str = "rotor_thrusts", disturbance: str = "none",
                 wind_speed: float = 5.0, disturbance_kwargs: dict | None = None,
                 control_hz: float = 100.0, sim_hz: float = 500.0, episode_seconds: float = 30.0,
                 max_episode_steps: int | None = None, domain_randomization: dict | None = None,
                 progress_weight: float = 1.0, gate_weight: float = 10.0,
                 crash_weight: float = 10.0, rate_weight: float = 1e-3, time_weight: float = 0.0,
                 finish_radius: float = 1.0,
                 start_noise: float = 0.1, random_start: float = 0.0,
                 start_speed: float = 2.0, bounds_margin: float = 3.0,
                 max_body_rate: float = 8.0, rate_gain: float = 20.0, max_accel: float = 6.0,
                 thrust_share: float = 0.95, acceleration_clip: str = "vertical_first",
                 target_offset: float = 0.0,
                 approach_distance: float = 0.0, approach_radius: float = 1.0,
                 miss_terminates: bool = False, replay_start: float = 0.0,
                 replay_capacity: int = 256,
                 render_mode: str | None = None, render_modes: Sequence[str] = ()):
        common = _Common(course=course, layout=layout, disturbance=disturbance,
                         wind_speed=wind_speed, disturbance_kwargs=disturbance_kwargs,
                         control_hz=control_hz, sim_hz=sim_hz,
                         domain_randomization=domain_randomization, render_mode=render_mode,
                         render_modes=render_modes, course_kwargs=course_kwargs,
                         course_seeds=course_seeds)
        self.num = num
        self.course = common.course
        self.vehicle = common.vehicle
        self.control_hz = common.control_hz
        self.action_mode = check_choice("action_mode", action_mode, ACTION_MODES)
        self.max_steps = episode_steps(max_episode_steps, episode_seconds, self.control_hz)
        self.weights = {k: float(v) for k, v in (("progress", progress_weight),
                                                 ("gate", gate_weight), ("crash", crash_weight),
                                                 ("rate", rate_weight), ("time", time_weight))}
        for k, v in self.weights.items():
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"{k}_weight must be a finite number >= 0 (got {v})")
        self.finish_radius = check_positive("finish_radius", finish_radius)
        self.start_noise = check_distance("start_noise", start_noise)
        self.random_start = float(random_start)
        if not (np.isfinite(self.random_start) and 0.0 <= self.random_start <= 1.0):
            raise ValueError(f"random_start must be a probability in [0, 1] (got {random_start!r})")
        self.replay_start = float(replay_start)
        if not (np.isfinite(self.replay_start) and 0.0 <= self.replay_start <= 1.0
                and self.random_start + self.replay_start <= 1.0):
            raise ValueError("replay_start must be a probability in [0, 1] with random_start + "
                             f"replay_start <= 1 (got replay_start={replay_start!r}, "
                             f"random_start={random_start!r})")
        if not (isinstance(replay_capacity, (int, np.integer)) and replay_capacity >= 1):
            raise ValueError(f"replay_capacity must be an integer >= 1 (got {replay_capacity!r})")
        if common.random_course and self.replay_start > 0:
            raise ValueError("replay_start needs a fixed course (its records are per gate); "
                             "with course='random' leave replay_start=0")
        if int(replay_capacity) * len(self.course.gates) > MAX_REPLAY_RECORDS:
            raise ValueError(f"replay_capacity={replay_capacity!r} records per gate x "
                             f"{len(self.course.gates)} gates is above MAX_REPLAY_RECORDS = "
                             f"{MAX_REPLAY_RECORDS} (quadrace_env.envs.race; each record is a "
                             "state and an action); give a smaller replay_capacity")
        self.start_speed = float(start_speed)
        if not (np.isfinite(self.start_speed) and 0 <= self.start_speed <= MAX_START_SPEED):
            raise ValueError(f"start_speed must be in [0, {MAX_START_SPEED:g}] m/s "
                             f"(MAX_START_SPEED; got {start_speed!r})")
        self.max_body_rate = check_positive("max_body_rate", max_body_rate)
        self.rate_gain = check_positive("rate_gain", rate_gain)
        self.max_accel = check_positive("max_accel", max_accel)
        self.thrust_share = float(thrust_share)
        if not (np.isfinite(self.thrust_share) and 0.0 < self.thrust_share <= 1.0):
            raise ValueError(f"thrust_share must be in (0, 1] (got {thrust_share!r})")
        self.acceleration_clip = check_choice("acceleration_clip", acceleration_clip,
                                              ACCELERATION_CLIPS)
        hover_share = self.vehicle.hover_thrust / self.vehicle.thrust_max
        if self.acceleration_clip == "direction" and self.thrust_share <= hover_share:
            raise ValueError(f"thrust_share={thrust_share!r} cannot hold hover (the vehicle "
                             f"needs {hover_share:.3f} of its thrust); acceleration_clip="
                             "'direction' scales commands about hover: raise thrust_share")
        self.attitude_gains = default_gains()
        self.sim = common.make_sim(num)
        if not self.course.gates:
            raise ValueError(f"course {self.course.name!r} has no gates; Race-v0 needs at least one")
        margin = check_distance("bounds_margin", bounds_margin, positive=True)
        self.gates = CourseMonitor(self.course, num, margin=margin)
        self.n_gates = self.gates.n_gates
        self.centres, self.rotations = self.gates.centres, self.gates.rotations
        self.lo, self.hi = self.gates.lo, self.gates.hi
        # course="random": every member on its own course (quadrace_env.envs.courses)
        self.table, self.course_seed = course_table(common, num, margin)
        self.course_seeds = common.course_seeds
        self.gates = self.gates if self.table is None else self.table
        if not isinstance(miss_terminates, (bool, np.bool_)):
            raise ValueError(f"miss_terminates must be True or False (got {miss_terminates!r})")
        self.miss_terminates = bool(miss_terminates)
        self.target_offset = check_distance("target_offset", target_offset, signed=True)
        self.approach_distance = check_distance("approach_distance (0: no approach funnel)",
                                                approach_distance)
        self.approach_radius = check_positive("approach_radius", approach_radius)
        self.opening = None
        self._derive()
        self.prev_dist = np.zeros(num)
        self.prev_action = np.zeros((num, 4))
        self.last_thrusts = np.zeros((num, 4))
        self.observation_space = spaces.Box(-_OBS_BOUND, _OBS_BOUND, dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (4,), np.float32)
        self.trail: deque = deque(maxlen=5000)
        # replay starts: per gate, the packed states and previous actions of members just
        # past it (ring buffers; filled only when replay_start > 0)
        n_state = self.sim.y.shape[1]
        self.replay_states = np.zeros((self.n_gates, int(replay_capacity), n_state))
        self.replay_actions = np.zeros((self.n_gates, int(replay_capacity), 4))
        self.replay_count = np.zeros(self.n_gates, dtype=np.int64)

    def _derive(self) -> None:
        """Progress targets, approach points and start poses of the course(s), computed once.

        Fixed course: ``(G + 1, ...)`` arrays indexed by gate; ``course="random"``: the
        :class:`~quadrace_env.envs.courses.CourseTable`'s padded ``(S, G + 1, ...)`` arrays,
        indexed ``[slot, gate]`` (see :meth:`_at`); re-derived when a course is added.
        """
        src = self.gates if self.table is None else self.table
        centres, rotations = src.centres, src.rotations
        n = np.atleast_1d(np.asarray(src.n_gates))
        gate_no = np.arange(centres.shape[-2])
        real = (gate_no < n[:, None]).reshape(centres.shape[:-1])  # gates, not the finish
        axis = rotations[..., :, 0]
        # progress targets: each gate's centre moved `offset` m along its passing direction
        self.targets = centres + np.where(real[..., None], self.target_offset * axis, 0.0)
        # approach points, approach_distance m before each gate centre (the finish: itself)
        self.approach_points = np.where(real[..., None],
                                        centres - self.approach_distance * axis, self.targets)
        courses = [self.course] if self.table is None else self.table.courses
        starts = np.array([c.start.position for c in courses])
        d0 = centres.reshape(-1, *centres.shape[-2:])[:, 0] - starts
        yaw = np.arctan2(d0[:, 1], d0[:, 0])
        # the course start's attitude, computed once (a reset computes only random starts')
        rot = euler_to_matrix(np.stack([np.zeros_like(yaw), np.zeros_like(yaw), yaw], axis=-1))
        if self.table is None:
            self.start_position, self.start_yaw, self.start_rotation = starts[0], float(yaw[0]), rot[0]
        else:
            self.start_position, self.start_yaw, self.start_rotation = starts, yaw, rot

    def _at(self, arr: np.ndarray, gate, members=slice(None)) -> np.ndarray:
        """``arr[gate]`` (fixed course) or ``arr[slot, gate]`` of ``members`` (random courses)."""
        if self.table is None:
            return arr[gate]
        return arr[self.table.slot[members], gate]

    def _member_n_gates(self, members=slice(None)):
        """Each member's gate count (an int for a fixed course)."""
        return self.n_gates if self.table is None else self.table.n_gates[self.table.slot[members]]

    @property
    def next_gate(self) -> np.ndarray:
        """``(N,)`` index of each member's next gate (``n_gates``: the finish)."""
        return self.gates.next_gate

    # --- episode bookkeeping -------------------------------------------------------------
    def reset(self, mask, rngs, options):
        """Members ``mask`` start at the course start, level, facing the first gate, at rest.

        Draws per member (from ``rngs[i]``): the start offset (uniform in a cube of half-side
        ``start_noise``); then, only when ``random_start > 0``, whether this episode starts
        behind a random gate instead (see :class:`RaceEnv`'s Starting State); then the
        disturbance and domain-randomisation draws. With ``course="random"`` the course seed
        is drawn first (:mod:`quadrace_env.envs.courses`; ``options["course_seed"]`` picks it).
        """
        idx = np.flatnonzero(mask)
        k = idx.size  # start states for the reset members only (row j: member idx[j])
        if self.table is not None:
            self._draw_courses(idx, rngs, options)
        start_pos = self._start(self.start_position, idx) * np.ones((k, 1))
        start_yaw = self._start(np.asarray(self.start_yaw), idx) * np.ones(k)
        n_gates = self._member_n_gates(idx) * np.ones(k, dtype=np.int64)
        pos = np.zeros((k, 3))
        vel = np.zeros((k, 3))
        yaw = start_yaw.copy()
        first = np.zeros(k, dtype=np.int64)
        replayed: list[tuple[int, int, int]] = []  # (member, gate passed, buffer slot)
        for j, i in enumerate(idx):
            pos[j] = start_pos[j] + rngs[i].uniform(-1.0, 1.0, 3) * self.start_noise
            if self.replay_start > 0 and self.replay_count.any():
                u = rngs[i].random()
                if u < self.replay_start:
                    filled = np.flatnonzero(self.replay_count)
                    g = int(filled[rngs[i].integers(filled.size)])
                    slot = int(rngs[i].integers(min(self.replay_count[g],
                                                    self.replay_states.shape[1])))
                    replayed.append((i, g, slot))
                    first[j] = g + 1
                    continue
                take_random = u < self.replay_start + self.random_start
            else:
                take_random = self.random_start > 0 and rngs[i].random() < self.random_start
            if take_random:
                gk = int(rngs[i].integers(1, n_gates[j] + 1))  # the gate (or finish) to fly to
                centres = self._start(self.gates.centres, i)
                axis = self._start(self.gates.rotations, i)[gk - 1][:, 0]  # of the gate passed
                pos[j] += centres[gk - 1] + axis * rngs[i].uniform(0.6, 2.0) - start_pos[j]
                vel[j] = axis * rngs[i].uniform(0.0, self.start_speed)
                d = centres[gk] - pos[j]
                yaw[j] = np.arctan2(d[1], d[0])
                first[j] = gk
        rot = np.broadcast_to(self._start(self.start_rotation, idx), (k, 3, 3)).copy()
        turned = np.flatnonzero(yaw != start_yaw)  # random starts face their own gate
        if turned.size:
            rot[turned] = euler_to_matrix(np.stack([np.zeros(turned.size),
                                                    np.zeros(turned.size), yaw[turned]], axis=-1))
        hover = np.full((k, 4), self.vehicle.hover_thrust)
        self.sim.reset(mask, rngs, QuadState(pos, vel, rot, np.zeros((k, 3)), hover))
        self.prev_action[idx] = 0.0
        for i, g, slot in replayed:
            self.sim.y[i] = self.replay_states[g, slot]
            self.prev_action[i] = self.replay_actions[g, slot]
        self.gates.next_gate[idx] = first
        self.prev_dist[idx] = self.potential(self.sim.y[idx, POS], first, idx)
        self.last_thrusts[idx] = self.vehicle.hover_thrust
        if mask[0]:
            self.trail.clear()
            self.trail.append(self.sim.y[0, POS].copy())
        info = {"gates_passed": self.next_gate.copy()}
        if self.table is not None:
            info["course_seed"] = self.course_seed.copy()
        return info

    def _start(self, arr: np.ndarray, members):
        """A per-course array for ``members``: itself (fixed course) or ``arr[slot[members]]``."""
        return arr if self.table is None else arr[self.table.slot[members]]

    def _draw_courses(self, idx: np.ndarray, rngs, options) -> None:
        """Members ``idx`` draw their course seeds and take those courses' slots."""
        seeds = draw_course_seeds(idx, rngs, options, self.course_seeds)
        before = len(self.table.courses)
        for i, seed in zip(idx, seeds, strict=True):
            self.table.slot[i] = self.table.slot_of(int(seed))
        self.course_seed[idx] = seeds
        if len(self.table.courses) != before:
            self._derive()
            if self.opening is not None:
                self.set_opening(self.opening)
        self.course = self.table.courses[self.table.slot[0]]

    def potential(self, p: np.ndarray, gate: np.ndarray, members=slice(None)) -> np.ndarray:
        """``(N,)`` distance to go, m: the progress reward is its decrease over a step.

        Without an approach funnel (``approach_distance = 0``) the distance from ``p`` to the
        gate's progress target. With one, the funnel is the cone on the gate's axis from the
        approach point (``approach_distance`` m before the centre, radius ``approach_radius``)
        to the opening; inside it the distance to the target, outside it the distance to the
        approach point plus the approach point's distance to the target. The same function
        of position is used before and after each step, so flying in and out of the funnel
        earns nothing.
        """
        to_target = norm(p - self._at(self.targets, gate, members))
        a = self.approach_distance
        if a == 0.0:
            return to_target
        d = p - self._at(self.gates.centres, gate, members)
        axis = self._at(self.gates.rotations, gate, members)[:, :, 0]
        ax = np.einsum("ni,ni->n", d, axis)
        lat = norm(d - ax[:, None] * axis)
        inner = np.minimum(self._at(self.gates.inner, gate, members), self.approach_radius)
        inside = ((ax >= -a) & (ax <= 0.0)
                  & (lat <= inner + (self.approach_radius - inner) * (-ax / a)))
        pre = self._at(self.approach_points, gate, members)
        around = (norm(p - pre)
                  + norm(pre - self._at(self.targets, gate, members)))
        return np.where(inside | (gate == self._member_n_gates(members)), to_target, around)

    def set_opening(self, radius: float | None) -> None:
        """A training curriculum: every gate's opening widened to at least ``radius`` m.

        The pass test and the collision tube's inner wall use ``max(own, radius)`` (the tube
        vanishes where that reaches the outer radius); ``None`` restores the course's gates.
        """
        if radius is not None:
            r = float(radius)
            if not (np.isfinite(r) and r > 0):
                raise ValueError(f"opening radius must be a positive number of m (got "
                                 f"{radius!r})")
        self.opening = radius
        courses = [self.course] if self.table is None else self.table.courses
        monitors = [self.gates] if self.table is None else self.table.monitors
        for course, mon in zip(courses, monitors, strict=True):
            own = np.array([g.inner_radius for g in course.gates])
            mon.inner[:-1] = own if radius is None else np.maximum(own, float(radius))
        if self.table is not None:
            for s, mon in enumerate(monitors):
                self.table.inner[s, :mon.inner.size] = mon.inner

    def _rate_loop(self, actions: np.ndarray):
        v = self.vehicle
        collective = (actions[:, 0] + 1.0) * 2.0 * v.thrust_max
        w_cmd = actions[:, 1:] * self.max_body_rate

        def thrusts(state: QuadState) -> np.ndarray:
            w = state.omega
            jw = w @ v.inertia.T
            moment = (self.rate_gain * (w_cmd - w)) @ v.inertia.T + np.cross(w, jw)
            out, _ = mix(np.concatenate([collective[:, None], moment], axis=1), vehicle=v)
            self.last_thrusts = out
            return out

        return thrusts

    def _attitude_loop(self, actions: np.ndarray):
        v = self.vehicle
        acc = self.feasible_acceleration(actions[:, :3] * self.max_accel)
        yaw = actions[:, 3] * np.pi
        zeros = np.zeros_like(acc)

        def thrusts(state: QuadState) -> np.ndarray:
            # zero position/velocity error: Lee's law reduces to the acceleration command
            ref = Reference(state.pos, state.vel, acc, yaw, zeros, zeros)
            wrench, _ = se3_wrench(state, ref, vehicle=v, gains=self.attitude_gains)
            out, _ = mix(wrench, vehicle=v)
            self.last_thrusts = out
            return out

        return thrusts

    def feasible_acceleration(self, acc: np.ndarray) -> np.ndarray:
        """``acc`` (``(N, 3)``, NED) with its thrust ``m (a - g e3)`` inside ``thrust_share``.

        ``F = thrust_share x`` the nominal vehicle's four-rotor limit (like the attitude loop,
        it knows only the nominal model under domain randomisation). Both rules leave a
        reachable command unchanged and never cost height a command did not ask to lose (the
        vehicle hovers at 89 % of its thrust: a saturated tilt would fall):

        * ``acceleration_clip="vertical_first"``: the vertical force is clipped to
          ``[0, F]``, then the horizontal part scaled to fit ``|f| <= F``. A full climb
          leaves no horizontal force at all.
        * ``"direction"``: the command keeps its direction from hover and is shortened to the
          boundary, ``a = s a_d`` with the largest ``s <= 1`` for which ``|m (s a_d - g e3)|
          <= F`` (hover lies inside, so ``s`` is the positive root of a quadratic), and the
          thrust may not pull down (``s a_z <= g``). Climb and horizontal command share what is
          left in proportion, so every component of the command keeps a say.
        """
        m, g = self.vehicle.mass, self.vehicle.gravity
        cap = self.thrust_share * 4.0 * self.vehicle.thrust_max
        if self.acceleration_clip == "direction":
            # |s a - g e3|^2 = (F/m)^2:  s^2 |a|^2 - 2 s g a_z + g^2 - (F/m)^2 = 0
            aa = np.einsum("ni,ni->n", acc, acc)
            b = g * acc[:, 2]
            c = (cap / m) ** 2 - g ** 2  # > 0 (hover reachable), checked in __init__
            root = (b + np.sqrt(b * b + aa * c)) / np.maximum(aa, 1e-300)
            s = np.minimum(1.0, root)
            pull = acc[:, 2] > g  # more than free fall asked: the thrust cannot pull down
            s[pull] = np.minimum(s[pull], g / acc[pull, 2])
            return acc * s[:, None]
        fz = np.clip(m * (acc[:, 2] - g), -cap, 0.0)
        fh = m * acc[:, :2]
        room = np.sqrt(np.maximum(cap ** 2 - fz ** 2, 0.0))
        planar = np.linalg.norm(fh, axis=-1)
        scale = np.where(planar > room, room / np.maximum(planar, 1e-12), 1.0)
        out = np.empty_like(acc)
        out[:, :2] = fh * scale[:, None] / m
        out[:, 2] = fz / m + g
        return out

    def step(self, actions):
        """Advance one control period for every member (see :class:`RaceEnv`)."""
        a = actions
        if self.action_mode == "rotor_thrusts":
            cmd = 0.5 * (a + 1.0) * self.vehicle.thrust_max
            self.last_thrusts = np.minimum(cmd, self.sim.thrust_max[:, None])
        elif self.action_mode == "ctbr":
            cmd = self._rate_loop(a)
        else:
            cmd = self._attitude_loop(a)
        p0 = self.sim.y[:, POS].copy()
        diverged = self.sim.advance(cmd)
        p1 = self.sim.y[:, POS]
        g = self.next_gate.copy()
        passed, collision, out = self.gates.update(p0, p1)
        dist_old = self.potential(p1, g)
        dist_new = dist_old.copy()  # differs only where a gate was passed this step
        moved = np.flatnonzero(self.next_gate != g)
        if moved.size:
            dist_new[moved] = self.potential(p1[moved], self.next_gate[moved], moved)
        n_gates = self._member_n_gates()
        finish = self._at(self.targets, n_gates)
        success = ((self.next_gate == n_gates)
                   & (norm(p1 - finish) < self.finish_radius))
        missed = self.gates.missed.copy()
        crash = (collision | out | diverged | (missed & self.miss_terminates)) & ~success
        w = self.weights
        omega = self.sim.y[:, OMEGA]
        terms = {
            "progress": w["progress"] * (self.prev_dist - dist_old),
            "gate": w["gate"] * (passed.astype(float) + success),
            "crash": -w["crash"] * crash,
            "rate": -w["rate"] * np.einsum("ni,ni->n", omega, omega),
            "time": np.full(self.num, -w["time"] / self.control_hz),
        }
        reward = sum(terms.values())
        self.prev_dist = dist_new
        self.prev_action = np.array(a, dtype=float)
        terminated = crash | success
        if self.replay_start > 0:
            self._record_passages(np.flatnonzero(passed & ~terminated), g)
        truncated = (self.sim.steps >= self.max_steps) & ~terminated
        t = self.sim.time
        self.trail.append(p1[0].copy())
        info = {
            "reward_terms": terms,
            "gates_passed": self.next_gate.copy(),
            "success": success,
            "lap_time": t.copy(),
            "_lap_time": success,
            "collision": collision,
            "out_of_bounds": out,
            "missed_gate": missed,
            "diverged": diverged,
            "time": t,
        }
        return reward, terminated, truncated, info

    def _record_passages(self, members: np.ndarray, gate: np.ndarray) -> None:
        """Store ``members``' states (each just past its gate ``gate[i]``) for replay starts."""
        cap = self.replay_states.shape[1]
        for i in members:
            g = int(gate[i])
            slot = self.replay_count[g] % cap
            self.replay_states[g, slot] = self.sim.y[i]
            self.replay_actions[g, slot] = self.prev_action[i]
            self.replay_count[g] += 1

    def observe(self) -> np.ndarray:
        """``(N, 37)`` float32 observations (layout in :data:`RACE_OBSERVATION`)."""
        return self._observe(self.sim.y, self.next_gate, self.prev_action)

    def observe_members(self, members: np.ndarray) -> np.ndarray:
        """``(K, 37)`` observations of members ``members`` only (the start after a reset)."""
        return self._observe(self.sim.y[members], self.next_gate[members],
                             self.prev_action[members], members)

    def _observe(self, y: np.ndarray, gate: np.ndarray, prev_action: np.ndarray,
                 members=None) -> np.ndarray:
        obs = np.empty((y.shape[0], _OBS_DIM), dtype=np.float32)
        if self.table is None:
            _OBSERVATION.select(y.shape[0])(y, gate, self.centres, self.rotations, prev_action,
                                            self.n_gates, obs)
            return obs
        slot = self.table.slot if members is None else self.table.slot[members]
        for s in np.unique(slot):  # one kernel call per course flown (members grouped)
            rows = np.flatnonzero(slot == s)
            mon = self.table.monitors[s]
            part = np.empty((rows.size, _OBS_DIM), dtype=np.float32)
            _OBSERVATION.select(rows.size)(np.ascontiguousarray(y[rows]), gate[rows],
                                           mon.centres, mon.rotations,
                                           np.ascontiguousarray(prev_action[rows]),
                                           mon.n_gates, part)
            obs[rows] = part
        return obs

    # --- what the renderer draws ----------------------------------------------------------
    def render_state(self) -> dict:
        """Member 0's pose, rotor thrusts, trail and target gate for :mod:`.render`."""
        y = self.sim.y[0]
        return {"pos": y[POS], "rot": y[ROT].reshape(3, 3), "vel": y[VEL],
                "thrusts": self.last_thrusts[0], "trail": np.array(self.trail),
                "reference": None, "time": float(self.sim.time[0]),
                "target_gate": int(self.next_gate[0])}


def _set_opening(self, radius: float | None) -> None:
    """Widen every gate's opening to at least ``radius`` m (see :meth:`RaceCore.set_opening`)."""
    self.core.set_opening(radius)


class RaceEnv(BatchedEnv):
    """Race a gate course (``quadrace/Race-v0``).

    ## Description
    Fly a gate course (default ``thesis-8.1``, thesis Table 8.1) from its start through every
    gate, in order, to the finish, as fast as possible. The vehicle is the thesis's 4.34 kg
    quadrotor (ch. 2) with the chosen rotor layout (Standard, Cross or H-shape, 7.1.3),
    integrated with RK4 at ``sim_hz``; frames are NED (``z`` down) and FRD body, SI units.

    ## Action Space
    ``Box(-1, 1, (4,), float32)``.

    * ``action_mode="rotor_thrusts"``: the four rotor thrusts, ``f_i = (a_i + 1) / 2 * 12 N``
      (the thesis's inputs, rotor order as the layout file), held over the control period.
    * ``action_mode="ctbr"``: ``a_0`` the collective thrust ``(a_0 + 1) * 2 * 12 N`` and
      ``a_1..a_3`` body-rate commands ``a * max_body_rate`` (rad/s), tracked by an inner rate
      loop at ``sim_hz``: ``M = J k (w_cmd - w) + w x J w`` (``k = rate_gain``), mixed with the
      prioritised mixer.
    * ``action_mode="acceleration"``: ``a_0..a_2`` the desired inertial (NED) acceleration
      ``a * max_accel`` (m/s^2; zero is hover) and ``a_3`` the heading ``a_3 * pi`` (rad),
      flown by the attitude loop of Lee's SE(3) controller at ``sim_hz`` (the force
      ``m (a_d - g e3)``, its attitude and the ``k_R``, ``k_Omega`` moment of
      :mod:`controllers.se3` with zero position and velocity error), mixed with the
      prioritised mixer. The command is first made reachable within ``thrust_share`` of the
      four rotors' limit (:meth:`RaceCore.feasible_acceleration`): with
      ``acceleration_clip="vertical_first"`` its force ``m (a_d - g e3)`` keeps its vertical
      part and its horizontal part is shortened to fit; with ``"direction"`` the command is
      shortened along its own direction from hover.

    ## Observation Space
    ``Box(low, high, (37,), float32)``; ``R_g`` is the next gate's rotation (column 0 its
    passing direction; after the last gate the target is the finish with ``R_g = I``). The
    bounds are the simulator's divergence limits (a member beyond them is frozen and ends).

    | index | name | min | max | unit |
    |-------|------|-----|-----|------|
    | 0-2 | vehicle position relative to the next gate, ``R_g^T (x - x_g)`` | -1e4 | 1e4 | m |
    | 3-5 | velocity in the gate frame, ``R_g^T v`` | -1e3 | 1e3 | m/s |
    | 6-11 | attitude in the gate frame: columns 0 and 1 of ``R_g^T R`` | -1 | 1 | - |
    | 12-14 | body rates ``Omega`` | -1e3 | 1e3 | rad/s |
    | 15-17 | gate after next: centre in the next gate's frame | -1e4 | 1e4 | m |
    | 18-23 | gate after next: columns 0, 1 of its rotation in the next gate's frame | -1 | 1 | - |
    | 24-26 | the gate after that (or the finish): centre | -1e4 | 1e4 | m |
    | 27-32 | the gate after that: rotation columns 0, 1 | -1 | 1 | - |
    | 33-36 | previous action | -1 | 1 | - |

    ## Rewards
    A sum of named terms, each returned in ``info["reward_terms"]``:
    ``progress`` = ``progress_weight`` x (decrease of the distance to the target gate's centre,
    m; with ``target_offset`` the point that far beyond the centre along the passing
    direction, so that flying on through the opening keeps paying; with
    ``approach_distance`` the distance to go through an approach funnel on the gate's axis,
    see :meth:`RaceCore.potential`, so that a gate turned away from the last one is not
    approached side-on); ``gate`` =
    ``gate_weight`` per gate passed (and on finishing); ``crash`` = ``-crash_weight`` on a
    collision, leaving the course volume, divergence or (with ``miss_terminates``) a missed
    gate; ``rate`` = ``-rate_weight`` x ``|Omega|^2``; ``time`` = ``-time_weight`` per second
    of flight (``-time_weight / control_hz`` a step).

    ## Starting State
    At rest at the course start plus a uniform offset of up to ``start_noise`` m per axis
    (from the episode's generator), level, facing the first gate, rotors at hover thrust.
    A training aid: with probability ``random_start`` an episode starts instead just behind a
    random gate ``k - 1`` (0.6-2 m along its passing direction, moving along it at a speed
    uniform in ``[0, start_speed]`` m/s, level, facing gate ``k``), with gate ``k`` (or the
    finish) as its next gate and ``gates_passed = k``; its ``lap_time`` is then the time from
    that start. A second training aid: with probability ``replay_start`` an episode starts
    instead from a recorded state of an earlier episode just past a gate (the packed state,
    motor thrusts included, and the previous action, stored by the same core at each gate
    passage in a ring buffer of ``replay_capacity`` per gate; the gate uniform among those with
    a record, the record uniform among its slots), so that the legs after a gate are practised
    from the speeds and attitudes the policy itself reaches there; until any gate has been
    passed the draw falls through to the other starts. Evaluate from the course start
    (``random_start=0`` and ``replay_start=0``, the defaults).

    ## Episode End
    Termination: entering a gate's collision region (the hollow cylinder of 2.2.2) or an
    obstacle, leaving the course's bounding box (``bounds_margin`` m around it), divergence,
    with ``miss_terminates`` crossing the next gate's plane outside its opening
    (``info["missed_gate"]`` reports it either way), or finishing (all gates passed in order
    and within ``finish_radius`` m of the finish; ``info["success"]``; ``info["lap_time"]``
    in s, present only then). Truncation: after ``max_episode_steps`` steps (default
    ``episode_seconds * control_hz``). Gate passages, misses and collisions are tested on the
    chord between consecutive control instants (collisions every 5 cm along it). A non-finite
    state, observation or reward (or rotor command or disturbance), or an observation outside
    the observation space, also terminates, with ``info["error"]`` naming the cause; that
    step's observation is made finite and clipped into the space, and its reward is the sum of
    the finite terms (:func:`~quadrace_env.envs.base.guarded_step`). After the
    episode ends, ``step`` raises :class:`~quadrace_env.envs.base.ResetNeededError` until
    ``reset`` (Gymnasium's convention; :class:`RaceVectorEnv` resets members itself).

    ## Arguments
    | kwarg | default | meaning |
    |-------|---------|---------|
    | ``course`` | ``"thesis-8.1"`` | shipped course name or TOML file (<= 1000 m from origin); ``"random"`` |
    | ``course_kwargs`` | ``None`` | ``"random"``: ``random_course`` kwargs (``gates``, ``obstacles``, ...) |
    | ``course_seeds`` | ``None`` | ``"random"``: inclusive seed range per episode, ``(0, 999)`` |
    | ``layout`` | ``"standard"`` | ``standard``, ``cross`` or ``h-shape`` |
    | ``action_mode`` | ``"rotor_thrusts"`` | ``rotor_thrusts``, ``ctbr`` or ``acceleration`` |
    | ``disturbance`` | ``"none"`` | ``none``, ``square`` (7.3.1), ``sine`` (7.40), ``wind`` (7.3.3) |
    | ``wind_speed`` | ``5.0`` | mean wind speed, m/s |
    | ``disturbance_kwargs`` | ``None`` | parameters of the disturbance class |
    | ``control_hz`` / ``sim_hz`` | ``100`` / ``500`` | Hz (<= 1e4, 1e5; ratio <= 1000) |
    | ``episode_seconds`` | ``30`` | episode length before truncation, s |
    | ``domain_randomization`` | ``None`` | ranges: ``mass``, ``thrust_max`` (scales), ``wind_speed`` (m/s) |
    | ``progress_weight``, ``gate_weight`` | 1, 10 | reward weights |
    | ``crash_weight``, ``rate_weight`` | 10, 1e-3 | reward weights |
    | ``time_weight`` | 0 | reward per second of flight (negative) |
    | ``finish_radius`` | ``1.0`` | m |
    | ``target_offset`` | ``0`` | progress target beyond each gate centre, m (within ±1000) |
    | ``approach_distance``, ``approach_radius`` | ``0``, ``1`` | approach funnel: length, mouth radius, m |
    | ``miss_terminates`` | ``False`` | a missed gate ends the episode as a crash |
    | ``start_noise`` | ``0.1`` | m (<= 1000) |
    | ``max_body_rate``, ``rate_gain`` | ``8``, ``20`` | ctbr: rate scale (rad/s), loop gain (1/s) |
    | ``max_accel``, ``thrust_share`` | ``6``, ``0.95`` | acceleration: scale (m/s^2), thrust cap |
    | ``acceleration_clip`` | ``"vertical_first"`` | acceleration: ``vertical_first`` or ``direction`` |
    | ``random_start``, ``start_speed`` | ``0``, ``2.0`` | P(start behind a random gate), top m/s (<= 100) |
    | ``replay_start``, ``replay_capacity`` | ``0``, ``256`` | P(start from a passage), records per gate |
    | ``render_mode`` | ``None`` | ``rgb_array`` or ``human`` |

    ## Version History
    * v0: initial version.

    Example:
        >>> import gymnasium as gym
        >>> import quadrace_env
        >>> env = gym.make("quadrace/Race-v0")
        >>> obs, info = env.reset(seed=0)
        >>> obs.shape, info["gates_passed"]
        ((37,), 0)
        >>> obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        >>> sorted(info["reward_terms"])
        ['crash', 'gate', 'progress', 'rate', 'time']
    """

    core_class = RaceCore

    set_opening = _set_opening


class RaceVectorEnv(BatchedVectorEnv):
    """``num_envs`` copies of ``quadrace/Race-v0`` in one batched core (same-step autoreset).

    Takes the kwargs of :class:`RaceEnv` plus ``num_envs``; member ``i`` is seeded
    ``seed + i`` and equals a single :class:`RaceEnv` with that seed, step by step.

    Example:
        >>> import gymnasium as gym
        >>> import numpy as np
        >>> import quadrace_env
        >>> venv = gym.make_vec("quadrace/Race-v0", num_envs=4)
        >>> obs, info = venv.reset(seed=0)
        >>> obs.shape, info["gates_passed"]
        ((4, 37), array([0, 0, 0, 0]))
    """

    core_class = RaceCore

    set_opening = _set_opening
