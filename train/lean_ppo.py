"""A lean PPO loop on the native batched vector env: thousands of envs, arrays end to end.

At 1024-16384 envs on two cores, stable-baselines3's PPO is held back by its loop, not by the
env: one info dict per env and step through its ``VecEnv`` adapter, and a generic update
(``docs/results.md``, PPO loop throughput). This loop is the same algorithm (clipped PPO,
Schulman et al. 2017; GAE(lambda); SB3's ``ActorCriticPolicy`` and its optimiser, actions
clipped to the env's box; observations and rewards normalised as SB3's ``VecNormalize`` does,
with SB3's ``RunningMeanStd``), but it reads the native env's batched arrays: rewards,
``terminated``, ``truncated`` and the same-step autoreset's ``final_obs`` (a truncated member's
value is bootstrapped from its last observation). Every random draw comes from the seed.
:class:`LeanPPOModel` is SB3's ``PPO`` trained by this loop: ``algo = "lean_ppo"`` in a
``train fit`` config, with ``PPO``'s run folder, checkpoints and evaluation.

    learner = LeanPPO(gym.make_vec("quadrace/Race-v0", num_envs=4096), LeanPPOConfig(), seed=0)
    history = learner.learn(total_steps=10_000_000)

:attr:`LeanPPO.clock` splits the wall time into ``env``, ``policy`` (rollout forward passes),
``update`` and the rest (``benchmarks/bench_ppo.py --loop lean``).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.running_mean_std import RunningMeanStd
from stable_baselines3.common.vec_env import VecNormalize
from torch import nn

__all__ = ["LeanPPOConfig", "LeanPPO", "LeanPPOModel", "PhaseClock", "gae"]


@dataclass(frozen=True)
class LeanPPOConfig:
    """Hyper-parameters.

    ``n_steps`` steps of every member per rollout; ``epochs`` passes over the rollout per
    update, in minibatches of ``minibatch`` samples (the last one may be smaller); ``net_arch``
    hidden layers of each of the two networks (tanh). The rollout, epoch and minibatch
    defaults are for thousands of envs (a 4096-env rollout of 32 steps is 131,072 samples, 32
    gradient steps per epoch); the rest are SB3's PPO defaults.
    """

    n_steps: int = 32
    epochs: int = 1
    minibatch: int = 4096
    learning_rate: float = 3e-4
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_range: float = 0.2
    ent_coef: float = 0.0
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    net_arch: tuple[int, ...] = (64, 64)
    log_std_init: float = 0.0
    normalize_obs: bool = True
    normalize_reward: bool = True
    clip_obs: float = 10.0
    clip_reward: float = 10.0

    def __post_init__(self):
        for name in ("n_steps", "epochs", "minibatch"):
            v = getattr(self, name)
            least = 2 if name == "minibatch" else 1  # a one-sample batch has no advantage std
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < least:
                raise ValueError(f"LeanPPOConfig.{name} must be an integer >= {least} "
                                 f"(got {v!r})")
        for name in ("learning_rate", "gamma", "gae_lambda", "clip_range", "ent_coef",
                     "vf_coef", "max_grad_norm", "log_std_init", "clip_obs", "clip_reward"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float | np.number) \
                    or not np.isfinite(v):
                raise ValueError(f"LeanPPOConfig.{name} must be a finite number (got {v!r})")
        for name in ("gamma", "gae_lambda"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"LeanPPOConfig.{name} must be in [0, 1] "
                                 f"(got {getattr(self, name)!r})")
        for name in ("learning_rate", "clip_range", "max_grad_norm", "clip_obs", "clip_reward"):
            if not getattr(self, name) > 0:
                raise ValueError(f"LeanPPOConfig.{name} must be > 0 (got {getattr(self, name)!r})")
        for name in ("ent_coef", "vf_coef"):
            if getattr(self, name) < 0:
                raise ValueError(f"LeanPPOConfig.{name} must be >= 0 (got {getattr(self, name)!r})")
        if not self.net_arch or any(int(h) < 1 for h in self.net_arch):
            raise ValueError(f"LeanPPOConfig.net_arch must list hidden sizes >= 1 "
                             f"(got {self.net_arch!r})")


def gae(rewards: np.ndarray, values: np.ndarray, next_values: np.ndarray,
        terminated: np.ndarray, done: np.ndarray, *, gamma: float, lam: float
        ) -> tuple[np.ndarray, np.ndarray]:
    """Generalised advantage estimates and returns, ``(T, N)`` arrays.

    ``next_values[t]`` is the value of the state after step ``t`` (for a member whose episode
    ended there, of its last observation); ``terminated`` zeroes that bootstrap, ``done``
    (terminated or truncated) stops the recursion at the episode's end:
    ``delta_t = r_t + gamma (1 - term_t) V'_t - V_t``,
    ``A_t = delta_t + gamma lam (1 - done_t) A_{t+1}``; returns ``A + V``.
    """
    delta = rewards + gamma * (1.0 - terminated) * next_values - values
    adv = np.zeros_like(delta)
    carry = np.zeros(delta.shape[1:], dtype=delta.dtype)
    for t in range(delta.shape[0] - 1, -1, -1):
        carry = delta[t] + gamma * lam * (1.0 - done[t]) * carry
        adv[t] = carry
    return adv, adv + values


@dataclass
class PhaseClock:
    """Wall time per phase of the loop, seconds (``env``, ``policy``, ``update``, ``other``)."""

    spent: dict[str, float] = field(default_factory=dict)

    def add(self, key: str, t0: float) -> float:
        """Add the time since ``t0`` to ``key``; return now (the next phase's start)."""
        now = time.perf_counter()
        self.spent[key] = self.spent.get(key, 0.0) + now - t0
        return now


class LeanPPO:
    """Clipped PPO on a native batched ``VectorEnv`` (module docstring).

    Args:
        env: a ``gymnasium.vector.VectorEnv`` with same-step autoreset and ``final_obs`` in its
            infos (the QuadRace vector envs), Box observations and actions.
        config: :class:`LeanPPOConfig`.
        seed: seeds the env's reset, torch's generator for the weights and the action noise,
            and the minibatch shuffles.
        policy: an SB3 ``ActorCriticPolicy`` to train (its optimiser too); by default a new
            ``MlpPolicy`` of ``config.net_arch`` (separate tanh networks for the action mean
            and the value, a learnt log std per action), its weights drawn from ``seed``.
    """

    def __init__(self, env, config: LeanPPOConfig | None = None, *, seed: int = 0,
                 policy: ActorCriticPolicy | None = None):
        _check_env(env)
        self.env, self.config, self.seed = env, config or LeanPPOConfig(), int(seed)
        cfg = self.config
        self.num_envs = int(env.num_envs)
        obs_dim = int(np.prod(env.single_observation_space.shape))
        act_space = env.single_action_space
        self.act_low = torch.as_tensor(act_space.low, dtype=torch.float32)
        self.act_high = torch.as_tensor(act_space.high, dtype=torch.float32)
        self.gen = torch.Generator().manual_seed(self.seed)
        self.rng = np.random.default_rng(self.seed)
        if policy is None:
            with torch.random.fork_rng():  # the weights from the seed, not the global RNG
                torch.manual_seed(self.seed)
                policy = ActorCriticPolicy(env.single_observation_space, act_space,
                                           lambda _: cfg.learning_rate,
                                           net_arch=[int(h) for h in cfg.net_arch],
                                           log_std_init=cfg.log_std_init)
        self.policy = policy
        self.opt = policy.optimizer
        for group in self.opt.param_groups:
            group["lr"] = cfg.learning_rate
        #: where the running statistics live (an SB3 ``VecNormalize`` under ``train fit``:
        #: read on every use, so a replaced or frozen normaliser is the one updated and saved)
        self.stats = _OwnStats(obs_dim)
        self.returns = np.zeros(self.num_envs)
        self.episode_returns = np.zeros(self.num_envs)
        self.clock = PhaseClock()
        self.steps = 0
        self._obs: np.ndarray | None = None  # the members' observations now (raw)
        self._x: torch.Tensor | None = None  # and normalised, as counted into obs_rms

    def normalise(self, obs: np.ndarray, *, update: bool = False) -> torch.Tensor:
        """Observations as the networks see them (running mean/std, clipped)."""
        obs = np.asarray(obs, dtype=np.float64)
        obs = obs.reshape(1 if obs.ndim == 1 else obs.shape[0], -1)
        if not self.config.normalize_obs:
            return torch.as_tensor(obs, dtype=torch.float32)
        rms = self.stats.obs_rms
        if update and self.stats.training:
            rms.update(obs)
        z = (obs - rms.mean) / np.sqrt(rms.var + self.stats.epsilon)
        c = self.config.clip_obs
        return torch.as_tensor(np.clip(z, -c, c), dtype=torch.float32)

    def _scale_rewards(self, reward: np.ndarray, done: np.ndarray) -> np.ndarray:
        """Rewards over the running std of the discounted return (as ``VecNormalize``)."""
        if not self.config.normalize_reward:
            return reward
        self.returns = self.returns * self.config.gamma + reward
        rms = self.stats.ret_rms
        if self.stats.training:
            rms.update(self.returns)
        self.returns[done] = 0.0
        c = self.config.clip_reward
        return np.clip(reward / np.sqrt(rms.var + self.stats.epsilon), -c, c)

    def dist(self, x: torch.Tensor) -> torch.distributions.Normal:
        """The policy's Gaussian over actions (before the env's clipping) at normalised ``x``."""
        return self.policy.get_distribution(x).distribution

    def value(self, x: torch.Tensor) -> torch.Tensor:
        """``(B,)`` state values at normalised observations ``x``."""
        return self.policy.predict_values(x)[:, 0]

    @torch.no_grad()
    def act(self, obs: np.ndarray, *, deterministic: bool = True) -> np.ndarray:
        """Actions for raw ``(B, ...)`` observations, clipped to the env's box.

        The mean, or a sample drawn from the learner's seeded generator.
        """
        d = self.dist(self.normalise(obs))
        a = d.mean if deterministic else d.mean + d.stddev * torch.randn(d.mean.shape,
                                                                         generator=self.gen)
        return torch.clamp(a, self.act_low, self.act_high).numpy()

    def rollout(self, on_step: Callable[[LeanPPO, dict], bool] | None = None) -> dict:
        """``n_steps`` steps of every member; the batch for :meth:`update` and episode stats.

        ``on_step(learner, step)`` runs after each env step (:attr:`steps` counted up by the
        members; ``step``: ``new_obs``, ``rewards``, ``dones``, ``infos``, as SB3's callbacks'
        locals); False ends the rollout there: ``None`` is returned, nothing is trained.
        """
        cfg, n = self.config, self.num_envs
        if self._obs is None:
            self._obs, _ = self.env.reset(seed=self.seed)
            self._x = self.normalise(self._obs, update=True)
        shape = (cfg.n_steps, n)
        obs_b, act_b, logp_b = [], [], []
        val_b, next_b = np.zeros(shape), np.zeros(shape)
        rew_b, term_b, done_b = np.zeros(shape), np.zeros(shape), np.zeros(shape)
        finished: list[float] = []
        t = time.perf_counter()
        x = self._x
        with torch.no_grad():
            v = self.value(x).numpy()  # then each step's from the last one's next values
        for k in range(cfg.n_steps):
            with torch.no_grad():
                d = self.dist(x)
                a = d.mean + d.stddev * torch.randn(d.mean.shape, generator=self.gen)
                logp_b.append(d.log_prob(a).sum(-1))
            val_b[k] = v
            obs_b.append(x)
            act_b.append(a)
            t = self.clock.add("policy", t)
            obs, reward, terminated, truncated, info = self.env.step(
                torch.clamp(a, self.act_low, self.act_high).numpy())
            t = self.clock.add("env", t)
            done = terminated | truncated
            reward = np.asarray(reward, dtype=np.float64)
            self.episode_returns += reward
            finished += self.episode_returns[done].tolist()
            self.episode_returns[done] = 0.0
            rew_b[k] = self._scale_rewards(reward, done)
            term_b[k], done_b[k] = terminated, done
            x = self.normalise(obs, update=True)
            with torch.no_grad():
                v = self.value(x).numpy()  # the next step's values, computed once
                nxt = v
                trunc = truncated & ~terminated
                if trunc.any():  # the time limit: bootstrap from the member's last observation
                    nxt = v.copy()
                    nxt[trunc] = self.value(self.normalise(info["final_obs"][trunc])).numpy()
            next_b[k] = nxt
            t = self.clock.add("policy", t)
            self._obs, self._x = obs, x
            self.steps += n
            if on_step is not None and not on_step(self, {"new_obs": obs, "rewards": reward,
                                                          "dones": done, "infos": info}):
                return None
            t = time.perf_counter()
        adv, ret = gae(rew_b, val_b, next_b, term_b, done_b, gamma=cfg.gamma,
                       lam=cfg.gae_lambda)
        self.clock.add("other", t)
        return {"obs": torch.cat(obs_b), "actions": torch.cat(act_b),
                "logp": torch.cat(logp_b), "advantages": torch.as_tensor(adv.ravel(),
                                                                         dtype=torch.float32),
                "returns": torch.as_tensor(ret.ravel(), dtype=torch.float32),
                "episode_returns": finished}

    def update(self, batch: dict) -> dict:
        """``epochs`` passes of clipped-PPO minibatch steps over ``batch``; the mean losses."""
        cfg = self.config
        t = time.perf_counter()
        size = batch["obs"].shape[0]
        mb = min(cfg.minibatch, size)
        stats = {"policy_loss": [], "value_loss": [], "entropy": [], "clip_fraction": [],
                 "approx_kl": []}
        for _ in range(cfg.epochs):
            order = torch.as_tensor(self.rng.permutation(size))
            for start in range(0, size, mb):
                idx = order[start:start + mb]
                if idx.numel() < 2:  # a last minibatch of one sample has no advantage std
                    continue
                obs, act = batch["obs"][idx], batch["actions"][idx]
                adv = batch["advantages"][idx]
                adv = (adv - adv.mean()) / (adv.std() + 1e-8)
                d = self.dist(obs)
                logp = d.log_prob(act).sum(-1)
                ratio = torch.exp(logp - batch["logp"][idx])
                pg = -torch.min(adv * ratio, adv * torch.clamp(ratio, 1 - cfg.clip_range,
                                                               1 + cfg.clip_range)).mean()
                v_loss = ((self.value(obs) - batch["returns"][idx]) ** 2).mean()
                entropy = d.entropy().sum(-1).mean()
                loss = pg + cfg.vf_coef * v_loss - cfg.ent_coef * entropy
                self.opt.zero_grad(set_to_none=True)
                loss.backward()
                nn.utils.clip_grad_norm_(self.policy.parameters(), cfg.max_grad_norm)
                self.opt.step()
                with torch.no_grad():
                    log_ratio = logp - batch["logp"][idx]
                    stats["approx_kl"].append(float(((ratio - 1) - log_ratio).mean()))
                    stats["clip_fraction"].append(
                        float(((ratio - 1).abs() > cfg.clip_range).float().mean()))
                stats["policy_loss"].append(pg.item())
                stats["value_loss"].append(v_loss.item())
                stats["entropy"].append(entropy.item())
        self.clock.add("update", t)
        return {k: float(np.mean(v)) for k, v in stats.items()}

    def learn(self, total_steps: int,
              on_iteration: Callable[[LeanPPO, dict], None] | None = None,
              on_step: Callable[[LeanPPO, dict], bool] | None = None,
              on_rollout: Callable[[str], None] | None = None) -> list[dict]:
        """Rollouts and updates until ``total_steps`` env steps; one history row per iteration.

        ``on_iteration(learner, row)`` runs after each update (progress, logs); ``on_step`` as
        in :meth:`rollout` (a False stops the training); ``on_rollout("start" | "end")``
        around each rollout.
        """
        if isinstance(total_steps, bool) or not isinstance(total_steps, int) or total_steps < 1:
            raise ValueError(f"total_steps must be an integer >= 1 (got {total_steps!r})")
        history = []
        t0 = time.perf_counter()
        target = self.steps + total_steps
        while self.steps < target:
            if on_rollout is not None:
                on_rollout("start")
            batch = self.rollout(on_step)
            if batch is None:
                break
            if on_rollout is not None:
                on_rollout("end")
            ended = batch["episode_returns"]
            row = {"steps": self.steps, "episodes": len(ended),
                   "episode_return": float(np.mean(ended)) if ended else None,
                   **self.update(batch),
                   "wall_s": time.perf_counter() - t0}
            history.append(row)
            if on_iteration is not None:
                on_iteration(self, row)
        return history

    def state(self) -> dict:
        """What a later :meth:`load_state` needs to go on (``torch.save``-able).

        Weights, optimiser, normalisers, generators and counters; it loads with
        ``torch.load(..., weights_only=True)``. The env's own state is not in it: a resumed
        learner starts its next rollout from a fresh reset of the env seeded ``seed + steps``.
        """
        def rms(r: RunningMeanStd) -> dict:
            return {"mean": torch.as_tensor(r.mean), "var": torch.as_tensor(r.var),
                    "count": float(r.count)}

        return {"policy": self.policy.state_dict(), "opt": self.opt.state_dict(),
                "obs_rms": rms(self.stats.obs_rms), "ret_rms": rms(self.stats.ret_rms),
                "returns": torch.as_tensor(self.returns), "gen": self.gen.get_state(),
                "rng": self.rng.bit_generator.state, "steps": self.steps,
                "config": asdict(self.config)}

    def load_state(self, state: dict) -> None:
        """Go on from :meth:`state` (same config; the env is reset at the next rollout)."""
        if state["config"] != asdict(self.config):
            raise ValueError("load_state: the saved LeanPPOConfig differs from this learner's; "
                             "make the learner with the saved config")
        self.policy.load_state_dict(state["policy"])
        self.opt.load_state_dict(state["opt"])
        for r, saved in ((self.stats.obs_rms, state["obs_rms"]),
                         (self.stats.ret_rms, state["ret_rms"])):
            r.mean, r.var = saved["mean"].numpy().copy(), saved["var"].numpy().copy()
            r.count = saved["count"]
        self.gen.set_state(state["gen"])
        self.rng.bit_generator.state = state["rng"]
        self.steps = int(state["steps"])
        self.returns = state["returns"].numpy().copy()
        self.episode_returns = np.zeros(self.num_envs)
        self._obs, _ = self.env.reset(seed=self.seed + self.steps)
        self._x = self.normalise(self._obs, update=True)

    def reseed(self, seed: int) -> None:
        """Draw on from ``seed``: generators, minibatch order, the env's next reset.

        A resumed run seeded ``seed + steps`` does not replay its first segment's randomness.
        """
        self.gen.manual_seed(int(seed))
        self.rng = np.random.default_rng(int(seed))
        self.seed = int(seed)
        self._obs = None


def _check_env(env) -> None:
    """``ValueError`` unless ``env`` is a vector env with same-step autoreset and Box spaces."""
    import gymnasium as gym

    if not isinstance(env, gym.vector.VectorEnv):
        raise ValueError(f"LeanPPO needs a gymnasium.vector.VectorEnv (got {type(env).__name__});"
                         " make one with gym.make_vec(..., vectorization_mode="
                         "'vector_entry_point')")
    mode = env.metadata.get("autoreset_mode")
    if mode != gym.vector.AutoresetMode.SAME_STEP:
        raise ValueError(f"LeanPPO needs same-step autoreset (the last observation in "
                         f"infos['final_obs']); {type(env).__name__} has autoreset_mode={mode!r}")
    for name in ("single_observation_space", "single_action_space"):
        if not isinstance(getattr(env, name), gym.spaces.Box):
            raise ValueError(f"LeanPPO needs Box spaces; {name} is "
                             f"{type(getattr(env, name)).__name__}")


class _OwnStats:
    """The loop's own running statistics (no ``VecNormalize``)."""

    training, epsilon = True, 1e-8

    def __init__(self, obs_dim: int):
        self.obs_rms = RunningMeanStd(shape=(obs_dim,))
        self.ret_rms = RunningMeanStd(shape=())


class _VecNormStats:
    """A ``VecNormalize``'s statistics, ``training`` flag and epsilon, read on every use."""

    def __init__(self, vecnorm: VecNormalize):
        self.vecnorm = vecnorm

    @property
    def obs_rms(self) -> RunningMeanStd:
        return self.vecnorm.obs_rms

    @property
    def ret_rms(self) -> RunningMeanStd:
        return self.vecnorm.ret_rms

    @property
    def training(self) -> bool:
        return bool(self.vecnorm.training)

    @property
    def epsilon(self) -> float:
        return float(self.vecnorm.epsilon)


class LeanPPOModel(PPO):
    """SB3's ``PPO`` whose :meth:`learn` runs :class:`LeanPPO` (``algo = "lean_ppo"``).

    Built, saved, loaded and evaluated as ``PPO`` is, so ``train fit``'s run folder,
    checkpoints, held-out evaluations and ``train evaluate`` are the same. The rollouts step
    the native batched env under its SB3 adapter (found through the wrappers), with its
    ``VecNormalize`` statistics. Callbacks run as in ``PPO.learn``: ``on_step`` after every env
    step of the batch (``num_timesteps`` counted up by the envs), the rollout and training
    hooks, the logger (the update's losses as ``train/*``, TensorBoard and the progress bar
    where asked; the steps' ``new_obs``, ``rewards``, ``dones`` and ``infos`` as the callbacks'
    locals, but no ``ep_info_buffer`` and no ``rollout_buffer``). Of PPO's kwargs it supports
    ``n_steps``, ``batch_size``, ``n_epochs``, ``gamma``, ``gae_lambda``, ``ent_coef``,
    ``vf_coef``, ``max_grad_norm``, ``policy_kwargs`` and constant ``learning_rate`` and
    ``clip_range``; the others must keep their defaults (:data:`UNSUPPORTED`), and ``seed``
    must be given.
    """

    #: PPO kwargs the lean loop does not implement, and the default each must keep
    UNSUPPORTED = {"use_sde": False, "clip_range_vf": None, "target_kl": None,
                   "normalize_advantage": True, "sde_sample_freq": -1}
    #: the loop's field names as PPO's kwargs, for error messages
    _PPO_NAMES = {"epochs": "n_epochs", "minibatch": "batch_size"}

    def _setup_model(self) -> None:
        for name, default in self.UNSUPPORTED.items():
            if getattr(self, name) != default:
                raise ValueError(f"lean_ppo does not implement {name}={getattr(self, name)!r}; "
                                 f"leave it at {default!r} or use algo='ppo'")
        for name in ("learning_rate", "clip_range"):  # a loaded model holds constant schedules
            v = getattr(self, name)
            if callable(v) and len({float(v(f)) for f in (0.0, 0.5, 1.0)}) > 1:
                raise ValueError(f"lean_ppo takes a constant {name} (got a schedule that "
                                 "changes); give a number or use algo='ppo'")
        if self.seed is None:
            raise ValueError("lean_ppo needs a seed (every draw comes from it); pass seed=")
        super()._setup_model()
        self.rollout_buffer = None  # the loop keeps its own arrays: free SB3's (never saved)
        try:
            LeanPPOConfig(**self._hyper())  # a bad value fails here, as PPO's own checks do
        except ValueError as exc:
            msg = str(exc)
            for field_name, ppo_name in self._PPO_NAMES.items():
                msg = msg.replace(f"LeanPPOConfig.{field_name} ", f"{ppo_name} ")
            raise ValueError(msg.replace("LeanPPOConfig.", "")) from None

    def _hyper(self) -> dict:
        """The loop's hyper-parameters from PPO's."""
        return {"n_steps": self.n_steps, "epochs": self.n_epochs, "minibatch": self.batch_size,
                "learning_rate": float(self.lr_schedule(1.0)), "gamma": self.gamma,
                "gae_lambda": self.gae_lambda, "clip_range": float(self.clip_range(1.0)),
                "ent_coef": self.ent_coef, "vf_coef": self.vf_coef,
                "max_grad_norm": self.max_grad_norm}

    def set_env(self, env, force_reset: bool = True) -> None:
        """As ``PPO.set_env``; the loop is made afresh on the new env at the next learn."""
        super().set_env(env, force_reset=force_reset)
        self._lean_loop = None

    def learn(self, total_timesteps: int, callback=None, log_interval: int = 1,
              tb_log_name: str = "LeanPPO", reset_num_timesteps: bool = True,
              progress_bar: bool = False):
        """Train for ``total_timesteps`` env steps (more, without ``reset_num_timesteps``)."""
        total, callback = self._setup_learn(total_timesteps, callback, reset_num_timesteps,
                                            tb_log_name, progress_bar)
        learner = self._lean()
        learner.steps = self.num_timesteps
        callback.on_training_start(locals(), globals())
        self.policy.set_training_mode(True)

        def on_step(lean: LeanPPO, step: dict) -> bool:
            self.num_timesteps = lean.steps
            callback.update_locals(step)
            return bool(callback.on_step())

        def on_rollout(when: str) -> None:
            if when == "start":
                callback.on_rollout_start()
            else:
                callback.on_rollout_end()

        def on_iteration(lean: LeanPPO, row: dict) -> None:
            self._n_updates += self.n_epochs
            for key in ("policy_loss", "value_loss", "entropy", "clip_fraction", "approx_kl"):
                self.logger.record(f"train/{key}", row[key])
            if row["episode_return"] is not None:
                self.logger.record("rollout/ep_rew_mean", row["episode_return"])
            self.logger.record("train/n_updates", self._n_updates)
            self.logger.dump(step=self.num_timesteps)

        learner.learn(max(0, total - self.num_timesteps), on_iteration, on_step, on_rollout)
        callback.on_training_end()
        return self

    def _lean(self) -> LeanPPO:
        """The loop over this model's policy and env, made on the first :meth:`learn`."""
        if getattr(self, "_lean_loop", None) is not None:
            return self._lean_loop
        vecnorm, inner = None, self.env
        while hasattr(inner, "venv"):  # VecNormalize -> VecMonitor -> the adapter -> native
            if isinstance(inner, VecNormalize):
                vecnorm = inner
            inner = inner.venv
        cfg = LeanPPOConfig(
            **self._hyper(), normalize_obs=bool(vecnorm is not None and vecnorm.norm_obs),
            normalize_reward=bool(vecnorm is not None and vecnorm.norm_reward),
            clip_obs=10.0 if vecnorm is None else float(vecnorm.clip_obs),
            clip_reward=10.0 if vecnorm is None else float(vecnorm.clip_reward))
        learner = LeanPPO(inner, cfg, seed=self.seed, policy=self.policy)
        if vecnorm is not None:
            learner.stats = _VecNormStats(vecnorm)
        if self.num_timesteps:  # a resumed run draws on, not again from its start
            learner.reseed(self.seed + self.num_timesteps)
        self._lean_loop = learner
        return learner

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_lean_loop"]


class _Stop(Exception):
    """A callback's ``on_step`` returned False."""
