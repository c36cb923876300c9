"""A stable-baselines3 ``VecEnv`` over the robots of K formations stepped as one batch.

Parameter sharing: one policy acts for every robot, and SB3 sees each (env copy, agent) pair as
one environment slot, ``slot = copy * n_agents + agent index`` (agents ``agent_0 ...
agent_{N-1}``). The K env copies are the K formations of one batched core
(:class:`ccbf_env.batch.FormationBatch`, built by :func:`ccbf_env.env.make_core`): one
``core.step`` per :meth:`FormationVecEnv.step_wait` steps every robot of every copy in array
passes, and the observations are written into one preallocated (K * N, D) buffer. Copy c
behaves exactly as a :class:`ccbf_env.env.FormationEnv` of the same keywords reset with the
same seeds (tested to 1e-9 across automatic resets). With K copies of an N-robot formation the
VecEnv has K * N slots, so SB3's ``n_steps`` counts control periods per slot and a PPO rollout
holds ``n_steps * K * N`` agent-steps.

We use this adapter instead of SuperSuit's ``pettingzoo_env_to_vec_env_v1`` +
``concat_vec_envs_v1`` because that path has no ``seed()`` (``PPO(seed=...)`` fails), never marks
time-limit truncations (PPO would treat them as terminal and not bootstrap) and has no
``env_method``.

**Infos** hold only what SB3 and the callbacks (:mod:`training.callbacks`,
:mod:`training.lagrangian`) read. Every slot's info has ``TimeLimit.truncated`` (the time limit
ended the episode, not the goal) and ``cost`` (the robot's safe-RL cost of the step,
:mod:`ccbf_env.cost`); when a copy's episode ends (all its agents end together), every slot of
the copy also gets ``terminal_observation`` and the copy is reset in the same step (SB3's
convention). The copy's first slot carries what belongs to the copy rather than to a robot:
``info["safety"]``
(:func:`training.safety.step_safety`'s dict, computed for all copies in one array pass by
:func:`training.safety.batch_safety`) every step, and at the episode end ``info["episode"]``
(``r``: the shared return, ``l``: the length, ``t``: seconds since construction, as SB3's
``Monitor`` writes it) and ``info["is_success"]`` (goal reached), so SB3 logs one return per
episode, not one per robot.

**Per-formation arrays** of the last step are attributes instead of per-agent info entries:
``last_step`` (:class:`ccbf_env.batch.BatchStep`: ``rewards``, ``terminated``, ``truncated``
(K,), and ``shield``, the :class:`ccbf_env.shield.BatchShieldOutput` with ``u_applied``,
``corrections`` (K, N, 2) and ``certificates``, a :class:`ccbf_env.certificates.CertificateArrays`
of (K, N) arrays per certificate field), ``last_safety`` (:func:`training.safety.batch_safety`:
one (K,) array per safety key) and ``last_positions``, ``last_velocities`` (K, N, 2): the
states the step ended in, before any automatic reset. ``core`` is the batched core itself
(its ``positions``, ``velocities``, ``u_nominal``, ``u_applied``, ``cycles`` are the current
states, after the resets).
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Sequence
from copy import deepcopy
from typing import Any

import gymnasium
import numpy as np
from numpy.typing import NDArray
from stable_baselines3.common.vec_env.base_vec_env import (
    VecEnv,
    VecEnvIndices,
    VecEnvObs,
    VecEnvStepReturn,
)

from ccbf_env.actions import action_array, diagnose_actions
from ccbf_env.batch import BatchStep
from ccbf_env.env import make_core
from ccbf_env.errors import ConfigError
from ccbf_env.observations import ObservationLayout, batch_observations, observation_bounds
from training.safety import SAFETY_KEY, batch_safety, safety_dicts

RENDER_MODES = ("rgb_array",)


class FormationVecEnv(VecEnv):
    """SB3 ``VecEnv`` whose slots are the (env copy, agent) pairs of K batched formations.

    Parameters
    ----------
    n_copies : K, the env copies (formations stepped together).
    mask_correction : zero the correction entries (the last
        ``ObservationLayout.CORRECTION_FEATURES``) of every observation, terminal observations
        included; pair it with ``correction_weight=0`` in the env to switch the shield's
        feedback to the learner off.
    render_mode : None or ``"rgb_array"`` (:meth:`get_images`: one frame per copy).
    **env_kwargs : the keywords of :class:`ccbf_env.env.FormationEnv` (``scenario``,
        ``shield``, ``max_cycles``, ``init_noise``, the reward weights, scenario overrides),
        shared by every copy.

    Notes
    -----
    ``seed(s)`` gives copy c the seed ``s + c`` at the next ``reset()``; later automatic resets
    continue each copy's generators (start jitter and message faults), so a seeded run is
    reproducible. ``set_options`` is accepted and, as in ``FormationEnv.reset``, unused.

    There are no per-copy env objects: the copies share one batched core, and the attribute
    and method access of SB3's ``VecEnv`` goes to it. ``get_attr(name, indices)`` reads
    ``name`` from the core (``scenario``, ``n_obs_neighbors``, ``reward_weights``,
    ``init_noise``, ...), or from this VecEnv if the core lacks it (``render_mode``), and
    returns that one value once per slot. ``set_attr`` sets it on the core for every copy, so
    ``indices`` must cover every slot (None) or it is refused (ValueError). ``env_method``
    calls the core's method once and returns its result once per slot (``contacts_total``
    takes the copy index, ``observations()`` gives (K, N, D)). ``env_is_wrapped`` is False for
    every slot: nothing wraps the copies. For per-copy states read the arrays above.
    """

    def __init__(self, n_copies: int, mask_correction: bool = False,
                 render_mode: str | None = None, **env_kwargs: Any) -> None:
        if not isinstance(n_copies, (int, np.integer)) or isinstance(n_copies, bool) or (
                n_copies < 1):
            raise ConfigError(f"n_copies must be an integer >= 1, got {n_copies!r}")
        if render_mode is not None and render_mode not in RENDER_MODES:
            raise ConfigError(f"render_mode must be None or one of {list(RENDER_MODES)}, got "
                              f"{render_mode!r}")
        if env_kwargs.pop("info_format", "nested") not in ("nested", "flat"):
            raise ConfigError("info_format must be 'nested' or 'flat' (the VecEnv's infos "
                              "are its own either way)")
        self.core = make_core(int(n_copies), **env_kwargs)
        self.scenario = self.core.scenario
        self.render_mode = render_mode
        self.n_copies = int(n_copies)
        self.n_agents = self.scenario.n_agents
        self.agents = [f"agent_{i}" for i in range(self.n_agents)]
        self.mask_correction = bool(mask_correction)
        low, high = observation_bounds(self.scenario, self.core.n_obs_neighbors,
                                       self.core.n_obs_obstacles)
        observation_space = gymnasium.spaces.Box(low, high, dtype=np.float32)
        action_space = gymnasium.spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
        super().__init__(self.n_copies * self.n_agents, observation_space, action_space)
        self.observation_layout = ObservationLayout(self.core.n_obs_neighbors,
                                                    self.core.n_obs_obstacles)
        self._copy_seeds: list[int | None] = [None] * self.n_copies
        self._copy_options: list[dict[str, Any]] = [{} for _ in range(self.n_copies)]
        self._actions: NDArray[Any] = np.zeros((self.num_envs, 2), dtype=np.float32)
        self._obs = np.zeros((self.num_envs, *observation_space.shape), dtype=np.float32)
        self._obs3 = self._obs.reshape(self.n_copies, self.n_agents, -1)  # a view
        self._returns = np.zeros(self.n_copies)
        self._lengths = np.zeros(self.n_copies, dtype=np.int64)
        self._t_start = time.perf_counter()
        self.last_step: BatchStep | None = None
        self.last_safety: dict[str, NDArray[Any]] = {}
        self.last_positions = self.core.positions.copy()
        self.last_velocities = self.core.velocities.copy()

    # -- slots ----------------------------------------------------------------------------------
    def slot(self, copy: int, agent: str) -> int:
        """The slot index of ``agent`` in env copy ``copy``."""
        return copy * self.n_agents + self.agents.index(agent)

    def slot_pair(self, slot: int) -> tuple[int, str]:
        """The (env copy, agent) pair behind ``slot``."""
        copy, a = divmod(slot, self.n_agents)
        return copy, self.agents[a]

    # -- VecEnv API -----------------------------------------------------------------------------
    def reset(self) -> VecEnvObs:
        """Reset every copy (with the seeds set since the last reset)."""
        for c in range(self.n_copies):
            self.core.reset(c, self._copy_seeds[c])
        self._returns[:] = 0.0
        self._lengths[:] = 0
        self._write_observations(self.core.observations())
        self.last_positions = self.core.positions.copy()
        self.last_velocities = self.core.velocities.copy()
        self._reset_seeds()
        self._reset_options()
        return self._obs.copy()

    def step_async(self, actions: NDArray[Any]) -> None:
        """Store the actions, (num_envs, 2), for :meth:`step_wait`."""
        self._actions = np.asarray(actions)

    def step_wait(self) -> VecEnvStepReturn:
        """Step every copy in one core step; reset finished copies (see the module docstring)."""
        core, n = self.core, self.n_agents
        result = core.step(self._commands())
        terminated, truncated = result.terminated, result.truncated
        done = terminated | truncated
        positions = core.positions
        self.last_step = result
        self.last_positions, self.last_velocities = positions.copy(), core.velocities.copy()
        certificates = result.shield.certificates
        costs = core.costs()
        self.last_safety = batch_safety(self.scenario, positions, result.contact_events,
                                        certificates.certified, result.shield.corrections, costs)
        self._returns += result.rewards  # the reward is shared by a copy's agents
        self._lengths += 1
        self._write_observations(core.observations())
        rewards = np.repeat(result.rewards.astype(np.float32), n)
        dones = np.repeat(done, n)
        time_limit = np.repeat(truncated & ~terminated, n).tolist()
        infos: list[dict[str, Any]] = [{"TimeLimit.truncated": t, "cost": cost}
                                       for t, cost in zip(time_limit, costs.ravel().tolist(),
                                                          strict=True)]
        for c, safety in enumerate(safety_dicts(self.last_safety)):
            infos[c * n][SAFETY_KEY] = safety
        ended = np.flatnonzero(done).tolist()
        if ended:
            for c in ended:
                for a in range(n):
                    infos[c * n + a]["terminal_observation"] = self._obs3[c, a].copy()
                infos[c * n]["episode"] = {
                    "r": float(self._returns[c]), "l": int(self._lengths[c]),
                    "t": round(time.perf_counter() - self._t_start, 6)}
                infos[c * n]["is_success"] = bool(terminated[c])
                self._returns[c] = 0.0
                self._lengths[c] = 0
                core.reset(c)
            self._write_observations(batch_observations(
                core.positions[ended], core.velocities[ended], self.scenario,
                core.scaled_corrections[ended], core.n_obs_neighbors, core.n_obs_obstacles),
                ended)
        return self._obs.copy(), rewards, dones, infos

    def close(self) -> None:
        """Close the renderer, if any."""
        self.core.close()

    def seed(self, seed: int | None = None) -> Sequence[int | None]:
        """Seed copy c with ``seed + c`` at the next reset; returns the seed of each slot."""
        if seed is None:  # as SB3's VecEnv: the global generator, which set_random_seed seeds
            seed = int(np.random.randint(0, np.iinfo(np.uint32).max,  # noqa: NPY002
                                         dtype=np.uint32))
        self._copy_seeds = [seed + c for c in range(self.n_copies)]
        return [self._copy_seeds[c] for c in range(self.n_copies) for _ in self.agents]

    def set_options(self, options: list[dict[str, Any]] | dict[str, Any] | None = None) -> None:
        """Reset options for the next reset: one dict for all copies, or a list per copy
        (accepted and, as in ``FormationEnv.reset``, unused)."""
        if options is None:
            options = {}
        if isinstance(options, dict):
            self._copy_options = [deepcopy(options) for _ in range(self.n_copies)]
        elif len(options) == self.n_copies:
            self._copy_options = deepcopy(list(options))
        else:
            raise ValueError(f"options must be a dict or a list of {self.n_copies} dicts (one "
                             f"per env copy), got {len(options)}")

    def _reset_seeds(self) -> None:
        self._copy_seeds = [None] * self.n_copies

    def _reset_options(self) -> None:
        self._copy_options = [{} for _ in range(self.n_copies)]

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """``attr_name`` of the shared core (else of this VecEnv), once per slot in
        ``indices`` (see the class notes)."""
        slots = self._get_indices(indices)
        owner = self.core if hasattr(self.core, attr_name) else self
        value = getattr(owner, attr_name)
        return [value for _ in slots]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        """Set ``attr_name`` on the shared core, for every copy; ``indices`` must cover every
        slot (see the class notes)."""
        slots = set(self._get_indices(indices))
        if slots != set(range(self.num_envs)):
            raise ValueError(f"set_attr({attr_name!r}) sets the core that every env copy "
                             f"shares: pass indices=None (every slot), not {sorted(slots)}")
        setattr(self.core, attr_name, value)

    def env_method(self, method_name: str, *method_args: Any, indices: VecEnvIndices = None,
                   **method_kwargs: Any) -> list[Any]:
        """Call the shared core's ``method_name`` once; its result once per slot."""
        slots = self._get_indices(indices)
        result = getattr(self.core, method_name)(*method_args, **method_kwargs)
        return [result for _ in slots]

    def env_is_wrapped(self, wrapper_class: type[gymnasium.Wrapper],
                       indices: VecEnvIndices = None) -> list[bool]:
        """False for every slot in ``indices``: no wrapper sits around the batched copies."""
        return [False for _ in self._get_indices(indices)]

    def get_images(self) -> Sequence[NDArray[np.uint8] | None]:
        """One rendered frame per env copy (``render_mode="rgb_array"``; else Nones)."""
        if self.render_mode is None:
            return [None] * self.n_copies
        return self.core.frames()

    # -- internals ------------------------------------------------------------------------------
    def _get_indices(self, indices: VecEnvIndices) -> Iterable[int]:
        return list(super()._get_indices(indices))

    def _commands(self) -> NDArray[np.float64]:
        """The stored actions as (K, N, 2) float64 (``core.step`` clips them to [-1, 1], as
        ``FormationEnv`` does); an ActionError names the first slot with a NaN, an inf or an
        entry that is not a real number."""
        actions = action_array(self._actions, (self.num_envs, 2), "one per slot",
                               self._slot_names)
        finite = np.isfinite(actions).all(axis=1)
        if not finite.all():
            slot = int(np.argmin(finite))
            where, agents = self._slot_names(slot)
            diagnose_actions({agents[0]: actions[slot]}, agents, where)
        return actions.reshape(self.n_copies, self.n_agents, 2)

    def _slot_names(self, slot: int) -> tuple[str, list[str]]:
        """The slot's prefix and agent in an ActionError (``ccbf_env.batch.RowNames``)."""
        copy, agent = self.slot_pair(slot)
        return f"slot {slot} (copy {copy}), ", [agent]

    def _write_observations(self, observations: NDArray[np.float32],
                            copies: list[int] | None = None) -> None:
        """Write (K', N, D) observations into the slot buffer (all copies, or ``copies``)."""
        rows: Any = slice(None) if copies is None else copies
        self._obs3[rows] = observations
        if self.mask_correction:
            self._obs3[rows, :, self.observation_layout.correction] = 0.0
