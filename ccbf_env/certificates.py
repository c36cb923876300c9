"""Certificates: what the shield guarantees for each robot at each step, stored, encoded and
decoded in one place.

:class:`Certificate` is one robot's certificate (the object :class:`~ccbf_env.SafetyShield`
returns); :class:`CertificateArrays` the certificates of K formations of N robots as one
(K, N) array per field (what the batched core and the vector envs carry), written from a
mode's :class:`ModeOutcome`; :data:`FLAT_CODES` the integer codes of its string fields, which
``info_format="flat"`` and the arrays use.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ccbf_env.cbf.config import SHIELD_MODES
from ccbf_env.cbf.constraints import STATE_FAILURES
from ccbf_env.cbf.final import FinalCommand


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


#: Integer codes of the certificate's string fields in array and ``info_format="flat"`` form: a
#: value's code is its index in the tuple; :data:`UNKNOWN_CODE` stands for a value not listed
#: (a custom shield's own mode name, say). Decode with ``FLAT_CODES[field][code]``.
#: Every mode's name: the bundled ones, then those ``ccbf_env.modes.register_mode`` adds.
MODE_NAMES: list[str] = list(SHIELD_MODES)
FLAT_CODES: dict[str, Sequence[str | None]] = {
    "mode": MODE_NAMES,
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

    def flat_rows(self, k: int) -> list[dict[str, Any]]:
        """Formation k's certificates in the form of ``info_format="flat"``, one dict per robot.

        Every leaf is a bool, an int, a finite float or a float64 array, under a flat key: the
        certificate's fields become ``certificate_<field>`` (``certificate_certified``,
        ``certificate_rounds``, ``certificate_correction``, ...). Its string fields become their
        code in :data:`FLAT_CODES` (:data:`UNKNOWN_CODE` for a word with none); a field of
        :data:`FLAT_OPTIONAL` (``gamma`` without an LP, ``min_h`` without a sensed row) is 0.0
        where it is None, with ``certificate_has_<field>`` False; the fields of
        :data:`FLAT_DROPPED` are left out.
        """
        a = self.arrays
        columns = {name: a[name][k].tolist() for name in _ARRAY_FIELDS if name != "correction"}
        columns["mode"] = [flat_code("mode", self.mode)] * len(columns["certified"])
        columns["correction"] = list(self._correction[k].copy())
        keys = [(f"certificate_{key}", key) for key in _FLAT_ORDER]
        return [{flat: columns[key][i] for flat, key in keys}
                for i in range(len(columns["certified"]))]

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
CAPPED_CODE, STALLED_CODE = (flat_code("termination", t) for t in ("round_cap", "stalled"))
#: BatchRows.state_failures' codes (1, 2, ...) -> the certificate's failure codes (0 unused).
STATE_FAILURE_CODES = np.array([0, *(flat_code("failure", name) for name in STATE_FAILURES)],
                               np.int64)
# CertificateArrays.flat_rows: the certificate's fields in order, has_<field> before <field>.
_FLAT_ORDER = tuple(key for name in CERTIFICATE_FIELDS if name not in FLAT_DROPPED
                    for key in ((f"has_{name}", name) if name in FLAT_OPTIONAL else (name,)))
# CertificateArrays.dicts: the fields of each block's rows.
_BLOCK_FIELDS = (_BOOL_FIELDS, _INT_FIELDS, FLAT_OPTIONAL)
