"""The PettingZoo formation environment: a thin layer over :mod:`ccbf_env.sim` and the shield."""

from __future__ import annotations

import time
from dataclasses import dataclass, fields
from typing import Any, ClassVar

import gymnasium
import numpy as np
from gymnasium.utils import EzPickle, seeding
from numpy.typing import NDArray
from pettingzoo import ParallelEnv

from ccbf_env.cbf.config import ShieldConfig
from ccbf_env.cbf.sensing import nearest_within
from ccbf_env.errors import ActionError, ConfigError
from ccbf_env.scenarios import Scenario, make_scenario
from ccbf_env.shield import SHIELD_MODES, Certificate, SafetyShield
from ccbf_env.sim import FormationWorld

FloatArray = NDArray[np.float64]

UNBOUNDED = float(np.finfo(np.float32).max)  # finite stand-in for +inf in space bounds
INIT_NOISE_ATTEMPTS = 100
# A robot farther out [m] or faster [m/s] than this has a diverged state (the integration blew
# up); far below float32's range, so observations and rewards of any state within it are finite.
DIVERGED = 1e15


@dataclass(frozen=True)
class RewardWeights:
    """Weights of the shared reward (see :class:`FormationEnv`, Rewards); the field names are
    the env's keyword arguments."""

    progress_weight: float = 1.0
    formation_weight: float = 1.0
    effort_weight: float = 0.1
    correction_weight: float = 1.0
    contact_penalty: float = 10.0
    goal_bonus: float = 10.0

    def __post_init__(self) -> None:
        for name, value in vars(self).items():
            if not (isinstance(value, (int, float)) and np.isfinite(value) and value >= 0):
                raise ConfigError(f"reward weight {name} must be a finite number >= 0, "
                                  f"got {value!r}")


REWARD_KEYS = tuple(f.name for f in fields(RewardWeights))
"""The reward-weight keywords of :class:`FormationEnv` (and of ``TrainConfig.reward``)."""


@dataclass(frozen=True)
class ObservationLayout:
    """Where each feature sits in one agent's observation vector (the table of
    :class:`FormationEnv`, Observation Space): the one definition that the env, the policies
    and the training code read.

    >>> layout = ObservationLayout(n_neighbors=4, n_obstacles=4)
    >>> layout.size, layout.neighbors, layout.correction
    (42, slice(4, 24, None), slice(40, 42, None))
    """

    n_neighbors: int = 4
    n_obstacles: int = 4

    VELOCITY: ClassVar[slice] = slice(0, 2)  # own velocity v_i [m/s]
    GOAL_VECTOR: ClassVar[slice] = slice(2, 4)  # goal - p_i [m]
    NEIGHBOR_FEATURES: ClassVar[int] = 5  # p_j - p_i (2), v_j - v_i (2), mask
    OBSTACLE_FEATURES: ClassVar[int] = 4  # p_o - p_i (2), safety distance r_io, mask
    CORRECTION_FEATURES: ClassVar[int] = 2  # the last entries: last correction / u_max

    @property
    def size(self) -> int:
        """Length D of one agent's observation."""
        return (4 + self.NEIGHBOR_FEATURES * self.n_neighbors
                + self.OBSTACLE_FEATURES * self.n_obstacles + self.CORRECTION_FEATURES)

    @property
    def neighbors(self) -> slice:
        """The neighbour slots, ``NEIGHBOR_FEATURES`` entries each, nearest first."""
        return slice(4, 4 + self.NEIGHBOR_FEATURES * self.n_neighbors)

    @property
    def obstacles(self) -> slice:
        """The obstacle slots, ``OBSTACLE_FEATURES`` entries each, nearest first."""
        return slice(self.neighbors.stop,
                     self.neighbors.stop + self.OBSTACLE_FEATURES * self.n_obstacles)

    @property
    def correction(self) -> slice:
        """The last safety correction / u_max (the last ``CORRECTION_FEATURES`` entries)."""
        return slice(self.size - self.CORRECTION_FEATURES, self.size)

    def neighbor_slots(self, observation: NDArray[Any]) -> NDArray[Any]:
        """(k, NEIGHBOR_FEATURES) view of one observation's neighbour slots: p_j - p_i, v_j -
        v_i, mask."""
        return observation[self.neighbors].reshape(self.n_neighbors, self.NEIGHBOR_FEATURES)


def observation_size(n_neighbors: int, n_obstacles: int) -> int:
    """Length of one agent's observation vector (:attr:`ObservationLayout.size`)."""
    return ObservationLayout(n_neighbors, n_obstacles).size


def observation_bounds(scenario: Scenario, n_neighbors: int,
                       n_obstacles: int) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """(low, high) of one agent's observation; see the layout in :class:`FormationEnv`."""
    reach = UNBOUNDED if scenario.sensing_radius is None else float(scenario.sensing_radius)
    neighbor_high = [reach, reach, UNBOUNDED, UNBOUNDED, 1.0]
    neighbor_low = [-reach, -reach, -UNBOUNDED, -UNBOUNDED, 0.0]
    obstacle_high = [reach, reach, UNBOUNDED, 1.0]
    obstacle_low = [-reach, -reach, 0.0, 0.0]
    high = ([UNBOUNDED] * 4 + neighbor_high * n_neighbors + obstacle_high * n_obstacles
            + [UNBOUNDED] * 2)
    low = ([-UNBOUNDED] * 4 + neighbor_low * n_neighbors + obstacle_low * n_obstacles
           + [-UNBOUNDED] * 2)
    return np.asarray(low, dtype=np.float32), np.asarray(high, dtype=np.float32)


def agent_observations(positions: FloatArray, velocities: FloatArray, scenario: Scenario,
                       scaled_corrections: FloatArray, n_neighbors: int,
                       n_obstacles: int) -> NDArray[np.float32]:
    """Every agent's observation, (N, D) float32, with the layout of :class:`FormationEnv`.

    Parameters
    ----------
    positions, velocities : (N, 2) robot state [m], [m/s].
    scenario : obstacles, goal and sensing radius.
    scaled_corrections : (N, 2) last safety correction divided by ``u_max``.
    n_neighbors, n_obstacles : slots k for robots and for obstacles (zero-padded).
    """
    n = positions.shape[0]
    layout = ObservationLayout(n_neighbors, n_obstacles)
    obs = np.zeros((n, layout.size), dtype=np.float64)
    obs[:, layout.VELOCITY] = velocities
    if scenario.goal is not None:
        obs[:, layout.GOAL_VECTOR] = scenario.goal - positions
    if n_neighbors:
        order, mask = nearest_within(positions, positions, scenario.sensing_radius, n_neighbors,
                                     exclude_self=True)
        slots, on = order.shape[1], mask[..., None]
        block = obs[:, layout.neighbors].reshape(n, n_neighbors, layout.NEIGHBOR_FEATURES)
        block[:, :slots, 0:2] = np.where(on, positions[order] - positions[:, None, :], 0.0)
        block[:, :slots, 2:4] = np.where(on, velocities[order] - velocities[:, None, :], 0.0)
        block[:, :slots, 4] = mask
    if n_obstacles and scenario.n_obstacles:
        centres = scenario.obstacles[:, :2]
        order, mask = nearest_within(positions, centres, scenario.sensing_radius, n_obstacles)
        slots, on = order.shape[1], mask[..., None]
        block = obs[:, layout.obstacles].reshape(n, n_obstacles, layout.OBSTACLE_FEATURES)
        block[:, :slots, 0:2] = np.where(on, centres[order] - positions[:, None, :], 0.0)
        block[:, :slots, 2] = np.where(mask, scenario.obstacles[order, 2], 0.0)
        block[:, :slots, 3] = mask
    obs[:, layout.correction] = scaled_corrections
    return obs.astype(np.float32)


def rest_length_error(positions: FloatArray, scenario: Scenario,
                    edges: tuple[NDArray[np.intp], NDArray[np.intp]] | None = None) -> float:
    """RMS over formation edges of L_ij - R_ij at one state (the reward's e_t) [m]; 0 without
    edges. (The evaluation metric against a policy's shape is
    :func:`ccbf_env.metrics.formation_error`.)

    ``edges`` (i, j) with i < j may be passed precomputed (the env does, once per episode).
    """
    i, j = np.nonzero(np.triu(scenario.graph)) if edges is None else edges
    if i.size == 0:
        return 0.0
    offset = positions[i] - positions[j]
    lengths = np.sqrt(offset[:, 0] ** 2 + offset[:, 1] ** 2)
    return float(np.sqrt(np.mean((lengths - scenario.rest_lengths[i, j]) ** 2)))


def goal_distance(positions: FloatArray, scenario: Scenario) -> float | None:
    """Distance [m] from the formation centroid to the goal, or None without a goal."""
    if scenario.goal is None:
        return None
    return float(np.linalg.norm(positions.mean(axis=0) - scenario.goal))


INFO_FORMATS: tuple[str, ...] = ("nested", "flat")
#: Integer codes of the certificate's string fields in ``info_format="flat"`` infos: a value's
#: code is its index in the tuple; :data:`UNKNOWN_CODE` stands for a value not listed (a custom
#: shield's own mode name, say). Decode with ``FLAT_CODES[field][code]``.
FLAT_CODES: dict[str, tuple[str | None, ...]] = {
    "mode": SHIELD_MODES,
    "termination": ("converged", "stalled", "round_cap", "none"),
    "fallback": (None, "drop_neighbor_constraints", "drop_second_order", "box_only",
                 "least_violation"),
}
UNKNOWN_CODE = -1
#: Certificate numbers that may be None; flat infos give 0.0 there and say which in
#: ``certificate_has_<field>`` (a NaN would break equality checks such as Gymnasium's).
FLAT_OPTIONAL: tuple[str, ...] = ("gamma", "min_h", "primal_residual", "dual_residual")
#: Certificate fields that flat infos leave out: free text, which no code can stand for.
FLAT_DROPPED: tuple[str, ...] = ("message",)


def flat_info(info: dict[str, Any]) -> dict[str, Any]:
    """One agent's info in the form of ``info_format="flat"``, from its nested form.

    Every leaf is a bool, an int, a finite float or a float64 array, under a flat key: the
    certificate's fields become ``certificate_<field>`` (``certificate_certified``,
    ``certificate_rounds``, ``certificate_correction``, ...). Its string fields become their code
    in :data:`FLAT_CODES`; a field of :data:`FLAT_OPTIONAL` (``gamma`` without an LP, ``min_h``
    without a sensed row) is 0.0 where it is None, with ``certificate_has_<field>`` False; the
    fields of :data:`FLAT_DROPPED` are left out.
    """
    flat = {key: value for key, value in info.items() if key != "certificate"}
    for name, value in info["certificate"].items():
        if name in FLAT_DROPPED:
            continue
        if name in FLAT_CODES:
            codes = FLAT_CODES[name]
            value = codes.index(value) if value in codes else UNKNOWN_CODE
        elif name in FLAT_OPTIONAL:
            flat[f"certificate_has_{name}"] = value is not None
            value = 0.0 if value is None else value
        flat[f"certificate_{name}"] = value
    return flat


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
    box are clipped to it; NaN or inf, a wrong shape, or an unknown or missing agent raise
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

    Each step ``shield.filter(positions, velocities, u_nominal)`` returns the applied commands
    ``u_applied = u_nominal - correction``. The default is the paper's collaborative shield, so
    every action is certified unless asked otherwise; ``shield="none"`` is the unfiltered
    baseline (it applies the nominal command).
    ``infos[agent]`` (at reset too) holds ``position`` (2,) [m], ``velocity`` (2,) [m/s],
    ``u_nominal`` (2,) [N], ``u_applied`` (2,) [N], ``contacts`` (int, contacts of this robot
    that began this step) and ``certificate`` (:meth:`ccbf_env.Certificate.to_dict`: certified,
    converged, feasible, rounds, gamma, min_h, correction, fallback, messages, ...). At reset
    the commands are zero and the certificate is the uncertified ``"none"`` kind.
    ``contacts_total`` counts the contacts of the episode. ``step_timings`` holds the wall time
    [s] of the last step's ``physics`` and of its shield call as the shield reports it
    (``shield_rows``, ``shield_solve``, ``shield_total``; :class:`ccbf_env.ShieldOutput`), so
    nothing needs wrapping to time a step; empty at reset.

    With ``info_format="flat"`` each agent's info holds only numeric, bool and array leaves under
    flat keys (:func:`flat_info`): the certificate's fields become ``certificate_certified``,
    ``certificate_rounds``, ..., its strings integer codes (:data:`FLAT_CODES`), a None gamma or
    min_h 0.0 with ``certificate_has_gamma`` / ``certificate_has_min_h`` False, and the free-text
    ``message`` is left out. Libraries that turn infos into tensors (TorchRL's
    ``PettingZooWrapper``) need this form; see ``docs/ecosystem.md``.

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
        if max_cycles is not None:
            scenario_overrides["max_cycles"] = max_cycles
        self.scenario = make_scenario(scenario, **scenario_overrides)
        self.shield = SafetyShield(self.scenario, mode=shield, config=shield_config)
        if info_format not in INFO_FORMATS:
            raise ConfigError(f"info_format must be one of {list(INFO_FORMATS)}, got "
                              f"{info_format!r}")
        self.info_format = info_format
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ConfigError(f"render_mode must be None or one of "
                              f"{self.metadata['render_modes']}, got {render_mode!r}")
        for name, value in (("n_obs_neighbors", n_obs_neighbors),
                            ("n_obs_obstacles", n_obs_obstacles)):
            if not isinstance(value, (int, np.integer)) or value < 0:
                raise ConfigError(f"{name} must be an integer >= 0, got {value!r}")
        if not (isinstance(init_noise, (int, float)) and np.isfinite(init_noise)
                and init_noise >= 0):
            raise ConfigError(f"init_noise must be a finite number >= 0, got {init_noise!r}")
        self.render_mode = render_mode
        self.n_obs_neighbors = int(n_obs_neighbors)
        self.n_obs_obstacles = int(n_obs_obstacles)
        self.observation_layout = ObservationLayout(self.n_obs_neighbors, self.n_obs_obstacles)
        self.init_noise = float(init_noise)
        self.reward_weights = RewardWeights(
            progress_weight=progress_weight, formation_weight=formation_weight,
            effort_weight=effort_weight, correction_weight=correction_weight,
            contact_penalty=contact_penalty, goal_bonus=goal_bonus,
        )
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
        self._np_random: np.random.Generator | None = None
        self._renderer: Any = None
        self._edges = np.nonzero(np.triu(self.scenario.graph))
        self.sim = FormationWorld(self.scenario)
        self._start_episode(self.scenario.initial_positions)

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
        if self._np_random is None:
            self._np_random, _ = seeding.np_random()
        return self._np_random

    @np_random.setter
    def np_random(self, value: np.random.Generator) -> None:
        self._np_random = value

    @property
    def contacts_total(self) -> int:
        """Contacts (robot-obstacle plus robot-robot pairs) that began in this episode."""
        return self.sim.obstacle_contacts_total + self.sim.robot_contacts_total

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None,
              ) -> tuple[dict[str, NDArray[np.float32]], dict[str, dict[str, Any]]]:
        """Start an episode; ``options`` are accepted, unused.

        ``seed`` reseeds ``np_random`` and the shield's message-fault generator; without one
        both continue, so automatic resets draw new starts and new faults.
        """
        if seed is not None:
            self._np_random, _ = seeding.np_random(seed)
        positions = self.scenario.initial_positions
        if self.init_noise > 0:
            positions = self._jittered_start()
        self.sim = FormationWorld(self.scenario, positions)
        self.shield.reset(seed)  # the message-fault draws follow the reset seed
        self._start_episode(positions)
        self.agents = self.possible_agents[:]
        observations = self._observations()
        none_certificate = Certificate(mode="none", certified=False, converged=False,
                                       feasible=False)
        infos = self._infos([none_certificate] * self.scenario.n_agents)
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
        scen = self.scenario
        u_nominal = self._validated_commands(actions) * scen.u_max
        positions, velocities = self.sim.positions, self.sim.velocities
        out = self.shield.filter(positions, velocities, u_nominal)
        u_applied = np.asarray(out.u_applied, dtype=np.float64)
        corrections = np.asarray(out.corrections, dtype=np.float64)
        physics_start = time.perf_counter()
        self.sim.step(u_applied)
        self.step_timings = {"physics": time.perf_counter() - physics_start,
                             **{f"shield_{key}": value for key, value in out.timings.items()}}
        self._check_state()
        self._cycle += 1
        self._u_nominal, self._u_applied = u_nominal, u_applied
        self._scaled_corrections = corrections / scen.u_max

        new_positions = self.sim.positions
        distance_before, distance_after = self._goal_distance, goal_distance(new_positions, scen)
        self._goal_distance = distance_after
        reached = distance_after is not None and distance_after <= scen.goal_radius
        truncated = self._cycle >= scen.max_cycles
        weights = self.reward_weights
        reward = -scen.dt * (
            weights.formation_weight * rest_length_error(new_positions, scen, self._edges)
            + weights.effort_weight * float(np.mean(np.sum((u_applied / scen.u_max) ** 2, axis=1)))
            + weights.correction_weight * float(np.mean(np.linalg.norm(self._scaled_corrections,
                                                                axis=1)))
        ) - weights.contact_penalty * self.sim.contact_events_this_step
        if distance_before is not None and distance_after is not None:
            reward += weights.progress_weight * (distance_before - distance_after)
        if reached:
            reward += weights.goal_bonus

        observations = self._observations()
        infos = self._infos(out.certificates)
        rewards = {agent: float(reward) for agent in self.agents}
        terminations = {agent: bool(reached) for agent in self.agents}
        truncations = {agent: bool(truncated) for agent in self.agents}
        if reached or truncated:
            self.agents = []
        if self.render_mode == "human":
            self.render()
        return observations, rewards, terminations, truncations, infos

    def state(self) -> NDArray[np.float32]:
        """Global state (4N,) float32: positions (N, 2) then velocities (N, 2), flattened."""
        return np.concatenate([self.sim.positions.ravel(),
                               self.sim.velocities.ravel()]).astype(np.float32)

    def render(self) -> NDArray[np.uint8] | None:
        """Draw the current frame: (H, W, 3) uint8 for ``"rgb_array"``, a window for ``"human"``."""
        if self.render_mode is None:
            gymnasium.logger.warn("render() called without a render_mode; pass "
                                  "render_mode='rgb_array' or 'human' at construction")
            return None
        if self._renderer is None:
            from ccbf_env.render import FormationRenderer

            self._renderer = FormationRenderer(self.scenario)
        self._renderer.draw(self.sim.positions, self._u_nominal, self._u_applied)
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
    def _start_episode(self, positions: FloatArray) -> None:
        n = self.scenario.n_agents
        self._cycle = 0
        self.step_timings: dict[str, float] = {}
        self._u_nominal = np.zeros((n, 2))
        self._u_applied = np.zeros((n, 2))
        self._scaled_corrections = np.zeros((n, 2))
        self._goal_distance = goal_distance(positions, self.scenario)

    def _jittered_start(self) -> FloatArray:
        """Initial positions jittered by +-init_noise, redrawn until the scenario accepts them."""
        start = self.scenario.initial_positions
        for _ in range(INIT_NOISE_ATTEMPTS):
            candidate = start + self.np_random.uniform(-self.init_noise, self.init_noise,
                                                       size=start.shape)
            try:
                self.scenario.replace(initial_positions=candidate)
            except ConfigError:
                continue
            return candidate
        raise ConfigError(f"init_noise={self.init_noise}: no jittered start kept every safety "
                          f"distance in {INIT_NOISE_ATTEMPTS} draws; lower init_noise")

    def _check_state(self) -> None:
        """End the episode with a ConfigError naming the first robot whose state the physics
        step left non-finite or beyond :data:`DIVERGED`, before anything passes it on."""
        state = np.hstack([self.sim.positions, self.sim.velocities])
        bad = ~np.all(np.abs(state) <= DIVERGED, axis=1)  # NaN fails the comparison too
        if not bad.any():
            return
        i = int(np.argmax(bad))
        self.agents = []
        raise ConfigError(
            f"agent_{i}'s state diverged in step {self._cycle + 1} (position {state[i, :2]}, "
            f"velocity {state[i, 2:]}): the physics is unstable for this scenario (springs too "
            "stiff or robots too light for dt; lower dt or raise physics_substeps); the episode "
            "ended, call reset()")

    def _validated_commands(self, actions: dict[str, Any]) -> FloatArray:
        """(N, 2) actions clipped to [-1, 1]; raises ActionError before any state changes."""
        if not isinstance(actions, dict):
            raise ActionError(f"actions must be a dict agent -> (2,) array, got "
                              f"{type(actions).__name__}")
        unknown = sorted(set(actions) - set(self.agents), key=str)
        if unknown:
            raise ActionError(f"unknown agent(s) {unknown}; live agents: {self.agents}")
        missing = [agent for agent in self.agents if agent not in actions]
        if missing:
            raise ActionError(f"missing action(s) for {missing}")
        try:  # the common case in one array operation; diagnose per agent otherwise
            commands = np.array([actions[agent] for agent in self.possible_agents],
                                dtype=np.float64)
        except (TypeError, ValueError):
            commands = None
        if commands is None or commands.shape != (self.scenario.n_agents, 2) or not np.all(
                np.isfinite(commands)):
            self._diagnose_actions(actions)
            raise ActionError(f"actions must stack to ({self.scenario.n_agents}, 2) finite "
                              "values")
        return np.clip(commands, -1.0, 1.0)

    def _diagnose_actions(self, actions: dict[str, Any]) -> None:
        """Raise the ActionError naming the first agent whose action is invalid."""
        for agent in self.possible_agents:
            try:
                action = np.asarray(actions[agent], dtype=np.float64)
            except (TypeError, ValueError) as exc:
                raise ActionError(f"{agent}: action must be numeric, got "
                                  f"{actions[agent]!r}") from exc
            if action.shape != (2,):
                raise ActionError(f"{agent}: action must have shape (2,), got {action.shape}")
            if not np.all(np.isfinite(action)):
                raise ActionError(f"{agent}: action contains NaN or inf: {action}")

    def _observations(self) -> dict[str, NDArray[np.float32]]:
        obs = agent_observations(self.sim.positions, self.sim.velocities, self.scenario,
                                 self._scaled_corrections, self.n_obs_neighbors,
                                 self.n_obs_obstacles)
        return {agent: obs[i].copy() for i, agent in enumerate(self.possible_agents)}

    def _infos(self, certificates: list[Certificate]) -> dict[str, dict[str, Any]]:
        positions, velocities = self.sim.positions, self.sim.velocities
        contacts = self.sim.contacts_this_step
        infos = {
            agent: {
                "position": positions[i].copy(),
                "velocity": velocities[i].copy(),
                "u_nominal": self._u_nominal[i].copy(),
                "u_applied": self._u_applied[i].copy(),
                "contacts": int(contacts[i]),
                "certificate": certificates[i].to_dict(),
            }
            for i, agent in enumerate(self.possible_agents)
        }
        if self.info_format == "flat":
            return {agent: flat_info(info) for agent, info in infos.items()}
        return infos
