"""QP/LP layer against independent solvers: scipy's linprog, a brute-force grid, quadprog."""

from __future__ import annotations

import daqp
import numpy as np
import pytest
import qpsolvers
from scipy.optimize import linprog

from ccbf_env import SafetyShield
from ccbf_env.cbf import negotiation
from ccbf_env.cbf.constraints import ConstraintBuilder
from ccbf_env.cbf.qp import (
    least_violation_lp,
    max_min_lp,
    max_min_lps,
    min_norm_point,
    min_norm_points,
)
from ccbf_env.random_states import paper_field_state, scattered_state
from ccbf_env.shield import resolve_config

BOX_LB, BOX_UB = np.array([-15.0, -15.0]), np.array([15.0, 15.0])


def random_rows(rng, k):
    return rng.normal(size=(k, 2)) * rng.uniform(1, 50), rng.normal(size=k) * 100


@pytest.mark.parametrize("seed", range(20))
def test_max_min_lp_matches_linprog_and_grid(seed):
    rng = np.random.default_rng(seed)
    B, q = random_rows(rng, int(rng.integers(1, 8)))
    G, h = random_rows(rng, 2)
    h = np.abs(h) + 1.0  # the origin is admissible, so the set is non-empty
    res, gamma = max_min_lp(B, q, G, h, BOX_LB, BOX_UB)
    assert res.found
    # linprog oracle with free bounds on gamma (its default x >= 0 is the authors' bug).
    K = B.shape[0]
    ref = linprog(np.array([-1.0, 0, 0]),
                  A_ub=np.block([[np.ones((K, 1)), -B], [np.zeros((2, 1)), G]]),
                  b_ub=np.concatenate([q, h]),
                  bounds=[(None, None), (-15, 15), (-15, 15)], method="highs")
    assert ref.status == 0
    np.testing.assert_allclose(gamma, -ref.fun, rtol=1e-7, atol=1e-6)
    u = res.x
    np.testing.assert_allclose((B @ u + q).min(), gamma, rtol=1e-7, atol=1e-6)
    # Brute force: no admissible grid point does better than gamma*.
    xs = np.linspace(-15, 15, 121)
    grid = np.stack(np.meshgrid(xs, xs), axis=-1).reshape(-1, 2)
    admissible = np.all(grid @ G.T <= h, axis=1)
    best_grid = (grid[admissible] @ B.T + q).min(axis=1).max()
    assert best_grid <= gamma + 1e-6
    lipschitz = np.abs(B).sum(axis=1).max()
    assert gamma - best_grid <= lipschitz * (xs[1] - xs[0])


def test_paper_literal_lp_is_nonnegative_when_origin_admissible():
    # gamma <= B u alone: u = 0 gives gamma = 0, so gamma* >= 0 (why §5 recommends + q).
    rng = np.random.default_rng(3)
    B, _ = random_rows(rng, 5)
    _, gamma = max_min_lp(B, np.zeros(5), np.zeros((0, 2)), np.zeros(0), BOX_LB, BOX_UB)
    assert gamma >= -1e-9


def test_max_min_lp_reports_infeasible_set():
    G = np.array([[1.0, 0.0], [-1.0, 0.0]])
    h = np.array([-1.0, -1.0])  # u_x <= -1 and u_x >= 1
    res, gamma = max_min_lp(np.eye(2), np.zeros(2), G, h, BOX_LB, BOX_UB)
    assert res.status == "infeasible" and res.x is None and np.isnan(gamma)


@pytest.mark.parametrize("seed", range(20))
def test_min_norm_point_daqp_agrees_with_quadprog(seed):
    rng = np.random.default_rng(100 + seed)
    G, h = random_rows(rng, int(rng.integers(1, 10)))
    x0 = rng.uniform(-10, 10, size=2)
    h = G @ x0 + np.abs(h) * 0.01  # x0 is feasible
    a = min_norm_point(G, h, BOX_LB, BOX_UB, "daqp")
    b = min_norm_point(G, h, BOX_LB, BOX_UB, "quadprog")
    assert a.found and b.found
    np.testing.assert_allclose(a.x, b.x, atol=1e-6)
    assert np.linalg.norm(a.x) <= np.linalg.norm(x0) + 1e-9


@pytest.mark.parametrize("solver", ["daqp", "quadprog"])
def test_min_norm_point_infeasible_is_a_status(solver):
    G = np.array([[1.0, 0.0]])
    res = min_norm_point(G, np.array([-20.0]), BOX_LB, BOX_UB, solver)  # u_x <= -20 outside box
    assert res.status == "infeasible" and not res.found


def test_least_violation_lp_is_equidistant_for_conflicting_rows():
    # u_y >= 0.4 and u_y <= -0.4 cannot both hold: the compromise splits the violation.
    A = np.array([[0.0, 10.0], [0.0, -10.0]])
    s = np.array([-4.0, -4.0])
    res, t = least_violation_lp(A, s, np.zeros((0, 2)), np.zeros(0), BOX_LB, BOX_UB)
    assert res.found
    np.testing.assert_allclose(res.x[1], 0.0, atol=1e-9)
    np.testing.assert_allclose(t, -0.4, atol=1e-9)


@pytest.mark.parametrize("solver", ["daqp", "qpsolvers-daqp"])
def test_backend_exception_becomes_error_status(monkeypatch, solver):
    def broken(*_a, **_k):
        raise RuntimeError("segfault-ish")

    monkeypatch.setattr(qpsolvers, "solve_qp", broken)
    monkeypatch.setattr(daqp, "solve", broken)
    res = min_norm_point(np.array([[1.0, 0.0]]), np.array([-1.0]), BOX_LB, BOX_UB, solver)
    assert res.status == "error" and "segfault-ish" in res.message


@pytest.mark.parametrize("solver", ["daqp", "qpsolvers-daqp"])
def test_backend_garbage_becomes_error_status(monkeypatch, solver):
    def returning(x):
        monkeypatch.setattr(qpsolvers, "solve_qp", lambda *_a, **_k: x)
        monkeypatch.setattr(daqp, "solve", lambda *_a, **_k: (x, 0.0, 1, {}))

    returning(np.array([np.nan, 0.0]))
    res = min_norm_point(np.array([[1.0, 0.0]]), np.array([-1.0]), BOX_LB, BOX_UB, solver)
    assert res.status == "error"
    # A finite point that violates the rows is garbage too.
    returning(np.array([5.0, 0.0]))
    res = min_norm_point(np.array([[1.0, 0.0]]), np.array([-1.0]), BOX_LB, BOX_UB, solver)
    assert res.status == "error"


@pytest.mark.parametrize("seed", range(30))
def test_direct_daqp_path_gives_the_qpsolvers_answers(seed):
    rng = np.random.default_rng(500 + seed)
    G, h = random_rows(rng, int(rng.integers(1, 12)))
    if seed % 3:  # two in three problems feasible, one in three possibly infeasible
        h = G @ rng.uniform(-10, 10, size=2) + np.abs(h) * 0.01
    direct = min_norm_point(G, h, BOX_LB, BOX_UB, "daqp")
    via = min_norm_point(G, h, BOX_LB, BOX_UB, "qpsolvers-daqp")
    assert direct.status == via.status
    if direct.found:
        np.testing.assert_allclose(direct.x, via.x, atol=1e-9)


# -- every LP the shield solves, against HiGHS -------------------------------------------------

def highs_epigraph(A, s, G, h, lb, ub, t_max):
    """HiGHS on max t s.t. t <= A u + s, G u <= h, lb <= u <= ub, t <= t_max: (status, t*)."""
    K, n = A.shape
    A_ub = np.block([[np.ones((K, 1)), -A], [np.zeros((G.shape[0], 1)), G]])
    c = np.zeros(n + 1)
    c[0] = -1.0
    ref = linprog(c, A_ub=A_ub, b_ub=np.concatenate([s, h]),
                  bounds=[(None, None if np.isinf(t_max) else t_max), *zip(lb, ub, strict=True)],
                  method="highs")
    return ref.status, (-ref.fun if ref.status == 0 else np.nan)


def shield_lps(preset, sampler, n_states, seed, monkeypatch, per_state=8):
    """Capability and compromise LPs as the collaborative shield poses them on random states.

    Each state (``sampler(rng)``: scenario at its state, nominal forces) gives every agent's
    capability LP over its box and own rows straight from the row builder, then up to
    ``per_state`` capability and ``per_state`` compromise LPs recorded while the shield
    negotiates (with the commitments and requests of the rounds). Each item is (kind, the
    epigraph form (A, s, G, h, lb, ub, t_max) the LP stands for, the shield's function, its
    arguments).
    """
    config = resolve_config(preset)
    literal = config.capability_lp == "paper_literal"
    recorded = []

    def recording(fn):
        def wrapper(*args):
            recorded.append((fn, args))
            return fn(*args)
        return wrapper

    monkeypatch.setattr(negotiation, "max_min_lp", recording(max_min_lp))
    monkeypatch.setattr(negotiation, "least_violation_lp", recording(least_violation_lp))
    rng = np.random.default_rng(seed)
    lps = []
    for _ in range(n_states):
        scen, u_nom = sampler(rng)
        P, V = scen.initial_positions, scen.initial_velocities
        step = ConstraintBuilder.from_setting(scen, config).build(P, V, u_nom)
        direct = []
        for p in step.problems():
            q = np.zeros_like(p.q) if literal else p.q
            direct.append((max_min_lp, (p.B, q, p.own_G, p.own_h, p.lb, p.ub, config.solver)))
        recorded.clear()
        SafetyShield(scen, "collaborative", config).filter(P, V, u_nom)
        capability = [r for r in recorded if r[0] is max_min_lp][:per_state]
        compromise = [r for r in recorded if r[0] is least_violation_lp][:per_state]
        for fn, args in direct + capability + compromise:
            A, s, G, h, lb, ub = args[:6]
            if fn is max_min_lp:
                lps.append(("capability", (A, s, G, h, lb, ub, np.inf), fn, args))
                continue
            norms = np.linalg.norm(A, axis=1)
            live = norms > 1e-12
            if live.any():  # else no LP is solved (the hard set's QP point)
                lps.append(("compromise", (A[live] / norms[live, None], s[live] / norms[live],
                                           G, h, lb, ub, 0.0), fn, args))
    return lps


@pytest.mark.parametrize("preset", ["default", "authors", "paper_literal"])
def test_every_shield_lp_matches_highs(preset, monkeypatch):
    """Three presets, on scattered states and on the paper field: status and optimum agree
    (the default's braking rows leave fewer robots a capability deficit to negotiate)."""
    lps = (shield_lps(preset, scattered_state, 25, 0, monkeypatch)
           + shield_lps(preset, paper_field_state, 25, 1, monkeypatch))
    kinds = [kind for kind, *_ in lps]
    assert kinds.count("capability") >= 250 and kinds.count("compromise") >= 100
    mismatches = []
    for kind, form, fn, args in lps:
        status, t_ref = highs_epigraph(*form)
        assert status in (0, 2), (kind, status)  # optimal or infeasible: the LPs are bounded
        res, t = fn(*args)
        agree = res.found == (status == 0) and (
            not res.found or abs(t - t_ref) <= 1e-7 * (1.0 + abs(t_ref)))
        if not agree:
            mismatches.append((kind, res.status, res.message, t, status, t_ref))
    assert not mismatches, f"{len(mismatches)} of {len(lps)} LPs disagree with HiGHS: " \
                           f"{mismatches[:3]}"


@pytest.mark.parametrize("solver", ["daqp", "qpsolvers-daqp", "quadprog"])
def test_lps_reach_daqp_without_a_hessian(monkeypatch, solver):
    hessians = []
    real = daqp.solve

    def spy(H, *args, **kwargs):
        hessians.append(H)
        return real(H, *args, **kwargs)

    monkeypatch.setattr(daqp, "solve", spy)
    B = np.array([[1.0, 2.0], [-3.0, 1.0]])
    res, gamma = max_min_lp(B, np.zeros(2), np.zeros((0, 2)), np.zeros(0), BOX_LB, BOX_UB, solver)
    res_lv, _ = least_violation_lp(B, -np.ones(2), np.zeros((0, 2)), np.zeros(0), BOX_LB, BOX_UB,
                                   solver)
    assert res.found and res_lv.found and hessians == [None, None]


def _random_problems(rng, count):
    """Boxes and row blocks of every size from 0 rows up; some feasible, some not."""
    problems, lbs, ubs = [], [], []
    for i in range(count):
        G, h = random_rows(rng, int(rng.integers(0, 9)))
        if i % 3:
            h = G @ rng.uniform(-10, 10, size=2) + np.abs(h) * 0.01
        B, q = random_rows(rng, int(rng.integers(1, 6)))
        centre = rng.uniform(-5, 5, size=2)
        problems.append((B, q, G, h))
        lbs.append(centre - 15.0)
        ubs.append(centre + 15.0)
    return problems, np.array(lbs), np.array(ubs)


def _same(a, b):
    assert (a.status, a.message) == (b.status, b.message)
    assert (a.x is None and b.x is None) or np.array_equal(a.x, b.x)


@pytest.mark.parametrize("solver", ["daqp", "quadprog"])
def test_batched_solves_equal_one_problem_solves(solver):
    rng = np.random.default_rng(11)
    problems, lb, ub = _random_problems(rng, 60)
    qps = min_norm_points([(G, h) for _, _, G, h in problems], lb, ub, solver)
    lps = max_min_lps(problems, lb, ub, solver)
    statuses = set()
    for i, (B, q, G, h) in enumerate(problems):
        _same(qps[i], min_norm_point(G, h, lb[i], ub[i], solver))
        res, gamma = max_min_lp(B, q, G, h, lb[i], ub[i], solver)
        _same(lps[i][0], res)
        assert lps[i][1] == gamma or (np.isnan(gamma) and np.isnan(lps[i][1]))
        statuses.add(res.status)
    assert statuses == {"optimal", "infeasible"}
    assert min_norm_points([], np.zeros((0, 2)), np.zeros((0, 2))) == []


def test_batched_solves_report_backend_faults_as_one_problem_solves(monkeypatch):
    rng = np.random.default_rng(12)
    problems, lb, ub = _random_problems(rng, 12)
    rows = [(G, h) for _, _, G, h in problems]
    real = daqp.solve
    calls = []

    def faulty(*args):
        calls.append(None)
        kind = len(calls) % 4
        if kind == 1:
            raise RuntimeError("segfault-ish")
        x, f, flag, info = real(*args)
        if kind == 2 and flag > 0:
            return np.full_like(x, np.nan), f, flag, info
        if kind == 3 and flag > 0:
            return x + 40.0, f, flag, info  # past the box
        return x, f, flag, info

    monkeypatch.setattr(daqp, "solve", faulty)
    batched = min_norm_points(rows, lb, ub)
    calls.clear()
    single = [min_norm_point(G, h, lb[i], ub[i]) for i, (G, h) in enumerate(rows)]
    for a, b in zip(batched, single, strict=True):
        _same(a, b)
    assert {r.status for r in batched} >= {"error", "optimal"}
    assert any("segfault-ish" in r.message for r in batched)
    assert any("violating" in r.message for r in batched)


def test_daqp_leaves_its_inputs_as_they_were():
    # The batched solves share P, c and one array of bounds between daqp calls.
    rng = np.random.default_rng(13)
    problems, lb, ub = _random_problems(rng, 40)
    active = 0
    for (B, q, G, h), lo, up in zip(problems, lb, ub, strict=True):
        free = np.full(len(q) + len(h), -1e30)
        qp_call = (np.eye(2), np.zeros(2), G, np.concatenate([up, h]),
                   np.concatenate([lo, free[:len(h)]]))
        epigraph = np.vstack([np.column_stack([np.ones(len(q)), -B]),
                              np.column_stack([np.zeros(len(h)), G])])
        lp_call = (None, np.array([-1.0, 0.0, 0.0]), epigraph, np.concatenate([[1e30], up, q, h]),
                   np.concatenate([[-1e30], lo, free]))
        for call in (qp_call, lp_call):
            args = (*call, np.zeros(call[3].size, dtype=np.intc))
            before = [None if a is None else a.copy() for a in args]
            _, _, flag, info = daqp.solve(*args)
            active += flag > 0 and bool((np.asarray(info["lam"]) != 0).any())
            assert all(a is b or np.array_equal(a, b) for a, b in zip(args, before, strict=True))
    assert active > 10


def test_batched_points_are_clipped_into_the_box(monkeypatch):
    # A point past the box by less than the feasibility tolerance is accepted, then clipped.
    monkeypatch.setattr(daqp, "solve", lambda P, c, A, upper, lower, sense:
                        (upper[:2] + 5e-8, 0.0, 1, {}))
    lb, ub = np.array([[-1.0, -2.0], [0.0, 0.0]]), np.array([[1.0, 2.0], [3.0, 4.0]])
    no_rows = (np.zeros((0, 2)), np.zeros(0))
    batched = min_norm_points([no_rows, no_rows], lb, ub)
    for i, res in enumerate(batched):
        _same(res, min_norm_point(*no_rows, lb[i], ub[i]))
        assert res.found and np.array_equal(res.x, ub[i])
