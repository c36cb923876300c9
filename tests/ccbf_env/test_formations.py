"""The formation builder: shapes, spacing, spring graphs, and every named scenario's
``n_agents`` and ``shape``; one error naming every per-robot field of the wrong size."""

from __future__ import annotations

import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from ccbf_env import make_scenario
from ccbf_env.errors import ConfigError
from ccbf_env.formations import (
    MAX_AGENTS,
    SHAPES,
    build_formation,
    formation_shape,
    pairwise_distances,
    shape_points,
    spring_graph,
)
from ccbf_env.scenarios import SCENARIOS


def _closest_pair(points: np.ndarray) -> float:
    return float((pairwise_distances(points) + 1e9 * np.eye(len(points))).min())


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("n_agents", [2, 3, 7, 12])
def test_shapes_keep_the_spacing_and_the_leader_in_front(shape: str, n_agents: int) -> None:
    points = shape_points(shape, n_agents, 2.0)
    assert points.shape == (n_agents, 2)
    assert _closest_pair(points) == pytest.approx(2.0)  # neighbours 2 m apart, none closer
    assert points[0, 0] == pytest.approx(points[:, 0].max())  # robot 0 at the front (+x)
    np.testing.assert_allclose(formation_shape(shape, n_agents, 2.0).mean(axis=0), 0.0,
                               atol=1e-12)


def test_shape_geometry() -> None:
    np.testing.assert_allclose(shape_points("line", 3, 2.0), [[0, 0], [0, 2], [0, -2]])
    np.testing.assert_allclose(shape_points("column", 3, 2.0), [[0, 0], [-2, 0], [-4, 0]])
    wedge = shape_points("wedge", 3, 2.0)  # an equilateral triangle, apex in front
    np.testing.assert_allclose(pairwise_distances(wedge)[np.triu_indices(3, 1)], 2.0)
    grid = shape_points("grid", 5, 1.5)  # rows of ceil(sqrt(5)) = 3 across the travel
    np.testing.assert_allclose(grid[:3, 0], 0.0)
    np.testing.assert_allclose(grid[3:, 0], -1.5)
    # robots alternate round the circle from robot 0: robot 5 is opposite it
    np.testing.assert_allclose(pairwise_distances(shape_points("circle", 6, 2.0))[0, 5], 4.0)


def test_build_formation_places_turns_and_couples() -> None:
    formation = build_formation(4, "column", spacing=2.0, leader=(1.0, 2.0), heading=np.pi / 2)
    np.testing.assert_allclose(formation.positions, [[1, 2], [1, 0], [1, -2], [1, -4]],
                               atol=1e-12)  # facing +y: the column extends to -y
    np.testing.assert_allclose(formation.rest_length, pairwise_distances(formation.positions))
    assert formation.graph.sum() == 12 and not formation.graph.diagonal().any()  # complete
    big = build_formation(12, "grid", spacing=2.0)
    assert big.graph.sum() < 12 * 11  # k-nearest above 6 robots
    np.testing.assert_array_equal(big.graph, big.graph.T)


def test_knn_graph_is_connected_and_k_sets_the_degree() -> None:
    points = shape_points("column", 10, 1.0)
    graph = spring_graph(points, "knn", neighbors=1)
    reached, frontier = {0}, [0]
    while frontier:
        for j in np.flatnonzero(graph[frontier.pop()]):
            if int(j) not in reached:
                reached.add(int(j))
                frontier.append(int(j))
    assert len(reached) == 10
    assert spring_graph(points, "knn", 3).sum() > graph.sum()
    assert spring_graph(points, "complete").sum() == 90


@pytest.mark.parametrize(("call", "word"), [
    (lambda: shape_points("star", 3, 2.0), "shape"),
    (lambda: shape_points("line", 0, 2.0), "n_agents"),
    (lambda: shape_points("line", 3, -1.0), "spacing"),
    (lambda: spring_graph(np.zeros((3, 2)), "ring"), "springs"),
    (lambda: spring_graph(np.zeros((3, 2)), "knn", 0), "neighbors"),
    (lambda: build_formation(3, leader=(np.nan, 0.0)), "leader"),
])
def test_bad_formations_name_the_parameter(call, word: str) -> None:
    with pytest.raises(ConfigError, match=word):
        call()


@pytest.mark.parametrize("name", sorted(SCENARIOS))
@pytest.mark.parametrize("shape", [None, *SHAPES])
def test_n_agents_and_shape_work_on_every_named_scenario(name: str, shape: str | None) -> None:
    scen = make_scenario(name, n_agents=6, shape=shape)
    assert scen.n_agents == 6
    for per_robot in (scen.initial_velocities, scen.mass):
        assert per_robot.shape[0] == 6
    assert scen.graph.shape == scen.rest_length.shape == (6, 6)
    if shape is not None and name not in ("random", "dense_field"):
        # the built formation starts at rest length: in equilibrium
        np.testing.assert_allclose(scen.rest_lengths[scen.graph],
                                   pairwise_distances(scen.initial_positions)[scen.graph])


def test_the_default_count_keeps_the_scenario_and_a_shape_rebuilds_it() -> None:
    paper = make_scenario("paper")
    same = make_scenario("paper", n_agents=3)
    np.testing.assert_array_equal(same.initial_positions, paper.initial_positions)
    np.testing.assert_array_equal(same.rest_length, paper.rest_length)
    line = make_scenario("paper", shape="line")
    np.testing.assert_allclose(line.initial_positions, [[-12, 0], [-12, 3], [-12, -3]])
    assert line.name == "paper:shape=line" and make_scenario("paper", n_agents=5).name == \
        "paper:N=5"
    towed = make_scenario("tow_help", n_agents=5)
    np.testing.assert_array_equal(towed.initial_velocities, np.tile([2.0, 0.0], (5, 1)))


def test_robot_count_mismatch_names_every_field_at_once() -> None:
    five = shape_points("column", 5, 3.0)
    with pytest.raises(ConfigError) as caught:
        make_scenario("tow_help", initial_positions=five)
    message = str(caught.value)
    assert "initial_positions has 5 robots" in message
    assert "initial_velocities (3, 2)" in message and "rest_length (3, 3)" in message
    assert "pass n_agents=5" in message and "initial_velocities (5, 2) or None" in message
    # a Scenario object: every per-robot field it stores is sized, all named together
    with pytest.raises(ConfigError) as caught:
        make_scenario(make_scenario("paper"), initial_positions=five)
    for field in ("initial_velocities", "mass", "spring_constant", "rest_length", "damping",
                  "graph"):
        assert field in str(caught.value)
    # the paper's per-robot fields are scalars: new positions alone suffice
    assert make_scenario("paper", initial_positions=five - [20.0, 0.0]).n_agents == 5


def test_unknown_keywords_list_the_valid_ones() -> None:
    with pytest.raises(ConfigError, match=r"unknown keyword\(s\) \['colour'\].*n_agents"):
        make_scenario("paper", colour="red")
    with pytest.raises(ConfigError, match="build the formation of a named scenario"):
        make_scenario(make_scenario("paper"), n_agents=5)


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_a_robot_count_beyond_the_maximum_is_refused_before_allocating(name: str) -> None:
    """10**6 robots would need terabytes of (N, N) matrices; the error comes first."""
    tracemalloc.start()
    try:
        with pytest.raises(ConfigError, match=rf"n_agents must be an integer in \[\d, "
                                              rf"{MAX_AGENTS}\], got 1000000"):
            make_scenario(name, n_agents=10**6)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 10_000_000, peak
    make_scenario("paper", n_agents=20)  # well inside the range


def test_the_robot_count_maximum_holds_for_given_positions_and_is_documented() -> None:
    too_many = np.stack([np.arange(MAX_AGENTS + 1) * 2.0, np.full(MAX_AGENTS + 1, -100.0)],
                        axis=1)  # 2 m apart, far from the obstacles: valid but for the count
    with pytest.raises(ConfigError, match=rf"initial_positions .* N robots in \[1, {MAX_AGENTS}\]"):
        make_scenario("paper", initial_positions=too_many, graph=None, rest_length=3.0)
    docs = Path(__file__).resolve().parents[2] / "docs" / "robustness.md"
    assert f"| `n_agents` (robots N) | 1 | {MAX_AGENTS} | robots |" in docs.read_text()
