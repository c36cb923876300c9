"""A uniformly random policy: the baseline that shows what a shield does to arbitrary commands."""

from __future__ import annotations

from typing import Any

import numpy as np

from ccbf_env.errors import ConfigError
from policies.base import Action, PerAgentPolicy


class RandomPolicy(PerAgentPolicy):
    """Every agent draws its action uniformly from [-scale, scale]^2 at every step.

    Assumes nothing about the observation (it is ignored). The draws come from a numpy
    generator reseeded by :meth:`reset`, one pair per agent in the order of the observation
    dict, so an episode is reproducible from its seed.

    Parameters
    ----------
    scale : half-width of the action box sampled, in (0, 1].
    seed : seed of the generator until the first :meth:`reset`.

    Raises
    ------
    ConfigError
        If ``scale`` is not in (0, 1].
    """

    def __init__(self, scale: float = 1.0, seed: int | None = None) -> None:
        if not 0 < scale <= 1:
            raise ConfigError(f"scale must be in (0, 1], got {scale!r}")
        self.scale = float(scale)
        self.rng = np.random.default_rng(seed)

    def act(self, agent: str, observation: Any) -> Action:
        """A uniform draw in [-scale, scale]^2."""
        return self.rng.uniform(-self.scale, self.scale, size=2).astype(np.float32)

    def reset(self, seed: int | None = None) -> None:
        """Reseed the generator (``None``: fresh entropy)."""
        self.rng = np.random.default_rng(seed)
