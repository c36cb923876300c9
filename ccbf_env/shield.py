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
from dataclasses import dataclass, field, fields
from typing import Any, Literal, get_args

import numpy as np
from numpy.typing import NDArray

from ccbf_env.cbf.centralized import centralized_commands
from ccbf_env.cbf.config import PRESETS, ShieldConfig
from ccbf_env.cbf.constraints import STATE_FAILURES, BatchRows, ConstraintBuilder, StepProblems
from ccbf_env.cbf.distributed import WarmStart, distributed_commands
from ccbf_env.cbf.final import FinalCommand
from ccbf_env.cbf.negotiation import negotiate
from ccbf_env.cbf.params import FormationSetting
from ccbf_env.cbf.screen import opening_capabilities, own_rows_commands
from ccbf_env.errors import ConfigError, ShieldWarning

FloatArray = NDArray[np.float64]

ShieldMode = Literal["none", "independent", "centralized", "collaborative", "distributed"]
SHIELD_MODES: tuple[str, ...] = get_args(ShieldMode)


@dataclass
class Certificate:
    """What the shield guarantees for one agent at one step.

    Attributes
    ----------
    mode : the shield mode that produced it.
    certified : the agent's state lies in the set its rows keep invariant, and its command
        keeps every row (docs/math.md §11.3): it is outside every sensed safety distance, it
        can stop short of every sensed obstacle and robot at its braking budget
        (``ShieldConfig.braking_budget``; against a robot, at the two robots' summed budgets),
        it is inside the first-order set (phi1 >= 0) of every sensed object and, with a
        sensing radius, slow enough to stop within it (docs/math.md §11.5), each within
        1e-3 m at the true safety distances (the shield's ``safety_margin`` may be spent);
        the iteration settled (converged, or an accepted distributed round), the final
        QP was feasible with every constraint (no fallback), and every neighbour that
        committed to this agent kept its commitment. With the default
        ``retain_share_row=False`` the second-order rows hold at the agent's capability point
        u_i*, not necessarily at the command applied (docs/math.md §3.3); the first-order rows and
        the box always hold at the applied command.
    failure : why it is not certified (None when it is): ``"inside_safety_distance"``,
        ``"cannot_stop"``, ``"first_order_set"`` or ``"outruns_sensing"`` (the state test,
        reported first), else
        ``"fallback"`` (no command kept every row), ``"unsettled"`` (the iteration did not
        settle), ``"neighbor"`` (a neighbour could not keep its commitment, or nobody could
        help), or ``"unfiltered"`` (mode ``"none"``). ``message`` names the object and value.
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
    failure: str | None = None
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
            "mode": self.mode, "certified": bool(self.certified), "failure": self.failure,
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


def _finite_or_none(value: float) -> float | None:
    # An agent whose ADMM round never completed (messages lost) has no residual: None, not NaN.
    return float(value) if np.isfinite(value) else None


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


def centralized_outcome(step: StepProblems, config: ShieldConfig) -> ModeOutcome:
    """One joint QP over every robot (:mod:`ccbf_env.cbf.centralized`)."""
    return ModeOutcome(centralized_commands(step.problems(), config))


def collaborative_outcome(step: StepProblems, config: ShieldConfig,
                          rng: np.random.Generator) -> ModeOutcome:
    """The paper's request/adjustment negotiation (:mod:`ccbf_env.cbf.negotiation`)."""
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
               "primal_residual": _finite_or_none(result.primal_residual[i]) if ran else None,
               "dual_residual": _finite_or_none(result.dual_residual[i]) if ran else None,
               **result.bus.traffic(i)}
              for i in range(len(step))]
    return ModeOutcome(result.commands, result.termination, result.iterations,
                       result.iterations, extras=extras, needs_convergence=False)


#: Integer codes of the certificate's string fields in array and ``info_format="flat"`` form: a
#: value's code is its index in the tuple; :data:`UNKNOWN_CODE` stands for a value not listed
#: (a custom shield's own mode name, say). Decode with ``FLAT_CODES[field][code]``.
FLAT_CODES: dict[str, tuple[str | None, ...]] = {
    "mode": SHIELD_MODES,
    "termination": ("converged", "stalled", "round_cap", "none"),
    "fallback": (None, "drop_neighbor_constraints", "drop_second_order", "box_only",
                 "least_violation"),
    "failure": (None, "fallback", "unsettled", "neighbor", "unfiltered", *STATE_FAILURES),
}
UNKNOWN_CODE = -1
#: Certificate numbers that may be None; flat infos give 0.0 there and say which in
#: ``certificate_has_<field>`` (a NaN would break equality checks such as Gymnasium's).
FLAT_OPTIONAL: tuple[str, ...] = ("gamma", "min_h", "primal_residual", "dual_residual")
#: Certificate fields that flat infos leave out: free text, which no code can stand for.
FLAT_DROPPED: tuple[str, ...] = ("message",)
_FLAGS = ("certified", "converged", "feasible")
_COUNTS = ("rounds", "rounds_checked", "messages", "requests_sent", "requests_received",
           "compromises", "n_constraints", "messages_sent", "messages_lost", "iterations")
_BOOL_FIELDS = (*_FLAGS, *(f"has_{name}" for name in FLAT_OPTIONAL))
_CODED = ("termination", "fallback", "failure")  # string fields stored as FLAT_CODES codes
_INT_FIELDS = (*_COUNTS, *_CODED)


def flat_code(field_name: str, value: str | None) -> int:
    """The :data:`FLAT_CODES` code of a certificate's string field value (UNKNOWN_CODE if it
    has none)."""
    codes = FLAT_CODES[field_name]
    return codes.index(value) if value in codes else UNKNOWN_CODE


class CertificateArrays:
    """The certificates of K formations of N robots at one step, one (K, N) array per field.

    The fields are those of :class:`Certificate`: ``certified``, ``converged`` and ``feasible``
    bool; the counts int64; ``termination`` and ``fallback`` their :data:`FLAT_CODES`;
    each field of :data:`FLAT_OPTIONAL` a float64 array, 0.0 where the certificate has None,
    with ``has_<field>``; ``correction`` (K, N, 2) [N]. ``mode`` is one string for the batch
    and ``messages_text`` maps (k, i) to a non-empty ``message``.
    """

    def __init__(self, mode: str, shape: tuple[int, int]) -> None:
        self.mode = mode
        # Three blocks (one allocation each), every field a view of one row.
        bools = np.zeros((len(_BOOL_FIELDS), *shape), bool)
        bools[: len(_FLAGS)] = True
        ints = np.zeros((len(_INT_FIELDS), *shape), np.int64)
        floats = np.zeros((len(FLAT_OPTIONAL), *shape))
        self._blocks = (bools, ints, floats)
        self._correction = np.zeros((*shape, 2))
        self._arrays: dict[str, NDArray[Any]] | None = None
        self.messages_text: dict[tuple[int, int], str] = {}
        #: (field, k, i) -> a ``termination`` or ``fallback`` string with no code (UNKNOWN_CODE).
        self.custom_text: dict[tuple[str, int, int], str] = {}

    @classmethod
    def unfiltered(cls, shape: tuple[int, int]) -> CertificateArrays:
        """The ``"none"`` mode's certificates: nothing certified, termination ``"none"``."""
        out = cls("none", shape)
        bools, ints, _ = out._blocks
        bools[: len(_FLAGS)] = False
        ints[_INT_FIELDS.index("termination")] = flat_code("termination", "none")
        ints[_INT_FIELDS.index("failure")] = flat_code("failure", "unfiltered")
        return out

    def copy(self) -> CertificateArrays:
        """An independent copy (new arrays and texts)."""
        out = CertificateArrays.__new__(CertificateArrays)
        out.mode, out._arrays = self.mode, None
        out._blocks = tuple(block.copy() for block in self._blocks)
        out._correction = self._correction.copy()
        out.messages_text, out.custom_text = dict(self.messages_text), dict(self.custom_text)
        return out

    @property
    def arrays(self) -> dict[str, NDArray[Any]]:
        """Every field's array by name (views of the blocks; made on first use, as a step's
        infos may never read them)."""
        if self._arrays is None:
            bools, ints, floats = self._blocks
            self._arrays = dict(zip(_ARRAY_FIELDS, (*bools, *ints, *floats, self._correction),
                                    strict=True))
        return self._arrays

    def __getattr__(self, name: str) -> NDArray[Any]:
        if name.startswith("_"):  # not a field (and no recursion before __init__ ran)
            raise AttributeError(name)
        try:
            return self.arrays[name]
        except KeyError:
            raise AttributeError(name) from None

    def write(self, k: int, outcome: ModeOutcome, mass: NDArray[np.float64]) -> None:
        """Formation k's certificates from its mode's outcome (the others untouched)."""
        a = self.arrays
        converged = outcome.termination == "converged"
        a["converged"][k] = converged
        a["termination"][k] = flat_code("termination", outcome.termination)
        a["rounds"][k], a["rounds_checked"][k] = outcome.rounds, outcome.rounds_checked
        for i, cmd in enumerate(outcome.commands):
            reason = outcome.uncertified.get(i, "")
            self.write_command(k, i, cmd, mass[i], reason,
                               converged or not outcome.needs_convergence)
            for key, value in (outcome.extras[i].items() if outcome.extras else ()):
                if key in FLAT_OPTIONAL:
                    a[f"has_{key}"][k, i] = value is not None
                    value = 0.0 if value is None else value
                a[key][k, i] = value

    def write_command(self, k: int, i: int, cmd: FinalCommand, mass: float, reason: str = "",
                      settled: bool = True) -> None:
        """Robot i of formation k: its final command, ``mass`` times its u the correction;
        ``reason`` why it cannot be certified (empty: none); ``settled``: the mode's
        iteration ended in a way that lets a safe command certify."""
        a = self.arrays
        failure = ("fallback" if not cmd.feasible or cmd.fallback is not None else
                   "neighbor" if reason else None if settled else "unsettled")
        a["certified"][k, i] = failure is None
        a["failure"][k, i] = flat_code("failure", failure)
        a["feasible"][k, i] = cmd.feasible
        a["fallback"][k, i] = flat_code("fallback", cmd.fallback)
        a["correction"][k, i] = mass * cmd.u
        text = cmd.solver_message or reason
        if text:
            self.messages_text[(k, i)] = text

    @classmethod
    def from_certificates(cls, certificates: list[Certificate]) -> CertificateArrays:
        """One formation's (K = 1) arrays from its :class:`Certificate` objects."""
        out = cls(certificates[0].mode if certificates else "none", (1, len(certificates)))
        a = out.arrays
        for i, cert in enumerate(certificates):
            for name in (*_FLAGS, *_COUNTS):
                a[name][0, i] = getattr(cert, name)
            for name in _CODED:
                code = a[name][0, i] = flat_code(name, getattr(cert, name))
                if code == UNKNOWN_CODE:  # a custom shield's own word: kept for dicts()
                    out.custom_text[(name, 0, i)] = getattr(cert, name)
            for name in FLAT_OPTIONAL:
                value = getattr(cert, name)
                a[f"has_{name}"][0, i] = value is not None
                a[name][0, i] = 0.0 if value is None else value
            a["correction"][0, i] = cert.correction
            if cert.message:
                out.messages_text[(0, i)] = cert.message
        return out

    def dicts(self, k: int) -> list[dict[str, Any]]:
        """Formation k's certificates as the dicts of :meth:`Certificate.to_dict`."""
        # Decoded field by field (one list per field), then zipped robot by robot.
        n = self._correction.shape[1]
        columns: dict[str, list[Any]] = {"mode": [self.mode] * n,
                                         "correction": list(self._correction[k].copy())}
        for names, block in zip(_BLOCK_FIELDS, self._blocks, strict=True):
            columns.update(zip(names, block[:, k].tolist(), strict=True))
        for name in _CODED:
            table, custom = FLAT_CODES[name], self.custom_text
            columns[name] = [table[code] if code >= 0 else custom.get((name, k, i))
                             for i, code in enumerate(columns[name])]
        for name in FLAT_OPTIONAL:
            columns[name] = [value if has else None for value, has
                             in zip(columns[name], columns[f"has_{name}"], strict=True)]
        messages = [""] * n
        for (kk, i), text in self.messages_text.items():
            if kk == k:
                messages[i] = text
        columns["message"] = messages
        return [dict(zip(CERTIFICATE_FIELDS, row, strict=True))
                for row in zip(*(columns[name] for name in CERTIFICATE_FIELDS), strict=True)]

    def certificates(self, k: int) -> list[Certificate]:
        """Formation k's certificates as :class:`Certificate` objects."""
        return [Certificate(**d) for d in self.dicts(k)]

    def flat(self) -> dict[str, NDArray[Any]]:
        """Every field as ``certificate_<field>`` arrays with a leading (K, N), as flat infos
        name them (``message`` left out; ``mode`` its code, one per robot)."""
        out = {f"certificate_{name}": value for name, value in self.arrays.items()}
        out["certificate_mode"] = np.full(self.arrays["certified"].shape,
                                          flat_code("mode", self.mode), np.int64)
        return out


CERTIFICATE_FIELDS: tuple[str, ...] = tuple(f.name for f in fields(Certificate))
# CertificateArrays.arrays: every block's rows in order, then the correction.
_ARRAY_FIELDS = (*_BOOL_FIELDS, *_INT_FIELDS, *FLAT_OPTIONAL, "correction")
_CAPPED, _STALLED = (flat_code("termination", t) for t in ("round_cap", "stalled"))
# BatchRows.state_failures' codes (1, 2, ...) -> the certificate's failure codes (0 unused).
_STATE_CODE = np.array([0, *(flat_code("failure", name) for name in STATE_FAILURES)], np.int64)
# CertificateArrays.dicts: the fields of each block's rows.
_BLOCK_FIELDS = (_BOOL_FIELDS, _INT_FIELDS, FLAT_OPTIONAL)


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


class _FormationState:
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


class ShieldBatch:
    """The shields of K formations of one setting: one array pass builds every robot's rows,
    then each formation is decided alone, and only where a solver is needed.

    A formation whose nominal commands are admissible as they stand (every robot's u = 0 keeps
    its box and rows, and, for the joint modes, no capability row is negative) gets the
    certificate its mode gives that case without any Python per robot. In the others, the
    independent and collaborative modes are decided robot by robot from the batch's rows
    (:mod:`ccbf_env.cbf.screen`: each robot's own QP, the negotiation's first capability
    check), and a formation where some robot has a deficit, or any formation of the joint
    modes, runs its mode's function (:func:`collaborative_outcome`, ...) on its own
    :class:`StepProblems`, with its own message-fault generator and warm start. Formation k's
    output equals that of a :class:`SafetyShield` given formation k alone.

    Parameters
    ----------
    setting, mode, config : as :class:`SafetyShield`.
    n_formations : K.
    """

    def __init__(self, setting: FormationSetting, mode: str = "collaborative",
                 config: ShieldConfig | str | None = None, n_formations: int = 1) -> None:
        if mode not in SHIELD_MODES:
            raise ConfigError(f"unknown shield {mode!r}; choose from {list(SHIELD_MODES)}")
        if not isinstance(n_formations, (int, np.integer)) or n_formations < 1:
            raise ConfigError(f"n_formations must be an integer >= 1, got {n_formations!r}")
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
        n_neighbors = [len(nb) for nb in self._builder.neighbors]
        self.states = [_FormationState(n_neighbors, self.config.comm_seed)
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
        if self.mode == "none":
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
        a["failure"][failing] = _STATE_CODE[codes[failing]]
        for g, text in messages.items():
            key = (g // n, g % n)
            earlier = certs.messages_text.get(key)
            certs.messages_text[key] = text if earlier is None else f"{text}; {earlier}"

    def _solve(self, rows: BatchRows, certs: CertificateArrays,
               active: NDArray[np.bool_] | None) -> None:
        """Run the mode in the formations that need a solver; write their certificates."""
        free = rows.zero_admissible
        if self.mode == "independent":
            needs = ~free.all(axis=1)
        elif self.mode == "distributed":
            needs = np.ones(self.n_formations, bool)  # round 0's messages run everywhere
        else:
            needs = ~(free & rows.q_nonnegative).all(axis=1)
        if self.mode == "collaborative" and self.config.capability_lp == "recommended":
            # Nobody can have a deficit in round 1 (gamma* >= min q >= 0 at u = 0): the
            # negotiation ends after its check round with every nominal command admissible.
            certs.arrays["rounds_checked"][~needs] = 1
        elif self.mode == "collaborative":
            needs[:] = True
        cfg = self.config
        if active is not None:
            needs &= active
        formations = np.nonzero(needs)[0]
        if self.mode in ("independent", "collaborative"):
            self._solve_per_robot(rows, certs, formations)
            return
        for k in formations.tolist():
            step = rows.formation(k)
            state = self.states[k]
            if self.mode == "centralized":
                outcome = centralized_outcome(step, cfg)
            else:
                outcome = distributed_outcome(step, cfg, state.warm, state.rng)
            certs.write(k, outcome, self.model.mass)

    def _solve_per_robot(self, rows: BatchRows, certs: CertificateArrays,
                         formations: NDArray[np.intp]) -> None:
        """The independent and collaborative modes in ``formations``: robot by robot from the
        batch's rows (:mod:`ccbf_env.cbf.screen`), the full negotiation only in formations
        where a robot has a deficit. The same commands and certificates as
        :func:`~ccbf_env.cbf.final.own_rows_command` per robot and
        :func:`collaborative_outcome` per formation, but for ``gamma``: None where the robot's
        own QP point shows that it has no deficit (:func:`opening_capabilities`)."""
        n, mass, cfg = self.model.n_agents, self.model.mass, self.config
        robots = (formations[:, None] * n + np.arange(n)).ravel()
        solving = ~rows.zero_admissible.ravel()[robots]
        commands = own_rows_commands(rows, robots[solving], cfg)
        if self.mode == "collaborative":
            # Each robot's own point (u = 0 where admissible) witnesses its capability.
            points = np.zeros(rows.zero_admissible.shape + (2,))
            points.reshape(-1, 2)[robots[solving]] = np.reshape(
                [cmd.u if cmd.feasible and cmd.fallback is None else (np.nan, np.nan)
                 for cmd in commands], (-1, 2))
            gammas, deficit = opening_capabilities(rows, robots, cfg, points)
            if deficit.any():
                negotiating = np.unique(robots[deficit] // n)
                for k in negotiating.tolist():
                    outcome = collaborative_outcome(rows.formation(k), cfg, self.states[k].rng)
                    certs.write(k, outcome, mass)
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
        for g, cmd in zip(robots[solving].tolist(), commands, strict=True):
            certs.write_command(g // n, g % n, cmd, mass[g % n])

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
            stats["capped_steps"] += termination[k] == _CAPPED
            stats["stalled_steps"] += termination[k] == _STALLED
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
