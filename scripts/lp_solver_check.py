"""Every LP the shield solves, re-solved three ways: how often each finds the optimum.

The paper demo (1,300 steps, the paper's constant leader pull, reset seed 0) runs once per
shield preset with the collaborative shield; random states (the paper field with random robots,
and ``scattered_state``) are filtered once each. Every capability and compromise LP the shield
poses on the way is recorded and solved again by

- ``daqp LP``: daqp with no Hessian, the path the shield uses (``ccbf_env.cbf.qp``, one LP
  at a time or a batch's together);
- ``daqp P=0``: the same LP handed to daqp as a QP with a zero Hessian (the earlier path);
- ``HiGHS``: ``scipy.optimize.linprog(method="highs")``, the reference.

A path "agrees" on an LP when its status (optimal or not) is HiGHS's and, when optimal, its
optimum is within 1e-7 (1 + |optimum|) of HiGHS's. For the demo runs the script also filters
every visited state again with LPs solved the earlier way and reports on how many states the
commands differ, and by how much. Needs scipy (the dev extra).

    python scripts/lp_solver_check.py [--states 100]
"""

from __future__ import annotations

import argparse
import warnings

import numpy as np
from scipy.optimize import linprog

from ccbf_env import SafetyShield, make_scenario
from ccbf_env.cbf import qp
from ccbf_env.env import FormationEnv
from ccbf_env.errors import ShieldWarning
from ccbf_env.random_states import paper_field_state, scattered_state
from policies import ConstantLeaderPolicy

PRESETS = ("default", "paper_literal")
TOL = 1e-7


def zero_hessian_lp(A, s, G, h, lb, ub, t_max, solver):
    """The earlier path: the epigraph LP passed to daqp as a QP with P = 0."""
    K, n = A.shape
    G_lp = np.zeros((K + G.shape[0], n + 1))
    G_lp[:K, 0], G_lp[:K, 1:], G_lp[K:, 1:] = 1.0, -A, G
    c = np.zeros(n + 1)
    c[0] = -1.0
    res = qp._solve(np.zeros((n + 1, n + 1)), c, G_lp, np.concatenate([s, h]),
                    np.concatenate([[-np.inf], lb]), np.concatenate([[t_max], ub]), "daqp")
    if not res.found:
        return res, float("nan")
    return qp.QpResult("optimal", x=res.x[1:]), float(res.x[0])


def highs_lp(A, s, G, h, lb, ub, t_max):
    """(optimal?, t*) of max t s.t. t <= A u + s, G u <= h, box, t <= t_max, by HiGHS."""
    K, n = A.shape
    c = np.zeros(n + 1)
    c[0] = -1.0
    ref = linprog(c, A_ub=np.block([[np.ones((K, 1)), -A], [np.zeros((G.shape[0], 1)), G]]),
                  b_ub=np.concatenate([s, h]),
                  bounds=[(None, None if np.isinf(t_max) else t_max), *zip(lb, ub, strict=True)],
                  method="highs")
    return ref.status == 0, (-ref.fun if ref.status == 0 else float("nan"))


def zero_hessian_lps(problems, lb, ub, t_max, solver):
    """:func:`zero_hessian_lp` of each problem of a batch (``qp._epigraph_lps``'s form)."""
    return [zero_hessian_lp(*p, lb[i], ub[i], t_max, solver) for i, p in enumerate(problems)]


class Recorder:
    """Wraps ``qp._epigraph_lp`` and ``qp._epigraph_lps`` (every capability and compromise LP
    goes through one of them), recording each LP in the one-problem form."""

    def __init__(self) -> None:
        self.calls: list[tuple] = []
        self.real = qp._epigraph_lp, qp._epigraph_lps

    def __enter__(self) -> Recorder:
        one, many = self.real

        def recording(*args):
            out = one(*args)
            self.calls.append((args, out))
            return out

        def recording_many(problems, lb, ub, t_max, solver):
            out = many(problems, lb, ub, t_max, solver)
            self.calls += [((*p, lb[i], ub[i], t_max, solver), out[i])
                           for i, p in enumerate(problems)]
            return out

        qp._epigraph_lp, qp._epigraph_lps = recording, recording_many
        return self

    def __exit__(self, *_exc) -> None:
        qp._epigraph_lp, qp._epigraph_lps = self.real


def agreement(calls: list[tuple]) -> dict[str, int]:
    counts = {"LPs": len(calls), "HiGHS optimal": 0, "daqp LP agrees": 0, "daqp P=0 agrees": 0,
              "daqp LP no optimum": 0, "daqp P=0 no optimum": 0}
    for args, (res, t) in calls:
        ok, t_ref = highs_lp(*args[:7])
        counts["HiGHS optimal"] += ok
        for name, (r, v) in (("daqp LP", (res, t)), ("daqp P=0", zero_hessian_lp(*args))):
            counts[f"{name} agrees"] += (r.found == ok) and (
                not ok or abs(v - t_ref) <= TOL * (1 + abs(t_ref)))
            counts[f"{name} no optimum"] += ok and not r.found
    return counts


def demo_states(preset: str) -> tuple[list[tuple], list[tuple]]:
    """The demo run's LPs and its visited (P, V, u_nominal) states."""
    env = FormationEnv(scenario="paper", shield="collaborative", shield_config=preset)
    policy = ConstantLeaderPolicy(env.scenario)
    observations, _ = env.reset(seed=0)
    actions = policy(observations)
    u_nominal = np.array([actions[a] for a in env.possible_agents], dtype=np.float64)
    states = []
    with Recorder() as rec:
        while env.agents:
            states.append((env.sim.positions.copy(), env.sim.velocities.copy(),
                           u_nominal * env.scenario.u_max))
            env.step(actions)
    return rec.calls, states


def command_change(preset: str, states: list[tuple]) -> tuple[int, float]:
    """States whose commands change when the LPs are solved the earlier way; largest change."""
    scen = make_scenario("paper")
    now, before = SafetyShield(scen, "collaborative", preset), SafetyShield(scen, "collaborative",
                                                                            preset)
    changed, largest = 0, 0.0
    for P, V, W in states:
        u_now = now.filter(P, V, W).u_applied
        real = qp._epigraph_lp, qp._epigraph_lps
        qp._epigraph_lp, qp._epigraph_lps = zero_hessian_lp, zero_hessian_lps
        try:
            u_before = before.filter(P, V, W).u_applied
        finally:
            qp._epigraph_lp, qp._epigraph_lps = real
        gap = float(np.abs((u_now - u_before) / scen.mass[:, None]).max())
        changed += gap > 1e-9
        largest = max(largest, gap)
    return changed, largest


def random_calls(preset: str, sampler, n_states: int, seed: int) -> list[tuple]:
    rng = np.random.default_rng(seed)
    with Recorder() as rec:
        for _ in range(n_states):
            scen, u_nom = sampler(rng)
            SafetyShield(scen, "collaborative", preset).filter(
                scen.initial_positions, scen.initial_velocities, u_nom)
    return rec.calls


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--states", type=int, default=100, help="random states per sampler")
    args = parser.parse_args()
    warnings.simplefilter("ignore", ShieldWarning)
    header = ["LPs", "HiGHS optimal", "daqp LP agrees", "daqp P=0 agrees", "daqp LP no optimum",
              "daqp P=0 no optimum"]
    print("| preset | states | " + " | ".join(header) + " |")
    print("|" + "---|" * (len(header) + 2))
    changes = {}
    for preset in PRESETS:
        calls, states = demo_states(preset)
        changes[preset] = (len(states), *command_change(preset, states))
        rows = [("paper demo, 1300 steps", calls),
                (f"paper field, {args.states} random",
                 random_calls(preset, paper_field_state, args.states, 0)),
                (f"scattered_state, {args.states} random",
                 random_calls(preset, scattered_state, args.states, 1))]
        for label, rows_calls in rows:
            counts = agreement(rows_calls)
            print(f"| {preset} | {label} | " + " | ".join(str(counts[k]) for k in header) + " |")
    print()
    for preset, (n, changed, largest) in changes.items():
        print(f"{preset} demo: the command changes on {changed} of {n} states "
              f"({100 * changed / n:.1f}%) when the LPs go to daqp with P = 0; largest change "
              f"{largest:.2f} m/s^2")


if __name__ == "__main__":
    main()
