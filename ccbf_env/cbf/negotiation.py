"""The collaborative safety algorithm: agents exchanging requests and adjustments
(docs/math.md §3.3).

Each :class:`NegotiatingAgent` sees only its :class:`LocalProblem` (own state, sensed obstacles
and robots, its neighbours' influence) and the messages delivered to it. A round is

    capability LP -> deficit -> S: send requests -> P: process (accept or compromise)
    -> R: send adjustments -> U: update committed shares and constraint sets,

and the negotiation stops after the first round in which no agent has a deficit (§3.3 step 7),
or at the round cap. Fixes of §8.3 are built in: a point is never applied if it violates the
agent's own first-order rows (P1); the base set is box ∩ own first-order rows (P2, switchable);
both round counters are reported and a singleton responder tests new requests against its point
before re-running the compromise with its earlier commitments hard (P5).

=========  ===============  =========  ====================================================
symbol     code             shape      meaning
=========  ===============  =========  ====================================================
c_bar_i    c_bar            (K_i,)     capability vector B_i u_i* + q_i
c_bar_ij   shares[j]        (K_i,)     share committed by neighbour j (stored at requester i)
delta_i    deficit          (K_i,)     c_bar_i - sum_j c_bar_ij
s_ij       Request.s_ij     (K_i,)     proposed new share; j must keep A_ij u_j + s_ij >= 0
e_ij       Adjustment.e_ij  (K_i,)     unmet part of the request (0 if accepted)
Nc_i       constrained      set        neighbours that adjusted; later requests avoid them
U_bar_j    constraint_rows  -          base set ∩ {A_ij u + c_bar_ij >= 0 for accepted i}
=========  ===============  =========  ====================================================
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from ccbf_env.cbf.config import ShieldConfig
from ccbf_env.cbf.final import ROW_TOL, FinalCommand, satisfies, solve_with_fallback
from ccbf_env.cbf.messages import MessageBus
from ccbf_env.cbf.problems import LocalProblem
from ccbf_env.cbf.qp import (
    QpResult,
    least_violation_lp,
    max_min_lp,
    max_min_lps,
    min_norm_point,
)

FloatArray = NDArray[np.float64]
# A deficit entry below -DEFICIT_TOL * (1 + |c_bar|) triggers a request.
DEFICIT_TOL = 1e-9


@dataclass(frozen=True, slots=True)
class Request:
    """Share proposed by requester i to neighbour j (§3.3 step S)."""

    sender: int
    receiver: int
    s_ij: FloatArray  # (K_i,) proposed committed share
    A_ij: FloatArray  # (K_i, 2) influence of u_j on i's rows


@dataclass(frozen=True, slots=True)
class Adjustment:
    """Responder j's answer to requester i (§3.3 step R)."""

    sender: int
    receiver: int
    e_ij: FloatArray  # (K_i,) unmet part, 0 when the request was accepted in full
    committed: FloatArray  # (K_i,) share j now guarantees: A_ij u_j + committed >= 0


def has_deficit(deficit: FloatArray, c_bar: FloatArray) -> bool:
    """Some entry of ``deficit`` is below ``-DEFICIT_TOL * (1 + max |c_bar|)``: the agent asks
    for help."""
    return not deficit.min() >= -DEFICIT_TOL * (1.0 + np.abs(c_bar).max())


def capability_lp(B: FloatArray, q: FloatArray, G: FloatArray, h: FloatArray, lb: FloatArray,
                  ub: FloatArray, config: ShieldConfig) -> tuple[FloatArray, float] | None:
    """(c_bar, gamma*): the capability B u* + q at the max-min LP's optimum u* over the box and
    the rows (G, h) (§5), q in the LP as ``config.capability_lp`` says; None if the LP found
    no point."""
    q_lp = q if config.capability_lp == "recommended" else np.zeros_like(q)
    return _capability(B, q, *max_min_lp(B, q_lp, G, h, lb, ub, config.solver))


def capability_lps(problems: Sequence[tuple[FloatArray, FloatArray, FloatArray, FloatArray]],
                   lb: FloatArray, ub: FloatArray,
                   config: ShieldConfig) -> list[tuple[FloatArray, float] | None]:
    """:func:`capability_lp` of each problem (B, q, G, h) with the box ``lb[i], ub[i]``
    ((M, 2)), the LPs solved together (:func:`~ccbf_env.cbf.qp.max_min_lps`)."""
    recommended = config.capability_lp == "recommended"
    lps = [(B, q if recommended else np.zeros_like(q), G, h) for B, q, G, h in problems]
    return [_capability(B, q, res, gamma) for (B, q, _, _), (res, gamma)
            in zip(problems, max_min_lps(lps, lb, ub, config.solver), strict=True)]


def _capability(B: FloatArray, q: FloatArray, res: QpResult,
                gamma: float) -> tuple[FloatArray, float] | None:
    if not res.found:
        return None
    assert res.x is not None
    return B @ res.x + q, gamma


@dataclass
class NegotiatingAgent:
    """One robot in the negotiation: its local problem and what it has agreed to."""

    problem: LocalProblem
    config: ShieldConfig
    shares: dict[int, FloatArray] = field(default_factory=dict)
    constrained: set[int] = field(default_factory=set)
    commitments: dict[int, tuple[FloatArray, FloatArray]] = field(default_factory=dict)
    singleton: FloatArray | None = None
    gamma: float | None = None
    c_bar: FloatArray | None = None  # capability at the agent's current point (last round)
    requests_sent: int = 0
    requests_received: int = 0
    compromises: int = 0
    unhelped: bool = False  # had a deficit with no formation neighbour to ask

    # -- the sets ------------------------------------------------------------------------
    def base_rows(self) -> tuple[FloatArray, FloatArray]:
        """U_i^s as rows: the own first-order rows when own_rows_in_base_set (§8.3 P2)."""
        p = self.problem
        if self.config.own_rows_in_base_set:
            return p.own_G, p.own_h
        return np.zeros((0, 2)), np.zeros(0)

    def constraint_rows(
        self, exclude: frozenset[int] = frozenset(),
    ) -> tuple[FloatArray, FloatArray]:
        """U_bar_i^s: base rows plus -A_ki u <= s_ki for every accepted requester k."""
        G, h = self.base_rows()
        extra = [(A, s) for k, (A, s) in self.commitments.items() if k not in exclude]
        if not extra:
            return G, h
        return (np.vstack([G, *(-A for A, _ in extra)]),
                np.concatenate([h, *(s for _, s in extra)]))

    # -- step 1-3: capability, deficit, requests -----------------------------------------
    def capability(self) -> FloatArray | None:
        """c_bar_i = B_i u_i* + q_i from the max-min LP over U_bar_i (§5); None: no deficit."""
        p, cfg = self.problem, self.config
        if p.n_rows == 0:
            return None
        if self.singleton is not None:
            self.c_bar = p.B @ self.singleton + p.q
            self.gamma = float(self.c_bar.min())
            return self.c_bar
        G, h = self.constraint_rows()
        zero = np.zeros(2)
        # Shortcut (§8.8): with the recommended LP, gamma* >= min q when u = 0 is admissible.
        if (cfg.capability_lp == "recommended" and not self.shares and p.q.min() >= 0.0
                and ((p.zero_admissible and not self.commitments)
                     or satisfies(G, h, p.lb, p.ub, zero))):
            self.c_bar = p.q  # at u = 0, which is admissible
            return None
        found = capability_lp(p.B, p.q, G, h, p.lb, p.ub, cfg)
        if found is None:
            # The agent cannot meet its own set: it sends nothing and its final QP falls back.
            return None
        self.c_bar, self.gamma = found
        return self.c_bar

    def make_requests(self, c_bar: FloatArray | None) -> list[Request]:
        """Step S: split a deficit over the unconstrained neighbours by influence weight."""
        p = self.problem
        if c_bar is None:
            return []
        committed = sum(self.shares.values(), np.zeros_like(c_bar))
        deficit = c_bar - committed
        if not has_deficit(deficit, c_bar):
            return []
        if p.neighbors.size == 0:
            self.unhelped = True  # a deficit, and nobody to ask: the rows cannot be certified
            return []
        if self.config.deficit == "negative_part":
            deficit = np.minimum(deficit, 0.0)
        targets = [int(j) for j in p.neighbors if int(j) not in self.constrained]
        if not targets:
            self.constrained.clear()
            targets = [int(j) for j in p.neighbors]
        blocks = {j: p.A_block(j) for j in targets}
        influence = np.array([np.abs(blocks[j]).sum(axis=1) for j in targets])  # (|J|, K_i)
        if self.config.deficit_split == "mean":
            influence = np.repeat(influence.mean(axis=1, keepdims=True), c_bar.size, axis=1)
        total = influence.sum(axis=0)
        # Rows no asked neighbour can influence are split equally (nobody can help there).
        weights = np.where(total > 1e-12, influence / np.where(total > 1e-12, total, 1.0),
                           1.0 / len(targets))
        out = []
        for j, w in zip(targets, weights, strict=True):
            base = self.shares.get(j, np.zeros_like(c_bar))
            out.append(Request(p.agent, j, base + w * deficit, blocks[j]))
        self.requests_sent += len(out)
        return out

    # -- step 4: process -----------------------------------------------------------------
    def process(self, requests: list[Request]) -> list[Adjustment]:
        """Step P: accept the requests jointly if feasible, else one least-violation compromise."""
        p, cfg = self.problem, self.config
        self.requests_received += len(requests)
        senders = frozenset(r.sender for r in requests)
        kept_G, kept_h = self.constraint_rows(exclude=senders)
        if cfg.protect_own_capability and p.n_rows:
            kept_G, kept_h = self._with_own_capability(kept_G, kept_h)
        new_G = np.vstack([-r.A_ij for r in requests])
        new_h = np.concatenate([r.s_ij for r in requests])
        all_G, all_h = np.vstack([kept_G, new_G]), np.concatenate([kept_h, new_h])
        if self.singleton is not None:
            accept = satisfies(new_G, new_h, p.lb, p.ub, self.singleton)
        else:
            accept = min_norm_point(all_G, all_h, p.lb, p.ub, cfg.solver).found
        if accept:
            for r in requests:
                self.commitments[r.sender] = (r.A_ij, r.s_ij)
            return [Adjustment(p.agent, r.sender, np.zeros_like(r.s_ij), r.s_ij)
                    for r in requests]
        u_c = self._compromise(new_G, new_h, kept_G, kept_h)
        self.singleton = u_c
        self.compromises += 1
        out = []
        for r in requests:
            slack = r.A_ij @ u_c + r.s_ij
            unmet = np.maximum(-slack, 0.0)
            committed = r.s_ij + unmet
            self.commitments[r.sender] = (r.A_ij, committed)
            out.append(Adjustment(p.agent, r.sender, unmet, committed))
        return out

    def _with_own_capability(self, G: FloatArray, h: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Add rows B_j u + q_j >= min(c_bar_j, sum_k c_bar_jk) to (G, h): what the responder
        gives its neighbours never takes a row below what it retains, nor below what its own
        current point achieves where it has a deficit itself. Its current point satisfies
        them, so they are dropped only if a solver says otherwise."""
        p = self.problem
        committed = sum(self.shares.values(), np.zeros(p.n_rows))
        floor = committed if self.c_bar is None else np.minimum(self.c_bar, committed)
        G_cap = np.vstack([G, -p.B])
        h_cap = np.concatenate([h, p.q - floor])
        if min_norm_point(G_cap, h_cap, p.lb, p.ub, self.config.solver).found:
            return G_cap, h_cap
        return G, h

    def _compromise(self, new_G: FloatArray, new_h: FloatArray, kept_G: FloatArray,
                    kept_h: FloatArray) -> FloatArray:
        p, solver = self.problem, self.config.solver
        base_G, base_h = self.base_rows()
        for G, h in ((kept_G, kept_h), (base_G, base_h), (np.zeros((0, 2)), np.zeros(0))):
            res, _ = least_violation_lp(-new_G, new_h, G, h, p.lb, p.ub, solver)
            if res.found:
                assert res.x is not None
                return res.x
        return np.clip(np.zeros(2), p.lb, p.ub)

    # -- step 5: receive -----------------------------------------------------------------
    def receive(self, adjustments: list[Adjustment]) -> None:
        """Step R/U at the requester: record committed shares, mark neighbours that adjusted."""
        for adj in adjustments:
            self.shares[adj.sender] = adj.committed
            if adj.e_ij.max() > ROW_TOL:
                self.constrained.add(adj.sender)

    # -- final control -------------------------------------------------------------------
    def final_command(self) -> FinalCommand:
        """Final QP (§6) over U_bar_i ∩ own rows; a singleton is applied only if safe (P1)."""
        p, cfg = self.problem, self.config
        G, h = self.constraint_rows()
        if not cfg.own_rows_in_base_set:
            G, h = np.vstack([p.own_G, G]), np.concatenate([p.own_h, h])
        if cfg.retain_share_row and self.shares:
            committed = sum(self.shares.values())
            G, h = np.vstack([G, -p.B]), np.concatenate([h, p.q - committed])
        # A compromise point is applied only if it keeps the own rows (P1) and every
        # commitment still held; otherwise the final QP and its fallback chain decide.
        if self.singleton is not None and satisfies(G, h, p.lb, p.ub, self.singleton):
            return FinalCommand(self.singleton, True, None)
        # Nothing added to the own rows: the step's exact check of u = 0 stands.
        zero_ok = p.zero_admissible and G.shape[0] == p.own_G.shape[0]
        return solve_with_fallback(G, h, p.own_G, p.own_h, p.lb, p.ub, cfg, zero_ok)


@dataclass
class NegotiationResult:
    """What the rounds produced, before the final QPs.

    ``termination`` is ``"converged"`` (a round ended with no deficit), ``"stalled"`` (a round
    changed no agent's shares, marks, commitments or point while a deficit remained: a
    terminally infeasible fixed point, every later round would repeat it) or ``"round_cap"``.
    """

    agents: list[NegotiatingAgent]
    termination: str
    rounds: int
    rounds_checked: int
    bus: MessageBus

    @property
    def converged(self) -> bool:
        return self.termination == "converged"


def _fingerprint(agents: list[NegotiatingAgent]) -> tuple:
    """Everything a round can change; equal before and after a round means a fixed point."""
    return tuple(
        (tuple((j, v.tobytes()) for j, v in sorted(a.shares.items())),
         tuple(sorted(a.constrained)),
         tuple((k, A.tobytes(), c.tobytes()) for k, (A, c) in sorted(a.commitments.items())),
         None if a.singleton is None else a.singleton.tobytes())
        for a in agents)


def negotiate(problems: list[LocalProblem], config: ShieldConfig,
              rng: np.random.Generator | None = None) -> NegotiationResult:
    """Run Algorithm 1 with SPRU rounds (§3.3) until no deficit remains or the round cap.

    With message faults (``config.message_loss``, ``config.message_delay``, drawn from
    ``rng``), a requester that gets no adjustment for a request within the round treats that
    neighbour as non-compliant: the share is not counted as committed, and the neighbour is
    marked constrained so the next requests go to the others (its deficit stays until someone
    commits). A late adjustment still records what the neighbour committed. Whatever the
    messages, every robot's final QP keeps its own first-order rows.
    """
    agents = [NegotiatingAgent(p, config) for p in problems]
    bus = MessageBus(len(problems), config.message_loss, config.message_delay, rng)
    # Under message faults a round can look idle while messages are in flight: no stall test.
    detect_stall = config.message_loss == 0.0 and config.message_delay == 0
    # Fresh agents: no shares, marks, commitments or point (what _fingerprint gives them).
    state = (((), (), (), None),) * len(agents) if detect_stall else None
    rounds = 0
    for r in range(1, config.max_rounds + 1):
        requests = [req for a in agents for req in a.make_requests(a.capability())]
        if not requests:
            return NegotiationResult(agents, "converged", rounds, r, bus)
        rounds = r
        for req in requests:
            bus.send(req, r)
        for j, inbox in bus.deliver(r, Request).items():
            for adj in agents[j].process(inbox):
                bus.send(adj, r)
        answered = set()
        for i, inbox in bus.deliver(r, Adjustment).items():
            agents[i].receive(inbox)
            answered.update((i, adj.sender) for adj in inbox)
        for req in requests:
            if (req.sender, req.receiver) not in answered:
                agents[req.sender].constrained.add(req.receiver)
        if detect_stall:
            # The state a round ends in is the state the next one starts from.
            after = _fingerprint(agents)
            if after == state:
                return NegotiationResult(agents, "stalled", rounds, r, bus)
            state = after
    return NegotiationResult(agents, "round_cap", rounds, config.max_rounds, bus)
