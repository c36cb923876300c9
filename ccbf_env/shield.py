"""The safety shield: nominal commands in, certified commands out, usable with any simulator.

>>> import numpy as np
>>> from ccbf_env import SafetyShield, make_scenario
>>> scen = make_scenario("paper")
>>> shield = SafetyShield(scen, mode="collaborative")
>>> u_nom = np.zeros((3, 2)); u_nom[0] = scen.leader_command
>>> out = shield.filter(scen.initial_positions, scen.initial_velocities, u_nom)
>>> out.u_applied.shape, out.certificates[0].certified
((3, 2), True)

Units: positions [m], velocities [m/s], commands and corrections [N] (forces added on top of
the formation's spring-damper force). ``u_applied = u_nominal - correction``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from ccbf_env.cbf.centralized import centralized_commands
from ccbf_env.cbf.config import PRESETS, ShieldConfig
from ccbf_env.cbf.constraints import ConstraintBuilder
from ccbf_env.cbf.negotiation import FinalCommand, negotiate, solve_with_fallback
from ccbf_env.errors import ConfigError
from ccbf_env.scenarios import Scenario

# The command of an agent whose nominal already satisfies its box and every own row.
_ZERO = FinalCommand(np.zeros(2), True, None)

ShieldMode = Literal["none", "independent", "centralized", "collaborative"]
SHIELD_MODES: tuple[str, ...] = ("none", "independent", "centralized", "collaborative")


@dataclass
class Certificate:
    """What the shield guarantees for one agent at one step.

    Attributes
    ----------
    mode : the shield mode that produced it.
    certified : converged, and the final QP was feasible with every constraint (no fallback).
    converged : the negotiation terminated before the round cap (always True without one).
    feasible : the final QP with every constraint had a solution.
    rounds : negotiation rounds in which messages were exchanged (§8.3 P5).
    rounds_checked : rounds evaluated, including the final check round.
    gamma : capability gamma* of the max-min LP (None when no LP was needed or no rows).
    min_h : smallest barrier value h = d^2 - (r + safety_margin)^2 over the sensed obstacles and
        robots (None if none).
    correction : (2,) safety correction [N]; applied = nominal - correction.
    fallback : None, ``"drop_neighbor_constraints"``, ``"drop_second_order"`` (centralized),
        ``"box_only"`` or ``"least_violation"`` (see :class:`ShieldConfig`).
    messages : messages this agent sent and received this step.
    n_constraints : first-order rows the agent enforced (sensed obstacles and robots).
    """

    mode: str
    certified: bool = True
    converged: bool = True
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

    def to_dict(self) -> dict[str, Any]:
        """Plain-Python form for infos and JSON (the correction as a float64 array)."""
        return {
            "mode": self.mode, "certified": bool(self.certified),
            "converged": bool(self.converged), "feasible": bool(self.feasible),
            "rounds": int(self.rounds), "rounds_checked": int(self.rounds_checked),
            "gamma": None if self.gamma is None else float(self.gamma),
            "min_h": None if self.min_h is None else float(self.min_h),
            "correction": np.asarray(self.correction, dtype=np.float64).copy(),
            "fallback": self.fallback, "messages": int(self.messages),
            "requests_sent": int(self.requests_sent),
            "requests_received": int(self.requests_received),
            "compromises": int(self.compromises), "n_constraints": int(self.n_constraints),
        }


@dataclass
class ShieldOutput:
    """Result of one :meth:`SafetyShield.filter` call.

    Attributes
    ----------
    u_applied : (N, 2) commands to apply [N].
    corrections : (N, 2) u_nominal - u_applied [N].
    certificates : one :class:`Certificate` per agent.
    """

    u_applied: NDArray[np.float64]
    corrections: NDArray[np.float64]
    certificates: list[Certificate]

    @property
    def certified(self) -> bool:
        """Every agent is certified."""
        return all(c.certified for c in self.certificates)


def resolve_config(config: ShieldConfig | str | None) -> ShieldConfig:
    """A ShieldConfig from an instance, a preset name (``"default"``, ``"paper_literal"``), None."""
    if config is None:
        return ShieldConfig()
    if isinstance(config, ShieldConfig):
        return config
    if isinstance(config, str) and config in PRESETS:
        return PRESETS[config]()
    raise ConfigError(f"shield config must be a ShieldConfig or one of {sorted(PRESETS)}, "
                      f"got {config!r}")


class SafetyShield:
    """Certify nominal commands for a formation (ccbf-math §3.3, §6).

    Parameters
    ----------
    scenario : the formation model, limits and barrier gains.
    mode : ``"collaborative"`` (the paper's algorithm), ``"independent"`` (per-robot CBF-QP, no
        communication), ``"centralized"`` (one QP over every robot) or ``"none"``.
    config : a :class:`ShieldConfig` or a preset name; default ``ShieldConfig()``.
    """

    def __init__(self, scenario: Scenario, mode: str = "collaborative",
                 config: ShieldConfig | str | None = None) -> None:
        if mode not in SHIELD_MODES:
            raise ConfigError(f"unknown shield {mode!r}; choose from {list(SHIELD_MODES)}")
        self.scenario = scenario
        self.mode = mode
        self.config = resolve_config(config)
        self._builder = ConstraintBuilder(scenario, self.config)

    def reset(self) -> None:
        """Forget per-episode state (the shield itself is stateless between steps)."""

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
        n = self.scenario.n_agents
        arrays = {}
        for name, value in (("positions", positions), ("velocities", velocities),
                            ("u_nominal", u_nominal)):
            arr = np.asarray(value, dtype=np.float64)
            if arr.shape != (n, 2):
                raise ConfigError(f"{name} must have shape ({n}, 2), got {arr.shape}")
            bad = ~np.all(np.isfinite(arr), axis=1)
            if bad.any():
                raise ConfigError(f"{name} of agent_{int(np.argmax(bad))} is not finite: "
                                  f"{arr[int(np.argmax(bad))]}")
            arrays[name] = arr
        P, V, W = arrays["positions"], arrays["velocities"], arrays["u_nominal"]
        if self.mode == "none":
            certs = [Certificate(mode="none", certified=False, converged=False, feasible=False)
                     for _ in range(n)]
            return ShieldOutput(W.copy(), np.zeros((n, 2)), certs)
        step = self._builder.build(P, V, W)
        converged, rounds, rounds_checked = True, 0, 0
        result = None
        if self.mode == "independent":
            commands = []
            for i in range(n):
                if step.zero_admissible[i]:
                    commands.append(_ZERO)
                    continue
                p = step.problem(i)
                commands.append(solve_with_fallback(p.G1, p.h1, p.G1, p.h1, p.lb, p.ub,
                                                    self.config))
        elif self.mode == "centralized":
            if np.all(step.zero_admissible & step.q_nonnegative):
                commands = [_ZERO] * n
            else:
                commands = centralized_commands(step.problems(), self.config)
        elif (self.config.capability_lp == "recommended"
              and np.all(step.zero_admissible & step.q_nonnegative)):
            # Nobody can have a deficit in round 1 (gamma* >= min q >= 0 at u = 0): the
            # negotiation ends after its check round with every nominal command admissible.
            commands, rounds_checked = [_ZERO] * n, 1
        else:
            result = negotiate(step.problems(), self.config)
            commands = [agent.final_command() for agent in result.agents]
            converged = result.converged
            rounds, rounds_checked = result.rounds, result.rounds_checked
        corrections = self.scenario.mass[:, None] * np.array([c.u for c in commands])
        certs = []
        for i, (cmd, corr) in enumerate(zip(commands, corrections, strict=True)):
            cert = Certificate(
                mode=self.mode,
                certified=bool(converged and cmd.feasible and cmd.fallback is None),
                converged=converged, feasible=cmd.feasible, rounds=rounds,
                rounds_checked=rounds_checked,
                min_h=float(step.min_h[i]) if step.n_rows[i] else None,
                correction=corr, fallback=cmd.fallback, n_constraints=int(step.n_rows[i]),
            )
            if result is not None:
                agent = result.agents[i]
                cert.gamma = agent.gamma
                cert.messages = int(result.bus.sent[i] + result.bus.received[i])
                cert.requests_sent = agent.requests_sent
                cert.requests_received = agent.requests_received
                cert.compromises = agent.compromises
            certs.append(cert)
        return ShieldOutput(W - corrections, corrections, certs)
