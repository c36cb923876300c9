"""Shield configuration: every paper-versus-code discrepancy is a documented switch.

Defaults follow docs/math.md §8 and §11 (what was measured to work end to end, at 3 to 50
robots: the paper's total box, braking rows against obstacles and robots, sensing speed rows,
the least-violation fallback); the ``authors`` preset is the algorithm without this project's
additions, and the paper-literal preset reproduces the paper's printed choices where they are
executable (literal LP, 1/tau scaling).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import cache
from math import inf
from numbers import Real
from typing import Any, Literal, get_args, get_origin, get_type_hints

from ccbf_env.errors import ConfigError

#: The bundled shield modes (docs/shield.md); ``ccbf_env.modes.MODES`` holds them and any
#: mode registered after them.
ShieldMode = Literal["none", "independent", "centralized", "collaborative", "distributed"]
SHIELD_MODES: tuple[str, ...] = get_args(ShieldMode)
SOLVERS = ("daqp", "qpsolvers-daqp", "quadprog", "piqp")
#: Largest ``safety_margin`` [m]: beyond it every row is violated from the start, and the shield
#: would reduce to clipping without saying so.
MAX_SAFETY_MARGIN = 100.0
#: Largest round cap of the negotiation and of ADMM: each round stores every robot's messages.
MAX_ROUNDS = 10_000


@cache
def literal_choices(cls: type) -> dict[str, tuple[Any, ...]]:
    """Field name -> the allowed values, for every ``Literal``-typed field of the dataclass
    ``cls``: the choices are written once, in the annotation."""
    return {name: get_args(hint) for name, hint in get_type_hints(cls).items()
            if get_origin(hint) is Literal}


def _is_number(value: Any) -> bool:
    return isinstance(value, Real) and not isinstance(value, bool)


@dataclass(frozen=True)
class ShieldConfig:
    """Switches of the CCBF shield (docs/math.md §7.2 and §8).

    Attributes
    ----------
    neighbor_accel_scaling : ``"kinematic_tau"`` (A_ij = tau * a_ij, §8.5, default) or
        ``"paper_inverse_tau"`` (A_ij = a_ij / tau, the paper's eq. for U^a).
    capability_lp : ``"recommended"`` (gamma <= B u + q, §5, default) or ``"paper_literal"``
        (gamma <= B u, as printed).
    deficit : ``"whole"`` (send the whole deficit vector, as the authors' code) or
        ``"negative_part"`` (send min(delta, 0) only, so neighbours never spend the slack).
    deficit_split : how a deficit is shared among the neighbours asked: ``"mean"`` (one weight
        per neighbour, w_ij = mean_o ||A_ij,o||_1, the authors' code, default) or ``"per_row"``
        (each row's deficit split by that row's influence ||A_ij,o||_1, so a neighbour is never
        asked for a row it cannot change).
    box : ``"total"`` (|formation + command| <= u_max, the paper's U_i^s, default: the robot's
        motors bound the springs' pull and the command together) or ``"additive"`` (|additive
        command| <= u_max, the authors' code).
    inter_agent_rows : robots within the sensing radius are obstacles too (§4.4), default on.
    own_rows_in_base_set : U_i^s = box ∩ own first-order rows for the capability LP, the
        acceptance test and the compromise (§8.3 P2), default on.
    retain_share_row : add B_i u + q_i >= sum_j c_bar_ij to the final QP (§3.3 optional).
    protect_own_capability : a responder keeps the rows B_j u + q_j >= min(c_bar_j,
        sum_k c_bar_jk) hard when it tests and compromises on requests, so helping never opens
        a deficit of its own, nor deepens one (not in the paper; measured in
        ``scripts/studies/convergence_study.py``).
    safety_margin : added to every safety distance inside the shield only [m] (§8.6), so the
        semi-implicit Euler physics stays above r - 1e-3.
    max_rounds : negotiation round cap R_max (authors' code: 12).
    final_fallback : last stage of the fallback chain when even the box and own rows are
        infeasible: ``"least_violation"`` (the point in the box that violates the own rows
        least, default; not in the paper) or ``"box_only"`` (§6: min ||u^s|| over the box, i.e.
        the clipped nominal, which lets the margin go).
    message_loss : probability that a negotiation message is lost (fault injection; 0 = the
        paper's reliable links).
    message_delay : rounds a delivered message takes to arrive (0 = within the round).
    comm_seed : seed of the message-fault generator when the shield is built
        (``SafetyShield.reset(seed)`` reseeds it; a reset without a seed continues it).
    solver : ``"daqp"`` (direct C call, default), ``"qpsolvers-daqp"``, ``"quadprog"`` or
        ``"piqp"`` (through qpsolvers) for every QP; LPs use daqp unless piqp is chosen.
    admm_max_rounds : round cap of the distributed shield's ADMM once some round has been
        accepted (docs/math.md §9): the robots then apply the last accepted round.
    admm_extra_rounds : further rounds allowed while no round has been accepted yet (safety
        before optimality); then the fallback chain.
    admm_rho : ADMM penalty rho (scaled form).
    admm_tightening : the local QPs keep every coupled row at >= this times the row's norm, so
        the safeguard accepts iterates near the optimum (too large moves the optimum).
    admm_tolerance : primal and dual residual [m/s^2] below which a robot reports convergence.
    braking_rows : add one braking row per (robot, sensed static obstacle) to the rows every
        mode keeps hard (docs/math.md §10): the robot keeps its stopping distance under the
        budget ``braking_budget * u_max / m_i``, so the force bound is seen before the
        high-order rows become infeasible. Needs no communication. Default on.
    pair_braking_rows : add one pair braking row per (robot, sensed robot) to the rows every
        mode keeps hard (docs/math.md §11): both robots keep their relative stopping distance
        under their summed budgets. The independent, collaborative and distributed modes split
        each pair's row between its two robots in proportion to their budgets (each share
        needs only the robot's own drift); the centralized mode keeps the pair's row whole,
        with both corrections as variables. Default on.
    sensing_speed_row : add one row per robot, with a sensing radius, to the rows every mode
        keeps hard (docs/math.md §11.5): the robot keeps a speed from which it stops, at the
        braking budget, within the room its sensing radius leaves (the sensing radius less the
        largest obstacle safety distance, and half of what it leaves a robot pair), so nothing
        it senses next can be too close to avoid. Without a sensing radius every object is
        sensed and there is no row. Default on.
    braking_alpha : class-K gain alpha_b of the braking, pair braking, sensing speed and
        formation stop rows [1/s], > 0.
    braking_budget : share of the authority u_max / m_i that the barrier may spend on braking,
        in (0, 1]; the rest is left to the springs' pull. The certificate also tests, in every
        mode, that each robot can stop short of what it senses at this budget (docs/math.md
        §11.3).
    formation_stop_row : add a joint row per (robot, sensed static obstacle) that brakes the
        formation's centre of mass before the robot reaches the obstacle (docs/math.md §10).
        Meant for geometry the formation cannot pass (it stops the formation there, and can stop
        it in dense fields it could pass); it couples every robot of the formation, so the
        centralized mode enforces it, and the distributed one where every robot is a neighbour
        of every other (a complete formation graph); the other modes refuse it. Default off.
    """

    neighbor_accel_scaling: Literal["kinematic_tau", "paper_inverse_tau"] = "kinematic_tau"
    capability_lp: Literal["recommended", "paper_literal"] = "recommended"
    deficit: Literal["whole", "negative_part"] = "whole"
    deficit_split: Literal["mean", "per_row"] = "mean"
    box: Literal["additive", "total"] = "total"
    inter_agent_rows: bool = True
    own_rows_in_base_set: bool = True
    retain_share_row: bool = False
    protect_own_capability: bool = False
    safety_margin: float = 0.005
    max_rounds: int = 12
    final_fallback: Literal["box_only", "least_violation"] = "least_violation"
    message_loss: float = 0.0
    message_delay: int = 0
    comm_seed: int = 0
    solver: str = "daqp"
    admm_max_rounds: int = 20
    admm_extra_rounds: int = 80
    admm_rho: float = 1.0
    admm_tightening: float = 1e-5
    admm_tolerance: float = 1e-4
    braking_rows: bool = True
    pair_braking_rows: bool = True
    braking_alpha: float = 2.0
    braking_budget: float = 0.5
    formation_stop_row: bool = False
    sensing_speed_row: bool = True

    def __post_init__(self) -> None:
        for name, allowed in {**literal_choices(ShieldConfig), "solver": SOLVERS}.items():
            if getattr(self, name) not in allowed:
                raise ConfigError(f"{name} must be one of {allowed}, got {getattr(self, name)!r}")
        backend = "daqp" if self.solver == "qpsolvers-daqp" else self.solver
        if backend != "daqp":
            import qpsolvers  # only to list what is installed

            if backend not in qpsolvers.available_solvers:
                raise ConfigError(f"solver {self.solver!r} is not installed (pip install "
                                  f"{backend}); installed: {qpsolvers.available_solvers}")
        if not (_is_number(self.safety_margin) and 0 <= self.safety_margin <= MAX_SAFETY_MARGIN):
            raise ConfigError(f"safety_margin must be a number in [0, {MAX_SAFETY_MARGIN:g}] m, "
                              f"got {self.safety_margin!r}")
        if not (0.0 <= self.message_loss < 1.0):
            raise ConfigError(f"message_loss must be in [0, 1), got {self.message_loss!r}")
        if not isinstance(self.message_delay, int) or self.message_delay < 0:
            raise ConfigError(f"message_delay must be an integer >= 0, got {self.message_delay!r}")
        for name, low in (("max_rounds", 1), ("admm_max_rounds", 1), ("admm_extra_rounds", 0)):
            value = getattr(self, name)
            if (not isinstance(value, int) or isinstance(value, bool)
                    or not low <= value <= MAX_ROUNDS):
                raise ConfigError(f"{name} must be an integer in [{low}, {MAX_ROUNDS}], got "
                                  f"{value!r}")
        for name, low, high in (("admm_rho", 1e-6, 1e6), ("admm_tightening", 0.0, 1e-2),
                                ("admm_tolerance", 1e-12, 1.0)):
            value = getattr(self, name)
            if not (_is_number(value) and low <= value <= high):
                raise ConfigError(f"{name} must be a number in [{low:g}, {high:g}], got {value!r}")
        for name in ("braking_rows", "pair_braking_rows", "formation_stop_row",
                     "sensing_speed_row"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"{name} must be True or False, got {getattr(self, name)!r}")
        if not (_is_number(self.braking_alpha) and 0 < self.braking_alpha < inf):
            raise ConfigError(f"braking_alpha must be a finite number > 0 [1/s], got "
                              f"{self.braking_alpha!r}")
        if not (_is_number(self.braking_budget) and 0 < self.braking_budget <= 1):
            raise ConfigError(f"braking_budget must be in (0, 1] (a share of u_max / m), got "
                              f"{self.braking_budget!r}")

    @classmethod
    def authors(cls, **changes: Any) -> ShieldConfig:
        """The algorithm as the paper and its authors' code run it, with this project's fixes
        to the negotiation (docs/math.md §8.3) but none of its additions: the additive box, no
        braking, pair braking or sensing speed rows, the box-only final fallback. The default
        before the braking rows (docs/evaluation.md)."""
        return cls(**{"box": "additive", "braking_rows": False, "pair_braking_rows": False,
                      "sensing_speed_row": False, "final_fallback": "box_only", **changes})

    @classmethod
    def paper_literal(cls, **changes: Any) -> ShieldConfig:
        """The paper's exact algorithm where it is executable: :meth:`authors` with the
        literal capability LP and the 1/tau neighbour scaling as printed."""
        return cls.authors(**{"capability_lp": "paper_literal",
                              "neighbor_accel_scaling": "paper_inverse_tau", **changes})

    @classmethod
    def negotiation_plus(cls, **changes: Any) -> ShieldConfig:
        """Defaults plus this project's two negotiation changes (not in the paper): a per-row
        deficit split and responders that protect their own capability. Measured in
        docs/shield.md: far more negotiations converge; the paper demo is unchanged."""
        return cls(deficit_split="per_row", protect_own_capability=True, **changes)

    @classmethod
    def input_aware(cls, **changes: Any) -> ShieldConfig:
        """:meth:`authors` plus braking rows against obstacles and the least-violation final
        fallback, on the additive box (not in the paper): the first step towards today's
        default, measured in docs/evaluation.md."""
        return cls.authors(**{"braking_rows": True, "final_fallback": "least_violation",
                              **changes})

    def replace(self, **changes: Any) -> ShieldConfig:
        """A validated copy with ``changes`` applied."""
        names = {f.name for f in dataclasses.fields(self)}
        unknown = sorted(set(changes) - names)
        if unknown:
            raise ConfigError(f"unknown shield option(s) {unknown}; valid: {sorted(names)}")
        return dataclasses.replace(self, **changes)


PRESETS = {"default": ShieldConfig, "authors": ShieldConfig.authors,
           "paper_literal": ShieldConfig.paper_literal,
           "negotiation_plus": ShieldConfig.negotiation_plus,
           "input_aware": ShieldConfig.input_aware}
