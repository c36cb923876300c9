"""The safe-RL cost signal, as Safety-Gymnasium defines one: per robot and control period, 1 when
the robot is unsafe in that period, else 0.

A robot is unsafe in a period when a contact of it began in the period (Pymunk's count,
:attr:`ccbf_env.sim.FormationWorld.contacts_this_step`) or when it ends the period closer to an
obstacle or another robot than their safety distance minus :data:`SAFETY_TOLERANCE` (the
tolerance of every violation the metrics count, docs/metrics.md). Summed over the robots and an
episode it is the episode's ``cost`` (``ccbf_env.metrics.episode_metrics``).

>>> import numpy as np
>>> robot_violations(np.array([[0.0, 0.0], [0.9, 0.0], [5.0, 0.0]]), np.zeros((0, 3)), 1.0)
array([ True,  True, False])
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from ccbf_env.cbf.compiled import compiled
from ccbf_env.cbf.sensing import DENSE_MAX_PAIRS

SAFETY_TOLERANCE = 1e-3  # m: a distance below the safety distance minus this is a violation


def robot_violations(positions: NDArray[np.float64], obstacles: NDArray[np.float64],
                     agent_safety_distance: float,
                     tolerance: float = SAFETY_TOLERANCE) -> NDArray[np.bool_]:
    """(N,) True for every robot of ``positions`` (N, 2) [m] closer than its safety distance
    minus ``tolerance`` to an obstacle of ``obstacles`` (M, 3: x, y, r_io) or another robot
    (``agent_safety_distance``); one k-d tree of the robots finds the pairs within the safety
    distances, whose gaps are then computed exactly."""
    positions = np.asarray(positions, dtype=np.float64)
    unsafe = np.zeros(positions.shape[0], dtype=bool)
    robots = cKDTree(positions)
    pairs = robots.query_pairs(agent_safety_distance, output_type="ndarray")
    gaps = np.linalg.norm(positions[pairs[:, 0]] - positions[pairs[:, 1]], axis=1)
    unsafe[pairs[gaps - agent_safety_distance < -tolerance].ravel()] = True
    if obstacles.shape[0]:
        near = cKDTree(obstacles[:, :2]).sparse_distance_matrix(
            robots, float(obstacles[:, 2].max()), output_type="ndarray")
        o, i = near["i"].astype(np.intp), near["j"].astype(np.intp)
        gaps = np.linalg.norm(positions[i] - obstacles[o, :2], axis=1) - obstacles[o, 2]
        unsafe[i[gaps < -tolerance]] = True
    return unsafe


def step_costs(contacts: NDArray[np.integer], positions: NDArray[np.float64],
               obstacles: NDArray[np.float64], agent_safety_distance: float,
               ) -> NDArray[np.int64]:
    """(..., N) costs of one period: 1 where a robot's contacts that began in it (``contacts``,
    (..., N)) are not zero or it ends the period (``positions``, (..., N, 2)) in violation.

    Small batches (up to ``DENSE_MAX_PAIRS`` robot-object pairs in all) take every distance in
    one compiled pass, larger ones :func:`robot_violations` per formation."""
    positions = np.asarray(positions, dtype=np.float64)
    flat = positions.reshape(-1, *positions.shape[-2:])
    k, n = flat.shape[:2]
    if k * n * (n + obstacles.shape[0]) <= DENSE_MAX_PAIRS:
        unsafe = np.zeros((k, n), dtype=np.bool_)
        _dense_violations(np.ascontiguousarray(flat), np.asarray(obstacles, np.float64),
                          float(agent_safety_distance), SAFETY_TOLERANCE, unsafe)
    else:
        unsafe = np.stack([robot_violations(p, obstacles, agent_safety_distance) for p in flat])
    return (unsafe.reshape(positions.shape[:-1]) | (np.asarray(contacts) > 0)).astype(np.int64)


@compiled
def _dense_violations(positions: NDArray[np.float64], obstacles: NDArray[np.float64],
                      agent_safety_distance: float, tolerance: float,
                      unsafe: NDArray[np.bool_]) -> None:
    # Every robot-robot and robot-obstacle gap of (K, N, 2) positions, as robot_violations
    # takes them: |p_i - p_j| - distance < -tolerance.
    for k in range(positions.shape[0]):
        for i in range(positions.shape[1]):
            px, py = positions[k, i, 0], positions[k, i, 1]
            for j in range(positions.shape[1]):
                if j != i:
                    dx, dy = px - positions[k, j, 0], py - positions[k, j, 1]
                    if np.sqrt(dx * dx + dy * dy) - agent_safety_distance < -tolerance:
                        unsafe[k, i] = True
            for o in range(obstacles.shape[0]):
                dx, dy = px - obstacles[o, 0], py - obstacles[o, 1]
                if np.sqrt(dx * dx + dy * dy) - obstacles[o, 2] < -tolerance:
                    unsafe[k, i] = True
