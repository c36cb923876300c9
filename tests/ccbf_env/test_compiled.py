"""The compiled per-step passes (numba) against plain reference implementations, bit for bit:
observations against a per-robot sort, rewards against the reward formula written out, the
formation force against the dense spring sum, and the pairwise sum against numpy's."""

from __future__ import annotations

import numpy as np
import pytest

from ccbf_env.cbf.model import edge_formation_acceleration, edges
from ccbf_env.observations import batch_observations
from ccbf_env.rewards import RewardWeights, _pairwise_sum, rest_length_errors, shared_rewards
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
    base = make_scenario("random", n_agents=6, seed=3, sensing_radius=radius)
    # Two obstacles 1 m either side of (20.5, 0.25) and one 3 m from it (on the radius).
    extra = [[19.5, 0.25, 0.5], [21.5, 0.25, 0.5], [23.5, 0.25, 0.5]]
    scen = base.replace(obstacles=np.vstack([base.obstacles, extra]))
    rng = np.random.default_rng(0)
    K = 3
    P = scen.initial_positions + rng.normal(0, 0.5, (K, 6, 2))
    P[1, 3] = P[1, 1]  # coincident robots: equal keys, the lower index first
    P[1, 5] = np.nan  # a diverged robot: never sensed, and it senses nothing
    P[2, 0] = [20.5, 0.25]  # equidistant from two obstacles, a third on the radius
    P[0, 0], P[0, 4] = [0.5, 0.25], [3.5, 0.25]  # exactly 3 m apart: on the sensing radius
    V, C = rng.normal(0, 1, (K, 6, 2)), rng.normal(0, 1, (K, 6, 2))
    obs = batch_observations(P, V, scen, C, *slots)
    for k in range(K):
        for i in range(6):
            np.testing.assert_array_equal(
                obs[k, i], reference_observation(P[k], V[k], C[k], i, scen, *slots),
                err_msg=f"formation {k}, robot {i}")


def reference_error(P, scen):
    """One state's rest-length RMS written out, the edges summed in edge order."""
    i, j = np.nonzero(np.triu(scen.graph))
    total = 0.0
    for a, b in zip(i, j, strict=True):
        d = P[a] - P[b]
        total += (np.sqrt(d[0] * d[0] + d[1] * d[1]) - scen.rest_lengths[a, b]) ** 2
    return np.sqrt(total / i.size) if i.size else 0.0


def reference_rewards(P, scaled_u, scaled_c, scen, w, contacts, before, after, reached):
    """The reward of FormationEnv's docstring written out: the edge errors summed in edge
    order, the per-robot terms with numpy's sum; ``before`` None without a goal."""
    out = []
    for k in range(P.shape[0]):
        error = reference_error(P[k], scen)
        u, c = scaled_u[k], scaled_c[k]
        effort = np.add.reduce(u[:, 0] * u[:, 0] + u[:, 1] * u[:, 1])
        correction = np.add.reduce(np.sqrt(c[:, 0] * c[:, 0] + c[:, 1] * c[:, 1]))
        n = P.shape[1]
        r = (-scen.dt * (w.formation_weight * error + w.effort_weight * effort / n
                         + w.correction_weight * correction / n)
             - w.contact_penalty * contacts[k])
        if before is not None:
            r = r + w.progress_weight * (before[k] - after[k])
        out.append(r + w.goal_bonus * float(reached[k]))
    return np.array(out)


@pytest.mark.parametrize("has_goal", [True, False])
@pytest.mark.parametrize("n_agents", [1, 3, 9, 20])
def test_rewards_equal_the_formula(n_agents: int, has_goal: bool) -> None:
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
        if not has_goal:
            before, after, reached = np.full(K, 7.0), np.zeros(K), np.zeros(K, bool)
        out = np.empty(K)
        shared_rewards(P, u, c, i, j, scen.rest_lengths, w.values(), scen.dt, contacts, has_goal,
                 before, after, reached, out)
        np.testing.assert_array_equal(out, reference_rewards(
            P, u, c, scen, w, contacts, before if has_goal else None, after, reached))
        np.testing.assert_array_equal(rest_length_errors(P, scen),
                                      [reference_error(P[k], scen) for k in range(K)])


def test_env_rewards_are_the_formula_of_its_state() -> None:
    # The core's wiring of the compiled rewards: its applied commands, corrections, contacts
    # and goal distances in the formula, with non-default weights.
    from ccbf_env.env import make_core
    from ccbf_env.rewards import goal_distances

    w = RewardWeights(progress_weight=0.7, formation_weight=1.3, effort_weight=0.2,
                      correction_weight=0.9, contact_penalty=4, goal_bonus=10.0)
    core = make_core(2, scenario="paper", shield="collaborative", init_noise=0.1,
                     **{key: getattr(w, key) for key in ("progress_weight", "formation_weight",
                        "effort_weight", "correction_weight", "contact_penalty",
                        "goal_bonus")})
    scen = core.scenario
    for k in range(2):
        core.reset(k, seed=k)
    rng = np.random.default_rng(0)
    corrected = 0
    for _ in range(200):
        before = goal_distances(core.positions, scen)
        step = core.step(np.clip(scen.leader_command / scen.u_max
                                 + rng.normal(0, 0.5, (2, 3, 2)), -1, 1))
        contacts = np.array([world.contact_events_this_step for world in core.worlds])
        expected = reference_rewards(
            core.positions, step.shield.u_applied / scen.u_max, core.scaled_corrections, scen,
            w, contacts, before, goal_distances(core.positions, scen), step.terminated)
        np.testing.assert_array_equal(step.rewards, expected)
        corrected += bool(np.any(core.scaled_corrections != 0))
    assert corrected, "no correction: the correction term was not exercised"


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


def test_an_edge_index_out_of_range_raises_instead_of_reading_past_the_arrays() -> None:
    P, V = np.zeros((3, 2)), np.zeros((3, 2))
    edges_ = np.array([0, 5]), np.array([1, 0])
    with pytest.raises(IndexError):
        edge_formation_acceleration(P, V, *edges_, np.ones(2), np.ones(2), np.ones(3),
                                    np.ones(3))


def test_compiled_works_where_no_cache_location_is_writable(monkeypatch) -> None:
    import numba
    import numba.core.caching

    from ccbf_env.cbf.compiled import compiled

    monkeypatch.setattr(numba.core.caching.CacheImpl, "_locator_classes", [])

    def twice(x):
        return 2 * x

    with pytest.raises(RuntimeError, match="no locator"):
        numba.njit(cache=True)(twice)  # numba alone refuses
    assert compiled(twice)(21) == 42
