"""Reissner-Mindlin shell kinematics in total Lagrangian form (Eqs. 11-18).

A point at distance zeta from the mid-surface sits at x + zeta d (Eqs. 11-12), d the unit
pseudo-normal (director). With a_alpha = grad x and d_alpha = grad d the covariant base
vectors of the deformed mid-surface and the director gradient (corrected SPH gradients, Eq. 4),
and A_alpha, D_alpha, N their reference values, the covariant Green-Lagrange strain
E_ij = 1/2 (g_i . g_j - G_i . G_j) of Eq. (17), linear through the thickness, splits into

* membrane:        eps_ab   = 1/2 (a_a . a_b - A_a . A_b)                       (constant in zeta)
* bending:         kappa_ab = 1/2 (a_a . d_b + a_b . d_a) - 1/2 (A_a . D_b + A_b . D_a)
                   (E_ab = eps_ab + zeta kappa_ab, the zeta^2 term neglected)
* transverse shear gamma_a  = a_a . d - A_a . N   (= 2 E_a3, engineering shear strain)

and Eq. (18), E = C^T E_c C with C = F^-1 Q, turns them into components in the local
orthonormal frame {t1, t2, n}: eps_loc = K^T eps K, gamma_loc = K^T gamma, K = J^-1.
All three are exactly zero under any rigid motion (they are built from dot products).
"""

from numba import njit


@njit(cache=True)
def dot3(a0, a1, a2, b0, b1, b2):
    return a0 * b0 + a1 * b1 + a2 * b2


@njit(cache=True)
def to_local_tensor(K00, K01, K10, K11, e00, e11, e01):
    """Eq. (18): local components K^T e K of a symmetric covariant 2x2 tensor e."""
    # (K^T e K)_ij = K_ai e_ab K_bj
    m00 = e00 * K00 + e01 * K10
    m01 = e00 * K01 + e01 * K11
    m10 = e01 * K00 + e11 * K10
    m11 = e01 * K01 + e11 * K11
    return (K00 * m00 + K10 * m10, K01 * m01 + K11 * m11, K00 * m01 + K10 * m11)


@njit(cache=True)
def to_contravariant_tensor(K00, K01, K10, K11, s00, s11, s01):
    """K s K^T: covariant-basis (contravariant) components of a local symmetric tensor s.

    The resultant conjugate to the covariant strain: s:(K^T e K) = (K s K^T):e.
    """
    m00 = K00 * s00 + K01 * s01
    m01 = K00 * s01 + K01 * s11
    m10 = K10 * s00 + K11 * s01
    m11 = K10 * s01 + K11 * s11
    return (m00 * K00 + m01 * K01, m10 * K10 + m11 * K11, m00 * K10 + m01 * K11)


@njit(cache=True)
def membrane_strain(a1x, a1y, a1z, a2x, a2y, a2z, G00, G11, G01):
    """Covariant membrane Green-Lagrange strain 1/2 (a_a . a_b - A_a . A_b) (Eq. 17)."""
    return (0.5 * (dot3(a1x, a1y, a1z, a1x, a1y, a1z) - G00),
            0.5 * (dot3(a2x, a2y, a2z, a2x, a2y, a2z) - G11),
            0.5 * (dot3(a1x, a1y, a1z, a2x, a2y, a2z) - G01))


@njit(cache=True)
def bending_strain(a1x, a1y, a1z, a2x, a2y, a2z, d1x, d1y, d1z, d2x, d2y, d2z,
                   C00, C11, C01):
    """Covariant bending strain (change of curvature), linear part of E in zeta (Eq. 17)."""
    return (dot3(a1x, a1y, a1z, d1x, d1y, d1z) - C00,
            dot3(a2x, a2y, a2z, d2x, d2y, d2z) - C11,
            0.5 * (dot3(a1x, a1y, a1z, d2x, d2y, d2z) + dot3(a2x, a2y, a2z, d1x, d1y, d1z))
            - C01)


@njit(cache=True)
def shear_strain(a1x, a1y, a1z, a2x, a2y, a2z, dx, dy, dz, S0, S1):
    """Covariant transverse shear strain a_a . d - A_a . N (= 2 E_a3, Eq. 17)."""
    return (dot3(a1x, a1y, a1z, dx, dy, dz) - S0, dot3(a2x, a2y, a2z, dx, dy, dz) - S1)
