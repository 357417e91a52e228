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
N(a) u N(b), so its translation-translation part fills the 3-ring. The assembly is a row-wise
gather (Gustavson-like, compiled, parallel over row chunks) into precomputed block patterns:
5 x 5 blocks on the 2-ring and a scalar (x I_3) matrix on the 3-ring for the hourglass
translations, summed as CSR. This avoids the |N(a)|^2 COO triples per particle (about 5e8
entries for 25 000 particles) a naive COO assembly would create.
"""

from __future__ import annotations

import numba
import numpy as np
import scipy.sparse as sp
from numba import njit, prange

from .explicit import Mechanics, Workspace, internal_forces
from .material import bending_stiffness, membrane_stiffness

__all__ = ["rotation_axes", "rodrigues_array", "apply_increment", "generalized_forces",
           "tangent_stiffness", "tangent_and_forces", "director_gradient"]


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
def director_gradient(mech: Mechanics, ws: Workspace, d=None) -> np.ndarray:
    """dPi/dd_b (n, 3) of the state in ws, hourglass included (the h of gather_forces)."""
    m = mech.model
    nb = m.neighbours
    G = m.grad_weights
    h = ws.S - np.einsum("nka,na->nk", ws.Q, m.grad_weight_sums)
    contrib = np.einsum("pka,pa->pk", ws.Q[nb.owner], G)  # Q_c G_cb for pair p = (c, b)
    S = sp.csr_matrix((np.ones(len(nb.idx)), (nb.idx, np.arange(len(nb.idx)))),
                      shape=(m.n, len(nb.idx)))
    return h + S @ contrib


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
def _local_transform(K):
    """T (n, 8, 8): local strains (Eq. 18) from the covariant ones [e00 e11 e01 k.. c0 c1]."""
    n = len(K)
    K00, K01, K10, K11 = K[:, 0, 0], K[:, 0, 1], K[:, 1, 0], K[:, 1, 1]
    L = np.zeros((n, 3, 3))
    L[:, 0] = np.stack([K00 ** 2, K10 ** 2, 2 * K00 * K10], 1)
    L[:, 1] = np.stack([K01 ** 2, K11 ** 2, 2 * K01 * K11], 1)
    L[:, 2] = np.stack([K00 * K01, K10 * K11, K00 * K11 + K10 * K01], 1)
    T = np.zeros((n, 8, 8))
    T[:, 0:3, 0:3] = L
    T[:, 3:6, 3:6] = L
    T[:, 6, 6], T[:, 6, 7] = K00, K10
    T[:, 7, 6], T[:, 7, 7] = K01, K11
    return T


def _local_material(mat, thick):
    n = len(thick)
    nu = mat.nu
    C = np.zeros((n, 8, 8))
    base = np.array([[1.0, nu, 0.0], [nu, 1.0, 0.0], [0.0, 0.0, 2.0 * (1.0 - nu)]])
    C[:, 0:3, 0:3] = membrane_stiffness(mat.E, nu, thick)[:, None, None] * base
    C[:, 3:6, 3:6] = bending_stiffness(mat.E, nu, thick)[:, None, None] * base
    cs = mat.shear_factor * mat.E / (2.0 * (1.0 + nu)) * thick
    C[:, 6, 6] = C[:, 7, 7] = cs
    return C


def _local_hessians(mech: Mechanics, ws: Workspace, d):
    """H_a (n, 15, 15) of A_a w_a in z_a = (a1, a2, d1, d2, d), and sigma (n, 8)."""
    m = mech.model
    n = m.n
    a1, a2 = ws.grad_x[:, :, 0], ws.grad_x[:, :, 1]
    d1, d2 = ws.grad_d[:, :, 0], ws.grad_d[:, :, 1]
    B = np.zeros((n, 8, 15))
    B[:, 0, 0:3] = a1
    B[:, 1, 3:6] = a2
    B[:, 2, 0:3] = 0.5 * a2
    B[:, 2, 3:6] = 0.5 * a1
    B[:, 3, 0:3] = d1
    B[:, 3, 6:9] = a1
    B[:, 4, 3:6] = d2
    B[:, 4, 9:12] = a2
    B[:, 5, 0:3] = 0.5 * d2
    B[:, 5, 3:6] = 0.5 * d1
    B[:, 5, 6:9] = 0.5 * a2
    B[:, 5, 9:12] = 0.5 * a1
    B[:, 6, 0:3] = d
    B[:, 6, 12:15] = a1
    B[:, 7, 3:6] = d
    B[:, 7, 12:15] = a2
    T = _local_transform(m.to_local)
    C = _local_material(m.material, m.thickness)
    Ccov = np.einsum("nki,nkl,nlj->nij", T, C, T)
    sig = np.einsum("nki,nk->ni", T, np.einsum("nkl,nl->nk", C, ws.strains))  # dw/de (covariant)
    H = np.einsum("nki,nkl,nlj->nij", B, Ccov, B)
    s0, s1, s2, s3, s4, s5, s6, s7 = sig.T
    z = np.zeros(n)
    Sg = np.stack([np.stack([s0, 0.5 * s2, s3, 0.5 * s5, s6], 1),
                   np.stack([0.5 * s2, s1, 0.5 * s5, s4, s7], 1),
                   np.stack([s3, 0.5 * s5, z, z, z], 1),
                   np.stack([0.5 * s5, s4, z, z, z], 1),
                   np.stack([s6, s7, z, z, z], 1)], 1)
    H += np.einsum("nuv,ij->nuivj", Sg, np.eye(3)).reshape(n, 15, 15)
    H *= m.areas[:, None, None]
    return np.ascontiguousarray(H), sig


def _hourglass_blocks(mech: Mechanics):
    """Hessian of Pi_hg in y = (x_a, a1_a, a2_a, d_a): diagonal (n, 4, 4) and pair (npairs, 4, 4)
    scalar blocks (each acting as (x) I_3), block (a, b) of pair p = (a, b) in Hyo[p]."""
    m = mech.model
    nb = m.neighbours
    n, npairs = m.n, len(nb.idx)
    k = mech.hourglass * mech.khg
    c = m.pair_coords
    r = m.pair_coords[nb.rev]
    UF = np.concatenate([-np.ones((npairs, 1)), -0.5 * c], axis=1)  # on y_a of term (a, b)
    US = np.concatenate([np.ones((npairs, 1)), 0.5 * r], axis=1)  # on y_b of term (a, b)
    S = sp.csr_matrix((np.ones(npairs), np.arange(npairs), nb.ptr), shape=(n, npairs))
    FF = (k[:, None, None] * UF[:, :, None] * UF[:, None, :]).reshape(npairs, 16)
    SS = (k[:, None, None] * US[:, :, None] * US[:, None, :]).reshape(npairs, 16)
    Hyd = (S @ FF + S @ SS[nb.rev]).reshape(n, 4, 4)  # terms owned by a, and terms (b, a)
    FS = k[:, None, None] * UF[:, :, None] * US[:, None, :]
    Hyo = FS + np.transpose(FS[nb.rev], (0, 2, 1))
    return np.ascontiguousarray(Hyd), np.ascontiguousarray(Hyo)


# --------------------------------------------------------------------------------------------
# compiled assembly
# --------------------------------------------------------------------------------------------
@njit(cache=True, parallel=True)
def _assemble_blocks(nchunk, ptr, idx, rev, G, gsum, H, Tv, Gd, hg, Hyd, Hyo, rptr, rcol, out):
    """5 x 5 blocks on the 2-ring: material + initial stress, director geometric term, and the
    hourglass blocks that involve rotations. Row-wise gather (no race between chunks)."""
    n = ptr.shape[0] - 1
    for ch in prange(nchunk):
        slot = np.full(n, -1, np.int64)
        L = np.empty((5, 15))
        Ld = np.empty((3, 15))
        for b in range(ch * n // nchunk, (ch + 1) * n // nchunk):
            for s in range(rptr[b], rptr[b + 1]):
                slot[rcol[s]] = s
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
                    for mm in range(3):
                        L[mm, col] = w0 * H[a, mm, col] + w1 * H[a, 3 + mm, col]
                        Ld[mm, col] = (w0 * H[a, 6 + mm, col] + w1 * H[a, 9 + mm, col]
                                       + sa * H[a, 12 + mm, col])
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
                        out[s, r, 0] += v0 * L[r, 0] + v1 * L[r, 3]
                        out[s, r, 1] += v0 * L[r, 1] + v1 * L[r, 4]
                        out[s, r, 2] += v0 * L[r, 2] + v1 * L[r, 5]
                        z0 = v0 * L[r, 6] + v1 * L[r, 9] + sc * L[r, 12]
                        z1 = v0 * L[r, 7] + v1 * L[r, 10] + sc * L[r, 13]
                        z2 = v0 * L[r, 8] + v1 * L[r, 11] + sc * L[r, 14]
                        out[s, r, 3] += z0 * Tv[c, 0, 0] + z1 * Tv[c, 0, 1] + z2 * Tv[c, 0, 2]
                        out[s, r, 4] += z0 * Tv[c, 1, 0] + z1 * Tv[c, 1, 1] + z2 * Tv[c, 1, 2]
            # --- director rotation: (dPi/dd_b) . d^2 d_b / dtheta^2
            s = slot[b]
            for kk in range(2):
                for ll in range(2):
                    out[s, 3 + kk, 3 + ll] += Gd[b, kk, ll]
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
                        for mm in range(3):
                            out[s, mm, 3] += coef * Tv[c, 0, mm]
                            out[s, mm, 4] += coef * Tv[c, 1, mm]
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
                        for mm in range(3):
                            out[s, 3, mm] += coef * Tv[b, 0, mm]
                            out[s, 4, mm] += coef * Tv[b, 1, mm]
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
                            out[s, 3 + kk, 3 + ll] += coef * (
                                Tv[b, kk, 0] * Tv[c, ll, 0] + Tv[b, kk, 1] * Tv[c, ll, 1]
                                + Tv[b, kk, 2] * Tv[c, ll, 2])
            for s in range(rptr[b], rptr[b + 1]):
                slot[rcol[s]] = -1


@njit(cache=True, parallel=True)
def _hourglass_stage_a(nchunk, ptr, idx, G, gsum, Hyd, Hyo, rptr2, rcol2, Y):
    """Y[a, c] = sum_{b in S_a} Hy_ab[0:3, 0:3] w^_bc  (3-vectors on the 2-ring of a)."""
    n = ptr.shape[0] - 1
    for ch in prange(nchunk):
        slot = np.full(n, -1, np.int64)
        Hb = np.empty((3, 3))
        for a in range(ch * n // nchunk, (ch + 1) * n // nchunk):
            for s in range(rptr2[a], rptr2[a + 1]):
                slot[rcol2[s]] = s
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


@njit(cache=True, parallel=True)
def _hourglass_stage_b(nchunk, ptr, idx, rev, G, gsum, rptr2, rcol2, Y, rptr3, rcol3, out):
    """A[c, c'] = sum_{a in S_c} w^_ac . Y[a, c']  (scalar, 3-ring)."""
    n = ptr.shape[0] - 1
    for ch in prange(nchunk):
        slot = np.full(n, -1, np.int64)
        for c in range(ch * n // nchunk, (ch + 1) * n // nchunk):
            for s in range(rptr3[c], rptr3[c + 1]):
                slot[rcol3[s]] = s
            for j in range(ptr[c] - 1, ptr[c + 1]):
                if j < ptr[c]:
                    a = c
                    u0, u1, u2 = 1.0, -gsum[c, 0], -gsum[c, 1]
                else:
                    a = idx[j]
                    q = rev[j]
                    u0, u1, u2 = 0.0, G[q, 0], G[q, 1]
                for s2 in range(rptr2[a], rptr2[a + 1]):
                    out[slot[rcol2[s2]]] += u0 * Y[s2, 0] + u1 * Y[s2, 1] + u2 * Y[s2, 2]
            for s in range(rptr3[c], rptr3[c + 1]):
                slot[rcol3[s]] = -1


# --------------------------------------------------------------------------------------------
# patterns (cached per model)
# --------------------------------------------------------------------------------------------
_PATTERNS: dict = {}


def _patterns(model, rings3: bool):
    """Block patterns: the 2-ring (and the 3-ring) of the neighbour graph, sorted CSR."""
    nb = model.neighbours
    key = (id(model), rings3)
    hit = _PATTERNS.get(key)
    if hit is not None and hit[0] is nb:
        return hit[1]
    n = model.n
    A = sp.csr_matrix((np.ones(len(nb.idx), np.int8), nb.idx, nb.ptr), shape=(n, n))
    A = (A + sp.identity(n, dtype=np.int8, format="csr")).astype(bool).astype(np.float32)
    P2 = (A @ A).tocsr()
    P2.sort_indices()
    out = [(P2.indptr.astype(np.int64), P2.indices.astype(np.int64))]
    if rings3:
        P3 = (P2 @ A).tocsr()
        P3.sort_indices()
        out.append((P3.indptr.astype(np.int64), P3.indices.astype(np.int64)))
    if len(_PATTERNS) > 8:
        _PATTERNS.clear()
    _PATTERNS[key] = (nb, out)
    return out


def _nchunk(n):
    return max(1, min(n, 4 * numba.get_num_threads()))


# --------------------------------------------------------------------------------------------
# public
# --------------------------------------------------------------------------------------------
def tangent_and_forces(mech: Mechanics, x, d, frames_now=None):
    """(K, f, axes): the tangent (csr, 5n x 5n), -dPi/dq (5n,) and the rotation axes used."""
    m = mech.model
    nb = m.neighbours
    n = m.n
    x = np.ascontiguousarray(x, float)
    d = np.ascontiguousarray(d, float)
    axes = _as_axes(m, d, frames_now)
    ws = internal_forces(mech, x, d)
    f = _forces_from_ws(ws, axes)
    H, _ = _local_hessians(mech, ws, d)
    h = director_gradient(mech, ws)
    Tv = np.ascontiguousarray(np.cross(axes, d[:, None, :]))  # t_k = e_k x d
    # (dPi/dd) . 1/2 (e_i x (e_j x d) + e_j x (e_i x d))
    he = np.einsum("nk,nik->ni", h, axes)
    ed = np.einsum("nik,nk->ni", axes, d)
    ee = np.einsum("nik,njk->nij", axes, axes)
    Gd = (0.5 * (ed[:, :, None] * he[:, None, :] + he[:, :, None] * ed[:, None, :])
          - np.sum(h * d, axis=1)[:, None, None] * ee)
    hg = mech.hourglass > 0.0
    pats = _patterns(m, hg)
    rptr2, rcol2 = pats[0]
    if hg:
        Hyd, Hyo = _hourglass_blocks(mech)
    else:
        Hyd, Hyo = np.zeros((n, 4, 4)), np.zeros((len(nb.idx), 4, 4))
    nch = _nchunk(n)
    blocks = np.zeros((len(rcol2), 5, 5))
    _assemble_blocks(nch, nb.ptr, nb.idx, nb.rev, m.grad_weights, m.grad_weight_sums, H, Tv,
                     np.ascontiguousarray(Gd), hg, Hyd, Hyo, rptr2, rcol2, blocks)
    K = sp.bsr_matrix((blocks, rcol2, rptr2), shape=(5 * n, 5 * n)).tocsr()
    if hg:
        rptr3, rcol3 = pats[1]
        Y = np.zeros((len(rcol2), 3))
        _hourglass_stage_a(nch, nb.ptr, nb.idx, m.grad_weights, m.grad_weight_sums, Hyd, Hyo,
                           rptr2, rcol2, Y)
        a3 = np.zeros(len(rcol3))
        _hourglass_stage_b(nch, nb.ptr, nb.idx, nb.rev, m.grad_weights, m.grad_weight_sums,
                           rptr2, rcol2, Y, rptr3, rcol3, a3)
        A3 = sp.csr_matrix((a3, rcol3, rptr3), shape=(n, n))
        E3 = sp.csr_matrix((np.ones(3), (np.arange(3), np.arange(3))), shape=(5, 5))
        K = K + sp.kron(A3, E3, format="csr")
    K.sort_indices()
    return K, f, axes


def tangent_stiffness(mech: Mechanics, x, d, frames_now=None, return_axes: bool = False):
    """Exact Hessian of Pi in the generalised coordinates (csr_matrix, 5n x 5n).

    x (n, 3), d (n, 3) the current state; frames_now the rotation axes (n, 2, 3) (or frames
    (n, 3, 3) whose first two rows are the axes), default :func:`rotation_axes` (model, d).
    With return_axes, returns (K, axes).
    """
    K, _, axes = tangent_and_forces(mech, x, d, frames_now)
    return (K, axes) if return_axes else K
