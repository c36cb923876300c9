"""SafetyShield as a standalone filter: certificates, properties on random states, faults."""

from __future__ import annotations

import dataclasses
import re

import daqp
import numpy as np
import pytest
import qpsolvers
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from ccbf_env import (
    BarrierParams,
    ConfigError,
    FormationModel,
    SafetyShield,
    Scenario,
    ShieldConfig,
    ShieldSetting,
    ShieldWarning,
    make_scenario,
)
from ccbf_env.cbf.centralized import joint_rows
from ccbf_env.cbf.constraints import ConstraintBuilder, build_local_problems
from ccbf_env.env import FormationEnv
from ccbf_env.random_states import scattered_state

MODES = ("independent", "centralized", "collaborative")


def random_state(seed: int, n_agents: int | None = None):
    """A valid random scenario with robots close to obstacles and each other, moving fast."""
    return scattered_state(np.random.default_rng(seed), n_agents)


def corrections_in_accel(scen, out):
    return out.corrections / scen.mass[:, None]


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10**6), mode=st.sampled_from(MODES))
@example(seed=983435, mode="collaborative")  # a requester let down by a responder in fallback
def test_certified_commands_satisfy_every_first_order_row_and_the_box(seed, mode):
    scen, u_nom = random_state(seed)
    shield = SafetyShield(scen, mode=mode)
    out = shield.filter(scen.initial_positions, scen.initial_velocities, u_nom)
    assert np.all(np.isfinite(out.u_applied))
    np.testing.assert_allclose(out.u_applied, u_nom - out.corrections)
    problems = build_local_problems(scen.initial_positions, scen.initial_velocities, u_nom, scen,
                                    shield.config)
    u_s = corrections_in_accel(scen, out)
    for p, cert in zip(problems, out.certificates, strict=True):
        # Uncertified with a clean own solve only for a reason the message names (its rows
        # counted on a neighbour that fell back, or it had nobody to ask).
        clean = cert.converged and cert.feasible and cert.fallback is None
        assert cert.certified == (clean and cert.message == "")
        # The box always holds, certified or not.
        assert np.all(u_s[p.agent] >= p.lb - 1e-6) and np.all(u_s[p.agent] <= p.ub + 1e-6)
        if cert.certified:
            assert np.all(p.G1 @ u_s[p.agent] <= p.h1 + 1e-6 * (1 + np.abs(p.h1)))


def visited_states(scenario: str, steps: int):
    """(scenario, P, V, u_nominal) at every state of a collaborative rollout of the paper's
    constant leader pull."""
    env = FormationEnv(scenario=scenario, shield="collaborative", max_cycles=steps)
    scen = env.scenario
    actions = np.zeros((scen.n_agents, 2))
    actions[0] = scen.leader_command / scen.u_max
    env.reset(seed=0)
    while env.agents:
        yield scen, env.sim.positions.copy(), env.sim.velocities.copy(), actions * scen.u_max
        env.step(dict(zip(env.agents, actions, strict=True)))


def test_centralized_optimum_is_never_worse_than_collaborative():
    """Where the collaborative commands satisfy every row of the centralized problem (its box,
    first-order and coupled second-order rows), the centralized QP's optimum costs no more.

    Random scattered states almost never meet that condition; the states a rollout visits
    often do (the paper field from step ~200 on, robots crossing each other throughout).
    """
    compared = 0
    for scenario, steps in (("paper", 450), ("crossing", 250)):
        for scen, P, V, u_nom in visited_states(scenario, steps):
            collab = SafetyShield(scen, mode="collaborative").filter(P, V, u_nom)
            central = SafetyShield(scen, mode="centralized").filter(P, V, u_nom)
            G, h, lb, ub = joint_rows(build_local_problems(P, V, u_nom, scen, ShieldConfig()))
            x_collab = corrections_in_accel(scen, collab).ravel()
            if not (central.certified and np.all(G @ x_collab <= h + 1e-6 * (1 + np.abs(h)))):
                continue
            cost_central, cost_collab = (float(np.sum(corrections_in_accel(scen, out) ** 2))
                                         for out in (central, collab))
            assert cost_central <= cost_collab + 1e-6, (scenario, cost_central, cost_collab)
            compared += cost_collab > 1e-6
    assert compared >= 120, compared  # states that needed a correction were compared


def test_paper_start_needs_no_correction_in_any_mode():
    scen = make_scenario("paper")
    u_nom = np.zeros((3, 2))
    u_nom[0] = scen.leader_command
    for mode in MODES:
        out = SafetyShield(scen, mode=mode).filter(scen.initial_positions,
                                                   scen.initial_velocities, u_nom)
        assert out.certified
        np.testing.assert_array_equal(out.u_applied, u_nom)
        assert out.certificates[0].n_constraints == 24 + 2


def test_robot_heading_into_obstacle_is_braked_and_certified():
    scen = Scenario(initial_positions=[[0.0, 0.0]], initial_velocities=[[5.0, 0.0]],
                    obstacles=[[2.0, 0.0, 1.0]], goal=None)
    out = SafetyShield(scen, mode="independent").filter(
        scen.initial_positions, scen.initial_velocities, [[15.0, 0.0]])
    cert = out.certificates[0]
    assert cert.certified and out.u_applied[0, 0] < 15.0
    assert cert.correction[0] > 0 and cert.min_h == pytest.approx(2.0**2 - 1.005**2)


# The additive box bounds the command alone, so a spring can pull harder than the robot can
# resist (the total box, the default, bounds the two together).
ADDITIVE = ShieldConfig(box="additive")


def dragged_into_obstacle() -> Scenario:
    """A resting robot 0.1 m outside an obstacle's safety circle, its stiff spring to robot 1
    pulling it in at ~29 m/s^2 while it has 1 m/s^2 of authority: under the additive box
    (:data:`ADDITIVE`) no safe command exists."""
    return Scenario(initial_positions=[[0.0, 0.0], [5.0, 0.0]], obstacles=[[1.1, 0.0, 1.0]],
                    rest_length=0.2, u_max=0.5, goal=None)


def test_boxed_in_robot_gets_fallback_not_exception():
    scen = dragged_into_obstacle()
    for mode in MODES:
        for final in ("box_only", "least_violation"):
            shield = SafetyShield(scen, mode=mode, config=ADDITIVE.replace(final_fallback=final))
            out = shield.filter(scen.initial_positions, scen.initial_velocities, np.zeros((2, 2)))
            cert = out.certificates[0]
            assert not cert.certified and not cert.feasible and cert.fallback == final
            assert np.all(np.isfinite(out.u_applied))
            assert np.all(np.abs(out.u_applied) <= scen.u_max + 1e-9)


def test_least_violation_fallback_brakes_harder_than_box_only():
    scen = dragged_into_obstacle()
    apply = {
        final: SafetyShield(scen, "independent", ADDITIVE.replace(final_fallback=final)).filter(
            scen.initial_positions, scen.initial_velocities, np.zeros((2, 2))).u_applied[0, 0]
        for final in ("box_only", "least_violation")
    }
    # box_only applies the clipped nominal (0 N); least_violation pushes away at full authority.
    assert apply["box_only"] == 0.0 and apply["least_violation"] == pytest.approx(-0.5)


@pytest.mark.parametrize("mode", MODES)
def test_solver_that_raises_is_caught_and_reported(monkeypatch, mode):
    scen, u_nom = random_state(11)

    def broken(*_a, **_k):
        raise ValueError("injected solver fault")

    monkeypatch.setattr(qpsolvers, "solve_qp", broken)
    monkeypatch.setattr(daqp, "solve", broken)
    out = SafetyShield(scen, mode=mode).filter(scen.initial_positions, scen.initial_velocities,
                                               u_nom)
    assert np.all(np.isfinite(out.u_applied))
    needed = [c for c in out.certificates if np.any(c.correction != 0) or c.fallback]
    assert needed, "the random state should need the solver"
    assert all(not c.certified and c.fallback is not None for c in needed)


def test_bad_input_names_the_agent():
    scen = make_scenario("paper")
    shield = SafetyShield(scen, mode="collaborative")
    P = scen.initial_positions.copy()
    P[2, 1] = np.nan
    with pytest.raises(ConfigError, match="positions of agent_2"):
        shield.filter(P, scen.initial_velocities, np.zeros((3, 2)))
    with pytest.raises(ConfigError, match=r"u_nominal must have shape \(3, 2\)"):
        shield.filter(scen.initial_positions, scen.initial_velocities, np.zeros((2, 2)))
    with pytest.raises(ConfigError, match="unknown shield"):
        SafetyShield(scen, mode="magic")
    with pytest.raises(ConfigError, match="unknown shield option"):
        ShieldConfig().replace(alpha=3)


@pytest.mark.parametrize("mode", MODES)
def test_coincident_robots_give_finite_commands(mode):
    scen = make_scenario("paper")
    P = scen.initial_positions.copy()
    P[2] = P[1]
    out = SafetyShield(scen, mode=mode).filter(P, np.zeros((3, 2)), np.zeros((3, 2)))
    assert np.all(np.isfinite(out.u_applied))
    assert out.certificates[1].min_h is not None and out.certificates[1].min_h < 0


def test_uncertified_steps_warn_once_per_episode_and_are_counted():
    from ccbf_env import ShieldWarning

    scen = dragged_into_obstacle()
    shield = SafetyShield(scen, mode="independent", config=ShieldConfig.authors())
    with pytest.warns(ShieldWarning, match="agent_0 at step 1") as record:
        for _ in range(5):
            shield.filter(scen.initial_positions, scen.initial_velocities, np.zeros((2, 2)))
    assert len(record) == 1
    assert shield.episode_stats == {"steps": 5, "uncertified_steps": 5, "fallbacks": 5,
                                    "capped_steps": 0, "stalled_steps": 0, "warnings": 1}
    shield.reset()
    with pytest.warns(ShieldWarning):
        shield.filter(scen.initial_positions, scen.initial_velocities, np.zeros((2, 2)))
    assert shield.episode_stats["steps"] == 1


def first_negotiating_state(scenario, steps=500):
    """Roll S-TOW-HELP forward under the reliable collaborative shield of the authors' choices
    (the default's braking rows and total box avoid the negotiation there) until robots
    negotiate."""
    from ccbf_env.sim import FormationWorld

    world = FormationWorld(scenario)
    shield = SafetyShield(scenario, "collaborative", ShieldConfig.authors())
    u_nom = np.zeros((scenario.n_agents, 2))
    u_nom[0] = scenario.leader_command
    for _ in range(steps):
        P, V = world.positions, world.velocities
        out = shield.filter(P, V, u_nom)
        if any(c.requests_sent for c in out.certificates):
            return P, V, u_nom
        world.step(out.u_applied)
    raise AssertionError("no negotiation happened")


def test_lossy_links_keep_every_certified_command_safe():
    scen = make_scenario("tow_help")
    P, V, u_nom = first_negotiating_state(scen)
    lost = 0
    for seed in range(10):
        cfg = ShieldConfig.authors(message_loss=0.5, comm_seed=seed)
        out = SafetyShield(scen, "collaborative", cfg).filter(P, V, u_nom)
        lost += sum(c.messages_lost for c in out.certificates)
        for p, cert in zip(build_local_problems(P, V, u_nom, scen, cfg), out.certificates,
                           strict=True):
            u_s = cert.correction / scen.mass[p.agent]
            assert np.all(u_s >= p.lb - 1e-9) and np.all(u_s <= p.ub + 1e-9)
            if cert.certified:
                assert np.all(p.G1 @ u_s <= p.h1 + 1e-6 * (1 + np.abs(p.h1)))
    assert lost > 0


def test_reset_seed_reseeds_the_fault_generator_and_no_seed_continues_it():
    scen = make_scenario("tow_help")
    P, V, u_nom = first_negotiating_state(scen)
    shield = SafetyShield(scen, "collaborative", ShieldConfig.authors(message_loss=0.5))

    def losses(seed):
        shield.reset(seed)
        return [[c.messages_lost for c in shield.filter(P, V, u_nom).certificates]
                for _ in range(6)]

    three, unseeded, unseeded_again = losses(3), losses(None), losses(None)
    assert sum(map(sum, unseeded)) > 0
    assert unseeded != unseeded_again and losses(3) == three and losses(4) != three


def test_uninstalled_solver_is_refused_at_configuration():
    if "piqp" in qpsolvers.available_solvers:
        pytest.skip("piqp is installed here")
    with pytest.raises(ConfigError, match="'piqp' is not installed"):
        ShieldConfig(solver="piqp")
    assert ShieldConfig(solver="quadprog").solver == "quadprog"


def test_switch_box_total_centres_the_box_on_the_drift():
    scen = make_scenario("tow_help")
    P, V = scen.initial_positions + [[0.0, 0.3], [0.0, 0.0], [0.0, 0.0]], scen.initial_velocities
    u_nom = np.zeros((3, 2))
    add = build_local_problems(P, V, u_nom, scen, ShieldConfig(box="additive"))
    tot = build_local_problems(P, V, u_nom, scen, ShieldConfig(box="total"))
    half = scen.u_max / scen.mass[0]
    np.testing.assert_allclose(add[0].ub - add[0].lb, [2 * half] * 2)
    np.testing.assert_allclose(add[0].lb + half, [0.0, 0.0])  # centred on w/m = 0
    assert not np.allclose(tot[0].lb + half, 0.0)  # centred on the spring's drift instead
    np.testing.assert_allclose(tot[0].ub - tot[0].lb, [2 * half] * 2)


def test_switch_inter_agent_rows_adds_one_row_per_sensed_robot():
    scen = make_scenario("paper")
    P, V, W = scen.initial_positions, scen.initial_velocities, np.zeros((3, 2))
    on = build_local_problems(P, V, W, scen, ShieldConfig())
    off = build_local_problems(P, V, W, scen, ShieldConfig(inter_agent_rows=False))
    assert [p.n_rows for p in on] == [26] * 3 and [p.n_rows for p in off] == [24] * 3


def test_switch_safety_margin_enlarges_every_safety_distance():
    scen = Scenario(initial_positions=[[0.0, 0.0]], obstacles=[[2.0, 0.0, 1.0]], goal=None)
    for margin in (0.0, 0.005, 0.1):
        p = build_local_problems(scen.initial_positions, np.zeros((1, 2)), np.zeros((1, 2)),
                                 scen, ShieldConfig(safety_margin=margin))[0]
        assert p.h[0] == pytest.approx(4.0 - (1.0 + margin) ** 2)


def test_switch_own_rows_in_base_set():
    scen, u_nom = random_state(5)
    problems = build_local_problems(scen.initial_positions, scen.initial_velocities, u_nom, scen,
                                    ShieldConfig())
    from ccbf_env.cbf.negotiation import NegotiatingAgent

    with_rows = NegotiatingAgent(problems[0], ShieldConfig()).base_rows()
    without = NegotiatingAgent(problems[0], ShieldConfig(own_rows_in_base_set=False)).base_rows()
    assert with_rows[0].shape[0] == problems[0].own_G.shape[0] and without[0].shape[0] == 0
    # Either way the final command keeps the own first-order rows (P1): checked where a robot
    # needs a correction (u = 0 breaks one of its rows) and is certified, on the paper field.
    cfg = ShieldConfig(own_rows_in_base_set=False)
    checked = 0
    for scen, P, V, u_nom in visited_states("paper", 200):
        step = ConstraintBuilder.from_setting(scen, cfg).build(P, V, u_nom)
        if step.zero_admissible.all():
            continue
        out = SafetyShield(scen, "collaborative", cfg).filter(P, V, u_nom)
        for i, cert in enumerate(out.certificates):
            if cert.certified and not step.zero_admissible[i]:
                p = step.problem(i)
                u_s = cert.correction / scen.mass[i]
                assert np.all(p.G1 @ u_s <= p.h1 + 1e-6 * (1 + np.abs(p.h1)))
                checked += 1
    assert checked >= 10, checked


def test_switch_damping_convention():
    edge_sum = make_scenario("paper")
    single = make_scenario("paper", damping_convention="single")
    np.testing.assert_allclose(edge_sum.agent_damping, [2.0, 2.0, 2.0])  # authors' code
    np.testing.assert_allclose(single.agent_damping, [1.0, 1.0, 1.0])


def test_requesters_lose_their_certificate_when_a_responder_falls_back(monkeypatch):
    from ccbf_env.cbf import negotiation
    from ccbf_env.cbf.final import FinalCommand

    scen = make_scenario("tow_help")
    P, V, u_nom = first_negotiating_state(scen)
    real = negotiation.NegotiatingAgent.final_command

    def responder_fails(agent):
        if agent.commitments:  # pretend every responder had to drop its commitments
            return FinalCommand(np.zeros(2), False, "drop_neighbor_constraints")
        return real(agent)

    monkeypatch.setattr(negotiation.NegotiatingAgent, "final_command", responder_fails)
    out = SafetyShield(scen, "collaborative", ShieldConfig.authors()).filter(P, V, u_nom)
    requesters = [c for c in out.certificates if c.requests_sent and c.fallback is None]
    assert requesters, "the state should have a requester that did not fall back itself"
    for cert in requesters:
        assert not cert.certified and "could not keep its commitment" in cert.message


def test_a_shield_setting_without_a_scenario_gives_the_scenario_commands():
    scen, u_nom = scattered_state(np.random.default_rng(4))
    setting = ShieldSetting(scen.model, scen.barrier, scen.obstacles.copy())
    args = (scen.initial_positions, scen.initial_velocities, u_nom)
    for mode in ("independent", "centralized", "collaborative", "distributed"):
        ours = SafetyShield(setting, mode).filter(*args)
        theirs = SafetyShield(scen, mode).filter(*args)
        np.testing.assert_array_equal(ours.u_applied, theirs.u_applied)


@pytest.mark.parametrize("change, match", [
    ({"obstacles": np.zeros((2, 2))}, "obstacles must be an"),
    ({"obstacles": [[0.0, 0.0, np.nan]]}, "obstacles must be finite"),
    ({"damping": np.ones(3)}, "model.damping must have shape"),
    ({"mass": -np.ones(2)}, "must be > 0"),
    ({"tau": float("nan")}, "barrier.tau must be a finite number > 0"),
])
def test_a_bad_shield_setting_names_the_problem(change, match):
    model = FormationModel.complete(mass=[1.0, 1.0], spring_constant=5.0, rest_length=2.0,
                                    damping=1.0, u_max=10.0)
    obstacles = change.pop("obstacles", None)
    barrier = BarrierParams(5.0, 5.0, 5.0, 0.01, 1.0)
    if "tau" in change:
        barrier = dataclasses.replace(barrier, tau=change.pop("tau"))
    if change:
        model = dataclasses.replace(model, **change)
    with pytest.raises(ConfigError, match=match):
        ShieldSetting(model, barrier, obstacles)


def test_a_deficit_with_no_neighbour_to_ask_is_not_certified():
    # One robot rushing at an obstacle: its first-order rows hold, its capability does not
    # (gamma* < 0), and it has nobody to ask for help. At its whole authority it can still stop
    # (at the default half it could not, and that failure would be reported first).
    scen = Scenario(name="alone", initial_positions=np.array([[-2.8, 0.0]]),
                    initial_velocities=np.array([[9.0, 0.0]]),
                    obstacles=np.array([[0.0, 0.0, 1.0]]), goal=None)
    with pytest.warns(ShieldWarning, match="no formation neighbour"):
        cert = SafetyShield(scen, "collaborative", ShieldConfig(braking_budget=1.0)).filter(
            scen.initial_positions, scen.initial_velocities, np.zeros((1, 2))).certificates[0]
    assert cert.feasible and cert.fallback is None and cert.gamma < 0
    assert not cert.certified and cert.failure == "neighbor"
    assert cert.message == "a deficit and no formation neighbour to ask"


def test_every_choice_field_refuses_a_value_outside_its_annotation() -> None:
    """The choices of ShieldConfig's Literal fields, and the shield modes, are read from their
    annotations: each field refuses another value and names its choices."""
    from typing import get_args

    from ccbf_env.cbf.config import SHIELD_MODES, ShieldMode, literal_choices

    choices = literal_choices(ShieldConfig)
    assert {"box", "deficit", "deficit_split", "capability_lp", "final_fallback",
            "neighbor_accel_scaling"} <= set(choices)
    for name, allowed in choices.items():
        for value in allowed:
            ShieldConfig(**{name: value})
        with pytest.raises(ConfigError, match=f"{name} must be one of {re.escape(str(allowed))}"):
            ShieldConfig(**{name: "magic"})
    assert SHIELD_MODES == get_args(ShieldMode) and "collaborative" in SHIELD_MODES
