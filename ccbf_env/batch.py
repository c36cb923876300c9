"""The batched core: K formations of one scenario stepped together in array passes.

:class:`FormationBatch` holds K formation episodes (each its own Pymunk space, message-fault
generator and start generator) and steps them as one: the formation forces, the shield's rows
and skip checks, the observations, the rewards and the certificates are each one array pass
over all K * N robots, and the shield's solvers run only in the formations that need them
(:class:`ccbf_env.shield.ShieldBatch`). Formation k's trajectory, rewards and certificates
equal those of one :class:`ccbf_env.env.FormationEnv` reset with the same seed: the
PettingZoo env is this core with K = 1, and the vector envs (:mod:`ccbf_env.vector_envs`)
and the SB3 ``FormationVecEnv`` are it with K > 1.

The observations (:mod:`ccbf_env.observations`), the rewards (:mod:`ccbf_env.rewards`) and the
action checks (:mod:`ccbf_env.actions`) are their own modules; the episode ends are defined
here. :class:`FormationEnv`'s docstring states them all.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from gymnasium.utils import seeding
from numpy.typing import NDArray

from ccbf_env.actions import action_array, diagnose_actions
from ccbf_env.cost import step_costs
from ccbf_env.errors import ConfigError
from ccbf_env.observations import ObservationBuilder
from ccbf_env.rewards import RewardWeights, goal_distances, shared_rewards
from ccbf_env.scenarios import Scenario
from ccbf_env.shield import BatchShieldOutput, ShieldBatch
from ccbf_env.sim import FormationWorld, WorldBatch

FloatArray = NDArray[np.float64]

INIT_NOISE_ATTEMPTS = 100
# A robot farther out [m] or faster [m/s] than this has a diverged state (the integration blew
# up); far below float32's range, so observations and rewards of any state within it are finite.
DIVERGED = 1e15


@dataclass
class BatchStep:
    """What one :meth:`FormationBatch.step` gives, per formation.

    rewards (K,) float64; terminated, truncated (K,) bool; shield: the
    :class:`~ccbf_env.shield.BatchShieldOutput` of the commands applied; contact_events (K,)
    int64: each formation's contacts that began in the step (robot-obstacle or robot-robot
    pairs, each once).
    """

    rewards: FloatArray
    terminated: NDArray[np.bool_]
    truncated: NDArray[np.bool_]
    shield: BatchShieldOutput
    contact_events: NDArray[np.int64]


class FormationBatch:
    """K episodes of one scenario, stepped together (see the module docstring).

    Parameters
    ----------
    scenario : the scenario every formation runs.
    shield : the :class:`~ccbf_env.shield.ShieldBatch` of K formations that filters the
        commands.
    n_obs_neighbors, n_obs_obstacles, init_noise, reward_weights : as in
        :class:`~ccbf_env.env.FormationEnv`.

    Attributes
    ----------
    positions, velocities : (K, N, 2) current states [m], [m/s].
    u_nominal, u_applied : (K, N, 2) last step's commands [N] (zero after a reset).
    scaled_corrections : (K, N, 2) last correction / u_max.
    cycles : (K,) control periods elapsed in each episode.
    worlds : the K :class:`~ccbf_env.sim.FormationWorld` s (contact counts).
    np_random : the K start generators.
    step_timings : wall time [s] of the last step's ``physics`` and shield call (``shield_rows``,
        ``shield_solve``, ``shield_total``) for the whole batch.
    """

    def __init__(self, scenario: Scenario, shield: ShieldBatch, n_obs_neighbors: int = 4,
                 n_obs_obstacles: int = 4, init_noise: float = 0.0,
                 reward_weights: RewardWeights | None = None) -> None:
        if shield.model.n_agents != scenario.n_agents:
            raise ConfigError(f"the shield has {shield.model.n_agents} robots, the scenario "
                              f"{scenario.n_agents}")
        for name, value in (("n_obs_neighbors", n_obs_neighbors),
                            ("n_obs_obstacles", n_obs_obstacles)):
            if not isinstance(value, (int, np.integer)) or value < 0:
                raise ConfigError(f"{name} must be an integer >= 0, got {value!r}")
        if not (isinstance(init_noise, (int, float)) and np.isfinite(init_noise)
                and init_noise >= 0):
            raise ConfigError(f"init_noise must be a finite number >= 0, got {init_noise!r}")
        self.scenario = scenario
        self.shield = shield
        self.n_obs_neighbors, self.n_obs_obstacles = int(n_obs_neighbors), int(n_obs_obstacles)
        self.init_noise = float(init_noise)
        self.reward_weights = reward_weights or RewardWeights()
        k, n = shield.n_formations, scenario.n_agents
        self.n_formations, self.n_agents = k, n
        self._edges = np.nonzero(np.triu(scenario.graph))
        self._no_goal = np.zeros(k)  # the rewards' goal distances without a goal
        self._observe = ObservationBuilder(scenario, k, self.n_obs_neighbors,
                                           self.n_obs_obstacles)
        self.np_random: list[np.random.Generator | None] = [None] * k
        self.physics = WorldBatch(scenario, [FormationWorld(scenario) for _ in range(k)])
        self.u_nominal = np.zeros((k, n, 2))
        self.u_applied = np.zeros((k, n, 2))
        self.scaled_corrections = np.zeros((k, n, 2))
        self.cycles = np.zeros(k, dtype=np.int64)
        self._goal_distance = goal_distances(self.physics.positions, scenario)
        self.step_timings: dict[str, float] = {}
        self._renderer: Any = None

    @property
    def positions(self) -> FloatArray:
        return self.physics.positions

    @property
    def velocities(self) -> FloatArray:
        return self.physics.velocities

    @property
    def worlds(self) -> list[FormationWorld]:
        return self.physics.worlds

    def generator(self, k: int) -> np.random.Generator:
        """Formation k's start generator (an unseeded one if never seeded)."""
        if self.np_random[k] is None:
            self.np_random[k], _ = seeding.np_random()
        return self.np_random[k]

    def reset(self, k: int, seed: int | None = None) -> None:
        """Start formation k's episode; ``seed`` reseeds its start generator and its shield's
        message-fault generator (without one both continue)."""
        if seed is not None:
            self.np_random[k], _ = seeding.np_random(seed)
        scen = self.scenario
        positions = scen.initial_positions
        if self.init_noise > 0:
            positions = self._jittered_start(self.generator(k))
        self.physics.replace(k, FormationWorld(scen, positions))
        self.shield.reset(k, seed)
        self.cycles[k] = 0
        self.u_nominal[k] = self.u_applied[k] = self.scaled_corrections[k] = 0.0
        if self._goal_distance is not None:
            self._goal_distance[k] = goal_distances(self.positions[k:k + 1], scen)[0]
        self.step_timings = {}

    def step(self, actions: FloatArray, active: NDArray[np.bool_] | None = None) -> BatchStep:
        """One control period of every formation; ``actions`` (K, N, 2), clipped to [-1, 1],
        times ``u_max`` the nominal forces.

        Formations where ``active`` (K,) is False (a vector env's just-reset sub-envs) stand
        still: no shield decision, no physics, no cycle; their rewards and flags are not
        meaningful and their commands stay as they were.

        Raises
        ------
        ActionError
            If ``actions`` is not (K, N, 2) or an active formation's action is NaN or inf
            (the formation and the agent are named), before anything moves.
        ConfigError
            If the physics left a robot's state non-finite or beyond :data:`DIVERGED` (the
            formation and the agent are named); the step's state is not passed on.
        """
        scen = self.scenario
        u_nominal = self.checked_actions(actions, active) * scen.u_max
        # Warnings point at the caller of the env's step (core.step <- env.step <- caller).
        out = self.shield.certify(self.positions, self.velocities, u_nominal, active, 3)
        physics_start = time.perf_counter()
        self.physics.step(out.u_applied, active)
        self.step_timings = {"physics": time.perf_counter() - physics_start,
                             **{f"shield_{key}": value for key, value in out.timings.items()}}
        self._check_state()
        scaled_corrections = out.corrections / scen.u_max
        if active is None:
            self.cycles += 1
            self.u_nominal, self.u_applied = u_nominal, out.u_applied
            self.scaled_corrections = scaled_corrections
        else:
            self.cycles += active
            moved = active[:, None, None]
            self.u_nominal = np.where(moved, u_nominal, self.u_nominal)
            self.u_applied = np.where(moved, out.u_applied, self.u_applied)
            self.scaled_corrections = np.where(moved, scaled_corrections,
                                               self.scaled_corrections)

        positions = self.positions
        before, after = self._goal_distance, goal_distances(positions, scen)
        self._goal_distance = after
        reached = (after <= scen.goal_radius if after is not None
                   else np.zeros(self.n_formations, bool))
        truncated = self.cycles >= scen.max_cycles
        contacts = np.array([world.contact_events_this_step for world in self.worlds])
        rewards = np.empty(self.n_formations)
        no_goal = self._no_goal
        shared_rewards(positions, out.u_applied / scen.u_max, scaled_corrections, *self._edges,
                 scen.rest_lengths, self.reward_weights.values(), scen.dt, contacts,
                 after is not None, no_goal if before is None else before,
                 no_goal if after is None else after, reached, rewards)
        return BatchStep(rewards, reached, truncated, out, contacts)

    def checked_actions(self, actions: Any, active: NDArray[np.bool_] | None = None,
                        ) -> FloatArray:
        """``actions`` as (K, N, 2) float64 clipped to [-1, 1], an inactive formation's
        ignored (0); an ActionError names the formation and agent of a NaN, an inf or an entry
        that is not a real number."""
        array = action_array(actions, (self.n_formations, self.n_agents, 2),
                             "formations, robots, xy", self.row_names)
        if active is not None:
            array = np.where(active[:, None, None], array, 0.0)
        if not np.isfinite(array).all():
            k = int(np.argmin(np.isfinite(array).all(axis=(1, 2))))
            where, agents = self.row_names(k)
            diagnose_actions(dict(zip(agents, array[k], strict=True)), agents, where)
        return array.clip(-1.0, 1.0)

    def row_names(self, k: int) -> tuple[str, list[str]]:
        """Formation k's prefix and agents in an ActionError (:data:`RowNames`)."""
        return f"formation {k}, ", [f"agent_{i}" for i in range(self.n_agents)]

    def observations(self) -> NDArray[np.float32]:
        """(K, N, D) float32 observations of the current states."""
        return self._observe(self.positions, self.velocities, self.scaled_corrections)

    def frames(self) -> list[NDArray[np.uint8]]:
        """One (H, W, 3) frame per formation (the ``render`` extra; the renderer is made on
        the first call and kept until :meth:`close`)."""
        if self._renderer is None:
            from ccbf_env.render import FormationRenderer

            self._renderer = FormationRenderer(self.scenario)
        frames = []
        for k in range(self.n_formations):
            self._renderer.draw(self.positions[k].copy(), self.u_nominal[k].copy(),
                                self.u_applied[k].copy())
            frames.append(self._renderer.rgb_array())
        return frames

    def close(self) -> None:
        """Close the renderer of :meth:`frames`, if any."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def contacts(self) -> NDArray[np.int64]:
        """(K, N) contacts of each robot that began in the last step."""
        return np.stack([world.contacts_this_step for world in self.worlds])

    def costs(self) -> NDArray[np.int64]:
        """(K, N) safe-RL costs of the last step (:mod:`ccbf_env.cost`): 1 where a robot's
        contact began in it or it ended it inside a safety distance."""
        scen = self.scenario
        return step_costs(self.contacts(), self.positions, scen.obstacles,
                          scen.agent_safety_distance)

    def contacts_total(self, k: int) -> int:
        """Contacts (robot-obstacle plus robot-robot pairs) of formation k's episode."""
        world = self.worlds[k]
        return world.obstacle_contacts_total + world.robot_contacts_total

    def _jittered_start(self, rng: np.random.Generator) -> FloatArray:
        """Initial positions jittered by +-init_noise, redrawn until the scenario accepts them."""
        start = self.scenario.initial_positions
        for _ in range(INIT_NOISE_ATTEMPTS):
            candidate = start + rng.uniform(-self.init_noise, self.init_noise, size=start.shape)
            try:
                self.scenario.replace(initial_positions=candidate)
            except ConfigError:
                continue
            return candidate
        raise ConfigError(f"init_noise={self.init_noise}: no jittered start kept every safety "
                          f"distance in {INIT_NOISE_ATTEMPTS} draws; lower init_noise")

    def _check_state(self) -> None:
        """Raise a ConfigError naming the first robot whose state the physics step left
        non-finite or beyond :data:`DIVERGED`."""
        if np.abs(self.physics.state).max() <= DIVERGED:  # NaN fails the comparison
            return
        state = np.concatenate([self.positions, self.velocities], axis=2)
        bad = ~np.all(np.abs(state) <= DIVERGED, axis=2)
        k, i = (int(x) for x in np.argwhere(bad)[0])
        where = f"formation {k}: " if self.n_formations > 1 else ""  # a vector env's sub-env k
        raise ConfigError(
            f"{where}agent_{i}'s state diverged in step {self.cycles[k] + 1} (position "
            f"{state[k, i, :2]}, velocity {state[k, i, 2:]}): the physics is unstable for this "
            "scenario (springs too stiff or robots too light for dt; lower dt or raise "
            "physics_substeps); the episode ended, call reset()")
