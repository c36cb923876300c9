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
from ccbf_env.cbf.model import edge_formation_acceleration, edge_stiffness_blocks, edges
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


class StepProblems:
    """Every agent's rows at one step, stored as owner-sorted arrays.

    ``problem(i)`` slices agent i's :class:`LocalProblem` on demand; the per-agent flags let the
    shield skip agents that need no solver call.

    Attributes
    ----------
    zero_admissible : (N,) u_i^s = 0 satisfies the box and every own first-order row.
    q_nonnegative : (N,) every capability row has q >= 0 (so gamma* >= 0 at u = 0).
    min_h : (N,) smallest barrier value per agent, ``inf`` without rows.
    n_rows : (N,) rows per agent.
    """

    def __init__(self, builder: ConstraintBuilder, bounds: NDArray[np.intp],
                 arrays: dict[str, FloatArray], lb: FloatArray, ub: FloatArray,
                 S_edges: FloatArray) -> None:
        self._builder = builder
        self._bounds = bounds
        self._arrays = arrays
        self._S_edges = S_edges
        self.lb, self.ub = lb, ub
        n = bounds.size - 1
        self.n_rows = np.diff(bounds)
        owner = np.repeat(np.arange(n), self.n_rows)
        box_ok = np.all(lb <= 0.0, axis=1) & np.all(ub >= 0.0, axis=1)
        self.zero_admissible = box_ok & (np.bincount(owner, arrays["h1"] < 0.0, n) == 0)
        self.q_nonnegative = np.bincount(owner, arrays["q"] < 0.0, n) == 0
        self.min_h = np.full(n, np.inf)
        np.minimum.at(self.min_h, owner, arrays["h"])
        self._cache: dict[int, LocalProblem] = {}

    def __len__(self) -> int:
        return self._bounds.size - 1

    def problem(self, i: int) -> LocalProblem:
        """Agent i's :class:`LocalProblem` (slices, built once)."""
        if i not in self._cache:
            b, a = self._builder, self._arrays
            s = slice(self._bounds[i], self._bounds[i + 1])
            e = slice(b.edge_bounds[i], b.edge_bounds[i + 1])
            self._cache[i] = LocalProblem(
                agent=i, lb=self.lb[i], ub=self.ub[i], G1=a["G1"][s], h1=a["h1"][s],
                B=a["B"][s], q=a["q"][s], h=a["h"][s], labels=a["labels"][s],
                neighbors=b.neighbors[i], _d=a["d"][s], _S=self._S_edges[e],
                _inv_m=float(b.inv_m[i]), _scale=b.scale, _exact=a["exact"][s],
            )
        return self._cache[i]

    def problems(self) -> list[LocalProblem]:
        """All agents' local problems, in agent order."""
        return [self.problem(i) for i in range(len(self))]


class ConstraintBuilder:
    """Builds every agent's rows each step; the scenario's fixed structure is prepared once.

    All (agent, obstacle) and (agent, robot) pairs are evaluated in one vectorised pass and
    sorted by agent (obstacles first, then robots). Springs are handled on the edge list, so a
    step costs O(N M + N^2 + E) array work with a sensing radius, without Python loops over
    agents.
    """

    def __init__(self, scenario: Scenario, config: ShieldConfig) -> None:
        self.scenario, self.config = scenario, config
        n = scenario.n_agents
        self.inv_m = 1.0 / scenario.mass
        self.b_over_m = scenario.agent_damping * self.inv_m
        self.ei, self.ej = edges(scenario.stiffness)
        self.k_e = scenario.stiffness[self.ei, self.ej]
        self.R_e = scenario.rest_lengths[self.ei, self.ej]
        self.edge_bounds = np.searchsorted(self.ei, np.arange(n + 1))
        self.neighbors = [self.ej[self.edge_bounds[i]:self.edge_bounds[i + 1]] for i in range(n)]
        self.gains = Gains(scenario.alpha0, scenario.alpha1, scenario.alpha2)
        self.scale = (scenario.tau if config.neighbor_accel_scaling == "kinematic_tau"
                      else 1.0 / scenario.tau)
        obs = scenario.obstacles
        self.obstacle_xy = obs[:, :2]
        self.obstacle_r = obs[:, 2] + config.safety_margin
        self.agent_r = scenario.agent_safety_distance + config.safety_margin
        self.radius_sq = None if scenario.sensing_radius is None else scenario.sensing_radius**2
        if self.radius_sq is None:  # every pair, every step: index once
            self.all_obstacle_pairs = np.nonzero(np.ones((n, obs.shape[0]), dtype=bool))
            self.all_agent_pairs = np.nonzero(~np.eye(n, dtype=bool))
        self.inter_agent = config.inter_agent_rows and n > 1

    def build(self, P: FloatArray, V: FloatArray, u_nominal: FloatArray) -> StepProblems:
        """Rows of every agent at state (P, V) with nominal forces ``u_nominal`` [N]."""
        scen, g = self.scenario, self.gains
        inv_m, b_over_m = self.inv_m, self.b_over_m
        a_bar = (edge_formation_acceleration(P, V, self.ei, self.ej, self.k_e, self.R_e,
                                             scen.agent_damping, scen.mass)
                 + u_nominal * inv_m[:, None])
        S_e = edge_stiffness_blocks(P, self.ei, self.ej, self.k_e, self.R_e)
        dv = V[self.ej] - V[self.ei]
        SV = np.zeros_like(P)
        np.add.at(SV, self.ei, np.einsum("eab,eb->ea", S_e, dv))
        lb, ub = correction_box(u_nominal, a_bar, scen, self.config.box)

        if self.radius_sq is None:
            oi, oo = self.all_obstacle_pairs
            d_obs = P[oi] - self.obstacle_xy[oo]
        else:
            diff = P[:, None, :] - self.obstacle_xy[None, :, :]
            oi, oo = np.nonzero(diff[..., 0] ** 2 + diff[..., 1] ** 2 <= self.radius_sq)
            d_obs = diff[oi, oo]
        t_obs = obstacle_rows(d_obs, V[oi], a_bar[oi], SV[oi], b_over_m[oi], inv_m[oi],
                              self.obstacle_r[oo], g)
        parts = {"h": [t_obs.h], "G1": [t_obs.G1], "h1": [t_obs.h1], "B": [t_obs.B],
                 "q": [t_obs.q], "d": [d_obs], "labels": [oo], "exact": [np.zeros_like(d_obs)]}
        owner = [oi]
        if self.inter_agent:
            if self.radius_sq is None:
                ai, ak = self.all_agent_pairs
                d_ag = P[ai] - P[ak]
            else:
                diff = P[:, None, :] - P[None, :, :]
                sensed = diff[..., 0] ** 2 + diff[..., 1] ** 2 <= self.radius_sq
                np.fill_diagonal(sensed, False)
                ai, ak = np.nonzero(sensed)
                d_ag = diff[ai, ak]
            # A non-neighbour does not communicate its drift: estimate it by 0 (§4.4).
            a_bar_k = np.where(scen.graph[ai, ak][:, None], a_bar[ak], 0.0)
            t_ag, exact = agent_rows(d_ag, V[ai], V[ak], a_bar[ai], a_bar_k, SV[ai],
                                     b_over_m[ai], inv_m[ai], np.full(ai.size, self.agent_r), g)
            for key, value in (("h", t_ag.h), ("G1", t_ag.G1), ("h1", t_ag.h1), ("B", t_ag.B),
                               ("q", t_ag.q), ("d", d_ag), ("labels", -ak - 1),
                               ("exact", exact)):
                parts[key].append(value)
            owner.append(ai)
        owner_all = np.concatenate(owner)
        order = np.argsort(owner_all, kind="stable")  # obstacles first, then robots, per agent
        arrays = {key: np.concatenate(vals)[order] for key, vals in parts.items()}
        bounds = np.searchsorted(owner_all[order], np.arange(scen.n_agents + 1))
        return StepProblems(self, bounds, arrays, lb, ub, S_e)


def build_local_problems(positions: FloatArray, velocities: FloatArray, u_nominal: FloatArray,
                         scenario: Scenario, config: ShieldConfig) -> list[LocalProblem]:
    """Every agent's :class:`LocalProblem` from the joint state and nominal forces [N]."""
    return ConstraintBuilder(scenario, config).build(positions, velocities, u_nominal).problems()
