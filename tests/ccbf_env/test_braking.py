"""Braking rows and the formation stop row (docs/math.md §10): finite differences against the
simulated ODE, the rows' place in every mode, the configuration, and the feasibility targets as
whole Pymunk rollouts."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from ccbf_env import ConfigError, SafetyShield, Scenario, ShieldConfig, formation_v0
from ccbf_env.cbf.barriers import BRAKING_SHARPNESS, braking_rows, logistic, softplus
from ccbf_env.cbf.centralized import joint_rows
from ccbf_env.cbf.config import PRESETS
from ccbf_env.cbf.constraints import ConstraintBuilder
from ccbf_env.cbf.model import formation_acceleration
from ccbf_env.metrics import SAFETY_TOLERANCE, episode_metrics
from ccbf_env.runner import run_episode
from ccbf_env.shield import resolve_config
from policies import ConstantLeaderPolicy

RNG = np.random.default_rng(11)
N = 3
MASS = np.array([0.5, 0.8, 0.65])
P0 = np.array([[0.0, 0.0], [-2.7, 1.3], [-2.1, -1.9]])
V0 = np.array([[2.0, 0.4], [1.5, -0.7], [1.1, 0.9]])
W = RNG.normal(size=(N, 2))  # nominal forces [N]
OBSTACLES = np.array([[2.5, 0.6, 1.0], [-0.5, 2.6, 1.2], [1.0, -3.5, 0.9]])
SCEN = Scenario(initial_positions=P0, initial_velocities=V0, obstacles=OBSTACLES, mass=MASS,
                spring_constant=np.array([[0, 3.0, 2.0], [3.0, 0, 4.0], [2.0, 4.0, 0]]),
                rest_length=np.array([[0, 3.0, 2.5], [3.0, 0, 2.0], [2.5, 2.0, 0]]),
                damping=0.7, u_max=4.0, goal=None)
CFG = ShieldConfig(braking_rows=True, formation_stop_row=True, braking_alpha=1.7,
                   braking_budget=0.6, safety_margin=0.0)


def drift(P, V):
    """a_bar = a^f + w / m: the acceleration with zero correction [m/s^2]."""
    return (formation_acceleration(P, V, SCEN.stiffness, SCEN.rest_lengths, SCEN.agent_damping,
                                   MASS) + W / MASS[:, None])


def rate_along_ode(fn, U, eps=1e-3):
    """fn(P, V) and its time derivative (5-point stencil) along the exact ODE, U held."""

    def rhs(_t, x):
        P, V = x[: 2 * N].reshape(N, 2), x[2 * N:].reshape(N, 2)
        return np.concatenate([V.ravel(), (drift(P, V) - U).ravel()])

    x0 = np.concatenate([P0.ravel(), V0.ravel()])
    f = []
    for t in (-2 * eps, -eps, eps, 2 * eps):
        x = solve_ivp(rhs, (0, t), x0, method="DOP853", rtol=1e-13, atol=1e-13).y[:, -1]
        f.append(fn(x[: 2 * N].reshape(N, 2), x[2 * N:].reshape(N, 2)))
    return fn(P0, V0), (f[0] - 8 * f[1] + 8 * f[2] - f[3]) / (12 * eps)


def stopping_barrier(p, v, o, a_b):
    """h_b from its definition, written independently of the code under test (robot p, v)."""
    dist = np.linalg.norm(p - o[:2])
    closing = -(p - o[:2]) @ v / dist
    s = np.log1p(np.exp(BRAKING_SHARPNESS * closing)) / BRAKING_SHARPNESS
    return dist - o[2] - s * s / (2 * a_b)


def test_softplus_and_logistic_are_stable_and_consistent():
    x = np.array([-1e4, -30.0, -1.0, 0.0, 1.0, 30.0, 1e4])
    sp, lg = softplus(x, BRAKING_SHARPNESS), logistic(BRAKING_SHARPNESS * x)
    assert np.all(np.isfinite(sp)) and np.all(np.isfinite(lg))
    np.testing.assert_allclose(sp[[0, -1]], [0.0, 1e4])  # max(0, x) far from 0
    np.testing.assert_allclose(sp[3], np.log(2) / BRAKING_SHARPNESS)
    eps = 1e-6
    mid = x[1:-1]
    fd = (softplus(mid + eps, BRAKING_SHARPNESS)
          - softplus(mid - eps, BRAKING_SHARPNESS)) / (2 * eps)
    np.testing.assert_allclose(logistic(BRAKING_SHARPNESS * mid), fd, rtol=1e-7, atol=1e-12)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_braking_row_is_the_barrier_rate_along_the_true_dynamics(seed):
    """h_b' + alpha_b h_b >= 0  <=>  G u <= rhs, with h_b' the derivative along the ODE."""
    U = np.random.default_rng(seed).normal(size=(N, 2)) * 2.0
    step = ConstraintBuilder.from_setting(SCEN, CFG).build(P0, V0, W)
    a_b = CFG.braking_budget * SCEN.u_max / MASS
    for p in step.problems():
        i = p.agent
        assert p.Gb.shape == (SCEN.n_obstacles, 2)  # one row per static obstacle, robots none
        for row, o in enumerate(OBSTACLES):
            h, rate = rate_along_ode(
                lambda P, V, i=i, o=o: stopping_barrier(P[i], V[i], o, a_b[i]), U)
            h_b = p.hb[row] - p.Gb[row] @ U[i] - rate  # the row's rhs minus h_b' is alpha_b h_b
            np.testing.assert_allclose(h_b, CFG.braking_alpha * h, rtol=1e-6, atol=1e-8)


def test_braking_row_gradient_in_the_correction_is_finite_difference():
    i, row, eps = 0, 0, 1e-3
    p = ConstraintBuilder.from_setting(SCEN, CFG).build(P0, V0, W).problem(i)
    a_b = CFG.braking_budget * SCEN.u_max / MASS[i]
    o = OBSTACLES[row]
    grad = np.zeros(2)
    for k in range(2):
        U = np.zeros((N, 2))
        U[i, k] = eps
        _, up = rate_along_ode(lambda P, V: stopping_barrier(P[i], V[i], o, a_b), U)
        _, down = rate_along_ode(lambda P, V: stopping_barrier(P[i], V[i], o, a_b), -U)
        grad[k] = (up - down) / (2 * eps)
    # h_b' = rhs - alpha_b h_b - G u: d h_b' / d u = -G, non-zero and along n = (p - o) / |p - o|.
    np.testing.assert_allclose(-p.Gb[row], grad, rtol=1e-5)
    n = (P0[i] - o[:2]) / np.linalg.norm(P0[i] - o[:2])
    assert p.Gb[row] @ n > 0 and abs(p.Gb[row, 0] * n[1] - p.Gb[row, 1] * n[0]) < 1e-12


def test_formation_stop_row_is_the_centre_of_mass_barrier_rate():
    """The stop row is h_b of the centre of mass moved rigidly by each robot's offset: its rate
    needs the centre of mass's acceleration, in which the springs cancel."""
    U = RNG.normal(size=(N, 2)) * 2.0
    share = MASS / MASS.sum()
    a_c = CFG.braking_budget * SCEN.u_max * N / MASS.sum()
    step = ConstraintBuilder.from_setting(SCEN, CFG).build(P0, V0, W)
    u_mean = share @ U
    for p in step.problems():
        i = p.agent
        offset = P0[i] - share @ P0  # the robot's place in the formation, frozen
        assert p.stop_G.shape == (SCEN.n_obstacles, N, 2)
        for row, o in enumerate(OBSTACLES):
            h, rate = rate_along_ode(
                lambda P, V, x=offset, o=o: stopping_barrier(share @ P + x, share @ V, o, a_c), U)
            np.testing.assert_allclose(stopping_barrier(P0[i], share @ V0, o, a_c), h)
            # A row on the mass-weighted mean correction, split over every u_j by m_j / M.
            joint = np.einsum("ja,ja->", p.stop_G[row], U)
            G_mean = p.stop_G[row, 0] / share[0]
            np.testing.assert_allclose(joint, G_mean @ u_mean)
            np.testing.assert_allclose(p.stop_h[row] - joint - rate, CFG.braking_alpha * h,
                                       rtol=1e-6, atol=1e-8)


def test_robot_at_an_obstacle_centre_gets_a_finite_infeasible_row():
    d = np.zeros((1, 2))
    t = braking_rows(d, np.ones((1, 2)), np.zeros((1, 2)), np.array([1.0]), np.array([5.0]),
                     2.0)
    assert np.all(np.isfinite(t.G)) and np.all(np.isfinite(t.rhs)) and t.rhs[0] < 0


def test_braking_rows_join_the_own_rows_and_the_zero_test():
    # A robot 4 m from a post (r = 1), closing at 3 m/s with a_b = 0.5 u_max / m = 2 m/s^2: it
    # can still stop (3^2 / (2 a_b) = 2.25 m < 3 m), and its first-order row holds at u = 0, but
    # the braking row asks it to start braking now (h_b' = -3 m/s < -alpha_b h_b = -1.5 m/s).
    scen = Scenario(initial_positions=[[0.0, 0.0]], initial_velocities=[[3.0, 0.0]],
                    obstacles=[[4.0, 0.0, 1.0]], mass=0.5, u_max=2.0, goal=None)
    P, V, u = scen.initial_positions, scen.initial_velocities, np.zeros((1, 2))
    plain = ConstraintBuilder.from_setting(scen, ShieldConfig.authors()).build(P, V, u)
    braked = ConstraintBuilder.from_setting(scen, ShieldConfig.authors(braking_rows=True)).build(
        P, V, u)
    assert plain.problem(0).h1[0] > 0 and plain.zero_admissible[0]
    p = braked.problem(0)
    assert p.hb[0] < 0 and not braked.zero_admissible[0]
    np.testing.assert_array_equal(p.own_G, np.vstack([p.G1, p.Gb]))
    np.testing.assert_array_equal(p.own_h, np.concatenate([p.h1, p.hb]))
    assert p.n_rows == 1 and p.B.shape == (1, 2)  # the K capability rows stay aligned
    np.testing.assert_array_equal(plain.problem(0).own_G, plain.problem(0).G1)
    for mode in ("independent", "centralized", "collaborative"):
        before = SafetyShield(scen, mode, "authors").filter(P, V, u)
        out = SafetyShield(scen, mode, ShieldConfig.authors(braking_rows=True)).filter(P, V, u)
        assert before.u_applied[0, 0] == 0.0 and out.u_applied[0, 0] < -0.4, mode
        assert out.certified and np.all(np.abs(out.u_applied) <= scen.u_max + 1e-9)


def test_centralized_joint_rows_hold_braking_and_stop_rows():
    step = ConstraintBuilder.from_setting(SCEN, CFG).build(P0, V0, W)
    problems = step.problems()
    G, h, _, _ = joint_rows(problems)
    G_plain, _, _, _ = joint_rows(problems, second_order=False)
    K = sum(p.n_rows for p in problems)
    M, pairs = SCEN.n_obstacles, N * (N - 1) // 2  # each pair's braking row once, whole
    assert G.shape[0] == 2 * K + 2 * N * M + pairs
    assert G_plain.shape[0] == K + 2 * N * M + pairs
    own = [p.own_h for p in problems]  # first-order, braking, then the pair shares
    assert all(o.size == p.n_rows + M + N - 1 for o, p in zip(own, problems, strict=True))
    out = SafetyShield(SCEN, "centralized", CFG).filter(P0, V0, W)
    x = (out.corrections / MASS[:, None]).ravel()
    if out.certified:
        assert np.all(G @ x <= h + 1e-6 * (1 + np.abs(h)))


@pytest.mark.parametrize(("changes", "message"), [
    ({"braking_alpha": 0.0}, "braking_alpha must be a finite number > 0"),
    ({"braking_alpha": float("nan")}, "braking_alpha"),
    ({"braking_alpha": True}, "braking_alpha"),
    ({"braking_budget": 0.0}, r"braking_budget must be in \(0, 1\]"),
    ({"braking_budget": 1.5}, "braking_budget"),
    ({"braking_rows": "yes"}, "braking_rows must be True or False"),
    ({"formation_stop_row": 1}, "formation_stop_row must be True or False"),
])
def test_bad_braking_options_are_refused(changes, message):
    with pytest.raises(ConfigError, match=message):
        ShieldConfig(**changes)


def test_input_aware_preset():
    cfg = ShieldConfig.input_aware()
    assert cfg.braking_rows and cfg.final_fallback == "least_violation"
    assert not cfg.formation_stop_row
    assert resolve_config("input_aware") == cfg and PRESETS["input_aware"]() == cfg
    assert ShieldConfig.input_aware(braking_alpha=3.0).braking_alpha == 3.0
    assert SafetyShield(SCEN, "collaborative", "input_aware").config == cfg


# -- the targets, as whole Pymunk rollouts -------------------------------------------------------

def rollout(scenario, shield, shield_config=None, **overrides):
    env = formation_v0.parallel_env(scenario=scenario, shield=shield,
                                    shield_config=shield_config, **overrides)
    record = run_episode(env, ConstantLeaderPolicy(env.unwrapped.scenario), seed=0)
    return episode_metrics(record), record.positions[-1]


def test_gate_centralized_input_aware_stays_above_r():
    m, final = rollout("gate", "centralized", "input_aware")
    assert m["min_distance_margin"] >= -SAFETY_TOLERANCE and m["contacts"] == 0
    assert not m["finished"] and np.all(final[1:, 0] < 6.0)  # the followers stop at the posts
    authors, _ = rollout("gate", "centralized", "authors")
    assert authors["min_distance_margin"] < -SAFETY_TOLERANCE  # what the preset fixes


def test_tow_limit_independent_input_aware_needs_no_fallback():
    m, _ = rollout("tow_limit", "independent", "input_aware")
    assert m["fallback_steps"] == 0 and m["min_distance_margin"] >= -SAFETY_TOLERANCE
    assert m["contacts"] == 0 and m["finished"]
    authors, _ = rollout("tow_limit", "independent", "authors")
    assert authors["fallback_steps"] > 0 and authors["min_distance_margin"] < -SAFETY_TOLERANCE


@pytest.mark.parametrize("preset", ["input_aware", None])
def test_paper_demo_collaborative_with_braking_rows_keeps_its_progress(preset):
    m, final = rollout("paper", "collaborative", preset)
    before, before_final = rollout("paper", "collaborative", "authors")
    assert m["contacts"] == 0 and m["violation_steps"] == 0 and m["fallback_steps"] == 0
    assert abs(final[0, 0] - before_final[0, 0]) < 1.0
    assert m["min_distance_margin"] > before["min_distance_margin"]


def test_formation_stop_row_stops_the_formation_at_the_gate_without_fallback():
    cfg = ShieldConfig(braking_rows=True, formation_stop_row=True)
    m, final = rollout("gate", "centralized", cfg)
    assert m["fallback_steps"] == 0 and m["min_distance_margin"] >= -SAFETY_TOLERANCE
    assert m["contacts"] == 0 and not m["finished"] and np.all(final[1:, 0] < 6.0)


@pytest.mark.parametrize("mode", ["independent", "collaborative"])
def test_the_formation_stop_row_is_refused_where_it_is_not_enforced(mode):
    with pytest.raises(ConfigError, match="formation_stop_row"):
        SafetyShield(SCEN, mode, ShieldConfig(formation_stop_row=True))


def test_the_distributed_stop_row_needs_every_robot_as_a_neighbour():
    path = np.zeros((SCEN.n_agents, SCEN.n_agents), dtype=bool)
    for i in range(SCEN.n_agents - 1):
        path[i, i + 1] = path[i + 1, i] = True
    with pytest.raises(ConfigError, match="complete formation graph"):
        SafetyShield(SCEN.replace(graph=path), "distributed", ShieldConfig(formation_stop_row=True))


def test_the_distributed_shield_keeps_the_stop_row_like_the_centralized_one():
    """S-GATE with the stop row: both stop the formation in front of the posts, safely."""
    cfg = ShieldConfig(formation_stop_row=True)
    central, central_final = rollout("gate", "centralized", cfg)
    dist, dist_final = rollout("gate", "distributed", cfg)
    for m in (central, dist):
        assert m["violation_steps"] == 0 and m["contacts"] == 0
    assert np.all(dist_final[1:, 0] < 6.0 - 0.5)  # the followers stop before the posts (x = 6)
    np.testing.assert_allclose(dist_final, central_final, atol=0.2)


def test_the_compiled_rows_are_the_numpy_formulas():
    """braking_rows' compiled pass gives docs/math.md §10's formulas as numpy computes them
    (softplus and logistic), on random bodies: closing fast, receding fast, at rest, and one on
    the obstacle's centre."""
    rng = np.random.default_rng(5)
    rows = 400
    d = rng.normal(scale=3.0, size=(rows, 2))
    d[0] = 0.0
    v = rng.normal(scale=10.0, size=(rows, 2))
    v[1] = 0.0
    v[2] = -40.0 * d[2] / np.linalg.norm(d[2])
    v[3] = 40.0 * d[3] / np.linalg.norm(d[3])
    a_bar = rng.normal(scale=20.0, size=(rows, 2))
    r, a_b = rng.uniform(0.2, 1.5, rows), rng.uniform(1.0, 30.0, rows)
    got = braking_rows(d, v, a_bar, r, a_b, 1.7)
    dist = np.linalg.norm(d, axis=1)
    apart = dist > 1e-12
    n = np.where(apart[:, None], d / np.where(apart, dist, 1.0)[:, None], 0.0)
    c = (n * v).sum(axis=1)
    s = softplus(-c, BRAKING_SHARPNESS)
    gain = s * logistic(-BRAKING_SHARPNESS * c) / a_b
    h_b = dist - r - s * s / (2 * a_b)
    curvature = np.where(apart, ((v * v).sum(axis=1) - c * c) / np.where(apart, dist, 1.0), 0)
    rhs = c + gain * (curvature + (n * a_bar).sum(axis=1)) + 1.7 * h_b
    np.testing.assert_allclose(got.h, h_b, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(got.G, gain[:, None] * n, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(got.rhs, rhs, rtol=1e-13, atol=1e-12)
    assert np.isfinite(got.rhs).all() and (got.G[0] == 0).all()
