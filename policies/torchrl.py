"""A trained TorchRL policy module as a policy, shared by all agents: the policy of a BenchMARL
run (``ccbf train --backend benchmarl``, saved as ``policy.pt``).

torch and TorchRL come with the ``benchmarl`` extra and are imported only when a policy is
loaded, so ``import policies`` stays light.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from ccbf_env.errors import ConfigError, missing_dependency
from policies.base import Action


class TorchRLPolicy:
    """A TorchRL module mapping ``(group, "observation")`` to ``(group, "action")``, applied to
    every agent's own observation with its deterministic (mode) action.

    Parameters
    ----------
    module : the policy (BenchMARL's ``experiment.policy``), anything that takes a TensorDict.
    group : the agent group the module was trained for (TorchRL's PettingZoo wrapper groups
        ``agent_0 ... agent_{N-1}`` as ``agent``).
    """

    deterministic = True

    def __init__(self, module: Any, group: str = "agent") -> None:
        self.module = module
        self.group = group

    def __call__(self, observations: Mapping[str, Any]) -> dict[str, Action]:
        """Actions for the agents present in ``observations``."""
        agents = list(observations)
        batch = np.stack([np.asarray(observations[a], dtype=np.float32) for a in agents])
        actions = self.batch_actions(batch[None])[0]
        return {agent: actions[k] for k, agent in enumerate(agents)}

    def batch_actions(self, observations: Any) -> np.ndarray:
        """(M, N, 2) actions of M formations from their (M, N, D) observations, in one call
        of the module (clipped to [-1, 1]); see :func:`ccbf_env.runner.run_episodes`."""
        import torch
        from tensordict import TensorDict
        from torchrl.envs.utils import ExplorationType, set_exploration_type

        batch = torch.as_tensor(np.asarray(observations, dtype=np.float32))
        m, n = batch.shape[:2]
        data = TensorDict({self.group: TensorDict({"observation": batch}, batch_size=[m, n])},
                          batch_size=[m])
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            actions = self.module(data)[self.group, "action"]
        return np.clip(actions.numpy().astype(np.float32).reshape(m, n, 2), -1, 1)

    def reset(self, seed: int | None = None) -> None:
        """Nothing to reset: the policy is deterministic and stateless."""


def load_torchrl_policy(path: str | Path, group: str = "agent") -> TorchRLPolicy:
    """Load a policy module saved whole with ``torch.save`` (``policy.pt`` of a BenchMARL run).

    Raises
    ------
    DependencyNotInstalled
        If torch, TensorDict or TorchRL is missing, or a package whose classes the saved
        module holds (BenchMARL for a BenchMARL run's policy).
    ConfigError
        If ``path`` does not exist.
    """
    try:
        import torch
        import torchrl  # noqa: F401  (the module's classes unpickle from it)
    except ImportError as exc:
        raise missing_dependency("loading a TorchRL policy needs torch and TorchRL",
                                 "benchmarl") from exc
    if not Path(path).is_file():
        raise ConfigError(f"no TorchRL policy at {str(path)!r}")
    try:
        module = torch.load(path, weights_only=False, map_location="cpu")
    except ModuleNotFoundError as exc:  # a class of the saved module, e.g. BenchMARL's MLP
        raise missing_dependency(f"loading the TorchRL policy {str(path)!r} needs {exc.name}",
                                 "benchmarl") from exc
    return TorchRLPolicy(module, group)
