"""Teachers for distilling a residual policy before reinforcement learning (behaviour cloning).

:class:`HeadroomGainTeacher` is a hand-designed residual for ``Track-v0`` with
``residual_mode="force"``: extra proportional-derivative feedback on the tracking errors,

    dA = -s m (k_p e_x + k_d e_v),   s = clip((f_hi - f / (m g)) / width, 0, 1)
                                        * clip((d_hi - |D_hat| / m) / d_width, 0, 1),

scaled down to zero as the base controller's commanded collective ``f`` approaches the rotors'
limit, and as the LESO's disturbance estimate grows (a minimum-time reference already uses the
thrust up to the limit, and extra gain without headroom destabilises the loop in strong wind).
It reads the raw (unnormalised) observation of ``TRACK_OBSERVATION``: errors at 0-2 and 3-5,
the base command's collective at 18, the LESO estimate at 22-24.
:func:`distill` fits a policy's mean action to a teacher on the states the teacher visits.
"""

from __future__ import annotations

import numpy as np

__all__ = ["HeadroomGainTeacher", "make_teacher", "distill"]


class HeadroomGainTeacher:
    """The headroom-scheduled PD residual (see the module docstring).

    Args:
        kp: extra stiffness per kg, 1/s^2.
        kd: extra damping per kg, 1/s.
        f_hi: collective (in units of ``m g``) at which the extra gain is gone.
        width: ramp width of the schedule (same units).
        d_hi: LESO estimate ``|D_hat| / m`` (m/s^2) at which the extra gain is gone (inf: off).
        d_width: ramp width of that schedule, m/s^2.
        mass: vehicle mass, kg.
        force_scale: the env's ``residual_scale`` for the force components, N.
    """

    def __init__(self, *, kp: float = 8.0, kd: float = 3.0, f_hi: float = 1.05,
                 width: float = 0.05, d_hi: float = np.inf, d_width: float = 1.0,
                 mass: float = 4.34, force_scale: float = 4.0):
        if not (width > 0 and d_width > 0 and force_scale > 0 and mass > 0):
            raise ValueError("teacher width, d_width, mass and force_scale must be > 0")
        self.kp, self.kd, self.f_hi, self.width = kp, kd, f_hi, width
        self.d_hi, self.d_width = d_hi, d_width
        self.mass, self.force_scale = mass, force_scale

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """``(N, 4)`` normalised residual actions for raw observations ``(N, 29)``."""
        s = np.clip((self.f_hi - obs[:, 18]) / self.width, 0.0, 1.0)
        if np.isfinite(self.d_hi):
            d = np.linalg.norm(obs[:, 22:25], axis=1)
            s = s * np.clip((self.d_hi - d) / self.d_width, 0.0, 1.0)
        s = s[:, None]
        a = np.zeros((obs.shape[0], 4), dtype=np.float32)
        force = -s * self.mass * (self.kp * obs[:, 0:3] + self.kd * obs[:, 3:6])
        a[:, :3] = np.clip(force / self.force_scale, -1.0, 1.0)
        return a


def make_teacher(spec: dict, env_kwargs: dict) -> HeadroomGainTeacher:
    """A teacher from a config's ``[teacher]`` table (``kind = "headroom_gain"``)."""
    spec = dict(spec)
    kind = spec.pop("kind", "headroom_gain")
    if kind != "headroom_gain":
        raise ValueError(f"teacher kind={kind!r} is not valid; allowed: 'headroom_gain'")
    if env_kwargs.get("residual_mode") != "force":
        raise ValueError("the headroom_gain teacher needs env_kwargs residual_mode = 'force'")
    for k in ("episodes", "epochs", "learning_rate", "noise"):
        spec.pop(k, None)
    scale = env_kwargs.get("residual_scale", (4.0, 4.0, 4.0, 0.02))
    return HeadroomGainTeacher(force_scale=float(scale[0]), **spec)


def distill(model, venv, teacher, *, env_id: str, env_kwargs: dict, num_envs: int, seed: int,
            episodes: int = 2, epochs: int = 20, learning_rate: float = 1e-3,
            noise: float = 0.05) -> dict:
    """Fit ``model``'s mean action to ``teacher`` on teacher-visited states (behaviour cloning).

    States come from ``episodes`` rounds of ``num_envs`` teacher episodes (actions perturbed by
    Gaussian ``noise`` so nearby states are seen too) in the native vector env, seeded
    ``seed + 10_000 + i``; the ``VecNormalize`` statistics of ``venv`` (if any) are updated with
    them so PPO starts from the same normalisation. Returns ``{"samples", "final_mse"}``.
    """
    import gymnasium as gym
    import torch

    rng = np.random.default_rng(seed + 10_000)
    env = gym.make_vec(env_id, num_envs=num_envs, vectorization_mode="vector_entry_point",
                       **env_kwargs)
    obs_buf, act_buf = [], []
    for ep in range(episodes):
        obs, _ = env.reset(seed=[seed + 10_000 + ep * num_envs + i for i in range(num_envs)])
        steps = 0
        while steps < env.core.max_steps:
            a = teacher(obs)
            obs_buf.append(obs.copy())
            act_buf.append(a)
            noisy = np.clip(a + noise * rng.standard_normal(a.shape), -1, 1).astype(np.float32)
            obs, *_ = env.step(noisy)
            steps += 1
    env.close()
    raw = np.concatenate(obs_buf)
    target = np.concatenate(act_buf)
    from stable_baselines3.common.vec_env import VecNormalize

    if isinstance(venv, VecNormalize):
        venv.obs_rms.update(raw)
        x = venv.normalize_obs(raw)
    else:
        x = raw
    policy = model.policy
    opt = torch.optim.Adam(policy.parameters(), lr=learning_rate)
    xt = torch.as_tensor(x, dtype=torch.float32)
    yt = torch.as_tensor(target, dtype=torch.float32)
    gen = torch.Generator().manual_seed(seed)
    loss = torch.tensor(0.0)
    for _ in range(epochs):
        perm = torch.randperm(len(xt), generator=gen)
        for i in range(0, len(xt), 1024):
            idx = perm[i:i + 1024]
            mean = policy.get_distribution(xt[idx]).distribution.mean
            loss = torch.mean((mean - yt[idx]) ** 2)
            opt.zero_grad()
            loss.backward()
            opt.step()
    return {"samples": int(len(xt)), "final_mse": float(loss.detach())}
