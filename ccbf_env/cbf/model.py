"""Virtual mass-spring formation model and its Jacobians (docs/math.md §4.2).

Paper convention: the applied acceleration of robot i is ``a_bar_i - u_i^s`` where
``a_bar_i = a_i^f + w_i / m_i`` is the drift (formation term plus nominal command) and ``u_i^s``
the safety correction [m/s^2].

=========  ==========  ============  =====================================================
symbol     code        shape         meaning
=========  ==========  ============  =====================================================
p, v       P, V        (N, 2)        positions [m], velocities [m/s]
k_ij       K           (N, N)        spring constants on edges, 0 elsewhere [N/m]
R_ij       R           (N, N)        rest lengths on edges [m]
b_i        b           (N,)          damping coefficient of each robot [N s/m]
m_i        m           (N,)          masses [kg]
a_i^f      a_f         (N, 2)        formation acceleration, attractive when stretched (§4.1)
S_ij       S           (N, N, 2, 2)  stiffness blocks, dA_i/dp_j = S_ij / m_i
=========  ==========  ============  =====================================================
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from ccbf_env.cbf.compiled import compiled

FloatArray = NDArray[np.float64]

# Below this separation [m] two robots count as coincident: the spring direction is undefined,
# so the spring contributes no force and no stiffness (never NaN).
COINCIDENT_EPS = 1e-9
_AXES = np.arange(2)


def edges(K: FloatArray) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """Directed formation edges (i, j) with k_ij != 0, sorted by i (row-major)."""
    ei, ej = np.nonzero(K)
    return ei, ej


def scatter_bins(ei: NDArray[np.intp]) -> NDArray[np.intp]:
    """(2E,) bins 2 i + axis of the (E, 2) edge values, row-major: :func:`scatter_add` by i."""
    return (2 * ei[:, None] + _AXES).ravel()


def scatter_add(bins: NDArray[np.intp], values: FloatArray, n: int) -> FloatArray:
    """(n, 2) sums by robot i of (E, 2) edge values, each robot's in edge order (the sums of
    a per-axis ``np.bincount``, both axes in one pass; faster than ``np.add.at``)."""
    return np.bincount(bins, values.ravel(), 2 * n).reshape(n, 2)


def edge_formation_acceleration(P: FloatArray, V: FloatArray, ei: NDArray[np.intp],
                                ej: NDArray[np.intp], k: FloatArray, R: FloatArray,
                                b: FloatArray, m: FloatArray) -> FloatArray:
    """Formation drift a_i^f over an edge list (docs/math.md §4.2).

    a_i^f = (1/m_i) [ sum_j k_ij (1 - R_ij / L_ij) (p_j - p_i) - b_i v_i ]

    ``ei, ej, k, R`` are (E,) edge arrays. The printed seed has the spring direction
    reversed (§4.1); this is the attractive form the authors simulate. Coincident robots
    exert no spring force on each other. Cost O(N + E), in one compiled pass (it runs every
    physics substep and in every row build).
    """
    out = np.empty(P.shape)
    _edge_formation_acceleration(P, V, ei, ej, k, R, b, m, out)
    return out


@compiled
def _edge_formation_acceleration(P: FloatArray, V: FloatArray, ei: NDArray[np.intp],
                                 ej: NDArray[np.intp], k: FloatArray, R: FloatArray,
                                 b: FloatArray, m: FloatArray, out: FloatArray) -> None:
    # Each robot's spring sum in edge order from 0.0, as np.bincount adds its weights.
    out[:] = 0.0
    for e in range(ei.size):
        i, j = ei[e], ej[e]
        dx, dy = P[j, 0] - P[i, 0], P[j, 1] - P[i, 1]
        L = np.sqrt(dx * dx + dy * dy)
        coeff = k[e] * (1.0 - R[e] / L) if L > COINCIDENT_EPS else 0.0  # NaN fails too
        out[i, 0] += coeff * dx
        out[i, 1] += coeff * dy
    for i in range(P.shape[0]):
        out[i, 0] = (out[i, 0] - b[i] * V[i, 0]) / m[i]
        out[i, 1] = (out[i, 1] - b[i] * V[i, 1]) / m[i]


def edge_stiffness_blocks(P: FloatArray, ei: NDArray[np.intp], ej: NDArray[np.intp],
                          k: FloatArray, R: FloatArray) -> FloatArray:
    """(E, 2, 2) stiffness blocks S_ij = k_ij [I - (R_ij/L_ij)(I - u u^T)], u = (p_i - p_j)/L_ij.

    S_ij is symmetric, d a_i^f / d p_j = S_ij / m_i and d a_i^f / d p_i = -(1/m_i) sum_j S_ij
    (§4.2). Zero for coincident pairs.
    """
    delta = P.take(ei, axis=0) - P.take(ej, axis=0)
    square = delta * delta
    L = np.sqrt(square[:, 0] + square[:, 1])
    if L.min(initial=np.inf) > COINCIDENT_EPS:  # no coincident pair (nor NaN): no masks
        return k[:, None, None] * _unit_blocks(delta, L, R / L)
    ok = L > COINCIDENT_EPS
    safe_L = np.where(ok, L, 1.0)
    S = _unit_blocks(delta, safe_L, np.where(ok, R / safe_L, 0.0))
    return np.where(ok[:, None, None], k[:, None, None] * S, 0.0)


def _unit_blocks(delta: FloatArray, L: FloatArray, ratio: FloatArray) -> FloatArray:
    """(E, 2, 2) I - ratio (I - u u^T), u = delta / L."""
    ux, uy = delta[:, 0] / L, delta[:, 1] / L
    S = np.empty((delta.shape[0], 2, 2))
    S[:, 0, 0] = 1.0 - ratio * (1.0 - ux * ux)
    S[:, 1, 1] = 1.0 - ratio * (1.0 - uy * uy)
    S[:, 0, 1] = S[:, 1, 0] = ratio * ux * uy
    return S


def formation_acceleration(P: FloatArray, V: FloatArray, K: FloatArray, R: FloatArray,
                           b: FloatArray, m: FloatArray) -> FloatArray:
    """Formation drift a_i^f from dense (N, N) spring matrices (zero off the graph)."""
    ei, ej = edges(K)
    return edge_formation_acceleration(P, V, ei, ej, K[ei, ej], R[ei, ej], b, m)


def stiffness_blocks(P: FloatArray, K: FloatArray, R: FloatArray) -> FloatArray:
    """Dense (N, N, 2, 2) stiffness blocks; zero on non-edges, the diagonal and coincident pairs."""
    n = P.shape[0]
    ei, ej = edges(K)
    S = np.zeros((n, n, 2, 2))
    S[ei, ej] = edge_stiffness_blocks(P, ei, ej, K[ei, ej], R[ei, ej])
    return S
