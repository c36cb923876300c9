"""The PettingZoo formation environment: the batched core (:mod:`ccbf_env.batch`) with one
formation, behind PettingZoo's per-agent dicts."""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from gymnasium.utils import EzPickle
from numpy.typing import NDArray
from pettingzoo import ParallelEnv

from ccbf_env.actions import diagnose_actions, stacked_actions  # noqa: F401  (re-exported)
from ccbf_env.batch import DIVERGED, INIT_NOISE_ATTEMPTS, FormationBatch  # noqa: F401
from ccbf_env.cbf.config import ShieldConfig
from ccbf_env.certificates import (  # noqa: F401  (re-exported: the flat-info codes)
    FLAT_CODES,
    FLAT_DROPPED,
    FLAT_OPTIONAL,
    UNKNOWN_CODE,
    Certificate,
    CertificateArrays,
)
from ccbf_env.errors import ActionError, ConfigError
from ccbf_env.observations import (  # noqa: F401  (re-exported: the env's public names)
    UNBOUNDED,
    ObservationLayout,
    agent_observations,
    batch_observations,
    observation_bounds,
    observation_size,
)
from ccbf_env.rewards import (  # noqa: F401  (re-exported: the env's public names)
    REWARD_KEYS,
    RewardWeights,
    goal_distance,
    rest_length_error,
)
from ccbf_env.scenarios import Scenario, make_scenario
from ccbf_env.shield import CustomShieldBatch, SafetyShield, ShieldBatch
from ccbf_env.sim import FormationWorld

FloatArray = NDArray[np.float64]

INFO_FORMATS: tuple[str, ...] = ("nested", "flat")


def make_core(n_formations: int, scenario: str | Scenario = "paper",
              shield: str = "collaborative", shield_config: ShieldConfig | str | None = None,
              max_cycles: int | None = None, n_obs_neighbors: int = 4, n_obs_obstacles: int = 4,
              init_noise: float = 0.0, **kwargs: Any) -> FormationBatch:
    """The :class:`~ccbf_env.batch.FormationBatch` of K formations for the keywords of
    :class:`FormationEnv` (the reward weights among ``kwargs``, the rest to
    ``make_scenario``): the one place that turns those keywords into a scenario, a shield and
    reward weights, for the PettingZoo env and the vector envs alike."""
    weights = RewardWeights(**{key: kwargs.pop(key) for key in REWARD_KEYS if key in kwargs})
    if max_cycles is not None:
        kwargs["max_cycles"] = max_cycles
    scen = make_scenario(scenario, **kwargs)
    return FormationBatch(scen, ShieldBatch(scen, shield, shield_config, n_formations),
                          n_obs_neighbors, n_obs_obstacles, init_noise, weights)


class FormationEnv(ParallelEnv, EzPickle):
    """Robot formation led through obstacles under a collaborative CBF safety shield.

    ## Description

    N robots are coupled by virtual springs and dampers (a formation) and pushed by command
    forces through a field of static obstacles, simulated with Pymunk. Every command passes a
    safety shield (:class:`ccbf_env.SafetyShield`) before it is applied. This is the setting of
    B. Butler, C. Leung, P. E. Pare, "Collaborative Safe Formation Control for Coupled
    Multi-Agent Systems", arXiv:2311.11156, 2023: the formation force is
    a_i^f = (1/m_i)[sum_j k_ij (1 - R_ij/L_ij)(p_j - p_i) - b_i v_i], the command is added on top.

    ## Agents

    ``agent_0 ... agent_{N-1}``; ``agent_0`` is the leader (in the paper it alone receives a
    nominal pull; the followers are towed by the springs). All agents act simultaneously.

    ## Action Space

    ``Box(-1, 1, (2,), float32)`` per agent. The action times ``scenario.u_max`` is the nominal
    command force u_nominal [N] (x, y), added on top of the formation force. Actions outside the
    box are clipped to it; NaN or inf, a wrong shape, anything but real numbers (a string,
    even ``"1"``, or a complex number), or an unknown or missing agent raise
    :class:`ccbf_env.ActionError` naming the agent, before anything is simulated.

    ## Observation Space

    ``Box`` of float32 per agent, size D = 4 + 5k + 4m + 2 (k = ``n_obs_neighbors``, m =
    ``n_obs_obstacles``; D = 42 by default). Robots and obstacles are those within
    ``sensing_radius`` of the agent (centre distance; everything if None), nearest first,
    zero-padded with mask 0. R below is the sensing radius, F the largest float32 (unbounded).

    | Index              | Observation                                   | Unit | Min | Max |
    |--------------------|-----------------------------------------------|------|-----|-----|
    | 0-1                | own velocity v_i                              | m/s  | -F  | F   |
    | 2-3                | goal - p_i (own position to goal; 0 if none)  | m    | -F  | F   |
    | 4+5s+(0-1)         | neighbour s: p_j - p_i                        | m    | -R  | R   |
    | 4+5s+(2-3)         | neighbour s: v_j - v_i                        | m/s  | -F  | F   |
    | 4+5s+4             | neighbour s: mask (1 sensed, 0 padding)       |      | 0   | 1   |
    | 4+5k+4s+(0-1)      | obstacle s: p_o - p_i                         | m    | -R  | R   |
    | 4+5k+4s+2          | obstacle s: safety distance r_io              | m    | 0   | F   |
    | 4+5k+4s+3          | obstacle s: mask                              |      | 0   | 1   |
    | D-2, D-1           | last safety correction / u_max                |      | -F  | F   |

    ``state()`` is the global state: all positions then all velocities, float32 (4N,).

    ## Rewards

    Shared by all agents (cooperative). With d_t the distance of the formation centroid to the
    goal, e_t the RMS over formation edges of L_ij - R_ij, u the applied and c the correction
    forces, n_t the contacts (robot-obstacle and robot-robot pairs) that began this step::

        r_t = w_progress (d_{t-1} - d_t)
              - dt [w_formation e_t + w_effort mean_i |u_i / u_max|^2
                    + w_correction mean_i |c_i / u_max|]
              - w_contact n_t + w_goal [goal reached]

    Without a goal the progress and goal terms are 0. Defaults: w_progress 1 per m,
    w_formation 1 per m s, w_effort 0.1 per s, w_correction 1 per s, w_contact 10, w_goal 10.

    ## Safety layer and info keys

    Each step the shield (``env.shield``, a :class:`ccbf_env.SafetyShield`; the batched core
    filters through its :class:`ccbf_env.shield.ShieldBatch`) turns the nominal commands into
    the applied ones, ``u_applied = u_nominal - correction``. The default is the paper's
    collaborative shield, so every action is certified unless asked otherwise;
    ``shield="none"`` is the unfiltered baseline (it applies the nominal command).
    ``infos[agent]`` (at reset too) holds ``position`` (2,) [m], ``velocity`` (2,) [m/s],
    ``u_nominal`` (2,) [N], ``u_applied`` (2,) [N], ``contacts`` (int, contacts of this robot
    that began this step), ``cost`` (int, the safe-RL cost of :mod:`ccbf_env.cost`: 1 if a
    contact of this robot began this step or it ends the step inside a safety distance, as
    Safety-Gymnasium's ``cost``) and ``certificate`` (:meth:`ccbf_env.Certificate.to_dict`:
    certified, converged, feasible, rounds, gamma, min_h, correction, fallback, messages, ...).
    At reset the commands are zero and the certificate is that of a ``shield="none"`` step
    (``CertificateArrays.unfiltered``: not certified, termination ``"none"``, failure
    ``"unfiltered"``), in every info format and in the vector env.
    ``contacts_total`` counts the contacts of the episode. ``step_timings`` holds the wall time
    [s] of the last step's ``physics`` and of its shield call as the shield reports it
    (``shield_rows``, ``shield_solve``, ``shield_total``; :class:`ccbf_env.ShieldOutput`), so
    nothing needs wrapping to time a step; empty at reset.

    With ``info_format="flat"`` each agent's info holds only numeric, bool and array leaves under
    flat keys (:meth:`CertificateArrays.flat_rows`): the certificate's fields become
    ``certificate_certified``, ``certificate_rounds``, ..., its strings integer codes
    (:data:`FLAT_CODES`), a None gamma or min_h 0.0 with ``certificate_has_gamma`` /
    ``certificate_has_min_h`` False, and the free-text ``message`` is left out. Libraries that turn
    infos into tensors (TorchRL's ``PettingZooWrapper``) need this form; see ``docs/ecosystem.md``.

    ## Starting State

    ``scenario.initial_positions`` and ``initial_velocities`` (the paper: (-12, 0), (-15, 2),
    (-15, -2), at rest). With ``init_noise > 0`` every coordinate is jittered uniformly by
    +-init_noise m from ``np_random`` (seeded by ``reset(seed=...)``), redrawn until every
    initial safety distance holds.

    ## Episode End

    All agents end together:

    1. Termination: the formation centroid is within ``scenario.goal_radius`` of the goal (a
       scenario without a goal, such as ``"gate"``, never terminates).
    2. Truncation: ``max_cycles`` control periods have elapsed.

    ## Arguments

    | Parameter          | Type                    | Default         | Description              |
    |--------------------|-------------------------|-----------------|--------------------------|
    | scenario           | str or Scenario         | "paper"         | name in ``SCENARIOS``,   |
    |                    |                         |                 | or one                   |
    | shield             | str                     | "collaborative" | a mode in                |
    |                    |                         |                 | ``SHIELD_MODES``;        |
    |                    |                         |                 | "none": no filter        |
    | shield_config      | ShieldConfig, str, None | None            | options or a preset name |
    | max_cycles         | int or None             | None            | episode length (None:    |
    |                    |                         |                 | the scenario's)          |
    | render_mode        | str or None             | None            | "human" or "rgb_array"   |
    | n_obs_neighbors    | int                     | 4               | robot slots k            |
    | n_obs_obstacles    | int                     | 4               | obstacle slots m         |
    | init_noise         | float                   | 0.0             | start jitter [m]         |
    | progress_weight    | float                   | 1.0             | w_progress [1/m]         |
    | formation_weight   | float                   | 1.0             | w_formation [1/(m s)]    |
    | effort_weight      | float                   | 0.1             | w_effort [1/s]           |
    | correction_weight  | float                   | 1.0             | w_correction [1/s]       |
    | contact_penalty    | float                   | 10.0            | w_contact per contact    |
    | goal_bonus         | float                   | 10.0            | w_goal on reaching goal  |
    | info_format        | str                     | "nested"        | "nested" or "flat" infos |
    | **scenario_overrides |                       |                 | to ``make_scenario``     |
    |                    |                         |                 | (``n_agents``, ``shape``,|
    |                    |                         |                 | ``seed``, ...)           |

    >>> from ccbf_env.formation_v0 import parallel_env
    >>> env = parallel_env(scenario="paper", shield="none")
    >>> observations, infos = env.reset(seed=0)
    >>> observations["agent_0"].shape
    (42,)

    ## Version History

    * v0: initial version. The default ``shield`` is ``"collaborative"``; earlier checkouts
      defaulted to ``"none"``, which ``shield="none"`` still gives.
    """

    metadata = {
        "name": "formation_v0",
        "render_modes": ["human", "rgb_array"],
        "render_fps": 100,
        "is_parallelizable": True,
    }

    def __init__(
        self,
        scenario: str | Scenario = "paper",
        shield: str = "collaborative",
        shield_config: ShieldConfig | str | None = None,
        max_cycles: int | None = None,
        render_mode: str | None = None,
        n_obs_neighbors: int = 4,
        n_obs_obstacles: int = 4,
        init_noise: float = 0.0,
        progress_weight: float = RewardWeights.progress_weight,
        formation_weight: float = RewardWeights.formation_weight,
        effort_weight: float = RewardWeights.effort_weight,
        correction_weight: float = RewardWeights.correction_weight,
        contact_penalty: float = RewardWeights.contact_penalty,
        goal_bonus: float = RewardWeights.goal_bonus,
        info_format: str = "nested",
        **scenario_overrides: Any,
    ) -> None:
        EzPickle.__init__(
            self, scenario=scenario, shield=shield, shield_config=shield_config,
            max_cycles=max_cycles, render_mode=render_mode, n_obs_neighbors=n_obs_neighbors,
            n_obs_obstacles=n_obs_obstacles, init_noise=init_noise,
            progress_weight=progress_weight, formation_weight=formation_weight,
            effort_weight=effort_weight, correction_weight=correction_weight,
            contact_penalty=contact_penalty, goal_bonus=goal_bonus, info_format=info_format,
            **scenario_overrides,
        )
        if info_format not in INFO_FORMATS:
            raise ConfigError(f"info_format must be one of {list(INFO_FORMATS)}, got "
                              f"{info_format!r}")
        self.info_format = info_format
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ConfigError(f"render_mode must be None or one of "
                              f"{self.metadata['render_modes']}, got {render_mode!r}")
        self.render_mode = render_mode
        self.core = make_core(
            1, scenario=scenario, shield=shield, shield_config=shield_config,
            max_cycles=max_cycles, n_obs_neighbors=n_obs_neighbors,
            n_obs_obstacles=n_obs_obstacles, init_noise=init_noise,
            progress_weight=progress_weight, formation_weight=formation_weight,
            effort_weight=effort_weight, correction_weight=correction_weight,
            contact_penalty=contact_penalty, goal_bonus=goal_bonus, **scenario_overrides)
        self.scenario = self.core.scenario
        self._shield = SafetyShield.of(self.core.shield)
        self.reward_weights = self.core.reward_weights
        self.n_obs_neighbors = self.core.n_obs_neighbors
        self.n_obs_obstacles = self.core.n_obs_obstacles
        self.observation_layout = ObservationLayout(self.n_obs_neighbors, self.n_obs_obstacles)
        self.init_noise = self.core.init_noise
        self.metadata = {**self.metadata, "render_fps": round(1.0 / self.scenario.dt)}

        n = self.scenario.n_agents
        self.possible_agents = [f"agent_{i}" for i in range(n)]
        self.agents: list[str] = []
        low, high = observation_bounds(self.scenario, self.n_obs_neighbors, self.n_obs_obstacles)
        self.observation_spaces = {
            agent: gymnasium.spaces.Box(low, high, dtype=np.float32)
            for agent in self.possible_agents
        }
        self.action_spaces = {
            agent: gymnasium.spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
            for agent in self.possible_agents
        }
        self.state_space = gymnasium.spaces.Box(-UNBOUNDED, UNBOUNDED, (4 * n,),
                                                dtype=np.float32)
        self._renderer: Any = None

    # -- PettingZoo API -------------------------------------------------------------------------
    def observation_space(self, agent: str) -> gymnasium.spaces.Box:
        """The observation space of ``agent`` (the same object on every call)."""
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> gymnasium.spaces.Box:
        """The action space of ``agent`` (the same object on every call)."""
        return self.action_spaces[agent]

    @property
    def np_random(self) -> np.random.Generator:
        """The environment's random generator, seeded by ``reset(seed=...)``."""
        return self.core.generator(0)

    @np_random.setter
    def np_random(self, value: np.random.Generator) -> None:
        self.core.np_random[0] = value

    @property
    def shield(self) -> SafetyShield:
        """The shield filtering every step. Another object with ``filter`` and ``reset`` (a
        custom shield) may be set; it is called once per step."""
        return self._shield

    @shield.setter
    def shield(self, value: Any) -> None:
        self._shield = value
        self.core.shield = (value.batch if isinstance(value, SafetyShield)
                            else CustomShieldBatch(value, self.core.shield.model))

    @property
    def sim(self) -> FormationWorld:
        """The Pymunk world of the current episode."""
        return self.core.worlds[0]

    @sim.setter
    def sim(self, world: FormationWorld) -> None:
        self.core.physics.replace(0, world)

    @property
    def step_timings(self) -> dict[str, float]:
        """Wall time [s] of the last step's physics and shield call (empty after a reset)."""
        return self.core.step_timings

    @property
    def contacts_total(self) -> int:
        """Contacts (robot-obstacle plus robot-robot pairs) that began in this episode."""
        return self.core.contacts_total(0)

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None,
              ) -> tuple[dict[str, NDArray[np.float32]], dict[str, dict[str, Any]]]:
        """Start an episode; ``options`` are accepted, unused.

        ``seed`` reseeds ``np_random`` and the shield's message-fault generator; without one
        both continue, so automatic resets draw new starts and new faults.
        """
        self.core.reset(0, seed)
        self.agents = self.possible_agents[:]
        observations = self._observations()
        infos = self._infos(CertificateArrays.unfiltered((1, self.scenario.n_agents)))
        if self.render_mode == "human":
            self.render()
        return observations, infos

    def step(self, actions: dict[str, Any]) -> tuple[
        dict[str, NDArray[np.float32]], dict[str, float], dict[str, bool], dict[str, bool],
        dict[str, dict[str, Any]],
    ]:
        """Apply one control period of actions (see the class docstring)."""
        if not self.agents:
            raise RuntimeError("step() called before reset() or after the episode ended; "
                               "call reset()")
        commands = self._stacked_commands(actions)
        try:
            result = self.core.step(commands[None])  # checks finiteness and clips
        except ActionError:
            diagnose_actions(actions, self.possible_agents)  # the error naming the agent
            raise
        except ConfigError:
            self.agents = []
            raise
        reward = float(result.rewards[0])
        reached, truncated = bool(result.terminated[0]), bool(result.truncated[0])
        observations = self._observations()
        infos = self._infos(result.shield.certificates)
        rewards = dict.fromkeys(self.agents, reward)
        terminations = dict.fromkeys(self.agents, reached)
        truncations = dict.fromkeys(self.agents, truncated)
        if reached or truncated:
            self.agents = []
        if self.render_mode == "human":
            self.render()
        return observations, rewards, terminations, truncations, infos

    def state(self) -> NDArray[np.float32]:
        """Global state (4N,) float32: positions (N, 2) then velocities (N, 2), flattened."""
        return np.concatenate([self.core.positions[0].ravel(),
                               self.core.velocities[0].ravel()]).astype(np.float32)

    def render(self) -> NDArray[np.uint8] | None:
        """Draw the current frame: (H, W, 3) uint8 for ``"rgb_array"``, a window for ``"human"``."""
        if self.render_mode is None:
            gymnasium.logger.warn("render() called without a render_mode; pass "
                                  "render_mode='rgb_array' or 'human' at construction")
            return None
        if self._renderer is None:
            from ccbf_env.render import FormationRenderer

            self._renderer = FormationRenderer(self.scenario)
        self._renderer.draw(self.core.positions[0].copy(), self.core.u_nominal[0].copy(),
                            self.core.u_applied[0].copy())
        if self.render_mode == "human":
            self._renderer.show(self.metadata["render_fps"])
            return None
        return self._renderer.rgb_array()

    def close(self) -> None:
        """Close the render window, if any."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # -- internals ------------------------------------------------------------------------------
    def _stacked_commands(self, actions: dict[str, Any]) -> FloatArray:
        """(N, 2) float64 actions, one per live agent (the core checks that they are finite
        and clips them); raises ActionError before any state changes."""
        if not isinstance(actions, dict):
            raise ActionError(f"actions must be a dict agent -> (2,) array, got "
                              f"{type(actions).__name__}")
        if actions.keys() != set(self.agents):
            unknown = sorted(set(actions) - set(self.agents), key=str)
            if unknown:
                raise ActionError(f"unknown agent(s) {unknown}; live agents: {self.agents}")
            missing = [agent for agent in self.agents if agent not in actions]
            raise ActionError(f"missing action(s) for {missing}")
        return stacked_actions(actions, self.possible_agents)

    def _observations(self) -> dict[str, NDArray[np.float32]]:
        obs = self.core.observations()[0]
        return dict(zip(self.possible_agents, obs, strict=True))

    def _infos(self, certificates: CertificateArrays) -> dict[str, dict[str, Any]]:
        core = self.core
        positions, velocities = core.physics.state[:, 0].copy()  # new arrays each step
        flat = self.info_format == "flat"
        rows = zip(self.possible_agents, positions, velocities, core.u_nominal[0].copy(),
                   core.u_applied[0].copy(), self.sim.contacts_this_step.tolist(),
                   core.costs()[0].tolist(),
                   certificates.flat_rows(0) if flat else certificates.dicts(0), strict=True)
        return {
            agent: {
                "position": position,
                "velocity": velocity,
                "u_nominal": u_nominal,
                "u_applied": u_applied,
                "contacts": contacts,
                "cost": cost,
                **(certificate if flat else {"certificate": certificate}),
            }
            for agent, position, velocity, u_nominal, u_applied, contacts, cost, certificate
            in rows
        }
