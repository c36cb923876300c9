"""Pymunk world of a formation: robots, static obstacles, virtual springs and contact counting.

No PettingZoo and no CBF here: :class:`FormationWorld` integrates the robots under the
formation's spring-damper force plus a command force, and counts contacts.

Physics (units: m, s, kg, N)
----------------------------
- Space with no gravity and no global damping (``damping = 1.0``).
- Robots are dynamic circles of radius ``scenario.robot_radius`` and mass ``scenario.mass[i]``;
  obstacles are static circles of radius ``scenario.obstacle_body_radii`` (the safety distance
  minus the robot radius minus a clearance), so any contact implies a safety violation.
  Contacts are inelastic and frictionless.
- Each control period ``scenario.dt`` is split into ``scenario.physics_substeps`` Pymunk steps
  of length h. Before every substep the force on robot i is re-applied (Pymunk zeroes
  ``body.force`` after each step), the command ``u_i`` held over the period (zero-order hold)::

      F_i = m_i a_i^f(p + h v, v) + u_i

- Why ``p + h v``: a Pymunk step first moves positions with the current velocities, then
  updates velocities with the forces (p' = p + h v, v' = v + h F / m). Springs evaluated at p
  would make the coupled system explicit Euler, which is unstable for stiff, lightly damped
  formations (``tow_help``: edge error 0.34 m growing to 3.2 m in 800 steps). Evaluated at the
  positions Pymunk is about to move to (exact without contacts), the scheme is semi-implicit
  (symplectic) Euler, v' = v + h a^f(p', v), and the same error decays to 0.07 m.
- Positions, velocities and forces move between Pymunk and numpy through ``pymunk.batch`` (one
  call per direction per substep; measured 5.5 us vs 9 us for a Python pass over 3 bodies,
  6 us vs 53 us over 20). ``pymunk.batch`` is experimental and its record layouts
  (``get_body_layout``) arrived in Pymunk 7.4; on earlier 7.x releases the world takes the
  Python pass over the bodies instead, which moves the same float64 values, so both paths give
  bit-identical trajectories.
"""

from __future__ import annotations

from importlib import metadata

import numpy as np
import pymunk
import pymunk.batch
from numpy.typing import NDArray

from ccbf_env.cbf import model
from ccbf_env.errors import ConfigError
from ccbf_env.scenarios import Scenario

FloatArray = NDArray[np.float64]

ROBOT_COLLISION_TYPE = 1
OBSTACLE_COLLISION_TYPE = 2

#: Whether this Pymunk has the batch record layouts (7.4 and later) that the fast path reads.
BATCH_AVAILABLE: bool = hasattr(pymunk.batch, "get_body_layout")

_STATE_FIELDS = pymunk.batch.BodyFields.POSITION | pymunk.batch.BodyFields.VELOCITY
_FORCE_FIELDS = pymunk.batch.BodyFields.FORCE


def _pymunk_version() -> str:
    """The installed Pymunk release (``pymunk.version`` reads "2.0.0" on Pymunk 7.0)."""
    return metadata.version("pymunk")


def scenario_formation_acceleration(positions: FloatArray, velocities: FloatArray,
                                    scenario: Scenario) -> FloatArray:
    """(N, 2) acceleration [m/s^2] of each robot due to the virtual spring-damper formation.

    :func:`ccbf_env.cbf.model.formation_acceleration` (docs/math.md §4.2) with the scenario's
    ``stiffness``, ``rest_lengths``, ``agent_damping`` and ``mass``: the physics and the shield
    share one model. Coincident robots exert no spring force on each other (never NaN).
    """
    return model.formation_acceleration(positions, velocities, scenario.stiffness,
                                        scenario.rest_lengths, scenario.agent_damping,
                                        scenario.mass)


class FormationWorld:
    """The Pymunk space of one formation episode.

    Parameters
    ----------
    scenario : robots, obstacles, springs and time step.
    positions : (N, 2) initial robot centres [m]; default ``scenario.initial_positions``.
    velocities : (N, 2) initial velocities [m/s]; default ``scenario.initial_velocities``.
    use_batch : move state and forces through ``pymunk.batch`` (True) or a Python pass over the
        bodies (False); None picks the batch path where :data:`BATCH_AVAILABLE`. Both give the
        same states; True on a Pymunk without the batch layouts raises ``ConfigError``.

    Attributes
    ----------
    space : the ``pymunk.Space``.
    use_batch : bool, the transfer path in use.
    contacts_this_step : (N,) int, contacts that began during the last :meth:`step`, per robot
        (a robot-robot contact counts for both robots).
    contact_events_this_step : int, contacts (robot-obstacle or robot-robot pairs, each once)
        that began during the last :meth:`step`.
    obstacle_contacts_total, robot_contacts_total : int, robot-obstacle and robot-robot contacts
        that began since the world was built.
    """

    def __init__(self, scenario: Scenario, positions: FloatArray | None = None,
                 velocities: FloatArray | None = None, use_batch: bool | None = None) -> None:
        if use_batch and not BATCH_AVAILABLE:
            raise ConfigError(f"use_batch=True needs pymunk.batch.get_body_layout (Pymunk >= "
                              f"7.4); this is Pymunk {_pymunk_version()}: pass None or False")
        n = scenario.n_agents
        self.scenario = scenario
        start_positions = scenario.initial_positions if positions is None else positions
        start_velocities = scenario.initial_velocities if velocities is None else velocities
        self.space = pymunk.Space()
        self.space.gravity = (0.0, 0.0)
        self.space.damping = 1.0
        self._robot_of_shape: dict[pymunk.Shape, int] = {}
        self._robot_bodies: list[pymunk.Body] = []
        for i in range(n):
            mass = float(scenario.mass[i])
            body = pymunk.Body(mass, pymunk.moment_for_circle(mass, 0.0, scenario.robot_radius))
            body.position = tuple(start_positions[i])
            body.velocity = tuple(start_velocities[i])
            shape = pymunk.Circle(body, scenario.robot_radius)
            shape.collision_type = ROBOT_COLLISION_TYPE
            shape.elasticity = 0.0
            shape.friction = 0.0
            self.space.add(body, shape)
            self._robot_of_shape[shape] = i
            self._robot_bodies.append(body)
        for (x, y, _), radius in zip(scenario.obstacles, scenario.obstacle_body_radii,
                                     strict=True):
            shape = pymunk.Circle(self.space.static_body, float(radius), (float(x), float(y)))
            shape.collision_type = OBSTACLE_COLLISION_TYPE
            shape.elasticity = 0.0
            shape.friction = 0.0
            self.space.add(shape)
        self.space.on_collision(ROBOT_COLLISION_TYPE, OBSTACLE_COLLISION_TYPE,
                                begin=self._on_robot_obstacle_begin)
        self.space.on_collision(ROBOT_COLLISION_TYPE, ROBOT_COLLISION_TYPE,
                                begin=self._on_robot_robot_begin)

        self.use_batch = BATCH_AVAILABLE if use_batch is None else bool(use_batch)
        self._force_records = np.zeros((n, 2), dtype=np.float64)
        if self.use_batch:
            layout = pymunk.batch.get_body_layout(_STATE_FIELDS)
            self._stride = layout.float_stride
            pos = layout[pymunk.batch.BodyFields.POSITION][0]
            vel = layout[pymunk.batch.BodyFields.VELOCITY][0]
            # A record's position then velocity entries: one slice where they are adjacent.
            self._fields = (slice(pos, pos + 4) if vel == pos + 2
                            else np.array([pos, pos + 1, vel, vel + 1]))
            self._state_buffer = pymunk.batch.Buffer()
            self._force_buffer = pymunk.batch.Buffer()
            self._force_buffer.set_float_buf(self._force_records.reshape(-1))
            self._check_batch_order()

        self.contacts_this_step = np.zeros(n, dtype=np.int64)
        self.contact_events_this_step = 0
        self.obstacle_contacts_total = 0
        self.robot_contacts_total = 0
        self._state = self._read_state()  # (2, N, 2): positions, velocities
        self._positions, self._velocities = self._state
        # The batch whose row k holds this world's state (its arrays are views of that row).
        self._owner: tuple[WorldBatch, int] | None = None

    # -- state ----------------------------------------------------------------------------------
    @property
    def positions(self) -> FloatArray:
        """(N, 2) robot centres [m] (a copy)."""
        return self._positions.copy()

    @property
    def velocities(self) -> FloatArray:
        """(N, 2) robot velocities [m/s] (a copy)."""
        return self._velocities.copy()

    def step(self, command_forces: FloatArray) -> None:
        """Advance one control period ``scenario.dt`` with ``command_forces`` (N, 2) [N] held.

        The formation force is recomputed before every substep, at the upcoming positions.
        """
        if self._owner is None:
            WorldBatch(self.scenario, [self])  # a batch of one becomes the owner
        assert self._owner is not None
        batch, k = self._owner
        forces = np.zeros_like(batch.positions)
        forces[k] = command_forces
        # Through the batch that holds this world's row, so that batch sees the new state.
        active = None if len(batch.worlds) == 1 else np.arange(len(batch.worlds)) == k
        batch.step(forces, active)

    # -- internals ------------------------------------------------------------------------------
    def _begin_step(self) -> None:
        self.contacts_this_step = np.zeros(len(self._robot_bodies), dtype=np.int64)
        self.contact_events_this_step = 0

    def _advance(self, forces: FloatArray, substep: float) -> None:
        """One Pymunk substep with ``forces`` (N, 2) on the robots; the state is read back
        into this world's arrays in place."""
        self._force_records[:] = forces
        self._write_forces()
        self.space.step(substep)
        self._read_state(self._state)

    def _write_forces(self) -> None:
        """Set every robot's ``body.force`` to its row of ``_force_records``."""
        if self.use_batch:
            pymunk.batch.set_space_bodies(self.space, _FORCE_FIELDS, self._force_buffer)
            return
        for body, (fx, fy) in zip(self._robot_bodies, self._force_records.tolist(),
                                  strict=True):
            body.force = (fx, fy)

    def _read_state(self, state: FloatArray | None = None) -> FloatArray:
        """The robots' (2, N, 2) positions and velocities, written into ``state`` if given."""
        if not self.use_batch:
            bodies = self._robot_bodies
            read = np.array([[tuple(body.position) for body in bodies],
                             [tuple(body.velocity) for body in bodies]], dtype=np.float64)
        else:
            self._state_buffer.clear()
            pymunk.batch.get_space_bodies(self.space, _STATE_FIELDS, self._state_buffer)
            records = np.frombuffer(self._state_buffer.float_buf(), dtype=np.float64)
            n = len(self._robot_bodies)
            # (N, position | velocity, xy) records as (position | velocity, N, xy).
            read = records.reshape(-1, self._stride)[:n, self._fields].reshape(n, 2, 2)
            read = read.transpose(1, 0, 2)
        if state is None:
            return read.copy()
        state[...] = read
        return state

    def _check_batch_order(self) -> None:
        """The batch records must start with the robots in insertion order (Pymunk 7.4)."""
        ids = pymunk.batch.Buffer()
        pymunk.batch.get_space_bodies(self.space, pymunk.batch.BodyFields.BODY_ID, ids)
        record_ids = list(memoryview(ids.int_buf()).cast("P"))[: self.scenario.n_agents]
        if record_ids != [body.id for body in self._robot_bodies]:
            raise RuntimeError("pymunk.batch no longer lists dynamic bodies first in insertion "
                               f"order (Pymunk {_pymunk_version()}); FormationWorld needs "
                               "updating (use_batch=False avoids the batch path)")

    def _on_robot_obstacle_begin(self, arbiter: pymunk.Arbiter, space: pymunk.Space,
                                 data: object) -> None:
        robot_shape, _ = arbiter.shapes
        self.contacts_this_step[self._robot_of_shape[robot_shape]] += 1
        self.contact_events_this_step += 1
        self.obstacle_contacts_total += 1

    def _on_robot_robot_begin(self, arbiter: pymunk.Arbiter, space: pymunk.Space,
                              data: object) -> None:
        shape_a, shape_b = arbiter.shapes
        self.contacts_this_step[self._robot_of_shape[shape_a]] += 1
        self.contacts_this_step[self._robot_of_shape[shape_b]] += 1
        self.contact_events_this_step += 1
        self.robot_contacts_total += 1


class WorldBatch:
    """K :class:`FormationWorld` s of one scenario stepped together.

    Per substep the formation force of all K * N robots is one array pass over the K stacked
    spring graphs; then each world's Pymunk space takes its forces, steps and is read back.
    Each world is its own space, so formation k moves exactly as it would alone (no contact
    between formations, no change in Pymunk's contact order). :meth:`FormationWorld.step` is
    the K = 1 case.

    Attributes
    ----------
    worlds : the K worlds; :meth:`replace` swaps one (a new episode).
    positions, velocities : (K, N, 2) states after the last step (the worlds' own arrays are
        views of them).
    state : (2, K, N, 2) the two in one array (``positions`` and ``velocities`` are its halves).
    """

    def __init__(self, scenario: Scenario, worlds: list[FormationWorld]) -> None:
        self.scenario = scenario
        k, n = len(worlds), scenario.n_agents
        ei, ej = model.edges(scenario.stiffness)
        offset = np.repeat(np.arange(k) * n, ei.size)
        self._ei, self._ej = np.tile(ei, k) + offset, np.tile(ej, k) + offset
        self._k_e = np.tile(scenario.stiffness[ei, ej], k)
        self._R_e = np.tile(scenario.rest_lengths[ei, ej], k)
        self._damping = np.tile(scenario.agent_damping, k)
        self._mass = np.tile(scenario.mass, k)
        self._substep = scenario.dt / scenario.physics_substeps
        self.state = np.zeros((2, k, n, 2))
        self.positions, self.velocities = self.state
        self._P, self._V = self.positions.reshape(-1, 2), self.velocities.reshape(-1, 2)  # views
        self.worlds: list[FormationWorld] = list(worlds)
        for i, world in enumerate(worlds):
            self._adopt(i, world)

    def replace(self, k: int, world: FormationWorld) -> None:
        """Make ``world`` formation k's (its state becomes row k). The world it replaces keeps
        a copy of its last state and leaves the batch."""
        old = self.worlds[k]
        if old is not world and old._owner == (self, k):
            old._state = old._state.copy()
            old._positions, old._velocities = old._state
            old._owner = None
        self.worlds[k] = world
        self._adopt(k, world)

    def _adopt(self, k: int, world: FormationWorld) -> None:
        self.state[:, k] = world._state
        world._state = self.state[:, k]
        world._positions, world._velocities = world._state
        world._owner = (self, k)

    def step(self, command_forces: FloatArray, active: NDArray[np.bool_] | None = None) -> None:
        """Advance every world one control period with ``command_forces`` (K, N, 2) [N] held;
        the worlds where ``active`` (K,) is False stand still."""
        substep, P, V = self._substep, self._P, self._V
        mass = self._mass[:, None]
        commands = command_forces.reshape(-1, 2)
        worlds = list(enumerate(self.worlds)) if active is None else [
            (k, world) for k, world in enumerate(self.worlds) if active[k]]
        for _, world in worlds:
            world._begin_step()
        for _ in range(self.scenario.physics_substeps):
            upcoming = P + substep * V  # where Pymunk moves them
            forces = (mass * model.edge_formation_acceleration(
                upcoming, V, self._ei, self._ej, self._k_e, self._R_e, self._damping,
                self._mass) + commands).reshape(command_forces.shape)
            for k, world in worlds:
                world._advance(forces[k], substep)
