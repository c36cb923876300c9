"""The formation builder: N robots in a shape, their spring graph and rest lengths.

A formation is where the robots start (``initial_positions``), which pairs are coupled by a
virtual spring (``graph``, also the communication graph) and the springs' rest lengths
(``rest_length``, the distances of the shape, so the formation starts in equilibrium). Every
named scenario builds its robots with :func:`build_formation` when it is given ``n_agents``
(other than its own count), ``shape``, ``spacing`` or ``springs``:
``make_scenario("paper", n_agents=7, shape="circle")``.

Shapes, front along +x before rotation, robot 0 (the leader) in front; neighbouring robots are
``spacing`` metres apart and no pair is closer:

==========  ===================================================================================
``line``    side by side across the direction of travel, robot 0 in the middle, the others
            alternating left and right
``column``  single file, robot 0 in front
``wedge``   robot 0 at the apex, the others alternating on two arms 30 degrees off the axis
            behind it (robots 0, 1 and 2 form an equilateral triangle)
``circle``  evenly spaced on a circle, robot 0 in front
``grid``    rows of ceil(sqrt(N)) robots across the direction of travel, the first row in front
            (robot 0 at its left end), further rows behind
==========  ===================================================================================

Spring graphs: ``complete`` (every pair, the paper's choice) or ``knn`` (each robot to its
``neighbors`` nearest, plus the edges of a minimum spanning tree so that the formation is one
connected piece). Scenarios use ``complete`` up to :data:`COMPLETE_UP_TO` robots and ``knn``
above unless told otherwise.

>>> formation = build_formation(4, "column", spacing=2.0, leader=(0.0, 0.0))
>>> formation.positions[:, 0].tolist()
[0.0, -2.0, -4.0, -6.0]
>>> formation.rest_length[0, 3]
6.0
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ccbf_env.errors import ConfigError

FloatArray = NDArray[np.float64]

SHAPES: tuple[str, ...] = ("line", "column", "wedge", "circle", "grid")
SPRING_GRAPHS: tuple[str, ...] = ("complete", "knn")
COMPLETE_UP_TO = 6  # robots; larger formations get a k-nearest graph by default
DEFAULT_NEIGHBORS = 4  # k of the k-nearest spring graph
FORMATION_KEYWORDS: tuple[str, ...] = ("n_agents", "shape", "spacing", "springs", "neighbors")
"""The keywords of every named scenario that build its formation (:func:`build_formation`)."""
MAX_AGENTS = 5000
"""The most robots a formation may have. A scenario keeps its per-edge fields as dense (N, N)
matrices, about 50 N^2 bytes with those derived from them (49 MB measured at N = 1,000, so
1.2 GB at this bound); a larger count is refused before anything is allocated
(docs/robustness.md)."""


def _alternating_ranks(n: int) -> FloatArray:
    """0, +1, -1, +2, -2, ...: robot 0 in the middle, the others alternating to either side."""
    k = np.arange(n)
    return np.ceil(k / 2) * np.where(k % 2 == 1, 1.0, -1.0)


def shape_points(shape: str, n_agents: int, spacing: float) -> FloatArray:
    """Robot positions (N, 2) [m] of a shape (module table), front along +x.

    The placement is the shape's own: robot 0 at the origin for ``line``, ``column`` and
    ``wedge``, the circle's centre at the origin, the grid's first row centred on y = 0 at
    x = 0. :func:`formation_shape` centres the points on their centroid,
    :func:`build_formation` places robot 0 where asked.

    Raises
    ------
    ConfigError
        If the shape is unknown, N is not in [1, :data:`MAX_AGENTS`] or the spacing is not a
        positive number.
    """
    if shape not in SHAPES:
        raise ConfigError(f"unknown formation shape {shape!r}; choose from {list(SHAPES)}")
    check_n_agents(n_agents)
    if isinstance(spacing, bool) or not isinstance(spacing, (int, float, np.floating)) \
            or not np.isfinite(spacing) or spacing <= 0:
        raise ConfigError(f"spacing must be a finite number > 0 [m], got {spacing!r}")
    ranks = _alternating_ranks(n_agents)
    if shape == "line":
        return np.stack([np.zeros(n_agents), ranks * spacing], axis=1)
    if shape == "column":
        return np.stack([-np.arange(n_agents) * spacing, np.zeros(n_agents)], axis=1)
    if shape == "wedge":
        row = np.abs(ranks)
        return np.stack([-row * spacing * np.cos(np.pi / 6),
                         np.sign(ranks) * row * spacing * np.sin(np.pi / 6)], axis=1)
    if shape == "circle":
        radius = spacing / (2.0 * np.sin(np.pi / n_agents)) if n_agents > 1 else 0.0
        angle = ranks * 2.0 * np.pi / n_agents
        return radius * np.stack([np.cos(angle), np.sin(angle)], axis=1)
    cols = int(np.ceil(np.sqrt(n_agents)))
    return np.array([(-(i // cols) * spacing, (i % cols - (cols - 1) / 2) * spacing)
                     for i in range(n_agents)], dtype=np.float64)


def check_n_agents(n_agents: Any, minimum: int = 1) -> None:
    """Raise :class:`ConfigError` unless ``n_agents`` is an integer in [``minimum``,
    :data:`MAX_AGENTS`] (not a bool)."""
    if isinstance(n_agents, bool) or not isinstance(n_agents, (int, np.integer)) \
            or not minimum <= n_agents <= MAX_AGENTS:
        raise ConfigError(f"n_agents must be an integer in [{minimum}, {MAX_AGENTS}], got "
                          f"{n_agents!r}")


def formation_shape(shape: str, n_agents: int, spacing: float) -> FloatArray:
    """Offsets (N, 2) [m] of the robots in a shape, centred on its centroid, front along +x
    (the slots of :class:`policies.ConsensusFormationPolicy`).

    Raises
    ------
    ConfigError
        As :func:`shape_points`.
    """
    points = shape_points(shape, n_agents, spacing)
    return points - points.mean(axis=0)


def pairwise_distances(points: FloatArray) -> FloatArray:
    """(N, N) distances between the rows of ``points`` (N, 2) [m]."""
    return np.linalg.norm(points[:, None] - points[None], axis=-1)


def knn_graph(points: FloatArray, k: int) -> NDArray[np.bool_]:
    """Symmetric k-nearest-neighbour graph, plus a minimum spanning tree so it is connected."""
    n = points.shape[0]
    dist = pairwise_distances(points)
    np.fill_diagonal(dist, np.inf)
    graph = np.zeros((n, n), dtype=bool)
    if n <= 1:
        return graph
    nearest = np.argsort(dist, axis=1)[:, : min(k, n - 1)]
    graph[np.repeat(np.arange(n), nearest.shape[1]), nearest.ravel()] = True
    in_tree = np.zeros(n, dtype=bool)
    in_tree[0] = True
    best = dist[0].copy()
    parent = np.zeros(n, dtype=int)
    for _ in range(n - 1):  # Prim's algorithm
        cand = np.where(in_tree, np.inf, best)
        j = int(np.argmin(cand))
        graph[j, parent[j]] = True
        in_tree[j] = True
        closer = dist[j] < best
        best = np.where(closer, dist[j], best)
        parent = np.where(closer, j, parent)
    return graph | graph.T


def spring_graph(points: FloatArray, springs: str = "complete",
                 neighbors: int = DEFAULT_NEIGHBORS) -> NDArray[np.bool_]:
    """(N, N) adjacency of the formation's springs: ``complete`` or ``knn`` (module docstring).

    Raises
    ------
    ConfigError
        If ``springs`` is unknown or ``neighbors`` is not an integer >= 1.
    """
    if springs not in SPRING_GRAPHS:
        raise ConfigError(f"springs must be one of {list(SPRING_GRAPHS)}, got {springs!r}")
    if isinstance(neighbors, bool) or not isinstance(neighbors, (int, np.integer)) \
            or neighbors < 1:
        raise ConfigError(f"neighbors must be an integer >= 1, got {neighbors!r}")
    n = points.shape[0]
    if springs == "complete":
        return ~np.eye(n, dtype=bool)
    return knn_graph(points, int(neighbors))


def default_springs(n_agents: int) -> str:
    """The spring graph scenarios use for N robots unless told: ``complete`` up to
    :data:`COMPLETE_UP_TO`, ``knn`` above."""
    return "complete" if n_agents <= COMPLETE_UP_TO else "knn"


@dataclass(frozen=True)
class Formation:
    """Robots' start, spring graph and rest lengths (the fields of a :class:`Scenario`).

    Attributes
    ----------
    positions : (N, 2) robot centres [m]; robot 0 is the leader.
    graph : (N, N) boolean adjacency of the springs (and of communication), no self-loops.
    rest_length : (N, N) rest lengths R_ij [m]: the distances between the positions.
    """

    positions: FloatArray
    graph: NDArray[np.bool_]
    rest_length: FloatArray

    @property
    def n_agents(self) -> int:
        """Robots N."""
        return int(self.positions.shape[0])

    def scenario_fields(self) -> dict[str, Any]:
        """``initial_positions``, ``graph`` and ``rest_length``, for ``Scenario(...)`` or
        ``Scenario.replace(...)``."""
        return {"initial_positions": self.positions.copy(), "graph": self.graph.copy(),
                "rest_length": self.rest_length.copy()}


def build_formation(n_agents: int, shape: str = "wedge", spacing: float = 2.5,
                    leader: ArrayLike = (0.0, 0.0), heading: float = 0.0,
                    springs: str | None = None,
                    neighbors: int = DEFAULT_NEIGHBORS) -> Formation:
    """N robots in ``shape``, robot 0 at ``leader``, facing ``heading``.

    Parameters
    ----------
    n_agents : robots N >= 1.
    shape : one of :data:`SHAPES` (module table).
    spacing : distance between neighbouring robots in the shape [m].
    leader : (2,) position of robot 0 [m].
    heading : direction of the shape's front [rad], 0 along +x.
    springs : ``"complete"`` or ``"knn"``; None: :func:`default_springs`.
    neighbors : k of the ``knn`` graph.

    Returns
    -------
    The :class:`Formation`, rest lengths equal to the start distances.

    Raises
    ------
    ConfigError
        If a parameter is invalid (the message names it).
    """
    points = shape_points(shape, n_agents, spacing)
    anchor = np.asarray(leader, dtype=np.float64)
    if anchor.shape != (2,) or not np.all(np.isfinite(anchor)):
        raise ConfigError(f"leader must be a finite (x, y) position, got {leader!r}")
    if not np.isfinite(heading):
        raise ConfigError(f"heading must be a finite angle [rad], got {heading!r}")
    c, s = np.cos(heading), np.sin(heading)
    positions = anchor + (points - points[0]) @ np.array([[c, s], [-s, c]])
    graph = spring_graph(positions, default_springs(n_agents) if springs is None else springs,
                         neighbors)
    return Formation(positions=positions, graph=graph, rest_length=pairwise_distances(positions))


# -- robot count of a scenario's fields ------------------------------------------------------

PER_ROBOT_FIELDS: dict[str, str] = {
    "initial_velocities": "({n}, 2) or None",
    "mass": "a scalar or ({n},)",
    "spring_constant": "a scalar or ({n}, {n})",
    "rest_length": "a scalar or ({n}, {n})",
    "damping": "a scalar or ({n}, {n})",
    "graph": "({n}, {n}) or None",
}
"""Scenario fields sized by the robot count n -> the shapes they accept."""


def _robot_rows(name: str, value: Any) -> int | None:
    """The robot count a per-robot field's value is sized for; None if it fits any count."""
    if value is None:
        return None
    shape = np.shape(value)
    if name in ("spring_constant", "rest_length", "damping", "mass") and shape == ():
        return None
    return int(shape[0]) if shape else 0


def robot_count_mismatches(fields: Mapping[str, Any]) -> list[tuple[str, tuple[int, ...]]]:
    """The per-robot fields (:data:`PER_ROBOT_FIELDS`) of ``fields`` sized for another robot
    count than its ``initial_positions``, with their shapes."""
    shape = np.shape(fields["initial_positions"])
    if not shape:  # not an array of positions: the Scenario's own check names it
        return []
    n = int(shape[0])
    wrong = []
    for name in PER_ROBOT_FIELDS:
        if name in fields:
            rows = _robot_rows(name, fields[name])
            if rows is not None and rows != n:
                wrong.append((name, tuple(np.shape(fields[name]))))
    return wrong


def check_robot_count(fields: Mapping[str, Any], context: str,
                      given: Sequence[str] = ()) -> None:
    """Raise one :class:`ConfigError` naming every per-robot field of ``fields`` (a scenario's
    fields) sized for another robot count than its ``initial_positions``.

    Parameters
    ----------
    fields : scenario field name -> value (``initial_positions`` required).
    context : what the fields belong to, for the message (e.g. ``"scenario 'tow_help'"``).
    given : the fields the caller passed; the message asks for the others to be passed too.
    """
    wrong = robot_count_mismatches(fields)
    if not wrong:
        return
    n = int(np.shape(fields["initial_positions"])[0])
    listed = ", ".join(f"{name} {shape}" for name, shape in wrong)
    expected = ", ".join(f"{name} {PER_ROBOT_FIELDS[name].format(n=n)}"
                         for name, _ in wrong)
    told = f" ({', '.join(sorted(given))} given)" if given else ""
    raise ConfigError(
        f"{context}: initial_positions has {n} robots{told}, but {listed} "
        f"{'is' if len(wrong) == 1 else 'are'} sized for another count. Pass {expected}; or "
        f"pass n_agents={n} (with shape=..., spacing=...) instead of initial_positions to "
        f"build the whole formation")
