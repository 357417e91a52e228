"""Exact tangent stiffness: the Hessian of the discrete strain energy in generalised coordinates.

Generalised coordinates. Five per particle, in the order ``5 a + (0, 1, 2, 3, 4)``:
the translations u_x, u_y, u_z (global axes) and two rotations theta_1, theta_2 about unit axes
e_1, e_2 orthogonal to the current director d_a (no drilling rotation). The director varies as

    d_a(theta) = exp([theta_1 e_1 + theta_2 e_2]_x) d_a,

so  dd/dtheta_k = e_k x d  and  d^2 d/dtheta_i dtheta_j = 1/2 (e_i x (e_j x d) + e_j x (e_i x d)).

Axes. :func:`rotation_axes` gives the default: e_1 = the reference tangent t_1 of the particle
turned with the particle (e_1 = R_a t_1, when the rotations R_a are given) or projected on the
plane normal to d_a (when they are not), e_2 = d_a x e_1. In the reference state both give the
model's frame {t_1, t_2}, i.e. the local rotations r1, r2 of :mod:`sphshell.boundary`. Any
orthonormal pair orthogonal to d_a may be passed instead (``frames_now`` / ``axes``, shape
(n, 2, 3); an (n, 3, 3) array of frames {e_1, e_2, d} is accepted too).

Energy. Pi(x, d) = sum_a A_a w_a(z_a) + Pi_hg(y), with the local variables of particle a
z_a = (a_1, a_2, d_1, d_2, d_a) (the corrected gradients of x and d, and the director, see
:func:`sphshell.kernels.strains_and_resultants`), w = 1/2 (N:eps + M:kappa + T.gamma), and the
hourglass energy Pi_hg = sum_a sum_{b in N(a)} 1/2 k_ab |e_ab|^2 with
e_ab = (x_b - x_a) - 1/2 (c_ab . (a_1, a_2, d)_a - r_ab . (a_1, a_2, d)_b) linear in
y_a = (x_a, a_1, a_2, d_a) (:func:`sphshell.kernels.hourglass_and_viscosity`). Since z and y are
linear in (x, d),

    K = sum_a J_a^T H_a J_a + J_y^T H_y J_y + sum_b (dPi/dd_b) . d^2 d_b / dtheta^2,

H_a = A_a (B^T C B + S (x) I_3) the material and initial-stress (Green-Lagrange) Hessian of w in
z_a, H_y the constant hourglass Hessian in y, and the last term the geometric term of the director
rotation (= -(dPi/dd_b . d_b) delta_ij for orthonormal axes orthogonal to d_b). Viscosity is
velocity dependent and not part of Pi.

Sparsity. The material part of particle a couples the particles of {a} u N(a), so it fills the
blocks of neighbours of neighbours (the 2-ring); the hourglass term of a pair (a, b) couples
N(a) u N(b), so its translation-translation part fills the 3-ring (x I_3). The assembly is a
compiled row-wise gather, parallel over chunks of rows (no race, deterministic): for each row
particle b the 5 x 5 blocks on its 2-ring and the scalar hourglass coupling on its 3-ring are
accumulated in a local buffer and written straight into the CSR arrays (sorted columns). The
|N(a)|^2 COO triples per particle of a naive COO assembly (about 5e8 entries for 25 000
particles) are never formed. The pattern depends on the model only (not on the state), so
tangents of two states of a model share indptr/indices; entries that vanish in a particular
state (e.g. the membrane-bending coupling of a flat plate) are stored as zeros.
"""

from __future__ import annotations

import numba
import numpy as np
import scipy.sparse as sp
from numba import njit, prange

from .explicit import Mechanics, Workspace, default_threads, internal_forces
from .kernels import normal_mismatch_weight
from .material import shear_to_membrane_rigidity

__all__ = ["rotation_axes", "rodrigues_array", "apply_increment", "generalized_forces",
           "generalized_forces_of", "tangent_stiffness", "tangent_and_forces",
           "director_gradient"]


# --------------------------------------------------------------------------------------------
# rotations and axes
# --------------------------------------------------------------------------------------------
def _unit_rows(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def rotation_axes(model, d, R=None) -> np.ndarray:
    """Rotation axes (n, 2, 3): e_1 = R t_1 (or t_1 projected normal to d), e_2 = d x e_1.

    ``model.frames[:, 0]`` is the reference tangent t_1. With R (n, 3, 3) the particle
    rotations (d = R N), e_1 = R t_1, re-orthogonalised against d; without R, t_1 minus its
    component along d (or the global axis least aligned with d where that degenerates).
    """
    d = _unit_rows(np.asarray(d, float))
    t1 = model.frames[:, 0]
    if R is not None:
        t1 = np.einsum("nij,nj->ni", np.asarray(R, float), t1)
    e1 = t1 - np.sum(t1 * d, axis=1, keepdims=True) * d
    nrm = np.linalg.norm(e1, axis=1)
    bad = nrm < 1e-8
    if np.any(bad):
        ax = np.eye(3)[np.argmin(np.abs(d[bad]), axis=1)]
        e1[bad] = ax - np.sum(ax * d[bad], axis=1, keepdims=True) * d[bad]
        nrm[bad] = np.linalg.norm(e1[bad], axis=1)
    e1 /= nrm[:, None]
    e2 = np.cross(d, e1)
    return np.ascontiguousarray(np.stack([e1, e2], axis=1))


def _as_axes(model, d, frames_now):
    if frames_now is None:
        return rotation_axes(model, d)
    ax = np.asarray(frames_now, float)
    if ax.ndim != 3 or ax.shape[0] != model.n or ax.shape[2] != 3 or ax.shape[1] not in (2, 3):
        raise ValueError(f"axes must have shape (n, 2, 3) or (n, 3, 3), got {ax.shape}")
    return np.ascontiguousarray(ax[:, :2])


def rodrigues_array(w) -> np.ndarray:
    """Rotation matrices (n, 3, 3) of rotation vectors w (n, 3) (vectorised Rodrigues)."""
    w = np.asarray(w, float).reshape(-1, 3)
    th2 = np.sum(w * w, axis=1)
    th = np.sqrt(th2)
    small = th < 1e-8
    ths = np.where(small, 1.0, th)
    s = np.where(small, 1.0 - th2 / 6.0, np.sin(ths) / ths)
    c = np.where(small, 0.5 - th2 / 24.0, (1.0 - np.cos(ths)) / np.where(small, 1.0, th2))
    W = np.zeros((len(w), 3, 3))
    W[:, 0, 1], W[:, 0, 2], W[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    W[:, 1, 0], W[:, 2, 0], W[:, 2, 1] = w[:, 2], -w[:, 1], w[:, 0]
    return np.eye(3) + s[:, None, None] * W + c[:, None, None] * (W @ W)


def apply_increment(x, d, R, dq, axes):
    """Apply a generalised increment dq (5n,) or (n, 5) to (x, d, R).

    x' = x + dq[:, :3];  Q = exp([dq_3 e_1 + dq_4 e_2]_x) (Rodrigues);  d' = Q d;  R' = Q R.
    R may be None (then None is returned for it). Returns new arrays (x', d', R').
    """
    q = np.asarray(dq, float).reshape(-1, 5)
    w = q[:, 3, None] * axes[:, 0] + q[:, 4, None] * axes[:, 1]
    Q = rodrigues_array(w)
    x1 = np.asarray(x, float) + q[:, :3]
    d1 = np.einsum("nij,nj->ni", Q, d)
    R1 = None if R is None else Q @ np.asarray(R, float)
    return x1, d1, R1


def rotation_vectors(dq, axes) -> np.ndarray:
    """Rotation vectors theta_1 e_1 + theta_2 e_2 (n, 3) of a generalised vector (global axes)."""
    q = np.asarray(dq, float).reshape(-1, 5)
    return q[:, 3, None] * axes[:, 0] + q[:, 4, None] * axes[:, 1]


# --------------------------------------------------------------------------------------------
# forces
# --------------------------------------------------------------------------------------------
def director_gradient(mech: Mechanics, ws: Workspace) -> np.ndarray:
    """dPi/dd_b (n, 3) of the state in ws, hourglass included (the h of gather_forces)."""
    m = mech.model
    nb = m.neighbours
    G = m.grad_weights
    h = ws.S - np.einsum("nka,na->nk", ws.Q, m.grad_weight_sums)
    contrib = np.einsum("pka,pa->pk", ws.Q[nb.owner], G)  # Q_c G_cb for pair p = (c, b)
    S = sp.csr_matrix((np.ones(len(nb.idx)), (nb.idx, np.arange(len(nb.idx)))),
                      shape=(m.n, len(nb.idx)))
    return h + S @ contrib


def generalized_forces_of(ws, axes) -> np.ndarray:
    """-dPi/dq (5n,) from the forces and moments of an internal-force workspace."""
    return _forces_from_ws(ws, axes)


def _forces_from_ws(ws, axes):
    f = np.empty((len(ws.f_cons), 5))
    f[:, :3] = ws.f_cons
    f[:, 3] = np.sum(ws.tau * axes[:, 0], axis=1)
    f[:, 4] = np.sum(ws.tau * axes[:, 1], axis=1)
    return f.ravel()


def generalized_forces(mech: Mechanics, x, d, axes) -> np.ndarray:
    """-dPi/dq (5n,): f_cons on the translations, tau . e_k on the rotations."""
    ws = internal_forces(mech, x, d)
    return _forces_from_ws(ws, np.asarray(axes, float)[:, :2])


# --------------------------------------------------------------------------------------------
# local Hessians
# --------------------------------------------------------------------------------------------
@njit(cache=True, parallel=True, nogil=True)
def _local_hessians(grad_x, grad_d, d, Kl, strains, thick, area, E, nu, kshear, H):
    """H_a (n, 15, 15): Hessian of A_a w_a in z_a = (a1, a2, d1, d2, d), material + initial
    stress. Covariant strains e = [eps00 eps11 eps01 kap00 kap11 kap01 gam0 gam1] (kinematics),
    local ones l = T e (Eq. 18), w = 1/2 l^T C l; H = A (B^T T^T C T B + sum_k sigma_k d2e_k),
    sigma = T^T C l = dw/de."""
    n = d.shape[0]
    for a in prange(n):
        B = np.zeros((8, 15))
        for m in range(3):
            a1 = grad_x[a, m, 0]
            a2 = grad_x[a, m, 1]
            d1 = grad_d[a, m, 0]
            d2 = grad_d[a, m, 1]
            dd = d[a, m]
            B[0, m] = a1
            B[1, 3 + m] = a2
            B[2, m] = 0.5 * a2
            B[2, 3 + m] = 0.5 * a1
            B[3, m] = d1
            B[3, 6 + m] = a1
            B[4, 3 + m] = d2
            B[4, 9 + m] = a2
            B[5, m] = 0.5 * d2
            B[5, 3 + m] = 0.5 * d1
            B[5, 6 + m] = 0.5 * a2
            B[5, 9 + m] = 0.5 * a1
            B[6, m] = dd
            B[6, 12 + m] = a1
            B[7, 3 + m] = dd
            B[7, 12 + m] = a2
        K00, K01, K10, K11 = Kl[a, 0, 0], Kl[a, 0, 1], Kl[a, 1, 0], Kl[a, 1, 1]
        T = np.zeros((8, 8))
        for o in (0, 3):  # membrane and bending: l = K^T e K (to_local_tensor)
            T[o, o], T[o, o + 1], T[o, o + 2] = K00 * K00, K10 * K10, 2.0 * K00 * K10
            T[o + 1, o], T[o + 1, o + 1], T[o + 1, o + 2] = K01 * K01, K11 * K11, 2.0 * K01 * K11
            T[o + 2, o], T[o + 2, o + 1] = K00 * K01, K10 * K11
            T[o + 2, o + 2] = K00 * K11 + K10 * K01
        T[6, 6], T[6, 7], T[7, 6], T[7, 7] = K00, K10, K01, K11
        t = thick[a]
        C = np.zeros((8, 8))
        for o, stiff in ((0, E * t / (1.0 - nu * nu)), (3, E * t ** 3 / (12.0 * (1.0 - nu * nu)))):
            C[o, o] = C[o + 1, o + 1] = stiff
            C[o, o + 1] = C[o + 1, o] = stiff * nu
            C[o + 2, o + 2] = stiff * 2.0 * (1.0 - nu)
        C[6, 6] = C[7, 7] = kshear * E / (2.0 * (1.0 + nu)) * t
        CT = C @ T
        Cc = np.zeros((8, 8))
        sig = np.zeros(8)
        for i in range(8):
            s = 0.0
            for k in range(8):
                s += C[i, k] * strains[a, k]
            for j in range(8):
                sig[j] += T[i, j] * s
            for j in range(8):
                v = 0.0
                for k in range(8):
                    v += T[k, i] * CT[k, j]
                Cc[i, j] = v
        CB = Cc @ B
        A = area[a]
        for r in range(15):
            for c in range(15):
                v = 0.0
                for i in range(8):
                    v += B[i, r] * CB[i, c]
                H[a, r, c] = A * v
        s0, s1, s2, s3, s4, s5, s6, s7 = (sig[0], sig[1], sig[2], sig[3], sig[4], sig[5],
                                          sig[6], sig[7])
        for m in range(3):  # sum_k sigma_k d2e_k/dz2 = S (x) I_3
            H[a, m, m] += A * s0
            H[a, 3 + m, 3 + m] += A * s1
            H[a, m, 3 + m] += A * 0.5 * s2
            H[a, 3 + m, m] += A * 0.5 * s2
            H[a, m, 6 + m] += A * s3
            H[a, 6 + m, m] += A * s3
            H[a, 3 + m, 9 + m] += A * s4
            H[a, 9 + m, 3 + m] += A * s4
            H[a, m, 9 + m] += A * 0.5 * s5
            H[a, 9 + m, m] += A * 0.5 * s5
            H[a, 3 + m, 6 + m] += A * 0.5 * s5
            H[a, 6 + m, 3 + m] += A * 0.5 * s5
            H[a, m, 12 + m] += A * s6
            H[a, 12 + m, m] += A * s6
            H[a, 3 + m, 12 + m] += A * s7
            H[a, 12 + m, 3 + m] += A * s7


@njit(cache=True, parallel=True, nogil=True)
def _hourglass_blocks(ptr, rev, coef, k, gs, dn, Hyd, Hyo):
    """Hessian of Pi_hg in y = (x_a, a1_a, a2_a, d_a), scalar blocks acting as (x) I_3:
    diagonal Hyd (n, 4, 4) and, for pair p = (a, b), the block (a, b) in Hyo[p].

    Term (a, b): e = u_F . y_a + u_S . y_b, u_F = (-1, -c_ab/2), u_S = (1, c_ba/2). With the
    bending-scaled normal part, gs[p] = g_p s_p (s = e.m, m = (d_a + d_b)/2 = w . y, w = (0, 0,
    0, 1/2) on both) adds the (x) I_3 part -k g s (u w^T + w u^T) of -1/2 k g d2(s^2); the
    rank-one rest -k g ds ds^T is :func:`_normal_rank_one_rows`. The director chord term
    1/2 k_n c^2 (c = (x_b - x_a).m - const, u = (-1, 0, 0, 0), (1, 0, 0, 0)) adds, with dn[p] =
    k_n c_p, the same form with the opposite sign; its rank-one rest is
    :func:`_director_rank_one_rows`."""
    n = ptr.shape[0] - 1
    for a in prange(n):
        uf = np.empty(4)
        us = np.empty(4)
        for i in range(4):
            for j in range(4):
                Hyd[a, i, j] = 0.0
        for p in range(ptr[a], ptr[a + 1]):
            q = rev[p]
            uf[0] = -1.0
            us[0] = 1.0
            for i in range(3):
                uf[1 + i] = -0.5 * coef[p, i]
                us[1 + i] = 0.5 * coef[q, i]
            # term q = (b, a) has u_F = -us and u_S = -uf: both terms give the same quadratic
            kk = k[p] + k[q]
            for i in range(4):
                for j in range(4):
                    Hyd[a, i, j] += kk * uf[i] * uf[j]
                    Hyo[p, i, j] = kk * uf[i] * us[j]
            c = 0.5 * kk * gs[p]  # both ordered pairs: s_q u_q = s_p u_p
            if c != 0.0:
                for i in range(4):
                    Hyd[a, i, 3] -= c * uf[i]
                    Hyd[a, 3, i] -= c * uf[i]
                    Hyo[p, i, 3] -= c * uf[i]
                    Hyo[p, 3, i] -= c * us[i]
            c = dn[p]  # +1/2 k_n c^2 on u = (-+1, 0, 0, 0): both ordered pairs
            if c != 0.0:
                Hyd[a, 0, 3] -= c
                Hyd[a, 3, 0] -= c
                Hyo[p, 0, 3] -= c
                Hyo[p, 3, 0] += c


@njit(cache=True, parallel=True, nogil=True)
def _normal_mismatch(x, d, X, N0, ptr, idx, rev, coef, grad_x, thick, mode, g, gs, cn, e, mm):
    """Per ordered pair p = (a, b): the hourglass mismatch e_p (as the time loop forms it, from
    the pair coordinates coef), m_p = (d_a + d_b)/2, g[p] (kernels.normal_mismatch_weight),
    gs[p] = g_p (e . m) and, mode 2, the chord term cn[p] = (x_b - x_a).m - (X_b - X_a).M."""
    n = ptr.shape[0] - 1
    for a in prange(n):
        for p in range(ptr[a], ptr[a + 1]):
            b = idx[p]
            DX = X[b] - X[a]
            c = coef[p]
            r = -coef[rev[p]]  # [A1 A2 N]_b^-1 (X_b - X_a)
            g[p] = normal_mismatch_weight(mode, 0.5 * (thick[a] + thick[b]),
                                          DX[0] ** 2 + DX[1] ** 2 + DX[2] ** 2)
            s = 0.0
            c_n = 0.0
            for i in range(3):
                e[p, i] = x[b, i] - x[a, i] - 0.5 * (
                    c[0] * grad_x[a, i, 0] + c[1] * grad_x[a, i, 1] + c[2] * d[a, i]
                    + r[0] * grad_x[b, i, 0] + r[1] * grad_x[b, i, 1] + r[2] * d[b, i])
                mm[p, i] = 0.5 * (d[a, i] + d[b, i])
                s += e[p, i] * mm[p, i]
                c_n += (x[b, i] - x[a, i]) * mm[p, i] - DX[i] * 0.5 * (N0[a, i] + N0[b, i])
            gs[p] = g[p] * s
            cn[p] = c_n if mode == 2 else 0.0


@njit(cache=True, nogil=True)
def _normal_rank_one_rows(ptr, idx, rev, G, gsum, coef, e, mm, Tv, rows, cols, vals):
    """COO rows of ds/dq for the pairs a < b (row = pair index p), s = e_p . m_p: the rank-one
    part -k g ds ds^T of the bending-scaled normal penalty (both ordered pairs: 2 k g). Returns
    the number of entries written."""
    n = ptr.shape[0] - 1
    z = 0
    for a in range(n):
        for p in range(ptr[a], ptr[a + 1]):
            b = idx[p]
            if b <= a:
                continue
            c = coef[p]  # pair coordinates in the basis of a; those in b's: -coef[rev]
            r = coef[rev[p]]  # -[A1 A2 N]_b^-1 (X_b - X_a): the reverse pair's coordinates
            for side in range(2):
                if side == 0:
                    part, sign, q0, q1, q2 = a, -1.0, c[0], c[1], c[2]
                else:
                    part, sign, q0, q1, q2 = b, 1.0, -r[0], -r[1], -r[2]
                # x_part: +-1 from x_b - x_a, +1/2 q . gsum from -1/2 q . grad x_part
                w = sign + 0.5 * (q0 * gsum[part, 0] + q1 * gsum[part, 1])
                for i in range(3):
                    rows[z] = p
                    cols[z] = 5 * part + i
                    vals[z] = w * mm[p, i]
                    z += 1
                for j in range(ptr[part], ptr[part + 1]):
                    w = -0.5 * (q0 * G[j, 0] + q1 * G[j, 1])
                    for i in range(3):
                        rows[z] = p
                        cols[z] = 5 * idx[j] + i
                        vals[z] = w * mm[p, i]
                        z += 1
                # d_part: -1/2 q2 m (through e) + 1/2 e (through m), along t_k = e_k x d
                for k in range(2):
                    v = 0.0
                    for i in range(3):
                        v += (-0.5 * q2 * mm[p, i] + 0.5 * e[p, i]) * Tv[part, k, i]
                    rows[z] = p
                    cols[z] = 5 * part + 3 + k
                    vals[z] = v
                    z += 1
    return z


@njit(cache=True, nogil=True)
def _director_rank_one_rows(ptr, idx, x, mm, Tv, rows, cols, vals):
    """COO rows of dc/dq for the pairs a < b (row = pair index), c = (x_b - x_a).m - const:
    -m on x_a, m on x_b, 1/2 (x_b - x_a).t_k on the rotations of a and b. Returns the count."""
    n = ptr.shape[0] - 1
    z = 0
    for a in range(n):
        for p in range(ptr[a], ptr[a + 1]):
            b = idx[p]
            if b <= a:
                continue
            for side in range(2):
                part = a if side == 0 else b
                sign = -1.0 if side == 0 else 1.0
                for i in range(3):
                    rows[z] = p
                    cols[z] = 5 * part + i
                    vals[z] = sign * mm[p, i]
                    z += 1
                for k in range(2):
                    v = 0.0
                    for i in range(3):
                        v += 0.5 * (x[b, i] - x[a, i]) * Tv[part, k, i]
                    rows[z] = p
                    cols[z] = 5 * part + 3 + k
                    vals[z] = v
                    z += 1
    return z


@njit(cache=True, parallel=True, nogil=True)
def _hourglass_stage_a(nchunk, ptr, idx, G, gsum, Hyd, Hyo, rptr2, rcol2, Y):
    """Y[a, c] = sum_{b in S_a} Hy_ab[0:3, 0:3] w^_bc  (3-vectors on the 2-ring of a), with
    w^_bc = (delta_bc, w_bc) the weights of x_c in (x_b, a1_b, a2_b)."""
    n = ptr.shape[0] - 1
    for ch in prange(nchunk):
        slot = np.full(n, -1, np.int64)
        Hb = np.empty((3, 3))
        for a in range(ch * n // nchunk, (ch + 1) * n // nchunk):
            for s in range(rptr2[a], rptr2[a + 1]):
                slot[rcol2[s]] = s
                Y[s, 0] = Y[s, 1] = Y[s, 2] = 0.0
            for j in range(ptr[a] - 1, ptr[a + 1]):
                if j < ptr[a]:
                    b = a
                    for r in range(3):
                        for t in range(3):
                            Hb[r, t] = Hyd[a, r, t]
                else:
                    b = idx[j]
                    for r in range(3):
                        for t in range(3):
                            Hb[r, t] = Hyo[j, r, t]
                for i in range(ptr[b] - 1, ptr[b + 1]):
                    if i < ptr[b]:
                        c = b
                        u0, u1, u2 = 1.0, -gsum[b, 0], -gsum[b, 1]
                    else:
                        c = idx[i]
                        u0, u1, u2 = 0.0, G[i, 0], G[i, 1]
                    s = slot[c]
                    for r in range(3):
                        Y[s, r] += Hb[r, 0] * u0 + Hb[r, 1] * u1 + Hb[r, 2] * u2
            for s in range(rptr2[a], rptr2[a + 1]):
                slot[rcol2[s]] = -1


@njit(cache=True, parallel=True, nogil=True)
def _fill(nchunk, ptr, idx, rev, G, gsum, H, Tv, Gd, hg, Hyd, Hyo, Y, rptr2, rcol2, rptr3,
          rcol3, indptr, indices, data):
    """Rows of the tangent (CSR, sorted), particle by particle (row-wise gather, no race).

    Per row particle b: 5 x 5 blocks on its 2-ring (material + initial stress of the particle
    energies, director geometric term, hourglass blocks with rotations) and the scalar
    hourglass translation coupling on its 3-ring, then written out in column order."""
    n = ptr.shape[0] - 1
    max2 = 0
    max3 = 0
    for b in range(n):
        max2 = max(max2, rptr2[b + 1] - rptr2[b])
        max3 = max(max3, rptr3[b + 1] - rptr3[b])
    for ch in prange(nchunk):
        slot = np.full(n, -1, np.int64)
        slot3 = np.full(n, -1, np.int64)
        loc = np.empty((max2, 5, 5))
        a3 = np.empty(max3)
        L = np.empty((5, 15))
        Ld = np.empty((3, 15))
        for b in range(ch * n // nchunk, (ch + 1) * n // nchunk):
            o2 = rptr2[b]
            n2 = rptr2[b + 1] - o2
            for s in range(n2):
                slot[rcol2[o2 + s]] = s
                for r in range(5):
                    for t in range(5):
                        loc[s, r, t] = 0.0
            # --- particle energies A_a w_a, a in {b} u N(b): K_bc += J_ab^T H_a J_ac T_c
            for j in range(ptr[b] - 1, ptr[b + 1]):
                if j < ptr[b]:
                    a = b
                    w0 = -gsum[b, 0]
                    w1 = -gsum[b, 1]
                    sa = 1.0
                else:
                    a = idx[j]
                    q = rev[j]
                    w0 = G[q, 0]
                    w1 = G[q, 1]
                    sa = 0.0
                for col in range(15):
                    for m in range(3):
                        L[m, col] = w0 * H[a, m, col] + w1 * H[a, 3 + m, col]
                        Ld[m, col] = (w0 * H[a, 6 + m, col] + w1 * H[a, 9 + m, col]
                                      + sa * H[a, 12 + m, col])
                    for kk in range(2):
                        L[3 + kk, col] = (Tv[b, kk, 0] * Ld[0, col] + Tv[b, kk, 1] * Ld[1, col]
                                          + Tv[b, kk, 2] * Ld[2, col])
                for i in range(ptr[a] - 1, ptr[a + 1]):
                    if i < ptr[a]:
                        c = a
                        v0 = -gsum[a, 0]
                        v1 = -gsum[a, 1]
                        sc = 1.0
                    else:
                        c = idx[i]
                        v0 = G[i, 0]
                        v1 = G[i, 1]
                        sc = 0.0
                    s = slot[c]
                    for r in range(5):
                        loc[s, r, 0] += v0 * L[r, 0] + v1 * L[r, 3]
                        loc[s, r, 1] += v0 * L[r, 1] + v1 * L[r, 4]
                        loc[s, r, 2] += v0 * L[r, 2] + v1 * L[r, 5]
                        z0 = v0 * L[r, 6] + v1 * L[r, 9] + sc * L[r, 12]
                        z1 = v0 * L[r, 7] + v1 * L[r, 10] + sc * L[r, 13]
                        z2 = v0 * L[r, 8] + v1 * L[r, 11] + sc * L[r, 14]
                        loc[s, r, 3] += z0 * Tv[c, 0, 0] + z1 * Tv[c, 0, 1] + z2 * Tv[c, 0, 2]
                        loc[s, r, 4] += z0 * Tv[c, 1, 0] + z1 * Tv[c, 1, 1] + z2 * Tv[c, 1, 2]
            # --- director rotation: (dPi/dd_b) . d^2 d_b / dtheta^2
            s = slot[b]
            for kk in range(2):
                for ll in range(2):
                    loc[s, 3 + kk, 3 + ll] += Gd[b, kk, ll]
            o3 = rptr3[b]
            n3 = rptr3[b + 1] - o3
            if hg:
                # (x_b, theta_c): sum_{a in S_b} sum_{c in S_a} (w^_ab . Hy_ac[0:3, 3]) t_c
                for j in range(ptr[b] - 1, ptr[b + 1]):
                    if j < ptr[b]:
                        a = b
                        u0, u1, u2 = 1.0, -gsum[b, 0], -gsum[b, 1]
                    else:
                        a = idx[j]
                        q = rev[j]
                        u0, u1, u2 = 0.0, G[q, 0], G[q, 1]
                    for i in range(ptr[a] - 1, ptr[a + 1]):
                        if i < ptr[a]:
                            c = a
                            coef = u0 * Hyd[a, 0, 3] + u1 * Hyd[a, 1, 3] + u2 * Hyd[a, 2, 3]
                        else:
                            c = idx[i]
                            coef = u0 * Hyo[i, 0, 3] + u1 * Hyo[i, 1, 3] + u2 * Hyo[i, 2, 3]
                        s = slot[c]
                        for m in range(3):
                            loc[s, m, 3] += coef * Tv[c, 0, m]
                            loc[s, m, 4] += coef * Tv[c, 1, m]
                # (theta_b, x_c): sum_{a in S_b} sum_{c in S_a} t_b (Hy_ba[3, 0:3] . w^_ac)
                for j in range(ptr[b] - 1, ptr[b + 1]):
                    if j < ptr[b]:
                        a = b
                        h0, h1, h2 = Hyd[b, 3, 0], Hyd[b, 3, 1], Hyd[b, 3, 2]
                    else:
                        a = idx[j]
                        h0, h1, h2 = Hyo[j, 3, 0], Hyo[j, 3, 1], Hyo[j, 3, 2]
                    for i in range(ptr[a] - 1, ptr[a + 1]):
                        if i < ptr[a]:
                            c = a
                            coef = h0 - h1 * gsum[a, 0] - h2 * gsum[a, 1]
                        else:
                            c = idx[i]
                            coef = h1 * G[i, 0] + h2 * G[i, 1]
                        s = slot[c]
                        for m in range(3):
                            loc[s, 3, m] += coef * Tv[b, 0, m]
                            loc[s, 4, m] += coef * Tv[b, 1, m]
                # (theta_b, theta_c): Hy_bc[3, 3] t_b . t_c
                for j in range(ptr[b] - 1, ptr[b + 1]):
                    if j < ptr[b]:
                        c = b
                        coef = Hyd[b, 3, 3]
                    else:
                        c = idx[j]
                        coef = Hyo[j, 3, 3]
                    s = slot[c]
                    for kk in range(2):
                        for ll in range(2):
                            loc[s, 3 + kk, 3 + ll] += coef * (
                                Tv[b, kk, 0] * Tv[c, ll, 0] + Tv[b, kk, 1] * Tv[c, ll, 1]
                                + Tv[b, kk, 2] * Tv[c, ll, 2])
                # (x_b, x_c') (x) I_3 on the 3-ring: sum_{a in S_b} w^_ab . Y[a, c']
                for s in range(n3):
                    slot3[rcol3[o3 + s]] = s
                    a3[s] = 0.0
                for j in range(ptr[b] - 1, ptr[b + 1]):
                    if j < ptr[b]:
                        a = b
                        u0, u1, u2 = 1.0, -gsum[b, 0], -gsum[b, 1]
                    else:
                        a = idx[j]
                        q = rev[j]
                        u0, u1, u2 = 0.0, G[q, 0], G[q, 1]
                    for s2 in range(rptr2[a], rptr2[a + 1]):
                        a3[slot3[rcol2[s2]]] += u0 * Y[s2, 0] + u1 * Y[s2, 1] + u2 * Y[s2, 2]
            # --- write the five rows of particle b in column order
            for r in range(5):
                pos = indptr[5 * b + r]
                if hg and r < 3:
                    i2 = 0
                    for i3 in range(n3):
                        c = rcol3[o3 + i3]
                        if i2 < n2 and rcol2[o2 + i2] == c:
                            for t in range(5):
                                indices[pos] = 5 * c + t
                                data[pos] = loc[i2, r, t]
                                if t == r:
                                    data[pos] += a3[i3]
                                pos += 1
                            i2 += 1
                        else:
                            indices[pos] = 5 * c + r
                            data[pos] = a3[i3]
                            pos += 1
                else:
                    for i2 in range(n2):
                        c = rcol2[o2 + i2]
                        for t in range(5):
                            indices[pos] = 5 * c + t
                            data[pos] = loc[i2, r, t]
                            pos += 1
            for s in range(n2):
                slot[rcol2[o2 + s]] = -1
            if hg:
                for s in range(n3):
                    slot3[rcol3[o3 + s]] = -1


# --------------------------------------------------------------------------------------------
# patterns (cached per model)
# --------------------------------------------------------------------------------------------
_PATTERNS: dict = {}


def _patterns(model):
    """Particle-level patterns: the 2-ring and the 3-ring of the neighbour graph (sorted CSR)."""
    nb = model.neighbours
    key = id(model)
    hit = _PATTERNS.get(key)
    if hit is not None and hit[0] is nb:
        return hit[1]
    n = model.n
    A = sp.csr_matrix((np.ones(len(nb.idx), np.float32), nb.idx, nb.ptr), shape=(n, n))
    A = A + sp.identity(n, dtype=np.float32, format="csr")
    A.data[:] = 1.0
    P2 = (A @ A).tocsr()
    P2.sort_indices()
    P3 = (P2 @ A).tocsr()
    P3.sort_indices()
    out = (P2.indptr.astype(np.int64), P2.indices.astype(np.int64),
           P3.indptr.astype(np.int64), P3.indices.astype(np.int64))
    if len(_PATTERNS) >= 8:
        _PATTERNS.clear()
    _PATTERNS[key] = (nb, out)
    return out


def _nchunk(n):
    return max(1, min(n, 4 * numba.get_num_threads()))


# --------------------------------------------------------------------------------------------
# public
# --------------------------------------------------------------------------------------------
def tangent_and_forces(mech: Mechanics, x, d, frames_now=None, threads: int | None = None,
                       ws: Workspace | None = None):
    """(K, f, axes): the tangent (csr, 5n x 5n), -dPi/dq (5n,) and the rotation axes used.

    threads: numba threads for the compiled passes (default: explicit.default_threads(n), one
    thread for small models); the previous setting is restored on return. ws: a workspace (with
    outputs) that receives the internal forces of the state; a new one by default.
    """
    saved = numba.get_num_threads()
    numba.set_num_threads(int(threads or default_threads(mech.model.n)))
    try:
        return _tangent_and_forces(mech, x, d, frames_now, ws)
    finally:
        numba.set_num_threads(saved)


def _tangent_and_forces(mech: Mechanics, x, d, frames_now, ws=None):
    m = mech.model
    nb = m.neighbours
    n = m.n
    mat = m.material
    x = np.ascontiguousarray(x, float)
    d = np.ascontiguousarray(d, float)
    axes = _as_axes(m, d, frames_now)
    ws = internal_forces(mech, x, d, ws=ws, threads=numba.get_num_threads())
    f = _forces_from_ws(ws, axes)
    H = np.empty((n, 15, 15))
    _local_hessians(ws.grad_x, ws.grad_d, d, m.to_local, ws.strains, m.thickness, m.areas,
                    mat.E, mat.nu, mat.shear_factor, H)
    h = director_gradient(mech, ws)
    Tv = np.ascontiguousarray(np.cross(axes, d[:, None, :]))  # t_k = e_k x d
    # (dPi/dd) . 1/2 (e_i x (e_j x d) + e_j x (e_i x d)), general axes
    he = np.einsum("nk,nik->ni", h, axes)
    ed = np.einsum("nik,nk->ni", axes, d)
    ee = np.einsum("nik,njk->nij", axes, axes)
    Gd = 0.5 * (ed[:, :, None] * he[:, None, :] + he[:, :, None] * ed[:, None, :])
    Gd = np.ascontiguousarray(Gd - np.sum(h * d, axis=1)[:, None, None] * ee)
    hg = mech.hourglass > 0.0
    rptr2, rcol2, rptr3, rcol3 = _patterns(m)
    nch = _nchunk(n)
    mode = int(mech.hourglass_mode) if hg else 0
    anisotropic = mode > 0  # "bending" or "director": terms beyond the (x) I_3 blocks
    if hg:
        Hyd = np.empty((n, 4, 4))
        Hyo = np.empty((len(nb.idx), 4, 4))
        khg = mech.hourglass * mech.khg
        coef = m.pair_coords
        g, gs, cn = (np.zeros(len(nb.idx)) for _ in range(3))
        if anisotropic:
            e, mm = np.empty((len(nb.idx), 3)), np.empty((len(nb.idx), 3))
            _normal_mismatch(x, d, m.positions, m.normals, nb.ptr, nb.idx, nb.rev, coef,
                             ws.grad_x, m.thickness, mode, g, gs, cn, e, mm)
        kn = khg * _shear_ratio(m)
        _hourglass_blocks(nb.ptr, nb.rev, coef, khg, gs, kn * cn, Hyd, Hyo)
        Y = np.empty((len(rcol2), 3))
        _hourglass_stage_a(nch, nb.ptr, nb.idx, m.grad_weights, m.grad_weight_sums, Hyd, Hyo,
                           rptr2, rcol2, Y)
        n2, n3 = np.diff(rptr2), np.diff(rptr3)
        rowlen = np.stack([5 * n2 + (n3 - n2)] * 3 + [5 * n2] * 2, axis=1).ravel()
    else:
        Hyd, Hyo, Y = np.zeros((1, 4, 4)), np.zeros((1, 4, 4)), np.zeros((1, 3))
        rowlen = np.repeat(5 * np.diff(rptr2), 5)
    indptr = np.zeros(5 * n + 1, np.int64)
    np.cumsum(rowlen, out=indptr[1:])
    nnz = int(indptr[-1])
    itype = np.int32 if nnz < 2 ** 31 - 1 and 5 * n < 2 ** 31 - 1 else np.int64
    indices = _indices_buffer(m, indptr, itype)
    data = np.empty(nnz)
    _fill(nch, nb.ptr, nb.idx, nb.rev, m.grad_weights, m.grad_weight_sums, H, Tv, Gd, hg, Hyd,
          Hyo, Y, rptr2, rcol2, rptr3, rcol3, indptr, indices, data)
    K = sp.csr_matrix((data, indices, indptr.astype(itype)), shape=(5 * n, 5 * n))
    K.has_sorted_indices = True
    if anisotropic:
        K = _with_normal_rank_one(m, K, khg, g, mode, x, coef, e, mm, Tv)
    return K, f, axes


_INDICES: dict = {}


def _indices_buffer(m, indptr, itype) -> np.ndarray:
    """The column-index array the fill writes, reused from the model's last tangent of the
    same row lengths (the fill writes the same indices again): successive tangents share it, so
    that a consumer can tell the pattern unchanged by identity instead of comparing 3 million
    entries (2 ms per tangent of the 13 x 139 arch), and no 12 MB array is allocated."""
    key = id(m)
    hit = _INDICES.get(key)
    if (hit is not None and hit[0] is m.neighbours and hit[2].dtype == itype
            and np.array_equal(hit[1], indptr)):
        return hit[2]
    if len(_INDICES) >= 8:
        _INDICES.clear()
    buf = np.empty(int(indptr[-1]), itype)
    _INDICES[key] = (m.neighbours, indptr.copy(), buf)
    return buf


def _shear_ratio(m) -> float:
    """kappa G / (E / (1 - nu^2)): the director chord term's rigidity over the membrane one
    (as kernels._hourglass_chunk forms it)."""
    return shear_to_membrane_rigidity(m.material.shear_factor, m.material.nu)


def _normal_rank_one(m, khg, g, mode, x, coef, e, mm, Tv, structural=False):
    """The rank-one parts of the normal penalty's Hessian (csr, 5n x 5n): -sum_{a<b} 2 k g ds
    ds^T (modes 1, 2; g per pair) and +sum_{a<b} 2 k_n dc dc^T (mode 2); structural: the same
    pattern with positive entries (no cancellation)."""
    nb = m.neighbours
    owner = nb.owner
    deg = np.diff(nb.ptr)
    upper = nb.idx > owner
    size = int(np.sum(3 * (deg[owner[upper]] + deg[nb.idx[upper]]) + 10))
    rows, cols = np.empty(size, np.int64), np.empty(size, np.int64)
    vals = np.empty(size)
    z = _normal_rank_one_rows(nb.ptr, nb.idx, nb.rev, m.grad_weights, m.grad_weight_sums, coef,
                              e, mm, Tv, rows, cols, vals)
    if structural:
        vals[:] = 1.0
    D = sp.csr_matrix((vals[:z], (rows[:z], cols[:z])), shape=(len(nb.idx), 5 * m.n))
    w = np.ones(len(nb.idx)) if structural else -2.0 * khg * g
    out = D.T @ sp.diags(w) @ D
    if mode == 2:
        size = 10 * int(np.count_nonzero(upper))
        rows, cols = np.empty(size, np.int64), np.empty(size, np.int64)
        vals = np.empty(size)
        z = _director_rank_one_rows(nb.ptr, nb.idx, x, mm, Tv, rows, cols, vals)
        if structural:
            vals[:] = 1.0
        C = sp.csr_matrix((vals[:z], (rows[:z], cols[:z])), shape=(len(nb.idx), 5 * m.n))
        w = np.ones(len(nb.idx)) if structural else 2.0 * khg * _shear_ratio(m)
        out = out + C.T @ sp.diags(w) @ C
    out = out.tocsr()
    out.sum_duplicates()
    out.sort_indices()
    return out


_UNION: dict = {}


def _with_normal_rank_one(m, K, khg, g, mode, x, coef, e, mm, Tv):
    """K + the rank-one part, on a pattern that depends on the model only (the union of K's
    and the rank-one part's structural patterns): the static solver reuses its orderings."""
    key = id(m)
    hit = _UNION.get(key)
    if hit is None or hit[0] is not m.neighbours or hit[1].shape != K.shape or hit[2] != mode:
        S = _normal_rank_one(m, khg, g, mode, x, coef, e, mm, Tv, structural=True)
        Kp = sp.csr_matrix((np.ones(K.nnz), K.indices, K.indptr), shape=K.shape)
        U = (Kp + S).tocsr()
        U.sort_indices()
        if len(_UNION) >= 8:
            _UNION.clear()
        _UNION[key] = hit = (m.neighbours, U, mode)
    U = hit[1]
    R = _normal_rank_one(m, khg, g, mode, x, coef, e, mm, Tv)
    data = np.zeros(U.nnz)
    _scatter_rows(U.indptr, U.indices, K.indptr, K.indices, K.data, data)
    _scatter_rows(U.indptr, U.indices, R.indptr, R.indices, R.data, data)
    out = sp.csr_matrix((data, U.indices, U.indptr), shape=K.shape)
    out.has_sorted_indices = True
    return out


@njit(cache=True, nogil=True)
def _scatter_rows(uptr, uind, aptr, aind, adata, out):
    """out (pattern uptr/uind, sorted) += A (sorted, pattern a subset of it), row by row."""
    for i in range(len(uptr) - 1):
        s = uptr[i]
        for j in range(aptr[i], aptr[i + 1]):
            col = aind[j]
            while uind[s] != col:
                s += 1
            out[s] += adata[j]


def tangent_stiffness(mech: Mechanics, x, d, frames_now=None, return_axes: bool = False,
                      threads: int | None = None):
    """Exact Hessian of Pi in the generalised coordinates (csr_matrix, 5n x 5n).

    x (n, 3), d (n, 3) the current state; frames_now the rotation axes (n, 2, 3) (or frames
    (n, 3, 3) whose first two rows are the axes), default :func:`rotation_axes` (model, d).
    With return_axes, returns (K, axes).
    """
    K, _, axes = tangent_and_forces(mech, x, d, frames_now, threads)
    return (K, axes) if return_axes else K


@njit(cache=True, nogil=True)
def scatter_entries(data, source, target, out):
    """out[target[k]] = data[source[k]]: a tangent's stored entries into another storage (the
    static solver's band of K_FF; targets ascending, so that the writes stream)."""
    for k in range(source.shape[0]):
        out[target[k]] = data[source[k]]


@njit(cache=True, nogil=True)
def lower_to_general_band(ab, g):
    """A symmetric matrix's lower band, ab[i - j, j] = K[i, j] (b + 1 rows), into LAPACK's
    general band storage for dgbtrf, g[2 b + i - j, j] = K[i, j] (3 b + 1 rows, the top b left
    for the fill), the upper band by symmetry; both Fortran order, column by column."""
    b, n = ab.shape[0] - 1, ab.shape[1]
    for j in range(n):
        for i in range(max(0, j - b), j):  # above the diagonal: K[i, j] = K[j, i]
            g[2 * b + i - j, j] = ab[j - i, i]
        for k in range(min(b + 1, n - j)):  # diagonal and below
            g[2 * b + k, j] = ab[k, j]


@njit(cache=True, nogil=True)
def band_gather_map(indptr, indices, free_index, position, rows_in_order, b, source, target):
    """Where the static solver's band of K_FF takes its entries from: for band column p (the
    free unknown at position p of the band ordering, K's row rows_in_order[p]) and each stored
    entry k of that row whose column is a free unknown at position q >= p, source = k (in
    K.data) and target = (q - p) + p (b + 1) (in the Fortran-ordered lower band, K symmetric).
    Columns in order, the reads stream through one row, the writes stay within one band column.
    free_index: the free index of each of K's columns, -1 where prescribed. Returns the count."""
    z = 0
    for p in range(rows_in_order.shape[0]):
        r = rows_in_order[p]
        z0 = z
        for k in range(indptr[r], indptr[r + 1]):
            j = free_index[indices[k]]
            if j >= 0:
                q = position[j]
                if q >= p:
                    source[z] = k
                    target[z] = (q - p) + p * (b + 1)
                    z += 1
        # the column's writes in memory order (profiles of the 13 x 139 arch: 13 ms per gather
        # with unsorted columns, 8 ms with session 10's map, which was sorted by target)
        by = np.argsort(target[z0:z])
        source[z0:z] = source[z0:z][by]
        target[z0:z] = target[z0:z][by]
    return z
