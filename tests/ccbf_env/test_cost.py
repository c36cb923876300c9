"""The safe-RL cost signal (``ccbf_env.cost``): its value on a known contact, checked against
distances computed here, and its totals in the episode record and metrics."""

from __future__ import annotations

import numpy as np
import pytest

from ccbf_env import Scenario, formation_v0
from ccbf_env.cost import SAFETY_TOLERANCE, robot_violations, step_costs
from ccbf_env.metrics import episode_metrics
from ccbf_env.runner import run_episode

OBSTACLE = np.array([[3.0, 0.0, 1.0]])  # x, y, r_io
# Robot 0 is launched at the post at 6 m/s with no command; robot 1 waits 6 m away.
LAUNCH = Scenario(name="launch", initial_positions=[[0.0, 0.0], [0.0, 6.0]],
                  initial_velocities=[[6.0, 0.0], [0.0, 0.0]], obstacles=OBSTACLE,
                  spring_constant=0.0, damping=0.0, rest_length=6.0, max_cycles=60)


def _zero(observations: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    return {agent: np.zeros(2, dtype=np.float32) for agent in observations}


def test_violations_use_the_tolerance_and_flag_both_robots_of_a_pair() -> None:
    r = 1.0
    at = np.array([[3.0 - (r - 0.5 * SAFETY_TOLERANCE), 0.0], [3.0 - (r - 2 * SAFETY_TOLERANCE),
                                                            10.0]])
    obstacles = np.array([[3.0, 0.0, r], [3.0, 10.0, r]])
    assert robot_violations(at, obstacles, 1.0).tolist() == [False, True]
    pair = np.array([[0.0, 0.0], [0.99, 0.0], [5.0, 5.0]])
    assert robot_violations(pair, np.zeros((0, 3)), 1.0).tolist() == [True, True, False]
    # A contact costs on its own (with contact_clearance = 0 a touch is no violation), and
    # the leading axes are kept: (K, N) costs of K formations.
    apart = np.array([[[0.0, 0.0], [5.0, 0.0]], [[0.0, 0.0], [0.5, 0.0]]])
    np.testing.assert_array_equal(step_costs(np.array([[1, 0], [0, 0]]), apart,
                                             np.zeros((0, 3)), 1.0), [[1, 0], [1, 1]])


def test_cost_is_one_from_the_violation_through_the_contact_and_only_for_that_robot() -> None:
    env = formation_v0.parallel_env(scenario=LAUNCH, shield="none")
    observations, infos = env.reset(seed=0)
    assert [info["cost"] for info in infos.values()] == [0, 0]
    costs, contacts, margins = [], [], []
    while env.agents:
        observations, _, _, _, infos = env.step(_zero(observations))
        costs.append([infos[a]["cost"] for a in env.possible_agents])
        contacts.append([infos[a]["contacts"] for a in env.possible_agents])
        p = infos["agent_0"]["position"]
        margins.append(np.hypot(*(p - OBSTACLE[0, :2])) - OBSTACLE[0, 2])
    costs, contacts, margins = np.array(costs), np.array(contacts), np.array(margins)
    assert contacts[:, 0].sum() >= 1 and not contacts[:, 1].any()  # it hit the post
    hit = int(np.argmax(contacts[:, 0] > 0))
    expected = (margins < -SAFETY_TOLERANCE) | (contacts[:, 0] > 0)
    np.testing.assert_array_equal(costs[:, 0], expected.astype(int))
    assert costs[hit, 0] == 1 and costs[:hit - 5, 0].sum() == 0 and not costs[:, 1].any()


def test_the_record_and_the_metrics_sum_the_infos_cost() -> None:
    env = formation_v0.parallel_env(scenario=LAUNCH, shield="none")
    seen: list[list[int]] = []
    record = run_episode(env, _zero, seed=0,
                         on_step=lambda step: seen.append(
                             [info["cost"] for info in step.infos.values()]))
    np.testing.assert_array_equal(record.cost, seen[1:])
    assert record.cost.shape == (record.steps, 2)
    metrics = episode_metrics(record)
    assert metrics["cost"] == int(np.sum(seen[1:])) > 0 and not metrics["safe"]


@pytest.mark.parametrize("shield", ["independent", "collaborative"])
def test_a_shielded_launch_costs_nothing(shield: str) -> None:
    env = formation_v0.parallel_env(scenario=LAUNCH, shield=shield)
    record = run_episode(env, _zero, seed=0)
    assert record.cost.sum() == 0 and record.contacts.sum() == 0


@pytest.mark.parametrize("k, n", [(64, 3), (1, 150)])  # one array pass; per formation
def test_step_costs_equal_every_distance_taken_by_hand(k: int, n: int) -> None:
    rng = np.random.default_rng(k + n)
    side = 2.5 * np.sqrt(n + 10)  # m: some robots unsafe, most not
    positions = rng.uniform(0.0, side, size=(k, n, 2))
    obstacles = np.column_stack([rng.uniform(0.0, side, size=(10, 2)), rng.uniform(0.5, 1.5, 10)])
    contacts = rng.integers(0, 2, size=(k, n)) * (rng.random((k, n)) < 0.1)
    pair = np.linalg.norm(positions[:, :, None] - positions[:, None], axis=-1)
    pair[:, np.arange(n), np.arange(n)] = np.inf
    to_obstacles = np.linalg.norm(positions[:, :, None] - obstacles[:, :2], axis=-1)
    unsafe = ((pair - 1.0 < -SAFETY_TOLERANCE).any(axis=2)
              | (to_obstacles - obstacles[:, 2] < -SAFETY_TOLERANCE).any(axis=2))
    expected = (unsafe | (contacts > 0)).astype(int)
    assert 0 < expected.sum() < expected.size
    np.testing.assert_array_equal(step_costs(contacts, positions, obstacles, 1.0), expected)


def test_the_dense_path_agrees_with_the_k_d_trees() -> None:
    """Small batches take one array pass of squared distances, large ones the k-d trees of
    robot_violations: the same robots, on random states with many gaps near the threshold."""
    rng = np.random.default_rng(3)
    obstacles = np.column_stack([rng.uniform(0, 6, (5, 2)), rng.uniform(0.3, 1.0, 5)])
    positions = rng.uniform(0, 6, (40, 4, 2))
    # Put some robots exactly at a safety distance plus or minus less than the tolerance.
    for k in range(0, 40, 4):
        direction = rng.normal(size=2)
        direction /= np.linalg.norm(direction)
        shift = rng.choice([-2, -0.5, 0.5, 2]) * SAFETY_TOLERANCE
        positions[k, 0] = obstacles[k % 5, :2] + (obstacles[k % 5, 2] + shift) * direction
        positions[k, 1] = positions[k, 2] + (1.0 + shift) * direction
    dense = step_costs(np.zeros((40, 4), int), positions, obstacles, 1.0)
    trees = np.stack([robot_violations(p, obstacles, 1.0) for p in positions]).astype(int)
    np.testing.assert_array_equal(dense, trees)
    assert 0 < dense.sum() < dense.size
