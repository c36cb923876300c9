"""Timing one env case: steps per second, the split of a step and the solver's share (the
primitives of ``ccbf bench``, :mod:`ccbf_app.bench`, which holds the cases, the peers, the
tables and the plots).

A case runs the PettingZoo env with the scenario's nominal leader pull: warm-up steps, then
``repeats`` timed blocks of ``steps`` steps; the median and the spread (min-max over blocks) of
steps/s are reported. The split of a step comes from the env's own ``step_timings``: the
physics, and the shield's call as the shield reports it (``ShieldOutput.timings``: building the
rows, solving (the mode's LPs, QPs and negotiation messages) and the rest); the rest of a step
is observation, reward and infos. Nothing is wrapped or patched. A batched case steps K
formations together through ``gymnasium.make_vec("ccbf_env/CentralFormation-v0",
vectorization_mode="vector_entry_point")`` (``batch`` says how many envs one ``step`` call
advances; agent-steps/s = steps/s x agents x batch).

>>> row = run_case("paper", None, "none", steps=5, repeats=2, warmup=1)
>>> row["n_agents"], row["batch"]
(3, 1)
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from ccbf_env.formation_v0 import parallel_env

# FormationEnv.step_timings entries summed over the timed blocks [s]
TIMED = ("physics", "shield_rows", "shield_solve", "shield_total")

# The split of our PettingZoo rows: blank (None) in every other row
SPLIT = ("physics_us", "shield_us", "shield_rows_us", "shield_solve_us", "shield_other_us",
         "obs_reward_us", "solve_share_of_shield", "shield_over_solve")

BATCH_ENV_ID = "ccbf_env/CentralFormation-v0"
BATCH_MODE = "vector_entry_point"  # gymnasium.make_vec's vectorization_mode for batched cases


def time_blocks(step: Callable[[int], Any], steps: int, repeats: int, warmup: int,
                 after: Callable[[], None] | None = None) -> tuple[list[float], float]:
    """Call ``step(i)`` ``warmup`` times, then ``repeats`` timed blocks of ``steps`` calls
    (``after()`` after each timed call, inside the clock); return each block's calls per second
    and the seconds of all blocks."""
    for i in range(warmup):
        step(i)
    rates = []
    start_total = time.perf_counter()
    for _ in range(repeats):
        start = time.perf_counter()
        for i in range(steps):
            step(i)
            if after is not None:
                after()
        rates.append(steps / (time.perf_counter() - start))
    return rates, time.perf_counter() - start_total


def rate_columns(rates: list[float], total: float, n_steps: int, n_agents: int,
           batch: int) -> dict[str, Any]:
    """The columns every row has: step calls per second (median, min, max), envs per call,
    env-steps/s and agent-steps/s (of the median) and microseconds per call."""
    median = float(np.median(rates))
    return {"n_agents": n_agents, "batch": batch, "steps_per_s_median": median,
            "steps_per_s_min": float(min(rates)), "steps_per_s_max": float(max(rates)),
            "env_steps_per_s": median * batch, "agent_steps_per_s": median * batch * n_agents,
            "step_us": 1e6 * total / n_steps}


def other_row(env: str, scenario: str, shield: str | None, rates: list[float], total: float,
               steps: int, repeats: int, n_agents: int, batch: int) -> dict[str, Any]:
    """A batched or peer row: our split columns blank."""
    return {"env": env, "scenario": scenario, "shield": shield, "n_obstacles": None,
            "sensing_radius": None, **rate_columns(rates, total, steps * repeats, n_agents, batch),
            **dict.fromkeys(SPLIT), "steps": steps, "repeats": repeats}


def _case_env(scenario: str, n_agents: int | None, shield: str) -> Any:
    overrides: dict[str, Any] = {"goal": None}  # never terminate inside a timed block
    if n_agents is not None:
        overrides.update(n_agents=n_agents, seed=0)
    return parallel_env(scenario=scenario, shield=shield, max_cycles=10**9, **overrides)


def run_case(scenario: str, n_agents: int | None, shield: str, steps: int, repeats: int,
             warmup: int) -> dict[str, Any]:
    """Measure one (scenario, N, shield) case; see the module docstring."""
    env = _case_env(scenario, n_agents, shield)
    env.reset(seed=0)
    base = env.unwrapped
    scen = base.scenario
    actions = {a: np.zeros(2, np.float32) for a in env.possible_agents}
    actions["agent_0"] = (scen.leader_command / scen.u_max).astype(np.float32)
    seconds = dict.fromkeys(TIMED, 0.0)

    def add_timings() -> None:
        timings = base.step_timings
        for name in TIMED:
            seconds[name] += timings[name]

    rates, total = time_blocks(lambda _: env.step(actions), steps, repeats, warmup,
                                add_timings)
    n_steps = steps * repeats
    per_step_us = {name: 1e6 * value / n_steps for name, value in seconds.items()}
    shield_us, solve_us = per_step_us["shield_total"], per_step_us["shield_solve"]
    common = rate_columns(rates, total, n_steps, scen.n_agents, 1)
    step_us = common["step_us"]
    return {
        "env": "ccbf", "scenario": scenario, "shield": shield,
        "n_obstacles": scen.n_obstacles, "sensing_radius": scen.sensing_radius, **common,
        "physics_us": per_step_us["physics"], "shield_us": shield_us,
        "shield_rows_us": per_step_us["shield_rows"], "shield_solve_us": solve_us,
        "shield_other_us": max(shield_us - per_step_us["shield_rows"] - solve_us, 0.0),
        "obs_reward_us": max(step_us - shield_us - per_step_us["physics"], 0.0),
        "solve_share_of_shield": solve_us / shield_us if shield_us else 0.0,
        "shield_over_solve": shield_us / solve_us if solve_us else None,
        "steps": steps, "repeats": repeats,
    }


def run_batched_case(scenario: str, shield: str, k: int, steps: int, repeats: int,
                     warmup: int) -> dict[str, Any]:
    """Measure K formations stepped together by ``gymnasium.make_vec`` (``num_envs=K``), the
    leader's nominal pull in every one of them (as :func:`run_case`)."""
    import gymnasium

    from ccbf_env.scenarios import make_scenario

    scen = make_scenario(scenario)
    envs = gymnasium.make_vec(BATCH_ENV_ID, num_envs=k, vectorization_mode=BATCH_MODE,
                              shield=shield, scenario=scenario, goal=None, max_cycles=10**9)
    try:
        envs.reset(seed=0)
        action = np.zeros((k,) + envs.single_action_space.shape, np.float32)
        action[:, :2] = scen.leader_command / scen.u_max
        rates, total = time_blocks(lambda _: envs.step(action), steps, repeats, warmup)
    finally:
        envs.close()
    return other_row("ccbf-vec", scenario, shield, rates, total, steps, repeats,
                      scen.n_agents, k)
