"""Shield modes as a table: what each mode needs, how it decides, which options it refuses.

:data:`MODES` maps a mode's name to its :class:`Mode`; :class:`~ccbf_env.shield.ShieldBatch`
looks the mode up there and asks it three things each step: which formations need a solver
(:meth:`Mode.needs_solver`; the others keep the certificates of an admissible nominal), what to
apply in them (:meth:`Mode.solve`, by default :meth:`Mode.decide` formation by formation), and,
once, whether it accepts the configuration (:meth:`Mode.validate`).

A new mode is one module and one line: subclass :class:`Mode`, write :meth:`Mode.decide` (a
:class:`ModeOutcome` from one formation's :class:`~ccbf_env.cbf.problems.StepProblems`) and
call :func:`register_mode`. Every env, ``ccbf eval`` and the certificates then take its name
(``tests/ccbf_env/test_modes.py`` registers such a mode and runs it through all three)::

    from ccbf_env.cbf.final import own_rows_command
    from ccbf_env.modes import Mode, ModeOutcome, register_mode

    class OwnRowsOnly(Mode):
        name = "own_rows_only"

        def decide(self, step, config, state):
            return ModeOutcome([own_rows_command(p, config) for p in step.problems()])

    register_mode(OwnRowsOnly())
"""

from __future__ import annotations

from typing import ClassVar

import numpy as np
from numpy.typing import NDArray

from ccbf_env.cbf.centralized import centralized_commands
from ccbf_env.cbf.config import SHIELD_MODES, ShieldConfig
from ccbf_env.cbf.constraints import BatchRows
from ccbf_env.cbf.distributed import WarmStart, distributed_commands
from ccbf_env.cbf.final import own_rows_command
from ccbf_env.cbf.negotiation import negotiate
from ccbf_env.cbf.params import FormationModel
from ccbf_env.cbf.problems import StepProblems
from ccbf_env.cbf.screen import opening_capabilities, own_rows_commands
from ccbf_env.certificates import MODE_NAMES, CertificateArrays, ModeOutcome
from ccbf_env.errors import ConfigError

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]


class FormationState:
    """What one formation's shield keeps between steps: the message-fault generator, the
    distributed mode's warm start and the episode's counts."""

    def __init__(self, n_neighbors: list[int], comm_seed: int | None) -> None:
        self.n_neighbors = n_neighbors
        self.rng = np.random.default_rng(comm_seed)
        self.reset(None)

    def reset(self, seed: int | None) -> None:
        self.warm = [WarmStart.zeros(n) for n in self.n_neighbors]
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self.episode_stats = {"steps": 0, "uncertified_steps": 0, "fallbacks": 0,
                              "capped_steps": 0, "stalled_steps": 0, "warnings": 0}


class Mode:
    """A shield mode. Subclasses set :attr:`name` and write :meth:`decide`; the defaults of the
    other methods are those of a mode that decides each formation jointly."""

    #: The name envs, ``ccbf eval`` and the certificates know the mode by.
    name: ClassVar[str] = ""
    #: False for a mode that applies the nominal commands unchecked (``"none"``).
    filters: ClassVar[bool] = True
    #: The mode enforces ``formation_stop_row`` (a row coupling every robot of a formation).
    couples_formation: ClassVar[bool] = False

    def validate(self, config: ShieldConfig, model: FormationModel) -> None:
        """Raise a ConfigError if the mode cannot run ``config`` on this formation."""
        if config.formation_stop_row and not self.couples_formation:
            raise ConfigError(
                f"formation_stop_row couples every robot of the formation: the centralized "
                f"shield enforces it, the distributed one on a complete formation graph "
                f"only (every robot a neighbour of every other), not {self.name!r}")

    def needs_solver(self, rows: BatchRows, certs: CertificateArrays,
                     config: ShieldConfig) -> NDArray[np.bool_]:
        """(K,) the formations this step's decision needs a solver in. In the others every
        robot keeps its nominal command (u = 0) with the default certificate, which this
        method may amend (``certs``)."""
        return ~(rows.zero_admissible & rows.q_nonnegative).all(axis=1)

    def decide(self, step: StepProblems, config: ShieldConfig,
               state: FormationState) -> ModeOutcome:
        """Formation ``step``'s commands and what the certificates need to know."""
        raise NotImplementedError(f"mode {self.name!r} has no decide()")

    def solve(self, rows: BatchRows, certs: CertificateArrays, formations: IntArray,
              states: list[FormationState], config: ShieldConfig, mass: FloatArray) -> None:
        """Write the certificates of ``formations`` (those :meth:`needs_solver` chose)."""
        for k in formations.tolist():
            certs.write(k, self.decide(rows.formation(k), config, states[k]), mass)


class NoShield(Mode):
    """``"none"``: the nominal commands pass unchecked, nothing is certified."""

    name = "none"
    filters = False


class Independent(Mode):
    """Each robot's own CBF-QP (its box and own rows), no communication."""

    name = "independent"

    def needs_solver(self, rows: BatchRows, certs: CertificateArrays,
                     config: ShieldConfig) -> NDArray[np.bool_]:
        return ~rows.zero_admissible.all(axis=1)

    def decide(self, step: StepProblems, config: ShieldConfig,
               state: FormationState) -> ModeOutcome:
        return ModeOutcome([own_rows_command(p, config) for p in step.problems()])

    def solve(self, rows: BatchRows, certs: CertificateArrays, formations: IntArray,
              states: list[FormationState], config: ShieldConfig, mass: FloatArray) -> None:
        """Robot by robot from the batch's rows (:func:`~ccbf_env.cbf.screen.own_rows_commands`):
        the commands of :meth:`decide`, the QPs solved together."""
        robots, solving = _robots(rows, formations)
        commands = own_rows_commands(rows, robots[solving], config)
        _write_commands(certs, robots[solving], commands, mass)


class Collaborative(Mode):
    """The paper's request/adjustment negotiation (:mod:`ccbf_env.cbf.negotiation`)."""

    name = "collaborative"

    def needs_solver(self, rows: BatchRows, certs: CertificateArrays,
                     config: ShieldConfig) -> NDArray[np.bool_]:
        if config.capability_lp != "recommended":
            return np.ones(rows.zero_admissible.shape[0], bool)
        needs = super().needs_solver(rows, certs, config)
        # Nobody can have a deficit in round 1 (gamma* >= min q >= 0 at u = 0): the
        # negotiation ends after its check round with every nominal command admissible.
        certs.arrays["rounds_checked"][~needs] = 1
        return needs

    def decide(self, step: StepProblems, config: ShieldConfig,
               state: FormationState) -> ModeOutcome:
        result = negotiate(step.problems(), config, state.rng)
        commands = [agent.final_command() for agent in result.agents]
        # A responder in a fallback may not keep what it committed: its requesters' rows
        # counted on it, so they are not certified either.
        uncertified = {k: "a neighbour could not keep its commitment"
                       for agent, cmd in zip(result.agents, commands, strict=True)
                       if cmd.fallback is not None for k in agent.commitments}
        uncertified.update({agent.problem.agent: "a deficit and no formation neighbour to ask"
                            for agent in result.agents if agent.unhelped})
        extras = [{"gamma": agent.gamma, "requests_sent": agent.requests_sent,
                   "requests_received": agent.requests_received,
                   "compromises": agent.compromises, **result.bus.traffic(i)}
                  for i, agent in enumerate(result.agents)]
        return ModeOutcome(commands, result.termination, result.rounds, result.rounds_checked,
                           uncertified, extras)

    def solve(self, rows: BatchRows, certs: CertificateArrays, formations: IntArray,
              states: list[FormationState], config: ShieldConfig, mass: FloatArray) -> None:
        """Robot by robot from the batch's rows (:mod:`ccbf_env.cbf.screen`), :meth:`decide`
        only in formations where a robot has a deficit. The same commands and certificates
        as :meth:`decide` in every formation, but for ``gamma``: None where the robot's own
        QP point shows that it has no deficit (:func:`opening_capabilities`)."""
        n = rows.zero_admissible.shape[1]
        robots, solving = _robots(rows, formations)
        commands = own_rows_commands(rows, robots[solving], config)
        # Each robot's own point (u = 0 where admissible) witnesses its capability.
        points = np.zeros(rows.zero_admissible.shape + (2,))
        points.reshape(-1, 2)[robots[solving]] = np.reshape(
            [cmd.u if cmd.feasible and cmd.fallback is None else (np.nan, np.nan)
             for cmd in commands], (-1, 2))
        gammas, deficit = opening_capabilities(rows, robots, config, points)
        if deficit.any():
            negotiating = np.unique(robots[deficit] // n)
            super().solve(rows, certs, negotiating, states, config, mass)
            settled = ~np.isin(robots // n, negotiating)
            commands = [cmd for cmd, keep in zip(commands, settled[solving], strict=True)
                        if keep]
            gammas = [gamma for gamma, keep in zip(gammas, settled, strict=True) if keep]
            robots, solving = robots[settled], solving[settled]
            formations = np.unique(robots // n)
        # The negotiation's check round found no deficit: it ends there (§3.3 step 7).
        certs.arrays["rounds_checked"][formations] = 1
        for g, gamma in zip(robots.tolist(), gammas, strict=True):
            if gamma is not None:
                certs.arrays["has_gamma"][g // n, g % n] = True
                certs.arrays["gamma"][g // n, g % n] = gamma
        _write_commands(certs, robots[solving], commands, mass)


class Centralized(Mode):
    """One joint QP over every robot (:mod:`ccbf_env.cbf.centralized`)."""

    name = "centralized"
    couples_formation = True

    def decide(self, step: StepProblems, config: ShieldConfig,
               state: FormationState) -> ModeOutcome:
        return ModeOutcome(centralized_commands(step.problems(), config))


class Distributed(Mode):
    """The centralized optimum by consensus ADMM between neighbours
    (:mod:`ccbf_env.cbf.distributed`); each formation's warm start carries to its next step."""

    name = "distributed"
    couples_formation = True

    def validate(self, config: ShieldConfig, model: FormationModel) -> None:
        complete = bool(np.all(model.graph | np.eye(model.n_agents, dtype=bool)))
        if config.formation_stop_row and not complete:
            raise ConfigError(
                "formation_stop_row couples every robot of the formation: the distributed "
                "shield enforces it on a complete formation graph only (every robot a "
                "neighbour of every other), not on this graph")

    def needs_solver(self, rows: BatchRows, certs: CertificateArrays,
                     config: ShieldConfig) -> NDArray[np.bool_]:
        return np.ones(rows.zero_admissible.shape[0], bool)  # round 0's messages run everywhere

    def decide(self, step: StepProblems, config: ShieldConfig,
               state: FormationState) -> ModeOutcome:
        result = distributed_commands(step, config, state.warm, state.rng)
        state.warm[:] = result.warm
        ran = result.iterations > 0
        extras = [{"iterations": result.iterations,
                   "primal_residual": _finite_or_none(result.primal_residual[i]) if ran else None,
                   "dual_residual": _finite_or_none(result.dual_residual[i]) if ran else None,
                   **result.bus.traffic(i)}
                  for i in range(len(step))]
        return ModeOutcome(result.commands, result.termination, result.iterations,
                           result.iterations, extras=extras, needs_convergence=False)


#: Every mode by name: the bundled five (``SHIELD_MODES``), then any :func:`register_mode` adds.
MODES: dict[str, Mode] = {}


def register_mode(mode: Mode) -> None:
    """Add ``mode`` to :data:`MODES` (and its name to the certificates' codes).

    Raises
    ------
    ConfigError
        If the name is empty or taken.
    """
    if not isinstance(mode, Mode) or not isinstance(mode.name, str) or not mode.name:
        raise ConfigError(f"a shield mode is a Mode instance with a name, got {mode!r}")
    if mode.name in MODES:
        raise ConfigError(f"shield mode {mode.name!r} is already registered")
    MODES[mode.name] = mode
    if mode.name not in MODE_NAMES:
        MODE_NAMES.append(mode.name)


def get_mode(name: str) -> Mode:
    """The registered mode called ``name``; a ConfigError lists the others."""
    try:
        return MODES[name]
    except (KeyError, TypeError):
        raise ConfigError(f"unknown shield {name!r}; choose from {list(MODES)}") from None


for _mode in (NoShield(), Independent(), Centralized(), Collaborative(), Distributed()):
    register_mode(_mode)
assert tuple(MODES) == SHIELD_MODES


def _robots(rows: BatchRows, formations: IntArray) -> tuple[IntArray, NDArray[np.bool_]]:
    """The global indices k * N + i of every robot of ``formations``, and which of them need
    their own QP (u = 0 breaks a row)."""
    n = rows.zero_admissible.shape[1]
    robots = (formations[:, None] * n + np.arange(n)).ravel()
    return robots, ~rows.zero_admissible.ravel()[robots]


def _write_commands(certs: CertificateArrays, robots: IntArray, commands: list,
                    mass: FloatArray) -> None:
    n = mass.shape[0]
    for g, cmd in zip(robots.tolist(), commands, strict=True):
        certs.write_command(g // n, g % n, cmd, mass[g % n])


def _finite_or_none(value: float) -> float | None:
    # An agent whose ADMM round never completed (messages lost) has no residual: None, not NaN.
    return float(value) if np.isfinite(value) else None
