"""Every LP the shield solves, re-solved by HiGHS: how often daqp finds the optimum.

The paper demo (1,300 steps, the paper's constant leader pull, reset seed 0) runs once per
shield preset with the collaborative shield; random states (the paper field with random robots,
and ``scattered_state``) are filtered once each. Every capability, compromise and
least-violation LP the shield poses on the way (``ccbf_env.cbf.qp.LP_OBSERVERS``: daqp with no
Hessian, one LP at a time or a batch's together) is solved again by HiGHS
(``scipy.optimize.linprog(method="highs")``), the reference. daqp "agrees" on an LP when its
status (optimal or not) is HiGHS's and, when optimal, its optimum is within 1e-7 (1 + |optimum|)
of HiGHS's. Needs scipy (the dev extra).

    python scripts/studies/lp_solver_check.py [--states 100]
"""

from __future__ import annotations

import argparse
import warnings

import numpy as np
from scipy.optimize import linprog

from ccbf_env import SafetyShield
from ccbf_env.cbf import qp
from ccbf_env.env import FormationEnv
from ccbf_env.errors import ShieldWarning
from ccbf_env.random_states import paper_field_state, scattered_state
from policies import ConstantLeaderPolicy

PRESETS = ("default", "paper_literal")
TOL = 1e-7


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


class Recorder:
    """Records every epigraph LP the shield solves (``qp.LP_OBSERVERS``: each capability,
    compromise and least-violation LP, one at a time or from a batch) with its result."""

    def __init__(self) -> None:
        self.calls: list[tuple] = []

    def _observe(self, args: tuple, out: tuple) -> None:
        self.calls.append((args, out))

    def __enter__(self) -> Recorder:
        qp.LP_OBSERVERS.append(self._observe)
        return self

    def __exit__(self, *_exc) -> None:
        qp.LP_OBSERVERS.remove(self._observe)


def agreement(calls: list[tuple]) -> dict[str, int]:
    counts = {"LPs": len(calls), "HiGHS optimal": 0, "daqp LP agrees": 0,
              "daqp LP no optimum": 0}
    for args, (res, t) in calls:
        ok, t_ref = highs_lp(*args[:7])
        counts["HiGHS optimal"] += ok
        counts["daqp LP agrees"] += (res.found == ok) and (
            not ok or abs(t - t_ref) <= TOL * (1 + abs(t_ref)))
        counts["daqp LP no optimum"] += ok and not res.found
    return counts


def demo_calls(preset: str, max_cycles: int | None = None) -> list[tuple]:
    """The LPs of the demo run (the paper's constant leader pull, reset seed 0)."""
    kwargs = {} if max_cycles is None else {"max_cycles": max_cycles}
    env = FormationEnv(scenario="paper", shield="collaborative", shield_config=preset, **kwargs)
    actions = ConstantLeaderPolicy(env.scenario)(env.reset(seed=0)[0])
    with Recorder() as rec:
        while env.agents:
            env.step(actions)
    return rec.calls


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
    parser.add_argument("--quick", action="store_true",
                        help="a few seconds' run of every part, for the tests (not the "
                             "documented numbers)")
    args = parser.parse_args()
    states, steps = (3, 30) if args.quick else (args.states, None)
    warnings.simplefilter("ignore", ShieldWarning)
    header = ["LPs", "HiGHS optimal", "daqp LP agrees", "daqp LP no optimum"]
    print("| preset | states | " + " | ".join(header) + " |")
    print("|" + "---|" * (len(header) + 2))
    for preset in PRESETS:
        rows = [(f"paper demo, {steps or 1300} steps", demo_calls(preset, steps)),
                (f"paper field, {states} random",
                 random_calls(preset, paper_field_state, states, 0)),
                (f"scattered_state, {states} random",
                 random_calls(preset, scattered_state, states, 1))]
        for label, rows_calls in rows:
            counts = agreement(rows_calls)
            print(f"| {preset} | {label} | " + " | ".join(str(counts[k]) for k in header) + " |")


if __name__ == "__main__":
    main()
