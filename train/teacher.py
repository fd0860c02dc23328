"""Teachers for distilling a policy before reinforcement learning (behaviour cloning, DAgger).

A teacher is a callable ``teacher(obs, core) -> actions`` (``(N, 4)`` in the env's normalised
action space) that may read the raw observation and the env's batched core.

:class:`HeadroomGainTeacher` is a hand-designed residual for ``Track-v0`` with
``residual_mode="force"``: extra proportional-derivative feedback on the tracking errors,

    dA = -s m (k_p e_x + k_d e_v),   s = clip((f_hi - f / (m g)) / width, 0, 1)
                                        * clip((d_hi - |D_hat| / m) / d_width, 0, 1),

scaled down to zero as the base controller's commanded collective ``f`` approaches the rotors'
limit, and as the LESO's disturbance estimate grows (a minimum-time reference already uses the
thrust up to the limit, and extra gain without headroom destabilises the loop in strong wind).
It reads the raw (unnormalised) observation of ``TRACK_OBSERVATION`` by name: the position and
velocity errors, the base command's collective and the LESO estimate.
:class:`PathTeacher` flies ``Race-v0`` (``action_mode="ctbr"``) along the planner's minimum-time
path from the state alone (no clock): the nearest reference sample on the leg to the next gate,
looked ``lookahead`` s ahead, tracked by Lee's SE(3) law (7.1) turned into a collective thrust and
body-rate command. :class:`LesoPathTeacher` flies ``Race-v0`` (``action_mode="rotor_thrusts"``)
along the same kind of path with the thesis's LESO controller: the reference sample a few control
steps after the nearest one, tracked by SE(3) plus the disturbance observer, mixed into rotor
thrusts. Both follow one planned path, so both need a fixed course (not ``course="random"``).
:func:`distill` fits a policy's mean action to a teacher, first on the states the
teacher visits, then (``dagger_rounds``) on the states the policy itself visits; it is the one
DAgger loop of the package (``train fit`` with a ``[teacher]`` table and
``studies/race_dagger.py`` both run it).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence

import numpy as np
from stable_baselines3.common.running_mean_std import RunningMeanStd

from quadrace_env.envs.observation import TRACK_OBSERVATION
from quadrace_env.state import layout_slices
from quadrace_env.vehicle import load_vehicle

__all__ = ["HeadroomGainTeacher", "PathTeacher", "LesoPathTeacher", "make_teacher", "distill",
           "TEACHERS", "DISTILL_KEYS", "AFTER_KEYS", "FrozenRunningMeanStd", "freeze_obs_stats"]

#: teacher kinds of a config's ``[teacher]`` table
TEACHERS = ("headroom_gain", "planner_path", "planner_leso")
#: keys of ``[teacher]`` that configure :func:`distill`, not the teacher
DISTILL_KEYS = ("episodes", "epochs", "learning_rate", "noise", "dagger_rounds", "dagger_mix",
                "batch_size", "max_samples")
#: keys of ``[teacher]`` that configure the training after distillation (train.fit)
AFTER_KEYS = ("freeze_obs_stats",)


class HeadroomGainTeacher:
    """The headroom-scheduled PD residual (see the module docstring).

    Args:
        kp: extra stiffness per kg, 1/s^2.
        kd: extra damping per kg, 1/s.
        f_hi: collective (in units of ``m g``) at which the extra gain is gone.
        width: ramp width of the schedule (same units).
        d_hi: LESO estimate ``|D_hat| / m`` (m/s^2) at which the extra gain is gone (inf: off).
        d_width: ramp width of that schedule, m/s^2.
        mass: vehicle mass, kg (the env's nominal vehicle's: :func:`make_teacher` passes it).
        force_scale: the env's ``residual_scale`` for the force components, N.
    """

    #: the observation fields read, by name
    FIELDS = layout_slices(TRACK_OBSERVATION)

    def __init__(self, *, mass: float, kp: float = 8.0, kd: float = 3.0, f_hi: float = 1.05,
                 width: float = 0.05, d_hi: float = np.inf, d_width: float = 1.0,
                 force_scale: float = 4.0):
        if not (width > 0 and d_width > 0 and force_scale > 0 and mass > 0):
            raise ValueError("teacher width, d_width, mass and force_scale must be > 0")
        self.kp, self.kd, self.f_hi, self.width = kp, kd, f_hi, width
        self.d_hi, self.d_width = d_hi, d_width
        self.mass, self.force_scale = mass, force_scale

    def __call__(self, obs: np.ndarray, core=None) -> np.ndarray:
        """``(N, 4)`` normalised residual actions for raw observations ``(N, 29)``."""
        f = self.FIELDS
        collective = obs[:, f["base_command"].start]  # in units of m g
        s = np.clip((self.f_hi - collective) / self.width, 0.0, 1.0)
        if np.isfinite(self.d_hi):
            d = np.linalg.norm(obs[:, f["disturbance_estimate"]], axis=1)
            s = s * np.clip((self.d_hi - d) / self.d_width, 0.0, 1.0)
        s = s[:, None]
        a = np.zeros((obs.shape[0], 4), dtype=np.float32)
        force = -s * self.mass * (self.kp * obs[:, f["position_error"]]
                                  + self.kd * obs[:, f["velocity_error"]])
        a[:, :3] = np.clip(force / self.force_scale, -1.0, 1.0)
        return a


def _course_reference(core, kind: str, heading: str, plan_options: dict | None):
    """The planner's reference of ``core``'s (fixed) course, its gate times checked.

    A path teacher has one reference, so it needs one course: with ``course="random"`` every
    member flies its own, and no single path is right for them.
    """
    from quadrace_env.envs.track import load_reference

    if getattr(core, "table", None) is not None:  # a Race-v0 core's course="random" table
        raise ValueError(f"the {kind} teacher follows one planned path, but course='random' "
                         "gives every member its own course; set env_kwargs course to a fixed "
                         "course (a shipped name or a TOML file)")
    ref = load_reference(core.course, layout=core.vehicle.layout.name, heading=heading,
                         plan_options=plan_options)
    gates = ref.gate_times
    if gates.size != core.n_gates:
        raise ValueError(f"the reference of {core.course.name!r} records {gates.size} gate "
                         f"times for {core.n_gates} gates; re-plan the course")
    return ref


class _LegSearch:
    """Nearest reference sample to a position, looked for on the leg to the next gate only.

    The leg to next gate ``k`` runs from gate ``k - 1``'s passage time (the start for
    ``k = 0``) to gate ``k``'s (the end of the lap for the finish), ``window`` s either side,
    so a path that crosses itself is not confused.

    Args:
        t: ``(S,)`` sample times, s.
        pos: ``(S, 3)`` sample positions, m.
        gate_times: ``(G,)`` the reference's gate passage times, s.
        window: s.
    """

    def __init__(self, t: np.ndarray, pos: np.ndarray, gate_times: np.ndarray, window: float):
        self.t, self.pos = t, pos
        edges = np.concatenate([[-np.inf], gate_times, [np.inf]])
        self.lo = edges[:-1] - window  # (G + 1,) per next gate
        self.hi = edges[1:] + window

    def nearest(self, pos: np.ndarray, next_gate: np.ndarray) -> np.ndarray:
        """``(N,)`` sample indices for positions ``(N, 3)`` and next gates ``(N,)``."""
        d = np.linalg.norm(pos[:, None, :] - self.pos[None], axis=-1)
        inside = ((self.t[None] >= self.lo[next_gate][:, None])
                  & (self.t[None] <= self.hi[next_gate][:, None]))
        return np.argmin(np.where(inside, d, np.inf), axis=1)


class PathTeacher:
    """Fly the planned minimum-time path through ``Race-v0`` from the state alone.

    The reference is the planner's trajectory of the env's course (``heading``, the env's
    layout; cached on disk like ``Track-v0``'s). Per member, the reference sample nearest the
    position is looked for only between the passage times of the gate just passed and the
    next gate (``window`` s either side), so a path that crosses itself is not confused; the
    point ``lookahead`` s after it is the target ``(p_r, v_r, a_r, yaw_r, Omega_r)``. Lee's
    law then gives the force ``A = m (a_r + k_x (p_r - p) + k_v (v_r - v)) - m g e3``, the
    commanded attitude ``R_c`` (``b3 = -A / |A|``, ``b1`` from ``yaw_r``), the collective
    ``-A . R e3`` and the body-rate command ``R^T R_c Omega_r - k_att e_R``, the rate loop of
    ``action_mode="ctbr"`` doing the rest. Without a clock the teacher's action is a function
    of the state (and the next gate) only, so a policy observing the state can learn it; the
    lookahead both pulls a vehicle at rest at the start along and keeps it ahead of its
    attitude lag (with ``lookahead > 0`` the lap is a little faster than the plan's, since the
    target runs ahead of the nearest point).

    Args:
        core: the ``RaceCore`` (course, layout, vehicle, action scaling); a fixed course
            (``course="random"`` raises ``ValueError``: one reference, one course).
        heading: the planner's heading mode (``fixed``, ``velocity``, ``optimised``).
        plan_options: further :class:`planners.planner.PlanOptions` fields, e.g.
            ``thrust_max`` below the rotors' limit, so the path leaves the feedback headroom.
        kx, kv: position and velocity gains per kg, 1/s^2 and 1/s.
        k_att: attitude gain of the rate command, 1/s.
        lookahead: s.
        start_lead: extra lookahead at rest, s, fading out linearly by ``start_speed`` m/s (at
            rest the nearest sample of a path that starts at rest would never move on).
        start_speed: m/s.
        window: s.
        sample_dt: spacing of the reference samples searched, s.
    """

    def __init__(self, core, *, heading: str = "fixed", plan_options: dict | None = None,
                 kx: float = 4.0, kv: float = 3.0,
                 k_att: float = 6.0, lookahead: float = 0.05, start_lead: float = 0.6,
                 start_speed: float = 1.0, window: float = 0.5, sample_dt: float = 0.01):
        from controllers.se3 import SE3Gains

        mode = getattr(getattr(core, "actions", None), "action_mode", None)  # a Race-v0 core's
        if mode != "ctbr":
            raise ValueError("the planner_path teacher commands collective thrust and body "
                             "rates: set env_kwargs action_mode = 'ctbr' (got "
                             f"{mode!r})")
        for name, v in (("kx", kx), ("kv", kv), ("k_att", k_att), ("window", window),
                        ("sample_dt", sample_dt), ("start_speed", start_speed)):
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"teacher {name} must be a positive number (got {v!r})")
        for name, v in (("lookahead", lookahead), ("start_lead", start_lead)):
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"teacher {name} must be >= 0 s (got {v!r})")
        self.ref = _course_reference(core, "planner_path", heading, plan_options)
        t = np.arange(0.0, self.ref.duration, sample_dt)
        self.leg = _LegSearch(t, self.ref.evaluate(t).pos, self.ref.gate_times, window)
        self.gains = SE3Gains(kx_per_kg=kx, kv_per_kg=kv)  # Lee's force law; kR, kOmega unused
        self.k_att, self.lookahead = k_att, lookahead
        self.start_lead, self.start_speed = start_lead, start_speed
        self.vehicle = core.vehicle
        self.max_body_rate = core.actions.max_body_rate

    def target_times(self, pos: np.ndarray, vel: np.ndarray, next_gate: np.ndarray) -> np.ndarray:
        """``(N,)`` reference times: the nearest sample on each member's leg, plus the lookahead."""
        j = self.leg.nearest(pos, next_gate)
        slow = np.clip(1.0 - np.linalg.norm(vel, axis=-1) / self.start_speed, 0.0, 1.0)
        lead = self.lookahead + self.start_lead * slow
        return np.minimum(self.leg.t[j] + lead, self.ref.duration)

    def __call__(self, obs: np.ndarray, core) -> np.ndarray:
        """``(N, 4)`` ctbr actions for the members of ``core`` (``obs`` is not needed)."""
        from controllers.se3 import attitude_command, reference_feedforward

        state = core.sim.state
        q = self.ref.evaluate(self.target_times(state.pos, state.vel, core.next_gate))
        cmd = attitude_command(state, reference_feedforward(q, vehicle=self.vehicle),
                               vehicle=self.vehicle, gains=self.gains)
        rate = cmd.w_d - self.k_att * cmd.e_r
        act = np.empty((len(rate), 4), dtype=np.float32)
        act[:, 0] = np.clip(cmd.collective / (2.0 * self.vehicle.thrust_max) - 1.0, -1.0, 1.0)
        act[:, 1:] = np.clip(rate / self.max_body_rate, -1.0, 1.0)
        return act


class LesoPathTeacher:
    """Fly the planned minimum-time path through ``Race-v0`` with the LESO controller.

    The reference is the planner's trajectory of the env's course (``heading``, the env's
    layout, ``plan_options``; as :class:`PathTeacher`'s), sampled every control period ``dt``
    (``1 / control_hz``) and at the middle of each period. Per member, the sample nearest the
    position is searched, when the member (re)starts, on the whole leg to its next gate (as
    :class:`PathTeacher` searches, ``window`` s either side), so a start mid-course
    (``random_start``, ``replay_start``) finds its own part of the path; after that, forward
    from the last one found (``search`` samples, so a path that crosses itself is not
    confused). The sample ``look`` control steps after it is the target, tracked by
    :class:`controllers.tracking.LESOController` (SE(3) plus the translational extended state
    observer, thesis eqs. 7.24-7.28; the mid-period sample as feed-forward), whose rotor thrusts
    ``f`` are the action ``2 f / f_max - 1`` (``action_mode="rotor_thrusts"``).
    Without a clock the action is a function of the state (and of the observer's disturbance
    estimate), so a policy observing the state can learn it.

    The observer and the search index are per-member state, kept here and restarted when the
    env restarts a member (``core.sim.steps == 0``: ``reset`` or an autoreset). Each call first
    advances the observer over the control period just flown, with the thrusts the env applied
    (``core.last_thrusts``: a perturbed or mixed action is what the observer sees), then restarts
    the fresh members, then commands; calling it again without a step in between commands the
    same again.

    Args:
        core: the ``RaceCore`` (course, layout, vehicle, control rate); a fixed course
            (``course="random"`` raises ``ValueError``: one reference, one course).
        look: lookahead, control steps (>= 0).
        search: how far ahead the nearest sample is searched each step, samples (>= 1).
        heading: the planner's heading mode (``fixed``, ``velocity``, ``optimised``).
        plan_options: further :class:`planners.planner.PlanOptions` fields.
        window: margin of the leg searched at a (re)start, s (> 0).
    """

    def __init__(self, core, *, look: int = 3, search: int = 60, heading: str = "fixed",
                 plan_options: dict | None = None, window: float = 0.5):
        from controllers.tracking import LESOController

        mode = getattr(getattr(core, "actions", None), "action_mode", None)  # a Race-v0 core's
        if mode != "rotor_thrusts":
            raise ValueError("the planner_leso teacher commands rotor thrusts: set env_kwargs "
                             f"action_mode = 'rotor_thrusts' (got {mode!r})")
        for name, v, least in (("look", look, 0), ("search", search, 1)):
            if not (_is_count(v) and v >= least):
                raise ValueError(f"teacher {name} must be an integer >= {least} (got {v!r})")
        if not (np.isfinite(window) and window > 0):
            raise ValueError(f"teacher window must be a positive number (got {window!r})")
        ref = _course_reference(core, "planner_leso", heading, plan_options)
        self.dt = 1.0 / core.control_hz
        self.n_ref = int(np.floor(ref.duration / self.dt + 1e-9))
        t = np.arange(self.n_ref + 1) * self.dt
        self.points, self.mids = ref.evaluate(t), ref.evaluate(t + 0.5 * self.dt)
        self.leg = _LegSearch(t, self.points.pos, ref.gate_times, window)
        self.look, self.search = int(look), int(search)
        self.vehicle = core.vehicle
        self.ctrl = LESOController(core.vehicle)
        self.k = np.zeros(core.num, dtype=np.int64)  # per member: the nearest sample's index
        self._last = None  # (state, target) of the last command, for the observer's update
        self._steps = None  # core.sim.steps at the last command

    def __call__(self, obs: np.ndarray, core) -> np.ndarray:
        """``(N, 4)`` rotor-thrust actions for the members of ``core`` (``obs`` is not needed)."""
        from quadrace_env.dynamics import QuadState

        # a copy: the observer's update after the step needs the state before it
        s = QuadState(*(np.array(a, dtype=float) for a in core.sim.state))
        steps = core.sim.steps
        if self._last is not None and np.any(steps != self._steps):
            self.ctrl.update(*self._last, core.last_thrusts, self.dt)
        fresh = steps == 0
        if fresh.any():
            self.ctrl.reset(s, fresh)
            self.k[fresh] = self.leg.nearest(s.pos[fresh], np.asarray(core.next_gate)[fresh])
        near = np.minimum(self.k[:, None] + np.arange(self.search + 1), self.n_ref)
        d = np.linalg.norm(self.points.pos[near] - s.pos[:, None, :], axis=-1)
        self.k = near[np.arange(len(near)), np.argmin(d, axis=1)]
        k = np.minimum(self.k + self.look, self.n_ref)
        p = type(self.points)(*(a[k] for a in self.points))
        m = type(self.mids)(*(a[k] for a in self.mids))
        thrusts = self.ctrl.mix(self.ctrl.request(s, p, self.dt, feedforward=m).wrench).thrusts
        self._last, self._steps = (s, p), steps.copy()
        return np.clip(2.0 * thrusts / self.vehicle.thrust_max - 1.0, -1.0, 1.0).astype(np.float32)


def make_teacher(spec: dict, env_kwargs: dict, core=None):
    """A teacher from a config's ``[teacher]`` table.

    ``kind = "headroom_gain"`` (``Track-v0``, ``residual_mode = "force"``),
    ``"planner_path"`` (``Race-v0``, ``action_mode = "ctbr"``) or ``"planner_leso"``
    (``Race-v0``, ``action_mode = "rotor_thrusts"``); the last two need the env's ``core``.
    """
    spec = dict(spec)
    kind = spec.pop("kind", "headroom_gain")
    if kind not in TEACHERS:
        raise ValueError(f"teacher kind={kind!r} is not valid; allowed: {', '.join(TEACHERS)}")
    for k in DISTILL_KEYS + AFTER_KEYS:
        spec.pop(k, None)
    if kind in ("planner_path", "planner_leso"):
        if core is None:
            raise ValueError(f"the {kind} teacher needs the env's core")
        return (PathTeacher if kind == "planner_path" else LesoPathTeacher)(core, **spec)
    if env_kwargs.get("residual_mode") != "force":
        raise ValueError("the headroom_gain teacher needs env_kwargs residual_mode = 'force'")
    scale = env_kwargs.get("residual_scale", (4.0, 4.0, 4.0, 0.02))
    mass = (core.vehicle if core is not None
            else load_vehicle(env_kwargs.get("layout", "standard"))).mass
    return HeadroomGainTeacher(mass=mass, force_scale=float(scale[0]), **spec)


def _is_count(v) -> bool:
    """Whether ``v`` is an integer (Python's or numpy's), not a bool."""
    return isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_))


def distill(model, venv, build_teacher, *, env_id: str, env_kwargs: dict, num_envs: int, seed: int,
            episodes: int = 2, epochs: int | Sequence[int] = 20, learning_rate: float = 1e-3,
            noise: float = 0.05, dagger_rounds: int = 0, dagger_mix: float = 0.0,
            batch_size: int = 1024, max_samples: int | None = None,
            on_round: Callable[[int, dict], None] | None = None, progress: bool = True) -> dict:
    """Fit ``model``'s mean action to a teacher (behaviour cloning, then DAgger).

    ``build_teacher(core)`` makes the teacher for the env made here. States come from
    ``episodes`` rounds of ``num_envs`` episodes in the native vector env, seeded
    ``seed + 10_000 + i`` (later rounds: the next seeds): first flown by the teacher (actions
    perturbed by Gaussian ``noise`` so nearby states are seen too); then, for each of
    ``dagger_rounds`` rounds (Ross et al. 2011), flown by the policy fitted so far (its mean
    action mixed with the teacher's, the teacher's share ``dagger_mix ** round``, perturbed the
    same way), every state labelled with the teacher's action and added to the data before the
    policy is fitted again on all of it (the newest ``max_samples`` states, if given), for
    ``epochs`` passes in minibatches of ``batch_size`` (a sequence of epochs: round ``r`` takes
    entry ``r``, later rounds the last one). The ``VecNormalize`` statistics of ``venv`` (if
    any) are updated with the teacher's states so PPO starts from the same normalisation.
    ``on_round(r, row)``, if given, is called after round ``r``'s fit with its row (below), e.g.
    to evaluate and save the policy of every round. Returns ``{"samples", "final_mse",
    "rounds"}``, ``rounds`` listing per round who flew (and the teacher's share), the sample
    count, the mean squared error of the last epoch (NaN for a round of 0 epochs) and the
    completion rate, crash rate and mean gates passed of the episodes that ended.
    """
    import gymnasium as gym
    import torch
    from stable_baselines3.common.vec_env import VecNormalize

    if not (_is_count(dagger_rounds) and dagger_rounds >= 0):
        raise ValueError(f"teacher dagger_rounds must be an integer >= 0 (got {dagger_rounds!r})")
    if not (np.isfinite(dagger_mix) and 0.0 <= dagger_mix < 1.0):
        raise ValueError(f"teacher dagger_mix must be in [0, 1) (got {dagger_mix!r})")
    per_round = list(epochs) if isinstance(epochs, (list, tuple)) else [epochs]
    if not per_round or not all(_is_count(e) and e >= 0 for e in per_round):
        raise ValueError("teacher epochs must be an integer >= 0 or a list of them "
                         f"(got {epochs!r})")
    for name, v in (("batch_size", batch_size), ("max_samples", max_samples)):
        if name == "max_samples" and v is None:  # keep every state
            continue
        if not (_is_count(v) and v >= 1):
            raise ValueError(f"teacher {name} must be an integer >= 1 (got {v!r})")
    rng = np.random.default_rng(seed + 10_000)
    env = gym.make_vec(env_id, num_envs=num_envs, vectorization_mode="vector_entry_point",
                       **env_kwargs)
    core = env.core
    teacher = build_teacher(core)
    policy = model.policy
    normalise = venv.normalize_obs if isinstance(venv, VecNormalize) else (lambda x: x)

    def policy_mean(raw: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            x = torch.as_tensor(normalise(raw), dtype=torch.float32)
            return policy.get_distribution(x).distribution.mean.numpy()

    def fly(round_: int, by_policy: bool) -> tuple[np.ndarray, np.ndarray, dict]:
        obs_buf, act_buf = [], []
        done_s, done_c, ended, gates = 0, 0, 0, 0.0
        share = dagger_mix ** round_ if by_policy else 1.0  # the teacher's part of the action
        for ep in range(episodes):
            first = seed + 10_000 + (round_ * episodes + ep) * num_envs
            obs, _ = env.reset(seed=[first + i for i in range(num_envs)])
            for _ in range(core.max_steps):  # autoreset members go on with a new episode
                label = np.asarray(teacher(obs, core), dtype=np.float32)
                obs_buf.append(obs.copy())
                act_buf.append(label)
                a = label if share == 1.0 else share * label + (1 - share) * policy_mean(obs)
                noisy = np.clip(a + noise * rng.standard_normal(a.shape), -1, 1)
                obs, _, term, trunc, info = env.step(noisy.astype(np.float32))
                end = term | trunc
                if end.any():
                    ok = np.asarray(info["final_info"].get("success", np.zeros(num_envs)), bool)
                    done_s += int((ok & end).sum())
                    done_c += int((term & ~ok).sum())
                    ended += int(end.sum())
                    passed = info["final_info"].get("gates_passed")
                    if passed is not None:
                        gates += float(np.asarray(passed, float)[end].sum())
        total = max(ended, 1)
        return (np.concatenate(obs_buf), np.concatenate(act_buf),
                {"teacher_share": share, "episodes": ended, "completion_rate": done_s / total,
                 "crash_rate": done_c / total, "gates_passed_mean": gates / total})

    keep = slice(-max_samples if max_samples is not None else None, None)  # the newest states
    raw, target, stats = fly(0, by_policy=False)
    raw, target = raw[keep], target[keep]
    if isinstance(venv, VecNormalize):
        venv.obs_rms.update(raw)
    opt = torch.optim.Adam(policy.parameters(), lr=learning_rate)
    gen = torch.Generator().manual_seed(seed)

    def fit_all(round_: int) -> float:
        """Fit on all data so far; the mean squared error over the last epoch (NaN: none)."""
        xt = torch.as_tensor(normalise(raw), dtype=torch.float32)
        yt = torch.as_tensor(target, dtype=torch.float32)
        n_epochs = int(per_round[min(round_, len(per_round) - 1)])
        if n_epochs == 0:  # no fit, no error to report
            return float("nan")
        total = 0.0
        for _ in range(n_epochs):
            perm = torch.randperm(len(xt), generator=gen)
            total = 0.0
            for i in range(0, len(xt), batch_size):
                idx = perm[i:i + batch_size]
                mean = policy.get_distribution(xt[idx]).distribution.mean
                loss = torch.mean((mean - yt[idx]) ** 2)
                opt.zero_grad()
                loss.backward()
                opt.step()
                total += float(loss.detach()) * len(idx)
        return total / max(len(xt), 1)

    rounds = []
    try:
        for r in range(dagger_rounds + 1):
            if r > 0:
                more_x, more_y, stats = fly(r, by_policy=True)
                raw = np.concatenate([raw, more_x])[keep]
                target = np.concatenate([target, more_y])[keep]
            rounds.append({"actor": "policy" if r else "teacher", "samples": int(len(raw)),
                           **stats, "mse": fit_all(r)})
            if progress:
                print(json.dumps({"distill": rounds[-1]}), flush=True)
            if on_round is not None:
                on_round(r, rounds[-1])
    finally:
        env.close()
    return {"samples": int(len(raw)), "final_mse": rounds[-1]["mse"], "rounds": rounds}


class FrozenRunningMeanStd(RunningMeanStd):
    """Observation statistics that no longer change (``update`` does nothing).

    A distilled policy is fitted on observations normalised with the teacher's state
    statistics; if reinforcement learning then moves them (``VecNormalize`` updates them on
    every rollout), every input the policy sees shifts and the fitted map falls apart (on
    ``Race-v0`` the distilled racer went from 16 of 16 laps to none within 500 k PPO steps).
    Pickles with ``VecNormalize``, so a resumed run stays frozen.
    """

    def update(self, arr: np.ndarray) -> None:  # noqa: D102 - see the class docstring
        return None


def freeze_obs_stats(venv) -> None:
    """Freeze ``venv``'s (a ``VecNormalize``) observation statistics in place."""
    frozen = FrozenRunningMeanStd(epsilon=1.0, shape=venv.obs_rms.mean.shape)
    frozen.mean = venv.obs_rms.mean.copy()
    frozen.var = venv.obs_rms.var.copy()
    frozen.count = venv.obs_rms.count
    venv.obs_rms = frozen
