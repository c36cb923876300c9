"""Scenarios: the formation, its virtual springs, the obstacle field and the barrier gains.

Units: metres, seconds, kilograms, newtons. Commands (``u_max``, ``leader_command``, the env's
scaled actions) are *forces* added on top of the formation force, as in the authors' code
(docs/math.md §2.2): the acceleration bound of the paper demo is ``u_max / mass = 30 m/s^2``.

Named scenarios (``make_scenario(name, **overrides)``); with their defaults the goal-seeking
leader (``policies.GoalSeekingLeaderPolicy``) reaches the goal under the collaborative shield
in every one that has a goal:

===============  ================================================================================
``paper``        the paper's 3-agent demo (docs/math.md §2.2): 24 obstacles, leader pull (14, 1) N,
                 goal (20, 1) m, 20 s (the paper's demo, ``ccbf demo``, stops at 13 s)
``random``       seeded field of ``n_agents`` robots and ``n_obstacles`` obstacles, fixed density
``dense_field``  the random generator with twice the obstacle density
``corridor``     a formation squeezing between two walls of posts
``crossing``     the leader turns back through the line of its followers: robots cross each other
``tow_help``     S-TOW-HELP of docs/math.md §8.9: collaboration is needed and suffices
``tow_limit``    S-TOW-LIMIT: only the centralized filter is safe
``gate``         S-GATE: a gap narrower than the formation; nothing is a fix. **No goal**: there
                 is none a safe formation could reach, so no finish rate is reported
===============  ================================================================================

Every named scenario takes ``n_agents``, ``shape``, ``spacing``, ``springs`` and ``neighbors``,
which build its robots with :func:`ccbf_env.formations.build_formation`
(``make_scenario("tow_help", n_agents=5)``, ``make_scenario("paper", shape="line")``).
"""

from __future__ import annotations

import dataclasses
import inspect
import math
import numbers
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from ccbf_env.cbf.params import BarrierParams, FormationModel
from ccbf_env.cbf.sensing import sensed_pairs
from ccbf_env.errors import ConfigError
from ccbf_env.formations import (
    DEFAULT_NEIGHBORS,
    FORMATION_KEYWORDS,
    MAX_AGENTS,
    PER_ROBOT_FIELDS,
    build_formation,
    check_n_agents,
    check_robot_count,
    default_springs,
    pairwise_distances,
    shape_points,
    spring_graph,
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


# -- named scenarios -------------------------------------------------------------------------

_SCENARIO_FIELDS = tuple(f.name for f in dataclasses.fields(Scenario))


def _field_defaults() -> dict[str, Any]:
    """Every :class:`Scenario` field at its default (the paper's values)."""
    return {f.name: f.default_factory() if f.default_factory is not dataclasses.MISSING
            else f.default for f in dataclasses.fields(Scenario)}


def _formation_fields(own: dict[str, Any], n_agents: int | None, shape: str | None,
                      spacing: float | None, springs: str | None, neighbors: int | None, *,
                      leader: tuple[float, float], shape_default: str,
                      spacing_default: float) -> dict[str, Any]:
    """The robots of a named scenario: its own (``own``: at least ``initial_positions``), or,
    when ``n_agents`` differs from their count or ``shape`` or ``spacing`` is given, a formation
    of :func:`~ccbf_env.formations.build_formation` with robot 0 at ``leader`` facing +x.
    ``springs`` or ``neighbors`` set the spring graph over whichever robots result."""
    own_count = int(np.shape(own["initial_positions"])[0])
    if (n_agents is None or n_agents == own_count) and shape is None and spacing is None:
        fields = dict(own)
        if springs is not None or neighbors is not None:
            fields["graph"] = spring_graph(np.asarray(fields["initial_positions"], dtype=float),
                                           springs or ("knn" if neighbors else "complete"),
                                           neighbors or DEFAULT_NEIGHBORS)
        return fields
    if springs is None and neighbors is not None:
        springs = "knn"
    formation = build_formation(own_count if n_agents is None else n_agents,
                                shape or shape_default,
                                spacing_default if spacing is None else spacing, leader,
                                springs=springs, neighbors=neighbors or DEFAULT_NEIGHBORS)
    return formation.scenario_fields()


def _label(name: str, fields: dict[str, Any], own_count: int, shape: str | None) -> str:
    """``name``, with ``:N=...`` and ``:shape=...`` when the formation was rebuilt."""
    n = int(np.shape(fields["initial_positions"])[0])
    return name + (f":N={n}" if n != own_count else "") + (f":shape={shape}" if shape else "")


def _assemble(name: str, defaults: dict[str, Any], overrides: dict[str, Any]) -> Scenario:
    """The named scenario from its ``defaults`` updated with ``overrides`` (Scenario fields).

    A robot count that the per-robot fields do not share raises one ConfigError naming all of
    them (:func:`~ccbf_env.formations.check_robot_count`) before the Scenario checks one at a
    time.
    """
    fields = {**defaults, **overrides}
    check_robot_count({**_field_defaults(), **fields}, f"scenario {name!r}",
                      given=[key for key in overrides if key in PER_ROBOT_FIELDS
                             or key == "initial_positions"])
    return Scenario(**fields)


def paper(n_agents: int | None = None, shape: str | None = None, spacing: float | None = None,
          springs: str | None = None, neighbors: int | None = None,
          **overrides: Any) -> Scenario:
    """The paper's 3-agent demo with every parameter of docs/math.md §2.2, and its goal (20, 1) m.

    ``n_agents`` (other than 3), ``shape`` or ``spacing`` replace its three robots by a
    formation of :func:`~ccbf_env.formations.build_formation` (default a wedge, 3 m spacing =
    the paper's rest length), the leader at the paper's start (-12, 0) m.
    """
    defaults = _field_defaults()
    own = {key: defaults[key] for key in ("initial_positions", "graph", "rest_length")}
    fields = _formation_fields(own, n_agents, shape, spacing, springs, neighbors,
                               leader=(-12.0, 0.0), shape_default="wedge", spacing_default=3.0)
    # 20 s: the goal-seeking leader reaches the goal in about 16 s (the demo stops at 13 s)
    return _assemble("paper", {"name": _label("paper", fields, 3, shape), **fields,
                               "max_cycles": 2000}, overrides)


def _too_close(q: tuple[float, float], x: float, y: float, distance: float) -> bool:
    """|q - (x, y)| < distance, rounded as ``np.linalg.norm`` rounds it."""
    dx, dy = q[0] - x, q[1] - y
    return math.sqrt(dx * dx + dy * dy) < distance


def _place_obstacles(rng: np.random.Generator, count: int, x_range: tuple[float, float],
                     y_range: tuple[float, float], starts: FloatArray,
                     r_io: float) -> FloatArray | None:
    """(count, 3) obstacles (x, y, r_io) drawn uniformly in the box, each kept only if its centre
    is 2.5 r_io from every kept one and 2 r_io from every start; None after 200 (count + 1)
    draws.

    Draw k is the k-th (x, y) pair of ``rng``'s uniform stream, as one scalar draw per axis
    would give it; the distances are tested exactly as ``np.linalg.norm`` computes them. Kept
    centres are looked up in a grid of cells wider than 2.5 r_io, so a draw costs O(1).
    """
    limit = 200 * (count + 1)
    low, high = np.array([x_range[0], y_range[0]]), np.array([x_range[1], y_range[1]])
    cell = 2.5 * r_io * 1.01
    grid: dict[tuple[int, int], list[tuple[float, float]]] = {}
    kept: list[tuple[float, float, float]] = []
    attempts = 0
    while len(kept) < count:
        chunk = min(1024, limit - attempts)
        if chunk <= 0:
            return None
        draws = rng.uniform(np.broadcast_to(low, (chunk, 2)), np.broadcast_to(high, (chunk, 2)))
        dx = starts[None, :, 0] - draws[:, None, 0]
        dy = starts[None, :, 1] - draws[:, None, 1]
        clear = ~np.any(np.sqrt(dx * dx + dy * dy) < 2.0 * r_io, axis=1)
        for k in range(chunk):
            attempts += 1
            if not clear[k]:
                continue
            x, y = float(draws[k, 0]), float(draws[k, 1])
            cx, cy = math.floor(x / cell), math.floor(y / cell)
            if any(_too_close(q, x, y, 2.5 * r_io) for i in (-1, 0, 1) for j in (-1, 0, 1)
                   for q in grid.get((cx + i, cy + j), ())):
                continue
            kept.append((x, y, r_io))
            grid.setdefault((cx, cy), []).append((x, y))
            if len(kept) == count:
                break
    return np.asarray(kept, dtype=np.float64).reshape(-1, 3)


def random_field(
    n_agents: int = 5,
    n_obstacles: int | None = None,
    seed: int = 0,
    obstacle_density: float = 0.04,
    spacing: float = 2.0,
    neighbors: int = DEFAULT_NEIGHBORS,
    shape: str | None = None,
    springs: str | None = None,
    **overrides: Any,
) -> Scenario:
    """Seeded random field at fixed obstacle density.

    Robots start in ``shape`` (:mod:`ccbf_env.formations`; None: a grid), ``spacing`` apart,
    each jittered by up to 0.2 ``spacing`` per axis, left of the field, at rest, with rest
    lengths equal to their initial distances (the formation starts in equilibrium). The spring
    graph is complete up to 6 robots and a connected ``neighbors``-nearest graph above
    (``springs`` chooses). The field's area grows with N so that ``obstacle_density``
    (obstacles per m^2) is fixed; the leader pulls toward the goal on the far side. Edge
    damping 0.2 N s/m: with the paper's 1 N s/m the leader alone tows five robots at under
    1 m/s and no formation reaches the goal within the episode.
    """
    rng = np.random.default_rng(seed)
    grid = shape_points(shape or "grid", n_agents, spacing)
    starts = grid + rng.uniform(-0.2, 0.2, size=grid.shape) * spacing
    cols = int(np.ceil(np.sqrt(n_agents)))
    height = max(cols * spacing * 2.5, 12.0)
    length = max(2.0 * height, 16.0)
    if n_obstacles is None:
        n_obstacles = int(round(obstacle_density * length * height))
    r_io = 1.0
    # Centres stay 2.5 r_io apart: more discs than a hexagonal packing holds cannot fit.
    capacity = 0.9069 * length * height / (np.pi * (1.25 * r_io) ** 2)
    if n_obstacles > capacity:
        raise ConfigError(
            f"random_field: {n_obstacles} obstacles cannot fit 2.5 m apart in a "
            f"{length:.0f} x {height:.0f} m field (at most ~{int(capacity)}); lower n_obstacles"
        )
    start_x = starts[:, 0].max() + 4.0
    obstacles = _place_obstacles(rng, n_obstacles, (start_x, start_x + length),
                                 (-height / 2, height / 2), starts, r_io)
    if obstacles is None:
        raise ConfigError(
            f"random_field: could not place {n_obstacles} obstacles with the safety distances "
            f"satisfied in a {length:.0f} x {height:.0f} m field; lower n_obstacles"
        )
    goal = np.array([start_x + length + 4.0, 0.0])
    direction = (goal - starts[0]) / np.linalg.norm(goal - starts[0])
    defaults: dict[str, Any] = dict(
        name=f"random:N={n_agents}" + (f":shape={shape}" if shape else ""),
        initial_positions=starts,
        obstacles=obstacles,
        rest_length=pairwise_distances(starts),
        graph=spring_graph(starts, default_springs(n_agents) if springs is None else springs,
                           neighbors),
        damping=0.2,
        leader_command=0.6 * 15.0 * direction,
        goal=goal,
        goal_radius=2.0,
        max_cycles=2000,
        sensing_radius=6.0,
    )
    return _assemble("random", defaults, overrides)


def dense_field(n_agents: int = 5, n_obstacles: int | None = None, seed: int = 0,
                spacing: float = 2.0, neighbors: int = DEFAULT_NEIGHBORS,
                shape: str | None = None, springs: str | None = None,
                **overrides: Any) -> Scenario:
    """The random generator (:func:`random_field`) at twice the default obstacle density."""
    scen = random_field(n_agents=n_agents, n_obstacles=n_obstacles, seed=seed,
                        obstacle_density=0.08, spacing=spacing, neighbors=neighbors,
                        shape=shape, springs=springs, **overrides)
    return scen.replace(name=scen.name.replace("random", "dense_field", 1))


def corridor(n_agents: int = 3, gap: float = 5.0, shape: str | None = None, spacing: float = 2.0,
             springs: str | None = None, neighbors: int | None = None,
             **overrides: Any) -> Scenario:
    """A formation led through a straight corridor of posts, ``gap`` metres between wall centres.

    The robots start in ``shape`` (None: single file), ``spacing`` apart, the leader at
    (-6, 0) m, 6 m before the first posts; the goal (30, 0) m lies 6 m past the last.
    """
    xs = np.arange(0.0, 24.0, 1.6)
    walls = [(x, y, 1.0) for x in xs for y in (gap / 2 + 1.0, -gap / 2 - 1.0)]
    formation = build_formation(n_agents, shape or "column", spacing, leader=(-6.0, 0.0),
                                springs=springs,
                                neighbors=neighbors or DEFAULT_NEIGHBORS)
    defaults: dict[str, Any] = dict(
        name="corridor" + (f":shape={shape}" if shape else ""),
        **formation.scenario_fields(),
        obstacles=np.asarray(walls),
        leader_command=np.array([8.0, 0.0]),
        goal=np.array([30.0, 0.0]),
        goal_radius=2.0,
        max_cycles=2000,
    )
    return _assemble("corridor", defaults, overrides)


def crossing(n_agents: int = 4, spacing: float = 2.4, shape: str | None = None,
             springs: str | None = None, neighbors: int | None = None,
             **overrides: Any) -> Scenario:
    """Robots crossing each other: the leader turns back through the line of its followers.

    The leader starts 3 m ahead (+x) of a line abreast of the ``n_agents - 1`` followers,
    ``spacing`` metres apart across the direction of travel; the goal lies 16 m behind the line.
    The leader must pass the line and the towed followers turn round and cross each other's
    paths; with an odd number of followers (the default, 3) the leader heads straight at the
    middle one. With ``shape`` the whole group starts in that formation instead, the leader
    in front at (3, 0) m, facing away from the goal. No obstacles: only the inter-agent rows
    keep the robots apart. Light edge damping (0.2 N s/m) so that the leader alone can tow the
    group.
    """
    check_n_agents(n_agents, minimum=2)
    followers = n_agents - 1
    line = [(0.0, (k - (followers - 1) / 2) * spacing) for k in range(followers)]
    starts = np.array([(3.0, 0.0), *line])
    own = {"initial_positions": starts, "graph": None, "rest_length": pairwise_distances(starts)}
    fields = _formation_fields(own, None, shape, None, springs, neighbors, leader=(3.0, 0.0),
                               shape_default="line", spacing_default=spacing)
    defaults: dict[str, Any] = dict(
        name="crossing" + (f":shape={shape}" if shape else ""),
        **fields,
        obstacles=np.zeros((0, 3)),
        damping=0.2,
        leader_command=np.array([-9.0, 0.0]),
        goal=np.array([-16.0, 0.0]),
        goal_radius=1.0,
        max_cycles=1200,
    )
    return _assemble("crossing", defaults, overrides)


_TOW_STARTS = ((0.0, 0.0), (-2.6, 1.5), (-2.6, -1.5))  # m: a wedge, 3 m between robots


def _tow(u_max_accel: float, posts: list[tuple[float, float]], label: str,
         goal: tuple[float, float] | None, max_cycles: int, n_agents: int | None,
         shape: str | None, spacing: float | None, springs: str | None,
         neighbors: int | None, overrides: dict[str, Any]) -> Scenario:
    """Common set-up of the §8.9 stress scenarios (accelerations converted to forces, m = 0.5):
    three robots in a wedge moving at 2 m/s, or the formation asked for (robot 0 at the origin,
    default a wedge of 3 m spacing), every robot at 2 m/s."""
    mass = 0.5
    starts = np.array(_TOW_STARTS)
    own = {"initial_positions": starts, "graph": None, "rest_length": pairwise_distances(starts)}
    fields = _formation_fields(own, n_agents, shape, spacing, springs, neighbors,
                               leader=(0.0, 0.0), shape_default="wedge", spacing_default=3.0)
    n = int(np.shape(fields["initial_positions"])[0])
    defaults: dict[str, Any] = dict(
        name=_label(label, fields, 3, shape),
        **fields,
        initial_velocities=np.tile([2.0, 0.0], (n, 1)),
        obstacles=np.array([(x, y, 1.0) for x, y in posts]),
        mass=mass,
        spring_constant=30.0,
        damping=0.1,
        u_max=u_max_accel * mass,
        leader_command=np.array([u_max_accel * mass, 0.0]),
        alpha0=5.0,
        alpha1=5.0,
        alpha2=5.0,
        max_cycles=max_cycles,
        goal=None if goal is None else np.array(goal),
        goal_radius=1.0,
    )
    return _assemble(label, defaults, overrides)


def tow_help(n_agents: int | None = None, shape: str | None = None,
             spacing: float | None = None, springs: str | None = None,
             neighbors: int | None = None, **overrides: Any) -> Scenario:
    """S-TOW-HELP (docs/math.md §8.9): one obstacle on a follower's path; collaboration suffices.
    Goal (14, 0) m, 800 steps."""
    return _tow(10.0, [(6.0, -1.5)], "tow_help", (14.0, 0.0), 800, n_agents, shape, spacing,
                springs, neighbors, overrides)


def tow_limit(n_agents: int | None = None, shape: str | None = None,
              spacing: float | None = None, springs: str | None = None,
              neighbors: int | None = None, **overrides: Any) -> Scenario:
    """S-TOW-LIMIT: as S-TOW-HELP with u_max = 6 m/s^2; only the centralized filter is safe.
    Goal (14, 0) m, 1000 steps (the weaker pull needs about 830 to reach it)."""
    return _tow(6.0, [(6.0, -1.5)], "tow_limit", (14.0, 0.0), 1000, n_agents, shape, spacing,
                springs, neighbors, overrides)


def gate(n_agents: int | None = None, shape: str | None = None, spacing: float | None = None,
         springs: str | None = None, neighbors: int | None = None,
         **overrides: Any) -> Scenario:
    """S-GATE: posts at (6, +-2.3), a gap narrower than the formation; no filter passes safely.

    It has **no goal**: the formation cannot pass the gap without violating a safety distance,
    so a safe filter stops it in front of the posts and there is nothing to finish. The
    question is only whether a filter stays safe (the finish and success rates of ``ccbf eval``
    are "-"; the goal-seeking and consensus policies refuse it); the leader's pull is the
    paper's constant one (``constant_leader``).
    """
    return _tow(10.0, [(6.0, 2.3), (6.0, -2.3)], "gate", None, 800, n_agents, shape, spacing,
                springs, neighbors, overrides)


SCENARIOS: dict[str, Callable[..., Scenario]] = {
    "paper": paper,
    "random": random_field,
    "dense_field": dense_field,
    "corridor": corridor,
    "crossing": crossing,
    "tow_help": tow_help,
    "tow_limit": tow_limit,
    "gate": gate,
}


def make_scenario(scenario: str | Scenario = "paper", **overrides: Any) -> Scenario:
    """Build a named scenario, or apply ``overrides`` to a given :class:`Scenario`.

    ``overrides`` are :class:`Scenario` fields and the named scenario's own keywords: every
    named scenario takes ``n_agents``, ``shape``, ``spacing``, ``springs`` and ``neighbors``
    (:mod:`ccbf_env.formations`), ``random`` and ``dense_field`` also ``n_obstacles``, ``seed``
    and ``obstacle_density``, ``corridor`` ``gap``.

    >>> make_scenario("paper").n_agents
    3
    >>> make_scenario("random", n_agents=8, seed=1).n_agents
    8
    >>> make_scenario("paper", n_agents=5, shape="line").initial_positions[:, 1].tolist()
    [0.0, 3.0, -3.0, 6.0, -6.0]

    Raises
    ------
    ConfigError
        If the name or a keyword is unknown, a value is invalid, or the per-robot fields do not
        share one robot count (one error naming every such field).
    """
    if isinstance(scenario, Scenario):
        if not overrides:
            return scenario
        building = sorted(set(overrides) & set(FORMATION_KEYWORDS))
        if building:
            raise ConfigError(
                f"{building} build the formation of a named scenario (make_scenario(NAME, "
                f"n_agents=...)); for a Scenario object pass the fields of "
                f"ccbf_env.formations.build_formation(...).scenario_fields() instead")
        if "initial_positions" in overrides:
            fields = {f.name: getattr(scenario, f.name) for f in dataclasses.fields(scenario)}
            check_robot_count({**fields, **overrides}, f"scenario {scenario.name!r}",
                              given=[key for key in overrides if key in PER_ROBOT_FIELDS
                                     or key == "initial_positions"])
        return scenario.replace(**overrides)
    if scenario not in SCENARIOS:
        raise ConfigError(f"unknown scenario {scenario!r}; choose from {sorted(SCENARIOS)}")
    factory = SCENARIOS[scenario]
    own = [name for name, parameter in inspect.signature(factory).parameters.items()
           if parameter.kind is inspect.Parameter.POSITIONAL_OR_KEYWORD]
    unknown = sorted(set(overrides) - set(own) - set(_SCENARIO_FIELDS))
    if unknown:
        raise ConfigError(f"scenario {scenario!r}: unknown keyword(s) {unknown}; valid: its own "
                          f"{own} and the Scenario fields {sorted(_SCENARIO_FIELDS)}")
    return factory(**overrides)
