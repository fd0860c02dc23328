"""The lean PPO loop: GAE's closed forms, seeded runs, an update that fits its batch."""

import gymnasium as gym
import numpy as np
import pytest
import torch

import quadrace_env  # noqa: F401  (registers the envs)
from train.lean_ppo import LeanPPO, LeanPPOConfig, gae

RNG = np.random.default_rng(0)
T, N = 6, 3
R, V = RNG.normal(size=(T, N)), RNG.normal(size=(T, N))
V1 = np.concatenate([V[1:], RNG.normal(size=(1, N))])  # the value of the state after step t
ZERO = np.zeros((T, N))


def test_gae_with_lambda_zero_is_the_td_residual():
    adv, ret = gae(R, V, V1, ZERO, ZERO, gamma=0.9, lam=0.0)
    np.testing.assert_allclose(adv, R + 0.9 * V1 - V)
    np.testing.assert_allclose(ret, adv + V)


def test_gae_with_lambda_one_is_the_discounted_return_less_the_value():
    # no episode ends: the return from t is sum_k g^k r_{t+k} + g^(T-t) V(s_T)
    g = 0.9
    adv, ret = gae(R, V, V1, ZERO, ZERO, gamma=g, lam=1.0)
    for t in range(T):
        mc = sum(g ** (k - t) * R[k] for k in range(t, T)) + g ** (T - t) * V1[-1]
        np.testing.assert_allclose(ret[t], mc)
        np.testing.assert_allclose(adv[t], mc - V[t])


def test_gae_stops_at_an_episode_end_and_bootstraps_only_a_truncation():
    g = 0.9
    done = ZERO.copy()
    done[2] = 1.0  # every member's episode ends at step 2
    term = ZERO.copy()
    term[2, 0] = 1.0  # member 0 crashed there; members 1 and 2 hit the time limit
    v1 = V1.copy()
    v1[2] = RNG.normal(size=N)  # the value of each member's last observation, not of step 3's
    adv, ret = gae(R, V, v1, term, done, gamma=g, lam=1.0)
    # step 2's return: its reward, plus the last observation's value unless terminated
    np.testing.assert_allclose(ret[2], R[2] + g * v1[2] * (1.0 - term[2]))
    # the next episode (steps 3..5) does not leak into step 2
    np.testing.assert_allclose(ret[1], R[1] + g * ret[2])


@pytest.mark.parametrize("bad,field", [({"n_steps": 0}, "n_steps"), ({"gamma": 1.5}, "gamma"),
                                       ({"minibatch": 2.5}, "minibatch"),
                                       ({"net_arch": ()}, "net_arch")])
def test_config_errors_name_the_field(bad, field):
    with pytest.raises(ValueError, match=field):
        LeanPPOConfig(**bad)


def _learner(seed: int, **cfg) -> LeanPPO:
    env = gym.make_vec("quadrace/Race-v0", num_envs=8, vectorization_mode="vector_entry_point",
                       episode_seconds=0.5)
    return LeanPPO(env, LeanPPOConfig(n_steps=8, minibatch=32, net_arch=(16, 16), **cfg),
                   seed=seed)


def test_a_seed_is_one_run_and_the_global_rng_is_left_alone():
    torch.manual_seed(123)
    before = torch.rand(1)
    torch.manual_seed(123)
    runs = []
    for seed in (0, 0, 1):
        learner = _learner(seed)
        history = [{k: v for k, v in row.items() if k != "wall_s"} for row in learner.learn(512)]
        runs.append((torch.cat([p.detach().ravel() for p in learner.policy.parameters()]),
                     history))
        learner.env.close()
    assert torch.equal(torch.rand(1), before)  # the weights and noise use their own generator
    assert torch.equal(runs[0][0], runs[1][0]) and runs[0][1] == runs[1][1]
    assert not torch.equal(runs[0][0], runs[2][0])
    assert runs[0][1][-1]["steps"] == 512  # 8 iterations of 8 steps of 8 members
    assert sum(row["episodes"] for row in runs[0][1]) >= 8  # 0.5 s episodes end in 64 steps


def test_updates_fit_the_value_of_their_batch():
    learner = _learner(0, epochs=1, learning_rate=3e-3)
    batch = learner.rollout()
    losses = [learner.update(batch)["value_loss"] for _ in range(30)]
    learner.env.close()
    assert losses[-1] < 0.5 * losses[0]


class _OneStep(gym.vector.VectorEnv):
    """Episodes of one step: the bandit (observation 0, reward ``-(a - 0.5)^2``, terminated),
    or with ``truncate`` a time limit: half the members start at observation 0 (reward 0),
    half at 1 (reward 1), and every episode is cut off with the last observation 1."""

    metadata = {"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP}

    def __init__(self, num_envs: int, *, truncate: bool):
        self.num_envs, self.truncate = num_envs, truncate
        self.single_observation_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.single_action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space,
                                                              num_envs)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, num_envs)

    def _start(self) -> np.ndarray:
        start = np.zeros((self.num_envs, 1), np.float32)
        if self.truncate:
            start[self.num_envs // 2:] = 1.0
        return start

    def reset(self, *, seed=None, options=None):
        return self._start(), {}

    def step(self, actions):
        obs, end = self._start(), np.ones(self.num_envs, dtype=bool)
        if self.truncate:
            info = {"final_obs": np.ones_like(obs), "_final_obs": end}
            return obs, obs[:, 0].astype(float), ~end, end, info
        info = {"final_obs": obs, "_final_obs": end}
        return obs, -(actions[:, 0] - 0.5) ** 2, end, ~end, info


def _toy(truncate: bool, **cfg) -> LeanPPO:
    return LeanPPO(_OneStep(64, truncate=truncate),
                   LeanPPOConfig(n_steps=4, minibatch=64, epochs=4, net_arch=(8,),
                                 normalize_obs=False, normalize_reward=False, **cfg), seed=0)


def test_the_policy_moves_toward_the_reward():
    learner = _toy(False, learning_rate=3e-2, gamma=0.0)
    assert abs(float(learner.act(np.zeros((1, 1)))[0, 0])) < 0.1  # starts near 0
    learner.learn(64 * 4 * 60)
    assert float(learner.act(np.zeros((1, 1)))[0, 0]) == pytest.approx(0.5, abs=0.1)


def test_a_time_limit_bootstraps_from_the_last_observation():
    # V(1) = 1 + gamma V(1) = 2 and V(0) = 0 + gamma V(1) = 1 at gamma = 0.5, because every cut
    # episode bootstraps from its last observation (1); from the reset observation instead,
    # V(0) would be 0, and taking the time limit for a terminal state would give V(1) = 1
    learner = _toy(True, learning_rate=1e-2, gamma=0.5, gae_lambda=1.0)
    learner.learn(64 * 4 * 150)
    with torch.no_grad():
        values = learner.value(torch.tensor([[0.0], [1.0]])).numpy()
    np.testing.assert_allclose(values, [1.0, 2.0], atol=0.15)


def test_state_round_trips_and_loads_with_weights_only(tmp_path):
    a = _toy(False, learning_rate=3e-2, gamma=0.0)
    a.learn(64 * 4 * 3)
    torch.save(a.state(), tmp_path / "s.pt")
    b = _toy(False, learning_rate=3e-2, gamma=0.0)
    b.load_state(torch.load(tmp_path / "s.pt", weights_only=True))
    assert b.steps == a.steps
    for x, y in zip(a.policy.parameters(), b.policy.parameters(), strict=True):
        assert torch.equal(x, y)
    a.learn(64 * 4)
    b.learn(64 * 4)  # the same generators and optimiser: the same next update
    for x, y in zip(a.policy.parameters(), b.policy.parameters(), strict=True):
        assert torch.equal(x, y)
    with pytest.raises(ValueError, match="config"):
        _toy(False, gamma=0.3).load_state(a.state())


def test_train_fit_runs_the_lean_loop_into_an_sb3_run_folder(tmp_path):
    """algo = "lean_ppo": fit's folder, checkpoints, evaluations, resume and load_run as PPO's."""
    from train.config import load_config
    from train.episodes import SB3Policy, run_episodes
    from train.fit import fit, load_run
    from train.lean_ppo import LeanPPOModel

    cfg = load_config("smoke").with_overrides(algo="lean_ppo", timesteps=2048,
                                              algo_kwargs={"n_steps": 128, "batch_size": 128})
    run = tmp_path / "lean"
    first = fit(cfg.with_overrides(timesteps=1024), run, progress_bar=False)
    assert first["num_timesteps"] == 1024
    for name in ("final/model.zip", "final/vecnormalize.pkl", "best/model.zip",
                 "checkpoints/latest.json", "metrics.json"):
        assert (run / name).is_file(), name
    result = fit(cfg, run, resume=True, progress_bar=False)
    assert result["num_timesteps"] == 2048
    # each fit: an evaluation at the interval, one at its end
    assert [r["timesteps"] for r in result["learning_curve"]] == [1024, 1024, 2048, 2048]
    loaded_cfg, model, vn = load_run(run, which="final")
    assert isinstance(model, LeanPPOModel) and loaded_cfg.algo == "lean_ppo"
    assert vn is not None and vn.obs_rms.count > 2048  # the loop's statistics were saved
    out = run_episodes(SB3Policy(model, vn), cfg.env, dict(cfg.env_kwargs), [1000])
    assert np.isfinite(out["rms_pos_error"]).all()


def test_a_bad_lean_value_is_refused_before_the_run_folder_is_made(tmp_path):
    from train.config import ConfigError, load_config
    from train.fit import fit

    cfg = load_config("smoke").with_overrides(algo="lean_ppo", algo_kwargs={"n_epochs": 0})
    with pytest.raises(ConfigError, match="epochs"):
        fit(cfg, tmp_path / "run", progress_bar=False)
    assert not (tmp_path / "run").exists()


def test_the_model_keeps_sb3s_callback_contract_and_refuses_what_it_does_not_implement():
    from stable_baselines3.common.callbacks import BaseCallback

    from quadrace_env.envs.sb3 import make_sb3_vec_env
    from train.lean_ppo import LeanPPOModel

    class StopAt(BaseCallback):
        def __init__(self):
            super().__init__()
            self.started = self.ended = False

        def _on_training_start(self):
            self.started = True

        def _on_training_end(self):
            self.ended = True

        def _on_step(self):
            return self.num_timesteps < 40  # 4 envs: the 10th env step stops it

    venv = make_sb3_vec_env("quadrace/Race-v0", num_envs=4, seed=0, episode_seconds=0.5)
    model = LeanPPOModel("MlpPolicy", venv, n_steps=16, batch_size=32, seed=0, device="cpu",
                         policy_kwargs={"net_arch": [8]})
    cb = StopAt()
    model.learn(1000, callback=[cb])
    assert cb.started and cb.ended and cb.n_calls == 10 and model.num_timesteps == 40
    for bad, name in (({"use_sde": True}, "use_sde"), ({"target_kl": 0.01}, "target_kl"),
                      ({"learning_rate": lambda f: 1e-3 * f}, "learning_rate"),
                      ({"n_epochs": 0}, "n_epochs"), ({"seed": None}, "seed")):
        kw = {"n_steps": 16, "batch_size": 32, "seed": 0, **bad}
        with pytest.raises(ValueError, match=name):
            LeanPPOModel("MlpPolicy", venv, device="cpu", **kw)
    venv.close()
    with pytest.raises(ValueError, match="same-step autoreset"):
        LeanPPO(gym.make_vec("CartPole-v1", num_envs=2, vectorization_mode="sync"))


def test_an_update_is_sb3_ppos_update():
    """One epoch, one minibatch of the same samples: the same weights as PPO.train() gives."""
    import copy

    from stable_baselines3 import PPO
    from stable_baselines3.common.logger import configure

    from quadrace_env.envs.sb3 import make_sb3_vec_env

    n_env, n_steps = 4, 8
    venv = make_sb3_vec_env("quadrace/Race-v0", num_envs=n_env, seed=0)
    model = PPO("MlpPolicy", venv, n_steps=n_steps, batch_size=n_env * n_steps, n_epochs=1,
                seed=0, device="cpu", ent_coef=0.01, policy_kwargs={"net_arch": [16]})
    model.set_logger(configure(None, []))
    # plain SGD, so every term of the loss shows in the step (Adam's first step is its sign)
    model.policy.optimizer = torch.optim.SGD(model.policy.parameters(), lr=model.learning_rate)
    twin = copy.deepcopy(model.policy)  # the same weights and optimiser, for the lean loop
    before = [p.detach().clone() for p in model.policy.parameters()]
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(n_steps, n_env, venv.observation_space.shape[0])).astype(np.float32)
    act = rng.uniform(-1, 1, (n_steps, n_env, 4)).astype(np.float32)
    adv = rng.normal(size=(n_steps, n_env)).astype(np.float32)
    ret = rng.normal(size=(n_steps, n_env)).astype(np.float32)
    with torch.no_grad():
        logp = torch.stack([model.policy.get_distribution(torch.as_tensor(o)).log_prob(
            torch.as_tensor(a)) for o, a in zip(obs, act, strict=True)])
    buf = model.rollout_buffer
    buf.reset()
    for k in range(n_steps):
        buf.add(obs[k], act[k], np.zeros(n_env), np.zeros(n_env), torch.zeros(n_env), logp[k])
    buf.advantages[:], buf.returns[:] = adv, ret
    model.train()
    lean = LeanPPO(gym.make_vec("quadrace/Race-v0", num_envs=n_env,
                                vectorization_mode="vector_entry_point"),
                   LeanPPOConfig(n_steps=n_steps, minibatch=n_env * n_steps, epochs=1,
                                 ent_coef=0.01), seed=0, policy=twin)
    flat = {"obs": torch.as_tensor(obs.reshape(-1, obs.shape[-1])),
            "actions": torch.as_tensor(act.reshape(-1, 4)), "logp": logp.reshape(-1),
            "advantages": torch.as_tensor(adv.ravel()), "returns": torch.as_tensor(ret.ravel())}
    lean.update(flat)
    for a, b in zip(model.policy.parameters(), twin.parameters(), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    # the two compared are updated policies, not two initial ones
    assert any(not torch.equal(a, b) for a, b in zip(model.policy.parameters(), before,
                                                     strict=True))
    venv.close()
    lean.env.close()


@pytest.mark.parametrize("bad", [{"ent_coef": "auto"}, {"vf_coef": "0.5"},
                                 {"max_grad_norm": -1.0}, {"clip_range": float("inf")}])
def test_a_lean_value_of_the_wrong_kind_is_refused_by_name(bad):
    (name,) = bad
    with pytest.raises(ValueError, match=name):
        LeanPPOConfig(**bad)


def test_a_resume_with_other_hyper_parameters_is_refused(tmp_path):
    from train.config import load_config
    from train.fit import RunError, fit

    cfg = load_config("smoke").with_overrides(algo="lean_ppo", timesteps=1024,
                                              algo_kwargs={"n_steps": 128, "batch_size": 128})
    run = tmp_path / "run"
    fit(cfg, run, progress_bar=False)
    before = (run / "config.json").read_text()
    for changed in ({"algo_kwargs": {"learning_rate": 1e-2}}, {"seed": 7}):
        with pytest.raises(RunError, match=next(iter(changed))):
            fit(cfg.with_overrides(timesteps=2048, **changed), run, resume=True,
                progress_bar=False)
    assert (run / "config.json").read_text() == before  # the run's record is kept
