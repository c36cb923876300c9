"""The distributed shield: the centralized optimum from neighbour messages, safe when cut short.

Open loop on random states (against the centralized QP), truncation (every certified command
keeps the coupled rows at every cap), message faults, and whole Pymunk rollouts of the stress
scenarios against the centralized run.
"""

from __future__ import annotations

import numpy as np
import pytest

from ccbf_env import SafetyShield, ShieldConfig
from ccbf_env.cbf.constraints import ConstraintBuilder
from ccbf_env.cbf.distributed import DistributedAgent, WarmStart, components
from ccbf_env.errors import ConfigError
from ccbf_env.random_states import scattered_state
from tests.problems import rollout

ROW_TOL = 1e-7
# The distributed shield reaches the centralized optimum exactly where both solve one problem:
# with pair braking rows the centralized QP keeps each pair's row whole, while robots that only
# sense each other cannot agree on it and keep their shares (docs/math.md §11.1).
REFERENCE = ShieldConfig(pair_braking_rows=False, box="additive")


def needs_help_states(count: int, seed: int, n_agents: int | None = None):
    """Random states where the centralized QP is feasible and changes some command."""
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < count:
        scen, u_nom = scattered_state(rng, n_agents)
        central = SafetyShield(scen, "centralized", REFERENCE).filter(
            scen.initial_positions, scen.initial_velocities, u_nom)
        if central.certified and np.abs(central.corrections).max() > 0:
            out.append((scen, u_nom, central))
    return out


def coupled_slack(scen, config, u_nom, corrections) -> list[np.ndarray]:
    """c_i(u) = B_i u_i + sum_j A_ij u_j + q_i of every agent at the applied corrections."""
    P, V = scen.initial_positions, scen.initial_velocities
    u = corrections / scen.mass[:, None]  # correction units [m/s^2]
    problems = ConstraintBuilder.from_setting(scen, config).build(P, V, u_nom).problems()
    return [p.B @ u[p.agent] + p.q + np.einsum("knc,nc->k", p.A, u[p.neighbors])
            for p in problems]


def test_cold_start_reaches_the_centralized_command():
    """>= 95% of 300 random needs-help states within 1e-3 N of the centralized command."""
    states = needs_help_states(300, seed=11, n_agents=3)
    config = REFERENCE.replace(admm_max_rounds=200)
    errors = []
    for scen, u_nom, central in states:
        out = SafetyShield(scen, "distributed", config).filter(
            scen.initial_positions, scen.initial_velocities, u_nom)
        errors.append(np.abs(out.u_applied - central.u_applied).max())
    assert np.mean(np.array(errors) < 1e-3) >= 0.95


@pytest.mark.parametrize("cap", [2, 3, 5, 10, 30])
def test_a_truncated_run_keeps_every_certified_row(cap):
    config = REFERENCE.replace(admm_max_rounds=cap, admm_extra_rounds=0)
    certified = 0
    for scen, u_nom, _ in needs_help_states(25, seed=cap):
        out = SafetyShield(scen, "distributed", config).filter(
            scen.initial_positions, scen.initial_velocities, u_nom)
        slack = coupled_slack(scen, config, u_nom, out.corrections)
        for i, cert in enumerate(out.certificates):
            if cert.certified:
                certified += 1
                assert slack[i].min(initial=0.0) >= -ROW_TOL * (1 + np.abs(slack[i]).max())
            # The box (here additive: on the command alone) holds whatever happened.
            assert np.all(np.abs(out.u_applied[i]) <= scen.u_max + 1e-9)
    assert certified > 0  # the claim was exercised


def test_a_truncated_run_keeps_the_total_box():
    # The default box bounds the springs' pull and the command together (docs/math.md §4.7).
    config = ShieldConfig(admm_max_rounds=2, admm_extra_rounds=0)
    for scen, u_nom, _ in needs_help_states(10, seed=2):
        out = SafetyShield(scen, "distributed", config).filter(
            scen.initial_positions, scen.initial_velocities, u_nom)
        step = ConstraintBuilder.from_setting(scen, config).build(
            scen.initial_positions, scen.initial_velocities, u_nom)
        u = out.corrections / scen.mass[:, None]
        assert np.all(u >= step.lb - 1e-9) and np.all(u <= step.ub + 1e-9)


def test_certificate_reports_the_iteration():
    scen, u_nom, _ = needs_help_states(1, seed=3)[0]
    out = SafetyShield(scen, "distributed", REFERENCE.replace(admm_max_rounds=200)).filter(
        scen.initial_positions, scen.initial_velocities, u_nom)
    cert = out.certificates[0]
    assert cert.mode == "distributed" and cert.iterations >= 1 and cert.termination == "converged"
    assert cert.primal_residual is not None and cert.primal_residual <= 1e-4
    assert cert.dual_residual is not None and cert.dual_residual <= 1e-4
    assert cert.messages_sent > 0 and cert.to_dict()["iterations"] == cert.iterations
    capped = SafetyShield(scen, "distributed", REFERENCE.replace(admm_max_rounds=1,
                                                            admm_extra_rounds=0)).filter(
        scen.initial_positions, scen.initial_velocities, u_nom).certificates[0]
    assert capped.termination == "round_cap" and not capped.converged


def test_extra_rounds_run_only_while_no_round_was_accepted():
    short = REFERENCE.replace(admm_max_rounds=2, admm_extra_rounds=0)
    rescued = REFERENCE.replace(admm_max_rounds=2, admm_extra_rounds=80)
    fallbacks = rescued_ones = 0
    for scen, u_nom, _ in needs_help_states(20, seed=13):
        args = (scen.initial_positions, scen.initial_velocities, u_nom)
        cut = SafetyShield(scen, "distributed", short).filter(*args)
        more = SafetyShield(scen, "distributed", rescued).filter(*args)
        if any(c.fallback for c in cut.certificates):
            fallbacks += 1  # nothing accepted in 2 rounds: the extra rounds keep looking
            assert more.certificates[0].iterations > 2
            rescued_ones += more.certified
        else:  # a round was accepted by the cap: the extra rounds are not used
            assert more.certificates[0].iterations == cut.certificates[0].iterations
    assert fallbacks > 0 and rescued_ones > 0


def test_warm_start_needs_fewer_rounds_and_reset_clears_it():
    scen, u_nom, _ = needs_help_states(1, seed=5)[0]
    shield = SafetyShield(scen, "distributed", REFERENCE.replace(admm_max_rounds=200))
    args = (scen.initial_positions, scen.initial_velocities, u_nom)
    cold = shield.filter(*args).certificates[0].iterations
    warm = shield.filter(*args).certificates[0].iterations
    shield.reset()
    assert warm < cold and shield.filter(*args).certificates[0].iterations == cold


def test_lost_messages_are_never_assumed_delivered():
    """Under 50% loss nothing is certified that a neighbour may not have matched."""
    config = REFERENCE.replace(message_loss=0.5)
    uncertified = 0
    for scen, u_nom, _ in needs_help_states(10, seed=7):
        shield = SafetyShield(scen, "distributed", config)
        out = shield.filter(scen.initial_positions, scen.initial_velocities, u_nom)
        slack = coupled_slack(scen, config, u_nom, out.corrections)
        for i, cert in enumerate(out.certificates):
            uncertified += not cert.certified
            if cert.certified:
                assert slack[i].min(initial=0.0) >= -ROW_TOL * (1 + np.abs(slack[i]).max())
        assert sum(c.messages_lost for c in out.certificates) > 0
    assert uncertified > 0


def test_a_delay_is_waited_for():
    scen, u_nom, _ = needs_help_states(1, seed=9)[0]
    args = (scen.initial_positions, scen.initial_velocities, u_nom)
    reliable = SafetyShield(scen, "distributed", REFERENCE).filter(*args)
    late = SafetyShield(scen, "distributed", REFERENCE.replace(message_delay=2)).filter(*args)
    np.testing.assert_allclose(late.u_applied, reliable.u_applied, atol=1e-12)
    assert late.certified


def test_components_and_diameter():
    path = [np.array([1]), np.array([0, 2]), np.array([1]), np.array([], dtype=np.int64)]
    label, diameter = components(path)
    assert diameter == 2 and label[0] == label[1] == label[2] != label[3]


@pytest.mark.parametrize("field, value", [("admm_max_rounds", 0), ("admm_extra_rounds", -1),
                                          ("admm_rho", -1.0),
                                          ("admm_tightening", 1.0), ("admm_tolerance", 0.0),
                                          ("admm_max_rounds", True)])
def test_bad_admm_settings_are_refused(field, value):
    with pytest.raises(ConfigError, match=field):
        ShieldConfig(**{field: value})


@pytest.mark.parametrize("scenario", ["tow_help", "tow_limit"])
def test_stress_scenarios_match_the_centralized_run(scenario):
    central = rollout(scenario, "centralized")
    dist = rollout(scenario, "distributed")
    assert dist.fallback_steps == 0 and dist.violation_steps == 0 and dist.contacts == 0
    assert abs(dist.min_margin - central.min_margin) <= 0.02


def test_stays_safe_under_message_loss_where_the_reliable_run_is():
    reliable = rollout("tow_limit", "distributed")
    lossy = rollout("tow_limit", "distributed", shield_config=ShieldConfig(message_loss=0.2))
    assert reliable.violation_steps == 0
    assert lossy.violation_steps == 0 and lossy.contacts == 0


def test_a_robot_missing_a_request_does_not_confirm_the_round():
    scen, u_nom, _ = needs_help_states(1, seed=10)[0]
    step = ConstraintBuilder.from_setting(scen, REFERENCE).build(
        scen.initial_positions, scen.initial_velocities, u_nom)
    p = step.problem(0)
    agent = DistributedAgent(p, REFERENCE, scen.n_agents, 5, WarmStart.zeros(
        p.neighbors.size))
    agent.local_step()
    requests = [DistributedAgent(step.problem(int(j)), REFERENCE, scen.n_agents, 5,
                                 WarmStart.zeros(step.problem(int(j)).neighbors.size))
                for j in p.neighbors]
    for other in requests:
        other.local_step()
    for round_, lost in ((1, 0), (2, 1)):  # round 2: one neighbour's request is lost
        inbox = [m for other in requests for m in other.allocation_requests(round_)[0]
                 if m.receiver == 0][lost:]
        _, (G_own, h_own) = agent.allocation_requests(round_)
        agent.project(round_, G_own, h_own, inbox)
    assert agent.accepted[1, 0] and not agent.accepted[2, 0]
