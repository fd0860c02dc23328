"""``quadrace/Race-v0``: fly a gate course from the start through every gate to the finish."""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence

import numpy as np
from gymnasium import spaces
from numba import njit, prange

from controllers.mixer import mix
from quadrace_env.dynamics import QuadState
from quadrace_env.envs.base import (
    BatchedCore,
    BatchedEnv,
    BatchedVectorEnv,
    _Common,
    check_choice,
    check_positive,
)
from quadrace_env.envs.events import CourseMonitor
from quadrace_env.rotations import euler_to_matrix

__all__ = ["RaceCore", "RaceEnv", "RaceVectorEnv", "ACTION_MODES", "RACE_OBSERVATION"]

ACTION_MODES = ("rotor_thrusts", "ctbr")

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


@njit(cache=True, parallel=True)
def _race_observation(y, gate, centres, rotations, prev_action, n_gates, out):  # pragma: no cover
    """Fill ``out`` (``(N, 37)``) as the RaceEnv docstring's table.

    Compiled: in numpy, with its ``(N, 3, 3)`` gathers, the observation was most of a large
    batch's step time.
    """
    for b in prange(y.shape[0]):
        g = gate[b]
        rg = rotations[g]
        for i in range(3):  # R_g^T (x - c), R_g^T v
            out[b, i] = (rg[0, i] * (y[b, 0] - centres[g, 0]) + rg[1, i] * (y[b, 1] - centres[g, 1])
                         + rg[2, i] * (y[b, 2] - centres[g, 2]))
            out[b, 3 + i] = rg[0, i] * y[b, 3] + rg[1, i] * y[b, 4] + rg[2, i] * y[b, 5]
        for c in range(2):  # columns 0, 1 of R_g^T R (R row-major at y[6:15])
            for i in range(3):
                out[b, 6 + 3 * c + i] = (rg[0, i] * y[b, 6 + c] + rg[1, i] * y[b, 9 + c]
                                         + rg[2, i] * y[b, 12 + c])
        for i in range(3):
            out[b, 12 + i] = y[b, 15 + i]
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


class RaceCore(BatchedCore):
    """Batched state, observation, reward and termination of ``Race-v0`` (see :class:`RaceEnv`)."""

    def __init__(self, num: int, *, course="thesis-8.1", layout: str = "standard",
                 action_mode: str = "rotor_thrusts", disturbance: str = "none",
                 wind_speed: float = 5.0, disturbance_kwargs: dict | None = None,
                 control_hz: float = 100.0, sim_hz: float = 500.0, episode_seconds: float = 30.0,
                 max_episode_steps: int | None = None, domain_randomization: dict | None = None,
                 progress_weight: float = 1.0, gate_weight: float = 10.0,
                 crash_weight: float = 10.0, rate_weight: float = 1e-3, finish_radius: float = 1.0,
                 start_noise: float = 0.1, bounds_margin: float = 3.0,
                 max_body_rate: float = 8.0, rate_gain: float = 20.0,
                 render_mode: str | None = None, render_modes: Sequence[str] = ()):
        common = _Common(course=course, layout=layout, disturbance=disturbance,
                         wind_speed=wind_speed, disturbance_kwargs=disturbance_kwargs,
                         control_hz=control_hz, sim_hz=sim_hz,
                         domain_randomization=domain_randomization, render_mode=render_mode,
                         render_modes=render_modes)
        self.num = num
        self.course = common.course
        self.vehicle = common.vehicle
        self.control_hz = common.control_hz
        self.action_mode = check_choice("action_mode", action_mode, ACTION_MODES)
        self.max_steps = (int(max_episode_steps) if max_episode_steps is not None
                          else int(round(check_positive("episode_seconds", episode_seconds)
                                         * self.control_hz)))
        if self.max_steps < 1:
            raise ValueError(f"max_episode_steps must be >= 1 (got {max_episode_steps})")
        self.weights = {k: float(v) for k, v in (("progress", progress_weight),
                                                 ("gate", gate_weight), ("crash", crash_weight),
                                                 ("rate", rate_weight))}
        for k, v in self.weights.items():
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"{k}_weight must be a finite number >= 0 (got {v})")
        self.finish_radius = check_positive("finish_radius", finish_radius)
        self.start_noise = float(start_noise)
        if not (np.isfinite(self.start_noise) and self.start_noise >= 0):
            raise ValueError(f"start_noise must be >= 0 m (got {start_noise!r})")
        self.max_body_rate = check_positive("max_body_rate", max_body_rate)
        self.rate_gain = check_positive("rate_gain", rate_gain)
        self.sim = common.make_sim(num)
        if not self.course.gates:
            raise ValueError(f"course {self.course.name!r} has no gates; Race-v0 needs at least one")
        self.gates = CourseMonitor(self.course, num,
                                   margin=check_positive("bounds_margin", bounds_margin))
        self.n_gates = self.gates.n_gates
        self.centres, self.rotations = self.gates.centres, self.gates.rotations
        self.lo, self.hi = self.gates.lo, self.gates.hi
        d0 = self.centres[0] - self.course.start.position
        self.start_yaw = float(np.arctan2(d0[1], d0[0]))
        self.prev_dist = np.zeros(num)
        self.prev_action = np.zeros((num, 4))
        self.last_thrusts = np.zeros((num, 4))
        self.observation_space = spaces.Box(-_OBS_BOUND, _OBS_BOUND, dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (4,), np.float32)
        self.trail: deque = deque(maxlen=5000)

    @property
    def next_gate(self) -> np.ndarray:
        """``(N,)`` index of each member's next gate (``n_gates``: the finish)."""
        return self.gates.next_gate

    # --- episode bookkeeping -------------------------------------------------------------
    def reset(self, mask, rngs, options):
        """Members ``mask`` start at rest at the course start, level, facing the first gate.

        Draws per member (from ``rngs[i]``): the start offset (uniform in a cube of half-side
        ``start_noise``), then the disturbance and domain-randomisation draws.
        """
        idx = np.flatnonzero(mask)
        n = self.num
        pos = np.zeros((n, 3))
        for i in idx:
            pos[i] = self.course.start.position + rngs[i].uniform(-1.0, 1.0, 3) * self.start_noise
        rot = np.broadcast_to(euler_to_matrix(np.array([0.0, 0.0, self.start_yaw])), (n, 3, 3))
        hover = np.full((n, 4), self.vehicle.hover_thrust)
        self.sim.reset(mask, rngs, QuadState(pos, np.zeros((n, 3)), rot, np.zeros((n, 3)), hover))
        self.gates.next_gate[idx] = 0
        self.prev_dist[idx] = np.linalg.norm(pos[idx] - self.centres[0], axis=-1)
        self.prev_action[idx] = 0.0
        self.last_thrusts[idx] = self.vehicle.hover_thrust
        if mask[0]:
            self.trail.clear()
            self.trail.append(self.sim.y[0, 0:3].copy())
        return {"gates_passed": self.next_gate.copy()}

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

    def step(self, actions):
        """Advance one control period for every member (see :class:`RaceEnv`)."""
        a = actions
        if self.action_mode == "rotor_thrusts":
            cmd = 0.5 * (a + 1.0) * self.vehicle.thrust_max
            self.last_thrusts = np.minimum(cmd, self.sim.thrust_max[:, None])
        else:
            cmd = self._rate_loop(a)
        p0 = self.sim.y[:, 0:3].copy()
        diverged = self.sim.advance(cmd)
        p1 = self.sim.y[:, 0:3]
        g = self.next_gate.copy()
        passed, collision, out = self.gates.update(p0, p1)
        dist_old = np.linalg.norm(p1 - self.centres[g], axis=-1)
        dist_new = np.linalg.norm(p1 - self.centres[self.next_gate], axis=-1)
        success = (self.next_gate == self.n_gates) & (dist_new < self.finish_radius)
        crash = (collision | out | diverged) & ~success
        w = self.weights
        omega = self.sim.y[:, 15:18]
        terms = {
            "progress": w["progress"] * (self.prev_dist - dist_old),
            "gate": w["gate"] * (passed.astype(float) + success),
            "crash": -w["crash"] * crash,
            "rate": -w["rate"] * np.einsum("ni,ni->n", omega, omega),
        }
        reward = terms["progress"] + terms["gate"] + terms["crash"] + terms["rate"]
        self.prev_dist = dist_new
        self.prev_action = np.array(a, dtype=float)
        terminated = crash | success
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
            "diverged": diverged,
            "time": t,
        }
        return reward, terminated, truncated, info

    def observe(self) -> np.ndarray:
        """``(N, 37)`` float32 observations (layout in :data:`RACE_OBSERVATION`)."""
        obs = np.empty((self.num, _OBS_DIM), dtype=np.float32)
        _race_observation(self.sim.y, self.next_gate, self.centres, self.rotations,
                          self.prev_action, self.n_gates, obs)
        return obs

    # --- what the renderer draws ----------------------------------------------------------
    def render_state(self) -> dict:
        """Member 0's pose, rotor thrusts, trail and target gate for :mod:`.render`."""
        y = self.sim.y[0]
        return {"pos": y[0:3], "rot": y[6:15].reshape(3, 3), "vel": y[3:6],
                "thrusts": self.last_thrusts[0], "trail": np.array(self.trail),
                "reference": None, "time": float(self.sim.time[0]),
                "target_gate": int(self.next_gate[0])}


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
    m); ``gate`` = ``gate_weight`` per gate passed (and on finishing); ``crash`` =
    ``-crash_weight`` on a collision, leaving the course volume or divergence; ``rate`` =
    ``-rate_weight`` x ``|Omega|^2``.

    ## Starting State
    At rest at the course start plus a uniform offset of up to ``start_noise`` m per axis
    (from the episode's generator), level, facing the first gate, rotors at hover thrust.

    ## Episode End
    Termination: entering a gate's collision region (the hollow cylinder of 2.2.2) or an
    obstacle, leaving the course's bounding box (``bounds_margin`` m around it), divergence, or
    finishing (all gates passed in order and within ``finish_radius`` m of the finish;
    ``info["success"]``; ``info["lap_time"]`` in s, present only then). Truncation: after
    ``max_episode_steps`` steps (default ``episode_seconds * control_hz``).

    ## Arguments
    | kwarg | default | meaning |
    |-------|---------|---------|
    | ``course`` | ``"thesis-8.1"`` | shipped course name or TOML file |
    | ``layout`` | ``"standard"`` | ``standard``, ``cross`` or ``h-shape`` |
    | ``action_mode`` | ``"rotor_thrusts"`` | ``rotor_thrusts`` or ``ctbr`` |
    | ``disturbance`` | ``"none"`` | ``none``, ``square`` (7.3.1), ``sine`` (7.40), ``wind`` (7.3.3) |
    | ``wind_speed`` | ``5.0`` | mean wind speed, m/s |
    | ``disturbance_kwargs`` | ``None`` | parameters of the disturbance class |
    | ``control_hz`` / ``sim_hz`` | ``100`` / ``500`` | control and physics rates, Hz |
    | ``episode_seconds`` | ``30`` | episode length before truncation, s |
    | ``domain_randomization`` | ``None`` | ranges: ``mass``, ``thrust_max`` (scales), ``wind_speed`` (m/s) |
    | ``progress_weight``, ``gate_weight`` | 1, 10 | reward weights |
    | ``crash_weight``, ``rate_weight`` | 10, 1e-3 | reward weights |
    | ``finish_radius`` | ``1.0`` | m |
    | ``start_noise`` | ``0.1`` | m |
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
        ['crash', 'gate', 'progress', 'rate']
    """

    core_class = RaceCore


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
