"""Scenarios: the paper's values, the seeded generator, named layouts and validation."""

from __future__ import annotations

import numpy as np
import pytest

from ccbf_env import SafetyShield, ShieldConfig
from ccbf_env.cbf.constraints import ConstraintBuilder
from ccbf_env.errors import ConfigError
from ccbf_env.scenarios import SCENARIOS, make_scenario, paper_obstacles


def test_paper_values() -> None:
    scen = make_scenario("paper")
    np.testing.assert_array_equal(scen.initial_positions, [[-12, 0], [-15, 2], [-15, -2]])
    np.testing.assert_array_equal(scen.initial_velocities, 0.0)
    assert scen.n_obstacles == 24 and np.all(scen.obstacles[:, 2] == 1.0)
    np.testing.assert_allclose(scen.obstacles[0], [-6.0, -8.1, 1.0])
    np.testing.assert_allclose(scen.obstacles[1], [-2.0, -10.1, 1.0])
    np.testing.assert_array_equal(scen.mass, 0.5)
    np.testing.assert_array_equal(scen.agent_damping, 2.0)  # edge_sum: b_i = sum_j b_ij
    np.testing.assert_array_equal(scen.leader_command, [14.0, 1.0])
    # 20 s, long enough to reach the goal (20, 1) m; the demo runs the paper's 13 s
    assert (scen.u_max, scen.dt, scen.max_cycles) == (15.0, 0.01, 2000)
    assert (scen.alpha0, scen.alpha1, scen.alpha2) == (10.0, 10.0, 10.0)
    assert scen.sensing_radius is None and scen.duration == pytest.approx(20.0)
    assert scen.graph.sum() == 6 and not scen.graph.diagonal().any()


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_named_scenarios_start_inside_the_shields_safe_set(name: str) -> None:
    # The validator only asks for distance >= r; the shield adds its margin to every r, so a
    # start within the margin would pass validation and still be unsafe to the shield.
    scen = make_scenario(name)
    u_nom = np.zeros((scen.n_agents, 2))
    u_nom[0] = scen.leader_command
    step = ConstraintBuilder.from_setting(scen, ShieldConfig()).build(scen.initial_positions,
                                                         scen.initial_velocities, u_nom)
    assert np.all(step.min_h >= 0.0)
    for mode in ("independent", "centralized", "collaborative"):
        out = SafetyShield(scen, mode).filter(scen.initial_positions, scen.initial_velocities,
                                              u_nom)
        assert out.certified, (mode, [c.fallback for c in out.certificates])


@pytest.mark.parametrize("name", ["tow_help", "tow_limit", "gate"])
def test_stress_scenarios_start_in_equilibrium(name: str) -> None:
    scen = make_scenario(name)
    p = scen.initial_positions
    np.testing.assert_allclose(scen.rest_length, np.linalg.norm(p[:, None] - p[None], axis=-1))
    np.testing.assert_array_equal(scen.initial_velocities, np.tile([2.0, 0.0], (3, 1)))


@pytest.mark.parametrize(("n_agents", "seed"), [(1, 0), (5, 0), (12, 3), (30, 7)])
def test_random_field_valid_and_seeded(n_agents: int, seed: int) -> None:
    scen = make_scenario("random", n_agents=n_agents, seed=seed)
    assert scen.n_agents == n_agents
    again = make_scenario("random", n_agents=n_agents, seed=seed)
    np.testing.assert_array_equal(scen.obstacles, again.obstacles)
    np.testing.assert_array_equal(scen.initial_positions, again.initial_positions)
    other = make_scenario("random", n_agents=n_agents, seed=seed + 1)
    assert not np.array_equal(scen.initial_positions, other.initial_positions)


def test_random_field_graph_connected() -> None:
    scen = make_scenario("random", n_agents=20, seed=0)
    reached, frontier = {0}, [0]
    while frontier:
        i = frontier.pop()
        for j in np.nonzero(scen.graph[i])[0]:
            if j not in reached:
                reached.add(int(j))
                frontier.append(int(j))
    assert len(reached) == 20 and np.array_equal(scen.graph, scen.graph.T)


def test_random_field_impossible_density() -> None:
    # More obstacles than a packing holds: refused at once.
    with pytest.raises(ConfigError, match="cannot fit"):
        make_scenario("random", n_agents=3, n_obstacles=5000)
    # Packable in principle, but random placement jams first: the sampler gives up clearly.
    with pytest.raises(ConfigError, match="could not place"):
        make_scenario("random", n_agents=3, n_obstacles=50)


def test_stress_scenarios_accept_obstacle_and_name_overrides() -> None:
    scen = make_scenario("tow_help", obstacles=[[6.0, -1.5, 1.0], [9.0, 1.0, 1.0]], name="two")
    assert scen.n_obstacles == 2 and scen.name == "two" and scen.spring_constant[0, 1] == 30.0


def test_overrides_and_unknown_names() -> None:
    assert make_scenario("paper", max_cycles=10).max_cycles == 10
    scen = make_scenario("paper")
    assert make_scenario(scen) is scen
    assert make_scenario(scen, u_max=5.0).u_max == 5.0
    with pytest.raises(ConfigError, match="unknown scenario"):
        make_scenario("moon")
    with pytest.raises(ConfigError, match="unknown scenario field"):
        scen.replace(colour="red")


@pytest.mark.parametrize(("changes", "field"), [
    ({"initial_positions": np.array([[0.0, 0.0], [0.5, 0.0], [3.0, 0.0]])}, "agent_safety"),
    ({"initial_positions": np.array([[-6.0, -8.0], [-15, 2], [-15, -2]])}, "initial_positions"),
    ({"initial_positions": np.array([[np.nan, 0.0], [-15, 2], [-15, -2]])}, "initial_positions"),
    ({"initial_positions": np.zeros((3, 3))}, "initial_positions"),
    ({"obstacles": np.array([[30.0, 0.0, -1.0]])}, "safety distance"),
    ({"obstacles": np.array([[30.0, 0.0, 0.3]])}, "robot_radius"),
    ({"mass": -1.0}, "mass"),
    ({"spring_constant": -3.0}, "spring_constant"),
    ({"u_max": 0.0}, "u_max"),
    ({"dt": float("inf")}, "dt"),
    ({"physics_substeps": 0}, "physics_substeps"),
    ({"goal": np.zeros(3)}, "goal"),
    ({"sensing_radius": 0.5}, "sensing_radius"),
    ({"robot_radius": 0.6}, "robot_radius"),
])
def test_invalid_scenarios_name_the_field(changes: dict, field: str) -> None:
    with pytest.raises(ValueError, match=field):  # ConfigError is a ValueError
        make_scenario("paper").replace(**changes)


def test_paper_obstacle_grid() -> None:
    grid = paper_obstacles(1.5)
    assert grid.shape == (24, 3) and np.all(grid[:, 2] == 1.5)
    assert set(np.round(grid[:, 0], 6)) == {-6.0, -2.0, 2.0, 6.0}


@pytest.mark.parametrize(("changes", "field"), [
    ({"spring_constant": "3"}, "spring_constant"),  # np.float64("3") would read it as 3.0
    ({"mass": np.array(["0.5", "0.5", "0.5"])}, "mass"),
    ({"damping": 1 + 2j}, "damping"),  # numpy would drop the imaginary part
    ({"leader_command": [14.0, "1"]}, "leader_command"),
    ({"goal": np.array([20.0, 1.0], dtype=complex)}, "goal"),
])
def test_numbers_given_as_strings_or_complex_are_refused(changes: dict, field: str) -> None:
    with pytest.raises(ConfigError, match=f"{field} must be numeric"):
        make_scenario("paper", **changes)


@pytest.mark.parametrize(("graph", "message"), [
    (np.ones((3, 3), dtype=bool), r"no self-loops .* graph\[0, 0\] set \(agent_0\)"),
    (np.ones((3, 3)), r"no self-loops"),  # 0/1 numbers, the diagonal set
    (np.full((3, 3), 0.5) * (1 - np.eye(3)), r"True/False or 0/1, got graph\[0, 1\] = 0.5"),
    (2 * (1 - np.eye(3)), r"0/1, got graph\[0, 1\] = 2"),
    (np.array([["", "x", "x"], ["x", "", "x"], ["x", "x", ""]]), r"True/False or 0/1"),
])
def test_spring_graphs_with_self_loops_or_non_binary_entries_are_refused(
        graph: np.ndarray, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        make_scenario("paper").replace(graph=graph)


def test_spring_graphs_of_bools_or_0_1_numbers_are_the_same() -> None:
    links = np.array([[0, 1, 0], [1, 0, 1], [0, 1, 0]])
    scen = make_scenario("paper").replace(graph=links)
    assert scen.graph.dtype == bool
    np.testing.assert_array_equal(scen.graph, links.astype(bool))
    np.testing.assert_array_equal(make_scenario("paper").replace(graph=links.astype(float)).graph,
                                  scen.graph)
