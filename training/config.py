"""Training configuration: :class:`TrainConfig`, its files and its resolution (no torch or SB3
imported here; the ``ccbf train`` command line is :mod:`ccbf_app.train`).

Resolution order: :class:`TrainConfig` defaults, then ``--config FILE`` (TOML or JSON, top-level
keys are the fields below, ``[scenario_kwargs]``, ``[reward]``, ``[ppo]`` and ``[lagrangian]``
as tables), then the command-line flags that were given. The resolved configuration is saved
with every run as ``config.json`` (loadable again with ``--config``).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from ccbf_env import GYMNASIUM_IDS, PETTINGZOO_ID, __version__
from ccbf_env.env import REWARD_KEYS
from ccbf_env.errors import ConfigError, DependencyNotInstalled
from ccbf_env.modes import MODES
from ccbf_env.scenarios import SCENARIOS
from training.background import background_available

#: ``ppo``: PPO through the shield; ``ppo_lagrangian``: PPO on the reward less a Lagrange
#: multiplier times the cost (:mod:`training.lagrangian`), the constrained-RL baseline;
#: ``mappo``, ``ippo``, ``masac``: BenchMARL's (:mod:`training.benchmarl_train`).
BENCHMARL_ALGOS = ("mappo", "ippo", "masac")
ALGOS = ("ppo", "ppo_lagrangian", *BENCHMARL_ALGOS)
TRAIN_BACKENDS = ("sb3", "rllib", "benchmarl")
POLICY_MAPPINGS = ("shared", "per_role")
RLLIB_ONLY = ("env_runners", "policy_mapping", "ray_address")  # fields the SB3 backend refuses
ENV_IDS = (PETTINGZOO_ID, *GYMNASIUM_IDS)
EVAL_SEED_OFFSET = 10_000  # evaluation starts are seeded away from the training copies'
#: The default task, one that PPO learns in a default run (docs/training.md, "The default
#: task"): the random field of 3 robots and 6 obstacles (field seed 0), a 0.02 s control
#: period (2 Pymunk substeps of 0.01 s), so a trip to the goal is about 250 decisions, 10 s
#: episodes, and the edge damping the documented runs used. These keywords go with
#: TRAIN_SCENARIO only: a configuration that names another scenario starts from its own.
TRAIN_SCENARIO = "random"
TRAIN_SCENARIO_KWARGS: dict[str, Any] = {
    "n_agents": 3, "n_obstacles": 6, "seed": 0, "dt": 0.02, "physics_substeps": 2,
    "damping": 1.0, "max_cycles": 500,
}
PPO_DEFAULTS: dict[str, Any] = {
    "n_steps": 32,  # control periods per slot and rollout (32 x 32 copies x 3 robots = 3072)
    "batch_size": 512,
    "n_epochs": 5,
    "learning_rate": 3e-4,
    "gamma": 0.99,
    "gae_lambda": 0.95,
    "clip_range": 0.2,
    "ent_coef": 0.0,
    "policy_kwargs": {"net_arch": [64, 64]},
}


@dataclass(frozen=True)
class LagrangianConfig:
    """The multiplier's settings (``TrainConfig.lagrangian``, the ``[lagrangian]`` table).

    Attributes
    ----------
    cost_limit : the cost per agent-step the policy may keep (0: none, the shield's promise).
    multiplier_init : lambda at the start.
    multiplier_lr : the dual step size, per rollout and unit of cost rate.
    multiplier_max : the cap on lambda (keeps the penalised reward on PPO's scale).
    """

    cost_limit: float = 0.0
    multiplier_init: float = 1.0
    multiplier_lr: float = 50.0
    multiplier_max: float = 100.0

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            if not (isinstance(value, (int, float)) and not isinstance(value, bool)
                    and np.isfinite(value) and value >= 0):
                raise ConfigError(f"lagrangian {name} must be a finite number >= 0, got "
                                  f"{value!r}")
        if self.multiplier_init > self.multiplier_max:
            raise ConfigError(f"lagrangian multiplier_init {self.multiplier_init} exceeds "
                              f"multiplier_max {self.multiplier_max}")

    @classmethod
    def from_dict(cls, settings: Mapping[str, Any]) -> LagrangianConfig:
        """The settings of a ``[lagrangian]`` table; unknown keys raise ConfigError."""
        unknown = sorted(set(settings) - set(cls.__dataclass_fields__))
        if unknown:
            raise ConfigError(f"unknown lagrangian key(s) {unknown}; valid: "
                              f"{list(cls.__dataclass_fields__)}")
        return cls(**settings)


@dataclass
class TrainConfig:
    """Everything a training run depends on.

    Attributes
    ----------
    algo : the algorithm: ``"ppo"`` (SB3 or RLlib), ``"ppo_lagrangian"`` (SB3 only; the cost
        penalised by a Lagrange multiplier, :mod:`training.lagrangian`; usually with
        ``shield="none"``), or ``"mappo"``, ``"ippo"``, ``"masac"`` (backend ``benchmarl``).
    backend : ``"sb3"`` (stable-baselines3, :mod:`training.train`), ``"rllib"`` (Ray RLlib,
        :mod:`training.rllib_train`; PettingZoo env only) or ``"benchmarl"`` (BenchMARL's
        MAPPO, IPPO, MASAC, :mod:`training.benchmarl_train`; PettingZoo env only).
    env : ``"ccbf_env/formation-v0"`` (PettingZoo, one policy shared by every robot through
        :class:`training.sb3_vec_env.FormationVecEnv`) or a Gymnasium id,
        ``"ccbf_env/LeaderFormation-v0"`` or ``"ccbf_env/CentralFormation-v0"`` (plain SB3
        ``DummyVecEnv``).
    scenario : a name in ``ccbf_env.SCENARIOS``; default the learnable task's
        ``TRAIN_SCENARIO``.
    scenario_kwargs : overrides passed to ``make_scenario`` (``n_agents``, ``n_obstacles``,
        ``seed``, ``goal_radius``, ``max_cycles``, ...); None: ``TRAIN_SCENARIO_KWARGS`` for
        ``TRAIN_SCENARIO``, none for another scenario.
    shield : a mode in ``ccbf_env.modes.MODES``; every action passes it during training.
    shield_config : a shield preset name (``"default"``, ``"paper_literal"``) or None.
    max_cycles : episode length in control periods (None: ``scenario_kwargs``'s, else the
        scenario's).
    init_noise : start jitter [m] drawn at every reset (a policy trained on one start learns
        that start).
    reward : reward-weight keywords of the env (``ccbf_env.env.REWARD_KEYS``, the fields of
        ``RewardWeights``), e.g. ``contact_penalty``.
    correction_feedback : feed the shield's correction to the learner: the last two observation
        entries (correction / u_max) and the correction penalty of the reward. False zeroes the
        entries and sets ``correction_weight = 0`` (whatever ``reward`` says).
    timesteps : agent-steps to train for (SB3's ``total_timesteps``; one control period of K
        env copies of N robots is K * N agent-steps; the Gymnasium views count one per copy).
    n_envs : env copies K (RLlib: env copies per env runner).
    seed : ``PPO(seed=...)``: torch, numpy, the action space and env copy c (seed + c).
    eval_freq : agent-steps between safety evaluations (0: only at the end).
    eval_episodes : episodes per evaluation (one separate env copy, deterministic actions).
    eval_in_background : SB3 only: run the evaluations in a forked worker process, on another
        CPU core, while PPO goes on (the same records; see
        :class:`training.callbacks.SafetyEvalCallback`); None: where that pays (Linux, more
        than one CPU core for this process, not a daemonic process, the model on the CPU),
        False: in the training process. The RLlib backend evaluates in its driver.
    checkpoint_freq : agent-steps between checkpoints in ``checkpoints/`` (0: none).
    ppo : keyword arguments of ``stable_baselines3.PPO`` over ``PPO_DEFAULTS``.
    lagrangian : ``ppo_lagrangian`` only: fields of :class:`LagrangianConfig` over its
        defaults (``cost_limit``, ``multiplier_init``, ``multiplier_lr``, ``multiplier_max``).
    torch_threads : ``torch.set_num_threads``; one thread is as fast as two for this MLP.
    device : torch device.
    progress_bar : show a tqdm progress bar.
    env_runners : RLlib only: env runner processes, each with ``n_envs`` env copies and their
        shields (0: sample in the driver; None: ``training.rllib_train.DEFAULT_ENV_RUNNERS``,
        2, or the Ray cluster's CPUs if fewer).
    policy_mapping : RLlib only: ``"shared"`` (one policy for every robot, the default) or
        ``"per_role"`` (a ``leader`` policy for agent_0 and a ``follower`` policy for the rest).
    ray_address : RLlib only: the Ray cluster (``auto``, ``HOST:6379``, ``ray://HOST:10001``,
        ``local``; None: Ray's default, see :mod:`evaluation.ray_backend`).
    """

    algo: str = "ppo"
    env: str = PETTINGZOO_ID
    scenario: str = TRAIN_SCENARIO
    scenario_kwargs: dict[str, Any] | None = None
    shield: str = "collaborative"
    shield_config: str | None = None
    max_cycles: int | None = None
    init_noise: float = 0.3
    reward: dict[str, float] = field(default_factory=dict)
    correction_feedback: bool = True
    timesteps: int = 300_000
    n_envs: int = 32
    seed: int = 0
    eval_freq: int = 30_000
    eval_episodes: int = 2
    eval_in_background: bool | None = None
    checkpoint_freq: int = 100_000
    ppo: dict[str, Any] = field(default_factory=dict)
    lagrangian: dict[str, Any] = field(default_factory=dict)
    torch_threads: int = 1
    device: str = "cpu"
    progress_bar: bool = True
    backend: str = "sb3"
    env_runners: int | None = None
    policy_mapping: str | None = None
    ray_address: str | None = None

    def __post_init__(self) -> None:
        choices = {"algo": ALGOS, "env": ENV_IDS, "scenario": tuple(SCENARIOS),
                   "shield": tuple(MODES), "backend": TRAIN_BACKENDS}
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ConfigError(f"{name} must be one of {list(allowed)}, "
                                  f"got {getattr(self, name)!r}")
        if self.scenario_kwargs is None:
            self.scenario_kwargs = dict(TRAIN_SCENARIO_KWARGS) \
                if self.scenario == TRAIN_SCENARIO else {}
        if not isinstance(self.scenario_kwargs, dict):
            raise ConfigError(f"scenario_kwargs must be a table of scenario overrides, got "
                              f"{self.scenario_kwargs!r}")
        for name in ("timesteps", "n_envs", "eval_episodes", "torch_threads"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ConfigError(f"{name} must be an integer >= 1, got {value!r}")
        for name in ("seed", "eval_freq", "checkpoint_freq"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 0:
                raise ConfigError(f"{name} must be an integer >= 0, got {value!r}")
        if not (self.eval_in_background is None or isinstance(self.eval_in_background, bool)):
            raise ConfigError(f"eval_in_background must be true, false or null, got "
                              f"{self.eval_in_background!r}")
        if self.eval_in_background and self.backend != "sb3":
            raise ConfigError("eval_in_background needs backend 'sb3' (the RLlib and "
                              "BenchMARL backends evaluate in the training process)")
        if self.eval_in_background and not background_available():
            raise ConfigError("eval_in_background needs the fork start method (Linux) and a "
                              "process that may have children (not a multiprocessing pool "
                              "worker); leave it unset or false here")
        if (self.algo in BENCHMARL_ALGOS) != (self.backend == "benchmarl"):
            raise ConfigError(f"backend 'benchmarl' trains {', '.join(BENCHMARL_ALGOS)}; got "
                              f"algo {self.algo!r} with backend {self.backend!r}")
        if self.backend != "rllib":
            given = [name for name in RLLIB_ONLY if getattr(self, name) is not None]
            if given:
                raise ConfigError(f"{', '.join(given)} need backend 'rllib' (the "
                                  f"{self.backend} backend trains one shared policy in this "
                                  f"process)")
        if self.backend == "benchmarl" and self.env != PETTINGZOO_ID:
            raise ConfigError(f"backend 'benchmarl' trains on {PETTINGZOO_ID} (multi-agent); "
                              f"got env {self.env!r}")
        if self.backend == "rllib":
            if self.env != PETTINGZOO_ID:
                raise ConfigError(f"backend 'rllib' trains on {PETTINGZOO_ID} (multi-agent); "
                                  f"got env {self.env!r}")
            runners = self.env_runners
            if runners is not None and (not isinstance(runners, int) or isinstance(runners, bool)
                                        or runners < 0):
                raise ConfigError(f"env_runners must be an integer >= 0, got {runners!r}")
            if self.policy_mapping not in (None, *POLICY_MAPPINGS):
                raise ConfigError(f"policy_mapping must be one of {list(POLICY_MAPPINGS)}, got "
                                  f"{self.policy_mapping!r}")
        if self.lagrangian and self.algo != "ppo_lagrangian":
            raise ConfigError("lagrangian settings need algo 'ppo_lagrangian'")
        if self.algo == "ppo_lagrangian" and self.backend != "sb3":
            raise ConfigError("algo 'ppo_lagrangian' needs backend 'sb3'")
        if not isinstance(self.lagrangian, Mapping):
            raise ConfigError(f"lagrangian must be a table, got {self.lagrangian!r}")
        LagrangianConfig.from_dict(self.lagrangian)  # a bad table raises here
        unknown = sorted(set(self.reward) - set(REWARD_KEYS))
        if unknown:
            raise ConfigError(f"unknown reward key(s) {unknown}; valid: {list(REWARD_KEYS)}")

    @property
    def lagrangian_config(self) -> LagrangianConfig:
        """:class:`LagrangianConfig` updated with ``lagrangian``."""
        return LagrangianConfig.from_dict(self.lagrangian)

    @property
    def ppo_kwargs(self) -> dict[str, Any]:
        """``PPO_DEFAULTS`` updated with ``ppo``."""
        return {**PPO_DEFAULTS, **self.ppo}

    @property
    def env_kwargs(self) -> dict[str, Any]:
        """Keywords of :class:`ccbf_env.env.FormationEnv` (and of the Gymnasium views)."""
        kwargs: dict[str, Any] = {
            "scenario": self.scenario, "shield": self.shield, "shield_config": self.shield_config,
            "init_noise": self.init_noise, **self.reward, **(self.scenario_kwargs or {}),
        }
        if self.max_cycles is not None:  # the flag wins over scenario_kwargs' episode length
            kwargs["max_cycles"] = self.max_cycles
        if not self.correction_feedback:
            kwargs["correction_weight"] = 0.0
        return kwargs

    def to_dict(self) -> dict[str, Any]:
        """The resolved configuration as plain data (``ppo`` with the defaults filled in)."""
        data = asdict(self)
        data["ppo"] = self.ppo_kwargs
        if self.algo == "ppo_lagrangian":
            data["lagrangian"] = asdict(self.lagrangian_config)
        return data


def load_config_file(path: str | Path) -> dict[str, Any]:
    """The settings in a TOML (``.toml``) or JSON file; unknown keys raise ``ConfigError``."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f"cannot read config file {path}: {exc.strerror}") from exc
    if path.suffix == ".toml":
        try:
            import tomllib
        except ImportError as exc:  # Python 3.10
            raise DependencyNotInstalled("reading TOML needs Python >= 3.11; use a JSON config "
                                         "file") from exc
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{path}: {exc}") from exc
    elif path.suffix == ".json":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ConfigError(f"{path}: {exc}") from exc
    else:
        raise ConfigError(f"config file must end in .toml or .json, got {path}")
    data.pop("version", None)  # written into saved configs for the record
    names = {f.name for f in fields(TrainConfig)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"{path}: unknown key(s) {unknown}; valid: {sorted(names)}")
    return data


def resolve_train_config(config_file: str | Path | None = None, **flags: Any) -> TrainConfig:
    """Defaults, then ``config_file``, then the ``flags`` that are not None; with backend
    ``benchmarl`` and no algorithm named, ``mappo``."""
    settings = load_config_file(config_file) if config_file is not None else {}
    settings.update({key: value for key, value in flags.items() if value is not None})
    if settings.get("backend") == "benchmarl":
        settings.setdefault("algo", "mappo")
    try:
        return TrainConfig(**settings)
    except TypeError as exc:
        raise ConfigError(f"bad training configuration: {exc}") from exc


def save_config(config: TrainConfig, path: Path) -> None:
    """Write the resolved ``config`` with the package version as JSON."""
    path.write_text(json.dumps({"version": __version__, **config.to_dict()}, indent=2) + "\n")
