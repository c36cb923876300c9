"""Centralized CBF-QP: one QP over every robot's correction (the reference the paper approximates).

    min sum_i 1/2 ||u_i^s||^2
    s.t. u_i^s in U_i^s (box),  every agent's own rows (first-order, §4.3, §4.4, and braking
         rows when on, docs/math.md §10),
         every pair braking row whole when on, e.(u_i - u_k) <= ... (docs/math.md §11),
         coupled second-order rows B_i u_i^s + q_i + sum_j A_ij u_j^s >= 0 (§4.6),
         formation stop rows over every u_j when on (docs/math.md §10).

If the joint problem is infeasible the second-order rows are dropped (``"drop_second_order"``):
with stop rows the rest is solved jointly, without them (or if that is infeasible too) each
agent solves its own rows alone, and an agent whose own rows are then infeasible gets the
configured final fallback (``"box_only"`` by default).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from ccbf_env.cbf.config import ShieldConfig
from ccbf_env.cbf.final import FinalCommand, own_rows_command
from ccbf_env.cbf.problems import LocalProblem, own_rows
from ccbf_env.cbf.qp import min_norm_point

FloatArray = NDArray[np.float64]


def joint_rows(
    problems: list[LocalProblem], second_order: bool = True,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Stack every agent's rows over x = (u_0^s, ..., u_{N-1}^s): returns G, h, lb, ub.

    Blocks per agent: its own first-order, braking and sensing speed rows, its second-order
    rows (left out with ``second_order=False``) and its formation stop rows; then each robot
    pair's braking row, whole (:func:`pair_rows`).
    """
    n = len(problems)
    blocks_G, blocks_h = [], []
    for p in problems:
        i, K = p.agent, p.n_rows
        own_G, own_h = own_rows(p.G1, p.h1, p.Gb, p.hb, Gs=p.Gs, hs=p.hs)
        if own_G.shape[0]:
            own = np.zeros((own_G.shape[0], 2 * n))
            own[:, 2 * i: 2 * i + 2] = own_G
            blocks_G.append(own)
            blocks_h.append(own_h)
        if second_order and K:
            second = np.zeros((K, 2 * n))
            second[:, 2 * i: 2 * i + 2] = -p.B
            if p.neighbors.size:
                cols = (2 * p.neighbors[:, None] + np.arange(2)).ravel()
                second[:, cols] -= p.A.reshape(K, -1)
            blocks_G.append(second)
            blocks_h.append(p.q)
        if p.stop_h.size:
            blocks_G.append(p.stop_G.reshape(p.stop_h.size, 2 * n))
            blocks_h.append(p.stop_h)
    pair_G, pair_h = pair_rows(problems)
    blocks_G.append(pair_G)
    blocks_h.append(pair_h)
    G = np.vstack(blocks_G) if blocks_G else np.zeros((0, 2 * n))
    h = np.concatenate(blocks_h) if blocks_h else np.zeros(0)
    lb = np.concatenate([p.lb for p in problems])
    ub = np.concatenate([p.ub for p in problems])
    return G, h, lb, ub


def pair_rows(problems: list[LocalProblem]) -> tuple[FloatArray, FloatArray]:
    """Every sensed robot pair's braking row over x, whole: the sum of the two robots' shares
    (docs/math.md §11), e.(u_i - u_k) <= hp_ik + hp_ki; a share whose partner does not sense
    it back stays a row of its robot alone."""
    n = len(problems)
    rows: list[FloatArray] = []
    rhs: list[float] = []
    shares = {(p.agent, int(k)): (p.Gp[r], p.hp[r])
              for p in problems for r, k in enumerate(p.pair_others)}
    for (i, k), (G_i, h_i) in shares.items():
        mirror = shares.get((k, i))
        if mirror is not None and k < i:
            continue  # the pair's row is written once, at its smaller index
        row = np.zeros(2 * n)
        row[2 * i: 2 * i + 2] = G_i
        total = h_i
        if mirror is not None:
            row[2 * k: 2 * k + 2] = mirror[0]
            total = total + mirror[1]
        rows.append(row)
        rhs.append(total)
    if not rows:
        return np.zeros((0, 2 * n)), np.zeros(0)
    return np.vstack(rows), np.asarray(rhs, dtype=np.float64)


def centralized_commands(problems: list[LocalProblem], config: ShieldConfig) -> list[FinalCommand]:
    """Corrections of every agent from the joint QP, with the fallback described above."""
    G, h, lb, ub = joint_rows(problems)
    zero = np.zeros(lb.shape[0])
    if np.all(G @ zero <= h) and np.all(lb <= 0) and np.all(ub >= 0):
        return [FinalCommand(np.zeros(2), True, None) for _ in problems]
    res = min_norm_point(G, h, lb, ub, config.solver)
    if res.found:
        assert res.x is not None
        return [FinalCommand(res.x[2 * p.agent: 2 * p.agent + 2], True, None) for p in problems]
    if any(p.stop_h.size for p in problems):
        # The stop rows couple the agents: keep them, and the own rows, jointly.
        G_own, h_own, _, _ = joint_rows(problems, second_order=False)
        kept = min_norm_point(G_own, h_own, lb, ub, config.solver)
        if kept.found:
            assert kept.x is not None
            return [FinalCommand(kept.x[2 * p.agent: 2 * p.agent + 2], False,
                                 "drop_second_order", res.message) for p in problems]
    out = []
    for p in problems:
        cmd = own_rows_command(p, config)
        fallback = cmd.fallback or "drop_second_order"
        out.append(FinalCommand(cmd.u, False, fallback, res.message))
    return out
