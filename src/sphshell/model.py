"""The discrete model: particles, local frames, neighbours and corrected kernel gradients.

Everything here is computed once, in the reference configuration (total Lagrangian, Sec. 2):

* local orthonormal frames {t1, t2, n} of Eq. (13), t1 the preferred tangent projected on the
  tangent plane (t1 and n stored, :attr:`Model.frames` formed on demand);
* the smoothing length h_a = h_factor * spacing_a;
* symmetric neighbour lists (:mod:`sphshell.neighbours`);
* the corrected (Randles-Libersky) gradient weights of Eqs. (4)-(5) in the tangent plane of each
  particle: grad f_a = sum_b (f_b - f_a) G_ab, exact for fields linear in the tangent-plane
  coordinates, at boundary particles too;
* made, by the smallest change that keeps that exactness, to satisfy the integration
  constraint (discrete divergence theorem) of Galerkin meshfree methods as well, so that a
  uniform stress is in equilibrium (patch test; :func:`integration_consistent_weights`);
* the reference covariant basis A_alpha = grad X, the gradient of the normal D_alpha = grad N
  (not stored: the set-up derives the metric, curvature and shear terms from them, and
  :attr:`Model.basis_ref`, :attr:`Model.normal_grad_ref` recompute them on demand), and the
  map K = J^-1, J = [t1 t2]^T [A1 A2], that turns covariant strain components into
  the local orthonormal ones (the C = F^-1 Q of Eq. 18);
* the inverse of the basis [A1 A2 N], which gives the coordinates of X_b - X_a in that basis
  (the hourglass control forms them in the time loop; :attr:`Model.pair_coords`).

Per-pair quantities are computed block by block of whole neighbour lists
(:meth:`NeighbourList.blocks`), so the set-up needs little memory beyond the model itself;
only the gradient weights and the reference kernel values are stored per pair (with the
neighbour lists); what else the time loop needs per pair (reference distances, kernel slopes,
pair coordinates, hourglass stiffnesses) it forms from the positions and per-particle arrays,
and the properties below recompute on demand.
"""

from __future__ import annotations

import ctypes
import warnings
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .geometry import SurfaceGeometry
from .kernels import (CONSTRAINT_ASSEMBLE, CONSTRAINT_DIAGONAL, CONSTRAINT_PRODUCT,
                      CONSTRAINT_ROWS, CONSTRAINT_UPDATE, CONSTRAINT_WEIGHTS, constraint_pass)
from .kernel import cubic_spline_array, cubic_spline_derivative_array
from .material import ElasticMaterial
from .neighbours import INDEX, PARALLEL_FROM, NeighbourList, find_neighbours

DEFAULT_H_FACTOR = 1.3  # h = 1.3 x particle spacing (support radius 2.6 spacings, as SPHinXsys)
DEFAULT_GRADIENT_ORDER = 1  # 1: Randles-Libersky (Eqs. 4-5); 2: quadratic-consistent
INTEGRATION_TOLERANCE = 1e-10  # |R_b - B_b| / spacing_b below which a particle needs no correction
FLAT_LIMIT = 1e-2  # largest h |grad N| of a model whose weights get the integration correction
# fewer chunks of NeighbourList.chunks in a parallel-sized model: warned (one band of the fused
# force pass, sphshell.kernels.band_count, which then runs on one thread)
POOR_ORDER_CHUNKS = 8
MAX_COMPONENTS = 16  # more connected components in S: factorised as one matrix
GRAM_BLOCKS = 8  # column blocks of the integration correction's S = C W C^T (peak memory)
DIRECT_INTEGRATION_ROWS = 200_000  # above: conjugate gradients instead of a sparse LU
# up to: the correction's system is first solved matrix-free (S never formed, no factors), by
# preconditioned conjugate gradients of at most MATRIX_FREE_ITERATIONS (measured on plates:
# 6 008 rows, 274 iterations; 9 408, 1 300; 18 928, no convergence in 5 000)
MATRIX_FREE_ROWS = 10_000
MATRIX_FREE_ITERATIONS = 2_000
# every MATRIX_FREE_CHECK iterations the true residual is formed: conjugate gradients that have
# not lowered it for MATRIX_FREE_STALL iterations, or let it grow tenfold, are abandoned (the
# slightly inconsistent systems of nearly flat curved sets: 50 x 5 column with its imperfection,
# residual 1.8e-4 at iteration 50, 3e4 at 2 000)
MATRIX_FREE_CHECK = 10
MATRIX_FREE_STALL = 200
MIN_CORRECTION_EIGENVALUE = 1e-3  # smallest admissible eigenvalue of the Eq. (5) matrix (~1 inside)


HOURGLASS_NORMAL = ("auto", "membrane", "bending", "director")  # auto: model_from_arrays


class ModelError(ValueError):
    """A particle set that cannot be turned into a valid SPH shell model."""


@dataclass
class Model:
    """Particles and everything precomputed in the reference configuration.

    Arrays per particle (n) and per neighbour pair (npairs, CSR order of ``neighbours``).
    """

    positions: np.ndarray  # (n, 3) X
    normals: np.ndarray  # (n, 3) N
    tangent1: np.ndarray  # (n, 3) t1 of the local frames (Eq. 13); t2 = n x t1 (frames)
    areas: np.ndarray  # (n,)
    thickness: np.ndarray  # (n,)
    material: ElasticMaterial
    h: np.ndarray  # (n,) smoothing length
    spacing: np.ndarray  # (n,)
    neighbours: NeighbourList
    grad_weights: np.ndarray  # (npairs, 2) G_ab, Eq. (4)
    grad_weight_sums: np.ndarray  # (n, 2) sum_b G_ab
    to_local: np.ndarray  # (n, 2, 2) K = J^-1
    metric_ref: np.ndarray  # (n, 3) A_a . A_b, symmetric: components 11, 22, 12
    curvature_ref: np.ndarray  # (n, 3) sym(A_a . D_b): components 11, 22, 12
    shear_ref: np.ndarray  # (n, 2) A_a . N
    basis_ref_inverse: np.ndarray  # (n, 3, 3) [A1 A2 N]^-1: pair coordinates (pair_coords)
    pair_kernel: np.ndarray  # (npairs,) W(|X_b - X_a|, h_ab) (reference)
    cells: list = field(default_factory=list)
    sets: dict = field(default_factory=dict)
    # hourglass penalty on the part of the pair mismatch along the directors: "membrane" (as
    # stiff as the in-plane part), "bending" (scaled by t^2 / 12 r^2) or "director" (replaced by
    # the chord's mismatch with the mean director, with the shear rigidity); kernels.
    # _hourglass_chunk; model_from_arrays resolves its "auto"
    hourglass_normal: str = "membrane"

    @property
    def n(self) -> int:
        return len(self.positions)

    @property
    def mass(self) -> np.ndarray:
        """Lumped particle mass rho t A."""
        return self.material.rho * self.thickness * self.areas

    @property
    def rotary_inertia(self) -> np.ndarray:
        """Rotary inertia about in-plane axes rho t^3/12 A (Reissner-Mindlin)."""
        return self.material.rho * self.thickness ** 3 / 12.0 * self.areas

    @property
    def nbytes(self) -> int:
        """Bytes held by the model's arrays (neighbour lists included)."""
        nb = self.neighbours
        return (sum(v.nbytes for v in vars(self).values() if isinstance(v, np.ndarray))
                + nb.ptr.nbytes + nb.idx.nbytes + nb.rev.nbytes)

    @property
    def pair_distance(self) -> np.ndarray:
        """(npairs,) reference distance |X_b - X_a| (computed on demand, not stored)."""
        out = np.empty(len(self.neighbours.idx))
        for pairs, a, b in self.neighbours.blocks():
            out[pairs] = np.linalg.norm(self.positions[b] - self.positions[a], axis=1)
        return out

    @property
    def frames(self) -> np.ndarray:
        """(n, 3, 3) local frames, rows t1, t2, n (Eq. 13: Q = [t1; t2; n]); formed on demand
        from the stored t1 and n (t2 = n x t1, as :func:`local_frames` forms it)."""
        N, t1 = self.normals, self.tangent1
        return np.stack([t1, np.cross(N, t1), N], axis=1)

    @property
    def basis_ref(self) -> np.ndarray:
        """(n, 3, 2) reference covariant basis A_alpha = grad X (recomputed on demand; the set-up
        derives the stored per-particle arrays from it)."""
        return reference_gradients(self.positions, self.normals, self.grad_weights,
                                   self.neighbours)[0]

    @property
    def normal_grad_ref(self) -> np.ndarray:
        """(n, 3, 2) gradient of the reference normal D_alpha = grad N (recomputed on demand)."""
        return reference_gradients(self.positions, self.normals, self.grad_weights,
                                   self.neighbours)[1]

    @property
    def pair_kernel_slope(self) -> np.ndarray:
        """(npairs,) reference kernel slope dW/dr (computed on demand, not stored; the
        viscosity of the time loop forms it for the approaching pairs)."""
        out = np.empty(len(self.neighbours.idx))
        X, h = self.positions, self.h
        for pairs, a, b in self.neighbours.blocks():
            r = np.linalg.norm(X[b] - X[a], axis=1)
            out[pairs] = cubic_spline_derivative_array(r, 0.5 * (h[a] + h[b]))
        return out

    @property
    def pair_coords(self) -> np.ndarray:
        """(npairs, 3) X_b - X_a in the basis [A1, A2, N] of a (computed on demand).

        The same products and sums, in the same order, as the hourglass pass of the time
        loop (:func:`sphshell.kernels.hourglass_and_viscosity`, the time loop's fused pass
        included), which forms them on the fly.
        """
        out = np.empty((len(self.neighbours.idx), 3))
        X, Binv = self.positions, self.basis_ref_inverse
        for pairs, a, b in self.neighbours.blocks():
            dX = X[b] - X[a]
            Ba = Binv[a]
            out[pairs] = (Ba[:, :, 0] * dX[:, 0, None] + Ba[:, :, 1] * dX[:, 1, None]
                          + Ba[:, :, 2] * dX[:, 2, None])
        return out

    @property
    def min_pair_distance(self) -> np.ndarray:
        """Distance from each particle to its nearest neighbour."""
        out = np.full(self.n, np.inf)
        for pairs, a, b in self.neighbours.blocks():
            np.minimum.at(out, a, np.linalg.norm(self.positions[b] - self.positions[a], axis=1))
        return out


def local_frames(normals: np.ndarray, tangents: np.ndarray | None = None) -> np.ndarray:
    """Orthonormal frames {t1, t2, n} (Eq. 13) with t1 the tangent projected on the plane."""
    n = normals / np.linalg.norm(normals, axis=1, keepdims=True)
    if tangents is None:
        tangents = np.zeros_like(n)
    t1 = tangents - np.sum(tangents * n, axis=1, keepdims=True) * n
    norm = np.linalg.norm(t1, axis=1)
    bad = norm < 1e-8
    if np.any(bad):  # fall back on the global axis least aligned with n
        axes = np.eye(3)[np.argmin(np.abs(n[bad]), axis=1)]
        t1[bad] = axes - np.sum(axes * n[bad], axis=1, keepdims=True) * n[bad]
        norm[bad] = np.linalg.norm(t1[bad], axis=1)
    t1 /= norm[:, None]
    t2 = np.cross(n, t1)
    return np.stack([t1, t2, n], axis=1)


def corrected_gradient_weights(positions, frames, areas, h, nb: NeighbourList):
    """Randles-Libersky corrected gradient weights G_ab in each tangent plane (Eqs. 4-5).

    Returns (G, eigmin): G (npairs, 2) and the smallest eigenvalue of the correction matrix
    A_a = sum_b (xi_b - xi_a) (x) grad phi_ab of each particle (Eq. 5). Computed block by
    block of pairs (:meth:`NeighbourList.blocks`), the kernel terms once for A, once for G.
    frames: (n, 3, 3) or (n, 2, 3), rows t1, t2 (and n) of :func:`local_frames`; only t1 and
    t2 are read (also by the quadratic weights and the integration correction).
    """
    def terms(a, b):
        dX = positions[b] - positions[a]
        r = np.linalg.norm(dX, axis=1)
        xi = np.einsum("pk,pk->p", frames[a, 0], dX), np.einsum("pk,pk->p", frames[a, 1], dX)
        xi = np.stack(xi, axis=1)
        hab = 0.5 * (h[a] + h[b])
        slope = cubic_spline_derivative_array(r, hab)
        w = (-slope / r * areas[b])[:, None] * xi  # grad phi_ab in the tangent plane (Eq. 3)
        return xi, w

    A = np.zeros((len(positions), 2, 2))
    for _, a, b in nb.blocks():
        xi, w = terms(a, b)
        np.add.at(A, a, xi[:, :, None] * w[:, None, :])  # Eq. (5): sum (xi_b - xi_a) (x) grad phi
    eig = np.full(len(positions), 0.0)
    has = np.diff(nb.ptr) > 0
    eig[has] = np.linalg.eigvalsh(0.5 * (A[has] + np.transpose(A[has], (0, 2, 1))))[:, 0]
    B = np.zeros_like(A)
    ok = eig > 0
    B[ok] = np.linalg.inv(A[ok])
    G = np.empty((len(nb.idx), 2))
    for pairs, a, b in nb.blocks():
        _, w = terms(a, b)
        G[pairs] = np.einsum("pij,pj->pi", B[a], w)  # Eq. (4): grad Phi_ab = B grad phi_ab
    return G, eig


def quadratic_gradient_weights(positions, frames, areas, h, nb: NeighbourList):
    """Gradient weights exact for fields quadratic in the tangent coordinates.

    Second-order extension of the Randles-Libersky correction (Eqs. 4-5): a kernel-weighted
    least-squares fit of f_b - f_a by the monomials p = (xi1, xi2, xi1^2, xi1 xi2, xi2^2)
    (moving least squares through f_a, as in the MSPH of Zhang & Batra 2004), whose linear
    coefficients are the gradient: G_ab = [M^-1 p_ab W_ab V_b]_(1,2), M = sum_b W_ab V_b p (x) p.
    Boundary particles keep second-order accuracy, so a quadratic field (pure bending of a
    strip) has an exact gradient there too. Returns (G, normalised smallest eigenvalue of M).
    Computed block by block of pairs, like :func:`corrected_gradient_weights`.
    """
    def terms(a, b):
        dX = positions[b] - positions[a]
        r = np.linalg.norm(dX, axis=1)
        hab = 0.5 * (h[a] + h[b])
        s1 = np.einsum("pk,pk->p", frames[a, 0], dX) / h[a]
        s2 = np.einsum("pk,pk->p", frames[a, 1], dX) / h[a]
        p = np.stack([s1, s2, s1 * s1, s1 * s2, s2 * s2], axis=1)
        w = cubic_spline_array(r, hab) * areas[b] * h[a] ** 2
        return p, w

    M = np.zeros((len(positions), 5, 5))
    for _, a, b in nb.blocks():
        p, w = terms(a, b)
        np.add.at(M, a, w[:, None, None] * p[:, :, None] * p[:, None, :])
    eig = np.zeros(len(positions))
    has = np.diff(nb.ptr) > 0
    ev = np.linalg.eigvalsh(M[has])
    eig[has] = ev[:, 0] / np.maximum(ev[:, -1], 1e-300) * 1e2  # ~O(1e-1..1) when well posed
    Minv = np.zeros_like(M)
    ok = eig >= MIN_CORRECTION_EIGENVALUE  # the others get no weights (G = 0)
    Minv[ok] = np.linalg.inv(M[ok])
    G = np.empty((len(nb.idx), 2))
    for pairs, a, b in nb.blocks():
        p, w = terms(a, b)
        G[pairs] = np.einsum("pij,pj->pi", Minv[a][:, :2, :], p * w[:, None]) / h[a][:, None]
    return G, eig


def boundary_vectors(positions, normals, cells) -> np.ndarray:
    """Discrete boundary integral B_b = sum over the boundary edges at b of (l/2) nu (n, 3).

    nu is the outward unit normal of the edge in the surface (perpendicular to the edge and to
    the mean normal of its end particles) and l its length: the trapezoidal rule for the
    integral of phi_b nu over the boundary with phi_b linear along the edges, which is exact
    for the linear fields the gradient weights reproduce. Boundary edges are the cell edges
    used by one cell only; cells are (type, connectivity) blocks of triangles or quads.
    """
    X = np.asarray(positions, float)
    rows = []
    for _, c in cells:
        c = np.asarray(c)
        if c.ndim != 2 or c.shape[1] < 3:
            continue
        k = c.shape[1]
        for i in range(k):  # edge (c_i, c_i+1) and a third node of the cell, inside
            rows.append(np.stack([c[:, i], c[:, (i + 1) % k], c[:, (i + 2) % k]], axis=1))
    B = np.zeros_like(X)
    if not rows:
        return B
    E = np.concatenate(rows).astype(np.int64)
    _, inverse, counts = np.unique(np.sort(E[:, :2], axis=1), axis=0, return_inverse=True,
                                   return_counts=True)
    E = E[counts[inverse.ravel()] == 1]
    i, j, k = E[:, 0], E[:, 1], E[:, 2]
    edge = X[j] - X[i]
    nu = np.cross(edge, normals[i] + normals[j])  # in the surface, across the edge
    nu *= np.where(np.einsum("pk,pk->p", nu, X[k] - X[i]) > 0, -1.0, 1.0)[:, None]  # outward
    nu *= (0.5 * np.linalg.norm(edge, axis=1) / np.maximum(np.linalg.norm(nu, axis=1),
                                                           1e-300))[:, None]
    np.add.at(B, i, nu)
    np.add.at(B, j, nu)
    return B


def release_freed_memory() -> None:
    """Hand the heap memory that the set-up freed back to the operating system (glibc's
    malloc_trim; nothing elsewhere), so that what is allocated next does not add to freed but
    resident temporaries (the integration correction's factors; the solver's set-up)."""
    try:
        ctypes.CDLL(None).malloc_trim(0)
    except (OSError, AttributeError):  # not glibc
        pass


def _nearly_flat(h, grad_N) -> bool:
    """True where the integration constraint is well posed: max_a h_a |grad N|_a <= FLAT_LIMIT.

    In each tangent plane the constraint is exact for plane particle sets; on curved ones the
    tangent planes of a particle's neighbours differ by h kappa and the constraints become
    nearly dependent and slightly inconsistent: on the semicircular arch (h kappa = 0.075) the
    corrected limit load moved by 1.4 % with the regularisation of the solve, so curved shells
    keep the Eq. (4)-(5) weights (the column with its L/1000 imperfection, h kappa ~ 1e-3,
    gives the same buckling load to 1e-9 for regularisations 1e-12 to 1e-8).
    """
    return float(np.max(h * np.sqrt(np.sum(grad_N ** 2, axis=(1, 2))))) <= FLAT_LIMIT


def integration_consistent_weights(positions, frames, areas, spacing, h, nb: NeighbourList,
                                   G, B, quadratic=None, tol: float = INTEGRATION_TOLERANCE):
    """Gradient weights that also satisfy the discrete divergence theorem (patch test).

    Corrected weights reproduce linear fields (Eqs. 4-5), but the energy-based forces
    f_b = -sum_a A_a P_a dF_a/dx_b only vanish for a uniform stress P if, for every particle b,
        R_b = sum_a A_a G_ab - A_b sum_c G_bc = B_b   (B_b: :func:`boundary_vectors`, 0 inside),
    the integration constraint of Galerkin meshfree methods (Chen, Wu, Yoon & You, IJNME 2001;
    Chen, Hillman & Rueter, IJNME 2013). Near boundaries and in irregular particle sets the
    Randles-Libersky weights miss it, so a uniformly stretched strip is not in equilibrium at
    a uniform strain and the discrete model is soft there (measured: EA -0.7 % on the 50 x 5
    column, whose linear buckling load was -1.3 %; see the README). This function returns the
    weights G + dG with the smallest change sum_p |dG_p|^2 / w_p (w_p = W_ab A_b) such that
    the reproduction conditions sum_b dG_ab (x) m_ab = 0 (m: the tangent coordinates, and
    their quadratic monomials for the particles where ``quadratic`` is set) still hold at every
    particle and R_b = B_b holds in each particle's tangent plane (2 rows per particle).
    model_from_arrays applies it to nearly flat models only (:func:`_nearly_flat`). Only the
    weights of the particles where R_b - B_b exceeds tol times their spacing change (on a
    regular grid: a band along the boundary). Returns (G_new, max residual |R - B| / spacing
    after). G may also be a function that forms the weights: it is then called twice, before
    and after the factorisation, so that no weights are held next to the factors (16 B per
    pair; model_from_arrays passes one).
    """
    X = np.asarray(positions, float)
    n = len(X)
    form = G if callable(G) else None
    if form is not None:
        G = form()
    t1 = frames[:, 0]
    t2 = frames[:, 1]

    def residual(Gw):  # block by block of pairs: temporaries of a block's size
        R = np.zeros((n, 3))
        for blk, a, b in nb.blocks():
            T = areas[a, None] * (Gw[blk, 0, None] * t1[a] + Gw[blk, 1, None] * t2[a])
            for k in range(3):  # A_a times the 3-D gradient weight of the pair, to b and a
                R[:, k] += (np.bincount(b, T[:, k], minlength=n)
                            - np.bincount(a, T[:, k], minlength=n))
        R -= B
        return np.stack([np.einsum("nk,nk->n", t1, R), np.einsum("nk,nk->n", t2, R)], axis=1)

    res = residual(G)
    scale = np.asarray(spacing, float)
    need = np.flatnonzero(np.max(np.abs(res), axis=1) > tol * scale)
    if len(need) == 0:
        return G, float(np.max(np.abs(res) / scale[:, None]))
    if form is not None:
        del G  # formed again for the update: not held next to the factors
    op = _ConstraintOperator(need, nb, X, frames, areas, h, scale, quadratic)
    target = np.zeros(len(op.used))
    integ = op.used >= op.base
    pb, kb = np.divmod(op.used[integ] - op.base, 2)
    target[integ] = -res[pb, kb] / areas[pb]
    del res, integ, pb, kb  # not needed past the target (16 B per particle less)
    lam = None
    if len(op.used) <= MATRIX_FREE_ROWS:
        lam = _solve_matrix_free(op.product, op.diagonal(), target)
    if lam is None:
        C = op.matrix().tocsr()  # the rows of C, for the products of S
        S = _weighted_gram(C, op.weights())
        del C
        # hand C's freed arrays back before the factors allocate (they are mmap'ed and do
        # not reuse them): plate 250 x 100 peak 2.64 -> 2.34 kB per particle
        release_freed_memory()
        if S.shape[0] <= DIRECT_INTEGRATION_ROWS:
            eps = 1e-12 * S.diagonal().max()  # flat sets: 6 rows are dependent (consistent)
            S.setdiag(S.diagonal() + eps)  # in place: no second copy of S next to its factors
            lam = _solve_by_components(S, target, eps)
            del S
        else:
            d = S.diagonal()
            lam, _ = spla.cg(S, target, rtol=1e-13, atol=0.0, maxiter=5000,
                             M=sp.diags(1.0 / np.where(d > 0, d, 1.0)))
            del S
    Gn = np.array(G, dtype=float, copy=True) if form is None else np.ascontiguousarray(
        form(), dtype=float)
    op.add_change(Gn, lam)  # G + W C^T lambda, in place
    return Gn, float(np.max(np.abs(residual(Gn)) / scale[:, None]))


class _ConstraintOperator:
    """The constraint matrix C of :func:`integration_consistent_weights` and its metric W,
    formed column by column by the compiled :func:`sphshell.kernels.constraint_pass` from the
    positions, frames and neighbour lists whenever they are needed: nothing per pair is held
    (the matrix-free path's set-up held C and W, 0.91 kB per particle on the 50 x 50 plate,
    more than the rest of the model's set-up). Columns: the changes of the weights of the pairs
    of the particles ``need`` along t1 and t2; rows (compact, :attr:`used` their full numbers
    0 .. base + 2n): reproduction (a, i, m), nm monomials per particle and tangent direction
    (5 where some corrected particle has quadratic weights, else 2), then integration (b, k)
    from ``base``."""

    def __init__(self, need, nb: NeighbourList, X, frames, areas, h, scale, quadratic=None):
        n = len(X)
        quad = np.zeros(n, bool) if quadratic is None else np.ascontiguousarray(quadratic, bool)
        self.nm = 5 if quad[need].any() else 2
        self.base = 2 * self.nm * n
        # compact row numbers as int32 where they fit (as scipy then stores C's indices)
        ix = INDEX if self.base + 2 * n < np.iinfo(INDEX).max else np.int64
        self._args = (np.ascontiguousarray(need, np.int64), nb.ptr, nb.idx,
                      np.ascontiguousarray(X, float), np.ascontiguousarray(frames, float),
                      np.ascontiguousarray(areas, float), np.ascontiguousarray(h, float),
                      np.ascontiguousarray(scale, float), quad, self.nm, self.base)
        self._counts = (nb.ptr[need + 1] - nb.ptr[need]).astype(np.int64)  # pairs of each
        self.columns = 2 * int(self._counts.sum())
        # entries of each column of a particle's pairs: nm or 2 reproduction rows, 3 integration
        self._entries = np.where(quad[need], self.nm, 2) + 3
        self._none = np.empty(0)
        self._no_index = np.empty(0, ix)
        self._no_G = np.empty((0, 2))
        self.compact = self._no_index  # (ROWS reads no compact numbers)
        mark = np.zeros(self.base + 2 * n)
        self._pass(CONSTRAINT_ROWS, self._none, mark)
        self.used = np.flatnonzero(mark)  # the rows that occur
        del mark
        self.compact = np.zeros(self.base + 2 * n, ix)
        self.compact[self.used] = np.arange(len(self.used))

    def _pass(self, mode, v, out, indices=None, G=None):
        constraint_pass(mode, *self._args, self.compact, v, out,
                        self._no_index if indices is None else indices,
                        self._no_G if G is None else G)

    def weights(self) -> np.ndarray:
        """(columns,) the metric W of the smallest change, W_ab A_b for both columns of a pair."""
        out = np.empty(self.columns)
        self._pass(CONSTRAINT_WEIGHTS, self._none, out)
        return out

    def matrix(self) -> sp.csc_matrix:
        """C assembled (CSC, rows compact; written into its own arrays, no coordinate form)."""
        jx = self.compact.dtype
        indptr = np.zeros(self.columns + 1, np.int64)
        np.cumsum(np.repeat(self._entries, 2 * self._counts), out=indptr[1:])
        nnz = int(indptr[-1])
        if nnz < np.iinfo(jx).max:
            indptr = indptr.astype(jx)
        data, indices = np.empty(nnz), np.empty(nnz, jx)
        self._pass(CONSTRAINT_ASSEMBLE, self._none, data, indices)
        return sp.csc_matrix((data, indices, indptr), shape=(len(self.used), self.columns),
                             copy=False)

    def diagonal(self) -> np.ndarray:
        """diag(C W C^T)."""
        out = np.empty(len(self.used))
        self._pass(CONSTRAINT_DIAGONAL, self._none, out)
        return out

    def product(self, v) -> np.ndarray:
        """C W C^T v."""
        out = np.empty(len(self.used))
        self._pass(CONSTRAINT_PRODUCT, np.ascontiguousarray(v, float), out)
        return out

    def add_change(self, G, lam) -> None:
        """G += W C^T lam on the active pairs' weights (G: (npairs, 2), C-contiguous)."""
        self._pass(CONSTRAINT_UPDATE, np.ascontiguousarray(lam, float), self._none, G=G)


def _solve_matrix_free(product, diag, target):
    """lam with S lam = target, S = C diag(w) C^T given by its product and its diagonal, by
    conjugate gradients with the diagonal as the preconditioner: neither S nor factors are
    formed, nor C (:class:`_ConstraintOperator`), so the set-up holds a few vectors of the
    rows' length. The system is singular and consistent on flat sets (6 dependent rows); what
    the iterates gain in the null space of S (that of C^T, as w > 0) does not reach
    dG = w C^T lam. On nearly flat curved sets it is slightly inconsistent and the iterations
    diverge after a while. None (the caller then factorises S) if they do not reach a relative
    residual of 1e-13 within MATRIX_FREE_ITERATIONS, stall or diverge (MATRIX_FREE_CHECK,
    MATRIX_FREE_STALL), or if the true residual of the result exceeds 1e-11."""
    m = len(target)
    op = spla.LinearOperator((m, m), matvec=product, dtype=float)
    norm_b = float(np.linalg.norm(target))
    watch = {"it": 0, "best": np.inf, "at": 0}

    def check(lam):  # the true residual, every MATRIX_FREE_CHECK iterations
        watch["it"] += 1
        if watch["it"] % MATRIX_FREE_CHECK:
            return
        r = float(np.linalg.norm(op.matvec(lam) - target))
        if r < watch["best"]:
            watch["best"], watch["at"] = r, watch["it"]
        elif r > 10.0 * watch["best"] or watch["it"] - watch["at"] > MATRIX_FREE_STALL:
            raise _NoConvergence

    try:
        lam, info = spla.cg(op, target, rtol=1e-13, atol=0.0, maxiter=MATRIX_FREE_ITERATIONS,
                            M=sp.diags(1.0 / np.where(diag > 0, diag, 1.0)), callback=check)
    except _NoConvergence:
        return None
    if info != 0 or np.linalg.norm(op.matvec(lam) - target) > 1e-11 * norm_b:
        return None
    return lam


class _NoConvergence(Exception):
    """Conjugate gradients that stall or diverge (:func:`_solve_matrix_free`)."""


def _weighted_gram(C, w, blocks: int = GRAM_BLOCKS):
    """S = C diag(w) C^T (CSC), by blocks of columns S[:, J] = C (C[J] diag(w))^T: the sparse
    product's work arrays are of one block's size and neither C diag(w) nor a CSR copy of C^T
    is formed (plate 250 x 100: peak 1.71 -> 1.4 kB per particle while S is formed)."""
    m = C.shape[0]
    cuts = np.linspace(0, m, min(blocks, max(m, 1)) + 1).astype(np.int64)
    W = sp.diags(w)
    parts = []
    for j0, j1 in zip(cuts[:-1], cuts[1:]):
        parts.append((C @ (C[j0:j1] @ W).T).tocsc())
    S = sp.hstack(parts, format="csc")
    del parts
    S.sort_indices()
    return S


def _solve_by_components(S, target, eps):
    """lam with (S - eps I) lam = target, S symmetric positive (semi)definite held as
    S + eps I, solved one connected component of S's graph at a time: a flat particle set's
    two tangent directions never meet in the constraints (S is block diagonal, plate 250 x 100:
    two blocks of 11 504 rows), so only one block's factors are held at a time (peak memory).

    Per block: minimum degree on S + S^T and diagonal pivots (about 3x less fill than
    spsolve's COLAMD here: 0.12 s and 0.9 kB per particle instead of 0.41 s and 3.9 kB on a
    250 x 100 plate), then one step of iterative refinement against S without eps: the
    regularisation alone left the integration constraint at |R - B| = 5.6e-10 spacings
    (plate 250 x 100; 3.6e-9 at 500 x 500), above the tolerance; after it 2.5e-13 (more steps
    do not lower it)."""
    from scipy.sparse.csgraph import connected_components

    count, labels = connected_components(S, directed=False)
    if count > MAX_COMPONENTS:  # each block costs a pass over S: many small ones, one LU
        count, labels = 1, np.zeros(len(target), dtype=np.int32)
    lam = np.zeros(len(target))
    for c in range(count):
        rows = np.flatnonzero(labels == c)
        block = S[rows][:, rows].tocsc() if count > 1 else S
        lu = spla.splu(block, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                       options=dict(SymmetricMode=True))
        del block
        part = lu.solve(target[rows])
        lam[rows] = part
        # the residual of the block, from S itself (the blocks do not couple)
        part += lu.solve(target[rows] - (S @ lam - eps * lam)[rows])
        lam[rows] = part
        del lu
    return lam


def reference_gradients(X, N, G, nb: NeighbourList):
    """(grad X, grad N, sum_b G_ab): A_alpha (n, 3, 2), D_alpha (n, 3, 2) and (n, 2), block by
    block of pairs (Eq. 4: grad f_a = sum_b (f_b - f_a) G_ab)."""
    n = len(X)
    grad_X = np.zeros((n, 3, 2))
    grad_N = np.zeros((n, 3, 2))
    gsum = np.zeros((n, 2))
    for pairs, a, b in nb.blocks():
        Gp = G[pairs]
        np.add.at(grad_X, a, (X[b] - X[a])[:, :, None] * Gp[:, None, :])
        np.add.at(grad_N, a, (N[b] - N[a])[:, :, None] * Gp[:, None, :])
        np.add.at(gsum, a, Gp)
    return grad_X, grad_N, gsum


def _check_coincident(X, source):
    """Two particles at the same place are an error (duplicate mesh nodes, a slit)."""
    from scipy.spatial import cKDTree
    scale = float(np.ptp(X, axis=0).max()) or 1.0
    pairs = cKDTree(X).query_pairs(1e-9 * scale, output_type="ndarray")
    if len(pairs):
        i, j = (int(v) for v in pairs[0])
        raise ModelError(
            f"{source}: particles {i} and {j} coincide at ({X[i, 0]:.6g}, {X[i, 1]:.6g}, "
            f"{X[i, 2]:.6g}) ({len(pairs)} coincident pair(s)); merge duplicate nodes (slits "
            f"and other coincident faces need connectivity-aware neighbours, not supported)")


def _check_correction(eig, positions, nb, source):
    bad = np.flatnonzero(eig < MIN_CORRECTION_EIGENVALUE)
    if len(bad):
        p = int(bad[0])
        raise ModelError(
            f"{source}: particle {p} at ({positions[p, 0]:.6g}, {positions[p, 1]:.6g}, "
            f"{positions[p, 2]:.6g}) has {int(nb.counts[p])} neighbours and a singular or "
            f"ill-conditioned gradient correction matrix (smallest eigenvalue {eig[p]:.3g}, "
            f"needs >= {MIN_CORRECTION_EIGENVALUE}); {len(bad)} particle(s) affected. "
            f"Increase h_factor or refine the particle set so that each particle has "
            f"neighbours in two directions of its tangent plane.")


def _with_quadratic_weights(X, frames, areas, h, nb: NeighbourList, G_linear):
    """The quadratic-consistent weights where a particle's neighbourhood supports them, the
    linear (Eq. 4-5) ones elsewhere: a corner of a coarse strip can have too few neighbours for
    the five monomials (normalised smallest eigenvalue of M below MIN_CORRECTION_EIGENVALUE)
    and falls back to first order. Returns (G, quadratic mask per particle)."""
    G2, eig2 = quadratic_gradient_weights(X, frames, areas, h, nb)
    quadratic = eig2 >= MIN_CORRECTION_EIGENVALUE
    G = np.where(quadratic[nb.owner][:, None], G2, G_linear)
    return G, quadratic


def _gradient_weights(X, frames, areas, h, nb: NeighbourList, gradient_order: int, source):
    """(G, quadratic): the Eq. (4)-(5) weights (checked, :func:`_check_correction`), or with
    gradient_order = 2 the quadratic-consistent ones where a particle's neighbourhood supports
    them (:func:`_with_quadratic_weights`), and the mask of the particles that have those."""
    G, eig = corrected_gradient_weights(X, frames, areas, h, nb)
    _check_correction(eig, X, nb, source)
    del eig
    if gradient_order == 2:
        return _with_quadratic_weights(X, frames, areas, h, nb, G)
    return G, np.zeros(len(X), bool)


def _symmetric_components(T: np.ndarray) -> np.ndarray:
    """(n, 3) components 11, 22, 12 of symmetric (n, 2, 2) tensors (the kernels read no more)."""
    return np.ascontiguousarray(np.stack([T[:, 0, 0], T[:, 1, 1], T[:, 0, 1]], axis=1))


def model_from_arrays(positions, normals, areas, thickness, material: ElasticMaterial, *,
                      tangents=None, spacing=None, h_factor: float = DEFAULT_H_FACTOR,
                      cells=None, sets=None, source: str = "model",
                      gradient_order: int = DEFAULT_GRADIENT_ORDER,
                      integration_correction: bool = True,
                      hourglass_normal: str = "auto") -> Model:
    """Build a model from plain arrays: any particle set on a mid-surface.

    positions (n, 3), normals (n, 3), areas (n,), thickness scalar or (n,). ``spacing``
    defaults to sqrt(area) of each particle; h = h_factor * spacing. With cells (the surface
    connectivity, whose boundary edges give the boundary term) and integration_correction,
    the gradient weights are made to satisfy the integration constraint
    (:func:`integration_consistent_weights`); without cells they stay the Eq. (4)-(5) weights.
    hourglass_normal: "membrane", "bending" or "director", the hourglass penalty across the
    surface (:attr:`Model.hourglass_normal`); "auto" (default): "director" with
    gradient_order = 2, "membrane" with first-order gradients (README, hourglass control).
    """
    if hourglass_normal not in HOURGLASS_NORMAL:
        raise ModelError(f"{source}: hourglass_normal must be one of {HOURGLASS_NORMAL}, got "
                         f"{hourglass_normal!r}")
    X = np.ascontiguousarray(positions, dtype=np.float64)
    n = len(X)
    if X.ndim != 2 or X.shape[1] != 3 or n < 3:
        raise ModelError(f"{source}: positions must be an (n, 3) array with n >= 3")
    areas = np.ascontiguousarray(areas, dtype=np.float64)
    if areas.shape != (n,) or np.any(~(areas > 0)):
        bad = int(np.flatnonzero(~(areas > 0))[0]) if areas.shape == (n,) else 0
        raise ModelError(f"{source}: every particle needs a positive area (particle {bad})")
    t = np.ascontiguousarray(np.broadcast_to(np.asarray(thickness, float), (n,)))
    if np.any(~(t > 0)):
        raise ModelError(f"{source}: thickness must be > 0")
    _check_coincident(X, source)
    frames = local_frames(np.asarray(normals, float), tangents)
    Nrm = np.ascontiguousarray(frames[:, 2])
    # rows t1, t2 only (all the set-up reads; the normals are Nrm): 24 B per particle less
    frames = np.ascontiguousarray(frames[:, :2])
    if spacing is None:
        spacing = np.sqrt(areas)
    spacing = np.ascontiguousarray(np.broadcast_to(np.asarray(spacing, float), (n,)))
    h = h_factor * spacing
    nb = find_neighbours(X, h, reverse=False)  # rev added below, after the correction's peak
    if gradient_order not in (1, 2):
        raise ModelError(f"{source}: gradient_order must be 1 or 2, got {gradient_order}")
    if hourglass_normal == "auto":
        hourglass_normal = "director" if gradient_order == 2 else "membrane"

    def weights(frames=frames):
        return _gradient_weights(X, frames, areas, h, nb, gradient_order, source)
    G, quadratic = weights()
    grad_X, grad_N, gsum = reference_gradients(X, Nrm, G, nb)
    if integration_correction and cells and _nearly_flat(h, grad_N):
        # the gradients are formed again from the corrected weights, and the weights are formed
        # again (the same numbers) after the correction's factorisation, so that neither is
        # held next to its factors: plate 250 x 100 peak 2.10 -> 1.80 kB per particle, for
        # one more weight set-up (the model's set-up 0.72 -> 1.02 s at 250 x 100, 7.9 -> 10.1 s
        # at 500 x 500, one run each on a shared machine)
        del grad_X, grad_N, gsum, G
        G, _ = integration_consistent_weights(X, frames, areas, spacing, h, nb,
                                              lambda form=weights: form()[0],
                                              boundary_vectors(X, Nrm, cells), quadratic)
        release_freed_memory()  # the factorisation's freed heap, before what follows allocates
        grad_X, grad_N, gsum = reference_gradients(X, Nrm, G, nb)
    nb = nb.with_reverse()  # 4 B per pair that the weights' set-up above did not hold
    if n >= PARALLEL_FROM and len(nb.chunks) - 1 < POOR_ORDER_CHUNKS:
        warnings.warn(f"{source}: the particle order is not banded (neighbours up to "
                      f"{int(np.max(np.abs(nb.idx - nb.owner)))} indices apart in {n}): the "
                      "time loop's force pass runs on one thread and the neighbour passes "
                      "lose cache locality; number the particles along the surface (the mesh "
                      "reader does: reverse Cuthill-McKee)", stacklevel=2)
    W = np.empty(len(nb.idx))
    for pairs, a, b in nb.blocks():
        W[pairs] = cubic_spline_array(np.linalg.norm(X[b] - X[a], axis=1), 0.5 * (h[a] + h[b]))
    J = np.einsum("nik,nkj->nij", frames[:, :2, :], grad_X)  # J = [t1 t2]^T [A1 A2]
    if np.any(np.abs(np.linalg.det(J)) < 1e-6):
        p = int(np.argmin(np.abs(np.linalg.det(J))))
        raise ModelError(f"{source}: degenerate reference tangent basis at particle {p}")
    K = np.linalg.inv(J)
    metric = _symmetric_components(np.einsum("nka,nkb->nab", grad_X, grad_X))
    AD = np.einsum("nka,nkb->nab", grad_X, grad_N)
    curv = _symmetric_components(0.5 * (AD + np.transpose(AD, (0, 2, 1))))
    shear = np.einsum("nka,nk->na", grad_X, Nrm)
    basis_inv = np.linalg.inv(np.concatenate([grad_X, Nrm[:, :, None]], axis=2))  # [A1 A2 N]^-1
    model = Model(X, Nrm, np.ascontiguousarray(frames[:, 0]), areas, t, material, h, spacing,
                  nb, G, gsum, K, metric, curv, shear, basis_inv, W, cells or [],
                  dict(sets or {}), hourglass_normal)
    # the set-up's temporaries freed, their heap handed back: what is allocated next (the
    # solver's arrays, the time-step estimate) does not land beside freed but resident memory
    # (plate 25 000: 1.32 -> 0.95 kB per particle resident after the model, for 0.92 held)
    del grad_X, grad_N, gsum, J, K, metric, AD, curv, shear, basis_inv, W, G, frames, weights
    release_freed_memory()
    return model


def model_from_geometry(geometry: SurfaceGeometry, thickness, material: ElasticMaterial, *,
                        h_factor: float = DEFAULT_H_FACTOR, source: str = "model",
                        gradient_order: int = DEFAULT_GRADIENT_ORDER,
                        integration_correction: bool = True,
                        hourglass_normal: str = "auto") -> Model:
    """Build a model from a generator's or a mesh's :class:`SurfaceGeometry`."""
    return model_from_arrays(geometry.positions, geometry.normals, geometry.areas, thickness,
                             material, tangents=geometry.tangents, spacing=geometry.spacing,
                             h_factor=h_factor, cells=geometry.cells, sets=geometry.sets,
                             source=source, gradient_order=gradient_order,
                             integration_correction=integration_correction,
                             hourglass_normal=hourglass_normal)
