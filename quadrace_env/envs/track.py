"""``quadrace/Track-v0``: follow the planner's reference under a disturbance, base + residual."""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from gymnasium import spaces

from controllers.mixer import mix
from controllers.se3 import Reference, reference_feedforward
from controllers.tracking import make_controller
from quadrace_env.course_events import BOUNDS_MARGIN, CourseMonitor
from quadrace_env.dynamics import QuadState
from quadrace_env.envs.base import BatchedCore, BatchedEnv, BatchedVectorEnv, CommonKwargs
from quadrace_env.envs.courses import DEFAULT_COURSE, course_table, draw_course_seeds
from quadrace_env.envs.kwargs import (
    MAX_COURSE_EXTENT,
    check_choice,
    check_distance,
    episode_steps,
)
from quadrace_env.envs.observation import (
    TRACK_CLIP,
    TRACK_OBSERVATION,
    TRACK_OBSERVATION_BOUND,
    assemble,
)
from quadrace_env.envs.reward import TrackReward
from quadrace_env.flatness import inverse_dynamics
from quadrace_env.rotations import norm, vee
from quadrace_env.state import OMEGA, POS, ROT, VEL

__all__ = ["TrackCore", "TrackEnv", "TrackVectorEnv", "BASE_CONTROLLERS",
           "load_reference"]

BASE_CONTROLLERS = ("se3", "leso", "none")
RESIDUAL_MODES = ("wrench", "force")
#: default residual scale per unit action, by mode
RESIDUAL_SCALES = {"wrench": (2.0, 0.1, 0.1, 0.02), "force": (4.0, 4.0, 4.0, 0.02)}
HEADINGS = ("fixed", "velocity", "optimised")



def load_reference(course, *, layout: str, heading: str, reference=None,
                   plan_options: dict | None = None):
    """The reference trajectory: a file (``reference``), the shipped one, or the cached plan.

    With no file, a shipped course (unchanged) whose options (``plan_options`` over the
    defaults of ``layout`` and ``heading``) are those of a shipped reference flies that
    reference (:mod:`planners.references`), so the task is the same on every machine; any
    other course or options is planned once and cached on disk by
    :func:`planners.cache.cached_plan`, so constructing and resetting environments stays cheap.
    A reference file is either format: a compact reference or a planner ``.npz``.
    """
    from planners.cache import cached_plan
    from planners.planner import PlanOptions
    from planners.references import is_reference_file, load_reference_file
    from quadrace_env.course import Course, load_course
    from quadrace_env.trajectory import load_trajectory

    c = course if isinstance(course, Course) else load_course(course)
    if reference is not None:
        path = Path(reference)
        if not path.is_file():
            raise ValueError(f"reference={str(reference)!r}: no such file (give a planner .npz "
                             "from `python -m planners plan` or leave it None to plan)")
        if is_reference_file(path):
            return load_reference_file(path, course=c)
        _check_trajectory_file(path, reference)
        return load_trajectory(path)
    try:
        options = PlanOptions(layout=layout, heading=heading, **dict(plan_options or {}))
    except TypeError as exc:
        raise ValueError(f"plan_options {plan_options}: {exc}") from None
    return cached_plan(c, options)


#: the fields of a planner ``.npz`` that the reference is interpolated from
_TRAJECTORY_FIELDS = ("t", "pos", "vel", "acc", "jerk", "snap", "yaw", "yaw_rate", "yaw_acc")


def _check_trajectory_file(path: Path, reference) -> None:
    """Refuse a planner ``.npz`` whose samples are not finite (before the spline fit sees them)."""
    from quadrace_env.io import read_npz

    data = read_npz(path, what="trajectory file")
    bad = [k for k in _TRAJECTORY_FIELDS if k in data and data[k].dtype.kind in "fiuc"
           and not np.all(np.isfinite(data[k]))]
    if bad:
        raise ValueError(f"reference={str(reference)!r} has non-finite samples in {bad}; re-plan "
                         "it (python -m planners plan) or give another reference")


def _check_reference(points, reference) -> None:
    """Refuse a reference whose samples are not finite or leave :data:`MAX_COURSE_EXTENT`."""
    what = "the planned reference" if reference is None else f"reference={str(reference)!r}"
    bad = [name for name, arr in zip(points._fields, points, strict=True)
           if not np.all(np.isfinite(arr))]
    if bad:
        raise ValueError(f"{what} has non-finite samples in {bad}; re-plan it (python -m "
                         "planners plan) or give another reference")
    reach = float(np.abs(points.pos).max())
    if reach > MAX_COURSE_EXTENT:
        raise ValueError(f"{what} reaches {reach:.4g} m from the origin, beyond "
                         f"MAX_COURSE_EXTENT = {MAX_COURSE_EXTENT:g} m (quadrace_env.envs.kwargs); "
                         "give a reference planned for this course")


class TrackCore(BatchedCore):
    """Batched reference tracking with a base controller and a residual (see :class:`TrackEnv`)."""

    observation_layout = TRACK_OBSERVATION

    def __init__(self, num: int, *, course=DEFAULT_COURSE, course_kwargs: dict | None = None,
                 course_seeds=None, layout: str = "standard",
                 heading: str = "fixed", reference=None, plan_options: dict | None = None,
                 base_controller: str = "leso", residual_mode: str = "wrench",
                 residual_scale=None,
                 disturbance: str = "wind", wind_speed: float = 5.0,
                 disturbance_kwargs: dict | None = None, control_hz: float = 100.0,
                 sim_hz: float = 500.0, episode_seconds: float | None = None,
                 max_episode_steps: int | None = None, domain_randomization: dict | None = None,
                 position_weight: float = 1.0, velocity_weight: float = 0.1,
                 attitude_weight: float = 0.1, rate_weight: float = 0.01,
                 effort_weight: float = 0.01, crash_weight: float = 10.0,
                 max_position_error: float = 2.0, bounds_margin: float = BOUNDS_MARGIN,
                 start_noise: float = 0.0, render_mode: str | None = None,
                 render_modes: Sequence[str] = ()):
        common = CommonKwargs(course=course, layout=layout, disturbance=disturbance,
                              wind_speed=wind_speed, disturbance_kwargs=disturbance_kwargs,
                              control_hz=control_hz, sim_hz=sim_hz,
                              domain_randomization=domain_randomization, render_mode=render_mode,
                              render_modes=render_modes, course_kwargs=course_kwargs,
                              course_seeds=course_seeds)
        self.num = num
        self.course = common.course
        self.vehicle = v = common.vehicle
        self.control_hz = common.control_hz
        self.base_name = check_choice("base_controller", base_controller, BASE_CONTROLLERS)
        check_choice("heading", heading, HEADINGS)
        self.residual_mode = check_choice("residual_mode", residual_mode, RESIDUAL_MODES)
        if self.residual_mode == "force" and self.base_name == "none":
            raise ValueError("residual_mode='force' adds to a base controller's desired force; "
                             "use base_controller='se3' or 'leso' (or residual_mode='wrench')")
        if residual_scale is None:
            residual_scale = RESIDUAL_SCALES[self.residual_mode]
        try:
            scale = np.asarray(residual_scale, dtype=float)
        except (TypeError, ValueError):  # strings, tables: the message below
            scale = np.full(1, np.nan)
        if scale.shape != (4,) or not np.all(np.isfinite(scale)) or np.any(scale < 0):
            raise ValueError("residual_scale must be 4 finite numbers >= 0 (wrench: collective "
                             "N and moments N m; force: force N and yaw moment N m) (got "
                             f"{residual_scale!r})")
        self.residual_scale = scale
        if common.random_course and reference is not None:
            raise ValueError("reference= is one course's file; with course='random' leave it "
                             "None: each course's reference comes from the reference bank "
                             "(pre-plan it with python -m planners bank)")
        self.layout, self.heading, self.plan_options = layout, heading, plan_options
        self.reference = load_reference(self.course, layout=layout, heading=heading,
                                        reference=reference, plan_options=plan_options)
        # per-course reference tables, a slot each (course="random": the CourseTable's slots)
        self._slots: list[dict] = []
        self._add_reference(self.reference, reference)
        self._ref_steps = max_episode_steps is None and episode_seconds is None
        self.max_steps = (self.n_ref if self._ref_steps
                          else episode_steps(max_episode_steps, episode_seconds,
                                             self.control_hz))
        self.rslot = np.zeros(num, dtype=np.int64)
        self.n_ref_m = np.full(num, self.n_ref, dtype=np.int64)
        self.reward = TrackReward.from_kwargs(
            position_weight=position_weight, velocity_weight=velocity_weight,
            attitude_weight=attitude_weight, rate_weight=rate_weight,
            effort_weight=effort_weight, crash_weight=crash_weight,
            max_position_error=max_position_error)
        self.start_noise = check_distance("start_noise", start_noise)
        self.sim = common.make_sim(num)
        self.controller = None if self.base_name == "none" else make_controller(self.base_name, v)
        # the same controller for the members being reset (see _refresh_started)
        self.start_controller = (None if self.base_name == "none"
                                 else make_controller(self.base_name, v))
        margin = check_distance("bounds_margin", bounds_margin, positive=True)
        self.gates = CourseMonitor(self.course, num, margin=margin)
        self.table, self.course_seed = course_table(common, num, margin)
        self.course_seeds = common.course_seeds
        self.gates = self.gates if self.table is None else self.table
        self.wrench_scale = np.array([v.mass * v.gravity, 0.5, 0.5, 0.1])
        self.base_wrench = np.zeros((num, 4))
        self.base_wrench[:, 0] = v.mass * v.gravity
        self.d_hat = np.zeros((num, 3))
        self.prev_action = np.zeros((num, 4))
        self.last_thrusts = np.full((num, 4), v.hover_thrust)
        self.observation_space = spaces.Box(-TRACK_OBSERVATION_BOUND, TRACK_OBSERVATION_BOUND,
                                            dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (4,), np.float32)
        self.trail: deque = deque(maxlen=5000)
        self._cached_errors = None
        self.refresh()

    def _add_reference(self, ref, reference_arg=None) -> int:
        """Tabulate ``ref`` at the control instants in a new slot; returns the slot.

        The tables of all slots are stacked ``(S, L, ...)``, padded to the longest reference
        with its last row (an instant is clipped to its own reference's end), so a batch of
        members on different references at different instants is one gather ``[slot, k]``.
        """
        v = self.vehicle
        duration = float(ref.duration)
        n_ref = int(np.floor(duration * self.control_hz + 1e-9))
        if n_ref < 1:
            raise ValueError(f"the reference lasts {duration} s, shorter than one control "
                             f"period at control_hz={self.control_hz:g}")
        dt = 1.0 / self.control_hz
        t_ctrl = np.arange(n_ref + 1) * dt
        points = ref.evaluate(t_ctrl)
        _check_reference(points, reference_arg)
        mids = reference_feedforward(ref.evaluate(t_ctrl + 0.5 * dt), vehicle=v)
        flat = inverse_dynamics(points.acc, points.jerk, points.snap, points.yaw,
                                points.yaw_rate, points.yaw_acc, vehicle=v, on_singular="nan")
        slot = {
            "reference": ref, "duration": duration, "n_ref": n_ref, "points": points,
            # one row per control instant
            "point": np.column_stack(list(points)),
            "mid": np.column_stack([mids.pos, mids.vel, mids.acc, mids.yaw, mids.omega,
                                    mids.omega_dot]),
            "rot": np.nan_to_num(flat.rot),
            "omega": np.nan_to_num(flat.omega),
            "thrust": np.clip(np.nan_to_num(flat.thrusts, nan=v.hover_thrust), v.thrust_min,
                              v.thrust_max),
            "path": ref.evaluate(np.linspace(0.0, duration, 400)).pos,
        }
        self._slots.append(slot)
        length = max(sl["n_ref"] for sl in self._slots) + 1

        def stack(key):
            out = np.empty((len(self._slots), length) + slot[key].shape[1:])
            for s, sl in enumerate(self._slots):
                a = sl[key]
                out[s, :a.shape[0]] = a
                out[s, a.shape[0]:] = a[-1]
            return out

        self._point_table, self._mid_table = stack("point"), stack("mid")
        self.ref_rot, self.ref_omega, self.ref_thrust = stack("rot"), stack("omega"), stack("thrust")
        #: control steps of each reference loaded (one per course met), ``(R,)``
        self.reference_steps = np.array([sl["n_ref"] for sl in self._slots], dtype=np.int64)
        if len(self._slots) == 1:
            self._show(0)
        return len(self._slots) - 1

    def _show(self, s: int) -> None:
        """Set the single-reference attributes (``reference``, ``points``, ...) to slot ``s``."""
        sl = self._slots[s]
        self.reference, self.duration, self.n_ref = sl["reference"], sl["duration"], sl["n_ref"]
        self.points, self.path = sl["points"], sl["path"]

    def _point(self, k: np.ndarray, members=slice(None)):
        """Reference points at instants ``k`` (``(N,)``, or of ``members``)."""
        r = self._point_table[self.rslot[members], k]
        return type(self.points)(r[:, 0:3], r[:, 3:6], r[:, 6:9], r[:, 9:12], r[:, 12:15],
                                 r[:, 15], r[:, 16], r[:, 17])

    def _mid(self, k: np.ndarray, members=slice(None)) -> Reference:
        """Precomputed feed-forward half a control period after instants ``k``."""
        r = self._mid_table[self.rslot[members], k]
        return Reference(r[:, 0:3], r[:, 3:6], r[:, 6:9], r[:, 9], r[:, 10:13], r[:, 13:16])

    def _draw_courses(self, idx: np.ndarray, rngs, options) -> None:
        """Members ``idx`` draw their course seeds; a new seed's reference comes from the bank."""
        from planners.bank import bank_reference
        from planners.planner import PlanOptions

        seeds = draw_course_seeds(idx, rngs, options, self.course_seeds)
        for i, seed in zip(idx, seeds, strict=True):
            s = self.table.slot_of(int(seed))
            if s == len(self._slots):  # a course met for the first time: its banked plan
                opt = PlanOptions(layout=self.layout, heading=self.heading,
                                  **dict(self.plan_options or {}))
                self._add_reference(bank_reference(int(seed), options=opt,
                                                   course_kwargs=self.table.course_kwargs))
            self.table.slot[i] = s
        self.course_seed[idx] = seeds
        self.rslot[idx] = self.table.slot[idx]
        self.n_ref_m[idx] = self.reference_steps[self.rslot[idx]]
        self.course = self.table.courses[self.table.slot[0]]
        self._show(int(self.rslot[0]))

    def refresh(self) -> None:
        """Base command and estimate at the members' current instant (for the observation)."""
        k = np.minimum(self.sim.steps, self.n_ref_m)
        if self.controller is not None:
            req = self.controller.request(self.sim.state, self._point(k), 1.0 / self.control_hz,
                                          feedforward=self._mid(k))
            self.base_wrench = np.asarray(req.wrench)
            self.d_hat = (np.zeros((self.num, 3)) if req.d_hat is None
                          else np.asarray(req.d_hat) / self.vehicle.mass)

    def _refresh_started(self, idx: np.ndarray) -> None:
        """:meth:`refresh` for members ``idx`` just reset, computing their rows only.

        A reset member's controller state is a fresh start at its measured state (the
        observers' ``reset``), so its base command is that of a fresh controller started at
        the same state: one is started for these members alone (``self.start_controller``),
        and a reset costs what is reset.
        """
        if self.controller is None:
            return
        state = QuadState(*(a[idx] for a in self.sim.state))
        k = np.minimum(self.sim.steps[idx], self.n_ref_m[idx])
        self.start_controller.reset(state)
        req = self.start_controller.request(state, self._point(k, idx), 1.0 / self.control_hz,
                                            feedforward=self._mid(k, idx))
        self.base_wrench[idx] = req.wrench
        self.d_hat[idx] = 0.0 if req.d_hat is None else np.asarray(req.d_hat) / self.vehicle.mass

    def reset(self, mask, rngs, options):
        """Members ``mask`` start on the reference's initial state (see :class:`TrackEnv`)."""
        idx = np.flatnonzero(mask)
        k = idx.size  # start states for the reset members only (row j: member idx[j])
        if self.table is not None:
            self._draw_courses(idx, rngs, options)
        s = self.rslot[idx]
        pos = self._point_table[s, 0, 0:3].copy()
        if self.start_noise > 0:  # no draw otherwise: the zero-action loop equals simulate()'s
            for j, i in enumerate(idx):
                pos[j] = pos[j] + rngs[i].uniform(-1.0, 1.0, 3) * self.start_noise
        state = QuadState(pos, self._point_table[s, 0, 3:6], self.ref_rot[s, 0],
                          self.ref_omega[s, 0], self.ref_thrust[s, 0])
        self.sim.reset(mask, rngs, state)
        if self.controller is not None:
            self.controller.reset(self.sim.state, mask)
        self.gates.next_gate[idx] = 0
        self.prev_action[idx] = 0.0
        self.last_thrusts[idx] = self.ref_thrust[s, 0]
        if k == self.num:
            self.refresh()
        else:
            self._refresh_started(idx)
        self._cached_errors = None
        if mask[0]:
            self.trail.clear()
            self.trail.append(self.sim.y[0, POS].copy())
        info = {"gates_passed": self.gates.next_gate.copy()}
        if self.table is not None:
            info["course_seed"] = self.course_seed.copy()
        return info

    def step(self, actions):
        """Base wrench + scaled residual, mixed, held over one control period."""
        v = self.vehicle
        dt = 1.0 / self.control_hz
        k = np.minimum(self.sim.steps, self.n_ref_m)
        state = QuadState(*(np.array(a) for a in self.sim.state))
        point = self._point(k)
        residual = actions * self.residual_scale
        if self.residual_mode == "force":
            wrench = self.controller.request(state, point, dt, feedforward=self._mid(k),
                                             extra_force=residual[:, :3]).wrench.copy()
            wrench[:, 3] += residual[:, 3]
        else:
            wrench = self.base_wrench + residual
        if self.controller is not None:
            out = self.controller.mix(wrench)
            thrusts = out.thrusts
            self.controller.update(state, point, thrusts, dt)
        else:
            thrusts, _ = mix(wrench, vehicle=v)
        self.last_thrusts = thrusts
        p0 = state.pos
        diverged = self.sim.advance(thrusts)
        p1 = self.sim.y[:, POS]
        passed, collision, out_box = self.gates.update(p0, p1)
        k1 = np.minimum(self.sim.steps, self.n_ref_m)
        e = self._errors(k1)
        self._cached_errors = e
        pos_err = norm(e["pos"])
        lost = pos_err > self.reward.max_position_error
        finished = self.sim.steps >= self.n_ref_m
        crash = collision | out_box | diverged | lost
        terms = self.reward.terms(e, actions, crash)
        reward = sum(terms.values())
        self.prev_action = np.array(actions, dtype=float)
        terminated = crash | finished
        max_steps = self.n_ref_m if self._ref_steps else self.max_steps
        truncated = (self.sim.steps >= max_steps) & ~terminated
        self.refresh()
        self.trail.append(p1[0].copy())
        info = {
            "reward_terms": terms,
            "position_error": pos_err,
            "gates_passed": self.gates.next_gate.copy(),
            "success": finished & ~crash,
            "collision": collision,
            "out_of_bounds": out_box,
            "diverged": diverged,
            "lost": lost,
            "time": self.sim.time,
            "gate_passed": passed,
        }
        return reward, terminated, truncated, info

    def _errors(self, k: np.ndarray, members: np.ndarray | None = None) -> dict:
        y = self.sim.y if members is None else self.sim.y[members]
        s = self.rslot if members is None else self.rslot[members]
        rot = y[:, ROT].reshape(-1, 3, 3)
        rd = self.ref_rot[s, k]
        point = self._point_table[s, k]
        rt_rd = np.swapaxes(rot, 1, 2) @ rd
        e_rot = 0.5 * vee(np.swapaxes(rt_rd, 1, 2) - rt_rd)  # R_d^T R = (R^T R_d)^T
        w_d = np.einsum("nij,nj->ni", rt_rd, self.ref_omega[s, k])
        return {"pos": y[:, POS] - point[:, 0:3], "vel": y[:, VEL] - point[:, 3:6],
                "rot": e_rot, "omega": y[:, OMEGA] - w_d}

    def observe(self) -> np.ndarray:
        """``(N, 29)`` float32 observations (layout in :data:`TRACK_OBSERVATION`)."""
        k = np.minimum(self.sim.steps, self.n_ref_m)
        e = self._cached_errors if self._cached_errors is not None else self._errors(k)
        return self._observe(k, e, slice(None))

    def observe_members(self, members: np.ndarray) -> np.ndarray:
        """``(K, 29)`` observations of members ``members`` only (the start after a reset)."""
        k = np.minimum(self.sim.steps[members], self.n_ref_m[members])
        return self._observe(k, self._errors(k, members), members)

    def _observe(self, k: np.ndarray, e: dict, rows) -> np.ndarray:
        s = self.rslot[rows]
        parts = (e["pos"], e["vel"], e["rot"], e["omega"], self._point_table[s, k, 6:9],
                 self.ref_omega[s, k],
                 np.clip(self.base_wrench[rows] / self.wrench_scale, -TRACK_CLIP, TRACK_CLIP),
                 np.clip(self.d_hat[rows], -TRACK_CLIP, TRACK_CLIP), self.prev_action[rows])
        return assemble(TRACK_OBSERVATION, parts)

    def render_state(self) -> dict:
        """Member 0's pose, thrusts, trails and tracking error for :mod:`.render`."""
        y = self.sim.y[0]
        k = min(int(self.sim.steps[0]), self.n_ref)
        return {"pos": y[POS], "rot": y[ROT].reshape(3, 3), "vel": y[VEL],
                "thrusts": self.last_thrusts[0], "trail": np.array(self.trail),
                "reference": self.path, "time": float(self.sim.time[0]),
                "error": float(np.linalg.norm(y[POS] - self.points.pos[k]))}


class TrackEnv(BatchedEnv):
    """Track a planned reference with a base controller and a residual (``quadrace/Track-v0``).

    ## Description
    Follow the planner's minimum-time reference through a course (default ``thesis-8.1``)
    under a disturbance, with a base tracking controller — Lee's SE(3) (``se3``), the thesis's
    LESO-modified controller (``leso``, ch. 7) or none — plus a **residual action** added to the
    base controller's wrench before the mixer. With a zero action the closed loop is exactly
    :func:`quadrace_env.simulate.simulate` with that controller (tested). On a shipped course
    the reference is the one shipped with the package for that layout and heading
    (``quadrace_env/data/references``), so the task is the same on every machine; another
    course (or ``plan_options``) is planned once and cached on disk (``$QUADRACE_CACHE``); pass
    ``reference="plan.npz"`` to fly a saved plan. Frames NED / FRD, SI units.

    ## Action Space
    ``Box(-1, 1, (4,), float32)``, scaled by ``residual_scale``:

    * ``residual_mode="wrench"`` (default): ``[df, dM1, dM2, dM3]`` (N, N m, default scale
      ``(2, 0.1, 0.1, 0.02)``) added to the base wrench ``[f, M]``;
    * ``residual_mode="force"``: ``[dA1, dA2, dA3, dM3]`` — a force (N, inertial NED, default
      scale 4 N) added to the base controller's desired force ``A`` before its attitude
      command is formed (so the residual moves the vehicle through the attitude loop instead
      of fighting it), plus a yaw moment (N m).

    The result goes through the prioritised mixer to rotor thrusts in ``[0, 12]`` N, held over
    the control period. With ``base_controller="none"`` (wrench mode only) the base wrench is
    hover thrust ``[m g, 0, 0, 0]`` (use a larger ``residual_scale``).

    ## Observation Space
    ``Box(low, high, (29,), float32)``; errors are state minus reference at the same instant.

    | index | name | min | max | unit |
    |-------|------|-----|-----|------|
    | 0-2 | position error ``x - x_d`` (NED) | -1e4 | 1e4 | m |
    | 3-5 | velocity error ``v - v_d`` (NED) | -2e3 | 2e3 | m/s |
    | 6-8 | attitude error ``vee(R_d^T R - R^T R_d) / 2`` | -1 | 1 | - |
    | 9-11 | rate error ``Omega - R^T R_d Omega_d`` | -2e3 | 2e3 | rad/s |
    | 12-14 | reference acceleration (feed-forward) | -1e4 | 1e4 | m/s^2 |
    | 15-17 | reference body rates ``Omega_d`` (flatness) | -1e4 | 1e4 | rad/s |
    | 18-21 | base controller's wrench / ``[m g, 0.5, 0.5, 0.1]`` | -1e6 | 1e6 | - |
    | 22-24 | LESO disturbance estimate ``D_hat / m`` (0 without LESO) | -1e6 | 1e6 | m/s^2 |
    | 25-28 | previous action | -1 | 1 | - |

    ## Rewards
    Named terms in ``info["reward_terms"]``: ``position`` ``-position_weight |e_x|^2``,
    ``velocity`` ``-velocity_weight |e_v|^2``, ``attitude`` ``-attitude_weight |e_R|^2``,
    ``rate`` ``-rate_weight |e_Omega|^2``, ``effort`` ``-effort_weight |a|^2``, ``crash``
    ``-crash_weight`` when the episode ends badly.

    ## Starting State
    The reference's state at ``t = 0`` (attitude, rates and rotor thrusts from the inverse
    dynamics), plus a uniform position offset of up to ``start_noise`` m per axis (default 0;
    drawn only when positive). Then the disturbance's randomness (wind realisation, time
    offset, speed) and any domain randomisation are drawn from the episode's generator, so a
    zero-action episode seeded ``s`` equals ``simulate(..., rng=np.random.default_rng(s))``.

    ## Episode End
    Termination: the end of the reference (``info["success"]``), a gate collision region or
    obstacle entered, leaving the course box, divergence, or a position error above
    ``max_position_error`` m (``info["lost"]``). Truncation: ``max_episode_steps`` (default
    ``episode_seconds * control_hz``; without either, the reference's length, so the
    reference's end terminates first). A non-finite state, observation or reward (or rotor
    command or disturbance), or an observation outside the observation space, also
    terminates, with ``info["error"]`` naming the cause; that step's observation is made
    finite and clipped into the space, and its reward is the sum of the finite terms
    (:func:`~quadrace_env.envs.guard.guarded_step`). After the episode ends, ``step`` raises
    :class:`~quadrace_env.envs.base.ResetNeededError` until ``reset`` (Gymnasium's convention;
    :class:`TrackVectorEnv` resets members itself).

    ## Arguments
    | kwarg | default | meaning |
    |-------|---------|---------|
    | ``course`` | ``"thesis-8.1"`` | shipped course name or TOML file (<= 1000 m from origin); ``"random"`` |
    | ``course_kwargs`` | ``None`` | ``"random"``: ``random_course`` kwargs (``gates``, ``obstacles``, ...) |
    | ``course_seeds`` | ``None`` | ``"random"``: inclusive seed range per episode, ``(0, 999)`` |
    | ``layout`` | ``"standard"`` | ``standard``, ``cross`` or ``h-shape`` |
    | ``heading`` | ``"fixed"`` | planner heading: ``fixed``, ``velocity``, ``optimised`` |
    | ``reference`` | ``None`` | planner ``.npz`` to fly instead of planning |
    | ``plan_options`` | ``None`` | extra :class:`planners.planner.PlanOptions` fields |
    | ``base_controller`` | ``"leso"`` | ``se3``, ``leso`` or ``none`` |
    | ``residual_mode`` | ``"wrench"`` | ``wrench`` or ``force`` (see Action Space) |
    | ``residual_scale`` | by mode | per unit action (see Action Space) |
    | ``disturbance`` | ``"wind"`` | ``none``, ``square``, ``sine``, ``wind`` |
    | ``wind_speed`` | ``5.0`` | mean wind speed, m/s |
    | ``control_hz`` / ``sim_hz`` | ``100`` / ``500`` | Hz (<= 1e4, 1e5; ratio <= 1000) |
    | ``domain_randomization`` | ``None`` | ranges: ``mass``, ``thrust_max`` (scales), ``wind_speed`` (m/s) |
    | ``*_weight`` | see Rewards | reward weights |
    | ``max_position_error`` | ``2.0`` | m |
    | ``render_mode`` | ``None`` | ``rgb_array`` or ``human`` |

    ## Version History
    * v0: initial version; its default references are the shipped set whose digest is
      ``TRACK_REFERENCE_DIGEST["quadrace/Track-v0"]`` (a new set is a new version).

    Example:
        >>> import gymnasium as gym
        >>> import numpy as np
        >>> import quadrace_env
        >>> env = gym.make("quadrace/Track-v0", course="thesis-6.2", disturbance="sine")
        >>> obs, info = env.reset(seed=0)
        >>> obs.shape
        (29,)
        >>> obs, reward, terminated, truncated, info = env.step(np.zeros(4, np.float32))
        >>> bool(info["position_error"] < 0.05), sorted(info["reward_terms"])[:3]
        (True, ['attitude', 'crash', 'effort'])
    """

    core_class = TrackCore


class TrackVectorEnv(BatchedVectorEnv):
    """``num_envs`` copies of ``quadrace/Track-v0`` in one batched core (same-step autoreset).

    Takes the kwargs of :class:`TrackEnv` plus ``num_envs``; member ``i`` is seeded
    ``seed + i`` and equals a single :class:`TrackEnv` with that seed, step by step.

    Example:
        >>> import gymnasium as gym
        >>> import numpy as np
        >>> import quadrace_env
        >>> venv = gym.make_vec("quadrace/Track-v0", num_envs=3, course="thesis-6.2",
        ...                     disturbance="sine")
        >>> obs, info = venv.reset(seed=0)
        >>> obs.shape
        (3, 29)
        >>> obs, reward, terminated, truncated, info = venv.step(np.zeros((3, 4), np.float32))
        >>> bool(np.all(info["position_error"] < 0.05))
        True
    """

    core_class = TrackCore
