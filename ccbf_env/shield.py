"""The safety shield: nominal commands in, certified commands out, usable with any simulator.

>>> import numpy as np
>>> from ccbf_env import SafetyShield, make_scenario
>>> scen = make_scenario("paper")
>>> shield = SafetyShield(scen, mode="collaborative")
>>> u_nom = np.zeros((3, 2)); u_nom[0] = scen.leader_command
>>> out = shield.filter(scen.initial_positions, scen.initial_velocities, u_nom)
>>> out.u_applied.shape, out.certificates[0].certified
((3, 2), True)

Outside the bundled environments the shield needs no Scenario: a
:class:`~ccbf_env.cbf.params.ShieldSetting` of the formation model, the barrier parameters and
the obstacles is enough.

>>> from ccbf_env import BarrierParams, FormationModel, ShieldSetting
>>> model = FormationModel.complete(mass=[1.0, 1.0], spring_constant=5.0, rest_length=2.0,
...                                 damping=1.0, u_max=10.0)
>>> setting = ShieldSetting(model, BarrierParams(5.0, 5.0, 5.0, tau=0.01,
...                                              agent_safety_distance=1.0),
...                         obstacles=[[3.0, 0.0, 1.0]])
>>> out = SafetyShield(setting, "centralized").filter(
...     [[1.2, 0.0], [-0.8, 0.0]], [[3.0, 0.0], [3.0, 0.0]], np.zeros((2, 2)))
>>> bool(out.corrections[0, 0] > 0), out.certified  # the front robot brakes
(True, True)

Many formations of one setting at once: :class:`ShieldBatch` builds every robot's rows in one
array pass and runs a mode's solvers only in the formations that need them; formation k's output
equals that of a SafetyShield given formation k alone.

>>> from ccbf_env.shield import ShieldBatch
>>> batch = ShieldBatch(scen, "collaborative", n_formations=8)
>>> P = np.repeat(scen.initial_positions[None], 8, axis=0)
>>> out = batch.filter(P, np.zeros_like(P), np.repeat(u_nom[None], 8, axis=0))
>>> out.u_applied.shape, bool(out.certificates.certified.all())
((8, 3, 2), True)

Units: positions [m], velocities [m/s], commands and corrections [N] (forces added on top of
the formation's spring-damper force). ``u_applied = u_nominal - correction``.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ccbf_env.cbf.config import PRESETS, ShieldConfig
from ccbf_env.cbf.constraints import BatchRows, ConstraintBuilder
from ccbf_env.cbf.params import FormationSetting
from ccbf_env.certificates import (
    CAPPED_CODE,
    STALLED_CODE,
    STATE_FAILURE_CODES,
    Certificate,
    CertificateArrays,
)
from ccbf_env.errors import ConfigError, ShieldWarning
from ccbf_env.modes import FormationState, get_mode

FloatArray = NDArray[np.float64]


@dataclass
class ShieldOutput:
    """Result of one :meth:`SafetyShield.filter` call.

    Attributes
    ----------
    u_applied : (N, 2) commands to apply [N].
    corrections : (N, 2) u_nominal - u_applied [N].
    certificates : one :class:`Certificate` per agent.
    timings : wall time of this call [s]: ``"rows"`` (building every agent's rows),
        ``"solve"`` (the mode's LPs, QPs and messages) and ``"total"`` (the whole call).
    """

    u_applied: NDArray[np.float64]
    corrections: NDArray[np.float64]
    certificates: list[Certificate]
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def certified(self) -> bool:
        """Every agent is certified."""
        return all(c.certified for c in self.certificates)


@dataclass
class BatchShieldOutput:
    """Result of one :meth:`ShieldBatch.filter` call: :class:`ShieldOutput` with a leading K.

    ``u_applied``, ``corrections`` (K, N, 2) [N]; ``certificates`` the
    :class:`CertificateArrays`; ``timings`` as in :class:`ShieldOutput`, for the whole batch.
    """

    u_applied: NDArray[np.float64]
    corrections: NDArray[np.float64]
    certificates: CertificateArrays
    timings: dict[str, float] = field(default_factory=dict)


def resolve_config(config: ShieldConfig | str | None) -> ShieldConfig:
    """A ShieldConfig from an instance, a preset name (``"default"``, ``"paper_literal"``,
    ``"negotiation_plus"``, ``"input_aware"``) or None."""
    if config is None:
        return ShieldConfig()
    if isinstance(config, ShieldConfig):
        return config
    if isinstance(config, str) and config in PRESETS:
        return PRESETS[config]()
    raise ConfigError(f"shield config must be a ShieldConfig or one of {sorted(PRESETS)}, "
                      f"got {config!r}")


def validated_state(n: int, **arrays: Any) -> list[NDArray[np.float64]]:
    """The named (..., n, 2) arrays as float64; a ConfigError names the array and the agent if
    a shape is wrong or an entry is not finite."""
    out = []
    for name, value in arrays.items():
        arr = np.asarray(value, dtype=np.float64)
        if arr.shape[-2:] != (n, 2):
            raise ConfigError(f"{name} must have shape ({n}, 2), got {arr.shape}")
        finite = np.isfinite(arr).all(axis=-1)
        if not finite.all():
            where = np.argwhere(~finite)[0]
            bad = arr[tuple(where)]
            prefix = f"formation {where[0]}: " if arr.ndim == 3 else ""
            raise ConfigError(f"{prefix}{name} of agent_{where[-1]} is not finite: {bad}")
        out.append(arr)
    return out


class ShieldBatch:
    """The shields of K formations of one setting: one array pass builds every robot's rows,
    then each formation is decided alone, and only where a solver is needed.

    A formation whose nominal commands are admissible as they stand (every robot's u = 0 keeps
    its box and rows, and, for the joint modes, no capability row is negative) gets the
    certificate its mode gives that case without any Python per robot. In the others, the
    independent and collaborative modes are decided robot by robot from the batch's rows
    (:mod:`ccbf_env.cbf.screen`: each robot's own QP, the negotiation's first capability
    check), and a formation where some robot has a deficit, or any formation of the joint
    modes, runs its mode's :meth:`~ccbf_env.modes.Mode.decide` on its own
    :class:`StepProblems`, with its own message-fault generator and warm start. Formation k's
    output equals that of a :class:`SafetyShield` given formation k alone.

    Parameters
    ----------
    setting, mode, config : as :class:`SafetyShield`.
    n_formations : K.
    """

    def __init__(self, setting: FormationSetting, mode: str = "collaborative",
                 config: ShieldConfig | str | None = None, n_formations: int = 1) -> None:
        mode_impl = get_mode(mode)
        if not isinstance(n_formations, (int, np.integer)) or n_formations < 1:
            raise ConfigError(f"n_formations must be an integer >= 1, got {n_formations!r}")
        self.model = setting.model
        self.mode = mode
        self._mode = mode_impl
        self.config = resolve_config(config)
        mode_impl.validate(self.config, self.model)
        self._builder = ConstraintBuilder.from_setting(setting, self.config)
        n_neighbors = [len(nb) for nb in self._builder.neighbors]
        self.states = [FormationState(n_neighbors, self.config.comm_seed)
                       for _ in range(int(n_formations))]
        # The "none" mode's certificates never change: copied each step.
        self._unfiltered = CertificateArrays.unfiltered((len(self.states), self.model.n_agents))

    @property
    def n_formations(self) -> int:
        return len(self.states)

    def reset(self, k: int, seed: int | None = None) -> None:
        """Start formation k's episode (see :meth:`SafetyShield.reset`)."""
        self.states[k].reset(seed)

    def filter(self, positions: NDArray, velocities: NDArray,
               u_nominal: NDArray) -> BatchShieldOutput:
        """Certified commands of every formation; arrays (K, N, 2), validated as in
        :meth:`SafetyShield.filter` (a ConfigError names the formation and the agent)."""
        n, k_all = self.model.n_agents, self.n_formations
        for name, value in (("positions", positions), ("velocities", velocities),
                            ("u_nominal", u_nominal)):
            shape = np.shape(value)
            if shape != (k_all, n, 2):
                raise ConfigError(f"{name} must have shape ({k_all}, {n}, 2) (formations, "
                                  f"robots, xy), got {shape}")
        P, V, U_nom = validated_state(n, positions=positions, velocities=velocities,
                                  u_nominal=u_nominal)
        return self.certify(P, V, U_nom, warn_skip=2)

    def certify(self, P: FloatArray, V: FloatArray, U_nom: FloatArray,
                active: NDArray[np.bool_] | None = None, warn_skip: int = 1,
                ) -> BatchShieldOutput:
        """:meth:`filter` for arrays already known to be (K, N, 2) finite float64 (the
        batched core's own state): nothing is checked. Formations where ``active`` (K,) is
        False are not decided (no solver, no message draw, no count): their commands pass
        unchanged with the default certificate. A :class:`ShieldWarning` is attributed to the
        frame ``warn_skip`` levels above this call (1: its caller)."""
        start = time.perf_counter()
        n, k_all = self.model.n_agents, self.n_formations
        if not self._mode.filters:
            return BatchShieldOutput(U_nom.copy(), np.zeros(U_nom.shape), self._unfiltered.copy(),
                                     {"rows": 0.0, "solve": 0.0,
                                      "total": time.perf_counter() - start})
        certs = CertificateArrays(self.mode, (k_all, n))
        rows = self._builder.build_batch(P, V, U_nom)
        built = time.perf_counter()
        certs.arrays["n_constraints"][:] = rows.n_rows
        has_rows = rows.n_rows > 0
        certs.arrays["has_min_h"][:] = has_rows
        certs.arrays["min_h"][:] = np.where(has_rows, rows.min_h, 0.0)
        self._solve(rows, certs, active)
        self._check_states(rows, certs, active)
        solved = time.perf_counter()
        self._count(certs, active, warn_skip + 2)
        corrections = certs.arrays["correction"]
        timings = {"rows": built - start, "solve": solved - built,
                   "total": time.perf_counter() - start}
        return BatchShieldOutput(U_nom - corrections, corrections.copy(), certs, timings)

    @staticmethod
    def _check_states(rows: BatchRows, certs: CertificateArrays,
                      active: NDArray[np.bool_] | None) -> None:
        """Uncertify every robot whose state lies outside a set its rows keep invariant
        (:meth:`BatchRows.state_failures`); that failure is the one reported."""
        codes, messages = rows.state_failures()
        if not messages:
            return
        a, n = certs.arrays, codes.shape[1]
        if active is not None:
            codes[~active] = 0
            messages = {g: text for g, text in messages.items() if active[g // n]}
        failing = codes > 0
        a["certified"][failing] = False
        a["failure"][failing] = STATE_FAILURE_CODES[codes[failing]]
        for g, text in messages.items():
            key = (g // n, g % n)
            earlier = certs.messages_text.get(key)
            certs.messages_text[key] = text if earlier is None else f"{text}; {earlier}"

    def _solve(self, rows: BatchRows, certs: CertificateArrays,
               active: NDArray[np.bool_] | None) -> None:
        """Run the mode in the formations that need a solver; write their certificates."""
        needs = self._mode.needs_solver(rows, certs, self.config)
        if active is not None:
            needs = needs & active
        self._mode.solve(rows, certs, np.nonzero(needs)[0], self.states, self.config,
                         self.model.mass)

    def _count(self, certs: CertificateArrays, active: NDArray[np.bool_] | None,
               stacklevel: int) -> None:
        """Update every formation's ``episode_stats``; warn at a formation's first uncertified
        step of its episode."""
        a = certs.arrays
        fallbacks = (a["fallback"] != 0).sum(axis=1).tolist()
        termination = a["termination"][:, 0].tolist()
        uncertified = (~a["certified"]).any(axis=1).tolist()
        for k, state in enumerate(self.states):
            if active is not None and not active[k]:
                continue
            stats = state.episode_stats
            stats["steps"] += 1
            stats["fallbacks"] += fallbacks[k]
            stats["capped_steps"] += termination[k] == CAPPED_CODE
            stats["stalled_steps"] += termination[k] == STALLED_CODE
            if not uncertified[k]:
                continue
            stats["uncertified_steps"] += 1
            if stats["warnings"] == 0:
                stats["warnings"] = 1
                i = int(np.argmin(a["certified"][k]))
                c = certs.dicts(k)[i]
                reason = (f"fallback {c['fallback']!r}" if c["failure"] == "fallback" else
                          f"negotiation ended: {c['termination']}"
                          if c["failure"] == "unsettled" else c["failure"])
                where = f"formation {k}: " if self.n_formations > 1 else ""
                warnings.warn(ShieldWarning(
                    f"{where}{self.mode} shield could not certify agent_{i} at step "
                    f"{stats['steps']} ({reason}{': ' + c['message'] if c['message'] else ''}"
                    "); later uncertified steps this episode are counted in "
                    "shield.episode_stats, not warned"), stacklevel=stacklevel)


class CustomShieldBatch:
    """A one-formation :class:`ShieldBatch` over any object with :class:`SafetyShield`'s
    ``filter`` and ``reset`` (a custom shield set as ``env.shield``)."""

    n_formations = 1

    def __init__(self, shield: Any, model: Any) -> None:
        self.shield, self.model = shield, model

    def reset(self, k: int, seed: int | None = None) -> None:
        self.shield.reset(seed)

    def certify(self, positions: NDArray, velocities: NDArray, u_nominal: NDArray,
                active: NDArray[np.bool_] | None = None, warn_skip: int = 1,
                ) -> BatchShieldOutput:
        """The custom shield's ``filter`` on the one formation, as :meth:`ShieldBatch.certify`
        gives it (``active`` and ``warn_skip`` do not apply: the custom shield warns itself)."""
        out = self.shield.filter(positions[0], velocities[0], u_nominal[0])
        certs = CertificateArrays.from_certificates(list(out.certificates))
        return BatchShieldOutput(np.asarray(out.u_applied, dtype=np.float64)[None],
                                 np.asarray(out.corrections, dtype=np.float64)[None], certs,
                                 dict(out.timings))


class SafetyShield:
    """Certify nominal commands for a formation (docs/math.md §3.3, §6).

    Parameters
    ----------
    setting : the formation model, barrier parameters and obstacles: a
        :class:`~ccbf_env.scenarios.Scenario` or a :class:`~ccbf_env.cbf.params.ShieldSetting`.
    mode : ``"collaborative"`` (the paper's algorithm), ``"independent"`` (per-robot CBF-QP, no
        communication), ``"centralized"`` (one QP over every robot), ``"distributed"`` (the
        centralized optimum reached with neighbour messages, docs/math.md §9) or ``"none"``.
    config : a :class:`ShieldConfig` or a preset name; default ``ShieldConfig()``.

    One formation's :class:`ShieldBatch`; many formations at once: use that class.
    """

    def __init__(self, setting: FormationSetting, mode: str = "collaborative",
                 config: ShieldConfig | str | None = None) -> None:
        #: The one-formation :class:`ShieldBatch` doing the work (the env's core steps it).
        self.batch = ShieldBatch(setting, mode, config, 1)
        self.model, self.mode, self.config = self.batch.model, mode, self.batch.config

    @classmethod
    def of(cls, batch: ShieldBatch) -> SafetyShield:
        """The SafetyShield over an existing one-formation :class:`ShieldBatch` (shared)."""
        if batch.n_formations != 1:
            raise ConfigError(f"SafetyShield.of needs a one-formation ShieldBatch, got "
                              f"{batch.n_formations} formations")
        shield = cls.__new__(cls)
        shield.batch = batch
        shield.model, shield.mode, shield.config = batch.model, batch.mode, batch.config
        return shield

    @property
    def episode_stats(self) -> dict[str, int]:
        """Steps filtered, steps with any uncertified agent, agent-steps with a fallback,
        steps that hit the round cap or stalled, and warnings issued, since the last reset."""
        return self.batch.states[0].episode_stats

    def reset(self, seed: int | None = None) -> None:
        """Start an episode: zero :attr:`episode_stats`, re-arm the warning, and reseed the
        message-fault generator with ``seed``.

        Without a seed the generator continues, as Gymnasium's ``np_random`` does, so episodes
        after automatic resets draw new faults (the generator starts from ``config.comm_seed``).
        Only the distributed mode keeps state between steps: its ADMM iterates, which warm-start
        the next step and are cleared here.
        """
        self.batch.reset(0, seed)

    def filter(self, positions: NDArray, velocities: NDArray, u_nominal: NDArray) -> ShieldOutput:
        """Certified commands for nominal forces ``u_nominal`` [N] at the given state.

        Parameters
        ----------
        positions : (N, 2) [m]; velocities : (N, 2) [m/s]; u_nominal : (N, 2) [N].

        Raises
        ------
        ConfigError
            If an array has the wrong shape or a non-finite entry (the agent is named).
        """
        n = self.model.n_agents
        P, V, U_nom = validated_state(n, positions=positions, velocities=velocities,
                                  u_nominal=u_nominal)
        for name, arr in (("positions", P), ("velocities", V), ("u_nominal", U_nom)):
            if arr.shape != (n, 2):
                raise ConfigError(f"{name} must have shape ({n}, 2), got {arr.shape}")
        out = self.batch.certify(P[None], V[None], U_nom[None], warn_skip=2)
        return ShieldOutput(out.u_applied[0], out.corrections[0],
                            out.certificates.certificates(0), out.timings)
