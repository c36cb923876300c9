"""Gymnasium vector envs over the batched core: K formations stepped as one.

``gymnasium.make_vec(id, num_envs=K)`` builds these for the two Gymnasium ids (their
``vector_entry_point``; ``vectorization_mode="vector_entry_point"`` names it, and it is the
default for these ids). Sub-env k is the single env of the same id reset with seed ``seed + k``:
the same observations, rewards, episode ends and certificates, to rounding (the tests check
1e-9), but every step is one array pass over all K * N robots (:mod:`ccbf_env.batch`), with the
shield's solvers run only in the formations that need them.

============================== =================================================================
``ccbf_env/LeaderFormation-v0``  :class:`LeaderFormationVectorEnv`: observation (K, D), action
                                 (K, 2) (each formation's leader; followers get 0).
``ccbf_env/CentralFormation-v0`` :class:`CentralFormationVectorEnv`: observation (K, N * D),
                                 action (K, 2N) (robot i at [2i, 2i + 2)).
============================== =================================================================

Sub-env k is the core's formation k (errors name it so). Autoreset follows Gymnasium 1.x
(``metadata["autoreset_mode"]``): by default ``NEXT_STEP``, where the step after an
episode's end resets that sub-env (its action is ignored; reward 0, terminated and truncated
False) and returns the new episode's first observation;
``autoreset_mode="SameStep"`` resets in the ending step and puts the last observation in
``infos["final_obs"]`` (an object array) and that step's infos in ``infos["final_info"]`` (a
dict of arrays whose masks are the ending sub-envs), as ``SyncVectorEnv`` does;
``"Disabled"`` never resets on its own (``reset(options={"reset_mask": m})`` restarts the
sub-envs where m is True). ``make_vec``'s ``max_episode_steps`` is ``max_cycles``. After a
sub-env's physics diverged (a ``ConfigError`` naming it) every ``step`` raises until
``reset()``.

Infos hold per-formation arrays with a leading K, each with its ``"_<key>"`` mask:
``position``, ``velocity``, ``u_nominal``, ``u_applied`` (K, N, 2), ``contacts`` and ``cost``
(K, N) and the
certificate's fields as ``certificate_<field>`` (K, N) arrays (the keys of
``info_format="flat"``; :class:`ccbf_env.certificates.CertificateArrays`), plus ``contacts_total``
(K,). No per-agent dict is built.

>>> import gymnasium, ccbf_env
>>> envs = gymnasium.make_vec("ccbf_env/CentralFormation-v0", num_envs=4, shield="none")
>>> observations, infos = envs.reset(seed=0)
>>> observations.shape, infos["position"].shape
((4, 126), (4, 3, 2))
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from gymnasium.vector import VectorEnv
from gymnasium.vector.utils import batch_space
from numpy.typing import NDArray

from ccbf_env.actions import action_array
from ccbf_env.certificates import CertificateArrays
from ccbf_env.env import make_core
from ccbf_env.errors import ConfigError
from ccbf_env.observations import observation_bounds

try:  # Gymnasium >= 1.1 names the modes; 1.0 has next-step autoreset only
    from gymnasium.vector import AutoresetMode

    NEXT_STEP, SAME_STEP = AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP
    DISABLED = AutoresetMode.DISABLED
except ImportError:  # pragma: no cover - Gymnasium 1.0
    AutoresetMode = None
    NEXT_STEP, SAME_STEP, DISABLED = "NextStep", "SameStep", "Disabled"

ObsArray = NDArray[np.float32]


def sub_env_seeds(seed: int | list[int | None] | None, num_envs: int) -> list[int | None]:
    """The reset seed of each of ``num_envs`` sub-envs: ``seed + k`` for an int, one per
    sub-env from a list, or None for all (their generators continue)."""
    if seed is None:
        return [None] * num_envs
    if isinstance(seed, (int, np.integer)):
        return [int(seed) + k for k in range(num_envs)]
    seeds = list(seed)
    if len(seeds) != num_envs:
        raise ConfigError(f"seed must be an int, None or a list of {num_envs} seeds (one per "
                          f"sub-env), got {len(seeds)}")
    return seeds


class _FormationVectorEnv(VectorEnv):
    """The shared plumbing of the two views: the core, seeding, autoreset and infos."""

    metadata = {"render_modes": ["rgb_array"], "autoreset_mode": NEXT_STEP}

    def __init__(self, num_envs: int = 1, render_mode: str | None = None,
                 autoreset_mode: Any = NEXT_STEP, **kwargs: Any) -> None:
        if not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ConfigError(f"num_envs must be an integer >= 1, got {num_envs!r}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ConfigError(f"render_mode must be None or one of "
                              f"{self.metadata['render_modes']}, got {render_mode!r}")
        mode = _autoreset_mode(autoreset_mode)
        steps = kwargs.pop("max_episode_steps", None)  # make_vec's name for max_cycles
        if steps is not None:
            if kwargs.get("max_cycles") not in (None, steps):
                raise ConfigError(f"max_episode_steps={steps} and max_cycles="
                                  f"{kwargs['max_cycles']} disagree; give one")
            kwargs["max_cycles"] = steps
        info_format = kwargs.pop("info_format", "flat")
        if info_format != "flat":
            raise ConfigError("the vector envs' infos are flat per-formation arrays; "
                              f"info_format must be 'flat', got {info_format!r}")
        self.core = make_core(int(num_envs), **kwargs)
        self.scenario = self.core.scenario
        self.num_envs = int(num_envs)
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "autoreset_mode": mode,
                         "render_fps": round(1.0 / self.scenario.dt)}
        n = self.scenario.n_agents
        self.n_agents = n
        low, high = observation_bounds(self.scenario, self.core.n_obs_neighbors,
                                       self.core.n_obs_obstacles)
        self.agent_observation_space = gymnasium.spaces.Box(low, high, dtype=np.float32)
        self._build_spaces()
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._autoreset = np.zeros(self.num_envs, dtype=bool)
        self._diverged = False
        self._reset_certificate = {key: value[0] for key, value in
                                   CertificateArrays.unfiltered((1, n)).flat().items()}

    # -- the view -------------------------------------------------------------------------------
    def _build_spaces(self) -> None:
        raise NotImplementedError

    def _view(self, observations: ObsArray) -> ObsArray:
        """This view's (K, ...) observation from the core's (K, N, D)."""
        raise NotImplementedError

    def _commands(self, actions: Any) -> NDArray[np.float64]:
        """(K, N, 2) commands in [-1, 1] from this view's actions."""
        raise NotImplementedError

    # -- VectorEnv API --------------------------------------------------------------------------
    def reset(self, *, seed: int | list[int | None] | None = None,
              options: dict[str, Any] | None = None) -> tuple[ObsArray, dict[str, Any]]:
        """Reset the sub-envs; ``seed`` an int (sub-env k gets ``seed + k``), a list of K
        seeds, or None (the generators continue). ``options={"reset_mask": m}`` (a (K,) bool
        array, as Gymnasium 1.x) resets only the sub-envs where m is True; the infos' masks
        say which. Other options are accepted, unused."""
        seeds = sub_env_seeds(seed, self.num_envs)
        mask = np.ones(self.num_envs, dtype=bool)
        if options is not None and options.get("reset_mask") is not None:
            mask = np.asarray(options["reset_mask"])
            if mask.shape != (self.num_envs,) or mask.dtype != np.bool_:
                raise ConfigError(f"options['reset_mask'] must be a ({self.num_envs},) bool "
                                  f"array, got {mask!r}")
        super().reset(seed=seed if isinstance(seed, (int, np.integer)) else None)
        for k in np.nonzero(mask)[0].tolist():
            self.core.reset(k, seeds[k])
        self._autoreset[mask] = False
        if mask.all():
            self._diverged = False
        return self._view(self.core.observations()), self._infos(None, mask, mask)

    def step(self, actions: Any) -> tuple[ObsArray, NDArray[np.float64], NDArray[np.bool_],
                                          NDArray[np.bool_], dict[str, Any]]:
        """One control period of every sub-env (autoreset: see the module docstring)."""
        if self._diverged:
            raise RuntimeError("a sub-env's physics diverged in an earlier step (the "
                               "ConfigError said which); call reset()")
        core = self.core
        restarting = self._autoreset.copy()
        # Checked before anything resets: an ActionError leaves every sub-env as it was.
        commands = core.checked_actions(self._commands(actions), ~restarting)
        for k in np.nonzero(restarting)[0].tolist():
            core.reset(k)
        try:
            result = core.step(commands, active=~restarting)
        except ConfigError:
            self._diverged = True
            raise
        rewards = np.where(restarting, 0.0, result.rewards)
        terminated = result.terminated & ~restarting
        truncated = result.truncated & ~restarting
        done = terminated | truncated
        observations = core.observations()
        every = np.ones(self.num_envs, dtype=bool)
        infos = self._infos(result.shield.certificates, restarting, every)
        mode = self.metadata["autoreset_mode"]
        if mode == SAME_STEP and done.any():
            final_obs = np.empty(self.num_envs, dtype=object)
            final_info = {key: value for key, value in infos.items() if not key.startswith("_")}
            final_info.update({f"_{key}": done.copy() for key in list(final_info)})
            for k in np.nonzero(done)[0].tolist():
                final_obs[k] = self._view(observations[k:k + 1])[0]
                core.reset(k)
            observations = core.observations()
            infos = self._infos(result.shield.certificates, done, every)
            infos.update(final_obs=final_obs, _final_obs=done.copy(), final_info=final_info,
                         _final_info=done.copy())
        elif mode == NEXT_STEP:
            self._autoreset = done
        return self._view(observations), rewards, terminated, truncated, infos

    def render(self) -> tuple[NDArray[np.uint8], ...] | None:
        """One (H, W, 3) frame per sub-env (``render_mode="rgb_array"``)."""
        if self.render_mode is None:
            gymnasium.logger.warn("render() called without a render_mode; pass "
                                  "render_mode='rgb_array' at construction")
            return None
        return tuple(self.core.frames())

    def close_extras(self, **kwargs: Any) -> None:
        """Close the renderer, if any."""
        core = getattr(self, "core", None)  # None when __init__ raised; __del__ still closes
        if core is not None:
            core.close()

    # -- internals ------------------------------------------------------------------------------
    def _infos(self, certificates: CertificateArrays | None, fresh: NDArray[np.bool_],
               present: NDArray[np.bool_]) -> dict[str, Any]:
        """Per-formation info arrays; the ``fresh`` sub-envs (just reset) get reset infos;
        ``present`` is every key's ``_key`` mask."""
        core = self.core
        infos: dict[str, Any] = {
            "position": core.positions.copy(), "velocity": core.velocities.copy(),
            "u_nominal": core.u_nominal.copy(), "u_applied": core.u_applied.copy(),
            "contacts": core.contacts(), "cost": core.costs(),
            "contacts_total": np.array([core.contacts_total(k) for k in range(self.num_envs)]),
        }
        flat = {} if certificates is None else certificates.flat()
        for key, reset_value in self._reset_certificate.items():
            if key in flat:
                value = flat[key].copy()
                value[fresh] = reset_value
            else:
                value = np.broadcast_to(reset_value, (self.num_envs, *reset_value.shape)).copy()
            infos[key] = value
        infos["contacts"][fresh] = 0
        for key in list(infos):
            infos[f"_{key}"] = present.copy()
        return infos


def _autoreset_mode(mode: Any) -> Any:
    """The autoreset mode for ``mode`` (an AutoresetMode or its value)."""
    for known in (NEXT_STEP, SAME_STEP, DISABLED):
        if mode == known or getattr(known, "value", known) == mode:
            return known
    raise ConfigError(f"autoreset_mode must be NextStep, SameStep or Disabled, got {mode!r}")


class LeaderFormationVectorEnv(_FormationVectorEnv):
    """K copies of ``ccbf_env/LeaderFormation-v0``: the policy commands each formation's
    leader. Action (K, 2) times ``u_max`` [N]; observation the leaders' (K, D)."""

    def _build_spaces(self) -> None:
        self.single_observation_space = self.agent_observation_space
        self.single_action_space = gymnasium.spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
        self._leader_commands = np.zeros((self.num_envs, self.n_agents, 2))

    def _view(self, observations: ObsArray) -> ObsArray:
        return observations[:, 0].copy()

    def _commands(self, actions: Any) -> NDArray[np.float64]:
        self._leader_commands[:, 0] = action_array(actions, (self.num_envs, 2), "num_envs, xy",
                                                   self._row_names)
        return self._leader_commands.copy()

    def _row_names(self, k: int) -> tuple[str, list[str]]:
        """Sub-env k's prefix and its one commanded agent, the leader, in an ActionError."""
        return self.core.row_names(k)[0], ["agent_0"]


class CentralFormationVectorEnv(_FormationVectorEnv):
    """K copies of ``ccbf_env/CentralFormation-v0``: one policy commands every robot. Action
    (K, 2N), robot i at [2i, 2i + 2); observation the agents' observations concatenated,
    (K, N * D)."""

    def _build_spaces(self) -> None:
        single, n = self.agent_observation_space, self.n_agents
        self.single_observation_space = gymnasium.spaces.Box(
            np.tile(single.low, n), np.tile(single.high, n), dtype=np.float32)
        self.single_action_space = gymnasium.spaces.Box(-1.0, 1.0, (2 * n,), dtype=np.float32)

    def _view(self, observations: ObsArray) -> ObsArray:
        return observations.reshape(observations.shape[0], -1)

    def _commands(self, actions: Any) -> NDArray[np.float64]:
        checked = action_array(actions, (self.num_envs, 2 * self.n_agents), "num_envs, 2 N",
                               self.core.row_names)
        return checked.reshape(self.num_envs, self.n_agents, 2)

