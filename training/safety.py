"""Per-step safety summaries of a formation env, and the Gymnasium wrappers that add them.

No torch and no SB3 here: the SB3 adapter (:mod:`training.sb3_vec_env`), the Gymnasium path and
the callbacks (:mod:`training.callbacks`) all read the same ``info["safety"]`` dict, once per env
copy and control period:

==================  =========================================================================
``contact_events``  contacts (robot-obstacle or robot-robot pairs, each once) begun this step
``min_margin``      smallest centre distance minus safety distance [m] over robot-obstacle
                    (``r_io``) and robot-robot (``agent_safety_distance``) pairs; < 0 is a
                    violation; ``inf`` without pairs
``all_certified``   every robot's shield certificate is ``certified``
``correction``      mean over robots of |correction_i| / u_max (the reward's correction term)
``intervened``      some robot's |correction_i| / u_max exceeds ``INTERVENTION_THRESHOLD``
``cost``            robots with a safe-RL cost this step (:mod:`ccbf_env.cost`: a contact
                    begun or a distance below a safety distance; the per-agent ``cost`` summed)
==================  =========================================================================

Per-episode record (:meth:`EpisodeStats.as_dict` plus ``return`` and ``finished``):
``return``, ``length`` (control periods), ``finished`` (goal reached), ``contacts`` (contact
events), ``cost`` (the robots' safe-RL costs summed over the episode), ``min_margin`` [m]
(smallest distance minus safety distance; < 0 is a violation),
``all_certified_rate`` (steps on which every robot was certified), ``intervention_rate``
(steps on which the shield changed some command) and ``mean_correction`` (mean |correction| /
u_max). :func:`summarize` rates them with ``ccbf eval``'s definitions (the GCBF+ rates; safe is
:func:`ccbf_env.metrics.is_safe`): safe, finished, success. The evaluations run their episodes
with the project's one episode runner (:func:`policy_episodes`, :mod:`ccbf_env.runner`).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium
import numpy as np
from gymnasium.utils import seeding
from numpy.typing import NDArray

from ccbf_env.batch import FormationBatch
from ccbf_env.env import FormationEnv, ObservationLayout
from ccbf_env.metrics import distance_margins, is_safe
from ccbf_env.runner import AnyPolicy, run_episodes, run_steps
from ccbf_env.scenarios import Scenario
from ccbf_env.shield import ShieldBatch

SAFETY_KEY = "safety"
INTERVENTION_THRESHOLD = 1e-6  # |correction| / u_max above which the shield counts as acting


def step_safety(env: FormationEnv, certificates: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """The ``info["safety"]`` dict (module docstring) of ``env`` after a step.

    Parameters
    ----------
    env : the parallel env, just stepped.
    certificates : the N certificate dicts of that step, in agent order.
    """
    corrections = np.array([c["correction"] for c in certificates], dtype=np.float64)
    certified = np.array([bool(c["certified"]) for c in certificates])
    arrays = batch_safety(env.scenario, env.sim.positions[None],
                          np.array([env.sim.contact_events_this_step]), certified[None],
                          corrections[None], env.core.costs())
    return safety_dicts(arrays)[0]


def batch_safety(scenario: Scenario, positions: NDArray[np.float64],
                 contact_events: NDArray[np.int64], certified: NDArray[np.bool_],
                 corrections: NDArray[np.float64], costs: NDArray[np.integer],
                 ) -> dict[str, NDArray[Any]]:
    """The ``info["safety"]`` entries of K formations after a step, one (K,) array per key.

    Parameters
    ----------
    scenario : the formations' scenario (obstacles, safety distances, ``u_max``).
    positions : (K, N, 2) positions after the step [m].
    contact_events : (K,) contact events begun in the step.
    certified : (K, N) the step's certificates' ``certified``.
    corrections : (K, N, 2) the step's corrections [N].
    costs : (K, N) the step's safe-RL costs (``FormationBatch.costs``).
    """
    scaled = np.sqrt((corrections * corrections).sum(axis=2)) / scenario.u_max
    return {
        "contact_events": np.asarray(contact_events, dtype=np.int64),
        "min_margin": distance_margins(positions, scenario.obstacles,
                                       scenario.agent_safety_distance),
        "all_certified": certified.all(axis=1),
        "correction": scaled.mean(axis=1),
        "intervened": (scaled > INTERVENTION_THRESHOLD).any(axis=1),
        "cost": np.asarray(costs, dtype=np.int64).sum(axis=1),
    }


def safety_dicts(arrays: Mapping[str, NDArray[Any]]) -> list[dict[str, Any]]:
    """The K ``info["safety"]`` dicts (Python scalars) of :func:`batch_safety`'s arrays."""
    columns = {key: value.tolist() for key, value in arrays.items()}
    return [dict(zip(columns, row, strict=True)) for row in zip(*columns.values(), strict=True)]


@dataclass
class EpisodeStats:
    """Running safety totals of one episode (or of any span of control periods)."""

    steps: int = 0
    contacts: int = 0
    cost: int = 0
    min_margin: float = math.inf
    all_certified_steps: int = 0
    intervened_steps: int = 0
    correction_sum: float = 0.0

    def update(self, safety: Mapping[str, Any]) -> None:
        """Add one control period's ``info["safety"]``."""
        self.steps += 1
        self.contacts += int(safety["contact_events"])
        self.cost += int(safety["cost"])
        self.min_margin = min(self.min_margin, float(safety["min_margin"]))
        self.all_certified_steps += bool(safety["all_certified"])
        self.intervened_steps += bool(safety["intervened"])
        self.correction_sum += float(safety["correction"])

    def add(self, other: EpisodeStats) -> None:
        """Add the totals of another span of control periods."""
        self.steps += other.steps
        self.contacts += other.contacts
        self.cost += other.cost
        self.min_margin = min(self.min_margin, other.min_margin)
        self.all_certified_steps += other.all_certified_steps
        self.intervened_steps += other.intervened_steps
        self.correction_sum += other.correction_sum

    def as_dict(self) -> dict[str, Any]:
        """Totals and fractions (the module docstring's keys without return/success)."""
        steps = max(self.steps, 1)
        return {
            "length": self.steps,
            "contacts": self.contacts,
            "cost": self.cost,
            "min_margin": self.min_margin if math.isfinite(self.min_margin) else None,
            "all_certified_rate": self.all_certified_steps / steps,
            "intervention_rate": self.intervened_steps / steps,
            "mean_correction": self.correction_sum / steps,
        }


def summarize(episodes: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Aggregates over episodes: means, rates and the worst margin.

    The rates are ``ccbf eval``'s: ``safe_rate``, :func:`ccbf_env.metrics.is_safe` (no contact
    and no margin below -1e-3 m); ``finish_rate``, goal reached; ``success_rate``, goal reached
    without contact.
    """
    if not episodes:
        return {"episodes": 0}
    margins = [e["min_margin"] for e in episodes if e["min_margin"] is not None]
    safe = [is_safe(e["min_margin"], e["contacts"]) for e in episodes]
    return {
        "episodes": len(episodes),
        "mean_return": float(np.mean([e["return"] for e in episodes])),
        "mean_length": float(np.mean([e["length"] for e in episodes])),
        "safe_rate": float(np.mean(safe)),
        "finish_rate": float(np.mean([e["finished"] for e in episodes])),
        "success_rate": float(np.mean([e["finished"] and e["contacts"] == 0
                                       for e in episodes])),
        "contacts": int(sum(e["contacts"] for e in episodes)),
        "mean_cost": float(np.mean([e["cost"] for e in episodes])),
        "min_margin": float(min(margins)) if margins else None,
        "all_certified_rate": float(np.mean([e["all_certified_rate"] for e in episodes])),
        "intervention_rate": float(np.mean([e["intervention_rate"] for e in episodes])),
        "mean_correction": float(np.mean([e["mean_correction"] for e in episodes])),
    }


class EpisodeRecorder:
    """Builds the record of one episode (module docstring) from its steps."""

    def __init__(self) -> None:
        self.stats = EpisodeStats()
        self.total_return = 0.0

    def step(self, safety: Mapping[str, Any], reward: float) -> None:
        """Add one control period: its ``info["safety"]`` and the shared reward."""
        self.stats.update(safety)
        self.total_return += float(reward)

    def record(self, finished: bool) -> dict[str, Any]:
        """The episode's record; ``finished``: the goal was reached."""
        return {"return": self.total_return, "finished": bool(finished),
                **self.stats.as_dict()}


def mask_correction(observation: NDArray[np.float32]) -> NDArray[np.float32]:
    """A copy of one agent's ``observation`` with the correction entries set to 0."""
    masked = observation.copy()
    masked[-ObservationLayout.CORRECTION_FEATURES:] = 0.0
    return masked


class MaskedPolicy:
    """``policy`` seeing every observation with its correction entries set to 0 (the
    correction feedback switched off)."""

    def __init__(self, policy: AnyPolicy) -> None:
        self.policy = policy

    def __call__(self, observations: Mapping[str, Any]) -> Mapping[str, Any]:
        """The wrapped policy's actions for the masked observations."""
        return self.policy({a: mask_correction(o) for a, o in observations.items()})

    @property
    def batch_actions(self) -> Callable[[NDArray[np.float32]], Any] | None:
        """The wrapped policy's ``batch_actions`` on masked (M, N, D) observations, or None
        if it has none (:func:`ccbf_env.runner.run_episodes` then calls it per formation)."""
        inner = getattr(self.policy, "batch_actions", None)
        if inner is None:
            return None

        def masked_batch_actions(observations: NDArray[np.float32]) -> Any:
            masked = np.array(observations, dtype=np.float32)
            masked[..., -ObservationLayout.CORRECTION_FEATURES:] = 0.0
            return inner(masked)

        return masked_batch_actions

    def reset(self, seed: int | None = None) -> None:
        """Reset the wrapped policy, if it has a ``reset``."""
        reset = getattr(self.policy, "reset", None)
        if reset is not None:
            reset(seed)


def policy_episodes(env: FormationEnv, policy: AnyPolicy, n_episodes: int,
                    seed: int | None, masked: bool = False,
                    batch_predict: bool = False) -> list[dict[str, Any]]:
    """Records of ``n_episodes`` episodes of ``policy`` in the parallel ``env``.

    The episodes are those of ``n_episodes`` successive resets of ``env``: the first reset is
    seeded with ``seed`` and the later ones continue the env's generator, as a VecEnv's
    automatic resets do, so an evaluation sees the starts that a one-copy training VecEnv
    seeded with ``seed`` would.

    A deterministic policy with ``batch_actions`` (stateless; :class:`policies.SB3Policy`,
    :class:`policies.sb3.SB3ViewPolicy`) in an env with a built-in shield, no message loss and
    no render mode runs all episodes together: :func:`ccbf_env.runner.run_episodes` on one
    batched core of ``n_episodes`` formations, each started from the generator state its
    reset in ``env`` would have had (the env's generator is left where those resets would
    have left it), so the records equal those of the episodes one after the other in ``env``
    (the tests check 1e-9). Episodes that start from the same state (all of them without
    start jitter) are the same episode: each distinct start is run once. Any other policy (a
    plain callable, a stateful or sampling policy), a custom shield, message faults or a
    render mode: each episode is one :func:`ccbf_env.runner.run_steps` in ``env``.

    Parameters
    ----------
    env : the parallel env (its own instance; it is reset, or its generator advanced).
    policy : maps the observation dict to the action dict (a :class:`policies.Policy`).
    n_episodes : episodes to run.
    seed : seed of the first reset.
    masked : zero the correction entries of the observations the policy sees.
    batch_predict : on the batched path, one ``batch_actions`` call per step for all the
        running episodes (one ``model.predict``) instead of one call per episode. The larger
        float32 matrix product rounds differently, and the episodes amplify it: records
        differ from the one-at-a-time ones by up to about 1e-8 (returns) after 500 steps.
    """
    acting = MaskedPolicy(policy) if masked else policy
    core = _batch_core(env, policy, n_episodes)
    if core is not None:
        policies = ([acting] * n_episodes if batch_predict
                    else [_OneFormation(acting) for _ in range(n_episodes)])
        return _batched_episodes(env, core, policies, seed)
    records = []
    for episode in range(n_episodes):
        recorder = EpisodeRecorder()
        finished = False
        for step in run_steps(env, acting, seed=seed if episode == 0 else None):
            if step.t:
                recorder.step(step_safety(env, step.certificates), step.reward)
                finished = step.terminated
        records.append(recorder.record(finished=finished))
    return records


class _OneFormation:
    """``policy`` called once per formation (hides its ``batch_actions`` from the runner)."""

    def __init__(self, policy: AnyPolicy) -> None:
        self.policy = policy

    def __call__(self, observations: Mapping[str, Any]) -> Mapping[str, Any]:
        return self.policy(observations)

    def reset(self, seed: int | None = None) -> None:
        reset = getattr(self.policy, "reset", None)
        if reset is not None:
            reset(seed)


def _batch_core(env: FormationEnv, policy: AnyPolicy, n_episodes: int,
                ) -> FormationBatch | None:
    """A new core of ``n_episodes`` formations with ``env``'s settings, or None where the
    batched episodes would not be those of ``env`` (see :func:`policy_episodes`)."""
    base = getattr(env, "unwrapped", env)
    shield = getattr(getattr(base, "core", None), "shield", None)
    if (getattr(policy, "batch_actions", None) is None
            or not getattr(policy, "deterministic", True)
            or not isinstance(shield, ShieldBatch) or shield.config.message_loss > 0.0
            or shield.model is not base.core.scenario.model  # a shield of another setting
            or base.render_mode is not None):
        return None
    return _core_like(base.core, n_episodes)


def _core_like(core: FormationBatch, n_formations: int) -> FormationBatch:
    """A new core of ``n_formations`` formations with ``core``'s scenario, shield and env
    settings."""
    shield = core.shield
    return FormationBatch(core.scenario, ShieldBatch(core.scenario, shield.mode, shield.config,
                                                     n_formations),
                          core.n_obs_neighbors, core.n_obs_obstacles, core.init_noise,
                          core.reward_weights)


def _batched_episodes(env: FormationEnv, core: FormationBatch, policies: Sequence[AnyPolicy],
                      seed: int | None) -> list[dict[str, Any]]:
    """:func:`policy_episodes` through :func:`ccbf_env.runner.run_episodes` on ``core``."""
    base = getattr(env, "unwrapped", env)
    n_episodes = core.n_formations
    # The one env's resets draw their starts one after the other from one generator: reset
    # the formations in turn on that generator, keeping the state each reset began from.
    rng = base.np_random if seed is None else seeding.np_random(seed)[0]
    starts = []
    for k in range(n_episodes):
        starts.append(copy.deepcopy(rng))
        core.np_random[k] = rng
        core.reset(k)
    base.np_random = rng  # where the env's n_episodes resets would have left it
    # Episodes from the same start are the same episode (a deterministic, stateless policy;
    # no message faults): run each distinct start once (without start jitter, all of them).
    start_of = [(core.positions[k].tobytes(), core.velocities[k].tobytes())
                for k in range(n_episodes)]
    distinct = list(dict.fromkeys(start_of))
    firsts = [start_of.index(start) for start in distinct]
    if len(firsts) < n_episodes:
        core = _core_like(core, len(firsts))
    core.np_random[:] = [starts[k] for k in firsts]
    records = []
    for episode in run_episodes(core, [policies[k] for k in firsts],
                                [seed if k == 0 else None for k in firsts]):
        recorder = EpisodeRecorder()
        safety = batch_safety(core.scenario, episode.positions[1:], episode.contacts,
                              episode.certified, episode.corrections, episode.cost)
        for step, reward in zip(safety_dicts(safety), episode.rewards.tolist(), strict=True):
            recorder.step(step, reward)
        records.append(recorder.record(finished=episode.terminated))
    return [copy.deepcopy(records[distinct.index(start)]) for start in start_of]


def correction_mask(observation_size: int, agent_observation_size: int) -> NDArray[np.bool_]:
    """True at the correction entries of an observation made of whole agent observations.

    Parameters
    ----------
    observation_size : length of the (possibly concatenated) observation.
    agent_observation_size : length D of one agent's observation (its last
        ``ObservationLayout.CORRECTION_FEATURES`` entries are the correction / u_max).
    """
    if observation_size % agent_observation_size:
        raise ValueError(f"observation size {observation_size} is not a multiple of the agent "
                         f"observation size {agent_observation_size}")
    mask = np.zeros((observation_size // agent_observation_size, agent_observation_size),
                    dtype=bool)
    mask[:, -ObservationLayout.CORRECTION_FEATURES:] = True
    return mask.ravel()


class SafetyInfo(gymnasium.Wrapper):
    """Adds ``info["safety"]`` each step and ``info["is_success"]`` (goal reached) at the end.

    Wraps the single-agent views of :mod:`ccbf_env.gym_envs` (their ``parallel`` env is read).
    """

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        """Step the wrapped env and add the safety summary to ``info``."""
        observation, reward, terminated, truncated, info = self.env.step(action)
        info[SAFETY_KEY] = step_safety(self.env.unwrapped.parallel, info["certificates"])
        if terminated or truncated:
            info["is_success"] = bool(terminated)
        return observation, reward, terminated, truncated, info


class MaskCorrection(gymnasium.ObservationWrapper):
    """Zeros the correction entries of every agent block of a single-agent view's observation."""

    def __init__(self, env: gymnasium.Env) -> None:
        super().__init__(env)
        parallel = env.unwrapped.parallel
        agent_size = parallel.observation_space(parallel.possible_agents[0]).shape[0]
        self.mask = correction_mask(env.observation_space.shape[0], agent_size)

    def observation(self, observation: NDArray[np.float32]) -> NDArray[np.float32]:
        """A copy of ``observation`` with the correction entries set to 0."""
        masked = observation.copy()
        masked[self.mask] = 0.0
        return masked
