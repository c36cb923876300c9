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

Units: positions [m], velocities [m/s], commands and corrections [N] (forces added on top of
the formation's spring-damper force). ``u_applied = u_nominal - correction``.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from ccbf_env.cbf.centralized import centralized_commands
from ccbf_env.cbf.config import PRESETS, ShieldConfig
from ccbf_env.cbf.constraints import ConstraintBuilder, StepProblems
from ccbf_env.cbf.distributed import WarmStart, distributed_commands
from ccbf_env.cbf.negotiation import FinalCommand, negotiate, own_rows_command
from ccbf_env.cbf.params import FormationSetting
from ccbf_env.errors import ConfigError, ShieldWarning

# The command of an agent whose nominal already satisfies its box and every own row.
_ZERO = FinalCommand(np.zeros(2), True, None)

ShieldMode = Literal["none", "independent", "centralized", "collaborative", "distributed"]
SHIELD_MODES: tuple[str, ...] = ("none", "independent", "centralized", "collaborative",
                                 "distributed")


@dataclass
class Certificate:
    """What the shield guarantees for one agent at one step.

    Attributes
    ----------
    mode : the shield mode that produced it.
    certified : converged, the final QP was feasible with every constraint (no fallback), and
        every neighbour that committed to this agent kept its commitment. With the default
        ``retain_share_row=False`` the second-order rows hold at the agent's capability point
        u_i*, not necessarily at the command applied (docs/math.md §3.3); the first-order rows and
        the box always hold at the applied command.
    converged : the negotiation ended with no deficit left (always True without one).
    termination : how the negotiation ended: ``"converged"``, ``"stalled"`` (a fixed point
        with a deficit left: no round could change anything) or ``"round_cap"``.
        ``"distributed"``: certified means the applied command satisfies every coupled row
        (a round the safeguard accepted, applied by the agent and all its neighbours), even
        when the iteration was cut short; ``converged`` says it also reached the optimum.
    feasible : the final QP with every constraint had a solution.
    rounds : negotiation rounds in which messages were exchanged (§8.3 P5).
    rounds_checked : rounds evaluated, including the final check round.
    gamma : capability gamma* of the agent's last max-min LP, or the smallest capability row at
        its compromise point (None when no LP was needed or no rows).
    min_h : smallest barrier value h = d^2 - (r + safety_margin)^2 over the sensed obstacles and
        robots (None if none).
    correction : (2,) safety correction [N]; applied = nominal - correction.
    fallback : None, ``"drop_neighbor_constraints"``, ``"drop_second_order"`` (centralized),
        ``"box_only"`` or ``"least_violation"`` (see :class:`ShieldConfig`).
    messages : messages this agent sent and received this step.
    requests_sent, requests_received : requests this agent sent to and got from neighbours.
    compromises : times this agent answered requests with a compromise point.
    n_constraints : first-order rows the agent enforced (sensed obstacles and robots).
    messages_sent : negotiation messages this agent sent (requests and adjustments).
    messages_lost : messages this agent sent that the faulty bus dropped (fault injection).
    iterations : ADMM rounds run (``"distributed"``; 0 when u = 0 was admissible for all).
    primal_residual, dual_residual : the agent's last ADMM residuals [m/s^2] (``"distributed"``,
        None otherwise or when no round ran).
    message : why a solve failed, when one did (the backend's words), else "".
    """

    mode: str
    certified: bool = True
    converged: bool = True
    termination: str = "converged"
    feasible: bool = True
    rounds: int = 0
    rounds_checked: int = 0
    gamma: float | None = None
    min_h: float | None = None
    correction: NDArray[np.float64] = field(default_factory=lambda: np.zeros(2))
    fallback: str | None = None
    messages: int = 0
    requests_sent: int = 0
    requests_received: int = 0
    compromises: int = 0
    n_constraints: int = 0
    messages_sent: int = 0
    messages_lost: int = 0
    iterations: int = 0
    primal_residual: float | None = None
    dual_residual: float | None = None
    message: str = ""

    def to_dict(self) -> dict[str, Any]:
        """Plain-Python form for infos and JSON (the correction as a float64 array)."""
        return {
            "mode": self.mode, "certified": bool(self.certified),
            "converged": bool(self.converged), "termination": self.termination,
            "feasible": bool(self.feasible),
            "rounds": int(self.rounds), "rounds_checked": int(self.rounds_checked),
            "gamma": _optional_float(self.gamma), "min_h": _optional_float(self.min_h),
            "correction": np.asarray(self.correction, dtype=np.float64).copy(),
            "fallback": self.fallback, "messages": int(self.messages),
            "requests_sent": int(self.requests_sent),
            "requests_received": int(self.requests_received),
            "compromises": int(self.compromises), "n_constraints": int(self.n_constraints),
            "messages_sent": int(self.messages_sent), "messages_lost": int(self.messages_lost),
            "iterations": int(self.iterations),
            "primal_residual": _optional_float(self.primal_residual),
            "dual_residual": _optional_float(self.dual_residual),
            "message": self.message,
        }


def _optional_float(value: float | None) -> float | None:
    return None if value is None else float(value)


@dataclass
class ModeOutcome:
    """What a shield mode decided at one step, before the certificates are written.

    ``uncertified``: agents that cannot be certified whatever their final QP gave, and why
    (their rows counted on a neighbour that did not keep its part, or nobody could help).
    ``extras``: per-agent certificate fields the mode reports (messages, gamma, ...).
    ``needs_convergence``: a command certifies only if the iteration converged (the
    negotiation); the distributed mode's accepted rounds are safe whether or not it converged.
    """

    commands: list[FinalCommand]
    termination: str = "converged"
    rounds: int = 0
    rounds_checked: int = 0
    uncertified: dict[int, str] = field(default_factory=dict)
    extras: list[dict[str, Any]] | None = None
    needs_convergence: bool = True


def independent_outcome(step: StepProblems, config: ShieldConfig) -> ModeOutcome:
    """Per-robot CBF-QP over the box and the own rows: no communication."""
    commands = []
    for i in range(len(step)):
        if step.zero_admissible[i]:
            commands.append(_ZERO)
            continue
        commands.append(own_rows_command(step.problem(i), config))
    return ModeOutcome(commands)


def centralized_outcome(step: StepProblems, config: ShieldConfig) -> ModeOutcome:
    """One joint QP over every robot (:mod:`ccbf_env.cbf.centralized`)."""
    if np.all(step.zero_admissible & step.q_nonnegative):
        return ModeOutcome([_ZERO] * len(step))
    return ModeOutcome(centralized_commands(step.problems(), config))


def collaborative_outcome(step: StepProblems, config: ShieldConfig,
                          rng: np.random.Generator) -> ModeOutcome:
    """The paper's request/adjustment negotiation (:mod:`ccbf_env.cbf.negotiation`)."""
    if (config.capability_lp == "recommended"
            and np.all(step.zero_admissible & step.q_nonnegative)):
        # Nobody can have a deficit in round 1 (gamma* >= min q >= 0 at u = 0): the
        # negotiation ends after its check round with every nominal command admissible.
        return ModeOutcome([_ZERO] * len(step), rounds_checked=1)
    result = negotiate(step.problems(), config, rng)
    commands = [agent.final_command() for agent in result.agents]
    # A responder in a fallback may not keep what it committed: its requesters' rows
    # counted on it, so they are not certified either.
    uncertified = {k: "a neighbour could not keep its commitment"
                   for agent, cmd in zip(result.agents, commands, strict=True)
                   if cmd.fallback is not None for k in agent.commitments}
    uncertified.update({agent.problem.agent: "a deficit and no formation neighbour to ask"
                        for agent in result.agents if agent.unhelped})
    extras = [{"gamma": agent.gamma, "requests_sent": agent.requests_sent,
               "requests_received": agent.requests_received, "compromises": agent.compromises,
               **result.bus.traffic(i)}
              for i, agent in enumerate(result.agents)]
    return ModeOutcome(commands, result.termination, result.rounds, result.rounds_checked,
                       uncertified, extras)


def distributed_outcome(step: StepProblems, config: ShieldConfig, warm: list[WarmStart],
                        rng: np.random.Generator) -> ModeOutcome:
    """The centralized optimum by consensus ADMM between neighbours
    (:mod:`ccbf_env.cbf.distributed`); ``warm`` is updated in place for the next step."""
    result = distributed_commands(step, config, warm, rng)
    warm[:] = result.warm
    ran = result.iterations > 0
    extras = [{"iterations": result.iterations,
               "primal_residual": result.primal_residual[i] if ran else None,
               "dual_residual": result.dual_residual[i] if ran else None,
               **result.bus.traffic(i)}
              for i in range(len(step))]
    return ModeOutcome(result.commands, result.termination, result.iterations,
                       result.iterations, extras=extras, needs_convergence=False)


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
    """

    def __init__(self, setting: FormationSetting, mode: str = "collaborative",
                 config: ShieldConfig | str | None = None) -> None:
        if mode not in SHIELD_MODES:
            raise ConfigError(f"unknown shield {mode!r}; choose from {list(SHIELD_MODES)}")
        self.model = setting.model
        self.mode = mode
        self.config = resolve_config(config)
        if self.config.formation_stop_row:
            complete = bool(np.all(self.model.graph | np.eye(self.model.n_agents, dtype=bool)))
            if mode not in ("centralized", "distributed") or (
                    mode == "distributed" and not complete):
                raise ConfigError(
                    f"formation_stop_row couples every robot of the formation: the centralized "
                    f"shield enforces it, the distributed one on a complete formation graph "
                    f"only (every robot a neighbour of every other), not {mode!r}"
                    + ("" if complete else " on this graph"))
        self._builder = ConstraintBuilder.from_setting(setting, self.config)
        self._comm_rng = np.random.default_rng(self.config.comm_seed)
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        """Start an episode: zero :attr:`episode_stats`, re-arm the warning, and reseed the
        message-fault generator with ``seed``.

        Without a seed the generator continues, as Gymnasium's ``np_random`` does, so episodes
        after automatic resets draw new faults (the generator starts from ``config.comm_seed``).
        Only the distributed mode keeps state between steps: its ADMM iterates, which warm-start
        the next step and are cleared here.
        """
        self._warm = [WarmStart.zeros(len(nb)) for nb in self._builder.neighbors]
        if seed is not None:
            self._comm_rng = np.random.default_rng(seed)
        #: steps filtered, steps with any uncertified agent, agent-steps with a fallback,
        #: steps that hit the round cap or stalled, and warnings issued, since the last reset.
        self.episode_stats = {"steps": 0, "uncertified_steps": 0, "fallbacks": 0,
                              "capped_steps": 0, "stalled_steps": 0, "warnings": 0}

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
        start = time.perf_counter()
        n = self.model.n_agents
        arrays = {}
        for name, value in (("positions", positions), ("velocities", velocities),
                            ("u_nominal", u_nominal)):
            arr = np.asarray(value, dtype=np.float64)
            if arr.shape != (n, 2):
                raise ConfigError(f"{name} must have shape ({n}, 2), got {arr.shape}")
            if not np.isfinite(arr).all():
                bad = int(np.argmax(~np.isfinite(arr).all(axis=1)))
                raise ConfigError(f"{name} of agent_{bad} is not finite: {arr[bad]}")
            arrays[name] = arr
        P, V, W = arrays["positions"], arrays["velocities"], arrays["u_nominal"]
        if self.mode == "none":
            certs = [Certificate(mode="none", certified=False, converged=False,
                                 termination="none", feasible=False) for _ in range(n)]
            return ShieldOutput(W.copy(), np.zeros((n, 2)), certs,
                                {"rows": 0.0, "solve": 0.0,
                                 "total": time.perf_counter() - start})
        step = self._builder.build(P, V, W)
        built = time.perf_counter()
        cfg = self.config
        if self.mode == "independent":
            outcome = independent_outcome(step, cfg)
        elif self.mode == "centralized":
            outcome = centralized_outcome(step, cfg)
        elif self.mode == "collaborative":
            outcome = collaborative_outcome(step, cfg, self._comm_rng)
        else:
            outcome = distributed_outcome(step, cfg, self._warm, self._comm_rng)
        solved = time.perf_counter()
        converged = outcome.termination == "converged"
        corrections = self.model.mass[:, None] * np.array([c.u for c in outcome.commands])
        certs = []
        min_h, n_rows = step.min_h.tolist(), step.n_rows.tolist()  # Python numbers, once
        for i, (cmd, corr) in enumerate(zip(outcome.commands, corrections, strict=True)):
            reason = outcome.uncertified.get(i, "")
            safe = cmd.feasible and cmd.fallback is None and not reason
            cert = Certificate(
                mode=self.mode,
                certified=bool(safe and (converged or not outcome.needs_convergence)),
                converged=converged, termination=outcome.termination, feasible=cmd.feasible,
                rounds=outcome.rounds, rounds_checked=outcome.rounds_checked,
                min_h=min_h[i] if n_rows[i] else None,
                correction=corr, fallback=cmd.fallback, n_constraints=n_rows[i],
                message=cmd.solver_message or reason,
            )
            if outcome.extras is not None:
                for key, value in outcome.extras[i].items():
                    setattr(cert, key, value)
            certs.append(cert)
        self._count(certs, outcome.termination)
        timings = {"rows": built - start, "solve": solved - built,
                   "total": time.perf_counter() - start}
        return ShieldOutput(W - corrections, corrections, certs, timings)

    def _count(self, certs: list[Certificate], termination: str) -> None:
        """Update :attr:`episode_stats`; warn at the first uncertified step of the episode."""
        stats = self.episode_stats
        stats["steps"] += 1
        stats["fallbacks"] += sum(c.fallback is not None for c in certs)
        stats["capped_steps"] += termination == "round_cap"
        stats["stalled_steps"] += termination == "stalled"
        bad = [i for i, c in enumerate(certs) if not c.certified]
        if not bad:
            return
        stats["uncertified_steps"] += 1
        if stats["warnings"] == 0:
            stats["warnings"] = 1
            c = certs[bad[0]]
            reason = (f"fallback {c.fallback!r}" if c.fallback else
                      f"negotiation ended: {c.termination}")
            warnings.warn(ShieldWarning(
                f"{self.mode} shield could not certify agent_{bad[0]} at step "
                f"{stats['steps']} ({reason}{': ' + c.message if c.message else ''}); "
                "later uncertified steps this episode are counted in shield.episode_stats, "
                "not warned"), stacklevel=3)
