"""Safety claims tested as claims: whole Pymunk rollouts through the env, every shield mode.

The paper demo's 1,300-step acceptance (collaborative and centralized safe, zero requests with
the recommended LP, requests with the paper-literal preset) lives in ``test_demo.py``.
"""

from __future__ import annotations

import numpy as np
import pytest

from ccbf_env.metrics import SAFETY_TOLERANCE
from tests.problems import rollout


def test_paper_unfiltered_run_is_unsafe():
    # Robots hit the obstacle bodies (radius r_io - robot_radius - clearance) and bounce off,
    # so the violation is shallow in distance but real: contacts and steps inside r - 1e-3.
    r = rollout("paper", "none", max_cycles=700)
    assert r.contacts > 0 and r.violation_steps > 100 and r.min_margin < -SAFETY_TOLERANCE


@pytest.mark.parametrize("shield", ["independent", "centralized", "collaborative"])
def test_paper_every_shield_keeps_robots_safe(shield):
    r = rollout("paper", shield, max_cycles=700)  # the densest part of the field
    assert r.min_margin >= -SAFETY_TOLERANCE and r.contacts == 0 and r.fallback_steps == 0


def test_tow_help_collaboration_is_needed_and_suffices():
    """S-TOW-HELP (docs/math.md §8.9): the acceptance test of the negotiation, on the
    algorithm as the paper runs it (the ``authors`` preset)."""
    collab = rollout("tow_help", "collaborative", shield_config="authors")
    assert collab.fallback_steps == 0 and collab.min_margin >= -SAFETY_TOLERANCE
    assert collab.contacts == 0 and collab.requests > 0 and collab.capped_steps <= 2
    assert np.all(collab.final_positions[:, 0] > 8.0)  # every robot got past the obstacle
    independent = rollout("tow_help", "independent", shield_config="authors")
    assert independent.fallback_steps > 0 and independent.violation_steps > 0
    # The paper's 1/tau makes neighbour help look free and useless: like independent.
    inverse = rollout("tow_help", "collaborative", shield_config="paper_literal")
    assert inverse.fallback_steps > 0 and inverse.violation_steps > 0
    central = rollout("tow_help", "centralized", shield_config="authors")
    assert central.fallback_steps == 0 and central.min_margin >= -SAFETY_TOLERANCE


@pytest.mark.parametrize("mode", ["independent", "collaborative", "centralized", "distributed"])
def test_tow_help_needs_no_negotiation_under_the_default(mode):
    # The braking rows start braking while every robot can still do it alone, and the total
    # box lets the follower resist the springs: every mode passes without help or fallback.
    r = rollout("tow_help", mode)
    assert r.fallback_steps == 0 and r.contacts == 0 and r.min_margin >= -SAFETY_TOLERANCE
    assert r.requests == 0 and np.all(r.final_positions[:, 0] > 8.0)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_random_fields_zero_contacts_with_collaborative_shield(seed):
    n_agents = (3, 5, 8)[seed]
    r = rollout("random", "collaborative", n_agents=n_agents, seed=seed, max_cycles=600)
    assert r.contacts == 0 and r.min_margin >= -SAFETY_TOLERANCE
