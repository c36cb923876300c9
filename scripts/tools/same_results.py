"""Do two commits give the same results, bit for bit? The check behind every speed-up that
claims to change no number (docs/performance.md).

    python scripts/tools/same_results.py REV                  # commit REV against the working tree
    python scripts/tools/same_results.py REV --skip rewards   # leave one recorded field out

Each tree records the same rollouts in its own process (REV from a temporary git worktree):
the batched core, 4 formations with start jitter and noisy actions, in every shield mode and
several presets on the paper, tow_limit and random scenarios (positions, velocities, rewards
and every certificate array, each step), and the PettingZoo env (observations, rewards,
flags and infos, each step). Prints one line per case, with the first differing step and
field; exits 1 if any case differs.
"""

from __future__ import annotations

import argparse
import os
import pickle
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
STEPS = 300
CORE_CASES: list[tuple[str, dict[str, Any], str, Any]] = [
    *((scenario, kw, mode, None)
      for scenario, kw in (("paper", {}), ("tow_limit", {}),
                           ("random", {"n_agents": 10, "seed": 0}))
      for mode in ("none", "independent", "collaborative", "centralized", "distributed")),
    ("paper", {}, "collaborative", "paper_literal"),
    ("paper", {}, "collaborative", "input_aware"),
    ("tow_limit", {}, "collaborative", {"message_loss": 0.2, "comm_seed": 3}),
    ("random", {"n_agents": 10, "seed": 0}, "centralized", "negotiation_plus"),
]
ENV_CASES: list[tuple[str, dict[str, Any]]] = [
    ("paper none", {"scenario": "paper", "shield": "none"}),
    ("paper collaborative", {"scenario": "paper", "shield": "collaborative"}),
    ("random N=8, radius 5, collaborative",
     {"scenario": "random", "n_agents": 8, "seed": 2, "shield": "collaborative",
      "sensing_radius": 5.0, "max_cycles": 120}),
]


def _config(spec: Any) -> Any:
    from ccbf_env.cbf.config import ShieldConfig

    return ShieldConfig(**spec) if isinstance(spec, dict) else spec


def record_core(scenario: str, kw: dict[str, Any], mode: str, config: Any,
                n_steps: int) -> list[dict]:
    from ccbf_env.env import make_core

    core = make_core(4, scenario=scenario, shield=mode, shield_config=_config(config),
                     goal=None, max_cycles=10**9, init_noise=0.05, **kw)
    scen = core.scenario
    for k in range(4):
        core.reset(k, seed=k)
    rng = np.random.default_rng(1)
    steps = []
    for _ in range(n_steps // 3 if mode == "distributed" else n_steps):
        actions = np.zeros((4, scen.n_agents, 2))
        actions[:, 0] = scen.leader_command / scen.u_max
        actions += rng.normal(0, 0.3, actions.shape)
        step = core.step(np.clip(actions, -1, 1))
        certificates = step.shield.certificates
        steps.append({"positions": core.positions.copy(), "velocities": core.velocities.copy(),
                      "rewards": step.rewards.copy(),
                      **{f"certificate {name}": np.array(value)
                         for name, value in certificates.arrays.items()},
                      "messages": sorted(certificates.messages_text.items())})
    return steps


def record_env(kwargs: dict[str, Any], n_steps: int) -> list[dict]:
    from ccbf_env.formation_v0 import parallel_env

    env = parallel_env(**kwargs)
    rng = np.random.default_rng(7)
    observations, infos = env.reset(seed=0)
    steps = [{"observations": observations, "infos": infos}]
    for _ in range(n_steps):
        if not env.agents:
            observations, infos = env.reset()
            steps.append({"observations": observations, "infos": infos})
            continue
        actions = {agent: rng.uniform(-1.2, 1.2, 2) for agent in env.agents}
        observations, rewards, terminations, truncations, infos = env.step(actions)
        steps.append({"observations": observations, "rewards": rewards,
                      "terminations": terminations, "truncations": truncations,
                      "infos": infos, "state": env.state()})
    return steps


def record(path: str, n_steps: int) -> None:
    import warnings

    warnings.simplefilter("ignore")
    cases = {f"core {s} {kw or ''} {m} {c or 'default'}": record_core(s, kw, m, c, n_steps)
             for s, kw, m, c in CORE_CASES}
    cases.update({f"env {name}": record_env(kwargs, n_steps) for name, kwargs in ENV_CASES})
    Path(path).write_bytes(pickle.dumps(cases))


def first_difference(a: Any, b: Any, where: str = "") -> str | None:
    """Where ``a`` and ``b`` first differ (types, shapes, values, NaN equal to NaN)."""
    if type(a) is not type(b):
        return f"{where}: {type(a).__name__} vs {type(b).__name__}"
    if isinstance(a, dict):
        if list(a) != list(b):
            return f"{where}: keys {list(a)} vs {list(b)}"
        return next((d for key in a
                     if (d := first_difference(a[key], b[key], f"{where}/{key}"))), None)
    if isinstance(a, (list, tuple)):
        if len(a) != len(b):
            return f"{where}: length {len(a)} vs {len(b)}"
        return next((d for i, (x, y) in enumerate(zip(a, b, strict=True))
                     if (d := first_difference(x, y, f"{where}[{i}]"))), None)
    if isinstance(a, np.ndarray):
        if a.dtype != b.dtype or a.shape != b.shape:
            return f"{where}: {a.dtype}{a.shape} vs {b.dtype}{b.shape}"
        if a.dtype.kind == "f":
            differ = ~((a == b) | (np.isnan(a) & np.isnan(b))) | (np.signbit(a) != np.signbit(b))
        else:
            differ = a != b
        if not differ.any():
            return None
        at = tuple(int(i) for i in np.argwhere(differ)[0])
        return f"{where}{list(at)}: {a[at]!r} vs {b[at]!r}"
    if isinstance(a, float) and a != a and b != b:
        return None
    return None if a == b else f"{where}: {a!r} vs {b!r}"


def _drop(steps: list[dict], skip: set[str]) -> list[dict]:
    return [{key: value for key, value in step.items() if key not in skip} for step in steps]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("rev", nargs="?", help="the commit to compare the working tree with")
    parser.add_argument("--skip", nargs="*", default=[], help="recorded fields to leave out")
    parser.add_argument("--record", help=argparse.SUPPRESS)  # one tree's recording (internal)
    parser.add_argument("--steps", type=int, default=STEPS, help=argparse.SUPPRESS)
    parser.add_argument("--quick", action="store_true",
                        help="the working tree against itself, 6 steps a case: two processes "
                             "give the same results (for the tests)")
    args = parser.parse_args()
    if args.record:
        record(args.record, args.steps)
        return 0
    if args.quick:
        args.rev, args.steps = "the working tree", 6
    elif not args.rev:
        parser.error("give the commit to compare with (e.g. HEAD~1)")
    with tempfile.TemporaryDirectory(prefix="ccbf-same-") as tmp:
        old_tree = ROOT if args.quick else Path(tmp) / "tree"
        if not args.quick:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach",
                            str(old_tree), args.rev], check=True, capture_output=True)
        try:
            recordings = {}
            for name, tree in (("old", old_tree), ("new", ROOT)):
                out = Path(tmp) / f"{name}.pkl"
                subprocess.run([sys.executable, __file__, "--record", str(out), "--steps",
                                str(args.steps)], check=True,
                               env={**os.environ, "PYTHONPATH": str(tree)}, cwd=tree)
                recordings[name] = pickle.loads(out.read_bytes())
        finally:
            if not args.quick:
                subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force",
                                str(old_tree)], check=True, capture_output=True)
    skip, differing = set(args.skip), 0
    for case, old in recordings["old"].items():
        new = recordings["new"].get(case)
        diff = ("missing" if new is None
                else first_difference(_drop(old, skip), _drop(new, skip), "step"))
        differing += diff is not None
        print(f"{'same' if diff is None else 'DIFFERS'}  {case}" + (f"  ({diff})" if diff else ""))
    print(f"{len(recordings['old']) - differing} of {len(recordings['old'])} cases the same, bit "
          f"for bit{' (without ' + ', '.join(sorted(skip)) + ')' if skip else ''}, "
          f"{args.rev} against the working tree")
    return 1 if differing else 0


if __name__ == "__main__":
    raise SystemExit(main())
