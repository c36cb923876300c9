"""The metrics, on hand-built trajectories."""

from __future__ import annotations

import numpy as np
import pytest

from ccbf_env.metrics import (
    capped_steps,
    distance_margins,
    episode_metrics,
    formation_error,
    intervention,
    is_safe,
    stalled_steps,
    violation_steps,
)
from tests.problems import NO_OBSTACLES, two_robot_record


def test_distance_margins_known_values() -> None:
    record = two_robot_record()
    margins = distance_margins(record.positions, record.scenario.obstacles, 1.0)
    np.testing.assert_allclose(margins, [0.5, 0.2, -0.0005, -0.1], atol=1e-12)
    assert violation_steps(margins) == 1  # -0.0005 is within the 1e-3 tolerance
    assert violation_steps(margins, tolerance=1e-4) == 2


def test_robot_pairs_count_against_the_agent_safety_distance() -> None:
    positions = np.array([[[0.0, 0.0], [3.0, 0.0], [0.0, 4.0]],
                          [[0.0, 0.0], [0.9, 0.0], [0.0, 4.0]]])
    np.testing.assert_allclose(distance_margins(positions, NO_OBSTACLES, 1.0), [2.0, -0.1])
    assert np.isinf(distance_margins(positions[:, :1], NO_OBSTACLES, 1.0)).all()


def test_is_safe_needs_no_contact_and_no_violation() -> None:
    assert is_safe(-0.0005, contacts=0) and is_safe(None, contacts=0)
    assert not is_safe(0.1, contacts=1)
    assert not is_safe(-0.01, contacts=0)


def test_formation_error_rms_over_edges_and_samples() -> None:
    graph = np.array([[False, True], [True, False]])
    desired = np.array([[0.0, 3.0], [3.0, 0.0]])
    positions = np.array([[[0.0, 0.0], [3.0, 0.0]], [[0.0, 0.0], [4.0, 0.0]]])  # errors 0, 1
    assert formation_error(positions, desired, graph) == pytest.approx(np.sqrt(0.5))
    assert formation_error(positions, desired, np.zeros((2, 2), dtype=bool)) == 0.0


def test_intervention_and_capped_steps() -> None:
    corrections = np.zeros((2, 3, 2))
    corrections[1, 2] = (3.0, 4.0)
    assert intervention(corrections) == pytest.approx(5.0 / 6.0)
    assert intervention(np.zeros((0, 3, 2))) == 0.0
    termination = np.array(["converged", "round_cap", "stalled", "round_cap"])
    assert capped_steps(termination) == 2 and stalled_steps(termination) == 1
    assert capped_steps(np.array(["none", "none"])) == 0


def test_episode_metrics_on_a_known_contact_and_margin() -> None:
    row = episode_metrics(two_robot_record())
    assert row["contacts"] == 1 and not row["safe"] and not row["success"] and row["finished"]
    assert row["min_distance_margin"] == pytest.approx(-0.1)
    assert row["violation_steps"] == 1 and row["steps"] == 3
    assert row["intervention"] == pytest.approx(5.0 / 6.0)
    assert row["certified_fraction"] == pytest.approx(3.0 / 6.0)
    assert row["rounds_mean"] == pytest.approx(4.0 / 3.0)
    assert (row["fallback_steps"], row["requests"], row["compromises"]) == (2, 2, 1)
    assert row["fallback_share"] == 0.5
    assert (row["fallback_least_violation"], row["fallback_drop_second_order"],
            row["fallback_box_only"], row["fallback_drop_neighbor_constraints"]) == (2, 1, 0, 0)
    assert row["capped_steps"] == 1 and row["stalled_steps"] == 0
    assert row["ms_per_step"] == pytest.approx(2.0)
    assert row["env_ms_per_step"] == pytest.approx(3.0)
    # edge lengths 3.0, 3.0, 2.9005, 2.1 against the rest length 3
    expected = np.sqrt(np.mean(np.square([0.0, 0.0, -0.0995, -0.9])))
    assert row["formation_error"] == pytest.approx(expected)
    clean = episode_metrics(two_robot_record(contacts=np.zeros(3, dtype=np.int64)))
    assert clean["success"] and not clean["safe"]  # no contact, but a margin below -1e-3
    unfinished = episode_metrics(two_robot_record(terminated=False))
    assert not unfinished["success"] and not unfinished["finished"]
