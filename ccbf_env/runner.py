"""The episode runner: any policy through a formation env, one record per control period.

:func:`run_steps` is the one episode loop of the project: it resets the env and the policy and
yields a :class:`Step` for the reset and for every control period, so a caller can render,
report progress or accumulate its own statistics between steps. :func:`run_episode` collects the
steps into an :class:`EpisodeRecord` of arrays, which the pure functions of
:mod:`ccbf_env.metrics` turn into numbers. :func:`run_episodes` is the same loop over K
formations of one :class:`~ccbf_env.batch.FormationBatch` (each its own policy and seed): K
records equal to K :func:`run_episode` calls, apart from the timings, with each step one array
pass over all formations still running.

The runner imports no policy: a policy is any callable ``observations -> actions``; if it has
``reset(seed)`` (:class:`EpisodePolicy`, structurally ``policies.Policy``), that is called at the
start of the episode.

>>> from ccbf_env.formation_v0 import parallel_env
>>> class Idle:
...     def __call__(self, observations):
...         return {agent: [0.0, 0.0] for agent in observations}
...     def reset(self, seed=None):
...         pass
>>> record = run_episode(parallel_env(max_cycles=3), Idle(), seed=0)
>>> record.steps, record.positions.shape
(3, (4, 3, 2))
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from ccbf_env.batch import FormationBatch
from ccbf_env.certificates import FLAT_CODES, Certificate, CertificateArrays
from ccbf_env.errors import ActionError
from ccbf_env.scenarios import Scenario

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int64]


class EpisodePolicy(Protocol):
    """A policy with an episode start (structurally ``policies.Policy``); the runner also takes
    a plain callable ``observations -> actions``."""

    def __call__(self, observations: Mapping[str, Any]) -> Mapping[str, Any]:
        """Actions for the agents present in ``observations``."""
        ...

    def reset(self, seed: int | None = None) -> None:
        """Start an episode."""
        ...


AnyPolicy = EpisodePolicy | Callable[[Mapping[str, Any]], Mapping[str, Any]]


class BatchPolicy(Protocol):
    """A policy that also acts for several formations in one call (``policies.SB3Policy``:
    one ``model.predict`` for all of them); :func:`run_episodes` uses it when it is given as
    the policy of every formation."""

    def batch_actions(self, observations: NDArray[np.float32]) -> Any:
        """(M, N, 2) actions for the (M, N, D) observations of M formations (agent order)."""
        ...


@dataclass(frozen=True)
class Step:
    """One control period as the runner saw it (``t = 0``: the reset).

    Attributes
    ----------
    t : control periods done: 0 for the reset, then 1, 2, ...
    observations : agent -> observation after the step (what the policy sees next).
    infos : agent -> the env's info dict (``position``, ``u_nominal``, ``u_applied``,
        ``certificate``, ...), in ``possible_agents`` order.
    reward : the shared reward of the step (``agent_0``'s; 0 at the reset).
    contacts : contacts (robot-obstacle and robot-robot pairs) that began in the step.
    terminated, truncated : the episode ended at this step by reaching the goal, or by
        ``max_cycles``.
    shield_s : the shield's own wall time for the step (``ShieldOutput.timings["total"]``;
        0 at the reset and for a shield that reports no timings) [s].
    step_s : wall time of the whole ``env.step`` call (0 at the reset) [s].
    """

    t: int
    observations: Mapping[str, Any]
    infos: Mapping[str, Mapping[str, Any]]
    reward: float
    contacts: int
    terminated: bool
    truncated: bool
    shield_s: float
    step_s: float

    @property
    def certificates(self) -> list[Mapping[str, Any]]:
        """The agents' certificate dicts, in agent order."""
        return [info["certificate"] for info in self.infos.values()]

    @property
    def positions(self) -> FloatArray:
        """(N, 2) robot centres after the step [m]."""
        return np.array([info["position"] for info in self.infos.values()], dtype=np.float64)


def run_steps(env: Any, policy: AnyPolicy, seed: int | None = None) -> Iterator[Step]:
    """Run one episode of ``policy`` in ``env`` from ``reset(seed=seed)`` to its end, lazily.

    Parameters
    ----------
    env : a parallel :class:`ccbf_env.env.FormationEnv`, or a wrapper of one (``env.unwrapped``
        gives the agents, the contact counter and the step timings).
    policy : called with the observation dict each step; ``policy.reset(seed)`` first, if the
        policy has a ``reset``.
    seed : the reset seed of the env and the policy (None continues the env's generator).

    Yields
    ------
    The reset as ``Step(t=0, ...)``, then one :class:`Step` per control period. The env is
    stepped only when the next one is asked for, so between two steps it holds the state of
    the last one yielded.
    """
    base = env.unwrapped
    observations, infos = env.reset(seed=seed)
    reset = getattr(policy, "reset", None)
    if reset is not None:
        reset(seed)
    agents = list(base.possible_agents)
    yield Step(0, observations, {a: infos[a] for a in agents}, 0.0, 0, False, False, 0.0, 0.0)
    t = 0
    while env.agents:
        actions = policy(observations)
        start = time.perf_counter()
        observations, rewards, terminations, truncations, infos = env.step(dict(actions))
        step_s = time.perf_counter() - start
        t += 1
        yield Step(t, observations, {a: infos[a] for a in agents}, float(rewards[agents[0]]),
                   int(base.sim.contact_events_this_step), any(terminations.values()),
                   any(truncations.values()),
                   # a shield that reports no timings counts 0 (documented on Step)
                   float(base.step_timings.get("shield_total", 0.0)), step_s)


@dataclass
class EpisodeRecord:
    """Everything recorded in one episode of T control periods with N robots.

    Attributes
    ----------
    scenario : the env's scenario (obstacles, safety distances, graph, rest lengths).
    shield : the shield mode.
    seed : the reset seed.
    positions : (T + 1, N, 2) robot centres [m], the initial state first.
    u_nominal, u_applied, corrections : (T, N, 2) commands [N]; applied = nominal - correction.
    certified, converged, fallback : (T, N) bool, per robot and step: the certificate holds,
        the negotiation ended before the round cap, a fallback stage was used.
    fallback_kind : (T, N) int, which fallback stage: its code in ``FLAT_CODES["fallback"]``
        (0 for none).
    rounds, rounds_checked : (T,) int, the largest certificate ``rounds`` and
        ``rounds_checked`` over the robots.
    requests, compromises : (T,) int, requests sent and compromises made, summed over robots.
    messages_sent, messages_lost : (T,) int, negotiation messages sent, and of those lost by a
        faulty bus (``ShieldConfig.message_loss``), summed over robots.
    termination : (T,) str, how each step's negotiation ended (the certificate's
        ``termination``: converged, stalled, round_cap, or none without a shield).
    contacts : (T,) int, contacts (robot-obstacle and robot-robot pairs) that began each step.
    cost : (T, N) int, each robot's safe-RL cost of each step (:mod:`ccbf_env.cost`, the
        infos' ``cost``).
    rewards : (T,) the shared reward of each step.
    terminated : the formation's centroid reached the goal; truncated: ``max_cycles`` ran out.
    shield_ms, step_ms : (T,) the shield's own wall time (:attr:`Step.shield_s`) and that of
        each whole ``env.step`` [ms].
    desired_distances : (N, N) reference of the formation error [m]: the policy's
        ``desired_distances`` if it has one, else the scenario's rest lengths.
    """

    scenario: Scenario
    shield: str
    seed: int | None
    positions: FloatArray
    u_nominal: FloatArray
    u_applied: FloatArray
    corrections: FloatArray
    certified: BoolArray
    converged: BoolArray
    fallback: BoolArray
    fallback_kind: IntArray
    rounds: IntArray
    rounds_checked: IntArray
    requests: IntArray
    compromises: IntArray
    messages_sent: IntArray
    messages_lost: IntArray
    termination: NDArray[np.str_]
    contacts: IntArray
    cost: IntArray
    rewards: FloatArray
    terminated: bool
    truncated: bool
    shield_ms: FloatArray
    step_ms: FloatArray
    desired_distances: FloatArray

    @property
    def steps(self) -> int:
        """Control periods simulated, T."""
        return int(self.u_applied.shape[0])


def run_episode(env: Any, policy: AnyPolicy, seed: int | None = None,
                on_step: Callable[[Step], None] | None = None) -> EpisodeRecord:
    """Run one episode with :func:`run_steps` and collect it into an :class:`EpisodeRecord`.

    Parameters
    ----------
    env, policy, seed : as for :func:`run_steps`.
    on_step : called with every :class:`Step`, the reset (``t = 0``) included, before the next
        one is run (rendering, progress reporting).
    """
    base = env.unwrapped
    n = len(base.possible_agents)
    columns: dict[str, list[Any]] = {name: [] for name in _COLUMNS}
    last = None
    for step in run_steps(env, policy, seed):
        if on_step is not None:
            on_step(step)
        last = step
        columns["positions"].append(step.positions[None])
        if step.t == 0:
            continue
        infos = list(step.infos.values())
        certs = CertificateArrays.from_certificates(
            [Certificate(**info["certificate"]) for info in infos])
        _append_step(columns, certs,
                     np.asarray([[info["u_nominal"] for info in infos]], dtype=np.float64),
                     np.asarray([[info["u_applied"] for info in infos]], dtype=np.float64),
                     np.asarray([[info["cost"] for info in infos]], dtype=np.int64),
                     [step.contacts], np.array([step.reward]), 1e3 * step.shield_s,
                     1e3 * step.step_s)
    assert last is not None
    return _records(columns, base.scenario, base.shield.mode, [policy], [seed],
                    np.array([last.t]), np.array([last.terminated]),
                    np.array([last.truncated]), n)[0]


def run_episodes(core: FormationBatch, policies: Sequence[AnyPolicy],
                 seeds: Sequence[int | None]) -> list[EpisodeRecord]:
    """Run K episodes together, one per formation of ``core``, and return their records.

    Formation k is reset with ``seeds[k]`` and driven by ``policies[k]`` (its own instance:
    ``reset(seeds[k])`` first, if it has one, then called with formation k's observation dict
    each step); the K episodes end at their own times, and a finished formation is no longer
    stepped (``core.step(..., active=...)``). Record k equals that of
    ``run_episode(env, policies[k], seeds[k])`` in an env of the same keywords (the tests
    check every field to 1e-9) except the timings: ``shield_ms`` and ``step_ms`` are the
    batch step's shield time and its whole time (``core.step`` and the observations) divided
    by the number of formations it stepped.

    One object given as the policy of every formation that has ``batch_actions``
    (:class:`BatchPolicy`, a stateless policy such as a deterministic ``policies.SB3Policy``)
    is called once per step with the (M, N, D) observations of the M formations still
    running, instead of once per formation (its ``reset`` is still called once per formation).
    Its actions may then differ from the per-formation calls' by the rounding of a larger
    matrix product (float32 for a torch model), which the episodes can amplify.

    Parameters
    ----------
    core : K formations of one scenario (``ccbf_env.env.make_core(K, ...)``).
    policies, seeds : K each.

    Raises
    ------
    ActionError
        If a policy's actions do not stack to finite (N, 2) values for its agents (the
        formation is named; the core names the agent of a NaN or inf); actions are clipped
        to [-1, 1] as the env clips them.
    """
    k_all, n = core.n_formations, core.scenario.n_agents
    if len(policies) != k_all or len(seeds) != k_all:
        raise ValueError(f"the batch has {k_all} formations; got {len(policies)} policies "
                         f"and {len(seeds)} seeds")
    agents = [f"agent_{i}" for i in range(n)]
    for k, (policy, seed) in enumerate(zip(policies, seeds, strict=True)):
        core.reset(k, seed)
        reset = getattr(policy, "reset", None)
        if reset is not None:
            reset(seed)
    observations = core.observations()
    columns: dict[str, list[Any]] = {name: [] for name in _COLUMNS}
    columns["positions"].append(core.positions.copy())
    ends = np.zeros(k_all, dtype=np.int64)
    terminated = np.zeros(k_all, dtype=bool)
    truncated = np.zeros(k_all, dtype=bool)
    active = np.ones(k_all, dtype=bool)
    commands = np.zeros((k_all, n, 2))
    shared = policies[0]
    batch_actions = getattr(shared, "batch_actions", None)
    if any(policy is not shared for policy in policies):
        batch_actions = None
    t = 0
    while active.any():
        running = np.flatnonzero(active).tolist()
        if batch_actions is not None:
            commands[running] = _batch_commands(batch_actions(observations[running]),
                                                running, n)
        else:
            for k in running:
                commands[k] = _commands(
                    policies[k](dict(zip(agents, observations[k], strict=True))), agents, k)
        start = time.perf_counter()
        result = core.step(commands, active=None if len(running) == k_all else active)
        observations = core.observations()
        share = 1e3 / len(running)  # [s] of the whole batch -> [ms] per formation stepped
        step_ms = share * (time.perf_counter() - start)
        t += 1
        columns["positions"].append(core.positions.copy())
        _append_step(columns, result.shield.certificates, core.u_nominal.copy(),
                     core.u_applied.copy(), core.costs(), result.contact_events.tolist(),
                     result.rewards.copy(), share * core.step_timings.get("shield_total", 0.0),
                     step_ms)
        done = active & (result.terminated | result.truncated)
        ends[done] = t
        terminated[done], truncated[done] = result.terminated[done], result.truncated[done]
        active &= ~done

    return _records(columns, core.scenario, core.shield.mode, policies, seeds, ends,
                    terminated, truncated, n)


def _append_step(columns: dict[str, list[Any]], certs: CertificateArrays,
                 u_nominal: FloatArray, u_applied: FloatArray, cost: IntArray,
                 contacts: list[int], rewards: FloatArray, shield_ms: float,
                 step_ms: float) -> None:
    """One step's (K, ...) entries of every recorded column but the positions."""
    columns["u_nominal"].append(u_nominal)
    columns["u_applied"].append(u_applied)
    columns["certified"].append(certs.certified.copy())
    columns["converged"].append(certs.converged.copy())
    columns["fallback"].append(certs.fallback != 0)  # code 0: None; a custom word counts
    columns["fallback_kind"].append(certs.fallback.copy())
    for name in ("rounds", "rounds_checked"):
        columns[name].append(certs.arrays[name].max(axis=1))
    for name, key in (("requests", "requests_sent"), ("compromises", "compromises"),
                      ("messages_sent", "messages_sent"), ("messages_lost", "messages_lost")):
        columns[name].append(certs.arrays[key].sum(axis=1))
    columns["termination"].append([certs.dicts(k)[0]["termination"] if code < 0
                                   else FLAT_CODES["termination"][code]
                                   for k, code in enumerate(certs.termination[:, 0].tolist())])
    columns["contacts"].append(contacts)
    columns["cost"].append(cost)
    columns["rewards"].append(rewards)
    columns["shield_ms"].append(shield_ms)
    columns["step_ms"].append(step_ms)


def _records(columns: dict[str, list[Any]], scenario: Scenario, shield: str,
             policies: Sequence[AnyPolicy], seeds: Sequence[int | None], ends: IntArray,
             terminated: BoolArray, truncated: BoolArray, n: int) -> list[EpisodeRecord]:
    """Formation k's :class:`EpisodeRecord` from the stacked columns, its first ``ends[k]``
    steps."""
    stacked = {name: np.asarray(values) for name, values in columns.items()}
    records = []
    for k, (policy, seed) in enumerate(zip(policies, seeds, strict=True)):
        steps = int(ends[k])

        def take(name: str, dtype: Any, k: int = k, steps: int = steps) -> NDArray[Any]:
            return np.array(stacked[name][:steps, k], dtype=dtype)

        u_nominal, u_applied = take("u_nominal", np.float64), take("u_applied", np.float64)
        desired = getattr(policy, "desired_distances", None)
        records.append(EpisodeRecord(
            scenario=scenario, shield=shield, seed=seed,
            positions=np.array(stacked["positions"][:steps + 1, k], dtype=np.float64),
            u_nominal=u_nominal, u_applied=u_applied, corrections=u_nominal - u_applied,
            certified=take("certified", bool), converged=take("converged", bool),
            fallback=take("fallback", bool), fallback_kind=take("fallback_kind", np.int64),
            rounds=take("rounds", np.int64), rounds_checked=take("rounds_checked", np.int64),
            requests=take("requests", np.int64), compromises=take("compromises", np.int64),
            messages_sent=take("messages_sent", np.int64),
            messages_lost=take("messages_lost", np.int64),
            termination=take("termination", str),
            contacts=take("contacts", np.int64), cost=take("cost", np.int64),
            rewards=take("rewards", np.float64),
            terminated=bool(terminated[k]), truncated=bool(truncated[k]),
            shield_ms=np.array(stacked["shield_ms"][:steps], dtype=np.float64),
            step_ms=np.array(stacked["step_ms"][:steps], dtype=np.float64),
            desired_distances=scenario.rest_lengths.copy() if desired is None
            else np.asarray(desired, dtype=np.float64),
        ))
    return records


_COLUMNS = ("positions", "u_nominal", "u_applied", "certified", "converged", "fallback",
                  "fallback_kind",
                  "rounds", "rounds_checked", "requests", "compromises", "messages_sent",
                  "messages_lost", "termination", "contacts", "cost", "rewards", "shield_ms",
                  "step_ms")


def _commands(actions: Mapping[str, Any], agents: list[str], k: int) -> FloatArray:
    """Formation k's actions stacked to (N, 2) in agent order (``core.step`` then checks that
    they are finite, naming the formation and agent, and clips them as the env does)."""
    try:
        commands = np.array([actions[agent] for agent in agents], dtype=np.float64)
    except (KeyError, TypeError, ValueError) as exc:
        raise ActionError(f"formation {k}: actions must give a numeric (2,) action for each "
                          f"of {agents}: {exc!r}") from exc
    if len(actions) != len(agents) or commands.shape != (len(agents), 2):
        raise ActionError(f"formation {k}: actions must stack to ({len(agents)}, 2) for "
                          f"{agents}, got {len(actions)} of shape {commands.shape}")
    return commands


def _batch_commands(actions: Any, running: list[int], n: int) -> FloatArray:
    """A batch policy's actions for the formations ``running`` as (M, N, 2) float64 (the
    core then checks that they are finite and clips them)."""
    try:
        commands = np.asarray(actions, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ActionError(f"formations {running}: batch_actions must give numeric "
                          f"({len(running)}, {n}, 2) actions: {exc!r}") from exc
    if commands.shape != (len(running), n, 2):
        raise ActionError(f"formations {running}: batch_actions must give "
                          f"({len(running)}, {n}, 2) actions, got shape {commands.shape}")
    return commands
