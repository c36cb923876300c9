"""Stacking the rows of every agent into its local problem (docs/math.md §4.6).

All (agent, obstacle) and (agent, robot) pairs are built in one vectorised pass, then sliced per
agent. An agent's rows are the static obstacles within its sensing radius followed by the robots
within it; row counts vary with time.

Each robot's :class:`~ccbf_env.cbf.problems.LocalProblem` holds only what it senses or hears
from its formation neighbours (:mod:`ccbf_env.cbf.problems`).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from ccbf_env.cbf.barriers import (
    Gains,
    agent_rows,
    braking_rows,
    pair_braking_rows,
    sensing_speed_rows,
    stopping_margins,
)
from ccbf_env.cbf.compiled import compiled
from ccbf_env.cbf.config import ShieldConfig
from ccbf_env.cbf.model import (
    edge_formation_acceleration,
    edge_stiffness_blocks,
    scatter_add,
    scatter_bins,
)
from ccbf_env.cbf.params import BarrierParams, FormationModel, FormationSetting
from ccbf_env.cbf.problems import LocalProblem, StepProblems, own_rows
from ccbf_env.cbf.sensing import ObjectSensing
from ccbf_env.errors import ConfigError

FloatArray = NDArray[np.float64]


def correction_box(u_nominal: FloatArray, a_bar: FloatArray, model: FormationModel,
                   box: str, mass: FloatArray | None = None) -> tuple[FloatArray, FloatArray]:
    """Box on u^s [m/s^2] (docs/math.md §4.7).

    ``"additive"``: |w_i - m_i u_i^s| <= u_max (the authors' code);
    ``"total"``: |m_i (a_bar_i - u_i^s)| <= u_max (the paper's U_i^s). ``mass`` (one per row
    of ``u_nominal``) defaults to ``model.mass``; K stacked formations pass it tiled.
    """
    m = (model.mass if mass is None else mass)[:, None]
    centre = u_nominal / m if box == "additive" else a_bar
    half = model.u_max / m
    return centre - half, centre + half


class BatchRows:
    """The rows of K formations of one builder at one step, built in one array pass.

    Robots are stacked formation-major (global index ``g = k * N + i``) and every row array is
    sorted by robot, so formation k's rows are one contiguous block; :meth:`formation` slices
    it into that formation's :class:`StepProblems` (local indices, as if built alone). The
    per-robot flags are computed once for all K * N robots and read as (K, N) arrays.

    Attributes
    ----------
    zero_admissible, q_nonnegative, min_h, n_rows : (K, N) the :class:`StepProblems` flags of
        every formation.
    """

    def __init__(self, builder: ConstraintBuilder, n_formations: int, pairs: _PairIndex,
                 arrays: dict[str, FloatArray], lb: FloatArray, ub: FloatArray,
                 S_edges: FloatArray) -> None:
        self._builder = builder
        self.n_formations = n_formations
        bounds = pairs.bounds
        self._bounds, self._obstacle_bounds = bounds, pairs.obstacle_bounds
        self._arrays, self._S_edges = arrays, S_edges
        self.lb, self.ub = lb, ub
        robots = bounds.size - 1
        n_rows = bounds[1:] - bounds[:-1]
        owner = pairs.rows  # each row's robot (the rows are sorted by robot)
        self._owner, self._obstacle_owner = owner, pairs.obstacle_owner
        self._pair_owner, self._pair_bounds = pairs.pair_owner, bounds - pairs.obstacle_bounds
        self._labels, self._alpha0 = pairs.labels, builder.gains.alpha0
        # The sets are judged at the true safety distances: the shield's own margin, then
        # SET_TOLERANCE, may be spent.
        self._set_tolerance = builder.config.safety_margin + SET_TOLERANCE
        self._zero_within: dict[tuple[float, bool], NDArray[np.bool_]] = {}
        box_ok = (lb <= 0.0).all(axis=1) & (ub >= 0.0).all(axis=1)
        violated = np.bincount(owner, arrays["h1"] < 0.0, robots)
        self._robots = np.arange(robots)
        for key, key_owner in (("hb", pairs.obstacle_owner), ("stop_h", pairs.obstacle_owner),
                               ("hp", pairs.pair_owner), ("hs", self._robots)):
            if key in arrays:
                violated = violated + np.bincount(key_owner, arrays[key] < 0.0, robots)
        zero_admissible = box_ok & (violated == 0)
        q_nonnegative = np.bincount(owner, arrays["q"] < 0.0, robots) == 0
        # Segment minima; the appended inf closes the last segment and fills empty ones.
        minima = np.minimum.reduceat(np.concatenate([arrays["h"], _INF]), bounds[:-1])
        min_h = np.where(n_rows > 0, minima, np.inf)
        shape = (n_formations, robots // n_formations)
        self.zero_admissible = zero_admissible.reshape(shape)
        self.q_nonnegative = q_nonnegative.reshape(shape)
        self.min_h = min_h.reshape(shape)
        self.n_rows = n_rows.reshape(shape)

    def own_rows(self, g: int) -> tuple[FloatArray, FloatArray]:
        """Robot g's (global index ``k * N + i``) :attr:`LocalProblem.own_G` and ``own_h``."""
        a, s = self._arrays, slice(self._bounds[g], self._bounds[g + 1])
        o = slice(self._obstacle_bounds[g], self._obstacle_bounds[g + 1])
        pr = slice(self._pair_bounds[g], self._pair_bounds[g + 1])
        Gb, hb = (a["Gb"][o], a["hb"][o]) if "hb" in a else (_NO_G, _NO_H)
        Gp, hp = (a["Gp"][pr], a["hp"][pr]) if "hp" in a else (_NO_G, _NO_H)
        Gs, hs = (a["Gs"][g:g + 1], a["hs"][g:g + 1]) if "hs" in a else (_NO_G, _NO_H)
        return own_rows(a["G1"][s], a["h1"][s], Gb, hb, Gp, hp, Gs, hs)

    def capability_rows(self, g: int) -> tuple[FloatArray, FloatArray]:
        """Robot g's second-order rows (B, q) of :class:`LocalProblem`."""
        s = slice(self._bounds[g], self._bounds[g + 1])
        return self._arrays["B"][s], self._arrays["q"][s]

    def capability_at(self, points: FloatArray) -> FloatArray:
        """(K, N) each robot's smallest capability row B u + q at its point u, ``points``
        (K, N, 2); ``inf`` for a robot without rows, NaN for a NaN point."""
        B, u = self._arrays["B"], points.reshape(-1, 2)[self._owner]
        values = B[:, 0] * u[:, 0] + B[:, 1] * u[:, 1] + self._arrays["q"]
        # Segment minima as for min_h: the appended inf closes the last segment.
        minima = np.minimum.reduceat(np.concatenate([values, _INF]), self._bounds[:-1])
        return np.where(self.n_rows > 0, minima.reshape(self.n_rows.shape), np.inf)

    def zero_within(self, tol: float, with_own_rows: bool = True) -> NDArray[np.bool_]:
        """(K, N) u = 0 keeps every robot's box, and with ``with_own_rows`` its own rows, up
        to ``tol``: ``0 >= lb - tol``, ``0 <= ub + tol``, ``0 <= h + tol (1 + |h|)`` for
        each own row G u <= h, the same arithmetic as a per-robot test of u = 0."""
        key = (tol, with_own_rows)
        if key in self._zero_within:
            return self._zero_within[key]
        ok = ((0.0 >= self.lb - tol).all(axis=1) & (0.0 <= self.ub + tol).all(axis=1))
        if with_own_rows:
            for rhs, owner in (("h1", self._owner), ("hb", self._obstacle_owner),
                               ("hp", self._pair_owner), ("hs", self._robots)):
                if rhs in self._arrays:
                    h = self._arrays[rhs]
                    broken = ~(0.0 <= h + tol * (1.0 + np.abs(h)))
                    ok &= np.bincount(owner, broken, ok.size) == 0
        self._zero_within[key] = ok = ok.reshape(self.zero_admissible.shape)
        return ok

    def state_failures(self) -> tuple[NDArray[np.int64], dict[int, str]]:
        """Which robots' states lie outside the set their rows keep invariant (docs/math.md
        §11.3), within :data:`SET_TOLERANCE` of the sets at the true safety distances (the
        shield's ``safety_margin`` taken off).

        Returns (K, N) codes, 0 for a robot inside every set, else the first condition it
        breaks in :data:`STATE_FAILURES` order (index + 1), and a message per failing robot
        (global index ``k * N + i``) that names the sensed object and the value.
        """
        a = self._arrays
        codes, rows = np.empty(self._bounds.size - 1, np.int64), np.empty_like(self._bounds[1:])
        _state_codes(a["gap"], a["margin"], a["phi1"], a["r"], self._bounds,
                     float(self._alpha0), float(self._set_tolerance), codes, rows)
        messages = {}
        if "speed_h" in a:
            fast = (codes == 0) & (a["speed_h"] < -self._set_tolerance)
            codes[fast] = len(STATE_FAILURES)
            for g in np.flatnonzero(fast).tolist():
                messages[g] = STATE_MESSAGES[-1].format(value=a["speed_h"][g])
        for g in np.flatnonzero((codes > 0) & (codes < len(STATE_FAILURES))).tolist():
            at, code = int(rows[g]), int(codes[g])
            label = int(self._labels[at])
            thing = f"obstacle {label}" if label >= 0 else f"agent_{-label - 1}"
            value = (-a["gap"][at], a["margin"][at], _first_order(a["phi1"][at], a["gap"][at],
                                                                   a["r"][at]))[code - 1]
            messages[g] = STATE_MESSAGES[code - 1].format(thing=thing, value=value)
        return codes.reshape(self.n_rows.shape), messages

    def formation(self, k: int) -> StepProblems:
        """Formation k's :class:`StepProblems` (views into the batch's arrays)."""
        b = self._builder
        n, n_edges = b.model.n_agents, b.ei.size
        first, last = k * n, (k + 1) * n
        rows = slice(self._bounds[first], self._bounds[last])
        obstacle_rows = slice(self._obstacle_bounds[first], self._obstacle_bounds[last])
        pair_rows = slice(self._pair_bounds[first], self._pair_bounds[last])
        arrays = {key: value[obstacle_rows if key in OBSTACLE_ROW_KEYS else
                             pair_rows if key in PAIR_ROW_KEYS else
                             slice(first, last) if key in ROBOT_ROW_KEYS else rows]
                  for key, value in self._arrays.items()}
        return StepProblems(
            b, self._bounds[first:last + 1] - rows.start, arrays, self.lb[first:last],
            self.ub[first:last], self._S_edges[k * n_edges:(k + 1) * n_edges],
            self._obstacle_bounds[first:last + 1] - obstacle_rows.start,
            (self.zero_admissible[k], self.q_nonnegative[k], self.min_h[k]))


#: Row arrays with one entry per sensed static obstacle (the others have one per sensed object).
OBSTACLE_ROW_KEYS = frozenset({"Gb", "hb", "stop_G", "stop_h"})
#: Row arrays with one entry per sensed robot.
PAIR_ROW_KEYS = frozenset({"Gp", "hp"})
#: Row arrays with one entry per robot.
ROBOT_ROW_KEYS = frozenset({"Gs", "hs", "speed_h"})
_INF = np.array([np.inf])
_NO_G, _NO_H = np.zeros((0, 2)), np.zeros(0)
#: Distance [m] by which a state may sit outside a set drawn at the true safety distance (the
#: shield's ``safety_margin`` left out) and still count as inside it: the tolerance of every
#: safety metric (``metrics.SAFETY_TOLERANCE``). The rows keep the margin, 5 mm by default,
#: against the semi-implicit Euler physics' overshoot of a boundary they hold in continuous
#: time; a certificate may spend it.
SET_TOLERANCE = 1e-3
#: The state conditions a certificate checks, in the order a failure is reported:
#: inside the safety distance (gap < 0), unable to stop in time at the braking budget
#: (stopping margin < 0), outside the first-order set (phi1 < 0, scaled to a speed), too fast
#: to stop within the sensing radius (the sensing speed barrier h_s < 0; docs/math.md §11.5).
STATE_FAILURES = ("inside_safety_distance", "cannot_stop", "first_order_set", "outruns_sensing")
STATE_MESSAGES = (
    "{value:.4g} m inside the safety distance of {thing}",
    "cannot stop short of {thing} at the braking budget (stopping margin {value:.4g} m)",
    "outside the first-order set of {thing} (phi1 / 2|d| = {value:.4g} m/s)",
    "too fast to stop within its sensing radius at the braking budget (sensing speed "
    "margin {value:.4g} m)",
)


def sensing_horizon(sensing_radius: float | None, obstacle_r: FloatArray,
                    pair_r: float | None) -> float | None:
    """H_0 [m] of the sensing speed rows (docs/math.md §11.5): the room a sensing radius R
    leaves to stop in before an object first sensed, R - max r_io for a static obstacle and
    (R - D) / 2 for a robot (both may close in); None without a sensing radius.

    Raises
    ------
    ConfigError
        If R leaves no room (H <= 0).
    """
    if sensing_radius is None:
        return None
    room = [sensing_radius - float(obstacle_r.max())] if obstacle_r.size else []
    if pair_r is not None:
        room.append((sensing_radius - pair_r) / 2.0)
    if not room:
        return None
    horizon = min(room)
    if horizon <= 0.0:
        largest = max(float(obstacle_r.max(initial=0.0)), pair_r or 0.0)
        raise ConfigError(
            f"sensing_radius {sensing_radius:g} m leaves no room to stop before what a robot "
            f"first senses (the sensing speed rows, docs/math.md §11.5): it must exceed the "
            f"largest safety distance plus the shield's margin ({largest:g} m), or set "
            f"ShieldConfig(sensing_speed_row=False)")
    return horizon


def sampled_horizon(horizon: float, budget: FloatArray, period: float) -> FloatArray:
    """(N,) H_i [m]: ``horizon`` less one control period's travel at the speed cap
    sqrt(2 a_i H_i) it leaves, H_i = horizon - sqrt(2 a_i H_i) T (an object may first be
    sensed that far inside the sensing radius), solved for sqrt(H_i)."""
    b = np.sqrt(2.0 * budget) * period
    root = (-b + np.sqrt(b * b + 4.0 * horizon)) / 2.0
    return root * root


def _first_order(phi1: float, gap: float, r: float) -> float:
    # phi1 / (2 |d|): the first-order condition as a speed [m/s] (|d| = gap + r).
    return phi1 / (2.0 * max(gap + r, 1e-12))


@compiled
def _state_codes(gap: FloatArray, margin: FloatArray, phi1: FloatArray, r: FloatArray,
                 bounds: NDArray[np.intp], alpha0: float, tol: float,
                 codes: NDArray[np.int64], rows: NDArray[np.intp]) -> None:
    # Per robot: the first condition of STATE_FAILURES it breaks (1, 2, 3; 0 for none) and the
    # first of its rows (sorted by robot) that breaks it.
    for g in range(bounds.size - 1):
        codes[g], rows[g] = 0, -1
        for e in range(bounds[g], bounds[g + 1]):
            if gap[e] < -tol:
                code = 1
            elif margin[e] < -tol:
                code = 2
            elif phi1[e] / (2.0 * max(gap[e] + r[e], 1e-12)) < -alpha0 * tol:
                code = 3
            else:
                continue
            if codes[g] == 0 or code < codes[g]:
                codes[g], rows[g] = code, e
            if code == 1:
                break


class _PairIndex:
    """Index arrays of one step's sensed (robot, object) pairs of K stacked formations:
    ``rows`` the robot (global index, sorted), ``cols`` the object (obstacles 0..M-1, then
    robots), ``bounds`` each robot's first pair, ``talks`` whether the object is a
    communicating neighbour. Made once for fixed pairs (no sensing radius), else per step."""

    def __init__(self, builder: ConstraintBuilder, st: _Stacked, rows: NDArray[np.intp],
                 cols: NDArray[np.intp], bounds: NDArray[np.intp],
                 talks: NDArray[np.bool_]) -> None:
        n, m = builder.model.n_agents, builder.n_obstacles
        self.rows, self.cols, self.bounds, self.talks = rows, cols, bounds, talks
        self.robot = cols >= m
        # The sensed robot's global index (0 for an obstacle, whose values are masked).
        self.other = np.where(self.robot, rows - rows % n + cols - m, 0)
        self.obstacle = np.nonzero(~self.robot)[0]
        self.obstacle_owner = rows[self.obstacle]
        self.obstacle_bounds = np.searchsorted(self.obstacle_owner, np.arange(bounds.size))
        self.pair = np.nonzero(self.robot)[0]
        self.pair_owner, self.pair_other = rows[self.pair], self.other[self.pair]
        self.b_over_m, self.inv_m = st.b_over_m[rows], st.inv_m[rows]
        self.object_r, self.labels = builder.object_r[cols], builder.labels[cols]


class _Stacked:
    """The builder's fixed per-robot and per-edge arrays tiled over K formations."""

    def __init__(self, builder: ConstraintBuilder, k: int) -> None:
        model, n, n_edges = builder.model, builder.model.n_agents, builder.ei.size
        offset = np.repeat(np.arange(k) * n, n_edges)
        self.ei = np.tile(builder.ei, k) + offset
        self.ej = np.tile(builder.ej, k) + offset
        self.bins = scatter_bins(self.ei)
        self.k_e, self.R_e = np.tile(builder.k_e, k), np.tile(builder.R_e, k)
        self.mass, self.damping = np.tile(model.mass, k), np.tile(model.damping, k)
        self.inv_m, self.b_over_m = np.tile(builder.inv_m, k), np.tile(builder.b_over_m, k)
        self.braking_budget = np.tile(builder.braking_budget, k)
        self.horizon = None if builder.horizon is None else np.tile(builder.horizon, k)
        self.pairs = None
        if builder.fixed_pairs is not None:
            rows, cols, bounds, talks = builder.fixed_pairs
            per = rows.size
            rows = np.tile(rows, k) + np.repeat(np.arange(k) * n, per)
            self.pairs = _PairIndex(builder, self, rows, np.tile(cols, k),
                                    np.searchsorted(rows, np.arange(k * n + 1)),
                                    np.tile(talks, k))
            # Each pair's obstacle centre (0 for a robot, taken from the state per step).
            self.static_targets = np.zeros((rows.size, 2))
            obstacle = self.pairs.obstacle
            self.static_targets[obstacle] = builder.obstacle_xy[self.pairs.cols[obstacle]]


class ConstraintBuilder:
    """Builds every agent's rows each step; the formation's fixed structure is prepared once.

    Every sensed object is a column of one list, the M obstacles then the N robots; a static
    obstacle is a robot at rest with no drift, so all rows come from one vectorised
    :func:`agent_rows` pass. Row-major pair indices are already sorted by agent with obstacles
    before robots (§4.6), so nothing is re-sorted. Without a sensing radius the pairs are fixed
    and indexed once; with one, a step costs O(N (M + N) + E) array work, no Python loop.
    """

    def __init__(self, model: FormationModel, barrier: BarrierParams, obstacles: FloatArray,
                 config: ShieldConfig) -> None:
        self.model, self.barrier, self.config = model, barrier, config
        n, m = model.n_agents, obstacles.shape[0]
        self.n_obstacles = m
        self.inv_m = 1.0 / model.mass
        self.b_over_m = model.damping * self.inv_m
        # Braking budgets [m/s^2]: a fraction of the authority u_max / m that the box leaves
        # in every direction (docs/math.md §10); the formation's is its total over its mass.
        self.braking_budget = config.braking_budget * model.u_max * self.inv_m
        self.mass_share = model.mass / model.mass.sum()
        self.stop_budget = config.braking_budget * model.u_max * n / model.mass.sum()
        # Neighbours are the formation graph's edges (they talk); an edge with k = 0 has no
        # spring, so its stiffness block is zero, but it still negotiates.
        self.ei, self.ej = np.nonzero(model.graph)
        self.k_e = model.stiffness[self.ei, self.ej]
        self.R_e = model.rest_lengths[self.ei, self.ej]
        self.edge_bounds = np.searchsorted(self.ei, np.arange(n + 1))
        self.neighbors = [self.ej[self.edge_bounds[i]:self.edge_bounds[i + 1]] for i in range(n)]
        self.gains = Gains(barrier.alpha0, barrier.alpha1, barrier.alpha2)
        self.scale = (barrier.tau if config.neighbor_accel_scaling == "kinematic_tau"
                      else 1.0 / barrier.tau)
        r = barrier.sensing_radius
        self.radius_sq = None if r is None else float(r) * float(r)  # as sensing.py tests it
        # Columns: obstacles 0..M-1, then robots M..M+N-1.
        self.object_r = np.concatenate([
            obstacles[:, 2], np.full(n, barrier.agent_safety_distance)]) + \
            config.safety_margin
        self.labels = np.concatenate([np.arange(m), -np.arange(n) - 1])
        self.obstacle_xy = obstacles[:, :2].copy()
        candidate = np.ones((n, m + n), dtype=bool)
        candidate[:, m:] = config.inter_agent_rows & ~np.eye(n, dtype=bool)
        self.candidate = candidate
        # A non-neighbour robot does not communicate its drift: it is estimated by 0 (§4.4).
        self.communicates = np.zeros((n, m + n), dtype=bool)
        self.communicates[:, m:] = model.graph
        self.fixed_pairs = None if self.radius_sq is not None else self._pairs(candidate)
        room = sensing_horizon(r, self.object_r[:m], self.object_r[m] if n > 1 and
                               config.inter_agent_rows else None) \
            if config.sensing_speed_row else None
        self.horizon = None if room is None else sampled_horizon(room, self.braking_budget,
                                                                 barrier.period)
        self._stacked: dict[int, _Stacked] = {}
        self.sensing = (None if barrier.sensing_radius is None else
                        ObjectSensing(self.obstacle_xy, barrier.sensing_radius,
                                      config.inter_agent_rows))

    @classmethod
    def from_setting(cls, setting: FormationSetting, config: ShieldConfig) -> ConstraintBuilder:
        """The builder of a :class:`~ccbf_env.cbf.params.FormationSetting` (a Scenario is one)."""
        return cls(setting.model, setting.barrier, setting.obstacles, config)

    def _pairs(self, sensed: NDArray[np.bool_]) -> tuple[NDArray[np.intp], ...]:
        rows, cols = np.nonzero(sensed)  # row-major: by agent, obstacles first
        bounds = np.searchsorted(rows, np.arange(sensed.shape[0] + 1))
        return rows, cols, bounds, self.communicates[rows, cols]

    def build(self, P: FloatArray, V: FloatArray, u_nominal: FloatArray) -> StepProblems:
        """Rows of every agent at state (P, V) with nominal forces ``u_nominal`` [N]."""
        return self.build_batch(P[None], V[None], u_nominal[None]).formation(0)

    def stacked(self, k: int) -> _Stacked:
        """The fixed arrays of K stacked formations (built once per K)."""
        if k not in self._stacked:
            self._stacked[k] = _Stacked(self, k)
        return self._stacked[k]

    def build_batch(self, P: FloatArray, V: FloatArray, u_nominal: FloatArray) -> BatchRows:
        """Rows of K formations at states (P, V), each (K, N, 2), with nominal forces
        ``u_nominal`` (K, N, 2) [N], in one array pass.

        Each formation's rows equal those :meth:`build` gives it alone: every row is computed
        from its own robot's and its own formation's values only.
        """
        model, m = self.model, self.n_obstacles
        n_formations, n = P.shape[:2]
        st = self.stacked(n_formations)
        Pf, Vf = P.reshape(-1, 2), V.reshape(-1, 2)
        Wf = u_nominal.reshape(-1, 2)
        a_bar = (edge_formation_acceleration(Pf, Vf, st.ei, st.ej, st.k_e, st.R_e, st.damping,
                                             st.mass)
                 + Wf * st.inv_m[:, None])
        S_e = edge_stiffness_blocks(Pf, st.ei, st.ej, st.k_e, st.R_e)
        SV_e = np.einsum("eab,eb->ea", S_e, Vf[st.ej] - Vf[st.ei])
        robots = n_formations * n
        SV = scatter_add(st.bins, SV_e, robots)
        lb, ub = correction_box(Wf, a_bar, model, self.config.box, st.mass)

        if st.pairs is None and n_formations == 1:
            # One formation, perhaps a large one: k-d trees beyond a few thousand pairs
            # (sensing.py), the same pairs as the dense test below.
            rows, cols = self.sensing.pairs(Pf)
            pairs = _PairIndex(self, st, rows, cols, np.searchsorted(rows, np.arange(robots + 1)),
                               self.communicates.ravel()[rows * (m + n) + cols])
            d = Pf[rows] - np.concatenate([self.obstacle_xy, Pf])[cols]
        elif st.pairs is None:
            # K small formations: per-axis (K, N, M + N) differences, dense.
            dx = np.concatenate([P[:, :, 0:1] - self.obstacle_xy[None, None, :, 0],
                                 P[:, :, None, 0] - P[:, None, :, 0]], axis=2)
            dy = np.concatenate([P[:, :, 1:2] - self.obstacle_xy[None, None, :, 1],
                                 P[:, :, None, 1] - P[:, None, :, 1]], axis=2)
            sensed = self.candidate & (dx * dx + dy * dy <= self.radius_sq)
            kk, ii, cols = np.nonzero(sensed)  # row-major: by formation, robot, obstacles first
            rows = kk * n + ii
            pairs = _PairIndex(self, st, rows, cols, np.searchsorted(rows, np.arange(robots + 1)),
                               self.communicates[ii, cols])
            d = np.column_stack([dx[kk, ii, cols], dy[kk, ii, cols]])
        else:
            pairs = st.pairs
            rows = pairs.rows
            target = np.where(pairs.robot[:, None], Pf.take(pairs.other, axis=0),
                              st.static_targets)
            d = Pf.take(rows, axis=0) - target
        robot, other = pairs.robot, pairs.other
        v_k = np.where(robot[:, None], Vf.take(other, axis=0), 0.0)
        a_bar_k = np.where(pairs.talks[:, None], a_bar.take(other, axis=0), 0.0)
        terms, exact = agent_rows(d, Vf.take(rows, axis=0), v_k, a_bar.take(rows, axis=0),
                                  a_bar_k, SV.take(rows, axis=0), pairs.b_over_m, pairs.inv_m,
                                  pairs.object_r, self.gains)
        # The certificate's state test (docs/math.md §11.3): the gap, and the gap left after
        # braking at the budget (the pair's summed budgets against a robot).
        v_i = Vf.take(rows, axis=0)
        budget = st.braking_budget.take(rows) + np.where(
            robot, st.braking_budget.take(other), 0.0)
        gap, margin = stopping_margins(d, v_i - v_k, pairs.object_r, budget)
        arrays = {"h": terms.h, "G1": terms.G1, "h1": terms.h1, "B": terms.B, "q": terms.q,
                  "d": d, "labels": pairs.labels, "exact": exact, "phi1": terms.phi1,
                  "r": pairs.object_r, "gap": gap, "margin": margin}
        if self.config.pair_braking_rows:
            at, owners, others = pairs.pair, pairs.pair_owner, pairs.pair_other
            share = pair_braking_rows(d[at], Vf[owners] - Vf[others], a_bar[owners],
                                      pairs.object_r[at], st.braking_budget[owners],
                                      st.braking_budget[others], self.config.braking_alpha)
            arrays.update(Gp=share.G, hp=share.rhs)
        if st.horizon is not None:
            speed = sensing_speed_rows(Vf, a_bar, st.braking_budget, st.horizon,
                                       self.config.braking_alpha)
            arrays.update(Gs=speed.G, hs=speed.rhs, speed_h=speed.h)
        # Braking and stop rows: static obstacles only (robots keep their reciprocal rows).
        # Pairs are sorted by robot, so the obstacle pairs stay grouped by robot too.
        obstacle = pairs.obstacle
        if self.config.braking_rows or self.config.formation_stop_row:
            owners, d_o = pairs.obstacle_owner, d[obstacle]
            r_o = pairs.object_r[obstacle]
            alpha_b = self.config.braking_alpha
            if self.config.braking_rows:
                own = braking_rows(d_o, Vf[owners], a_bar[owners], r_o,
                                   st.braking_budget[owners], alpha_b)
                arrays.update(Gb=own.G, hb=own.rhs)
            if self.config.formation_stop_row:
                # The springs are internal forces: they cancel in the centre of mass's drift.
                v_c = np.einsum("i,kid->kd", self.mass_share, V)
                a_c = np.einsum("i,kid->kd", self.mass_share, a_bar.reshape(n_formations, n, 2))
                formation = owners // n
                stop = braking_rows(d_o, v_c[formation], a_c[formation], r_o,
                                    np.full(obstacle.size, self.stop_budget), alpha_b)
                arrays.update(stop_G=stop.G, stop_h=stop.rhs)
        return BatchRows(self, n_formations, pairs, arrays, lb, ub, S_e)


def build_local_problems(positions: FloatArray, velocities: FloatArray, u_nominal: FloatArray,
                         setting: FormationSetting, config: ShieldConfig) -> list[LocalProblem]:
    """Every agent's :class:`LocalProblem` from the joint state and nominal forces [N]."""
    return ConstraintBuilder.from_setting(setting, config).build(
        positions, velocities, u_nominal).problems()
