"""The distributed shield: the centralized CBF-QP reached with neighbour messages (docs/math.md §9).

The joint problem of :mod:`ccbf_env.cbf.centralized`,

    min sum_i 1/2 ||u_i||^2   s.t.   u_i in X_i (box and own rows),
                                     c_i(u) = B_i u_i + sum_{j in N_i} A_ij u_j + q_i >= 0,

has a separable objective and rows that couple formation neighbours only, so consensus ADMM
solves it with messages between neighbours. Robot i holds copies y_i = (x_ii, x_ij for j in N_i)
of its own and its neighbours' corrections, scaled duals w_i and the consensus values z it
hears. One round:

1. local QP: y_i = argmin 1/2 ||x_ii||^2 + rho/2 sum_l ||x_il - z_l + w_il||^2 over
   x_ii in X_i, x_ij in X_j (sent once per step) and c_i(y_i) >= eps ||row|| (tightened rows);
2. :class:`CopyUpdate` x_il + w_il to each neighbour l; each owner averages the copies of its
   own correction into z_l and answers with a :class:`ConsensusUpdate`; w_il += x_il - z_l;
3. the allocation safeguard: robot i evaluates its rows at the consensus values,
   m_i = c_i(z), and shares the slack max(m_i, 0) among itself and its neighbours
   (:class:`AllocationRequest`); each robot projects z_i onto X_i and the requests it received
   (a neighbour's request holds at z_j; a robot with m_i < 0 repairs its rows alone). If every
   robot succeeds, the projections satisfy every coupled row exactly (the requests of a row
   sum to c_i(u) >= 0): the round is *accepted*;
4. an :class:`Agreement` to every neighbour: the robots known to have succeeded (and to have
   small residuals) in each round so far. After D exchanges (D the graph's diameter) a robot
   knows whether a round was accepted by everyone in its formation.

Robots stop when a round is known to be accepted and converged everywhere, or at the cap; each
applies the last round it knows to be accepted by all and tells its neighbours which
(:class:`Decision`). A robot is certified only if its neighbours applied the same round. Before
the first round each robot solves its own problem alone (the independent filter's QP) and sends
the result (:class:`OwnOptimum`); if these own optima keep every coupled row, they are the joint
optimum, and D agreement exchanges settle it without a round (the common case). Lost or late
messages are never assumed to have arrived: a missing copy
or consensus value keeps its stale value, and a missing request or agreement means the round is
not confirmed; a delayed message is waited for (each exchange lasts the known delay bound). The
iterates x, w and z warm-start the next control step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ccbf_env.cbf.config import ShieldConfig
from ccbf_env.cbf.final import FinalCommand, own_rows_command, satisfies
from ccbf_env.cbf.messages import MessageBus
from ccbf_env.cbf.problems import LocalProblem, StepProblems
from ccbf_env.cbf.qp import min_norm_point, solve_qp

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


@dataclass(frozen=True, slots=True)
class SetDescription:
    """Robot ``sender``'s feasible set X_j: box ``lb, ub`` and own rows ``G u <= h``."""

    sender: int
    receiver: int
    lb: FloatArray
    ub: FloatArray
    G: FloatArray
    h: FloatArray


@dataclass(frozen=True, slots=True)
class OwnOptimum:
    """The sender's best command on its own: argmin ||u||^2 over its box and own rows."""

    sender: int
    receiver: int
    value: FloatArray


@dataclass(frozen=True, slots=True)
class CopyUpdate:
    """A holder's copy of the receiver's correction plus its scaled dual, x_il + w_il."""

    sender: int
    receiver: int
    value: FloatArray


@dataclass(frozen=True, slots=True)
class ConsensusUpdate:
    """The owner's consensus value z_l of its own correction."""

    sender: int
    receiver: int
    value: FloatArray


@dataclass(frozen=True, slots=True)
class AllocationRequest:
    """Rows ``G u_receiver <= h`` the receiver must keep in ``round`` for the sender's rows."""

    sender: int
    receiver: int
    round: int
    G: FloatArray
    h: FloatArray


@dataclass(frozen=True, slots=True)
class Agreement:
    """Robots the sender knows to have succeeded (``accepted``) and to have small residuals
    (``converged``) in each round: (rounds + 1, N) boolean tables, round 0 being u = 0."""

    sender: int
    receiver: int
    accepted: BoolArray
    converged: BoolArray


@dataclass(frozen=True, slots=True)
class Decision:
    """The round whose command the sender applies (-1: none was accepted)."""

    sender: int
    receiver: int
    round: int


@dataclass
class WarmStart:
    """One robot's ADMM iterates, carried from one control step to the next."""

    x: FloatArray  # (1 + n, 2) own copy, then one per neighbour
    w: FloatArray  # (1 + n, 2) scaled duals
    z: FloatArray  # (1 + n, 2) consensus values heard (own first)
    copies: FloatArray  # (n, 2) last x_li + w_li heard from each neighbour l

    @classmethod
    def zeros(cls, n_neighbors: int) -> WarmStart:
        return cls(np.zeros((1 + n_neighbors, 2)), np.zeros((1 + n_neighbors, 2)),
                   np.zeros((1 + n_neighbors, 2)), np.zeros((n_neighbors, 2)))


class DistributedAgent:
    """One robot of the distributed shield: its local problem, iterates and what it heard."""

    def __init__(self, problem: LocalProblem, config: ShieldConfig, n_agents: int,
                 max_rounds: int, warm: WarmStart) -> None:
        self.problem, self.config = problem, config
        self.i = problem.agent
        self.neighbors = [int(j) for j in problem.neighbors]
        self.slot = {j: k + 1 for k, j in enumerate(self.neighbors)}
        self.x, self.w, self.z = warm.x.copy(), warm.w.copy(), warm.z.copy()
        self.copies = warm.copies.copy()
        self.sets: dict[int, tuple[FloatArray, FloatArray, FloatArray, FloatArray]] = {}
        self.accepted = np.zeros((max_rounds + 1, n_agents), dtype=bool)
        self.converged = np.zeros((max_rounds + 1, n_agents), dtype=bool)
        self.candidates: dict[int, FloatArray] = {}
        self.primal_residual = self.dual_residual = float("nan")
        self.live = np.ones(problem.n_rows + problem.stop_h.size, dtype=bool)
        self.members = np.ones(n_agents, dtype=bool)  # the robots of its connected formation
        self._qp: tuple[FloatArray, ...] | None = None
        self._shares: list[tuple[int, int, FloatArray, FloatArray, BoolArray]] = []
        p = problem
        # Coupled rows over y = (x_ii, x_ij...): c_i(y) = C y + q >= 0: the second-order rows,
        # then the formation stop rows (every robot is a neighbour there: the shield checks).
        n = len(self.neighbors)
        C = [np.hstack([p.B, p.A.reshape(p.n_rows, 2 * n)])] if p.n_rows else []
        q = [p.q]
        if p.stop_h.size:
            C.append(-p.stop_G[:, [self.i, *self.neighbors], :].reshape(p.stop_h.size, -1))
            q.append(p.stop_h)
        self.C = np.vstack(C) if C else np.zeros((0, 2 * (1 + n)))
        self.q = np.concatenate(q)
        self.own_optimum: FloatArray | None = None

    # -- round 0: the robots' own optima ----------------------------------------------
    def solve_alone(self) -> list[OwnOptimum]:
        """u_i^0 = argmin ||u||^2 over X_i, the independent filter's correction, to every
        neighbour (nothing is sent when X_i is empty)."""
        p = self.problem
        zero = np.zeros(2)
        if satisfies(p.own_G, p.own_h, p.lb, p.ub, zero):
            self.own_optimum = zero
        else:
            res = min_norm_point(p.own_G, p.own_h, p.lb, p.ub, self.config.solver)
            self.own_optimum = res.x if res.found else None
        if self.own_optimum is None:
            return []
        return [OwnOptimum(self.i, j, self.own_optimum) for j in self.neighbors]

    def check_alone(self, inbox: list[OwnOptimum]) -> None:
        """Round 0 is accepted here when the own optima of the robot and its neighbours keep
        its coupled rows: then they are the joint optimum (each minimises its own term over a
        superset of the joint feasible set)."""
        heard = {msg.sender: msg.value for msg in inbox}
        ok = self.own_optimum is not None and set(heard) == set(self.neighbors)
        if ok and self.q.size:
            y = np.concatenate([self.own_optimum, *(heard[j] for j in self.neighbors)])
            slack = self.C @ y + self.q
            ok = bool(np.all(slack >= 0.0))  # exactly: a binding row goes to the rounds
        if ok:
            self.candidates[0] = self.own_optimum
            u0 = np.vstack([self.own_optimum, *(heard[j] for j in self.neighbors)])
            # The optimum with slack coupled rows is an ADMM fixed point: x = z = u0, w = 0.
            self.x, self.z, self.w = u0.copy(), u0.copy(), np.zeros_like(u0)
            self.copies = u0[1:].copy()
        self.accepted[0, self.i] = self.converged[0, self.i] = ok

    # -- messages of the step's start --------------------------------------------------
    def describe_set(self) -> list[SetDescription]:
        p = self.problem
        return [SetDescription(self.i, j, p.lb, p.ub, p.own_G, p.own_h) for j in self.neighbors]

    def receive_sets(self, inbox: list[SetDescription]) -> None:
        for msg in inbox:
            self.sets[msg.sender] = (msg.lb, msg.ub, msg.G, msg.h)
            self._qp = None

    # -- agreement ---------------------------------------------------------------------
    def agreement(self) -> list[Agreement]:
        # One snapshot serves every neighbour: receivers only read it.
        accepted, converged = self.accepted.copy(), self.converged.copy()
        return [Agreement(self.i, j, accepted, converged) for j in self.neighbors]

    def receive_agreements(self, inbox: list[Agreement]) -> None:
        for msg in inbox:
            self.accepted |= msg.accepted
            self.converged |= msg.converged

    def settled(self, table: BoolArray, up_to: int) -> BoolArray:
        """Rounds 0..up_to that every robot of the formation is known to have confirmed."""
        return table[:up_to + 1, self.members].all(axis=1)

    # -- one ADMM round ------------------------------------------------------------------
    def local_step(self) -> None:
        """Step 1: the local QP over the copies; on failure the copies stay as they were."""
        if self._qp is None:
            self._qp = self._local_problem()
        P, G, h, lb, ub = self._qp
        c = self.config.admm_rho * (self.w - self.z).ravel()
        free = -c / P.diagonal()  # P is diagonal: the unconstrained minimiser, exact if feasible
        if satisfies(G, h, lb, ub, free):
            self.x = free.reshape(-1, 2)
            return
        res = solve_qp(P, c, G, h, lb, ub, self.config.solver)
        if res.found:
            assert res.x is not None
            self.x = res.x.reshape(-1, 2)

    def _local_problem(self) -> tuple[FloatArray, ...]:
        """Hessian, rows and bounds of the local QP: fixed within a step once the sets are in."""
        p, cfg = self.problem, self.config
        n, rho = len(self.neighbors), cfg.admm_rho
        dim = 2 * (1 + n)
        P = np.full(dim, rho)
        P[:2] += 1.0
        lb, ub = np.full(dim, -np.inf), np.full(dim, np.inf)
        lb[:2], ub[:2] = p.lb, p.ub
        G_blocks: list[FloatArray] = []
        h_blocks: list[FloatArray] = []

        def own_rows(block: int, G: FloatArray, h: FloatArray) -> None:
            if G.shape[0]:
                rows = np.zeros((G.shape[0], dim))
                rows[:, 2 * block: 2 * block + 2] = G
                G_blocks.append(rows)
                h_blocks.append(h)

        own_rows(0, p.own_G, p.own_h)
        for j, (lb_j, ub_j, G_j, h_j) in self.sets.items():
            k = self.slot[j]
            lb[2 * k: 2 * k + 2], ub[2 * k: 2 * k + 2] = lb_j, ub_j
            own_rows(k, G_j, h_j)
        keep = self.live = self._live_rows(lb, ub)
        # Rows that hold anywhere in the boxes need no share (and the projections stay there);
        # a neighbour is asked only for the rows it moves.
        self._shares = []
        for j, k in self.slot.items():
            A_full = self.C[keep, 2 * k: 2 * k + 2]
            moved = np.abs(A_full).sum(axis=1) > 0.0
            self._shares.append((j, k, A_full, A_full[moved], moved))
        if keep.any():
            C = self.C[keep]
            G_blocks.append(-C)
            h_blocks.append(self.q[keep] - cfg.admm_tightening * np.sqrt((C * C).sum(axis=1)))
        G = np.vstack(G_blocks) if G_blocks else np.zeros((0, dim))
        h = np.concatenate(h_blocks) if h_blocks else np.zeros(0)
        return np.diag(P), G, h, lb, ub

    def _live_rows(self, lb: FloatArray, ub: FloatArray) -> BoolArray:
        """Rows that some point of the boxes could violate (the others never bind)."""
        C = self.C
        if not C.shape[0]:
            return np.zeros(0, dtype=bool)
        if not (np.all(np.isfinite(lb)) and np.all(np.isfinite(ub))):
            return np.ones(C.shape[0], dtype=bool)
        lowest = np.minimum(C * lb, C * ub).sum(axis=1) + self.q
        return lowest < self.config.admm_tightening * np.sqrt((C * C).sum(axis=1))

    def copy_updates(self) -> list[CopyUpdate]:
        return [CopyUpdate(self.i, j, self.x[k] + self.w[k]) for j, k in self.slot.items()]

    def consensus(self, inbox: list[CopyUpdate]) -> list[ConsensusUpdate]:
        """Step 2 at the owner: z_i is the mean of every copy of u_i (stale where lost)."""
        for msg in inbox:
            self.copies[self.slot[msg.sender] - 1] = msg.value
        z_prev = self.z[0].copy()
        self.z[0] = (self.x[0] + self.w[0] + self.copies.sum(axis=0)) / (1 + len(self.neighbors))
        self.dual_residual = self.config.admm_rho * float(np.linalg.norm(self.z[0] - z_prev))
        return [ConsensusUpdate(self.i, j, self.z[0].copy()) for j in self.neighbors]

    def dual_step(self, inbox: list[ConsensusUpdate]) -> None:
        """Step 2 at the holder: take the owners' z, then w += x - z."""
        for msg in inbox:
            self.z[self.slot[msg.sender]] = msg.value
        self.primal_residual = float(np.sqrt(((self.x - self.z) ** 2).sum(axis=1)).max())
        self.w += self.x - self.z

    # -- the allocation safeguard -------------------------------------------------------
    def allocation_requests(self, round_: int) -> tuple[list[AllocationRequest],
                                                        tuple[FloatArray, FloatArray]]:
        """Step 3: one request per neighbour, and the robot's own share as rows on u_i."""
        n = len(self.neighbors)
        C, q = self.C[self.live], self.q[self.live]
        # Shares are cut around the consensus values z, which the owner and every holder of a
        # copy agree on (cut around the private copies x, far fewer rounds were accepted).
        z = self.z
        m = C @ z.ravel() + q
        s = np.maximum(m, 0.0) / (1 + n)
        # A_ij u_j >= A_ij z_j - s_i  <=>  -A_ij u_j <= s_i - A_ij z_j
        out = [AllocationRequest(self.i, j, round_, -A, (s - A_full @ z[k])[moved])
               for j, k, A_full, A, moved in self._shares]
        # B_i u_i >= B_i z_i - m_i + n s_i; the shares sum to c_i(u) >= 0.
        B = C[:, :2]
        return out, (-B, m - n * s - B @ z[0])

    def project(self, round_: int, own_G: FloatArray, own_h: FloatArray,
                inbox: list[AllocationRequest]) -> None:
        """Step 3 at every robot: the point of X_i nearest z_i that keeps every request."""
        p, cfg = self.problem, self.config
        heard = {msg.sender for msg in inbox if msg.round == round_}
        G = np.vstack([p.own_G, own_G, *(msg.G for msg in inbox if msg.round == round_)])
        h = np.concatenate([p.own_h, own_h, *(msg.h for msg in inbox if msg.round == round_)])
        target = self.z[0]
        if satisfies(G, h, p.lb, p.ub, target):
            u: FloatArray | None = np.clip(target, p.lb, p.ub)
        else:
            res = solve_qp(np.eye(2), -target, G, h, p.lb, p.ub, cfg.solver)
            u = res.x if res.found else None
        ok = u is not None and heard == set(self.neighbors)
        if u is not None:
            self.candidates[round_] = u
        self.accepted[round_, self.i] = ok
        small = (self.primal_residual <= cfg.admm_tolerance
                 and self.dual_residual <= cfg.admm_tolerance)
        self.converged[round_, self.i] = ok and small

    def warm_start(self) -> WarmStart:
        return WarmStart(self.x.copy(), self.w.copy(), self.z.copy(), self.copies.copy())


@dataclass
class DistributedResult:
    """What one control step of the distributed shield produced, per agent."""

    commands: list[FinalCommand]
    termination: str  # "converged" or "round_cap"
    iterations: int
    primal_residual: list[float]
    dual_residual: list[float]
    bus: MessageBus
    warm: list[WarmStart]


def components(neighbors: list[NDArray[np.int64]]) -> tuple[NDArray[np.int64], int]:
    """Connected-component label of every robot and the largest component's diameter (hops)."""
    n = len(neighbors)
    label = np.full(n, -1, dtype=np.int64)
    diameter = 0
    for start in range(n):
        hops = np.full(n, -1, dtype=np.int64)
        hops[start], frontier = 0, [start]
        while frontier:
            nxt = []
            for a in frontier:
                for b in neighbors[a]:
                    if hops[b] < 0:
                        hops[b] = hops[a] + 1
                        nxt.append(int(b))
            frontier = nxt
        reached = hops >= 0
        if label[start] < 0:
            label[reached] = start
        diameter = max(diameter, int(hops.max()))
    return label, diameter


class _Formation:
    """The robots of one control step and the bus between them: the exchanges of the protocol,
    each robot acting on what was delivered to it only."""

    def __init__(self, step: StepProblems, config: ShieldConfig, warm: list[WarmStart],
                 rng: np.random.Generator | None) -> None:
        problems = step.problems()
        n = len(problems)
        label, self.diameter = components([p.neighbors for p in problems])
        # A round's confirmations travel one hop per agreement exchange: a round is known to
        # the whole formation D exchanges after it, the first of them in the round itself.
        self.lag = max(self.diameter - 1, 0)
        self.config = config
        rounds = config.admm_max_rounds + config.admm_extra_rounds
        self.agents = [DistributedAgent(p, config, n, rounds, warm[p.agent]) for p in problems]
        for a in self.agents:
            a.members = label == label[a.i]
        self.bus = MessageBus(n, config.message_loss, config.message_delay, rng)
        self.active = [True] * n
        self.settled_by = [0] * n  # the last round each robot knows the outcome of everywhere
        self.t = 0  # the bus's exchange counter

    def exchange(self, messages: list, kind: type) -> dict[int, list]:
        # A synchronous exchange waits out the known delay bound: late messages still arrive
        # within their round (lost ones never do).
        for msg in messages:
            self.bus.send(msg, self.t)
        self.t += 1 + self.config.message_delay
        return self.bus.deliver(self.t, kind)

    def running(self) -> list[DistributedAgent]:
        return [a for a in self.agents if self.active[a.i]]

    def agree(self) -> None:
        # Robots that have stopped iterating keep relaying what they know until the step ends.
        inbox = self.exchange([m for a in self.agents for m in a.agreement()], Agreement)
        for a in self.agents:
            a.receive_agreements(inbox.get(a.i, []))

    def round_zero(self) -> None:
        """Do the robots' own optima keep every coupled row? (the common case: then they are
        the joint optimum and no round is needed)"""
        inbox = self.exchange([m for a in self.agents for m in a.solve_alone()], OwnOptimum)
        for a in self.agents:
            a.check_alone(inbox.get(a.i, []))
        for _ in range(self.diameter):
            self.agree()
        self.active = [not a.settled(a.accepted, 0)[0] for a in self.agents]

    def admm_round(self, k: int) -> None:
        """Local QPs, copies, consensus values, duals, then the safeguard's requests and
        projections."""
        for a in self.running():
            a.local_step()
        inbox = self.exchange([m for a in self.running() for m in a.copy_updates()], CopyUpdate)
        replies = [m for a in self.running() for m in a.consensus(inbox.get(a.i, []))]
        inbox = self.exchange(replies, ConsensusUpdate)
        for a in self.running():
            a.dual_step(inbox.get(a.i, []))
        own, requests = {}, []
        for a in self.running():
            sent, own[a.i] = a.allocation_requests(k)
            requests += sent
        inbox = self.exchange(requests, AllocationRequest)
        for a in self.running():
            a.project(k, *own[a.i], inbox.get(a.i, []))

    def iterate(self) -> tuple[int, bool]:
        """Rounds until every robot knows a settled round accepted and converged everywhere;
        after ``admm_max_rounds`` a settled round accepted everywhere is enough; without one,
        up to ``admm_extra_rounds`` more (safety before optimality), then ``lag`` agreements
        settle the last rounds. Returns (rounds run, whether the iteration was cut short)."""
        cap = self.config.admm_max_rounds
        hard = cap + self.config.admm_extra_rounds
        iterations, capped = 0, False
        inbox = self.exchange([m for a in self.running() for m in a.describe_set()],
                              SetDescription)
        for a in self.running():
            a.receive_sets(inbox.get(a.i, []))
        for k in range(1, hard + self.lag + 1):
            if k <= hard:
                iterations = k
                self.admm_round(k)
            self.agree()
            settled = k - self.lag
            for a in self.running():
                # Knowledge accumulates (an agreement carries every round so far).
                accepted = a.settled(a.accepted, settled)
                optimal = (accepted & a.settled(a.converged, settled)).any()
                if optimal or (settled >= cap and accepted.any()):
                    self.active[a.i], self.settled_by[a.i] = False, settled
                    capped |= not optimal
            if not any(self.active):
                return iterations, capped
        for a in self.running():
            self.active[a.i], self.settled_by[a.i] = False, hard
        return iterations, True

    def decide(self) -> tuple[list[int], list[bool]]:
        """Each robot applies the last settled round it knows to be accepted by all and tells
        its neighbours which; it agrees when every neighbour named the same round."""
        chosen = []
        for a in self.agents:
            rounds = [int(r) for r in np.flatnonzero(a.settled(a.accepted, self.settled_by[a.i]))
                      if int(r) in a.candidates]
            chosen.append(max(rounds) if rounds else -1)
        inbox = self.exchange([Decision(a.i, j, chosen[a.i]) for a in self.agents
                               for j in a.neighbors], Decision)
        agrees = [{m.sender for m in inbox.get(a.i, []) if m.round == chosen[a.i]}
                  == set(a.neighbors) for a in self.agents]
        return chosen, agrees


def distributed_commands(step: StepProblems, config: ShieldConfig, warm: list[WarmStart],
                         rng: np.random.Generator | None = None) -> DistributedResult:
    """Run the distributed shield on one step's problems (see the module docstring)."""
    net = _Formation(step, config, warm, rng)
    net.round_zero()
    iterations, capped = net.iterate() if any(net.active) else (0, False)
    chosen, agrees = net.decide()
    commands = []
    for a, r, ok in zip(net.agents, chosen, agrees, strict=True):
        p = a.problem
        if r >= 0:
            commands.append(FinalCommand(a.candidates[r], ok, None,
                                         "" if ok else "a neighbour applied another round"))
        else:
            cmd = own_rows_command(p, config)
            commands.append(FinalCommand(cmd.u, False, cmd.fallback or "drop_second_order",
                                         cmd.solver_message or "no round was accepted"))
    return DistributedResult(commands, "round_cap" if capped else "converged",
                             iterations, [a.primal_residual for a in net.agents],
                             [a.dual_residual for a in net.agents], net.bus,
                             [a.warm_start() for a in net.agents])
