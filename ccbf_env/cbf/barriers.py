"""High-order CBF rows per (agent, obstacle) pair (docs/math.md §4.3, §4.4).

Every function broadcasts over a leading axis of rows: one row per (agent i, sensed obstacle o)
pair. Inputs are already gathered per row (``d = p_i - p_o`` etc.).

=========  ===========  =======  ==========================================================
symbol     code         shape    meaning
=========  ===========  =======  ==========================================================
h          h            (R,)     ||d||^2 - r^2, safe set h >= 0
phi^1      phi1         (R,)     2 d.v_i + alpha0 h (first barrier of the chain)
psi        psi          (R,)     L_f phi1 (with the factor 2 restored, §4.1)
L_g phi1   -2 d         (R, 2)   under g_bar = -g, sign corrected (§4.1)
1st row    G1, h1       (R,2),R  G1 u_i^s <= h1  <=>  phi^2 = psi - 2 d.u^s + alpha1 phi1 >= 0
B_{i,o}    B            (R, 2)   coefficient of u_i^s in Phi (§4.3)
q_{i,o}    q            (R,)     remaining terms of Phi
a_{ij,o}   a            (R,2)    velocity-level effect of neighbour j: -dpsi/dp_j (§4.3)
=========  ===========  =======  ==========================================================

Phi = phi1'' + beta phi1' + alpha1 alpha2 phi1 = B u_i^s + q + sum_j A_ij u_j^s with
beta = alpha1 + alpha2 and A_ij = scale * a_ij (scale tau or 1/tau, §8.5).

Braking rows (docs/math.md §10) are first-order CBF rows on a barrier that already holds the
stopping distance under a braking budget a_b, so they see the force bound that the chain above
ignores: h_b = dist - r - s(dist')^2 / (2 a_b), s = softplus(-dist'), row h_b' + alpha_b h_b >= 0.
Pair braking rows (docs/math.md §11) do the same for two robots that both brake: the barrier of
Wang, Ames & Egerstedt (IEEE T-RO 2017), h_p = sqrt(2 A (dist - r)) + e.w, its row split between
the two robots in proportion to their budgets. Sensing speed rows (docs/math.md §11.5) keep
each robot slow enough to stop within its sensing radius, before whatever it does not sense
yet. :func:`stopping_margins` is the certificate's test that a robot can still stop short of
what it senses (docs/math.md §11.3).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ccbf_env.cbf.compiled import compiled

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Gains:
    """Linear class-K gains alpha0, alpha1, alpha2 of the barrier chain [1/s]."""

    alpha0: float
    alpha1: float
    alpha2: float

    @property
    def beta(self) -> float:
        """beta = alpha1 + alpha2 (docs/math.md §4.2)."""
        return self.alpha1 + self.alpha2


@dataclass
class RowTerms:
    """Barrier values and constraint rows for a batch of R (agent, obstacle) pairs."""

    h: FloatArray
    phi1: FloatArray
    psi: FloatArray
    G1: FloatArray
    h1: FloatArray
    B: FloatArray
    q: FloatArray


def _dot(x: FloatArray, y: FloatArray) -> FloatArray:
    # Row-wise 2-D dot product; explicit columns beat einsum for short rows.
    return x[:, 0] * y[:, 0] + x[:, 1] * y[:, 1]


def obstacle_rows(d: FloatArray, v: FloatArray, a_bar: FloatArray, SV: FloatArray,
                  b_over_m: FloatArray, inv_m: FloatArray, r: FloatArray, g: Gains) -> RowTerms:
    """Rows of agent i against a static obstacle (docs/math.md §4.3).

    Parameters
    ----------
    d : (R, 2) p_i - p_o.
    v : (R, 2) v_i.
    a_bar : (R, 2) drift acceleration of agent i (formation + nominal).
    SV : (R, 2) sum_j S_ij (v_j - v_i) of agent i.
    b_over_m, inv_m : (R,) b_i / m_i and 1 / m_i.
    r : (R,) safety distance (plus the shield's margin).

    Notes
    -----
    h = |d|^2 - r^2;  phi1 = 2 d.v + alpha0 h;  psi = 2|v|^2 + 2 alpha0 d.v + 2 d.a_bar.
    First-order row: 2 d.u^s <= psi + alpha1 phi1.
    B = -[6 v + 2 (alpha0 + beta - b_i/m_i) d].
    q = 2 alpha0 |v|^2 + 6 v.a_bar + (2/m_i) d.SV + 2 (alpha0 - b_i/m_i) d.a_bar
        + beta psi + alpha1 alpha2 phi1.
    These are :func:`agent_rows` for a "robot" at rest with no drift (w = v_i, a_bar_k = 0),
    which is how the shield evaluates them: one pass over every sensed object.
    """
    zero = np.zeros_like(v)
    terms, _ = agent_rows(d, v, zero, a_bar, zero, SV, b_over_m, inv_m, r, g)
    return terms


def agent_rows(d: FloatArray, v_i: FloatArray, v_k: FloatArray, a_bar_i: FloatArray,
               a_bar_k: FloatArray, SV: FloatArray, b_over_m: FloatArray, inv_m: FloatArray,
               r: FloatArray, g: Gains) -> tuple[RowTerms, FloatArray]:
    """Reciprocal-share rows of agent i against another robot k (docs/math.md §4.4).

    Agent i carries phi1_ik = 2 d.v_i + alpha0 h with d = p_i - p_k; robot k carries the mirror
    share, and the two sum to h' + 2 alpha0 h, so h >= 0 holds when both filters hold.
    ``a_bar_k`` is k's drift (communicated by a neighbour, estimated 0 for a non-neighbour).

    Returns
    -------
    terms : the rows; first-order row 2 d.u_i^s <= psi + alpha1 phi1 with
        psi = 2 w.v_i + 2 d.a_bar_i + 2 alpha0 d.w, w = v_i - v_k.
    exact_k : (R, 2) exact acceleration-level coefficient of u_k^s in Phi: 2 v_i + 2 alpha0 d.

    Notes
    -----
    With w = v_i - v_k and a_rel = a_bar_i - a_bar_k:
    B = -[2 v_i + 4 w + 2 (alpha0 + beta - b_i/m_i) d];
    q = 2 a_rel.v_i + 4 w.a_bar_i + 2 d.((1/m_i) SV - (b_i/m_i) a_bar_i) + 2 alpha0 |w|^2
        + 2 alpha0 d.a_rel + beta psi + alpha1 alpha2 phi1.
    One compiled pass over the rows (the shield builds them every step).
    """
    rows = d.shape[0]
    scalars, vectors = np.empty((5, rows)), np.empty((3, rows, 2))
    _agent_rows(d, v_i, v_k, a_bar_i, a_bar_k, SV, b_over_m, inv_m, r, float(g.alpha0),
                float(g.alpha1), float(g.alpha2), scalars, vectors)
    h, phi1, psi, h1, q = scalars
    G1, B, exact_k = vectors
    return RowTerms(h, phi1, psi, G1, h1, B, q), exact_k


@compiled
def _agent_rows(d: FloatArray, v_i: FloatArray, v_k: FloatArray, a_bar_i: FloatArray,
                a_bar_k: FloatArray, SV: FloatArray, b_over_m: FloatArray, inv_m: FloatArray,
                r: FloatArray, a0: float, alpha1: float, alpha2: float, scalars: FloatArray,
                vectors: FloatArray) -> None:
    # scalars: h, phi1, psi, h1, q; vectors: G1, B, exact_k. The operations in the order
    # of the formulas above, left to right (the rows' tests hold them to the model's).
    beta = alpha1 + alpha2
    for e in range(d.shape[0]):
        dx, dy, vx, vy = d[e, 0], d[e, 1], v_i[e, 0], v_i[e, 1]
        wx, wy = vx - v_k[e, 0], vy - v_k[e, 1]
        ax, ay = a_bar_i[e, 0], a_bar_i[e, 1]
        rx, ry = ax - a_bar_k[e, 0], ay - a_bar_k[e, 1]
        bm = b_over_m[e]
        h = (dx * dx + dy * dy) - r[e] * r[e]
        phi1 = 2.0 * (dx * vx + dy * vy) + a0 * h
        psi = (2.0 * (wx * vx + wy * vy) + 2.0 * (dx * ax + dy * ay)
               + 2.0 * a0 * (dx * wx + dy * wy))
        sx, sy = inv_m[e] * SV[e, 0] - bm * ax, inv_m[e] * SV[e, 1] - bm * ay
        q = (2.0 * (rx * vx + ry * vy) + 4.0 * (wx * ax + wy * ay) + 2.0 * (dx * sx + dy * sy)
             + 2.0 * a0 * (wx * wx + wy * wy) + 2.0 * a0 * (dx * rx + dy * ry) + beta * psi
             + alpha1 * alpha2 * phi1)
        c = 2.0 * (a0 + beta - bm)
        scalars[0, e], scalars[1, e], scalars[2, e] = h, phi1, psi
        scalars[3, e], scalars[4, e] = psi + alpha1 * phi1, q
        vectors[0, e, 0], vectors[0, e, 1] = 2.0 * dx, 2.0 * dy
        vectors[1, e, 0] = -(2.0 * vx + 4.0 * wx + c * dx)
        vectors[1, e, 1] = -(2.0 * vy + 4.0 * wy + c * dy)
        vectors[2, e, 0] = 2.0 * vx + 2.0 * a0 * dx
        vectors[2, e, 1] = 2.0 * vy + 2.0 * a0 * dy


def neighbor_effect(S_ij: FloatArray, d: FloatArray, inv_m_i: float) -> FloatArray:
    """Velocity-level neighbour coefficients a_ij,o = -(2/m_i) (S_ij d)^T (docs/math.md §4.3).

    Parameters
    ----------
    S_ij : (n, 2, 2) stiffness blocks of agent i towards its n neighbours.
    d : (K, 2) the agent's row vectors d = p_i - p_o.

    Returns
    -------
    (K, n, 2): row o, neighbour j. Sum over all j equals 2 d^T J_i (§4.3 sanity property).
    """
    return -2.0 * inv_m_i * np.einsum("jab,kb->kja", S_ij, d)


# Sharpness beta of the softplus in the braking barrier [s/m] (docs/math.md §10).
BRAKING_SHARPNESS = 5.0


def softplus(x: FloatArray, sharpness: float) -> FloatArray:
    """log(1 + exp(sharpness x)) / sharpness, without overflow for large |x|."""
    return np.logaddexp(0.0, sharpness * x) / sharpness


def logistic(x: FloatArray) -> FloatArray:
    """1 / (1 + exp(-x)), the derivative of softplus; tanh form: no overflow for large |x|."""
    return 0.5 * (1.0 + np.tanh(0.5 * x))


@dataclass
class BrakingTerms:
    """Braking barrier values and rows for a batch of R (robot, obstacle) pairs.

    ``G u <= rhs`` is h_b' + alpha_b h_b >= 0, where u is the correction [m/s^2] of the braked
    body (the robot's own u_i, or the formation's mass-weighted mean correction).
    """

    h: FloatArray  # (R,) h_b [m]
    G: FloatArray  # (R, 2)
    rhs: FloatArray  # (R,)


def braking_rows(d: FloatArray, v: FloatArray, a_bar: FloatArray, r: FloatArray,
                 a_b: FloatArray, alpha_b: float,
                 sharpness: float = BRAKING_SHARPNESS) -> BrakingTerms:
    """Braking rows of a body at p_o + d against a static obstacle at p_o (docs/math.md §10).

    Parameters
    ----------
    d : (R, 2) offset from the obstacle: p_i - p_o.
    v : (R, 2) velocity of the braked body: v_i for robot i's own row, the formation's
        centre-of-mass velocity for the formation stop row (the formation moved rigidly).
    a_bar : (R, 2) its drift acceleration (applied = a_bar - u).
    r : (R,) safety distance (plus the shield's margin) [m].
    a_b : (R,) braking budget [m/s^2], > 0.
    alpha_b : class-K gain of the row [1/s].

    Notes
    -----
    With D = |d|, n = d / D, c = n.v (c < 0 closing), s = softplus(-c),
    s' = logistic(-sharpness c) and K = s s' / a_b:

        h_b  = D - r - s^2 / (2 a_b)
        h_b' = c + K [(|v|^2 - c^2) / D + n.(a_bar - u)]
        row  : K n.u <= c + K [(|v|^2 - c^2) / D + n.a_bar] + alpha_b h_b.

    A body at the obstacle's centre (D = 0) gets the finite row 0 <= alpha_b h_b < 0:
    infeasible, never NaN. One compiled pass over the rows (:func:`softplus` and
    :func:`logistic` are its numpy reference).
    """
    rows = d.shape[0]
    G, rhs, h = np.empty((rows, 2)), np.empty(rows), np.empty(rows)
    _braking_rows(np.asarray(d, np.float64), np.asarray(v, np.float64),
                  np.asarray(a_bar, np.float64), np.broadcast_to(np.asarray(r, np.float64),
                                                                 (rows,)),
                  np.broadcast_to(np.asarray(a_b, np.float64), (rows,)), float(alpha_b),
                  float(sharpness), G, rhs, h)
    return BrakingTerms(h, G, rhs)


@compiled
def _along(dx: float, dy: float, vx: float, vy: float) -> tuple[float, float, float, float,
                                                                  float]:
    """For an offset d = (dx, dy) and a velocity v: D = |d|, the unit n = d / D, c = n.v and the
    curvature term (|v|^2 - c^2) / D; at D = 0, n = 0 and no curvature term (finite rows)."""
    dist = np.sqrt(dx * dx + dy * dy)
    nx = ny = curvature = 0.0
    if dist > 1e-12:
        nx, ny = dx / dist, dy / dist
    c = nx * vx + ny * vy
    if dist > 1e-12:
        curvature = (vx * vx + vy * vy - c * c) / dist
    return dist, nx, ny, c, curvature


@compiled
def _braking_rows(d: FloatArray, v: FloatArray, a_bar: FloatArray, r: FloatArray,
                  a_b: FloatArray, alpha_b: float, sharpness: float, G: FloatArray,
                  rhs: FloatArray, h: FloatArray) -> None:
    # The formulas of braking_rows, one row at a time; softplus as numpy's logaddexp(0, t)
    # computes it, logistic in its tanh form.
    for e in range(d.shape[0]):
        dist, nx, ny, c, curvature = _along(d[e, 0], d[e, 1], v[e, 0], v[e, 1])
        t = -sharpness * c
        if t == 0.0:
            lse = np.log(2.0)
        elif t > 0.0:
            lse = t + np.log1p(np.exp(-t))
        else:
            lse = np.log1p(np.exp(t))
        soft = lse / sharpness
        gain = soft * (0.5 * (1.0 + np.tanh(0.5 * t))) / a_b[e]
        h_b = dist - r[e] - soft * soft / (2.0 * a_b[e])
        G[e, 0], G[e, 1] = gain * nx, gain * ny
        rhs[e] = c + gain * (curvature + (nx * a_bar[e, 0] + ny * a_bar[e, 1])) + alpha_b * h_b
        h[e] = h_b


def sensing_speed_rows(v: FloatArray, a_bar: FloatArray, a_b: FloatArray,
                       horizon: float | FloatArray, alpha_b: float) -> BrakingTerms:
    """Sensing speed rows, one per robot (docs/math.md §11.5): a robot keeps a speed from which
    it stops, at its braking budget, within ``horizon`` metres, the room its sensing radius
    leaves before anything it does not yet sense.

    Parameters
    ----------
    v : (R, 2) the robot's velocity.
    a_bar : (R, 2) its drift acceleration (applied = a_bar - u).
    a_b : (R,) its braking budget [m/s^2], > 0.
    horizon : H [m], > 0 (one, or one per robot).
    alpha_b : class-K gain of the row [1/s].

    Notes
    -----
    h_s  = H - |v|^2 / (2 a_b)
    h_s' = -v.(a_bar - u) / a_b
    row  : -(v / a_b).u <= alpha_b h_s - v.a_bar / a_b.
    At rest the row reads 0 <= alpha_b H: it binds only near the speed sqrt(2 a_b H).
    """
    h_s = horizon - _dot(v, v) / (2.0 * a_b)
    return BrakingTerms(h_s, -v / a_b[:, None], alpha_b * h_s - _dot(v, a_bar) / a_b)


# Smallest gap dist - r [m] that the pair barrier's square root sees: below it (the pair is at or
# inside its safety distance) the row is that of this gap, finite, and asks for separation.
PAIR_MIN_GAP = 1e-6


def pair_braking_rows(d: FloatArray, w: FloatArray, a_bar: FloatArray, r: FloatArray,
                      a_own: FloatArray, a_other: FloatArray, alpha_b: float) -> BrakingTerms:
    """Robot i's share of the pair braking row against robot k (docs/math.md §11).

    Parameters
    ----------
    d : (R, 2) p_i - p_k.
    w : (R, 2) v_i - v_k.
    a_bar : (R, 2) robot i's own drift acceleration (formation + nominal; applied = a_bar - u).
    r : (R,) the pair's safety distance (plus the shield's margin) [m].
    a_own, a_other : (R,) the braking budgets a_i, a_k [m/s^2], > 0.
    alpha_b : class-K gain of the row [1/s].

    Notes
    -----
    With D = |d|, e = d / D, z = max(D - r, PAIR_MIN_GAP), A = a_i + a_k and c = e.w (c < 0
    closing):

        h_p   = sqrt(2 A z) + c
        slack = A c / sqrt(2 A z) + (|w|^2 - c^2) / D + alpha_b h_p
        pair  : e.(u_i - u_k) <= slack + e.(a_bar_i - a_bar_k)     (h_p' + alpha_b h_p >= 0)
        share : e.u_i <= (a_i / A) slack + e.a_bar_i.

    Robot k's share, built from its own side (d -> -d, w -> -w), has the same slack; the two
    shares sum to the pair row, and each needs only its own drift. ``h`` is h_p [m/s]. One
    compiled pass over the rows.
    """
    rows = d.shape[0]
    G, rhs, h = np.empty((rows, 2)), np.empty(rows), np.empty(rows)
    _pair_braking_rows(d, w, a_bar, r, a_own, a_other, float(alpha_b), G, rhs, h)
    return BrakingTerms(h, G, rhs)


@compiled
def _pair_braking_rows(d: FloatArray, w: FloatArray, a_bar: FloatArray, r: FloatArray,
                       a_own: FloatArray, a_other: FloatArray, alpha_b: float, G: FloatArray,
                       rhs: FloatArray, h: FloatArray) -> None:
    # The formulas of pair_braking_rows, one row at a time; a robot on its partner's centre
    # (D = 0) gets e = 0 and no tangential term: the finite row 0 <= slack.
    for e in range(d.shape[0]):
        dist, ex, ey, c, tangential = _along(d[e, 0], d[e, 1], w[e, 0], w[e, 1])
        total = a_own[e] + a_other[e]
        root = np.sqrt(2.0 * total * max(dist - r[e], PAIR_MIN_GAP))
        h_p = root + c
        slack = total * c / root + tangential + alpha_b * h_p
        G[e, 0], G[e, 1] = ex, ey
        rhs[e] = a_own[e] / total * slack + (ex * a_bar[e, 0] + ey * a_bar[e, 1])
        h[e] = h_p


def stopping_margins(d: FloatArray, w: FloatArray, r: FloatArray,
                     budget: FloatArray) -> tuple[FloatArray, FloatArray]:
    """(R,) gaps D - r and (R,) stopping margins D - r - c^2 / (2 budget) [m], with D = |d| and
    c = max(0, -d.w / D) the closing speed [m/s]: the margin is the gap left when braking at
    ``budget`` [m/s^2] from now, negative when the object is reached before the speed along d
    is gone (docs/math.md §11.3).

    ``d`` is p_i minus the sensed object's position, ``w`` the relative velocity, ``budget`` the
    braking the pair can count on (a_i for a static obstacle, a_i + a_k for robots i and k).
    """
    gap, margin = np.empty(d.shape[0]), np.empty(d.shape[0])
    _stopping_margins(d, w, r, budget, gap, margin)
    return gap, margin


@compiled
def _stopping_margins(d: FloatArray, w: FloatArray, r: FloatArray, budget: FloatArray,
                      gap: FloatArray, margin: FloatArray) -> None:
    for e in range(d.shape[0]):
        dist = np.sqrt(d[e, 0] * d[e, 0] + d[e, 1] * d[e, 1])
        closing = -(d[e, 0] * w[e, 0] + d[e, 1] * w[e, 1]) / (dist if dist > 1e-12 else 1.0)
        closing = max(closing, 0.0)
        gap[e] = dist - r[e]
        margin[e] = gap[e] - closing * closing / (2.0 * budget[e])
