"""Experiment configuration: one TOML file per experiment, loaded into a frozen dataclass.

A config names the environment, the algorithm, its hyperparameters and the environment kwargs::

    env = "quadrace/Track-v0"
    algo = "ppo"                  # ppo | sac | lean_ppo (PPO on the lean loop, train.lean_ppo)
    timesteps = 2_000_000
    seed = 0
    num_envs = 32
    normalize_obs = true          # VecNormalize observation statistics
    normalize_reward = true
    checkpoint_every = 100_000    # env steps between atomic checkpoints
    eval_every = 100_000          # env steps between held-out evaluations
    eval_seeds = [1000, 1008]     # held-out episode seeds: range(1000, 1008)
    init_from = "runs/earlier"    # optional, not with [teacher]: start from that run's best
                                  # model (weights, log std, normaliser statistics; a new
                                  # optimiser); same env, algorithm family, action mode and
                                  # network (train.fit.check_init_from), e.g. a course curriculum

    [env_kwargs]                  # passed to gym.make_vec(env, ...)
    course = "thesis-8.1"

    [eval_env_kwargs]             # merged over env_kwargs for held-out evaluation and
    random_start = 0.0            # `train evaluate` (e.g. drop a training-only reset aid)

    [algo_kwargs]                 # passed to the SB3 algorithm
    n_steps = 256
    policy_kwargs = { net_arch = [64, 64] }

    [curriculum]                  # optional (Race-v0): gate openings widened to opening_from m,
    opening_from = 1.0            # narrowed linearly to opening_to m (0: the gates' own) by
    opening_to = 0.35             # env step until_step, then the gates' own
    until_step = 7_000_000
    funnel_at_step = 30_000_000   # optional, all three (with the opening keys): from this env
    funnel_distance = 8.0         # step on, the approach funnel (Race-v0's approach_distance,
    funnel_radius = 3.0           # approach_radius) is this long, with this mouth; held-out
                                  # evaluations keep [env_kwargs]' funnel

    [teacher]                     # optional: behaviour-clone a teacher before RL (train.teacher)
    kind = "headroom_gain"        # headroom_gain (Track-v0) | planner_path (Race-v0, ctbr)
                                  # | planner_leso (Race-v0, rotor_thrusts)
    episodes = 2                  # rounds of num_envs episodes per data round
    epochs = 20                   # passes per fit; or a list, entry r for round r (the last
                                  # entry for later rounds), e.g. [30, 10]
    batch_size = 1024             # minibatch of the fit
    max_samples = 600_000         # optional: fit on the newest states only (default: all)
    dagger_rounds = 0             # then rounds flown by the policy, labelled by the teacher
    dagger_mix = 0.0              # teacher's share of the action in DAgger round r: mix ** r

Unknown keys and bad values raise :class:`ConfigError` naming the file and the field;
:func:`check_kwargs` checks the keys of ``[env_kwargs]``, ``[eval_env_kwargs]`` and
``[algo_kwargs]`` against the environment and the algorithm (before a run folder is made).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

__all__ = ["TrainConfig", "ConfigError", "load_config", "check_kwargs", "ALGOS", "CONFIG_DIR",
           "algo_class"]

ALGOS = ("ppo", "sac", "lean_ppo")


def algo_class(name: str) -> type:
    """The stable-baselines3 class of a config's ``algo``.

    ``PPO``, ``SAC``, or for ``lean_ppo`` :class:`train.lean_ppo.LeanPPOModel` (SB3's PPO
    trained by the lean loop).
    """
    from stable_baselines3 import PPO, SAC

    if name == "lean_ppo":
        from train.lean_ppo import LeanPPOModel

        return LeanPPOModel
    if name not in ("ppo", "sac"):
        raise ValueError(f"algo={name!r} is not valid; allowed: {', '.join(ALGOS)}")
    return {"ppo": PPO, "sac": SAC}[name]


CONFIG_DIR = Path(__file__).parent / "configs"
#: the algorithm's constructor arguments that :func:`train.fit.fit` sets itself
FIT_SETS = ("policy", "env", "seed", "device", "tensorboard_log", "verbose", "_init_setup_model")
#: the curriculum's optional approach-funnel step: from env step funnel_at_step on, Race-v0's
#: approach funnel is funnel_distance m long with a funnel_radius m mouth
FUNNEL_KEYS = ("funnel_at_step", "funnel_distance", "funnel_radius")


def is_int(v: Any) -> bool:
    """Whether ``v`` is a TOML integer (a Python ``int``, not a bool)."""
    return isinstance(v, int) and not isinstance(v, bool)


def is_number(v: Any) -> bool:
    """Whether ``v`` is a finite TOML number (``int`` or ``float``, not a bool)."""
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _count(v: Any) -> bool:
    return is_int(v) and v >= 1


#: PPO arguments that must be plain numbers (SAC's ent_coef may be "auto")
PPO_NUMBERS = ("ent_coef", "vf_coef", "max_grad_norm", "gamma", "gae_lambda")


class ConfigError(ValueError):
    """A malformed experiment config (the message names the file and field)."""


@dataclass(frozen=True)
class TrainConfig:
    """A resolved experiment (fields as in the module docstring)."""

    env: str
    algo: str = "ppo"
    timesteps: int = 100_000
    seed: int = 0
    num_envs: int = 8
    normalize_obs: bool = True
    normalize_reward: bool = True
    checkpoint_every: int = 50_000
    eval_every: int = 50_000
    eval_seeds: tuple[int, int] = (1000, 1008)
    env_kwargs: dict = field(default_factory=dict)
    eval_env_kwargs: dict = field(default_factory=dict)
    algo_kwargs: dict = field(default_factory=dict)
    teacher: dict = field(default_factory=dict)
    curriculum: dict = field(default_factory=dict)
    init_from: str | None = None
    name: str = "experiment"

    def __post_init__(self) -> None:
        if self.algo not in ALGOS:
            raise ConfigError(f"algo={self.algo!r} is not valid; allowed: {', '.join(ALGOS)}")
        for key in ("timesteps", "num_envs", "checkpoint_every", "eval_every"):
            v = getattr(self, key)
            if not _count(v):
                raise ConfigError(f"{key} must be an integer >= 1 (got {v!r})")
        if self.curriculum:
            keys = {"opening_from", "opening_to", "until_step"}
            given = set(self.curriculum)
            if not (given == keys or given == keys | set(FUNNEL_KEYS)):
                raise ConfigError(f"curriculum needs exactly {sorted(keys)}, optionally with "
                                  f"all of {list(FUNNEL_KEYS)} (got {sorted(given)})")
            a, b, n = (self.curriculum[k] for k in ("opening_from", "opening_to", "until_step"))
            if not (is_number(a) and is_number(b) and a > 0 and b >= 0 and _count(n)):
                raise ConfigError("curriculum: opening_from > 0 m, opening_to >= 0 m and "
                                  f"until_step an integer >= 1 (got {dict(self.curriculum)})")
            if FUNNEL_KEYS[0] in given:
                at, d, r = (self.curriculum[k] for k in FUNNEL_KEYS)
                for key, ok, rule in (("funnel_at_step", _count(at), "an integer >= 1"),
                                      ("funnel_distance", is_number(d) and d >= 0, ">= 0 m"),
                                      ("funnel_radius", is_number(r) and r > 0, "> 0 m")):
                    if not ok:
                        raise ConfigError(f"curriculum: {key} must be {rule} (got "
                                          f"{self.curriculum[key]!r})")
        if self.init_from is not None:
            if not isinstance(self.init_from, str) or not self.init_from.strip():
                raise ConfigError(f"init_from must be a run folder's path (got "
                                  f"{self.init_from!r})")
            if self.teacher:
                raise ConfigError("init_from and [teacher] both give the starting policy; "
                                  "keep one")
        lo, hi = self.eval_seeds
        if not (isinstance(lo, int) and isinstance(hi, int) and hi > lo):
            raise ConfigError(f"eval_seeds must be [first, end) with end > first (got "
                              f"{list(self.eval_seeds)})")

    def opening(self, step: int) -> float | None:
        """The curriculum's gate-opening radius at env step ``step`` (``None``: the gates' own)."""
        if not self.curriculum or step >= self.curriculum["until_step"]:
            return None
        c = self.curriculum
        frac = step / c["until_step"]
        return c["opening_from"] + (c["opening_to"] - c["opening_from"]) * frac

    def funnel(self, step: int) -> tuple[float, float] | None:
        """The curriculum's approach funnel ``(distance, radius)``, m, at env step ``step``.

        ``None`` before ``funnel_at_step`` or without the funnel keys: the env kwargs' funnel.
        """
        c = self.curriculum
        if not c or FUNNEL_KEYS[0] not in c or step < c["funnel_at_step"]:
            return None
        return float(c["funnel_distance"]), float(c["funnel_radius"])

    @property
    def evaluation_kwargs(self) -> dict:
        """The env kwargs of evaluations: ``env_kwargs`` updated by ``eval_env_kwargs``."""
        return {**self.env_kwargs, **self.eval_env_kwargs}

    def with_overrides(self, **kw: Any) -> TrainConfig:
        """A copy with the given fields replaced (``None`` values are ignored)."""
        kw = {k: v for k, v in kw.items() if v is not None}
        if "env_kwargs" in kw:
            # an explicit override applies to evaluation as well
            kw.setdefault("eval_env_kwargs", {k: v for k, v in self.eval_env_kwargs.items()
                                              if k not in kw["env_kwargs"]})
            kw["env_kwargs"] = {**self.env_kwargs, **kw["env_kwargs"]}
        if "algo_kwargs" in kw:
            kw["algo_kwargs"] = {**self.algo_kwargs, **kw["algo_kwargs"]}
        return replace(self, **kw)

    def to_dict(self) -> dict:
        """Plain-data form (for ``config.json`` in a run folder)."""
        d = asdict(self)
        d["eval_seeds"] = list(self.eval_seeds)
        return d

    @classmethod
    def from_dict(cls, data: dict, *, source: str = "<dict>") -> TrainConfig:
        """Validate and build; unknown keys raise :class:`ConfigError`."""
        known = set(cls.__dataclass_fields__)
        unknown = sorted(set(data) - known)
        if unknown:
            raise ConfigError(f"{source}: unknown field(s) {unknown}; allowed: {sorted(known)}")
        if "env" not in data:
            raise ConfigError(f"{source}: missing field 'env' (an environment id)")
        d = dict(data)
        if "eval_seeds" in d:
            seeds = d["eval_seeds"]
            if not (isinstance(seeds, list | tuple) and len(seeds) == 2):
                raise ConfigError(f"{source}: eval_seeds must be [first, end) (got {seeds!r})")
            d["eval_seeds"] = (seeds[0], seeds[1])
        for key in ("env_kwargs", "eval_env_kwargs", "algo_kwargs", "teacher", "curriculum"):
            if key in d and not isinstance(d[key], dict):
                raise ConfigError(f"{source}: {key} must be a table")
        try:
            return cls(**d)
        except ConfigError as exc:
            raise ConfigError(f"{source}: {exc}") from None
        except TypeError as exc:
            raise ConfigError(f"{source}: {exc}") from None


def load_config(name_or_path: str | Path) -> TrainConfig:
    """A shipped config by name (``train/configs/NAME.toml``) or a TOML file."""
    path = Path(name_or_path)
    if not path.is_file():
        shipped = CONFIG_DIR / f"{name_or_path}.toml"
        if not shipped.is_file():
            names = sorted(p.stem for p in CONFIG_DIR.glob("*.toml"))
            raise ConfigError(f"config {str(name_or_path)!r}: not a file and not a shipped config;"
                              f" shipped: {names}")
        path = shipped
    data = read_toml(path, f"config {path}")
    data.setdefault("name", path.stem)
    return TrainConfig.from_dict(data, source=str(path))


def read_toml(path: Path, what: str, error: type[ConfigError] = ConfigError) -> dict:
    """The TOML file ``path`` as a dict; ``error`` (its message starting ``what``) if it is not."""
    try:
        return tomllib.loads(path.read_bytes().decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise error(f"{what}: not valid TOML ({exc})") from None
    except OSError as exc:
        raise error(f"{what}: cannot be read ({exc.strerror or exc})") from None


def _unknown(keys, allowed, where: str, what: str) -> None:
    unknown = sorted(set(keys) - set(allowed))
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown} ({what}); allowed: "
                          f"{', '.join(sorted(allowed))}")


def check_kwargs(cfg: TrainConfig, *, source: str | None = None) -> None:
    """Check ``cfg.env`` is registered and the kwargs tables' keys are ones it and the algorithm take.

    Cheap (no environment is made): run it before any folder is created.

    Raises:
        ConfigError: an unregistered env id, or an unknown key of ``[env_kwargs]``,
            ``[eval_env_kwargs]`` (the environment's kwargs) or ``[algo_kwargs]`` (the SB3
            algorithm's constructor arguments, less those :func:`train.fit.fit` sets); the
            message names the table, the key and the allowed ones. Also a PPO argument of
            :data:`PPO_NUMBERS` that is not a finite number (``ppo``, ``lean_ppo``).
    """
    import inspect

    import gymnasium as gym
    from gymnasium.envs.registration import load_env_creator

    import quadrace_env  # noqa: F401  (registers the ids)

    where = source or cfg.name
    try:
        spec = gym.spec(cfg.env)
    except gym.error.Error as exc:
        ids = sorted(k for k in gym.registry if k.startswith("quadrace/"))
        raise ConfigError(f"{where}: env {cfg.env!r} is not a registered environment ({exc}); "
                          f"QuadRace's: {', '.join(ids)}") from None
    entry = spec.vector_entry_point or spec.entry_point
    creator = load_env_creator(entry) if isinstance(entry, str) else entry
    core = getattr(creator, "core_class", None)
    if core is not None:  # a QuadRace env: its kwargs are its core's
        from quadrace_env.envs.kwargs import core_kwargs

        allowed = core_kwargs(core)
        _unknown(cfg.env_kwargs, allowed, f"{where}: [env_kwargs]", f"not a {cfg.env} kwarg")
        _unknown(cfg.eval_env_kwargs, allowed, f"{where}: [eval_env_kwargs]",
                 f"not a {cfg.env} kwarg")
    algo = algo_class(cfg.algo)
    params = inspect.signature(algo.__init__).parameters
    allowed = [k for k in params if k not in FIT_SETS + ("self",)]
    _unknown(cfg.algo_kwargs, allowed, f"{where}: [algo_kwargs]",
             f"not an argument of SB3's {algo.__name__}, or one that fit sets itself")
    if cfg.algo in ("ppo", "lean_ppo"):  # SB3's PPO takes these unchecked, then fails late
        for key in PPO_NUMBERS:
            v = cfg.algo_kwargs.get(key, 0.0)
            if not is_number(v):
                raise ConfigError(f"{where}: [algo_kwargs] {key} must be a finite number for "
                                  f"{cfg.algo} (got {v!r}; a string such as 'auto' is SAC's "
                                  "ent_coef only): give a number, e.g. ent_coef = 0.0")
