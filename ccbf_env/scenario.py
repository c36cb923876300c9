"""The Scenario type: the formation, its virtual springs, the obstacle field and the barrier
gains, validated field by field (the named scenarios are in :mod:`ccbf_env.scenarios`).

Units: metres, seconds, kilograms, newtons. Commands (``u_max``, ``leader_command``, the env's
scaled actions) are *forces* added on top of the formation force, as in the authors' code
(docs/math.md §2.2): the acceleration bound of the paper demo is ``u_max / mass = 30 m/s^2``.
"""

from __future__ import annotations

import dataclasses
import numbers
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from ccbf_env.cbf.params import BarrierParams, FormationModel
from ccbf_env.cbf.sensing import sensed_pairs
from ccbf_env.errors import ConfigError
from ccbf_env.formations import (
    MAX_AGENTS,
)

FloatArray = NDArray[np.float64]
_WIDER = 1.0 + 1e-9  # candidate pairs a hair beyond a distance, so none is lost to rounding

# docs/math.md §2.2: the paper demo's obstacle grid (6 rows x 4 columns, row-major).
_PAPER_OBSTACLE_COLUMNS = (-6.0, -2.0, 2.0, 6.0)

#: Plausible range (low, high, unit) of every numeric scenario field, both ends included; for an
#: array it bounds every entry (each coordinate of positions, velocities, obstacles, the goal and
#: the leader's command; each edge of the spring matrices). Far beyond them the physics or the
#: shield's arithmetic overflows to inf or NaN, or one step takes forever (docs/robustness.md).
FIELD_RANGES: dict[str, tuple[float, float, str]] = {
    "initial_positions": (-1e6, 1e6, "m"),
    "initial_velocities": (-1e4, 1e4, "m/s"),
    "obstacles": (-1e6, 1e6, "m"),
    "mass": (1e-3, 1e4, "kg"),
    "spring_constant": (0.0, 1e5, "N/m"),
    "rest_length": (0.0, 1e4, "m"),
    "damping": (0.0, 1e4, "N s/m"),
    "u_max": (1e-6, 1e6, "N"),
    "leader_command": (-1e6, 1e6, "N"),
    "dt": (1e-5, 1.0, "s"),
    "physics_substeps": (1, 1000, "steps"),
    "max_cycles": (1, 1e12, "control periods"),
    "alpha0": (1e-6, 1e4, "1/s"),
    "alpha1": (1e-6, 1e4, "1/s"),
    "alpha2": (1e-6, 1e4, "1/s"),
    "tau": (1e-6, 10.0, "s"),
    "sensing_radius": (1e-6, 1e6, "m"),
    "agent_safety_distance": (1e-6, 1e3, "m"),
    "robot_radius": (1e-6, 1e3, "m"),
    "contact_clearance": (0.0, 1e3, "m"),
    "goal": (-1e6, 1e6, "m"),
    "goal_radius": (1e-6, 1e6, "m"),
}


def check_range(name: str, value: float | NDArray[np.float64]) -> None:
    """Raise :class:`ConfigError` naming ``name`` and its range unless every entry of the finite
    ``value`` lies in ``FIELD_RANGES[name]``."""
    low, high, unit = FIELD_RANGES[name]
    arr = np.asarray(value, dtype=np.float64)
    outside = (arr < low) | (arr > high)
    if np.any(outside):
        raise ConfigError(f"{name} must be in [{low:g}, {high:g}] {unit}, got "
                          f"{arr[outside].flat[0]:g}")


def real_array(value: Any) -> FloatArray:
    """``value`` as a new float64 array, if every entry is a real number (numpy's bool, int or
    float kinds, or Python objects such as ints beyond int64).

    ``np.array(value, dtype=np.float64)`` alone would read the string ``"3"`` as 3.0 and drop a
    complex number's imaginary part; neither is meant as a quantity, so both are refused.

    Raises
    ------
    TypeError
        If an entry is not a real number (a string, a complex number, None, ...).
    ValueError
        If ``value`` is ragged (numpy's own error).
    """
    raw = np.asarray(value)
    if raw.dtype.kind == "O":
        real = all(isinstance(x, numbers.Real) for x in raw.flat)
    else:
        real = raw.dtype.kind in "biuf"
    if not real:
        raise TypeError(f"not real numbers: {value!r}")
    return np.array(raw, dtype=np.float64)


def paper_obstacles(safety_distance: float = 1.0) -> FloatArray:
    """The 24 point obstacles of the paper's demo as an (24, 3) array of x, y, r_io."""
    rows = []
    for row in range(6):
        for col, x in enumerate(_PAPER_OBSTACLE_COLUMNS):
            y = -10.1 + 4.0 * row + (2.0 if col % 2 == 0 else 0.0)
            rows.append((x, y, safety_distance))
    return np.asarray(rows, dtype=np.float64)


def _as_edge_matrix(value: float | NDArray, n: int, name: str) -> FloatArray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 0:
        return np.full((n, n), float(arr))
    if arr.shape != (n, n):
        raise ConfigError(f"{name} must be a scalar or an ({n}, {n}) matrix, got shape {arr.shape}")
    if not np.allclose(arr, arr.T):
        raise ConfigError(f"{name} must be symmetric")
    return arr.copy()


@dataclass(frozen=True, eq=False)
class Scenario:
    """A formation problem: robots, virtual springs, obstacles, limits and barrier gains.

    Defaults are the paper's 3-agent demo (docs/math.md §2.2). Per-edge quantities
    (``spring_constant``, ``rest_length``, ``damping``) accept a scalar or an (N, N) matrix.
    Every numeric field must lie in its plausible range in :data:`FIELD_RANGES` (tabulated in
    docs/robustness.md), else construction raises :class:`ConfigError` naming the field and the
    range.

    Attributes
    ----------
    initial_positions : (N, 2) robot centres [m], 1 <= N <=
        :data:`~ccbf_env.formations.MAX_AGENTS`; agent 0 is the leader.
    initial_velocities : (N, 2) [m/s]; ``None`` means at rest.
    obstacles : (M, 3) static obstacles: x, y and the safety distance r_io [m] measured between
        robot centre and obstacle centre, as in the paper's h = ||p_i - p_o||^2 - r_io^2.
    mass : robot mass [kg], scalar or (N,).
    spring_constant, rest_length, damping : virtual spring k_ij [N/m], R_ij [m], b_ij [N s/m].
    damping_convention : ``"edge_sum"`` (authors' code: b_i = sum_j b_ij) or ``"single"``
        (b_i = mean_j b_ij), docs/math.md §4.1.
    graph : (N, N) adjacency of the formation (communication = spring graph), bools or 0/1,
        symmetric, no self-loops; ``None`` means fully connected.
    u_max : bound on each component of a robot's additive command force [N].
    leader_command : the leader's constant nominal force [N] (the paper's pull).
    dt : control period [s]; commands are held over it (zero-order hold).
    physics_substeps : Pymunk steps per control period.
    max_cycles : episode length in control periods.
    alpha0, alpha1, alpha2 : linear class-K gains of the high-order CBF chain [1/s].
    tau : look-ahead of the neighbour velocity-to-acceleration conversion [s] (docs/math.md §8.5).
    sensing_radius : robots use obstacles and robots within this distance [m]; ``None`` = all.
    agent_safety_distance : required centre-to-centre distance between two robots [m].
    robot_radius : physical (Pymunk) radius of a robot [m]. Obstacle bodies get radius
        r_io - robot_radius - contact_clearance, so any contact implies a safety violation.
    goal : (2,) target of the formation centroid [m]; ``None`` = no goal.
    goal_radius : the episode terminates when the centroid is within this distance of the goal.
    """

    name: str = "paper"
    initial_positions: FloatArray = field(
        default_factory=lambda: np.array([[-12.0, 0.0], [-15.0, 2.0], [-15.0, -2.0]])
    )
    initial_velocities: FloatArray | None = None
    obstacles: FloatArray = field(default_factory=paper_obstacles)
    mass: float | FloatArray = 0.5
    spring_constant: float | FloatArray = 3.0
    rest_length: float | FloatArray = 3.0
    damping: float | FloatArray = 1.0
    damping_convention: Literal["edge_sum", "single"] = "edge_sum"
    graph: NDArray[np.bool_] | None = None
    u_max: float = 15.0
    leader_command: FloatArray = field(default_factory=lambda: np.array([14.0, 1.0]))
    dt: float = 0.01
    physics_substeps: int = 1
    max_cycles: int = 1300
    alpha0: float = 10.0
    alpha1: float = 10.0
    alpha2: float = 10.0
    tau: float = 0.01
    sensing_radius: float | None = None
    agent_safety_distance: float = 1.0
    robot_radius: float = 0.4
    contact_clearance: float = 0.01
    goal: FloatArray | None = field(default_factory=lambda: np.array([20.0, 1.0]))
    goal_radius: float = 1.0

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        pos = self._finite_array("initial_positions", self.initial_positions)
        if pos.ndim != 2 or pos.shape[1] != 2 or not 1 <= pos.shape[0] <= MAX_AGENTS:
            raise ConfigError(f"initial_positions must have shape (N, 2) with N robots in "
                              f"[1, {MAX_AGENTS}], got {pos.shape}")
        n = pos.shape[0]
        set_(self, "initial_positions", pos)
        vel = np.zeros((n, 2)) if self.initial_velocities is None else self._finite_array(
            "initial_velocities", self.initial_velocities
        )
        if vel.shape != (n, 2):
            raise ConfigError(f"initial_velocities must have shape ({n}, 2), got {vel.shape}")
        set_(self, "initial_velocities", vel)
        obs = self._finite_array("obstacles", self.obstacles)
        if obs.size == 0:
            obs = np.zeros((0, 3))
        if obs.ndim != 2 or obs.shape[1] != 3:
            raise ConfigError(f"obstacles must have shape (M, 3) (x, y, r_io), got {obs.shape}")
        set_(self, "obstacles", obs)
        mass = self._finite_array("mass", self.mass)
        mass = np.full(n, float(mass)) if mass.ndim == 0 else mass
        if mass.shape != (n,):
            raise ConfigError(f"mass must be a scalar or ({n},), got shape {mass.shape}")
        set_(self, "mass", mass)
        for name in ("spring_constant", "rest_length", "damping"):
            set_(self, name, _as_edge_matrix(self._finite_array(name, getattr(self, name)), n,
                                             name))
        set_(self, "graph", ~np.eye(n, dtype=bool) if self.graph is None
             else self._adjacency(self.graph, n))
        lead = self._finite_array("leader_command", self.leader_command)
        if lead.shape != (2,):
            raise ConfigError(f"leader_command must have shape (2,), got {lead.shape}")
        set_(self, "leader_command", lead)
        if self.goal is not None:
            goal = self._finite_array("goal", self.goal)
            if goal.shape != (2,):
                raise ConfigError(f"goal must have shape (2,) or be None, got {goal.shape}")
            set_(self, "goal", goal)
        if not (isinstance(self.damping_convention, str)
                and self.damping_convention in ("edge_sum", "single")):
            raise ConfigError(
                "damping_convention must be 'edge_sum' or 'single', "
                f"got {self.damping_convention!r}"
            )
        self._check_scalars()
        for name in FIELD_RANGES:
            if getattr(self, name) is not None:
                check_range(name, getattr(self, name))
        self._check_relations()
        self._check_geometry()

    # -- validation -------------------------------------------------------------------------
    @staticmethod
    def _finite_array(name: str, value: Any) -> FloatArray:
        try:
            arr = real_array(value)
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"{name} must be numeric, got {value!r}") from exc
        if not np.all(np.isfinite(arr)):
            raise ConfigError(f"{name} contains NaN or inf")
        return arr

    @staticmethod
    def _adjacency(value: Any, n: int) -> NDArray[np.bool_]:
        """``graph`` as an (n, n) bool matrix; its entries must be bools or 0/1 (a spring is
        there or not), symmetric, and no robot coupled to itself."""
        arr = np.asarray(value)
        if arr.shape != (n, n):
            raise ConfigError(f"graph must be an ({n}, {n}) adjacency matrix, got {arr.shape}")
        if arr.dtype != np.bool_:
            binary = np.isin(arr, (0, 1)) if arr.dtype.kind in "iuf" else np.zeros(arr.shape, bool)
            if not binary.all():
                i, j = np.argwhere(~binary)[0]
                raise ConfigError(f"graph entries must be True/False or 0/1, got graph[{i}, {j}] "
                                  f"= {np.asarray(arr[i, j]).item()!r}")
        graph = arr.astype(bool)
        if not np.array_equal(graph, graph.T):
            raise ConfigError("graph must be symmetric (springs and links are two-way)")
        loops = np.flatnonzero(graph.diagonal())
        if loops.size:
            raise ConfigError(f"graph must have no self-loops (a robot has no spring to itself), "
                              f"got graph[{loops[0]}, {loops[0]}] set (agent_{loops[0]})")
        return graph

    def _check_scalars(self) -> None:
        """Every scalar field is a finite number (an integer where it counts); not a bool."""
        reals = ("u_max", "dt", "alpha0", "alpha1", "alpha2", "tau", "agent_safety_distance",
                 "robot_radius", "contact_clearance", "goal_radius", "sensing_radius")
        for name in reals:
            value = getattr(self, name)
            if name == "sensing_radius" and value is None:
                continue
            if isinstance(value, bool) or not (
                    isinstance(value, (int, float, np.floating, np.integer))
                    and np.isfinite(value)):
                raise ConfigError(f"{name} must be a finite number, got {value!r}")
        for name in ("physics_substeps", "max_cycles"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise ConfigError(f"{name} must be an integer, got {value!r}")

    def _check_relations(self) -> None:
        """Constraints between fields: clearance, sensing radius and robot size."""
        if not (0 <= self.contact_clearance < self.robot_radius):
            raise ConfigError(
                f"contact_clearance must be in [0, robot_radius), got {self.contact_clearance!r}"
            )
        if self.sensing_radius is not None:
            if self.sensing_radius <= self.agent_safety_distance or (
                self.n_obstacles and self.sensing_radius <= self.obstacles[:, 2].max()
            ):
                raise ConfigError(
                    "sensing_radius must exceed every safety distance (robots could not see "
                    f"what they must avoid), got {self.sensing_radius}"
                )
        if 2 * self.robot_radius > self.agent_safety_distance - self.contact_clearance:
            raise ConfigError(
                f"robot_radius {self.robot_radius} is too large: two robots would touch before "
                f"violating agent_safety_distance {self.agent_safety_distance}"
            )

    def _check_geometry(self) -> None:
        pos, obs = self.initial_positions, self.obstacles
        if obs.size:
            if np.any(obs[:, 2] <= 0):
                k = int(np.argmax(obs[:, 2] <= 0))
                raise ConfigError(f"obstacles[{k}] has safety distance {obs[k, 2]}; must be > 0")
            small = obs[:, 2] - self.robot_radius - self.contact_clearance <= 0
            if np.any(small):
                k = int(np.argmax(small))
                raise ConfigError(
                    f"obstacles[{k}] safety distance {obs[k, 2]} must exceed robot_radius + "
                    f"contact_clearance = {self.robot_radius + self.contact_clearance}"
                )
            # Only pairs within the largest safety distance can be too close (sensing.py).
            rows, cols = sensed_pairs(pos, obs[:, :2], _WIDER * float(obs[:, 2].max()))
            dist = np.linalg.norm(pos[rows] - obs[cols, :2], axis=-1)
            bad = np.nonzero(dist < obs[cols, 2])[0]
            if bad.size:
                i, o, k = rows[bad[0]], cols[bad[0]], bad[0]
                raise ConfigError(
                    f"initial_positions: agent_{i} starts {dist[k]:.3f} m from obstacle {o}, "
                    f"inside its safety distance {obs[o, 2]}"
                )
        if self.n_agents > 1:
            rows, cols = sensed_pairs(pos, pos, _WIDER * self.agent_safety_distance,
                                      self_offset=0)
            dist = np.linalg.norm(pos[rows] - pos[cols], axis=-1)
            if dist.size and dist.min() < self.agent_safety_distance:
                k = int(np.argmin(dist))  # the closest pair, the first in row-major order
                i, j = rows[k], cols[k]
                raise ConfigError(
                    f"initial_positions: agent_{i} and agent_{j} start {dist[k]:.3f} m apart, "
                    f"closer than agent_safety_distance {self.agent_safety_distance}"
                )

    # -- derived quantities (properties so overrides never leave them stale) ---------------
    @property
    def n_agents(self) -> int:
        return int(self.initial_positions.shape[0])

    @property
    def n_obstacles(self) -> int:
        return int(self.obstacles.shape[0])

    @cached_property
    def stiffness(self) -> FloatArray:
        """(N, N) k_ij on formation edges, 0 elsewhere."""
        return np.where(self.graph, self.spring_constant, 0.0)

    @cached_property
    def rest_lengths(self) -> FloatArray:
        """(N, N) R_ij on formation edges, 0 elsewhere."""
        return np.where(self.graph, self.rest_length, 0.0)

    @cached_property
    def agent_damping(self) -> FloatArray:
        """(N,) damping coefficient b_i of each robot [N s/m] (docs/math.md §4.1)."""
        edges = np.where(self.graph, self.damping, 0.0)
        total = edges.sum(axis=1)
        if self.damping_convention == "edge_sum":
            return total
        degree = np.maximum(self.graph.sum(axis=1), 1)
        return total / degree

    @cached_property
    def model(self) -> FormationModel:
        """The formation dynamics and force bound, as the shield's mathematics takes them."""
        return FormationModel(self.mass, self.agent_damping, self.graph, self.stiffness,
                              self.rest_lengths, self.u_max)

    @cached_property
    def barrier(self) -> BarrierParams:
        """The barrier chain and the sensing model, as the shield's mathematics takes them."""
        return BarrierParams(self.alpha0, self.alpha1, self.alpha2, self.tau,
                             self.agent_safety_distance, self.sensing_radius, self.dt)

    @property
    def obstacle_body_radii(self) -> FloatArray:
        """(M,) physical radii of the static obstacle circles [m]."""
        return self.obstacles[:, 2] - self.robot_radius - self.contact_clearance

    @property
    def duration(self) -> float:
        """Episode length [s]."""
        return self.max_cycles * self.dt

    def replace(self, **changes: Any) -> Scenario:
        """A copy with ``changes`` applied and validated (unknown names raise ConfigError)."""
        names = {f.name for f in dataclasses.fields(self)}
        unknown = sorted(set(changes) - names)
        if unknown:
            raise ConfigError(f"unknown scenario field(s) {unknown}; valid: {sorted(names)}")
        return dataclasses.replace(self, **changes)
