"""Per-step safety summaries of a formation env, and the Gymnasium wrappers that add them.

No torch and no SB3 here: the SB3 adapter (:mod:`training.sb3_vec_env`), the Gymnasium path and
the callbacks (:mod:`training.callbacks`) all read the same ``info["safety"]`` dict, once per env
copy and control period:

================  ===========================================================================
``contact_events``  contacts (robot-obstacle or robot-robot pairs, each once) begun this step
``min_margin``      smallest centre distance minus safety distance [m] over robot-obstacle
                    (``r_io``) and robot-robot (``agent_safety_distance``) pairs; < 0 is a
                    violation; ``inf`` without pairs
``certified``       every robot's shield certificate is ``certified``
``correction``      mean over robots of |correction_i| / u_max (the reward's correction term)
``intervened``      some robot's |correction_i| / u_max exceeds ``INTERVENTION_THRESHOLD``
================  ===========================================================================
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import gymnasium
import numpy as np
from numpy.typing import NDArray

from ccbf_env.env import FormationEnv
from ccbf_env.scenarios import Scenario
from ccbf_env.sim import obstacle_distances, robot_distances

SAFETY_KEY = "safety"
INTERVENTION_THRESHOLD = 1e-6  # |correction| / u_max above which the shield counts as acting
CORRECTION_FEATURES = 2  # the last entries of an agent's observation: correction / u_max


def safety_margin(positions: NDArray[np.float64], scenario: Scenario) -> float:
    """Smallest centre distance minus safety distance [m] over all pairs (``inf`` if none).

    Parameters
    ----------
    positions : (N, 2) robot centres [m].
    scenario : gives the obstacles (x, y, r_io) and ``agent_safety_distance``.
    """
    margin = np.inf
    if scenario.n_obstacles:
        distances = obstacle_distances(positions, scenario.obstacles)
        margin = float(np.min(distances - scenario.obstacles[None, :, 2]))
    if scenario.n_agents > 1:
        margin = min(margin, float(robot_distances(positions).min())
                     - scenario.agent_safety_distance)
    return margin


def step_safety(env: FormationEnv, certificates: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """The ``info["safety"]`` dict (module docstring) of ``env`` after a step.

    Parameters
    ----------
    env : the parallel env, just stepped.
    certificates : the N certificate dicts of that step, in agent order.
    """
    scen = env.scenario
    scaled = np.array([np.linalg.norm(c["correction"]) for c in certificates]) / scen.u_max
    return {
        "contact_events": int(env.sim.contact_events_this_step),
        "min_margin": safety_margin(env.sim.positions, scen),
        "certified": all(bool(c["certified"]) for c in certificates),
        "correction": float(scaled.mean()),
        "intervened": bool(np.any(scaled > INTERVENTION_THRESHOLD)),
    }


def correction_mask(observation_size: int, agent_observation_size: int) -> NDArray[np.bool_]:
    """True at the correction entries of an observation made of whole agent observations.

    Parameters
    ----------
    observation_size : length of the (possibly concatenated) observation.
    agent_observation_size : length D of one agent's observation (its last
        ``CORRECTION_FEATURES`` entries are the correction / u_max).
    """
    if observation_size % agent_observation_size:
        raise ValueError(f"observation size {observation_size} is not a multiple of the agent "
                         f"observation size {agent_observation_size}")
    mask = np.zeros((observation_size // agent_observation_size, agent_observation_size),
                    dtype=bool)
    mask[:, -CORRECTION_FEATURES:] = True
    return mask.ravel()


class SafetyInfo(gymnasium.Wrapper):
    """Adds ``info["safety"]`` each step and ``info["is_success"]`` (goal reached) at the end.

    Wraps the single-agent views of :mod:`ccbf_env.gym_envs` (their ``parallel`` env is read).
    """

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        """Step the wrapped env and add the safety summary to ``info``."""
        observation, reward, terminated, truncated, info = self.env.step(action)
        info[SAFETY_KEY] = step_safety(self.env.unwrapped.parallel, info["certificates"])
        if terminated or truncated:
            info["is_success"] = bool(terminated)
        return observation, reward, terminated, truncated, info


class MaskCorrection(gymnasium.ObservationWrapper):
    """Zeros the correction entries of every agent block of a single-agent view's observation."""

    def __init__(self, env: gymnasium.Env) -> None:
        super().__init__(env)
        parallel = env.unwrapped.parallel
        agent_size = parallel.observation_space(parallel.possible_agents[0]).shape[0]
        self.mask = correction_mask(env.observation_space.shape[0], agent_size)

    def observation(self, observation: NDArray[np.float32]) -> NDArray[np.float32]:
        """A copy of ``observation`` with the correction entries set to 0."""
        masked = observation.copy()
        masked[self.mask] = 0.0
        return masked
