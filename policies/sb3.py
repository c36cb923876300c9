"""A trained stable-baselines3 model as a policy, shared by all agents (parameter sharing).

stable-baselines3 and torch come with the ``train`` extra and are imported only when a model is
loaded, so ``import policies`` stays light.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from ccbf_env.errors import ConfigError, missing_dependency
from policies.base import Action


class SB3Policy:
    """One SB3 model applied to every agent's own observation.

    The observations of the agents present are stacked in the dict's order into one (n, D)
    batch, ``model.predict`` maps them to (n, 2) actions, which are clipped to [-1, 1]. The
    model must take one agent's observation (D,) of :class:`ccbf_env.env.FormationEnv` (same
    ``n_obs_neighbors`` and ``n_obs_obstacles``) and return a (2,) action: the model of a
    parameter-shared multi-agent training. Recurrent policies are not supported (no state is
    carried between calls).

    Parameters
    ----------
    model : a loaded SB3 algorithm (``PPO``, ``SAC``, ...), anything with ``predict``.
    deterministic : use the mean action (default) instead of sampling.
    """

    def __init__(self, model: Any, deterministic: bool = True) -> None:
        self.model = model
        self.deterministic = bool(deterministic)

    def __call__(self, observations: Mapping[str, Any]) -> dict[str, Action]:
        """Actions for the agents present in ``observations``."""
        agents = list(observations)
        batch = np.stack([np.asarray(observations[a], dtype=np.float32) for a in agents])
        actions, _ = self.model.predict(batch, deterministic=self.deterministic)
        actions = np.clip(np.asarray(actions, dtype=np.float32).reshape(len(agents), 2), -1, 1)
        return {agent: actions[k] for k, agent in enumerate(agents)}

    def batch_actions(self, observations: Any) -> np.ndarray:
        """(M, N, 2) actions of M formations from their (M, N, D) observations, in one
        ``model.predict`` of M * N rows (clipped to [-1, 1]); see
        :func:`ccbf_env.runner.run_episodes`."""
        batch = np.asarray(observations, dtype=np.float32)
        m, n = batch.shape[:2]
        actions, _ = self.model.predict(batch.reshape(m * n, -1),
                                        deterministic=self.deterministic)
        return np.clip(np.asarray(actions, dtype=np.float32).reshape(m, n, 2), -1, 1)

    def reset(self, seed: int | None = None) -> None:
        """Seed SB3's (global: torch, numpy, random) generators when sampling actions."""
        if seed is not None and not self.deterministic:
            self.model.set_random_seed(seed)


class SB3ViewPolicy:
    """An SB3 model trained on a Gymnasium view (:mod:`ccbf_env.gym_envs`) as a policy of the
    view's parallel env.

    The observation dict is turned into the view's observation, ``model.predict`` gives the
    view's action, and the view turns it into the action dict, exactly as the view does when it
    is stepped. Run it in ``view.parallel``.

    Parameters
    ----------
    model : a loaded SB3 algorithm trained on the view.
    view : the (unwrapped) ``LeaderFormationEnv`` or ``CentralFormationEnv``.
    deterministic : use the mean action (default) instead of sampling.
    """

    def __init__(self, model: Any, view: Any, deterministic: bool = True) -> None:
        self.model = model
        self.view = view
        self.deterministic = bool(deterministic)

    def __call__(self, observations: Mapping[str, Any]) -> dict[str, Action]:
        """Actions of every agent from the view's action for ``observations``."""
        action, _ = self.model.predict(self.view.view_observation(observations),
                                       deterministic=self.deterministic)
        return self.view.parallel_actions(action)

    def batch_actions(self, observations: Any) -> np.ndarray:
        """(M, N, 2) actions of M formations from their (M, N, D) observations: the M view
        observations in one ``model.predict``, each view action turned into the agents'
        actions; see :func:`ccbf_env.runner.run_episodes`."""
        agents = self.view.parallel.possible_agents
        views = np.stack([self.view.view_observation(dict(zip(agents, formation, strict=True)))
                          for formation in observations])
        actions, _ = self.model.predict(views, deterministic=self.deterministic)
        return np.stack([np.asarray([parallel[agent] for agent in agents], dtype=np.float64)
                         for parallel in map(self.view.parallel_actions, actions)])

    def reset(self, seed: int | None = None) -> None:
        """Seed SB3's generators when sampling actions."""
        if seed is not None and not self.deterministic:
            self.model.set_random_seed(seed)


def load_sb3_policy(path: str | Path, algo: str = "PPO", deterministic: bool = True,
                    device: str = "cpu") -> SB3Policy:
    """Load a saved SB3 model (``model.save(path)``) as a parameter-shared policy.

    Parameters
    ----------
    path : the ``.zip`` written by ``model.save``.
    algo : the SB3 algorithm class that saved it (``PPO``, ``A2C``, ``SAC``, ``TD3``, ``DDPG``).
    deterministic : see :class:`SB3Policy`.
    device : torch device to load onto.

    Raises
    ------
    DependencyNotInstalled
        If stable-baselines3 is missing.
    ConfigError
        If ``algo`` is not an SB3 algorithm or ``path`` does not exist.
    """
    try:
        import stable_baselines3
    except ImportError as exc:
        raise missing_dependency("loading an SB3 model needs stable-baselines3",
                                 "train") from exc
    algorithms = ("PPO", "A2C", "SAC", "TD3", "DDPG")
    if algo not in algorithms:
        raise ConfigError(f"algo must be one of {list(algorithms)}, got {algo!r}")
    if not (Path(path).exists() or Path(f"{path}.zip").exists()):  # SB3 appends .zip
        raise ConfigError(f"no SB3 model at {str(path)!r}")
    model = getattr(stable_baselines3, algo).load(str(path), device=device)
    return SB3Policy(model, deterministic=deterministic)
