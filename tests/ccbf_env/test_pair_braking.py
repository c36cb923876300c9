"""Pair braking rows and honest certificates (docs/math.md §11): finite differences against the
simulated ODE, the reciprocal split, a lone pair's feasibility, the centralized joint row, and
the certificate's claim tested over whole Pymunk rollouts of fast launches."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from ccbf_env import SafetyShield, Scenario, ShieldConfig, formation_v0, make_scenario
from ccbf_env.cbf.barriers import pair_braking_rows, stopping_margins
from ccbf_env.cbf.centralized import pair_rows
from ccbf_env.cbf.config import PRESETS, SHIELD_MODES
from ccbf_env.cbf.constraints import ConstraintBuilder
from ccbf_env.cbf.model import formation_acceleration
from ccbf_env.metrics import SAFETY_TOLERANCE
from ccbf_env.runner import run_episode
from ccbf_env.sim import FormationWorld

RNG = np.random.default_rng(5)
N = 3
MASS = np.array([0.5, 0.8, 0.65])
P0 = np.array([[0.0, 0.0], [-2.2, 1.1], [1.9, -1.7]])
V0 = np.array([[2.0, 0.4], [3.5, -1.7], [-2.1, 1.9]])
W = RNG.normal(size=(N, 2))  # nominal forces [N]
SCEN = Scenario(initial_positions=P0, initial_velocities=V0, obstacles=np.zeros((0, 3)),
                mass=MASS, spring_constant=np.array([[0, 3.0, 2.0], [3.0, 0, 4.0],
                                                     [2.0, 4.0, 0]]),
                rest_length=np.array([[0, 3.0, 2.5], [3.0, 0, 2.0], [2.5, 2.0, 0]]),
                damping=0.7, u_max=4.0, agent_safety_distance=1.0, goal=None)
CFG = ShieldConfig(pair_braking_rows=True, braking_alpha=1.7, braking_budget=0.6,
                   safety_margin=0.0)
BUDGET = CFG.braking_budget * SCEN.u_max / MASS  # [m/s^2]


def drift(P, V):
    """a_bar = a^f + w / m: the acceleration with zero correction [m/s^2]."""
    return (formation_acceleration(P, V, SCEN.stiffness, SCEN.rest_lengths, SCEN.agent_damping,
                                   MASS) + W / MASS[:, None])


def pair_barrier(P, V, i, k):
    """h_p = sqrt(2 (a_i + a_k) (|d| - r)) + d.w / |d|, written from its definition."""
    d, w = P[i] - P[k], V[i] - V[k]
    dist = np.linalg.norm(d)
    return np.sqrt(2 * (BUDGET[i] + BUDGET[k]) * (dist - 1.0)) + d @ w / dist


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


def shares(config=CFG, W_=W):
    problems = ConstraintBuilder.from_setting(SCEN, config).build(P0, V0, W_).problems()
    return problems, {(p.agent, int(k)): (p.Gp[r], p.hp[r])
                      for p in problems for r, k in enumerate(p.pair_others)}


@pytest.mark.parametrize("pair", [(0, 1), (0, 2), (1, 2)])
def test_pair_row_is_the_barrier_rate_along_the_true_dynamics(pair):
    # Both robots correcting: the two shares summed are h_p' + alpha_b h_p along the ODE.
    i, k = pair
    U = RNG.normal(size=(N, 2))
    h, rate = rate_along_ode(lambda P, V: pair_barrier(P, V, i, k), U)
    _, rows = shares()
    (G_i, h_i), (G_k, h_k) = rows[(i, k)], rows[(k, i)]
    closed = h_i + h_k - G_i @ U[i] - G_k @ U[k]
    np.testing.assert_allclose(closed, rate + CFG.braking_alpha * h, rtol=1e-7)


def test_each_share_needs_only_its_own_drift():
    # Robot 1's nominal force changes its own drift, not robot 0's share against it.
    _, before = shares()
    W_other = W.copy()
    W_other[1] += [3.0, -2.0]
    _, after = shares(W_=W_other)
    np.testing.assert_array_equal(before[(0, 1)][1], after[(0, 1)][1])
    assert not np.allclose(before[(1, 0)][1], after[(1, 0)][1])


def test_centralized_keeps_each_pair_row_whole():
    problems, rows = shares()
    G, h = pair_rows(problems)
    assert G.shape == (3, 2 * N)  # one row per unordered pair
    for row, rhs, (i, k) in zip(G, h, [(0, 1), (0, 2), (1, 2)], strict=True):
        np.testing.assert_array_equal(row[2 * i: 2 * i + 2], rows[(i, k)][0])
        np.testing.assert_array_equal(row[2 * k: 2 * k + 2], rows[(k, i)][0])
        assert rhs == rows[(i, k)][1] + rows[(k, i)][1]


def test_a_lone_pair_on_its_safe_set_always_has_a_command():
    # Two robots without springs, anywhere on h_p >= 0, with nominal forces anywhere in the
    # box: braking at their budgets along the line holds the pair row, so each share alone is
    # feasible in its robot's box (docs/math.md §11.2).
    rng = np.random.default_rng(3)
    checked = 0
    while checked < 300:
        P = rng.uniform(-3, 3, size=(2, 2))
        V = rng.normal(size=(2, 2)) * 4.0
        W_ = rng.uniform(-1, 1, size=(2, 2)) * 15.0
        gap = np.linalg.norm(P[0] - P[1]) - 1.0
        e = (P[0] - P[1]) / (gap + 1.0)
        if gap <= 0.0 or np.sqrt(2 * 30.0 * gap) + e @ (V[0] - V[1]) < 0:
            continue
        scen = Scenario(initial_positions=P, initial_velocities=V, obstacles=np.zeros((0, 3)),
                        spring_constant=0.0, damping=0.0, agent_safety_distance=1.0,
                        goal=None)  # mass 0.5, u_max 15: budgets 15 m/s^2 each
        cfg = ShieldConfig(pair_braking_rows=True, safety_margin=0.0)
        for p in ConstraintBuilder.from_setting(scen, cfg).build(P, V, W_).problems():
            lowest = np.minimum(p.Gp[0] * p.lb, p.Gp[0] * p.ub).sum()  # min of Gp u on the box
            assert lowest <= p.hp[0] + 1e-9
        checked += 1


def test_stopping_margin_is_the_gap_left_after_braking():
    d = np.array([[3.0, 4.0], [3.0, 4.0], [-2.0, 0.0]])
    w = np.array([[-0.6, -0.8], [0.6, 0.8], [1.0, 5.0]])  # closing at 1, opening, closing 1
    gaps, margins = stopping_margins(d, w, np.ones(3), np.full(3, 2.0))
    np.testing.assert_allclose(gaps, [4.0, 4.0, 1.0])
    np.testing.assert_allclose(margins, [5.0 - 1.0 - 1.0 / 4.0, 4.0, 1.0 - 1.0 / 4.0])


def test_pair_rows_stay_finite_at_and_inside_the_safety_distance():
    d = np.array([[1.0, 0.0], [0.5, 0.0], [0.0, 0.0]])
    w = np.array([[-1.0, 0.0], [-1.0, 0.0], [0.0, 0.0]])
    rows = pair_braking_rows(d, w, np.zeros((3, 2)), np.ones(3), np.ones(3), np.ones(3), 2.0)
    assert np.isfinite(rows.G).all() and np.isfinite(rows.rhs).all()
    assert (rows.rhs[:2] < -100).all()  # closing at the boundary: separate hard


# ---- honest certificates -------------------------------------------------------------------


def robot_margins(positions, scen):
    """(T, N) each robot's smallest margin to any obstacle or other robot [m]."""
    obstacles = scen.obstacles
    to_obstacles = (np.linalg.norm(positions[:, :, None] - obstacles[None, None, :, :2], axis=-1)
                    - obstacles[:, 2]).min(axis=2)
    pair = np.linalg.norm(positions[:, :, None] - positions[:, None], axis=-1)
    n = positions.shape[1]
    pair[:, np.arange(n), np.arange(n)] = np.inf
    return np.minimum(to_obstacles, pair.min(axis=2) - scen.agent_safety_distance)


def certified_before_violations(record, lead: int = 3) -> list[tuple[int, int]]:
    """(step, robot) of every certified step that ends inside a safety distance by more than
    SAFETY_TOLERANCE or precedes such a step of its robot by at most ``lead`` steps."""
    inside = robot_margins(record.positions[1:], record.scenario) < -SAFETY_TOLERANCE
    bad = []
    for t, i in zip(*np.nonzero(inside), strict=True):
        for s in range(max(0, t - lead), t + 1):
            if record.certified[s, i]:
                bad.append((int(s), int(i)))
    return sorted(set(bad))


def zero_policy(observations):
    return {agent: np.zeros(2, np.float32) for agent in observations}


def launch(speed: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The paper field's start, every robot launched in a random direction at up to
    ``speed``, the leader at its nearest post."""
    scen = make_scenario("paper")
    P = scen.initial_positions
    V = rng.normal(size=P.shape)
    V *= rng.uniform(0.2, 1.0, size=(P.shape[0], 1)) * speed / np.linalg.norm(V, axis=1,
                                                                            keepdims=True)
    post = scen.obstacles[np.argmin(np.linalg.norm(scen.obstacles[:, :2] - P[0], axis=1)), :2]
    V[0] = speed * (post - P[0]) / np.linalg.norm(post - P[0])
    return P, V


@pytest.mark.parametrize("preset", sorted(PRESETS))
@pytest.mark.parametrize("mode", [m for m in SHIELD_MODES if m != "none"])
def test_no_certified_step_precedes_a_violation(mode, preset):
    # Launches up to the documented 50 m/s (docs/robustness.md): the violations happen (the
    # robots are launched faster than they can brake), and none of them, nor the 3 steps
    # before each, is certified.
    rng = np.random.default_rng(sum(map(ord, mode + preset)))
    violations = 0
    for speed in (12.0, 25.0, 50.0):
        P, V = launch(speed, rng)
        env = formation_v0.parallel_env(scenario="paper", shield=mode, shield_config=preset,
                                        initial_velocities=V, max_cycles=40)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            record = run_episode(env, zero_policy, seed=0)
        assert certified_before_violations(record) == []
        violations += (robot_margins(record.positions, record.scenario)
                       < -SAFETY_TOLERANCE).sum()
    assert violations > 0  # the property was tested, not vacuous


@pytest.mark.parametrize("preset", sorted(PRESETS))
@pytest.mark.parametrize("mode", [m for m in SHIELD_MODES if m != "none"])
def test_a_robot_faster_than_it_can_brake_is_not_certified(mode, preset):
    scen = make_scenario("paper")
    P = scen.initial_positions
    post = scen.obstacles[np.argmin(np.linalg.norm(scen.obstacles[:, :2] - P[0], axis=1)), :2]
    V = np.zeros_like(P)
    V[0] = 1000.0 * (post - P[0]) / np.linalg.norm(post - P[0])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        cert = SafetyShield(scen, mode, preset).filter(P, V, np.zeros_like(P)).certificates[0]
    assert not cert.certified and cert.failure == "cannot_stop"
    assert "obstacle" in cert.message and "stopping margin" in cert.message


def can_still_stop(scen, P, V, post) -> bool:
    """Ground truth from the physics: the leader, braking at full authority from (P, V) with no
    shield while the others command nothing, stays outside the post's safety distance."""
    world = FormationWorld(scen, P, V)
    for _ in range(300):
        v = world.velocities[0]
        if np.linalg.norm(v) < 1e-2:
            return True
        forces = np.zeros_like(P)
        forces[0] = -np.sign(v) * scen.u_max * (np.abs(v) > 1e-3)
        world.step(forces)
        if np.linalg.norm(world.positions[0] - post[:2]) - post[2] < -SAFETY_TOLERANCE:
            return False
    return True


@pytest.mark.parametrize("preset", ["default", "authors"])
@pytest.mark.parametrize("mode", [m for m in SHIELD_MODES if m != "none"])
def test_the_fast_launch_is_uncertified_while_the_post_cannot_be_avoided(mode, preset):
    # The leader launched at its nearest post at 45 m/s with zero actions: at every step from
    # which braking at full authority can no longer keep it off the post, it is uncertified
    # (here from the first step: it needs more than 4.5 m to stop).
    scen = make_scenario("paper")
    P, V = launch(45.0, np.random.default_rng(0))
    V[1:] = 0.0
    post = scen.obstacles[np.argmin(np.linalg.norm(scen.obstacles[:, :2] - P[0], axis=1))]
    env = formation_v0.parallel_env(scenario="paper", shield=mode, shield_config=preset,
                                    initial_velocities=V, max_cycles=30)
    env.reset(seed=0)
    doomed_steps = 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        while env.agents:
            infos = env.step(zero_policy(env.agents))[-1]
            state = [np.array([infos[a][key] for a in env.possible_agents])
                     for key in ("position", "velocity")]
            if not can_still_stop(scen, *state, post):
                doomed_steps += 1
                assert not infos["agent_0"]["certificate"]["certified"]
    assert doomed_steps > 0  # the launch was beyond saving


def test_the_state_test_reports_the_first_condition_broken_and_its_object():
    # Robot 0 sits 0.1 m inside obstacle 1 and closes on obstacle 0 faster than it can stop:
    # the worse condition (inside) is reported, naming obstacle 1. Robot 1 only closes too fast
    # on obstacle 0; robot 2 is fine.
    from ccbf_env import BarrierParams, FormationModel, ShieldSetting

    model = FormationModel.complete(mass=np.ones(3), spring_constant=0.0, rest_length=0.0,
                                    damping=0.0, u_max=10.0)
    setting = ShieldSetting(model, BarrierParams(5.0, 5.0, 5.0, tau=0.01,
                                                 agent_safety_distance=1.0),
                            obstacles=[[10.0, 0.0, 1.0], [0.0, 0.9, 1.0]])
    P = np.array([[0.0, 0.0], [4.0, -5.0], [-20.0, 10.0]])
    V = np.array([[30.0, 0.0], [25.0, 0.0], [0.0, 0.0]])
    ahead = setting.obstacles[0, :2] - P[1]
    V[1] = 25.0 * ahead / np.linalg.norm(ahead)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        certs = SafetyShield(setting, "independent").filter(P, V, np.zeros((3, 2))).certificates
    assert certs[0].failure == "inside_safety_distance"
    assert certs[0].message.startswith("0.105 m inside the safety distance of obstacle 1")
    assert certs[1].failure == "cannot_stop" and "obstacle 0" in certs[1].message
    assert certs[2].certified and certs[2].failure is None
