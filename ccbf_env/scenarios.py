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
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ccbf_env.errors import ConfigError
from ccbf_env.formations import (
    DEFAULT_NEIGHBORS,
    FORMATION_KEYWORDS,
    PER_ROBOT_FIELDS,
    build_formation,
    check_n_agents,
    check_robot_count,
    default_springs,
    pairwise_distances,
    shape_points,
    spring_graph,
)
from ccbf_env.scenario import (  # noqa: F401  (re-exported: the Scenario type's public names)
    FIELD_RANGES,
    Scenario,
    check_range,
    paper_obstacles,
    real_array,
)

FloatArray = NDArray[np.float64]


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
