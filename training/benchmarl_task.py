"""The formation env as a BenchMARL task: MAPPO, IPPO, MASAC and BenchMARL's other algorithms
train through the shield on TorchRL's PettingZoo wrapper (``info_format="flat"``).

>>> from benchmarl.algorithms import MappoConfig                      # doctest: +SKIP
>>> task = FormationTask.FORMATION.get_task({"shield": "collaborative"})  # doctest: +SKIP

The task's config is the keywords of :class:`ccbf_env.env.FormationEnv` (``scenario``,
``shield``, ``max_cycles``, scenario overrides, reward weights) and ``mask_correction``
(:class:`LeanInfos`). One group, :data:`GROUP`,
holds every robot, so ``share_policy_params`` shares one policy among them as the SB3 backend
does.

Each agent's info holds only :data:`INFO_KEYS` of the flat infos (``info_format="flat"``): the
wrapper turns every info entry into a tensor at every step, and with all 32 entries a wrapped
step took 1.5 times as long (docs/training.md).
"""

from __future__ import annotations

import copy
import warnings
from collections.abc import Callable
from typing import Any

from benchmarl.environments.common import Task, TaskClass
from pettingzoo.utils.wrappers import BaseParallelWrapper
from tensordict import TensorDictBase
from torchrl.data import Composite
from torchrl.envs import EnvBase, PettingZooWrapper

from ccbf_env import formation_v0
from ccbf_env.scenarios import Scenario
from training.safety import mask_correction

GROUP = "agent"  # TorchRL's group of agent_0 ... agent_{N-1} (their names' common prefix)
#: The infos kept per agent: what the training record needs (:mod:`training.benchmarl_train`).
INFO_KEYS = ("position", "contacts", "cost", "certificate_certified", "certificate_correction")
LOGGED_KEYS = ("contacts", "cost", "certificate_certified")  # BenchMARL's logs, per agent-step


class LeanInfos(BaseParallelWrapper):
    """A flat-info parallel env whose infos keep only :data:`INFO_KEYS`; with
    ``mask_correction`` its observations' correction entries are 0 (the correction feedback
    switched off, as ``training.safety.MaskedPolicy`` does for the evaluations)."""

    def __init__(self, env: Any, mask_correction: bool = False) -> None:
        super().__init__(env)
        self.mask_correction = bool(mask_correction)

    @property
    def scenario(self) -> Scenario:
        """The wrapped env's scenario."""
        return self.env.unwrapped.scenario

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None,
              ) -> tuple[dict[str, Any], dict[str, Any]]:
        observations, infos = self.env.reset(seed=seed, options=options)
        return self._observations(observations), _lean(infos)

    def step(self, actions: dict[str, Any]) -> tuple[dict[str, Any], ...]:
        observations, rewards, terminations, truncations, infos = self.env.step(actions)
        return self._observations(observations), rewards, terminations, truncations, \
            _lean(infos)

    def _observations(self, observations: dict[str, Any]) -> dict[str, Any]:
        if not self.mask_correction:
            return observations
        return {agent: mask_correction(o) for agent, o in observations.items()}


def _lean(infos: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    return {agent: {key: info[key] for key in INFO_KEYS} for agent, info in infos.items()}


def _keep(env: EnvBase, key: str) -> Composite:
    """The env's observation spec with only ``key`` under each group (BenchMARL's split of
    the PettingZoo wrapper's observation into observation and info)."""
    spec = env.observation_spec.clone()
    for group in env.group_map:
        for name in list(spec[group].keys()):
            if name != key:
                del spec[group][name]
    return spec


def make_torchrl_env(env_kwargs: dict[str, Any], seed: int | None = None,
                     device: Any = "cpu", mask_correction: bool = False) -> EnvBase:
    """TorchRL's ``PettingZooWrapper`` over a flat-info parallel env of ``env_kwargs``
    (:class:`LeanInfos`), reset first with ``seed``."""
    env = LeanInfos(formation_v0.parallel_env(**{**env_kwargs, "info_format": "flat"}),
                    mask_correction)
    with warnings.catch_warnings():
        # TorchRL warns on every PettingZoo but the one it tests with.
        warnings.filterwarnings("ignore", message="PettingZoo in TorchRL is tested")
        return PettingZooWrapper(env, seed=seed, device=device, categorical_actions=True,
                                 use_mask=False)


class FormationTaskClass(TaskClass):
    """BenchMARL's view of the formation env (continuous actions, one agent group)."""

    def get_env_fun(self, num_envs: int, continuous_actions: bool, seed: int | None,
                    device: Any) -> Callable[[], EnvBase]:
        config = copy.deepcopy(self.config)
        masked = bool(config.pop("mask_correction", False))
        return lambda: make_torchrl_env(config, seed=seed, device=device,
                                        mask_correction=masked)

    def supports_continuous_actions(self) -> bool:
        return True

    def supports_discrete_actions(self) -> bool:
        return False

    def has_render(self, env: EnvBase) -> bool:
        return False

    def max_steps(self, env: EnvBase) -> int:
        return int(env.scenario.max_cycles)

    def group_map(self, env: EnvBase) -> dict[str, list[str]]:
        return env.group_map

    def observation_spec(self, env: EnvBase) -> Composite:
        return _keep(env, "observation")

    def info_spec(self, env: EnvBase) -> Composite | None:
        return _keep(env, "info")

    def state_spec(self, env: EnvBase) -> Composite | None:
        return None

    def action_mask_spec(self, env: EnvBase) -> Composite | None:
        return None

    def action_spec(self, env: EnvBase) -> Composite:
        return env.full_action_spec

    @staticmethod
    def env_name() -> str:
        return "ccbf_env"

    @staticmethod
    def log_info(batch: TensorDictBase) -> dict[str, float]:
        """Safety of the collected batch: cost and contacts per agent-step, certified share."""
        info = batch["next", GROUP, "info"]
        return {f"safety/{key}": float(info[key].float().mean()) for key in LOGGED_KEYS}


class FormationTask(Task):
    """The formation env's BenchMARL tasks: ``FORMATION`` (give its config to ``get_task``)."""

    FORMATION = None

    @staticmethod
    def associated_class() -> type[TaskClass]:
        return FormationTaskClass
