"""Nominal policies for the formation environment.

A policy maps the parallel env's observation dict to its action dict and has ``reset(seed)``
(:class:`Policy`). ``policies`` is a generic top-level name: import from it explicitly
(``from policies import ConstantLeaderPolicy``) so a clash with another distribution's
``policies`` package shows at once. Importing it never loads torch (:mod:`policies.sb3` imports
stable-baselines3 only when a model is loaded, :mod:`policies.rllib` Ray only when a
checkpoint is loaded, :mod:`policies.torchrl` TorchRL only when a policy is loaded).

=====================  ============================================================  ========
name                   policy                                                        reads
=====================  ============================================================  ========
``constant_leader``    :class:`ConstantLeaderPolicy`: the paper's constant pull       nothing
``goal_seeking``       :class:`GoalSeekingLeaderPolicy`: saturated PD leader, towed   own obs
                       followers
``consensus``          :class:`ConsensusFormationPolicy`: every robot tracks its      all obs
                       slot in a line, column, wedge, circle or grid
``random``             :class:`RandomPolicy`: uniform actions                         nothing
``sb3``                :func:`load_sb3_policy`: a trained SB3 model, shared           own obs
``rllib``              :func:`load_rllib_policy`: an RLlib checkpoint, shared or      own obs
                       leader / follower
``torchrl``            :func:`load_torchrl_policy`: a TorchRL policy module (a         own obs
                       BenchMARL run's ``policy.pt``), shared
=====================  ============================================================  ========

>>> from ccbf_env import make_scenario
>>> policy = ConstantLeaderPolicy(make_scenario("paper"))
>>> policy({"agent_0": None, "agent_1": None})["agent_0"]
array([0.93333334, 0.06666667], dtype=float32)
>>> make_policy("consensus", make_scenario("paper"), shape="line").offsets.shape
(3, 2)
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from ccbf_env.errors import ConfigError
from ccbf_env.scenarios import Scenario
from policies.base import PerAgentPolicy, Policy
from policies.consensus import SHAPES, ConsensusFormationPolicy, formation_shape
from policies.leader import ConstantLeaderPolicy, GoalSeekingLeaderPolicy
from policies.random_policy import RandomPolicy
from policies.rllib import RLlibPolicy, load_rllib_policy
from policies.sb3 import SB3Policy, load_sb3_policy
from policies.torchrl import TorchRLPolicy, load_torchrl_policy

__all__ = [
    "POLICIES", "SHAPES", "ConsensusFormationPolicy", "ConstantLeaderPolicy",
    "GoalSeekingLeaderPolicy", "PerAgentPolicy", "Policy", "RLlibPolicy", "RandomPolicy",
    "SB3Policy", "TorchRLPolicy", "formation_shape", "load_rllib_policy", "load_sb3_policy",
    "load_torchrl_policy", "make_policy",
]

POLICIES: dict[str, Callable[..., Policy]] = {
    "constant_leader": ConstantLeaderPolicy,
    "goal_seeking": GoalSeekingLeaderPolicy,
    "consensus": ConsensusFormationPolicy,
    "random": lambda scenario, **params: RandomPolicy(**params),
    "sb3": lambda scenario, path, **params: load_sb3_policy(path, **params),
    "rllib": lambda scenario, path, **params: load_rllib_policy(path, **params),
    "torchrl": lambda scenario, path, **params: load_torchrl_policy(path, **params),
}
"""Policy name -> factory ``(scenario, **params) -> Policy``."""


def make_policy(name: str, scenario: Scenario, **params: Any) -> Policy:
    """Build the policy ``name`` of :data:`POLICIES` for ``scenario``.

    Raises
    ------
    ConfigError
        If the name is unknown or a parameter is not accepted (the message names it).
    """
    if name not in POLICIES:
        raise ConfigError(f"unknown policy {name!r}; choose from {sorted(POLICIES)}")
    try:
        return POLICIES[name](scenario, **params)
    except TypeError as exc:  # an unknown or missing keyword: name it instead of a traceback
        raise ConfigError(f"policy {name!r}: {exc}") from exc
