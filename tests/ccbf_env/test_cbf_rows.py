"""The row builder the shield calls, against finite differences of an independent model.

``ConstraintBuilder.build`` (what ``SafetyShield.filter`` uses) is compared with the barrier
chain differentiated numerically along the formation dynamics written out below from the
documented model (``FormationEnv``'s docstring, docs/shield.md), not with the package's own
``formation_acceleration``: every robot i obeys

    m_i a_i = sum_j k_ij (1 - R_ij / L_ij) (p_j - p_i) - b_i v_i + w_i - m_i u_i^s,

with b_i = sum_j b_ij (``damping_convention="edge_sum"``) or the mean over the neighbours
(``"single"``), the nominal force w_i and the correction u_i^s held. Masses, springs, rest
lengths, edge damping and the three gains all differ, so a term with the wrong mass, sign or
damping cannot cancel out.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from ccbf_env.cbf.config import ShieldConfig
from ccbf_env.cbf.constraints import ConstraintBuilder
from ccbf_env.scenarios import Scenario

MASS = np.array([0.5, 0.8, 0.65])
K = np.array([[0.0, 3.0, 2.0], [3.0, 0.0, 4.5], [2.0, 4.5, 0.0]])
REST = np.array([[0.0, 3.0, 2.5], [3.0, 0.0, 2.0], [2.5, 2.0, 0.0]])
EDGE_DAMPING = np.array([[0.0, 1.5, 0.4], [1.5, 0.0, 0.9], [0.4, 0.9, 0.0]])
P0 = np.array([[0.0, 0.0], [-2.7, 1.3], [-2.1, -1.9]])
V0 = np.array([[1.2, -0.4], [0.3, 0.9], [-0.8, 0.5]])
W = np.array([[2.0, -1.0], [-1.5, 0.7], [0.4, 1.8]])  # nominal forces [N]
U = np.array([[1.3, -2.1], [-0.9, 1.7], [2.4, 0.6]])  # corrections u^s [m/s^2], all robots
OBSTACLES = np.array([[2.0, -0.7, 1.0], [-1.0, 2.5, 1.2]])
ALPHA0, ALPHA1, ALPHA2 = 1.7, 2.3, 3.1
TAU = 0.03
EPS = 2e-3  # time step of the finite-difference stencils [s]


def scenario(convention: str, tau: float = TAU) -> Scenario:
    return Scenario(name="rows", initial_positions=P0, initial_velocities=V0,
                    obstacles=OBSTACLES, mass=MASS, spring_constant=K, rest_length=REST,
                    damping=EDGE_DAMPING, damping_convention=convention, alpha0=ALPHA0,
                    alpha1=ALPHA1, alpha2=ALPHA2, tau=tau, goal=None)


def robot_damping(convention: str) -> np.ndarray:
    total = EDGE_DAMPING.sum(axis=1)
    return total if convention == "edge_sum" else total / 2  # two neighbours each


def acceleration(P: np.ndarray, V: np.ndarray, u: np.ndarray, convention: str) -> np.ndarray:
    """The documented model, one spring at a time."""
    b = robot_damping(convention)
    acc = np.zeros_like(P)
    for i in range(3):
        force = W[i] - b[i] * V[i]
        for j in range(3):
            if j != i:
                offset = P[j] - P[i]
                force = force + K[i, j] * (1 - REST[i, j] / np.linalg.norm(offset)) * offset
        acc[i] = force / MASS[i] - u[i]
    return acc


def phi1_of_every_row(P: np.ndarray, V: np.ndarray, margin: float) -> list[np.ndarray]:
    """phi1 of every agent's rows in the builder's order: obstacles, then the other robots.

    phi1 = 2 d.v_i + alpha0 (|d|^2 - r^2) with d = p_i - p_o (r = r_io + margin) or
    d = p_i - p_k (r = 1 m + margin, robot i's share of the pair's barrier).
    """
    rows = []
    for i in range(3):
        others = [(o[:2], o[2]) for o in OBSTACLES] + [(P[k], 1.0) for k in range(3) if k != i]
        d = np.array([P[i] - where for where, _ in others])
        r = np.array([r for _, r in others]) + margin
        rows.append(2 * d @ V[i] + ALPHA0 * (np.sum(d * d, axis=1) - r * r))
    return rows


def chain(u: np.ndarray, convention: str, margin: float, V: np.ndarray = V0) -> list[tuple]:
    """(phi1, phi1', Phi) of every row from 5-point stencils along the held-u trajectory, where
    Phi = phi1'' + (alpha1 + alpha2) phi1' + alpha1 alpha2 phi1."""

    def rhs(_t: float, x: np.ndarray) -> np.ndarray:
        P, Vt = x[:6].reshape(3, 2), x[6:].reshape(3, 2)
        return np.concatenate([Vt.ravel(), acceleration(P, Vt, u, convention).ravel()])

    x0 = np.concatenate([P0.ravel(), V.ravel()])
    states = {0.0: x0}
    for sign in (1.0, -1.0):
        sol = solve_ivp(rhs, (0.0, 2 * sign * EPS), x0, method="DOP853", rtol=1e-13,
                        atol=1e-13, t_eval=[sign * EPS, 2 * sign * EPS])
        states[sign * EPS], states[2 * sign * EPS] = sol.y[:, 0], sol.y[:, 1]
    f = [phi1_of_every_row(states[t][:6].reshape(3, 2), states[t][6:].reshape(3, 2), margin)
         for t in (-2 * EPS, -EPS, 0.0, EPS, 2 * EPS)]
    out = []
    for i in range(3):
        g = [values[i] for values in f]
        d1 = (g[0] - 8 * g[1] + 8 * g[3] - g[4]) / (12 * EPS)
        d2 = (-g[0] + 16 * g[1] - 30 * g[2] + 16 * g[3] - g[4]) / (12 * EPS**2)
        out.append((g[2], d1, d2 + (ALPHA1 + ALPHA2) * d1 + ALPHA1 * ALPHA2 * g[2]))
    return out


def built(config: ShieldConfig, convention: str, tau: float = TAU):
    return ConstraintBuilder.from_setting(scenario(convention, tau), config).build(P0, V0, W)


@pytest.mark.parametrize("convention", ["edge_sum", "single"])
def test_builder_rows_match_the_independent_model(convention: str) -> None:
    config = ShieldConfig.authors()  # the additive box, checked below
    step = built(config, convention)
    margin = config.safety_margin
    # The exact coefficient of a neighbour's correction comes from a second build whose
    # look-ahead differs: A = tau a_ij + exact (kinematic scaling), so the tau-free part.
    other = built(config, convention, tau=2 * TAU)
    for i, (phi1, dphi1, Phi) in enumerate(chain(U, convention, margin)):
        p, q = step.problem(i), other.problem(i)
        d = P0[i] - np.concatenate([OBSTACLES[:, :2], np.delete(P0, i, axis=0)])
        r = np.concatenate([OBSTACLES[:, 2], [1.0, 1.0]]) + margin
        np.testing.assert_allclose(p.h, np.sum(d * d, axis=1) - r * r, rtol=1e-12)
        # First-order row: phi1' + alpha1 phi1 = h1 - G1 u_i >= 0.
        np.testing.assert_allclose(p.h1 - p.G1 @ U[i], dphi1 + ALPHA1 * phi1, rtol=1e-7,
                                   atol=1e-7)
        exact = 2 * p.A - q.A  # (K, n, 2): the coefficients of u_j^s with tau removed
        coupled = np.einsum("kja,ja->k", exact, U[p.neighbors])
        np.testing.assert_allclose(p.B @ U[i] + p.q + coupled, Phi, rtol=1e-6, atol=2e-6)
        # Box: |w_i - m_i u_i^s| <= u_max (the additive box).
        np.testing.assert_allclose(p.lb, W[i] / MASS[i] - 15.0 / MASS[i], rtol=1e-12)
        np.testing.assert_allclose(p.ub, W[i] / MASS[i] + 15.0 / MASS[i], rtol=1e-12)


@pytest.mark.parametrize(("preset", "scale"), [("default", TAU), ("paper_literal", 1 / TAU)])
def test_neighbour_blocks_are_the_look_ahead_of_the_velocity_effect(preset: str,
                                                                   scale: float) -> None:
    """A_ij = scale * a_ij with a_ij = -dPhi_i/dv_j: a correction u_j lowers v_j by u_j per
    second, so over the look-ahead it moves Phi_i by -scale dPhi_i/dv_j u_j. Checked on every
    row whose sensed object is not robot j itself (there Phi_i also depends on v_j through the
    relative velocity, which the spring channel does not carry)."""
    config = ShieldConfig.authors() if preset == "default" else ShieldConfig.paper_literal()
    step = built(config, "edge_sum")
    margin = config.safety_margin
    zero = np.zeros((3, 2))
    base = [Phi for _, _, Phi in chain(zero, "edge_sum", margin)]
    dv = 0.5  # Phi is affine in v_j on these rows: a forward difference is exact
    for j in range(3):
        for axis in range(2):
            V = V0.copy()
            V[j, axis] += dv
            moved = [Phi for _, _, Phi in chain(zero, "edge_sum", margin, V)]
            for i in range(3):
                if i == j:
                    continue
                p = step.problem(i)
                col = int(np.searchsorted(p.neighbors, j))
                rows = p.labels != -(j + 1)
                dPhi_dv = (moved[i] - base[i]) / dv
                np.testing.assert_allclose(p.A[rows, col, axis], -scale * dPhi_dv[rows],
                                           rtol=1e-5, atol=1e-6 * scale)
