"""Predefined ``ccbf eval`` suites: which scenarios, shields and policies run together.

A suite is a list of blocks; each block is the cross product of its scenario, shield and policy
specs (the syntax of :mod:`evaluation.evaluate`), and every combination runs ``seeds`` seeds.

``full`` = ``main`` + ``tau-sweep``, sized to stay under 15 minutes on 2 cores with
``--workers 2`` (measured: 4 min 44 s on 2 idle cores, 10-18 min on the same machine shared with
other jobs): episodes are capped by the scenarios' ``max_cycles`` (2000 steps = 20 s for the
fields, 800 = 8 s for the stress scenarios), leader-only policies are left out where they cannot
move the formation (20 robots), and the random policy runs on three scenarios only.
"""

from __future__ import annotations

from dataclasses import dataclass

MODES = "none,independent,centralized,collaborative,distributed"
TAUS = (0.01, 0.02, 0.05, 0.1, 0.2, 0.5)  # s, the look-ahead sweep (docs/math.md §8.5)
INVERSE_TAU = "neighbor_accel_scaling=paper_inverse_tau"  # the paper's 1/tau (tau = 0.01 s)
# The generator's default edge damping (1 N s/m) lets no formation of the random fields reach
# the goal within 20 s (a 10-robot formation crawls at about 1 m/s): the suite uses 0.2.
FIELD = "damping=0.2"


@dataclass(frozen=True)
class Suite:
    """A named set of runs.

    Attributes
    ----------
    summary : one line for ``--help``.
    description : what the suite measures, for ``results.md``.
    blocks : (scenarios, shields, policies) comma-separated spec lists.
    seeds : default number of seeds.
    """

    summary: str
    description: str
    blocks: tuple[tuple[str, str, str], ...]
    seeds: int = 3


def _tau_shields(mode: str) -> str:
    return ",".join([*(f"{mode}:tau={tau:g}" for tau in TAUS), f"{mode}:{INVERSE_TAU}"])


MAIN_BLOCKS: tuple[tuple[str, str, str], ...] = (
    (f"random:N=20:{FIELD}", MODES, "consensus"),
    (f"random:N=10:{FIELD},random:N=3:{FIELD}", MODES, "goal_seeking,consensus"),
    (f"random:N=5:{FIELD},dense_field:N=5:{FIELD},paper:max_cycles=2000", MODES,
     "goal_seeking,consensus,random"),
    ("paper:max_cycles=2000", MODES, "constant_leader"),
    ("corridor:gap=3:max_cycles=2000", MODES, "goal_seeking,consensus:shape=line"),
    ("crossing", MODES, "constant_leader,goal_seeking,consensus:shape=wedge:assign=index"),
    ("tow_help,tow_limit", MODES, "constant_leader,goal_seeking,consensus"),
    ("gate", MODES, "constant_leader"),  # no goal: the goal-directed policies refuse it
)
#: Robot counts of the scale suite, and the largest the distributed shield runs at: its rounds
#: cost about 0.2 s per step at N = 20 (docs/performance.md), so N = 50 would take hours.
SCALE_N = (10, 20, 50, 100)
SCALE_DISTRIBUTED_MAX_N = 20
SCALE_POLICIES = "consensus,goal_seeking,random"


def _scale_blocks() -> tuple[tuple[str, str, str], ...]:
    blocks = []
    for n in SCALE_N:
        modes = MODES if n <= SCALE_DISTRIBUTED_MAX_N else MODES.replace(",distributed", "")
        blocks.append((f"random:N={n}:{FIELD},dense_field:N={n}:{FIELD}", modes,
                       SCALE_POLICIES))
    return tuple(blocks)


SCALE_BLOCKS = _scale_blocks()
TAU_BLOCKS: tuple[tuple[str, str, str], ...] = (
    ("tow_help,tow_limit,gate", f"{_tau_shields('collaborative')},{_tau_shields('centralized')}",
     "constant_leader"),
)

SUITES: dict[str, Suite] = {
    "quick": Suite(
        summary="S-TOW-HELP, every shield, one seed (seconds)",
        description="Smoke test: the goal-seeking leader through S-TOW-HELP (docs/math.md §8.9) "
                    "under every shield, one episode each (about 6 s to the goal): "
                    "collaboration is needed there and suffices.",
        blocks=(("tow_help", MODES, "goal_seeking"),), seeds=1),
    "main": Suite(
        summary="11 scenarios x every shield x the hand-written policies",
        description="The paper field, random fields of 3, 5, 10 and 20 robots, a dense field, "
                    "a corridor, robots crossing each other and the stress scenarios "
                    "S-TOW-HELP, S-TOW-LIMIT and S-GATE (docs/math.md §8.9), under every shield.",
        blocks=MAIN_BLOCKS),
    "tau-sweep": Suite(
        summary="look-ahead tau 0.01-0.5 s and the paper's 1/tau on the stress scenarios",
        description="The collaborative and centralized shields with the neighbour look-ahead "
                    f"tau in {', '.join(f'{t:g}' for t in TAUS)} s (kinematic scaling) and the "
                    "paper's 1/tau scaling (tau = 0.01 s), on S-TOW-HELP, S-TOW-LIMIT and "
                    "S-GATE with the paper's constant-leader policy (docs/math.md §8.5, §8.9).",
        blocks=TAU_BLOCKS),
}
SUITES["scale"] = Suite(
    summary=f"random and dense fields of {', '.join(map(str, SCALE_N))} robots x every shield "
            f"x {SCALE_POLICIES.replace(',', ', ')} (hours)",
    description="Random and dense fields of "
                f"{', '.join(map(str, SCALE_N))} robots with the consensus, goal-seeking and "
                "random policies under every shield, the distributed one up to "
                f"N = {SCALE_DISTRIBUTED_MAX_N} (its rounds cost about 0.2 s per step there): "
                "safe and finish rates against N (scale.png).",
    blocks=SCALE_BLOCKS)
SUITES["full"] = Suite(
    summary="main + tau-sweep (about 5 min on 2 idle cores with --workers 2)",
    description=SUITES["main"].description + " Then: " + SUITES["tau-sweep"].description,
    blocks=MAIN_BLOCKS + TAU_BLOCKS)
