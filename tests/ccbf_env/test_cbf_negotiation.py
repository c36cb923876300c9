"""SPRU toy cases of docs/math.md §7.4 on hand-built local problems."""

from __future__ import annotations

import numpy as np

from ccbf_env.cbf.config import ShieldConfig
from ccbf_env.cbf.messages import MessageBus
from ccbf_env.cbf.negotiation import Request, negotiate
from ccbf_env.cbf.problems import LocalProblem

BOX = (np.array([-1.0, -1.0]), np.array([1.0, 1.0]))


def toy(agent, neighbors, B=None, q=None, A=None):
    """A local problem with capability rows (B, q), neighbour blocks A and no first-order rows
    that bind (h1 large), so only the negotiation is exercised."""
    B = np.zeros((0, 2)) if B is None else np.asarray(B, float)
    K = B.shape[0]
    q = np.zeros(K) if q is None else np.asarray(q, float)
    nb = np.asarray(neighbors, dtype=np.int64)
    prob = LocalProblem(
        agent=agent, lb=BOX[0].copy(), ub=BOX[1].copy(), G1=np.zeros((K, 2)),
        h1=np.full(K, 1e3), B=B, q=q, h=np.ones(K), labels=np.arange(K, dtype=np.int64),
        neighbors=nb, _d=np.zeros((K, 2)), _S=np.zeros((nb.size, 2, 2)), _inv_m=1.0,
        _scale=1.0, _exact=np.zeros((K, 2)),
    )
    prob._A = np.zeros((K, nb.size, 2)) if A is None else np.asarray(A, float)
    return prob


def test_no_deficit_sends_nothing_and_counts_one_checked_round():
    probs = [toy(0, [1], B=[[1.0, 0.0]], q=[5.0], A=[[[0.0, 1.0]]]), toy(1, [0])]
    res = negotiate(probs, ShieldConfig())
    assert res.converged and res.rounds == 0 and res.rounds_checked == 1 and res.bus.total == 0


def test_feasible_request_is_accepted_and_closes_the_deficit():
    # Agent 0 alone reaches gamma* = 1 - 5 = -4; agent 1 can raise the row by 10 u_1y.
    probs = [toy(0, [1], B=[[1.0, 0.0]], q=[-5.0], A=[[[0.0, 10.0]]]), toy(1, [0])]
    res = negotiate(probs, ShieldConfig())
    a0, a1 = res.agents
    assert res.converged and res.rounds == 1 and res.rounds_checked == 2  # §8.3 P5
    assert a0.gamma is not None and np.isclose(a0.gamma, -4.0)
    np.testing.assert_allclose(a0.shares[1], [-4.0])  # the whole deficit committed by j
    assert a1.commitments.keys() == {0} and a1.singleton is None
    assert a0.requests_sent == 1 and a1.requests_received == 1 and a1.compromises == 0
    # Deficit next round: c_bar - sum_j c_bar_ij = -4 - (-4) = 0.
    c_bar = a0.capability()
    np.testing.assert_allclose(c_bar - a0.shares[1], [0.0], atol=1e-9)
    # Agent 1's final QP honours the commitment: 10 u_y - 4 >= 0 at minimal norm.
    cmd = a1.final_command()
    assert cmd.feasible and cmd.fallback is None
    np.testing.assert_allclose(cmd.u, [0.0, 0.4], atol=1e-7)
    # Phi_0 >= 0 holds at agent 0's capability point u_0* = (1, .) ...
    np.testing.assert_allclose(c_bar + probs[0].A[:, 0] @ cmd.u, [0.0], atol=1e-7)
    # ... but its minimal-norm QP picks u_0 = 0, where Phi_0 = -1 (§3.3: default off) ...
    u0 = a0.final_command().u
    np.testing.assert_allclose(probs[0].B @ u0 + probs[0].q + probs[0].A[:, 0] @ cmd.u, [-1.0],
                               atol=1e-7)


def test_retained_share_row_certifies_phi_at_the_applied_commands():
    probs = [toy(0, [1], B=[[1.0, 0.0]], q=[-5.0], A=[[[0.0, 10.0]]]), toy(1, [0])]
    res = negotiate(probs, ShieldConfig(retain_share_row=True))
    u0, u1 = (a.final_command().u for a in res.agents)
    assert (probs[0].B @ u0 + probs[0].q + probs[0].A[:, 0] @ u1)[0] >= -1e-7


def test_conflicting_requests_give_adjustment_and_mark_constrained():
    # Agents 0 and 2 pull agent 1's u_y in opposite directions, beyond what it can give both.
    probs = [
        toy(0, [1], B=[[1.0, 0.0]], q=[-5.0], A=[[[0.0, 10.0]]]),
        toy(1, [0, 2]),
        toy(2, [1], B=[[1.0, 0.0]], q=[-5.0], A=[[[0.0, -10.0]]]),
    ]
    res = negotiate(probs, ShieldConfig(max_rounds=5))
    a0, a1, a2 = res.agents
    assert a1.compromises >= 1 and a1.singleton is not None
    np.testing.assert_allclose(a1.singleton[1], 0.0, atol=1e-9)  # equidistant compromise
    # Round 2 repeats round 1 exactly (same requests, same compromise): a terminally
    # infeasible fixed point, reported as "stalled" well before the cap.
    assert res.termination == "stalled" and not res.converged
    assert res.rounds == res.rounds_checked == 2


def test_adjustment_marks_requester_constrained_in_first_round():
    probs = [
        toy(0, [1], B=[[1.0, 0.0]], q=[-5.0], A=[[[0.0, 10.0]]]),
        toy(1, [0, 2]),
        toy(2, [1], B=[[1.0, 0.0]], q=[-5.0], A=[[[0.0, -10.0]]]),
    ]
    res = negotiate(probs, ShieldConfig(max_rounds=1))
    a0, a1, a2 = res.agents
    assert 1 in a0.constrained and 1 in a2.constrained
    # The committed share is what the compromise point delivers: A u_c + committed = 0 here.
    np.testing.assert_allclose(a0.shares[1], [0.0], atol=1e-9)


def test_requests_split_by_influence_weight():
    # Neighbour 1 has 3x the influence of neighbour 2: it is asked for 3/4 of the deficit.
    probs = [toy(0, [1, 2], B=[[1.0, 0.0]], q=[-5.0], A=[[[0.0, 30.0], [0.0, 10.0]]]),
             toy(1, [0]), toy(2, [0])]
    res = negotiate(probs, ShieldConfig())
    a0 = res.agents[0]
    assert res.converged
    np.testing.assert_allclose(a0.shares[1], [-3.0])
    np.testing.assert_allclose(a0.shares[2], [-1.0])


def test_negative_part_deficit_never_spends_slack():
    # Row 0 has a deficit, row 1 slack; "negative_part" asks only for row 0.
    A = [[[0.0, 10.0]], [[0.0, 10.0]]]
    probs = [toy(0, [1], B=[[1.0, 0.0], [0.0, 0.0]], q=[-5.0, 3.0], A=A), toy(1, [0])]
    whole = negotiate(probs, ShieldConfig()).agents[0].shares[1]
    probs = [toy(0, [1], B=[[1.0, 0.0], [0.0, 0.0]], q=[-5.0, 3.0], A=A), toy(1, [0])]
    neg = negotiate(probs, ShieldConfig(deficit="negative_part")).agents[0].shares[1]
    np.testing.assert_allclose(whole, [-4.0, 3.0])
    np.testing.assert_allclose(neg, [-4.0, 0.0])


def test_message_bus_counts_and_delivers():
    bus = MessageBus(3)
    bus.send(Request(0, 1, np.zeros(1), np.zeros((1, 2))))
    bus.send(Request(2, 1, np.zeros(1), np.zeros((1, 2))))
    inbox = bus.deliver()
    assert list(inbox) == [1] and len(inbox[1]) == 2
    assert bus.total == 2 and bus.received.tolist() == [0, 2, 0]
    assert bus.deliver() == {}


def test_lost_messages_leave_the_deficit_open_and_mark_the_neighbour():
    # Nearly every message is lost: the responder never commits, the requester never counts.
    probs = [toy(0, [1], B=[[1.0, 0.0]], q=[-5.0], A=[[[0.0, 10.0]]]), toy(1, [0])]
    cfg = ShieldConfig(message_loss=0.999999, max_rounds=4)
    res = negotiate(probs, cfg, np.random.default_rng(0))
    a0, a1 = res.agents
    assert res.termination == "round_cap" and res.rounds == 4
    assert res.bus.lost[0] == 4 and res.bus.received.sum() == 0
    assert a1.commitments == {} and a0.shares == {}
    assert 1 in a0.constrained  # treated as non-compliant
    # Whatever was lost, the responder's final command is its own safe minimum.
    np.testing.assert_allclose(a1.final_command().u, [0.0, 0.0])


def test_delayed_messages_still_close_the_deficit():
    probs = [toy(0, [1], B=[[1.0, 0.0]], q=[-5.0], A=[[[0.0, 10.0]]]), toy(1, [0])]
    res = negotiate(probs, ShieldConfig(message_delay=1), np.random.default_rng(0))
    a0, a1 = res.agents
    assert res.converged and res.rounds > 1  # answers arrive a round late
    np.testing.assert_allclose(a0.shares[1], [-4.0])
    assert a1.final_command().u[1] >= 0.4 - 1e-9


def test_message_faults_are_reproducible_from_the_seed():
    def run(seed):
        probs = [toy(0, [1, 2], B=[[1.0, 0.0]], q=[-5.0], A=[[[0.0, 10.0], [0.0, 5.0]]]),
                 toy(1, [0]), toy(2, [0])]
        res = negotiate(probs, ShieldConfig(message_loss=0.5), np.random.default_rng(seed))
        return res.bus.lost.tolist(), res.rounds, {k: v.tolist() for k, v in
                                                   res.agents[0].shares.items()}

    assert run(3) == run(3)
    assert len({str(run(s)) for s in range(8)}) > 1


def test_protected_responder_does_not_give_away_its_own_capability():
    # Responder 1 has a row of its own (B_1 = [0, 1], q_1 = 0.2): u_1y >= -0.2 keeps it safe.
    # Requester 0 asks for u_1y <= -0.4; unprotected, 1 accepts and opens a deficit of its own,
    # so it becomes a requester in turn.
    probs = [toy(0, [1], B=[[1.0, 0.0]], q=[-5.0], A=[[[0.0, -10.0]]]),
             toy(1, [0], B=[[0.0, 1.0]], q=[0.2], A=[[[0.0, 0.0]]])]
    plain = negotiate(probs, ShieldConfig(max_rounds=2)).agents[1]
    assert 0 in plain.commitments and plain.gamma is not None and plain.gamma < 0
    assert plain.requests_sent >= 1
    probs = [toy(0, [1], B=[[1.0, 0.0]], q=[-5.0], A=[[[0.0, -10.0]]]),
             toy(1, [0], B=[[0.0, 1.0]], q=[0.2], A=[[[0.0, 0.0]]])]
    kept = negotiate(probs, ShieldConfig(max_rounds=2, protect_own_capability=True)).agents[1]
    assert kept.singleton is not None
    assert kept.problem.B[0] @ kept.singleton + 0.2 >= -1e-9  # its own row stays >= 0
    np.testing.assert_allclose(kept.singleton[1], -0.2, atol=1e-7)  # as far as it can go


def test_per_row_split_asks_each_neighbour_only_for_rows_it_can_change():
    # Neighbour 1 influences only row 0, neighbour 2 only row 1.
    A = [[[0.0, 10.0], [0.0, 0.0]], [[0.0, 0.0], [0.0, 10.0]]]
    probs = [toy(0, [1, 2], B=[[1.0, 0.0], [1.0, 0.0]], q=[-5.0, -5.0], A=A),
             toy(1, [0]), toy(2, [0])]
    res = negotiate(probs, ShieldConfig(deficit_split="per_row"))
    assert res.converged and res.rounds == 1
    np.testing.assert_allclose(res.agents[0].shares[1], [-4.0, 0.0])
    np.testing.assert_allclose(res.agents[0].shares[2], [0.0, -4.0])
    # The authors' mean weights split both rows in half: neither neighbour can meet its share.
    probs = [toy(0, [1, 2], B=[[1.0, 0.0], [1.0, 0.0]], q=[-5.0, -5.0], A=A),
             toy(1, [0]), toy(2, [0])]
    assert not negotiate(probs, ShieldConfig()).converged


def test_singleton_breaking_a_commitment_is_not_applied():
    # Review finding: a compromise point must also keep the commitments still held.
    agent = negotiate([toy(1, [0])], ShieldConfig()).agents[0]
    agent.commitments = {0: (np.array([[0.0, 10.0]]), np.array([-4.0]))}  # 10 u_y - 4 >= 0
    agent.singleton = np.zeros(2)
    cmd = agent.final_command()
    assert cmd.feasible and cmd.fallback is None
    np.testing.assert_allclose(cmd.u, [0.0, 0.4], atol=1e-7)
