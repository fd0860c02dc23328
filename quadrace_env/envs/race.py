"""``quadrace/Race-v0``: fly a gate course from the start through every gate to the finish.

The task's concerns each have a module: the observation (:mod:`.observation`), the reward
(:mod:`.reward`), the starts (:mod:`.starts`), the action modes (:mod:`.actions`) and the gate
curriculum (:mod:`.curriculum`); :class:`RaceCore` holds the batched episode and composes them.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from functools import partial

import numpy as np
from gymnasium import spaces

from quadrace_env.course_events import BOUNDS_MARGIN, CourseMonitor
from quadrace_env.dynamics import QuadState
from quadrace_env.envs.actions import RaceActions
from quadrace_env.envs.base import BatchedCore, BatchedEnv, BatchedVectorEnv, CommonKwargs
from quadrace_env.envs.courses import DEFAULT_COURSE, course_table, draw_course_seeds
from quadrace_env.envs.curriculum import check_opening, widen_openings
from quadrace_env.envs.kwargs import check_distance, episode_steps
from quadrace_env.envs.observation import (
    RACE_DIM,
    RACE_OBSERVATION,
    RACE_OBSERVATION_BOUND,
    race_observation,
)
from quadrace_env.envs.reward import RaceReward
from quadrace_env.envs.starts import RaceStarts, ReplayBuffer
from quadrace_env.rotations import euler_to_matrix, norm
from quadrace_env.state import OMEGA, POS, ROT, VEL

__all__ = ["RaceCore", "RaceEnv", "RaceVectorEnv"]


class RaceCore(BatchedCore):
    """Batched state, observation, reward and termination of ``Race-v0`` (see :class:`RaceEnv`)."""

    observation_layout = RACE_OBSERVATION

    def __init__(self, num: int, *, course=DEFAULT_COURSE, course_kwargs: dict | None = None,
                 course_seeds=None, layout: str = "standard",
                 action_mode: str = "rotor_thrusts", disturbance: str = "none",
                 wind_speed: float = 5.0, disturbance_kwargs: dict | None = None,
                 control_hz: float = 100.0, sim_hz: float = 500.0, episode_seconds: float = 30.0,
                 max_episode_steps: int | None = None, domain_randomization: dict | None = None,
                 progress_weight: float = 1.0, gate_weight: float = 10.0,
                 crash_weight: float = 10.0, rate_weight: float = 1e-3, time_weight: float = 0.0,
                 finish_radius: float = 1.0,
                 start_noise: float = 0.1, random_start: float = 0.0,
                 start_speed: float = 2.0, bounds_margin: float = BOUNDS_MARGIN,
                 max_body_rate: float = 8.0, rate_gain: float = 20.0, max_accel: float = 6.0,
                 thrust_share: float = 0.95, acceleration_clip: str = "vertical_first",
                 target_offset: float = 0.0,
                 approach_distance: float = 0.0, approach_radius: float = 1.0,
                 miss_terminates: bool = False, replay_start: float = 0.0,
                 replay_capacity: int = 256,
                 render_mode: str | None = None, render_modes: Sequence[str] = ()):
        # the flat kwargs, translated once into the concerns' options
        common = CommonKwargs(course=course, layout=layout, disturbance=disturbance,
                              wind_speed=wind_speed, disturbance_kwargs=disturbance_kwargs,
                              control_hz=control_hz, sim_hz=sim_hz,
                              domain_randomization=domain_randomization, render_mode=render_mode,
                              render_modes=render_modes, course_kwargs=course_kwargs,
                              course_seeds=course_seeds)
        self.num, self.course, self.vehicle = num, common.course, common.vehicle
        self.control_hz = common.control_hz
        self.actions = RaceActions(self.vehicle, action_mode, max_body_rate, rate_gain,
                                   max_accel, thrust_share, acceleration_clip)
        self.max_steps = episode_steps(max_episode_steps, episode_seconds, self.control_hz)
        self.reward = RaceReward.from_kwargs(
            progress_weight=progress_weight, gate_weight=gate_weight, crash_weight=crash_weight,
            rate_weight=rate_weight, time_weight=time_weight, finish_radius=finish_radius,
            target_offset=target_offset, approach_distance=approach_distance,
            approach_radius=approach_radius)
        self.starts = RaceStarts(start_noise, random_start, start_speed, replay_start,
                                 replay_capacity)
        self.starts.check_course(len(self.course.gates), common.random_course)
        if not isinstance(miss_terminates, (bool, np.bool_)):
            raise ValueError(f"miss_terminates must be True or False (got {miss_terminates!r})")
        self.miss_terminates = bool(miss_terminates)
        self.sim = common.make_sim(num)
        if not self.course.gates:
            raise ValueError(f"course {self.course.name!r} has no gates; Race-v0 needs at least one")
        margin = check_distance("bounds_margin", bounds_margin, positive=True)
        self.gates = CourseMonitor(self.course, num, margin=margin)
        self.n_gates = self.gates.n_gates
        self.centres, self.rotations = self.gates.centres, self.gates.rotations
        # course="random": every member on its own course (quadrace_env.envs.courses)
        self.table, self.course_seed = course_table(common, num, margin)
        self.course_seeds = common.course_seeds
        self.gates = self.gates if self.table is None else self.table
        self.opening = None
        self._derive()
        self.prev_dist = np.zeros(num)
        self.prev_action = np.zeros((num, 4))
        self.last_thrusts = np.zeros((num, 4))
        self.observation_space = spaces.Box(-RACE_OBSERVATION_BOUND, RACE_OBSERVATION_BOUND,
                                            dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (4,), np.float32)
        self.trail: deque = deque(maxlen=5000)
        # filled only when replay_start > 0
        self.replay = ReplayBuffer(self.n_gates, self.starts.replay_capacity,
                                   self.sim.y.shape[1])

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
        self.targets = centres + np.where(real[..., None], self.reward.target_offset * axis, 0.0)
        # approach points, approach_distance m before each gate centre (the finish: itself)
        self.approach_points = np.where(real[..., None],
                                        centres - self.reward.approach_distance * axis,
                                        self.targets)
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

        Per member (from ``rngs[i]``): with ``course="random"`` first the course seed
        (:mod:`quadrace_env.envs.courses`; ``options["course_seed"]`` picks it), then the start
        (:meth:`RaceStarts.draw`), then the disturbance and domain-randomisation draws.
        """
        idx = np.flatnonzero(mask)
        k = idx.size  # start states for the reset members only (row j: member idx[j])
        if self.table is not None:
            self._draw_courses(idx, rngs, options)
        start_pos = self._start(self.start_position, idx) * np.ones((k, 1))
        start_yaw = self._start(np.asarray(self.start_yaw), idx) * np.ones(k)
        n_gates = self._member_n_gates(idx) * np.ones(k, dtype=np.int64)
        pos, vel = np.zeros((k, 3)), np.zeros((k, 3))
        yaw = start_yaw.copy()
        first = np.zeros(k, dtype=np.int64)
        replayed: list[tuple[int, int, int]] = []  # (member, gate passed, buffer slot)
        for j, i in enumerate(idx):
            pos[j], vel[j], turn, first[j], record = self.starts.draw(
                rngs[i], start_pos[j], int(n_gates[j]), partial(self._frames, i), self.replay)
            if turn is not None:
                yaw[j] = turn
            if record is not None:
                replayed.append((i, *record))
        rot = np.broadcast_to(self._start(self.start_rotation, idx), (k, 3, 3)).copy()
        turned = np.flatnonzero(yaw != start_yaw)  # random starts face their own gate
        if turned.size:
            rot[turned] = euler_to_matrix(np.stack([np.zeros(turned.size),
                                                    np.zeros(turned.size), yaw[turned]], axis=-1))
        hover = np.full((k, 4), self.vehicle.hover_thrust)
        self.sim.reset(mask, rngs, QuadState(pos, vel, rot, np.zeros((k, 3)), hover))
        self.prev_action[idx] = 0.0
        for i, g, slot in replayed:
            self.sim.y[i] = self.replay.states[g, slot]
            self.prev_action[i] = self.replay.actions[g, slot]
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

    def _frames(self, member: int) -> tuple[np.ndarray, np.ndarray]:
        """``member``'s gate centres and rotations (its course's)."""
        return self._start(self.gates.centres, member), self._start(self.gates.rotations, member)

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
        """``(N,)`` distance to go, m (:meth:`RaceReward.potential` at each member's gate)."""
        return self.reward.potential(
            p, lambda arr: self._at(arr, gate, members), targets=self.targets,
            approach_points=self.approach_points, centres=self.gates.centres,
            rotations=self.gates.rotations, inner=self.gates.inner,
            last=gate == self._member_n_gates(members))

    def set_funnel(self, distance: float, radius: float) -> None:
        """The approach funnel made ``distance`` m long (0: off) with a ``radius`` m mouth.

        A curriculum step (``train``'s ``[curriculum]`` ``funnel_*`` keys): the approach points
        are derived again and every member's distance to go measured again, so the change
        itself earns no progress reward.
        """
        self.reward = self.reward.with_funnel(distance, radius)
        self._derive()
        self.prev_dist = self.potential(self.sim.y[:, POS], self.next_gate)

    def set_opening(self, radius: float | None) -> None:
        """Every gate's opening widened to at least ``radius`` m (:mod:`.curriculum`)."""
        self.opening = check_opening(radius)
        courses = [self.course] if self.table is None else self.table.courses
        monitors = [self.gates] if self.table is None else self.table.monitors
        widen_openings(courses, monitors, radius, self.table)

    def _keep_thrusts(self, thrusts: np.ndarray) -> None:
        self.last_thrusts = thrusts

    def step(self, actions):
        """Advance one control period for every member (see :class:`RaceEnv`)."""
        a = actions
        cmd = self.actions.command(a, self.sim.thrust_max, self._keep_thrusts)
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
                   & (norm(p1 - finish) < self.reward.finish_radius))
        missed = self.gates.missed.copy()
        crash = (collision | out | diverged | (missed & self.miss_terminates)) & ~success
        terms = self.reward.terms(progress=self.prev_dist - dist_old, passed=passed,
                                  success=success, crash=crash, omega=self.sim.y[:, OMEGA],
                                  control_hz=self.control_hz)
        reward = sum(terms.values())
        self.prev_dist = dist_new
        self.prev_action = np.array(a, dtype=float)
        terminated = crash | success
        if self.starts.replay_start > 0:
            self.replay.record(np.flatnonzero(passed & ~terminated), g, self.sim.y,
                               self.prev_action)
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

    def observe(self) -> np.ndarray:
        """``(N, 37)`` float32 observations (layout in :data:`RACE_OBSERVATION`)."""
        return self._observe(self.sim.y, self.next_gate, self.prev_action)

    def observe_members(self, members: np.ndarray) -> np.ndarray:
        """``(K, 37)`` observations of members ``members`` only (the start after a reset)."""
        return self._observe(self.sim.y[members], self.next_gate[members],
                             self.prev_action[members], members)

    def _observe(self, y: np.ndarray, gate: np.ndarray, prev_action: np.ndarray,
                 members=None) -> np.ndarray:
        if self.table is None:
            return race_observation(y, gate, prev_action, self.centres, self.rotations,
                                    self.n_gates)
        obs = np.empty((y.shape[0], RACE_DIM), dtype=np.float32)
        slot = self.table.slot if members is None else self.table.slot[members]
        for s in np.unique(slot):  # one kernel call per course flown (members grouped)
            rows = np.flatnonzero(slot == s)
            mon = self.table.monitors[s]
            obs[rows] = race_observation(y[rows], gate[rows], prev_action[rows], mon.centres,
                                         mon.rotations, mon.n_gates)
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


def _set_funnel(self, distance: float, radius: float) -> None:
    """Set the approach funnel's length and mouth, m (see :meth:`RaceCore.set_funnel`)."""
    self.core.set_funnel(distance, radius)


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
      four rotors' limit (:meth:`~quadrace_env.envs.actions.RaceActions.feasible`): with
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
    the finite terms (:func:`~quadrace_env.envs.guard.guarded_step`). After the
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
    set_funnel = _set_funnel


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
    set_funnel = _set_funnel
