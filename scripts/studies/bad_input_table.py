"""Try every kind of bad input on the env, the scenarios and the shield; tabulate what each got.

For actions it also checks that the env state is unchanged after a rejected step. Prints a
markdown table (and writes it with ``--out``); the table in docs/robustness.md is its output.

    python scripts/studies/bad_input_table.py --out docs/bad_inputs.md
"""

from __future__ import annotations

import argparse
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np

from ccbf_env import SafetyShield, ShieldConfig, ShieldWarning, formation_v0, make_scenario

GOOD = np.array([0.5, -0.5], dtype=np.float32)


def _action_cases() -> list[tuple[str, Callable[[list[str]], Any]]]:
    def one(value: Any) -> Callable[[list[str]], Any]:
        return lambda agents: {a: (value if a == "agent_1" else GOOD) for a in agents}

    cases = [(f"action {name}", one(v)) for name, v in [
        ("NaN", np.array([np.nan, 0.0])), ("+inf", np.array([np.inf, 0.0])),
        ("-inf", np.array([0.0, -np.inf])), ("shape (3,)", np.zeros(3)),
        ("shape (1,)", np.zeros(1)), ("scalar", 0.5), ("shape (2, 1)", np.zeros((2, 1))),
        ("string", "left"), ("strings of numbers", np.array(["1", "0"])),
        ("complex", np.array([0.5 + 1j, 0.0])), ("None", None), ("object", object()),
        ("out of range (2, -5)", np.array([2.0, -5.0])), ("int dtype", np.array([1, 0])),
        ("Python list", [0.1, 0.2]), ("float16", np.array([0.1, 0.2], dtype=np.float16)),
    ]]
    cases += [
        ("missing agent key", lambda agents: {a: GOOD for a in agents[1:]}),
        ("unknown agent key", lambda agents: {**{a: GOOD for a in agents}, "agent_9": GOOD}),
        ("not a dict", lambda agents: [GOOD for _ in agents]),
        ("empty dict", lambda agents: {}),
    ]
    return cases


def _scenario_cases() -> list[tuple[str, dict[str, Any]]]:
    paper = make_scenario("paper")
    pos = paper.initial_positions
    return [
        ("overlapping starts", {"initial_positions": np.array([pos[0], pos[0] + 0.5, pos[2]])}),
        ("robot inside an obstacle", {"initial_positions": np.array(
            [paper.obstacles[0, :2], pos[1], pos[2]])}),
        ("negative obstacle radius", {"obstacles": np.array([[0.0, 9.0, -1.0]])}),
        ("zero obstacle radius", {"obstacles": np.array([[0.0, 9.0, 0.0]])}),
        ("negative mass", {"mass": -0.5}), ("zero mass", {"mass": 0.0}),
        ("negative alpha1", {"alpha1": -1.0}), ("zero dt", {"dt": 0.0}),
        ("negative spring constant", {"spring_constant": -3.0}),
        ("sensing radius below safety distance", {"sensing_radius": 0.5}),
        ("empty formation", {"initial_positions": np.zeros((0, 2))}),
        ("NaN position", {"initial_positions": np.array([[np.nan, 0.0], pos[1], pos[2]])}),
        ("positions shape (3, 3)", {"initial_positions": np.zeros((3, 3))}),
        ("asymmetric graph", {"graph": np.triu(np.ones((3, 3), dtype=bool))}),
        ("graph with self-loops", {"graph": np.ones((3, 3), dtype=bool)}),
        ("graph with fractional entries", {"graph": 0.5 * (1 - np.eye(3))}),
        ("spring constant as a string (\"3\")", {"spring_constant": "3"}),
        ("a million robots (n_agents 10**6)", {"n_agents": 10**6}),
        ("unknown field", {"gravity": 9.81}),
        ("robot too large for the safety distance", {"robot_radius": 0.6}),
        ("huge command bound (u_max 1e308)", {"u_max": 1e308}),
        ("huge control period (dt 1e308)", {"dt": 1e308}),
        ("tiny mass (1e-300)", {"mass": 1e-300}),
        ("huge spring constant (1e19)", {"spring_constant": 1e19}),
        ("huge rest length (1e308)", {"rest_length": 1e308}),
        ("huge sensing radius (1e308)", {"sensing_radius": 1e308}),
        ("huge physics_substeps (10**19)", {"physics_substeps": 10**19}),
        ("u_max True", {"u_max": True}),
        ("damping_convention an array", {"damping_convention": np.ones(5)}),
        ("disconnected graph (allowed)", {"graph": np.zeros((3, 3), dtype=bool)}),
    ]


def _shield_cases() -> list[tuple[str, Callable[[], Any]]]:
    scen = make_scenario("paper")
    shield = SafetyShield(scen, "collaborative")
    P, V, W = scen.initial_positions, scen.initial_velocities, np.zeros((3, 2))
    return [
        ("unknown shield mode", lambda: SafetyShield(scen, "magic")),
        ("unknown shield option", lambda: ShieldConfig().replace(alpha=1.0)),
        ("bad switch value", lambda: ShieldConfig(box="both")),
        ("negative safety margin", lambda: ShieldConfig(safety_margin=-0.1)),
        ("infinite safety margin", lambda: ShieldConfig(safety_margin=float("inf"))),
        ("huge safety margin (1e308)", lambda: ShieldConfig(safety_margin=1e308)),
        ("huge ADMM round count (10**9)", lambda: ShieldConfig(admm_extra_rounds=10**9)),
        ("message loss 1.0", lambda: ShieldConfig(message_loss=1.0)),
        ("unknown solver", lambda: ShieldConfig(solver="gurobi")),
        ("solver not installed (piqp)", lambda: ShieldConfig(solver="piqp")),
        ("filter: NaN velocity", lambda: shield.filter(P, np.where(V == 0, np.nan, V), W)),
        ("filter: positions shape (2, 2)", lambda: shield.filter(P[:2], V, W)),
        ("filter: inf nominal", lambda: shield.filter(P, V, np.full((3, 2), np.inf))),
        ("filter: coincident robots (allowed)", lambda: shield.filter(
            np.array([P[0], P[1], P[1]]), V, W)),
    ]


def outcome(fn: Callable[[], Any]) -> str:
    try:
        fn()
    except Exception as exc:  # the point is to record whatever comes out
        return f"{type(exc).__name__}: {str(exc).splitlines()[0][:110]}"
    return "accepted"


def table() -> str:
    rows = []
    for name, make_actions in _action_cases():
        env = formation_v0.parallel_env(scenario="paper", shield="collaborative")
        env.reset(seed=0)
        env.step({a: GOOD for a in env.agents})
        before = env.state().copy()
        result = outcome(lambda make_actions=make_actions, env=env:
                         env.step(make_actions(env.agents)))
        if result == "accepted":
            result += " (clipped to [-1, 1])" if "range" in name else ""
        else:
            same = np.array_equal(before, env.state()) and env.agents
            result += "; state unchanged" if same else "; STATE CHANGED"
        rows.append(("env.step", name, result))
    def diverge() -> None:  # within every range, but springs far too stiff for m and dt
        env = formation_v0.parallel_env(scenario="paper", shield="collaborative",
                                        spring_constant=1e5, mass=1e-3)
        env.reset(seed=0)
        for _ in range(50):
            env.step({a: GOOD for a in env.agents})

    rows.append(("env.step", "physics diverges (k = 1e5 N/m, m = 1e-3 kg)", outcome(diverge)))
    for name, override in _scenario_cases():
        rows.append(("make_scenario / parallel_env", name, outcome(
            lambda override=override: formation_v0.parallel_env(scenario="paper", **override))))
    for name, fn in _shield_cases():
        rows.append(("SafetyShield / ShieldConfig", name, outcome(fn)))
    lines = ["| where | bad input | what it got |", "|---|---|---|"]
    lines += [f"| {w} | {n} | {r.replace('|', '/')} |" for w, n, r in rows]
    counts: dict[str, int] = {}
    for w, _, _ in rows:
        counts[w] = counts.get(w, 0) + 1
    lines.append("")
    lines.append("Tried: " + ", ".join(f"{n} at {w}" for w, n in counts.items())
                 + f" ({len(rows)} in all).")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None)
    ap.add_argument("--quick", action="store_true",
                    help="accepted for the tests: the table takes seconds as it is")
    args = ap.parse_args()
    warnings.simplefilter("ignore", ShieldWarning)  # uncertified steps are part of the table
    text = table()
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")


if __name__ == "__main__":
    main()
