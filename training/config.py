"""Training configuration and the ``ccbf train`` subcommand (no torch or SB3 imported here).

Resolution order: :class:`TrainConfig` defaults, then ``--config FILE`` (TOML or JSON, top-level
keys are the fields below, ``[scenario_kwargs]``, ``[reward]`` and ``[ppo]`` as tables), then the
command-line flags that were given. The resolved configuration is saved with every run as
``config.json`` (loadable again with ``--config``).
"""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

from ccbf_env import GYMNASIUM_IDS, PETTINGZOO_ID, __version__
from ccbf_env.errors import ConfigError, DependencyNotInstalled
from ccbf_env.scenarios import SCENARIOS
from ccbf_env.shield import SHIELD_MODES
from training.ray_backend import RAY_INSTALL, add_ray_address_argument

ALGOS = ("ppo",)
BACKENDS = ("sb3", "rllib")
POLICY_MAPPINGS = ("shared", "per_role")
RLLIB_ONLY = ("env_runners", "policy_mapping", "ray_address")  # fields the SB3 backend refuses
ENV_IDS = (PETTINGZOO_ID, *GYMNASIUM_IDS)
REWARD_KEYS = ("progress_weight", "formation_weight", "effort_weight", "correction_weight",
               "contact_penalty", "goal_bonus")
LAST_EPISODES = 20  # training episodes averaged into mean_return_last
EVAL_SEED_OFFSET = 10_000  # evaluation starts are seeded away from the training copies'
INSTALL_HINT = 'pip install torch==2.13.0 && pip install "ccbf-env[train]"'
PPO_DEFAULTS: dict[str, Any] = {
    "n_steps": 256,  # control periods per slot and rollout
    "batch_size": 512,
    "n_epochs": 5,
    "learning_rate": 3e-4,
    "gamma": 0.99,
    "gae_lambda": 0.95,
    "clip_range": 0.2,
    "ent_coef": 0.0,
    "policy_kwargs": {"net_arch": [64, 64]},
}


@dataclass
class TrainConfig:
    """Everything a training run depends on.

    Attributes
    ----------
    algo : the algorithm; ``"ppo"``.
    backend : ``"sb3"`` (stable-baselines3, :mod:`training.train`) or ``"rllib"`` (Ray RLlib,
        :mod:`training.rllib_train`; PettingZoo env only).
    env : ``"ccbf_env/formation-v0"`` (PettingZoo, one policy shared by every robot through
        :class:`training.sb3_vec_env.FormationVecEnv`) or a Gymnasium id,
        ``"ccbf_env/LeaderFormation-v0"`` or ``"ccbf_env/CentralFormation-v0"`` (plain SB3
        ``DummyVecEnv``).
    scenario : a name in ``ccbf_env.SCENARIOS``.
    scenario_kwargs : overrides passed to ``make_scenario`` (``n_agents``, ``n_obstacles``,
        ``seed``, ``goal_radius``, ...).
    shield : a mode in ``ccbf_env.SHIELD_MODES``; every action passes it during training.
    shield_config : a shield preset name (``"default"``, ``"paper_literal"``) or None.
    max_cycles : episode length in control periods (None: the scenario's).
    init_noise : start jitter [m] drawn at every reset.
    reward : reward-weight keywords of the env (``REWARD_KEYS``), e.g. ``contact_penalty``.
    correction_feedback : feed the shield's correction to the learner: the last two observation
        entries (correction / u_max) and the correction penalty of the reward. False zeroes the
        entries and sets ``correction_weight = 0`` (whatever ``reward`` says).
    timesteps : agent-steps to train for (SB3's ``total_timesteps``; one control period of K
        env copies of N robots is K * N agent-steps; the Gymnasium views count one per copy).
    n_envs : env copies K (RLlib: env copies per env runner).
    seed : ``PPO(seed=...)``: torch, numpy, the action space and env copy c (seed + c).
    eval_freq : agent-steps between safety evaluations (0: only at the end).
    eval_episodes : episodes per evaluation (one separate env copy, deterministic actions).
    checkpoint_freq : agent-steps between checkpoints in ``checkpoints/`` (0: none).
    ppo : keyword arguments of ``stable_baselines3.PPO`` over ``PPO_DEFAULTS``.
    torch_threads : ``torch.set_num_threads``; one thread is as fast as two for this MLP.
    device : torch device.
    progress_bar : show a tqdm progress bar.
    env_runners : RLlib only: env runner processes, each with ``n_envs`` env copies and their
        shields (0: sample in the driver; None: ``training.rllib_train.DEFAULT_ENV_RUNNERS``,
        2, or the Ray cluster's CPUs if fewer).
    policy_mapping : RLlib only: ``"shared"`` (one policy for every robot, the default) or
        ``"per_role"`` (a ``leader`` policy for agent_0 and a ``follower`` policy for the rest).
    ray_address : RLlib only: the Ray cluster (``auto``, ``HOST:6379``, ``ray://HOST:10001``,
        ``local``; None: Ray's default, see :mod:`training.ray_backend`).
    """

    algo: str = "ppo"
    env: str = PETTINGZOO_ID
    scenario: str = "paper"
    scenario_kwargs: dict[str, Any] = field(default_factory=dict)
    shield: str = "collaborative"
    shield_config: str | None = None
    max_cycles: int | None = None
    init_noise: float = 0.0
    reward: dict[str, float] = field(default_factory=dict)
    correction_feedback: bool = True
    timesteps: int = 100_000
    n_envs: int = 4
    seed: int = 0
    eval_freq: int = 20_000
    eval_episodes: int = 2
    checkpoint_freq: int = 50_000
    ppo: dict[str, Any] = field(default_factory=dict)
    torch_threads: int = 1
    device: str = "cpu"
    progress_bar: bool = True
    backend: str = "sb3"
    env_runners: int | None = None
    policy_mapping: str | None = None
    ray_address: str | None = None

    def __post_init__(self) -> None:
        choices = {"algo": ALGOS, "env": ENV_IDS, "scenario": tuple(SCENARIOS),
                   "shield": SHIELD_MODES, "backend": BACKENDS}
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ConfigError(f"{name} must be one of {list(allowed)}, "
                                  f"got {getattr(self, name)!r}")
        for name in ("timesteps", "n_envs", "eval_episodes", "torch_threads"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ConfigError(f"{name} must be an integer >= 1, got {value!r}")
        for name in ("seed", "eval_freq", "checkpoint_freq"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 0:
                raise ConfigError(f"{name} must be an integer >= 0, got {value!r}")
        if self.backend == "sb3":
            given = [name for name in RLLIB_ONLY if getattr(self, name) is not None]
            if given:
                raise ConfigError(f"{', '.join(given)} need backend 'rllib' (the SB3 backend "
                                  f"trains one shared policy in this process)")
        else:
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
        unknown = sorted(set(self.reward) - set(REWARD_KEYS))
        if unknown:
            raise ConfigError(f"unknown reward key(s) {unknown}; valid: {list(REWARD_KEYS)}")

    @property
    def ppo_kwargs(self) -> dict[str, Any]:
        """``PPO_DEFAULTS`` updated with ``ppo``."""
        return {**PPO_DEFAULTS, **self.ppo}

    @property
    def env_kwargs(self) -> dict[str, Any]:
        """Keywords of :class:`ccbf_env.env.FormationEnv` (and of the Gymnasium views)."""
        kwargs: dict[str, Any] = {
            "scenario": self.scenario, "shield": self.shield, "shield_config": self.shield_config,
            "max_cycles": self.max_cycles, "init_noise": self.init_noise, **self.reward,
            **self.scenario_kwargs,
        }
        if not self.correction_feedback:
            kwargs["correction_weight"] = 0.0
        return kwargs

    def to_dict(self) -> dict[str, Any]:
        """The resolved configuration as plain data (``ppo`` with the defaults filled in)."""
        data = asdict(self)
        data["ppo"] = self.ppo_kwargs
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


def resolve_config(config_file: str | Path | None = None, **flags: Any) -> TrainConfig:
    """Defaults, then ``config_file``, then the ``flags`` that are not None."""
    settings = load_config_file(config_file) if config_file is not None else {}
    settings.update({key: value for key, value in flags.items() if value is not None})
    try:
        return TrainConfig(**settings)
    except TypeError as exc:
        raise ConfigError(f"bad training configuration: {exc}") from exc


def save_config(config: TrainConfig, path: Path) -> None:
    """Write the resolved ``config`` with the package version as JSON."""
    path.write_text(json.dumps({"version": __version__, **config.to_dict()}, indent=2) + "\n")


def add_train_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``ccbf train`` on an ``argparse`` subparsers object.

    Run the parsed arguments with :func:`train_command`.
    """
    parser = subparsers.add_parser(
        "train", help="train a policy with stable-baselines3 through the safety shield",
        description="Train PPO (shared by every robot, or a Gymnasium single-agent view) while "
                    "the shield filters every action; writes model.zip, train_metrics.json, "
                    "learning_curve.png, config.json, TensorBoard logs and checkpoints to "
                    "--out. Needs the train extra: " + INSTALL_HINT)
    parser.add_argument("--algo", choices=ALGOS, default=None, help="algorithm (default: ppo)")
    parser.add_argument("--backend", choices=BACKENDS, default=None,
                        help="sb3: stable-baselines3 in this process; rllib: Ray RLlib, the "
                             "shield inside every env runner (needs the ray extra: "
                             "pip install \"ccbf-env[ray]\") (default: sb3)")
    parser.add_argument("--env", choices=ENV_IDS, default=None,
                        help=f"environment (default: {PETTINGZOO_ID}, parameter-shared)")
    parser.add_argument("--scenario", choices=sorted(SCENARIOS), default=None,
                        help="named scenario (default: paper)")
    parser.add_argument("--shield", choices=SHIELD_MODES, default=None,
                        help="shield mode during training (default: collaborative)")
    parser.add_argument("--timesteps", type=int, default=None, metavar="N",
                        help="agent-steps to train for (default: 100000)")
    parser.add_argument("--n-envs", type=int, default=None, metavar="K",
                        help="env copies (default: 4)")
    parser.add_argument("--seed", type=int, default=None, metavar="S", help="seed (default: 0)")
    parser.add_argument("--max-cycles", type=int, default=None, metavar="N",
                        help="episode length in control periods (default: the scenario's)")
    parser.add_argument("--correction-feedback", action=argparse.BooleanOptionalAction,
                        default=None, help="observe the shield's last correction and penalise "
                        "it (default: on)")
    parser.add_argument("--eval-freq", type=int, default=None, metavar="N",
                        help="agent-steps between safety evaluations (default: 20000)")
    parser.add_argument("--eval-episodes", type=int, default=None, metavar="N",
                        help="episodes per evaluation (default: 2)")
    parser.add_argument("--checkpoint-freq", type=int, default=None, metavar="N",
                        help="agent-steps between checkpoints, 0 for none (default: 50000)")
    parser.add_argument("--config", default=None, metavar="FILE",
                        help="TOML or JSON settings, overridden by the flags given")
    parser.add_argument("--out", type=Path, default=None, metavar="DIR",
                        help="output folder (default: runs/train/<shield>-seed<S>, with "
                             "-rllib appended for --backend rllib)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--env-runners", type=int, default=None, metavar="R",
                        help="rllib: env runner processes (one CPU each), each with --n-envs "
                             "env copies; 0 samples in the driver (default: 2, at most the "
                             "cluster's CPUs)")
    parser.add_argument("--policy-mapping", choices=POLICY_MAPPINGS, default=None,
                        help="rllib: one policy shared by every robot, or leader / follower "
                             "policies (default: shared)")
    add_ray_address_argument(parser, "--backend rllib")
    return parser


def train_command(args: argparse.Namespace) -> int:
    """Run ``ccbf train`` from parsed arguments; print the metrics summary; return 0."""
    config = resolve_config(
        args.config, algo=args.algo, backend=args.backend, env=args.env, scenario=args.scenario,
        shield=args.shield, timesteps=args.timesteps, n_envs=args.n_envs, seed=args.seed,
        max_cycles=args.max_cycles, correction_feedback=args.correction_feedback,
        eval_freq=args.eval_freq, eval_episodes=args.eval_episodes,
        checkpoint_freq=args.checkpoint_freq, progress_bar=False if args.no_progress else None,
        env_runners=args.env_runners, policy_mapping=args.policy_mapping,
        ray_address=args.ray_address)
    out = args.out or Path("runs/train") / (
        f"{config.shield}-seed{config.seed}{'-rllib' if config.backend == 'rllib' else ''}")
    if config.backend == "rllib":
        try:
            from training.rllib_train import train_rllib as train
        except ImportError as exc:
            raise DependencyNotInstalled(f"ccbf train --backend rllib needs ray[rllib] and torch "
                                         f"({exc.name} is missing): {RAY_INSTALL}") from exc
    else:
        try:
            from training.train import train
        except ImportError as exc:
            raise DependencyNotInstalled(f"ccbf train needs torch and stable-baselines3 "
                                         f"({exc.name} is missing): {INSTALL_HINT}") from exc
    metrics = train(config, out)
    final = metrics["final_eval"]
    print(f"trained {metrics['timesteps']} agent-steps ({metrics['episodes']} episodes) in "
          f"{metrics['wall_s']:.1f} s, {metrics['agent_steps_per_s']:.0f} agent-steps/s; "
          f"contacts during training: {metrics['contacts_during_training']}")
    print(f"final evaluation ({final['episodes']} episodes): return {final['mean_return']:.2f}, "
          f"safe {final['safe_rate']:.2f}, finished {final['finish_rate']:.2f}, success "
          f"{final['success_rate']:.2f}, contacts {final['contacts']}")
    model = "checkpoint/" if config.backend == "rllib" else "model.zip"
    print(f"wrote {model}, train_metrics.json, learning_curve.png, config.json in {out}")
    return 0
