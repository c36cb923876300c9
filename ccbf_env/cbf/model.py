"""Virtual mass-spring formation model and its Jacobians (ccbf-math §4.2).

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

FloatArray = NDArray[np.float64]

# Below this separation [m] two robots count as coincident: the spring direction is undefined,
# so the spring contributes no force and no stiffness (never NaN).
COINCIDENT_EPS = 1e-9


def pair_geometry(P: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Pairwise Delta_ij = p_i - p_j (N, N, 2) and distances L_ij (N, N)."""
    delta = P[:, None, :] - P[None, :, :]
    return delta, np.sqrt(np.einsum("ijk,ijk->ij", delta, delta))


def formation_acceleration(P: FloatArray, V: FloatArray, K: FloatArray, R: FloatArray,
                           b: FloatArray, m: FloatArray) -> FloatArray:
    """Formation drift a_i^f (ccbf-math §4.2).

    a_i^f = (1/m_i) [ sum_j k_ij (1 - R_ij / L_ij) (p_j - p_i) - b_i v_i ]

    The printed seed has the spring direction reversed (§4.1); this is the attractive form the
    authors simulate. Coincident robots exert no spring force on each other.
    """
    delta, L = pair_geometry(P)
    safe_L = np.where(L > COINCIDENT_EPS, L, 1.0)
    coeff = np.where(L > COINCIDENT_EPS, K * (1.0 - R / safe_L), 0.0)
    spring = -np.einsum("ij,ijk->ik", coeff, delta)  # sum_j c_ij (p_j - p_i)
    return (spring - b[:, None] * V) / m[:, None]


def stiffness_blocks(P: FloatArray, K: FloatArray, R: FloatArray) -> FloatArray:
    """Stiffness blocks S_ij = k_ij [I - (R_ij/L_ij)(I - u u^T)], u = Delta_ij/L_ij (§4.2).

    Returns (N, N, 2, 2); zero on non-edges, the diagonal and coincident pairs. S_ij is
    symmetric and d a_i^f / d p_j = S_ij / m_i, d a_i^f / d p_i = -(1/m_i) sum_j S_ij.
    """
    delta, L = pair_geometry(P)
    ok = (L > COINCIDENT_EPS) & (K != 0.0)
    safe_L = np.where(ok, L, 1.0)
    unit = delta / safe_L[..., None]
    eye = np.eye(2)
    outer = unit[..., :, None] * unit[..., None, :]
    ratio = (R / safe_L)[..., None, None]
    S = K[..., None, None] * (eye - ratio * (eye - outer))
    return np.where(ok[..., None, None], S, 0.0)
