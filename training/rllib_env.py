"""The RLlib env runner's formations, stepped as one batched core.

RLlib 2.61's ``MultiAgentEnvRunner`` builds its ``num_envs_per_env_runner`` env copies as a
``SyncVectorMultiAgentEnv``: separate envs stepped in a Python loop, with no vector entry point
to swap in. :class:`FormationEnvRunner` is that runner with :meth:`~FormationEnvRunner.make_env`
replaced: its env is :class:`RLlibFormationVectorEnv`, K formations of one
:class:`ccbf_env.batch.FormationBatch` (built by :func:`ccbf_env.env.make_core`), so one
``step`` filters every robot of every copy in array passes and runs the shield's solvers only
where they are needed. Everything else (episodes, connectors, callbacks, metrics) is RLlib's.

Copy c behaves as a :class:`ccbf_env.env.FormationEnv` of the same keywords seeded ``seed + c``
at the first reset (``seed`` is the runner's: RLlib gives runner w ``config.seed + w``, so the
copies of neighbouring runners share seeds when they hold several copies, as with RLlib's own
vector env), under RLlib's ``"next_step"`` autoreset: the step after an episode's end
restarts that copy (its actions are ignored; rewards 0, terminated and truncated False) and
returns the new episode's first observations and infos, as ``SyncVectorMultiAgentEnv`` does.
Tested to be bit for bit the same observations, rewards and episode ends as K single envs.

**Infos** carry only what the training reads, so no per-robot dicts are built: the leader's
(``agent_0``'s) info holds ``info["safety"]`` (:func:`training.safety.batch_safety`, the SB3
path's dict) every step and, at an episode's last step, ``info["episode_record"]`` (the record
of :mod:`training.safety`); every other info is empty, and so are the infos of a reset.
Per-formation states are the batched core's arrays (``env.core``: ``positions``,
``velocities``, ``u_applied``, ...).
"""

from __future__ import annotations

import logging
import warnings
from typing import Any

import gymnasium
import numpy as np
from numpy.typing import NDArray
from ray.rllib.callbacks.utils import make_callback
from ray.rllib.env.env_context import EnvContext
from ray.rllib.env.multi_agent_env import MultiAgentEnv
from ray.rllib.env.multi_agent_env_runner import MultiAgentEnvRunner
from ray.rllib.env.vector.vector_multi_agent_env import VectorMultiAgentEnv

from ccbf_env.actions import stacked_actions
from ccbf_env.env import make_core
from ccbf_env.errors import ActionError, ConfigError, ShieldWarning
from ccbf_env.observations import ObservationLayout, observation_bounds
from ccbf_env.vector_envs import sub_env_seeds
from policies.rllib import LEADER_AGENT
from training.safety import SAFETY_KEY, EpisodeRecorder, batch_safety, safety_dicts

logger = logging.getLogger(__name__)

EPISODE_KEY = "episode_record"  # the leader's info at an episode's last step
AUTORESET_MODE = "next_step"  # the only mode RLlib 2.61's multi-agent runner steps


class FormationCopy(MultiAgentEnv):
    """What RLlib's runner reads of env copy c (``env.envs[c].unwrapped``): the agents and
    their spaces. The copies are stepped only together, by :class:`RLlibFormationVectorEnv`."""

    def __init__(self, agents: list[str], observation_space: gymnasium.spaces.Box,
                 action_space: gymnasium.spaces.Box) -> None:
        super().__init__()
        self.possible_agents = list(agents)
        self.agents = list(agents)
        self.observation_spaces = dict.fromkeys(agents, observation_space)
        self.action_spaces = dict.fromkeys(agents, action_space)


class RLlibFormationVectorEnv(VectorMultiAgentEnv):
    """K formation env copies as one RLlib ``VectorMultiAgentEnv`` (module docstring).

    Parameters
    ----------
    env_config : keywords of :class:`ccbf_env.env.FormationEnv`, plus ``mask_correction``
        (zero the correction entries of every observation: the correction feedback switched
        off).
    num_envs : K, the env copies.
    """

    metadata: dict[str, Any] = {"autoreset_mode": AUTORESET_MODE}

    def __init__(self, env_config: dict[str, Any], num_envs: int = 1) -> None:
        super().__init__()
        if not isinstance(num_envs, (int, np.integer)) or isinstance(num_envs, bool) or (
                num_envs < 1):
            raise ConfigError(f"num_envs must be an integer >= 1, got {num_envs!r}")
        kwargs = dict(env_config)
        self.mask_correction = bool(kwargs.pop("mask_correction", False))
        if kwargs.pop("render_mode", None) is not None:
            raise ConfigError("render_mode: the RLlib env copies do not render (render a "
                              "FormationEnv of the same keywords)")
        if kwargs.pop("info_format", "nested") not in ("nested", "flat"):
            raise ConfigError("info_format must be 'nested' or 'flat' (the RLlib env's infos "
                              "are its own either way)")
        self.core = make_core(int(num_envs), **kwargs)
        self.num_envs = int(num_envs)
        self.scenario = self.core.scenario
        self.possible_agents = [f"agent_{i}" for i in range(self.scenario.n_agents)]
        low, high = observation_bounds(self.scenario, self.core.n_obs_neighbors,
                                       self.core.n_obs_obstacles)
        observation_space = gymnasium.spaces.Box(low, high, dtype=np.float32)
        action_space = gymnasium.spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
        self.envs = [FormationCopy(self.possible_agents, observation_space, action_space)
                     for _ in range(self.num_envs)]
        self.single_observation_spaces = dict(self.envs[0].observation_spaces)
        self.single_action_spaces = dict(self.envs[0].action_spaces)
        self.single_observation_space = gymnasium.spaces.Dict(self.single_observation_spaces)
        self.single_action_space = gymnasium.spaces.Dict(self.single_action_spaces)
        self._correction = ObservationLayout(self.core.n_obs_neighbors,
                                             self.core.n_obs_obstacles).correction
        self._autoreset = np.zeros(self.num_envs, dtype=bool)
        self._recorders = [EpisodeRecorder() for _ in range(self.num_envs)]

    def reset(self, *, seed: int | list[int | None] | None = None,
              options: dict[str, Any] | None = None,
              ) -> tuple[list[dict[str, NDArray[np.float32]]], list[dict[str, Any]]]:
        """Reset every copy: copy c with ``seed + c`` (an int), ``seed[c]`` (a list) or its
        generators continued (None); ``options`` are accepted, unused."""
        for c, copy_seed in enumerate(sub_env_seeds(seed, self.num_envs)):
            self.core.reset(c, copy_seed)
        self._autoreset[:] = False
        self._recorders = [EpisodeRecorder() for _ in range(self.num_envs)]
        return self._observations(), [self._empty_infos() for _ in range(self.num_envs)]

    def step(self, actions: list[dict[str, Any]]) -> tuple[list[dict[str, Any]], ...]:
        """One control period of every copy, or its restart after its episode ended."""
        core, agents = self.core, self.possible_agents
        restarting = self._autoreset
        stepping = ~restarting
        commands = core.checked_actions(self._commands(actions, stepping), stepping)
        for c in np.flatnonzero(restarting).tolist():
            core.reset(c)
            self._recorders[c] = EpisodeRecorder()
        result = core.step(commands, active=stepping)
        terminated = result.terminated & stepping
        truncated = result.truncated & stepping
        safety = safety_dicts(batch_safety(self.scenario, core.positions, result.contact_events,
                                           result.shield.certificates.certified,
                                           result.shield.corrections, core.costs()))
        rewards_out, terminated_out, truncated_out, infos_out = [], [], [], []
        for c, (reward, reached, cut, live) in enumerate(zip(
                result.rewards.tolist(), terminated.tolist(), truncated.tolist(),
                stepping.tolist(), strict=True)):
            infos = self._empty_infos()
            if live:
                recorder = self._recorders[c]
                recorder.step(safety[c], reward)
                infos[LEADER_AGENT][SAFETY_KEY] = safety[c]
                if reached or cut:
                    infos[LEADER_AGENT][EPISODE_KEY] = recorder.record(finished=reached)
            else:
                reward = 0.0
            rewards_out.append(dict.fromkeys(agents, reward))
            terminated_out.append({**dict.fromkeys(agents, reached), "__all__": reached})
            truncated_out.append({**dict.fromkeys(agents, cut), "__all__": cut})
            infos_out.append(infos)
        self._autoreset = terminated | truncated
        return self._observations(), rewards_out, terminated_out, truncated_out, infos_out

    def close_extras(self, **kwargs: Any) -> None:
        """Close the renderer, if any."""
        core = getattr(self, "core", None)  # None when __init__ raised
        if core is not None:
            core.close()

    # -- internals ------------------------------------------------------------------------------
    def _empty_infos(self) -> dict[str, dict[str, Any]]:
        return {agent: {} for agent in self.possible_agents}

    def _observations(self) -> list[dict[str, NDArray[np.float32]]]:
        observations = self.core.observations()  # a new (K, N, D) array: its rows are kept
        if self.mask_correction:
            observations[:, :, self._correction] = 0.0
        return [dict(zip(self.possible_agents, rows, strict=True)) for rows in observations]

    def _commands(self, actions: Any, stepping: NDArray[np.bool_]) -> NDArray[np.float64]:
        """(K, N, 2) float64 actions from one {agent: action} dict per copy (a restarting
        copy's is ignored); an ActionError names the copy and the agent."""
        if not isinstance(actions, (list, tuple)) or len(actions) != self.num_envs:
            raise ActionError(f"actions must be a list of {self.num_envs} dicts (one per env "
                              f"copy), got {type(actions).__name__}"
                              + (f" of {len(actions)}" if hasattr(actions, "__len__") else ""))
        agents = self.possible_agents
        zero = np.zeros((len(agents), 2))
        rows = []
        for c, (action, live) in enumerate(zip(actions, stepping.tolist(), strict=True)):
            if not live:
                rows.append(zero)
                continue
            if not isinstance(action, dict) or action.keys() != set(agents):
                keys = sorted(action, key=str) if isinstance(action, dict) else action
                raise ActionError(f"env copy {c}: actions must be a dict with one (2,) action "
                                  f"for each of {agents}, got {keys!r}")
            rows.append(stacked_actions(action, agents, f"env copy {c}, "))
        return np.stack(rows)


class FormationEnvRunner(MultiAgentEnvRunner):
    """RLlib's ``MultiAgentEnvRunner`` whose env is :class:`RLlibFormationVectorEnv` (module
    docstring); set with ``config.env_runners(env_runner_cls=FormationEnvRunner)``. The
    env config is ``config.env_config``; ``config.env`` is not read."""

    def make_env(self) -> None:
        """Build the ``num_envs_per_env_runner`` batched copies (in place of RLlib's
        ``make_vec``, which steps separate envs one by one) and call the
        ``on_environment_created`` callbacks, as RLlib's runner does; a remote runner's
        process ignores :class:`ccbf_env.ShieldWarning` from then on."""
        if self.worker_index:  # a remote runner's own process (the driver's runner is 0)
            # Uncertified steps are counted (the safety record), not warned once per episode
            # in every runner process; the driver ignores them while it trains.
            warnings.filterwarnings("ignore", category=ShieldWarning)
        if self.env is not None:
            try:
                self.env.close()
            except Exception as exc:  # as RLlib's make_env: recreating matters more
                logger.warning("closing the old env copies failed: %s", exc)
        env_context = EnvContext(dict(self.config.env_config), worker_index=self.worker_index,
                                 num_workers=self.config.num_env_runners,
                                 remote=self.config.remote_worker_envs)
        self.env = RLlibFormationVectorEnv(dict(env_context),
                                           self.config.num_envs_per_env_runner)
        self.num_envs = self.env.num_envs
        self._needs_initial_reset = True
        make_callback("on_environment_created", callbacks_objects=self._callbacks,
                      callbacks_functions=self.config.callbacks_on_environment_created,
                      kwargs={"env_runner": self, "metrics_logger": self.metrics,
                              "env": self.env, "env_context": env_context})
