"""Stacking the rows of every agent into its local problem (ccbf-math §4.6).

All (agent, obstacle) and (agent, robot) pairs are built in one vectorised pass, then sliced per
agent. An agent's rows are the static obstacles within its sensing radius followed by the robots
within it; row counts vary with time.

Each :class:`LocalProblem` holds only what agent i senses or hears from its formation
neighbours: its own state, the sensed obstacles and robots, and its neighbours' positions,
velocities and drifts (what the springs and the messages give it).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from ccbf_env.cbf.barriers import Gains, agent_rows, neighbor_effect, obstacle_rows
from ccbf_env.cbf.config import ShieldConfig
from ccbf_env.cbf.model import formation_acceleration, stiffness_blocks
from ccbf_env.scenarios import Scenario

FloatArray = NDArray[np.float64]


@dataclass
class LocalProblem:
    """Agent i's safety data at one step, in correction units u_i^s [m/s^2].

    Attributes
    ----------
    agent : index i.
    lb, ub : (2,) box U_i^s on u_i^s.
    G1, h1 : (K, 2), (K,) first-order rows G1 u <= h1 (sensed obstacles, then robots).
    B, q : (K, 2), (K,) second-order capability rows Phi_i = B u_i + q + sum_j A_ij u_j.
    h : (K,) barrier values.
    labels : (K,) sensed object per row: obstacle index o >= 0, or -(k + 1) for robot k.
    neighbors : (n,) formation neighbours (they exchange messages with i).
    """

    agent: int
    lb: FloatArray
    ub: FloatArray
    G1: FloatArray
    h1: FloatArray
    B: FloatArray
    q: FloatArray
    h: FloatArray
    labels: NDArray[np.int64]
    neighbors: NDArray[np.int64]
    _d: FloatArray = field(repr=False)
    _S: FloatArray = field(repr=False)
    _inv_m: float = field(repr=False)
    _scale: float = field(repr=False)
    _exact: FloatArray = field(repr=False)
    _A: FloatArray | None = field(default=None, repr=False)

    @property
    def n_rows(self) -> int:
        return int(self.h.shape[0])

    @property
    def A(self) -> FloatArray:
        """(K, n, 2) acceleration-level neighbour blocks A_ij (§4.3, §4.4), built on demand.

        Spring channel scale * a_ij for every neighbour, plus the exact coefficient of u_k^s on
        the rows where neighbour k is itself the sensed robot.
        """
        if self._A is None:
            A = self._scale * neighbor_effect(self._S, self._d, self._inv_m)
            robot_rows = np.nonzero(self.labels < 0)[0]
            if robot_rows.size:
                others = -self.labels[robot_rows] - 1
                pos = np.searchsorted(self.neighbors, others)
                pos = np.minimum(pos, max(self.neighbors.size - 1, 0))
                hit = (self.neighbors.size > 0) & (self.neighbors[pos] == others)
                A[robot_rows[hit], pos[hit]] += self._exact[robot_rows[hit]]
            self._A = A
        return self._A

    def A_block(self, neighbor: int) -> FloatArray:
        """(K, 2) block A_ij for one neighbour j."""
        col = int(np.searchsorted(self.neighbors, neighbor))
        return self.A[:, col, :]


def correction_box(u_nominal: FloatArray, a_bar: FloatArray, scenario: Scenario,
                   box: str) -> tuple[FloatArray, FloatArray]:
    """Box on u^s [m/s^2] (ccbf-math §4.7).

    ``"additive"``: |w_i - m_i u_i^s| <= u_max (the authors' code);
    ``"total"``: |m_i (a_bar_i - u_i^s)| <= u_max (the seed's U_i^s).
    """
    m = scenario.mass[:, None]
    centre = u_nominal / m if box == "additive" else a_bar
    half = scenario.u_max / m
    return centre - half, centre + half


def build_local_problems(positions: FloatArray, velocities: FloatArray, u_nominal: FloatArray,
                         scenario: Scenario, config: ShieldConfig) -> list[LocalProblem]:
    """Every agent's :class:`LocalProblem` from the joint state and nominal forces [N]."""
    P, V = positions, velocities
    n = scenario.n_agents
    m = scenario.mass
    inv_m = 1.0 / m
    b_over_m = scenario.agent_damping * inv_m
    K, R = scenario.stiffness, scenario.rest_lengths
    gains = Gains(scenario.alpha0, scenario.alpha1, scenario.alpha2)
    a_f = formation_acceleration(P, V, K, R, scenario.agent_damping, m)
    a_bar = a_f + u_nominal * inv_m[:, None]
    S = stiffness_blocks(P, K, R)
    SV = np.einsum("ijab,ijb->ia", S, V[None, :, :] - V[:, None, :])
    lb, ub = correction_box(u_nominal, a_bar, scenario, config.box)
    scale = scenario.tau if config.neighbor_accel_scaling == "kinematic_tau" else 1.0 / scenario.tau
    margin = config.safety_margin
    radius = scenario.sensing_radius

    obs = scenario.obstacles
    d_obs = P[:, None, :] - obs[None, :, :2]
    if radius is None:
        oi, oo = np.nonzero(np.ones((n, obs.shape[0]), dtype=bool))
    else:
        oi, oo = np.nonzero(np.einsum("ijk,ijk->ij", d_obs, d_obs) <= radius * radius)
    t_obs = obstacle_rows(d_obs[oi, oo], V[oi], a_bar[oi], SV[oi], b_over_m[oi], inv_m[oi],
                          obs[oo, 2] + margin, gains)

    if config.inter_agent_rows and n > 1:
        d_ag = P[:, None, :] - P[None, :, :]
        sensed = ~np.eye(n, dtype=bool)
        if radius is not None:
            sensed &= np.einsum("ijk,ijk->ij", d_ag, d_ag) <= radius * radius
        ai, ak = np.nonzero(sensed)
        # A non-neighbour does not communicate its drift: estimate it by 0 (§4.4).
        a_bar_k = np.where(scenario.graph[ai, ak][:, None], a_bar[ak], 0.0)
        t_ag, exact = agent_rows(d_ag[ai, ak], V[ai], V[ak], a_bar[ai], a_bar_k, SV[ai],
                                 b_over_m[ai], inv_m[ai],
                                 np.full(ai.shape, scenario.agent_safety_distance + margin), gains)
        d_rows = np.concatenate([d_obs[oi, oo], d_ag[ai, ak]])
        owner = np.concatenate([oi, ai])
        labels = np.concatenate([oo, -ak - 1])
        terms = [np.concatenate([getattr(t_obs, f), getattr(t_ag, f)])
                 for f in ("h", "G1", "h1", "B", "q")]
        exact_all = np.concatenate([np.zeros((oi.size, 2)), exact])
    else:
        d_rows, owner, labels = d_obs[oi, oo], oi, oo
        terms = [getattr(t_obs, f) for f in ("h", "G1", "h1", "B", "q")]
        exact_all = np.zeros((oi.size, 2))

    order = np.argsort(owner, kind="stable")  # obstacles first, then robots, per agent
    bounds = np.searchsorted(owner[order], np.arange(n + 1))
    h, G1, h1, B, q = (t[order] for t in terms)
    d_rows, labels, exact_all = d_rows[order], labels[order], exact_all[order]
    problems = []
    for i in range(n):
        s = slice(bounds[i], bounds[i + 1])
        nb = np.nonzero(scenario.graph[i])[0]
        problems.append(LocalProblem(
            agent=i, lb=lb[i], ub=ub[i], G1=G1[s], h1=h1[s], B=B[s], q=q[s], h=h[s],
            labels=labels[s], neighbors=nb, _d=d_rows[s], _S=S[i, nb], _inv_m=float(inv_m[i]),
            _scale=scale, _exact=exact_all[s],
        ))
    return problems
