"""What one robot solves at one step: its :class:`LocalProblem` (box, own rows, capability
rows, its neighbours' influence), and :class:`StepProblems`, every robot's problem of one
formation sliced from the stacked rows of :mod:`ccbf_env.cbf.constraints` on demand
(docs/math.md §4.6).

Each :class:`LocalProblem` holds only what agent i senses or hears from its formation
neighbours: its own state, the sensed obstacles and robots, and its neighbours' positions,
velocities and drifts (what the springs and the messages give it). The one exception is the
opt-in formation stop row (``ShieldConfig.formation_stop_row``, docs/math.md §10), which needs
the formation's centre of mass and couples every robot's correction.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from ccbf_env.cbf.barriers import neighbor_effect

if TYPE_CHECKING:
    from ccbf_env.cbf.constraints import ConstraintBuilder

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
    Gb, hb : (Kb, 2), (Kb,) braking rows Gb u <= hb, one per sensed static obstacle, in the
        order of the obstacle rows of G1 (empty unless ``ShieldConfig.braking_rows``).
    Gp, hp : (Kp, 2), (Kp,) this robot's shares of the pair braking rows Gp u <= hp, one per
        sensed robot, in the order of the robot rows of G1 (empty unless
        ``ShieldConfig.pair_braking_rows``; docs/math.md §11).
    Gs, hs : (1, 2), (1,) the robot's sensing speed row Gs u <= hs (empty unless
        ``ShieldConfig.sensing_speed_row`` and a sensing radius; docs/math.md §11.5).
    stop_G, stop_h : (Ks, N, 2), (Ks,) formation stop rows sum_j stop_G[:, j] u_j <= stop_h
        over every robot's correction, one per sensed static obstacle (empty unless
        ``ShieldConfig.formation_stop_row``); only the joint modes can enforce them.
    zero_admissible : u_i^s = 0 keeps the box and the own rows exactly (no tolerance), so any
        tolerant check of u = 0 against them passes too (:class:`StepProblems`' flag).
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
    Gb: FloatArray = field(default_factory=lambda: np.zeros((0, 2)))
    hb: FloatArray = field(default_factory=lambda: np.zeros(0))
    Gp: FloatArray = field(default_factory=lambda: np.zeros((0, 2)))
    hp: FloatArray = field(default_factory=lambda: np.zeros(0))
    Gs: FloatArray = field(default_factory=lambda: np.zeros((0, 2)))
    hs: FloatArray = field(default_factory=lambda: np.zeros(0))
    stop_G: FloatArray = field(default_factory=lambda: np.zeros((0, 0, 2)))
    stop_h: FloatArray = field(default_factory=lambda: np.zeros(0))
    zero_admissible: bool = False
    _A: FloatArray | None = field(default=None, repr=False)
    _own: tuple[FloatArray, FloatArray] | None = field(default=None, repr=False)

    @property
    def n_rows(self) -> int:
        return int(self.h.shape[0])

    @property
    def own_G(self) -> FloatArray:
        """Rows on u_i alone that every mode keeps hard: the first-order rows, the braking
        rows, the shares of the pair braking rows, then the sensing speed row."""
        return self._own_rows()[0]

    @property
    def own_h(self) -> FloatArray:
        """Right-hand side of :attr:`own_G`."""
        return self._own_rows()[1]

    def _own_rows(self) -> tuple[FloatArray, FloatArray]:
        if self._own is None:
            self._own = own_rows(self.G1, self.h1, self.Gb, self.hb, self.Gp, self.hp,
                                 self.Gs, self.hs)
        return self._own

    @property
    def pair_others(self) -> NDArray[np.int64]:
        """(Kp,) the robot of each row of :attr:`Gp` (its sensed robots, in row order)."""
        return -self.labels[self.labels < 0] - 1 if self.hp.size else np.zeros(0, np.int64)

    @property
    def A(self) -> FloatArray:
        """(K, n, 2) acceleration-level neighbour blocks A_ij (§4.3, §4.4), built on demand.

        Spring channel scale * a_ij for every neighbour, plus the exact coefficient of u_k^s on
        the rows where neighbour k is itself the sensed robot.
        """
        if self._A is None:
            A = self._scale * neighbor_effect(self._S, self._d, self._inv_m)
            robot_rows = np.nonzero(self.labels < 0)[0]
            if robot_rows.size and self.neighbors.size:
                others = -self.labels[robot_rows] - 1
                pos = np.searchsorted(self.neighbors, others)
                pos = np.minimum(pos, max(self.neighbors.size - 1, 0))
                hit = (self.neighbors.size > 0) & (self.neighbors[pos] == others)
                A[robot_rows[hit], pos[hit]] += self._exact[robot_rows[hit]]
            self._A = A
        return self._A

    def A_block(self, neighbor: int) -> FloatArray:
        """(K, 2) block A_ij for one neighbour j; KeyError if j is not a neighbour of i."""
        col = int(np.searchsorted(self.neighbors, neighbor))
        if col >= self.neighbors.size or self.neighbors[col] != neighbor:
            raise KeyError(f"agent_{neighbor} is not a formation neighbour of agent_{self.agent}")
        return self.A[:, col, :]


def own_rows(G1: FloatArray, h1: FloatArray, Gb: FloatArray, hb: FloatArray,
             Gp: FloatArray | None = None, hp: FloatArray | None = None,
             Gs: FloatArray | None = None,
             hs: FloatArray | None = None) -> tuple[FloatArray, FloatArray]:
    """The rows every mode keeps hard on one robot: first-order rows, braking rows, its
    shares of the pair braking rows, then its sensing speed row."""
    extra = [(G, h) for G, h in ((Gb, hb), (Gp, hp), (Gs, hs)) if h is not None and h.size]
    if not extra:
        return G1, h1
    return (np.vstack([G1, *(G for G, _ in extra)]),
            np.concatenate([h1, *(h for _, h in extra)]))


class StepProblems:
    """Every agent's rows at one step, stored as owner-sorted arrays.

    ``problem(i)`` slices agent i's :class:`LocalProblem` on demand; the per-agent flags let the
    shield skip agents that need no solver call.

    Attributes
    ----------
    zero_admissible : (N,) u_i^s = 0 satisfies the box, every own row (first-order and braking)
        and, when built, the agent's formation stop rows at u = 0.
    q_nonnegative : (N,) every capability row has q >= 0 (so gamma* >= 0 at u = 0).
    min_h : (N,) smallest barrier value per agent, ``inf`` without rows.
    n_rows : (N,) rows per agent.
    """

    def __init__(self, builder: ConstraintBuilder, bounds: NDArray[np.intp],
                 arrays: dict[str, FloatArray], lb: FloatArray, ub: FloatArray,
                 S_edges: FloatArray, obstacle_bounds: NDArray[np.intp],
                 flags: tuple[NDArray[np.bool_], NDArray[np.bool_], FloatArray]) -> None:
        self._builder = builder
        self._bounds = bounds
        self._obstacle_bounds = obstacle_bounds
        # Each robot's rows are its obstacles, then its robots: the robot rows start here.
        self._pair_bounds = bounds - obstacle_bounds
        self._arrays = arrays
        self._S_edges = S_edges
        self.lb, self.ub = lb, ub
        self.n_rows = np.diff(bounds)
        self.zero_admissible, self.q_nonnegative, self.min_h = flags
        self._cache: dict[int, LocalProblem] = {}

    def __len__(self) -> int:
        return self._bounds.size - 1

    def problem(self, i: int) -> LocalProblem:
        """Agent i's :class:`LocalProblem` (slices, built once)."""
        if i not in self._cache:
            b, a = self._builder, self._arrays
            s = slice(self._bounds[i], self._bounds[i + 1])
            e = slice(b.edge_bounds[i], b.edge_bounds[i + 1])
            o = slice(self._obstacle_bounds[i], self._obstacle_bounds[i + 1])
            extra = {}
            if "hb" in a:
                extra.update(Gb=a["Gb"][o], hb=a["hb"][o])
            if "hp" in a:
                pr = slice(self._pair_bounds[i], self._pair_bounds[i + 1])
                extra.update(Gp=a["Gp"][pr], hp=a["hp"][pr])
            if "hs" in a:
                extra.update(Gs=a["Gs"][i:i + 1], hs=a["hs"][i:i + 1])
            if "stop_h" in a:
                # A row on the mass-weighted mean correction is a row on every u_j, by m_j / M.
                extra.update(stop_G=a["stop_G"][o, None, :] * b.mass_share[None, :, None],
                             stop_h=a["stop_h"][o])
            self._cache[i] = LocalProblem(
                agent=i, lb=self.lb[i], ub=self.ub[i], G1=a["G1"][s], h1=a["h1"][s],
                B=a["B"][s], q=a["q"][s], h=a["h"][s], labels=a["labels"][s],
                neighbors=b.neighbors[i], _d=a["d"][s], _S=self._S_edges[e],
                _inv_m=float(b.inv_m[i]), _scale=b.scale, _exact=a["exact"][s],
                zero_admissible=bool(self.zero_admissible[i]), **extra,
            )
        return self._cache[i]

    def problems(self) -> list[LocalProblem]:
        """All agents' local problems, in agent order."""
        return [self.problem(i) for i in range(len(self))]
