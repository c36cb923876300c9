"""The per-robot screen (ccbf_env/cbf/screen.py): the independent and collaborative modes decided
from the batch's rows equal the per-formation mode functions, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from ccbf_env import ShieldConfig
from ccbf_env.cbf.constraints import ConstraintBuilder
from ccbf_env.cbf.final import ROW_TOL, own_rows_command, satisfies
from ccbf_env.cbf.negotiation import NegotiatingAgent, has_deficit
from ccbf_env.cbf.screen import opening_capabilities, own_rows_commands
from ccbf_env.certificates import CertificateArrays
from ccbf_env.env import make_core
from ccbf_env.modes import Mode
from ccbf_env.scenarios import make_scenario
from ccbf_env.shield import ShieldBatch

K = 6


def _states(scenario: str, steps: int = 420, **kw):
    """(P, V, W) of K formations along a rollout under noisy pushes, the authors' independent
    shield acting (it lets robots closer to the posts than the default, where they negotiate)."""
    scen = make_scenario(scenario, **kw)
    core = make_core(K, scenario=scenario, shield="independent", shield_config="authors", goal=None,
                     max_cycles=10**9, init_noise=0.05, **kw)
    for k in range(K):
        core.reset(k, seed=k)
    rng = np.random.default_rng(0)
    for t in range(steps):
        actions = rng.normal(0.0, 0.4, (K, scen.n_agents, 2))
        actions[:, 0] += scen.leader_command / scen.u_max
        actions[1] *= 2.5  # one formation pushed hard: deficits, compromises
        u = np.clip(actions, -1, 1) * scen.u_max
        if t >= 100 and t % 10 == 0:
            yield scen, core.positions.copy(), core.velocities.copy(), u
        core.step(np.clip(actions, -1, 1))


def _per_formation(shield: ShieldBatch):
    """``shield`` deciding its per-robot modes formation by formation (:meth:`Mode.solve` over
    the mode's own ``decide``), as before the screen."""
    mode = shield._mode
    shield._mode = type("PerFormation", (type(mode),), {"solve": Mode.solve})()
    return shield


def _assert_same(a: CertificateArrays, b: CertificateArrays):
    """Equal certificates, except that the screen skips LPs a robot's own point answers: there
    it reports no gamma where the negotiation's LP found gamma* >= 0 (no deficit)."""
    assert a.arrays.keys() == b.arrays.keys()
    for name in a.arrays.keys() - {"gamma", "has_gamma"}:
        assert np.array_equal(a.arrays[name], b.arrays[name]), name
    assert a.messages_text == b.messages_text
    has = a.has_gamma
    assert not (has & ~b.has_gamma).any()
    assert np.array_equal(a.gamma[has], b.gamma[has])
    skipped = b.has_gamma & ~has
    assert (b.gamma[skipped] >= -1e-9).all()
    return int(skipped.sum())


CONFIGS = {
    "default": None,  # braking and pair braking rows among the own rows, the total box
    "authors": "authors",
    "paper_literal": "paper_literal",
    "input_aware": "input_aware",  # braking rows among the own rows
    "base_without_own_rows": ShieldConfig.authors(own_rows_in_base_set=False),
    "message_loss": ShieldConfig.authors(message_loss=0.3, comm_seed=5),
}


@pytest.mark.parametrize("mode", ["independent", "collaborative"])
@pytest.mark.parametrize("config", CONFIGS)
@pytest.mark.parametrize("scenario", ["paper", "tow_limit"])
def test_screened_shield_equals_per_formation_modes(mode, config, scenario):
    cfg = CONFIGS[config]
    screened = ShieldBatch(make_scenario(scenario), mode, cfg, K)
    reference = _per_formation(ShieldBatch(make_scenario(scenario), mode, cfg, K))
    negotiated = corrected = skipped = 0
    for _, P, V, W in _states(scenario):
        a, b = screened.filter(P, V, W), reference.filter(P, V, W)
        skipped += _assert_same(a.certificates, b.certificates)
        assert np.array_equal(a.u_applied, b.u_applied)
        negotiated += int((a.certificates.rounds > 0).sum())
        corrected += int((np.abs(a.corrections) > 0).any(axis=2).sum())
    assert corrected > 0  # the rows bind: the screen solved QPs
    if mode == "collaborative" and config != "paper_literal":
        assert skipped > 0  # and answered LPs with the robots' own points
    if mode == "collaborative" and scenario == "tow_limit" and config != "default":
        # and some formations went through the full negotiation (the default's rows brake
        # before any robot has a deficit there)
        assert negotiated > 0


def test_screen_functions_equal_local_problem_calls():
    cfg = ShieldConfig()
    builder = ConstraintBuilder.from_setting(make_scenario("paper"), cfg)
    lps = within = witnessed = 0
    for scen, P, V, W in _states("paper"):
        rows = builder.build_batch(P, V, W)
        n = scen.n_agents
        robots = np.arange(K * n)
        commands = own_rows_commands(rows, robots, cfg)
        points = np.array([cmd.u for cmd in commands])
        gammas, deficit = opening_capabilities(rows, robots, cfg, points)
        zero_ok = rows.zero_within(ROW_TOL)
        for g in robots.tolist():
            p = rows.formation(g // n).problem(g % n)
            assert zero_ok.ravel()[g] == satisfies(p.own_G, p.own_h, p.lb, p.ub, np.zeros(2))
            within += bool(zero_ok.ravel()[g] and not p.zero_admissible)
            expected = own_rows_command(p, cfg)
            got = commands[g]
            assert np.array_equal(got.u, expected.u)
            assert (got.feasible, got.fallback) == (expected.feasible, expected.fallback)
            agent = NegotiatingAgent(p, cfg)
            c_bar = agent.capability()
            assert deficit[g] == (c_bar is not None and has_deficit(c_bar, c_bar))
            if (p.B @ got.u + p.q).min() >= 0.0:  # the robot's own point answers the LP
                assert gammas[g] is None and not deficit[g]
                witnessed += agent.gamma is not None
                continue
            assert gammas[g] == agent.gamma
            lps += agent.gamma is not None
    assert lps > 0 and witnessed > 0


def test_zero_within_is_the_tolerant_test_of_u_zero():
    # A row missed by less than the tolerance: not exactly admissible, admissible within it.
    cfg = ShieldConfig()
    scen = make_scenario("paper")
    builder = ConstraintBuilder.from_setting(scen, cfg)
    P = scen.initial_positions[None].copy()
    V = np.zeros_like(P)
    rows = builder.build_batch(P, V, np.zeros_like(P))
    h1 = rows._arrays["h1"]
    assert h1.size
    h1[0] = -0.5 * ROW_TOL
    assert rows.zero_within(ROW_TOL)[0, rows._owner[0]]
    rows._zero_within.clear()
    h1[0] = -3.0 * ROW_TOL
    assert not rows.zero_within(ROW_TOL)[0, rows._owner[0]]
