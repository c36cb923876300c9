"""The compiled per-step passes (numba) against plain reference implementations, bit for bit:
observations against a per-robot sort, rewards against the reward formula written out, the
formation force against the dense spring sum, and the pairwise sum against numpy's."""

from __future__ import annotations

import numpy as np
import pytest

from ccbf_env.batch import (
    RewardWeights,
    _pairwise_sum,
    _rewards,
    batch_observations,
    rest_length_errors,
)
from ccbf_env.cbf.model import edge_formation_acceleration, edges
from ccbf_env.scenarios import make_scenario


@pytest.mark.parametrize("n", [*range(0, 40), 127, 128, 129, 200, 255, 256, 257, 1000, 5000])
def test_pairwise_sum_is_numpys_sum(n: int) -> None:
    rng = np.random.default_rng(n)
    for _ in range(20):
        a = rng.standard_normal(n) * 10.0 ** rng.uniform(-6, 6, n)
        assert _pairwise_sum(a) == np.add.reduce(a)


def reference_observation(P, V, C, i, scenario, k_slots, m_slots):
    """Robot i's observation written out: sort its sensed targets by (distance^2, index)."""
    radius_sq = np.inf if scenario.sensing_radius is None else scenario.sensing_radius ** 2
    out = np.zeros(4 + 5 * k_slots + 4 * m_slots + 2)
    out[0:2] = V[i]
    if scenario.goal is not None:
        out[2:4] = scenario.goal - P[i]
    def key(d):
        return d[0] * d[0] + d[1] * d[1]

    robots = sorted((key(d), j) for j in range(len(P)) if j != i
                    for d in [P[j] - P[i]] if key(d) <= radius_sq)
    for s, (_, j) in enumerate(robots[:k_slots]):
        out[4 + 5 * s:9 + 5 * s] = [*(P[j] - P[i]), *(V[j] - V[i]), 1.0]
    centres = scenario.obstacles[:, :2]
    obstacles = sorted((key(d), o) for o in range(len(centres))
                       for d in [centres[o] - P[i]] if key(d) <= radius_sq)
    at = 4 + 5 * k_slots
    for s, (_, o) in enumerate(obstacles[:m_slots]):
        out[at + 4 * s:at + 4 * s + 4] = [*(centres[o] - P[i]), scenario.obstacles[o, 2], 1.0]
    out[-2:] = C[i]
    return out.astype(np.float32)


@pytest.mark.parametrize("radius", [None, 3.0])
@pytest.mark.parametrize("slots", [(4, 4), (1, 2), (9, 30), (0, 0)])
def test_observations_equal_a_per_robot_sort(radius, slots) -> None:
    scen = make_scenario("random", n_agents=6, seed=3, sensing_radius=radius)
    rng = np.random.default_rng(0)
    K = 3
    P = scen.initial_positions + rng.normal(0, 0.5, (K, 6, 2))
    P[1, 3] = P[1, 1]  # coincident robots: equal keys, the lower index first
    P[2, :2] = scen.obstacles[0, :2] + [[1.0, 0.0], [0.0, 1.0]]
    P[2, 2] = 2 * scen.obstacles[0, :2] - P[2, 0]  # equal distances to obstacle 0
    P[0, 0], P[0, 4] = [0.5, 0.25], [3.5, 0.25]  # exactly 3 m apart: on the sensing radius
    V, C = rng.normal(0, 1, (K, 6, 2)), rng.normal(0, 1, (K, 6, 2))
    obs = batch_observations(P, V, scen, C, *slots)
    for k in range(K):
        for i in range(6):
            np.testing.assert_array_equal(
                obs[k, i], reference_observation(P[k], V[k], C[k], i, scen, *slots),
                err_msg=f"formation {k}, robot {i}")


def test_observations_of_an_unsensed_nan_state_are_padding() -> None:
    scen = make_scenario("paper")
    P, V = scen.initial_positions.copy()[None], np.zeros((1, 3, 2))
    P[0, 2] = np.nan
    obs = batch_observations(P, V, scen, np.zeros((1, 3, 2)), 4, 4)[0]
    # agent_0 senses agent_1 only; agent_2's slots hold no target at all.
    assert obs[0, 4 + 4] == 1.0 and obs[0, 9 + 4] == 0.0
    np.testing.assert_array_equal(obs[2, 4:-2], 0.0)


def reference_rewards(P, scaled_u, scaled_c, scen, w, contacts, before, after, reached):
    """The reward of FormationEnv's docstring written out: the edge errors summed in edge
    order, the per-robot terms with numpy's sum."""
    i, j = np.nonzero(np.triu(scen.graph))
    out = []
    for k in range(P.shape[0]):
        total = 0.0
        for a, b in zip(i, j, strict=True):
            d = P[k, a] - P[k, b]
            total += (np.sqrt(d[0] * d[0] + d[1] * d[1]) - scen.rest_lengths[a, b]) ** 2
        error = np.sqrt(total / i.size) if i.size else 0.0
        u, c = scaled_u[k], scaled_c[k]
        effort = np.add.reduce(u[:, 0] * u[:, 0] + u[:, 1] * u[:, 1])
        correction = np.add.reduce(np.sqrt(c[:, 0] * c[:, 0] + c[:, 1] * c[:, 1]))
        n = P.shape[1]
        r = (-scen.dt * (w.formation_weight * error + w.effort_weight * effort / n
                         + w.correction_weight * correction / n)
             - w.contact_penalty * contacts[k])
        r = r + w.progress_weight * (before[k] - after[k])
        out.append(r + w.goal_bonus * float(reached[k]))
    return np.array(out)


@pytest.mark.parametrize("n_agents", [3, 9, 20])
def test_rewards_equal_the_formula(n_agents: int) -> None:
    scen = make_scenario("random", n_agents=n_agents, seed=1)
    i, j = np.nonzero(np.triu(scen.graph))
    rng = np.random.default_rng(n_agents)
    w = RewardWeights(progress_weight=0.7, formation_weight=1.3, effort_weight=0.2,
                      correction_weight=0.9, contact_penalty=4, goal_bonus=10.0)
    K = 4
    for _ in range(30):
        P = rng.normal(0, 4, (K, n_agents, 2))
        u = rng.uniform(-1, 1, (K, n_agents, 2))
        c = rng.normal(0, 1, (K, n_agents, 2)) * (rng.random((K, n_agents, 1)) < 0.5)
        contacts = rng.integers(0, 3, K)
        before, after = rng.uniform(0, 9, K), rng.uniform(0, 9, K)
        reached = after < 2
        out = np.empty(K)
        _rewards(P, u, c, i, j, scen.rest_lengths, w.values(), scen.dt, contacts, True,
                 before, after, reached, out)
        np.testing.assert_array_equal(
            out, reference_rewards(P, u, c, scen, w, contacts, before, after, reached))
        errors = rest_length_errors(P, scen)
        np.testing.assert_array_equal(errors, rest_length_errors(P, scen, (i, j)))
        assert errors.shape == (K,) and np.all(errors >= 0)


def test_rest_length_error_is_zero_without_edges() -> None:
    scen = make_scenario("paper", n_agents=1)
    np.testing.assert_array_equal(rest_length_errors(np.zeros((2, 1, 2)), scen), [0.0, 0.0])


def test_formation_acceleration_equals_the_dense_spring_sum() -> None:
    scen = make_scenario("random", n_agents=12, seed=5)
    rng = np.random.default_rng(2)
    K, R = scen.stiffness, scen.rest_lengths
    ei, ej = edges(K)
    for _ in range(20):
        P, V = rng.normal(0, 3, (12, 2)), rng.normal(0, 1, (12, 2))
        P[ei[0]] = P[ej[0]] + 1e-12  # coincident: no spring force between them
        got = edge_formation_acceleration(P, V, ei, ej, K[ei, ej], R[ei, ej],
                                          scen.agent_damping, scen.mass)
        for i in range(12):
            spring = np.zeros(2)
            for e in np.flatnonzero(ei == i):
                d = P[ej[e]] - P[i]
                L = np.sqrt(d[0] * d[0] + d[1] * d[1])
                if L > 1e-9:
                    spring = spring + K[i, ej[e]] * (1.0 - R[i, ej[e]] / L) * d
            expected = (spring - scen.agent_damping[i] * V[i]) / scen.mass[i]
            np.testing.assert_array_equal(got[i], expected, err_msg=f"robot {i}")
