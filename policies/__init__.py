"""Nominal policies for the formation environment (filled in by later issues).

A policy maps the parallel env's observations to its actions. ``policies`` is a generic
top-level name: import from it explicitly (``from policies import ConstantLeaderPolicy``) so a
clash with another distribution's ``policies`` package shows at once.

>>> from ccbf_env import make_scenario
>>> policy = ConstantLeaderPolicy(make_scenario("paper"))
>>> policy({"agent_0": None, "agent_1": None})["agent_0"]
array([0.93333334, 0.06666667], dtype=float32)
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from ccbf_env.scenarios import Scenario

__all__ = ["ConstantLeaderPolicy", "Policy"]


class Policy(Protocol):
    """Anything that maps observations per agent to actions per agent (Box(-1, 1, (2,)))."""

    def __call__(self, observations: Mapping[str, Any]) -> dict[str, NDArray[np.float32]]:
        """Actions for the agents present in ``observations``."""
        ...


class ConstantLeaderPolicy:
    """The paper's nominal policy: the leader pulls with ``leader_command``, followers idle.

    The leader's action is ``leader_command / u_max`` clipped to [-1, 1] (the env scales actions
    by ``u_max``), every other agent's action is zero.

    Parameters
    ----------
    scenario : gives ``leader_command`` [N] and ``u_max`` [N].
    """

    def __init__(self, scenario: Scenario) -> None:
        self.leader_action = np.clip(scenario.leader_command / scenario.u_max, -1.0, 1.0
                                     ).astype(np.float32)

    def __call__(self, observations: Mapping[str, Any]) -> dict[str, NDArray[np.float32]]:
        """Actions for the agents present in ``observations``."""
        return {agent: self.leader_action.copy() if agent == "agent_0"
                else np.zeros(2, dtype=np.float32) for agent in observations}
