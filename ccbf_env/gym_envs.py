"""Single-agent Gymnasium views of the formation environment.

Both are thin wrappers over :class:`ccbf_env.env.FormationEnv` and take the same keywords
(``scenario``, ``shield``, ``shield_config``, ``max_cycles``, ``render_mode``, ...) with the
same defaults: the collaborative shield filters every action unless ``shield="none"`` (the
unfiltered baseline) is passed. They are registered on ``import ccbf_env``:

============================== =================================================================
``ccbf_env/LeaderFormation-v0``  the policy commands the leader ``agent_0``; the followers get
                                 zero nominal commands and are towed by the formation springs
                                 (the paper's setting). Action Box(-1, 1, (2,)); observation the
                                 leader's observation (the parallel env's ``agent_0`` vector).
``ccbf_env/CentralFormation-v0`` one policy commands every robot. Action Box(-1, 1, (2N,)),
                                 robot i's command at [2i, 2i + 2); observation the agents'
                                 observations concatenated in agent order, (N * D,).
============================== =================================================================

``gymnasium.make_vec(id, num_envs=K)`` gives K of either, batched
(:mod:`ccbf_env.vector_envs`). The reward is the shared reward of the parallel env; the
episode ends when it ends (goal: terminated; ``max_cycles``: truncated). ``info`` holds,
stacked over robots in agent order:
``position`` (N, 2) [m], ``velocity`` (N, 2) [m/s], ``u_nominal`` (N, 2) [N], ``u_applied`` (N, 2)
[N], ``contacts`` and ``cost`` (N,) int (:mod:`ccbf_env.cost`) and ``certificates`` (a list of N
certificate dicts). With ``info_format="flat"`` it holds the flat keys of
:meth:`ccbf_env.certificates.CertificateArrays.flat_rows` instead, each stacked into an (N, ...)
array (``certificate_certified`` (N,) bool, ``certificate_correction`` (N, 2), ...).
``contacts_total`` counts the episode's contacts, as on the parallel env (through wrappers:
``env.unwrapped.contacts_total`` or ``env.get_wrapper_attr("contacts_total")``).

>>> import gymnasium, ccbf_env
>>> env = gymnasium.make("ccbf_env/LeaderFormation-v0", shield="none")
>>> observation, info = env.reset(seed=0)
>>> info["position"].shape
(3, 2)
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

import gymnasium
import numpy as np
from numpy.typing import NDArray

from ccbf_env.env import FormationEnv
from ccbf_env.errors import ActionError
from ccbf_env.scenarios import real_array

ObsArray = NDArray[np.float32]


class _FormationGymEnv(gymnasium.Env[ObsArray, ObsArray], ABC):
    """Shared plumbing: the parallel env, seeding, the stacked info and rendering."""

    metadata = {"render_modes": FormationEnv.metadata["render_modes"], "render_fps": 100}

    def __init__(self, render_mode: str | None = None, **kwargs: Any) -> None:
        self.parallel = FormationEnv(render_mode=render_mode, **kwargs)
        self.scenario = self.parallel.scenario
        self.shield = self.parallel.shield
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "render_fps": self.parallel.metadata["render_fps"]}

    @abstractmethod
    def view_observation(self, observations: dict[str, ObsArray]) -> ObsArray:
        """This view's observation from the per-agent observations."""

    @abstractmethod
    def parallel_actions(self, action: Any) -> dict[str, Any]:
        """The parallel env's action dict from this view's action."""

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None,
              ) -> tuple[ObsArray, dict[str, Any]]:
        """Reset; ``seed`` seeds ``np_random`` (one generator with the parallel env) and the
        shield's message-fault generator; without a seed both continue."""
        super().reset(seed=seed)
        if seed is None:
            self.parallel.np_random = self.np_random
        observations, infos = self.parallel.reset(seed=seed, options=options)
        # A seeded reset gave the parallel env a fresh generator from ``seed``: share that one.
        self._np_random = self.parallel.np_random
        return self.view_observation(observations), self._info(infos)

    def step(self, action: Any) -> tuple[ObsArray, float, bool, bool, dict[str, Any]]:
        """One control period; raises :class:`ccbf_env.ActionError` on an invalid action."""
        observations, rewards, terminations, truncations, infos = self.parallel.step(
            self.parallel_actions(action))
        leader = self.parallel.possible_agents[0]
        return (self.view_observation(observations), rewards[leader], terminations[leader],
                truncations[leader], self._info(infos))

    @property
    def contacts_total(self) -> int:
        """Contacts that began in this episode: the parallel env's ``contacts_total``."""
        return self.parallel.contacts_total

    def render(self) -> NDArray[np.uint8] | None:
        """The parallel env's frame (see :meth:`FormationEnv.render`)."""
        return self.parallel.render()

    def close(self) -> None:
        """Close the render window, if any."""
        self.parallel.close()

    def _info(self, infos: dict[str, dict[str, Any]]) -> dict[str, Any]:
        per_agent = [infos[agent] for agent in self.parallel.possible_agents]
        if self.parallel.info_format == "flat":
            return {key: np.stack([np.asarray(agent_info[key]) for agent_info in per_agent])
                    for key in per_agent[0]}
        info: dict[str, Any] = {
            key: np.stack([agent_info[key] for agent_info in per_agent])
            for key in ("position", "velocity", "u_nominal", "u_applied")
        }
        for key in ("contacts", "cost"):
            info[key] = np.array([agent_info[key] for agent_info in per_agent])
        info["certificates"] = [agent_info["certificate"] for agent_info in per_agent]
        return info


class LeaderFormationEnv(_FormationGymEnv):
    """The policy commands the leader; followers are towed by the springs (the paper's setting).

    Action Box(-1, 1, (2,), float32) times ``u_max`` is the leader's nominal force [N];
    observation the leader's observation vector of :class:`ccbf_env.env.FormationEnv`.
    """

    def __init__(self, render_mode: str | None = None, **kwargs: Any) -> None:
        super().__init__(render_mode=render_mode, **kwargs)
        leader = self.parallel.possible_agents[0]
        self.observation_space = self.parallel.observation_space(leader)
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
        self._followers_idle = {agent: np.zeros(2, dtype=np.float32)
                                for agent in self.parallel.possible_agents[1:]}

    def view_observation(self, observations: dict[str, ObsArray]) -> ObsArray:
        return observations[self.parallel.possible_agents[0]]

    def parallel_actions(self, action: Any) -> dict[str, Any]:
        return {self.parallel.possible_agents[0]: action, **self._followers_idle}


class CentralFormationEnv(_FormationGymEnv):
    """One policy commands every robot.

    Action Box(-1, 1, (2N,), float32): robot i's command at indices [2i, 2i + 2), times
    ``u_max`` [N]. Observation: the per-agent observations concatenated in agent order.
    """

    def __init__(self, render_mode: str | None = None, **kwargs: Any) -> None:
        super().__init__(render_mode=render_mode, **kwargs)
        agents = self.parallel.possible_agents
        single = self.parallel.observation_space(agents[0])
        self.observation_space = gymnasium.spaces.Box(
            np.tile(single.low, len(agents)), np.tile(single.high, len(agents)),
            dtype=np.float32)
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (2 * len(agents),),
                                                 dtype=np.float32)

    def view_observation(self, observations: dict[str, ObsArray]) -> ObsArray:
        return np.concatenate([observations[agent] for agent in self.parallel.possible_agents])

    def parallel_actions(self, action: Any) -> dict[str, Any]:
        agents = self.parallel.possible_agents
        try:
            flat = real_array(action)
        except (TypeError, ValueError) as exc:
            raise ActionError(f"action must be numeric, got {action!r}") from exc
        if flat.shape != (2 * len(agents),):
            raise ActionError(f"action must have shape ({2 * len(agents)},), got {flat.shape}")
        return {agent: flat[2 * i:2 * i + 2] for i, agent in enumerate(agents)}
