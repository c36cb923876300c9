"""Sensing speed rows (docs/math.md §11.5): a robot keeps a speed from which it stops within
its sensing radius, so an obstacle it has not sensed yet cannot be too close to avoid."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from ccbf_env import ConfigError, SafetyShield, Scenario, formation_v0
from ccbf_env.cbf.barriers import sensing_speed_rows
from ccbf_env.cbf.config import SHIELD_MODES, ShieldConfig
from ccbf_env.cbf.constraints import sampled_horizon, sensing_horizon
from ccbf_env.runner import run_episode

MODES = [mode for mode in SHIELD_MODES if mode != "none"]
# One robot (0.5 kg, u_max 15 N) pushed at full force towards a post 40 m away that it senses
# only within 6 m: unfiltered it reaches 45 m/s before it senses the post.
BLIND = Scenario(name="blind", initial_positions=[[0.0, 0.0]], obstacles=[[40.0, 0.0, 1.0]],
                 sensing_radius=6.0, max_cycles=700)
BUDGET = 0.5 * 15.0 / 0.5  # m/s^2: braking_budget * u_max / m
ROOM = sensing_horizon(6.0, np.array([1.0 + 0.005]), None)  # m, the safety margin included
CAP = float(np.sqrt(2 * BUDGET * sampled_horizon(ROOM, np.array([BUDGET]), BLIND.dt)[0]))


def _full_thrust(observations: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    return {agent: np.array([1.0, 0.0], np.float32) for agent in observations}


def test_the_row_is_the_derivative_of_its_barrier() -> None:
    rng = np.random.default_rng(3)
    v, a_bar, u = rng.normal(scale=5.0, size=(3, 20, 2))
    a_b, horizon, alpha = rng.uniform(2.0, 20.0, 20), 2.5, 2.0
    terms = sensing_speed_rows(v, a_bar, a_b, horizon, alpha)

    def h(velocity: np.ndarray) -> np.ndarray:
        return horizon - np.sum(velocity * velocity, axis=1) / (2 * a_b)

    eps = 1e-6
    dh = (h(v + eps * (a_bar - u)) - h(v - eps * (a_bar - u))) / (2 * eps)
    np.testing.assert_allclose(terms.h, h(v))
    # G u <= rhs is h' + alpha h >= 0 with h' along the applied acceleration a_bar - u
    np.testing.assert_allclose(terms.rhs - np.sum(terms.G * u, axis=1) - alpha * terms.h, dh,
                               rtol=1e-6, atol=1e-6)


def test_the_horizon_is_the_room_the_sensing_radius_leaves() -> None:
    assert sensing_horizon(None, np.array([1.0]), 1.0) is None
    assert sensing_horizon(6.0, np.array([1.0, 1.5]), None) == 4.5
    assert sensing_horizon(6.0, np.zeros(0), 1.0) == 2.5  # a pair: both may close in
    assert sensing_horizon(6.0, np.array([1.0]), 1.0) == 2.5
    with pytest.raises(ConfigError, match="sensing_radius 2 m leaves no room"):
        sensing_horizon(2.0, np.array([2.5]), None)
    # One period's travel at the cap is kept as room: H = H_0 - sqrt(2 a H) T.
    budget, period = np.array([15.0, 60.0]), 0.01
    room = sampled_horizon(4.5, budget, period)
    np.testing.assert_allclose(room, 4.5 - np.sqrt(2 * budget * room) * period)
    assert (room < 4.5).all() and room[1] < room[0]


@pytest.mark.parametrize("mode", MODES)
def test_a_robot_never_outruns_its_sensing(mode: str) -> None:
    speeds = {}
    for row in (True, False):
        env = formation_v0.parallel_env(scenario=BLIND, shield=mode,
                                        shield_config=ShieldConfig(sensing_speed_row=row))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            record = run_episode(env, _full_thrust, seed=0)
        speed = np.linalg.norm(np.diff(record.positions[:, 0], axis=0), axis=1) / BLIND.dt
        gap = np.linalg.norm(record.positions[:, 0] - BLIND.obstacles[0, :2], axis=1) - 1.0
        speeds[row] = speed.max()
        if row:  # capped, it stops in front of the post and stays certified
            assert speed.max() <= CAP + 0.05 and record.contacts.sum() == 0
            assert gap.min() > 0.0 and gap[-1] < 0.5  # it did reach the post
            assert record.certified.all()
        else:  # the gap the row closes: it senses the post too late
            assert record.contacts.sum() > 0
    assert speeds[False] > 3 * CAP


def test_a_robot_faster_than_its_sensing_allows_is_uncertified_and_brakes() -> None:
    P, V = np.zeros((1, 2)), np.array([[1.5 * CAP, 0.0]])
    for mode in MODES:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            out = SafetyShield(BLIND, mode).filter(P, V, np.zeros((1, 2)))
        cert = out.certificates[0]
        assert not cert.certified and cert.failure == "outruns_sensing", mode
        assert "too fast to stop within its sensing radius" in cert.message
        assert out.u_applied[0, 0] < 0.0  # it brakes although it senses nothing
    # The authors' preset has no such row: the same state is certified, unbraked.
    cert = SafetyShield(BLIND, "independent", "authors").filter(P, V, np.zeros((1, 2)))
    assert cert.certificates[0].certified and cert.u_applied[0, 0] == 0.0
