"""Static equilibrium paths: Newton-Raphson under load or displacement control, and arc-length
continuation (Riks 1979; Crisfield 1981, cylindrical constraint) with automatic step control,
cut-back on divergence, limit- and bifurcation-point detection and branch switching.

Same discretisation as the explicit solver: the residual is -dPi/dq plus the external loads,
the tangent the exact Hessian of :mod:`sphshell.tangent`. K_FF is factorised in band storage
(reverse Cuthill-McKee order; LAPACK's Cholesky, or its band LU where K_FF is not positive
definite) where that storage is at most BAND_STORAGE_RATIO times K_FF's entries, otherwise by
the sparse LU of SuperLU in minimum-degree order. The load proportionality factor
lambda (LPF) scales every load and every prescribed displacement of the case at once (their
amplitudes are ignored: a static analysis follows lambda, not time), so that

    g(u, lambda) = f_int(u_F, u_P = lambda u_hat_P) + lambda f_hat_F = 0       on the free DOFs F,
    dg/du_F = -K_FF,   dg/dlambda = f_hat_F - K_FP u_hat_P =: q.

Arc-length constraint on the whole displacement increment (free and prescribed DOFs, rotations
weighted by a length L_c so that the norm is homogeneous): |du_F|^2 + dlambda^2 |u_hat_P|^2
+ psi^2 dlambda^2 |f_hat|^2 / k_ref^2 = ds^2 (psi = 1 only matters for force-driven cases).
The root of Crisfield's quadratic is the one that keeps the path going forward. Modified
Newton's corrections are Anderson-accelerated (Anderson 1965; Walker & Ni 2011).

Step control. The arc length of the next increment follows the iteration count of the last
one (ds sqrt(target / iterations), at most max_arc_factor ds0) and, so that peaks and knees of
the response y(s) the user asked for (the load of a limit-load request, else lambda) are
sampled densely enough to be read off the history, the curvature of y along the path: where
the chord slope y' and the second divided difference y'' of the last three converged states
put an extremum of y less than two steps ahead, the step is bounded by
|y''| ds^2 / 8 <= response_tolerance |y| (the error of the sampled extremum), with ds0/8 as
the floor. Without it a limit load is only as good as the nearest increment (the 9 x 93
arch: samples 9.6 mm apart around the peak, 0.45 % below it).

Critical points. A limit point is where lambda passes a maximum along the path; a bifurcation
point is where the lowest eigenvalue of K_FF changes sign while lambda keeps increasing. Its
sign comes with the factorisation of every converged state's tangent, which the next predictor
needs anyway: a Cholesky factorisation exists only for a positive definite K_FF, and the pivots
of an LU without row interchanges have the signs of the eigenvalues (Sylvester's law of
inertia). Its value (eigsh, shift-invert about 0) is computed only where it may be negative,
and then also for the start of that increment. When the (linearly interpolated) crossing lies in the first three
quarters of an arc-length increment, the increment is undone and retried with the arc length
cut so that the crossing falls at 7/8 of it (at most three times per crossing), so that a
long step cannot jump across a knee onto the unstable side of a path (the imperfect column's
first step of 1.2 mm did: 68 kN) and a bifurcation is located within the last eighth of a step;
the branch switch is scaled to the step length before the cuts. At a bifurcation the path is
continued on the secondary branch by adding the critical mode, scaled to that arc length, to
the state (branch switching).
"""

from __future__ import annotations

import contextlib
import math
import sys
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.linalg import lapack
from scipy.sparse.csgraph import reverse_cuthill_mckee
from threadpoolctl import ThreadpoolController

from .boundary import BoundaryArrays, compile_boundary
from .buckling import _gram_schmidt, reference_state
from .explicit import Energies, Mechanics, State, Workspace, default_threads, internal_forces
from .model import Model
from .tangent import (apply_increment, band_gather_map, generalized_forces_of,
                      lower_to_general_band, rotation_axes, scatter_entries, tangent_and_forces)


@dataclass
class StaticSettings:
    """Controls of a static analysis (lambda is the load proportionality factor)."""

    lpf_max: float = 1.0  # stop when lambda reaches this (e.g. 1: the full prescribed motion)
    method: str = "arc_length"  # "arc_length" or "newton" (load/displacement control)
    initial_increment: float = 0.02  # first increment of lambda
    max_increments: int = 400
    max_iterations: int = 12  # tangent factorisations per increment
    target_iterations: int = 5  # iterations per increment the step control aims at (full
    #                             Newton)
    target_iterations_modified: int = 15  # the same for modified Newton. (With Anderson
    #                             acceleration, 21 took 10-14 % less time on the 13 x 139 arch,
    #                             the hinged roof and the column, but its longer steps took the
    #                             81 x 5 strip rolled up by arc length off the circle: 1.9 % of L)
    newton: str = "modified"  # "modified": keep the factorised tangent while the residual
    #                           falls fast enough (refactor_ratio), "full": refactor every iteration
    refactor_ratio: float = 0.5  # modified Newton: refactor when |g_k| > ratio |g_k-1| (with
    #                              acceleration: on two iterations in a row)
    acceleration: int = 4  # modified Newton: Anderson acceleration of the corrections with
    #                        this many past iterates (0: plain modified Newton)
    force_tolerance: float = 1e-6  # |g| <= tol * max(|f_int|, |f_hat|) (or its roundoff floor)
    displacement_tolerance: float = 1e-8  # |du| <= tol * |Delta u|
    min_arc_fraction: float = 1e-4  # smallest ds relative to the first one before giving up
    max_arc_factor: float = 8.0  # largest ds relative to the first one
    hourglass: float = 0.05
    detect_bifurcation: bool = True
    branch_switch: bool = True
    stop: object = None  # callable(solver) -> bool, e.g. a displacement reached
    response: object = None  # callable(solver) -> float whose curve the steps resolve
    #                          (default: lambda), e.g. the load of a limit-load request
    response_tolerance: float = 1e-3  # step control near an extremum of y: |y''| ds^2 / 8 <=
    #                                    tol |y|, the error of the sampled extremum (0: off)


@dataclass
class CriticalPoint:
    kind: str  # "limit" or "bifurcation"
    lpf: float
    increment: int
    eigenvalue_before: float = float("nan")
    eigenvalue_after: float = float("nan")


@dataclass
class StaticResult:
    lpf: list = field(default_factory=list)
    iterations: list = field(default_factory=list)
    lowest_eigenvalue: list = field(default_factory=list)  # inf: positive definite (its
    #                                                          value was not needed)
    critical_points: list = field(default_factory=list)
    converged: bool = True
    message: str = ""


@dataclass
class PathState:
    """What the path-following loop carries from one converged increment to the next: the
    solver's state and the loop's step control, branch and critical-point bookkeeping. Saved
    after every converged increment (StaticSolver.run's ``checkpoint``), it resumes the run
    where it stopped (``resume``), with the same increments as an uninterrupted run."""
    x: np.ndarray
    d: np.ndarray
    R: np.ndarray
    u_total: np.ndarray
    work: float
    lpf: float
    step_count: int
    attempt: int  # loop passes so far (increments, retries and cut-backs)
    ds: float
    ds0: float
    prev_du: np.ndarray
    prev_dl: float
    eig_prev: float
    curve: list
    lpf_hist: list
    switched: bool
    just_switched: bool
    ds_uncut: float
    result: StaticResult

    def arrays(self) -> dict:
        return {"x": self.x, "d": self.d, "R": self.R, "u_total": self.u_total,
                "prev_du": self.prev_du}

    def scalars(self) -> dict:
        """JSON-able copies (the loop goes on appending to its result's lists)."""
        r = self.result
        return {"work": self.work, "lpf": self.lpf, "step_count": self.step_count,
                "attempt": self.attempt, "ds": self.ds, "ds0": self.ds0,
                "prev_dl": self.prev_dl, "eig_prev": self.eig_prev,
                "curve": [list(c) for c in self.curve], "lpf_hist": self.lpf_hist,
                "switched": self.switched, "just_switched": self.just_switched,
                "ds_uncut": self.ds_uncut,
                "result": {"lpf": list(r.lpf), "iterations": list(r.iterations),
                           "lowest_eigenvalue": list(r.lowest_eigenvalue),
                           "critical_points": [dict(vars(c)) for c in r.critical_points]}}

    @classmethod
    def from_saved(cls, arrays: dict, scalars: dict) -> "PathState":
        r = scalars["result"]
        result = StaticResult(list(r["lpf"]), list(r["iterations"]),
                              list(r["lowest_eigenvalue"]),
                              [CriticalPoint(**c) for c in r["critical_points"]])
        return cls(np.array(arrays["x"]), np.array(arrays["d"]), np.array(arrays["R"]),
                   np.array(arrays["u_total"]), float(scalars["work"]), float(scalars["lpf"]),
                   int(scalars["step_count"]), int(scalars["attempt"]), float(scalars["ds"]),
                   float(scalars["ds0"]), np.array(arrays["prev_du"]), float(scalars["prev_dl"]),
                   float(scalars["eig_prev"]), [tuple(c) for c in scalars["curve"]],
                   list(scalars["lpf_hist"]), bool(scalars["switched"]),
                   bool(scalars["just_switched"]), float(scalars["ds_uncut"]), result)


MIN_TURN_COSINE = 0.5  # arc length: a converged increment more than 60 degrees off the predictor
LIMIT_MODE_COSINE = 0.5  # a critical mode within 60 degrees of K^-1 q: a limit point
# is rejected (the step is cut)


class UnderSupportedError(ValueError):
    """The supports leave a rigid-body (zero-stiffness) mode: a static solution is not unique."""


DOF_NAMES = ("ux", "uy", "uz", "r1", "r2")


def check_supported(K_ff: sp.spmatrix, free: np.ndarray, n: int, factorize_shifted=None):
    """Raise UnderSupportedError naming the DOFs of a zero-stiffness mode of K_FF, if any.

    ``factorize_shifted(sigma)`` returns factors of K_FF - sigma I (anything with a ``solve``);
    by default the sparse LU (SuperLU) of :func:`factorize`. Returns those factors (the LU's
    column ordering is the fill-reducing ordering for the pattern of K_FF, see
    :func:`fill_reducing_order`), or None where the factorisation failed."""
    diag = float(np.max(np.abs(K_ff.diagonal()))) or 1.0
    sigma = -1e-6 * diag
    K = K_ff  # (eigsh with OPinv applies only OPinv: K's format does not matter)
    if factorize_shifted is None:
        def factorize_shifted(sigma):
            K = K_ff.tocsc()
            shifted = K.copy()  # K - sigma I with the pattern of K, stored zeros included (a
            shifted.setdiag(K.diagonal() - sigma)  # sparse difference would drop them, and
            return factorize(shifted)  # the ordering too)
    try:
        # shift-invert with these factors (minimum degree on K + K^T: eigsh's own splu with
        # the default ordering took 3x longer, 9.8 s on a 41 x 49 roof)
        lu = factorize_shifted(sigma)
    except (RuntimeError, np.linalg.LinAlgError):
        return None
    try:
        OPinv = spla.LinearOperator(K.shape, matvec=lu.solve, dtype=float)
        vals, vecs = spla.eigsh(K, k=1, sigma=sigma, which="LM", OPinv=OPinv)
    except (RuntimeError, spla.ArpackNoConvergence):
        return lu
    if vals[0] > 1e-9 * diag:
        return lu
    full = np.zeros(5 * n)
    full[free] = vecs[:, 0]
    share = (full.reshape(n, 5) ** 2).sum(axis=0)
    names = [DOF_NAMES[i] for i in np.argsort(share)[::-1] if share[i] > 0.05 * share.sum()]
    parts = np.flatnonzero(np.abs(full.reshape(n, 5)).max(axis=1) > 0.1 * np.abs(full).max())
    raise UnderSupportedError(
        f"under-supported for a static analysis: a rigid-body (zero-stiffness) mode moves "
        f"{', '.join(names)} of {len(parts)} particle(s) (e.g. particle {int(parts[0])}); "
        f"support those degrees of freedom")


def factorize(K: sp.spmatrix):
    """Sparse LU of a symmetric tangent: minimum-degree ordering on K + K^T and symmetric mode
    (diagonal pivots unless one is below 1e-3 of its column), about twice as fast as the
    general defaults for these matrices."""
    return spla.splu(K.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=1e-3,
                     options=dict(SymmetricMode=True))


def fill_reducing_order(pattern: sp.spmatrix) -> np.ndarray:
    """SuperLU's minimum-degree ordering on A + A^T of a sparsity pattern (every stored entry,
    zero or not), as p with A[p][:, p] the reordered matrix: from the LU of a diagonally
    dominant matrix of that pattern, as splu offers no ordering on its own (the static solver
    takes it from the factorisation of its support check instead, when there is one). The
    tangent of the reference state has stored zeros, e.g. its geometric stiffness, that later
    states fill: an ordering of its non-zeros alone doubled the factorisation time of a
    13 x 139 arch."""
    A = sp.csc_matrix((np.ones(pattern.nnz), pattern.indices, pattern.indptr),
                      shape=pattern.shape)
    A = A + sp.diags(np.asarray(abs(A).sum(axis=0)).ravel() + 1.0, format="csc")
    lu = factorize(A)
    return np.argsort(lu.perm_c)


class OrderedFactors:
    """Sparse LU of K_FF in a fill-reducing ordering fixed for the model (the tangent's pattern
    does not change along a path), so that the ordering is computed once, not at every
    factorisation: K_FF[p][:, p] = L U. Solves and eigenpairs are returned in the original
    ordering. (Arch 5 x 47: 11 ms against 23 ms per factorisation, the same fill.)"""

    def __init__(self, K_ordered: sp.csc_matrix, order: np.ndarray):
        self.K, self.order = K_ordered, order
        self.lu = spla.splu(K_ordered, permc_spec="NATURAL", diag_pivot_thresh=1e-3,
                            options=dict(SymmetricMode=True))

    def solve(self, b: np.ndarray) -> np.ndarray:
        x = np.empty_like(b)
        x[self.order] = self.lu.solve(b[self.order])
        return x

    @property
    def positive_definite(self) -> bool | None:
        """Whether K_FF is positive definite, from the inertia of its factors, or None where
        they do not tell: without row interchanges the LU of a symmetric matrix is L D L^T
        (U = D L^T), whose pivots D have the signs of its eigenvalues (Sylvester's law of
        inertia; Golub & Van Loan, Matrix Computations, Sec. 8.1.1)."""
        if not np.array_equal(self.lu.perm_r, np.arange(self.K.shape[0])):
            return None
        return bool(np.all(self.lu.U.diagonal() > 0.0))

    def eigenpairs_nearest_zero(self, k: int):
        """The k eigenpairs of K_FF nearest zero (shift-invert about 0 with these factors; a
        Lanczos basis of 4k + 1 vectors, which needs 14 solves where eigsh's default of 20
        needed 22, for the same values)."""
        n = self.K.shape[0]
        OPinv = spla.LinearOperator(self.K.shape, matvec=self.lu.solve, dtype=float)
        vals, vecs = spla.eigsh(self.K, k=k, sigma=0.0, which="LM", OPinv=OPinv,
                                ncv=min(n - 1, 4 * k + 1))
        out = np.empty_like(vecs)
        out[self.order] = vecs
        return vals, out


_BLAS = []  # the process's ThreadpoolController, found once (finding it takes 1.6 ms)


_ONE_BLAS_THREAD = [0]  # depth of nested one_blas_thread contexts


@contextlib.contextmanager
def one_blas_thread():
    """Context in which the BLAS runs on one thread: OpenBLAS's threads spin-wait, and while
    the other core was busy a two-thread band factorisation of the 9 x 93 arch took 2.9 s
    instead of 0.02 s, of the hemisphere's tangent 7-11 s instead of 1.1 s (on a quiet machine:
    0.61 s), measured. Nested contexts cost nothing (setting the limit and restoring it took
    0.15 ms per factorisation or solve, 0.2 s of the 13 x 139 arch's static run): the solver's
    run holds one."""
    if _ONE_BLAS_THREAD[0]:
        yield
        return
    if not _BLAS:
        _BLAS.append(ThreadpoolController())
    with _BLAS[0].limit(limits=1, user_api="blas"):
        _ONE_BLAS_THREAD[0] += 1
        try:
            yield
        finally:
            _ONE_BLAS_THREAD[0] -= 1


class NotPositiveDefinite(np.linalg.LinAlgError):
    """K_FF has an eigenvalue <= 0: no Cholesky factors exist."""


BAND_STORAGE_RATIO = 10.0  # band factors chosen while their storage n (b + 1) is at most
#                            this many times the entries of K_FF


SPECTRAL_MAX_NODES = 50_000  # largest graph whose spectral ordering band_layout tries


def half_bandwidth(A: sp.csr_matrix, order: np.ndarray, rows: np.ndarray | None = None) -> int:
    """Half-bandwidth of the symmetric pattern A in the ordering order (A[order][:, order]);
    rows: the row of each stored entry, if known."""
    if not A.nnz:
        return 0
    position = np.argsort(order).astype(np.int32)  # of each unknown in the new order
    if rows is None:
        rows = np.repeat(np.arange(A.shape[0], dtype=np.int32), np.diff(A.indptr))
    return int(np.max(np.abs(position[rows] - position[A.indices])))


def spectral_order(graph: sp.spmatrix) -> np.ndarray | None:
    """Nodes of a connected graph sorted by its Fiedler vector (the eigenvector of the second
    smallest eigenvalue of the Laplacian D - A), which lays a strip out along its length
    (Barnard, Pothen & Simon 1995, spectral envelope reduction); None where the eigensolver
    fails. Shift-invert just below zero: the Laplacian is singular."""
    A = sp.csr_matrix((np.ones(graph.nnz), graph.indices, graph.indptr), shape=graph.shape)
    A.setdiag(0.0)
    A.eliminate_zeros()
    n = A.shape[0]
    if n < 4:
        return None
    degree = np.asarray(A.sum(axis=1)).ravel()
    L = (sp.diags(degree) - A).tocsc()
    v0 = np.random.default_rng(0).standard_normal(n)  # (ARPACK's own start is random: the
    try:  # order, and so the factors' roundoff and the path's iteration counts, would vary)
        vals, vecs = spla.eigsh(L, k=2, sigma=-1e-3 * max(float(degree.mean()), 1.0),
                                which="LM", v0=v0)
    except (RuntimeError, spla.ArpackNoConvergence):
        return None
    return np.argsort(vecs[:, int(np.argsort(vals)[1])], kind="stable")


def band_layout(pattern: sp.spmatrix, groups: np.ndarray | None = None
                ) -> tuple[np.ndarray, int]:
    """A band-reducing ordering of a symmetric pattern (every stored entry) and the
    half-bandwidth b of the reordered matrix: the narrower of reverse Cuthill-McKee on the
    unknowns and the spectral ordering (:func:`spectral_order`) of the graph of their groups
    (groups[i]: the particle of unknown i; its unknowns stay together). On the 13 x 139 arch's
    K_FF: b = 497 by reverse Cuthill-McKee, 460 spectral (the band Cholesky costs n b^2; the
    arch's own arc order would give 405: the Fiedler vector is flat near the strip's ends,
    where its order mixes neighbouring rows)."""
    A = sp.csr_matrix((np.ones(pattern.nnz), pattern.indices, pattern.indptr),
                      shape=pattern.shape)
    order = reverse_cuthill_mckee(A, symmetric_mode=True)
    rows = np.repeat(np.arange(A.shape[0], dtype=np.int32), np.diff(A.indptr))
    b = half_bandwidth(A, order, rows)
    if groups is not None and A.nnz:
        # (the particles with free unknowns, and the first unknown of each)
        _, first_of, groups = np.unique(groups, return_index=True, return_inverse=True)
        m = int(groups.max()) + 1
        if m <= SPECTRAL_MAX_NODES:
            # the group graph from the entries between the first unknowns of groups (the
            # unknowns of a particle share its couplings; one missed would only widen the band)
            first = np.zeros(A.shape[0], bool)
            first[first_of] = True
            k = np.flatnonzero(first[rows] & first[A.indices])
            G = sp.csr_matrix((np.ones(len(k)), (groups[rows[k]], groups[A.indices[k]])),
                              shape=(m, m))
            nodes = spectral_order(G)
            if nodes is not None:
                rank = np.argsort(nodes)
                spectral = np.lexsort((np.arange(A.shape[0]), rank[groups]))
                b_spectral = half_bandwidth(A, spectral, rows)
                if b_spectral < b:
                    order, b = spectral, b_spectral
    return order, b


def band_is_cheaper(pattern: sp.spmatrix, b: int) -> bool:
    """Whether band factors (half-bandwidth b) are to be preferred to the sparse LU: while
    their storage n (b + 1) is at most BAND_STORAGE_RATIO times the entries of K_FF.

    Measured on one core, band Cholesky (LAPACK's blocked dpbtrf, level-3 BLAS, 28-47
    GFlop/s) against SuperLU in minimum-degree order (level 2, 2.5-11 GFlop/s), per
    factorisation, with the storage ratio:

    ========================  =======  ======  =======  ======
    tangent                   unknowns  ratio   band     LU
    ========================  =======  ======  =======  ======
    arch 9 x 93               4 086     1.1     0.016 s  0.11 s
    arch 13 x 139             8 892     1.4     0.064 s  0.41 s
    hinged roof               2 079     2.3     0.027 s  0.10 s
    hemisphere (large defl.)  11 938    4.5     1.27 s   5.57 s
    Scordelis-Lo 41 x 49      9 840     4.6     0.69 s   2.08 s
    plate 61 x 61             18 300    8.1     3.1 s    8.6 s
    plate 91 x 91             40 950    12.1    16.4 s   40.3 s
    ========================  =======  ======  =======  ======

    The band is faster on all of them, by less as the models grow in two dimensions, where its
    storage grows as n^1.5 (1.5 GB for the 91 x 91 plate); the ratio bounds that."""
    return pattern.shape[0] * (b + 1) <= BAND_STORAGE_RATIO * max(pattern.nnz, 1)


class BandCholesky:
    """K_FF = L L^T in LAPACK band storage (dpbtrf, through scipy.linalg.lapack), in a
    band-reducing ordering fixed for the model (reverse Cuthill-McKee). It exists only for
    positive definite K_FF (a failed factorisation raises NotPositiveDefinite), so it also
    tells that a state is stable without an eigenvalue computation. ``ab`` holds the lower
    band of K_FF[order][:, order] (ab[i - j, j] = K[i, j]) in Fortran order and is overwritten
    by the factor. The BLAS runs on one thread (:func:`one_blas_thread`)."""

    positive_definite = True

    def __init__(self, ab: np.ndarray, order: np.ndarray):
        self.order = order
        with one_blas_thread():
            self.c, info = lapack.dpbtrf(ab, lower=1, overwrite_ab=1)
        if info > 0:
            raise NotPositiveDefinite(f"leading minor {info} of K_FF is not positive")
        if info < 0:
            raise ValueError(f"dpbtrf: illegal argument {-info}")

    def _solve_ordered(self, b: np.ndarray) -> np.ndarray:
        with one_blas_thread():
            x, info = lapack.dpbtrs(self.c, b, lower=1)
        if info != 0:
            raise ValueError(f"dpbtrs: illegal argument {-info}")
        return x

    def solve(self, b: np.ndarray) -> np.ndarray:
        x = np.empty_like(b)
        x[self.order] = self._solve_ordered(b[self.order])
        return x

    def eigenpairs_nearest_zero(self, k: int):
        """As OrderedFactors.eigenpairs_nearest_zero. In ARPACK's shift-invert mode for a
        standard problem (mode 3, sigma given with OPinv) only OPinv = K^-1 is applied (ARPACK
        Users' Guide, Sec. 3.2); K enters eigsh for its shape only."""
        n = self.order.shape[0]
        shape = (n, n)
        OPinv = spla.LinearOperator(shape, matvec=self._solve_ordered, dtype=float)
        vals, vecs = spla.eigsh(spla.LinearOperator(shape, matvec=_not_applied, dtype=float),
                                k=k, sigma=0.0, which="LM", OPinv=OPinv,
                                ncv=min(n - 1, 4 * k + 1))
        out = np.empty_like(vecs)
        out[self.order] = vecs
        return vals, out


class BandLU:
    """K_FF = P L U in LAPACK general band storage (dgbtrf, partial pivoting) in the same
    ordering as BandCholesky, for the states whose K_FF is not positive definite (its band
    Cholesky failed; 4 times its flops, cheaper than a sparse LU on these models). ``ab`` holds
    K[i, j] at ab[2 b + i - j, j] ((3 b + 1) x n, Fortran order), overwritten by the factors."""

    positive_definite = False  # (only formed where the Cholesky factorisation failed)

    def __init__(self, ab: np.ndarray, b: int, order: np.ndarray):
        self.order, self.b = order, b
        with one_blas_thread():
            self.lu, self.piv, info = lapack.dgbtrf(ab, b, b, overwrite_ab=1)
        if info > 0:
            raise RuntimeError(f"K_FF is singular (zero pivot {info})")  # as splu does
        if info < 0:
            raise ValueError(f"dgbtrf: illegal argument {-info}")

    def _solve_ordered(self, b: np.ndarray) -> np.ndarray:
        with one_blas_thread():
            x, info = lapack.dgbtrs(self.lu, self.b, self.b, b, self.piv)
        if info != 0:
            raise ValueError(f"dgbtrs: illegal argument {-info}")
        return x

    solve = BandCholesky.solve
    eigenpairs_nearest_zero = BandCholesky.eigenpairs_nearest_zero


def _not_applied(v):
    raise NotImplementedError("shift-invert with OPinv does not apply K")


class SubmatrixMaps:
    """K_FF (csc) and K_FP (csr) of tangents that share one sparsity pattern, by gathering the
    stored entries of K through index maps built once (no fancy indexing per iteration)."""

    def __init__(self, K: sp.csr_matrix, free: np.ndarray, prescribed: np.ndarray):
        K = K.tocsr()
        self.indptr, self.indices = K.indptr.copy(), K.indices  # (tangents share indices)
        rows = np.repeat(np.arange(K.shape[0], dtype=np.int32), np.diff(K.indptr))
        self._free = free
        self.ff_csr = self._selection(K, rows, free, free)  # (positions in K.data, indices,
        self._ff = None  # indptr, shape); K_FF's csc gather, formed when first needed (LU)
        self.ff_ordered = None
        self.fp = self._selection(K, rows, free, prescribed)
        self._band_pool: list[np.ndarray] = []  # band arrays for reuse (_band_buffer)

    @property
    def ff(self):
        if self._ff is None:
            self._ff = self._gather(self._tag_ff)
        return self._ff

    @property
    def _tag_ff(self) -> sp.csr_matrix:
        """K_FF's pattern (csr) whose entries are 1 + their positions in K.data."""
        m, i, p, shape = self.ff_csr
        return sp.csr_matrix(((m + 1).astype(np.float64), i, p), shape=shape)

    @staticmethod
    def _selection(K, rows, row_mask, col_mask):
        """K[row_mask][:, col_mask] as (positions in K.data, column indices, indptr, shape),
        csr: the stored entries kept, in K's order (the masks keep the order of rows and
        columns); 5x faster than scipy's fancy indexing on the 13 x 139 arch's 3.1 million
        entries."""
        keep = np.flatnonzero(row_mask[rows] & col_mask[K.indices])
        new_row = np.cumsum(row_mask) - 1
        new_col = (np.cumsum(col_mask) - 1).astype(np.int32)
        shape = (int(np.count_nonzero(row_mask)), int(np.count_nonzero(col_mask)))
        indptr = np.zeros(shape[0] + 1, np.int64)
        np.cumsum(np.bincount(new_row[rows[keep]], minlength=shape[0]), out=indptr[1:])
        return keep, new_col[K.indices[keep]], indptr, shape

    @staticmethod
    def _gather(tag_ff):
        ff = tag_ff.tocsc()
        ff.sort_indices()
        return (ff.data.astype(np.int64) - 1, ff.indices, ff.indptr, ff.shape)

    def set_ordering(self, order: np.ndarray):
        """Also gather K_FF in the ordering order (K_FF[order][:, order])."""
        self.order = order
        self.ff_ordered = self._gather(self._tag_ff[order][:, order])

    def set_band(self, order: np.ndarray, b: int):
        """Also gather the lower band of K_FF[order][:, order] (half-bandwidth b) into LAPACK
        band storage: ab[i - j, j] = K[i, j], (b + 1) x n in Fortran order."""
        self.band_order, self.band = order, b
        free = np.flatnonzero(self._free)
        free_index = np.full(self._free.shape[0], -1, np.int64)
        free_index[free] = np.arange(free.shape[0])
        position = np.argsort(order)  # K_FF[order][:, order][i, j] = K_FF[order[i], order[j]]
        # band column p from K's row of the unknown order[p] (K is symmetric to roundoff, 2e-16
        # relative): the reads stream through one stored row, the writes through one band column
        # (in memory order: 1.6x faster than in K's order, 13 x 139 arch)
        nnz = self.ff_csr[0].shape[0]
        source, target = np.empty(nnz, np.int64), np.empty(nnz, np.int64)
        z = band_gather_map(self.indptr, self.indices, free_index, position, free[order], b,
                            source, target)
        self.band_source, self.band_target = source[:z].copy(), target[:z].copy()
        self.band_shape = (b + 1, free.shape[0])

    BAND_POOL = 3  # band arrays kept for reuse (the current factors, the snapshot's, one more)

    def _band_buffer(self) -> np.ndarray:
        """A zeroed band array: one of the pool's that nothing else holds any more (its factors
        were dropped), else a new one. A new 33 MB array (13 x 139 arch) costs its page faults
        at the first write: 16 ms per gather against 11 ms into a reused one (measured)."""
        pool = self._band_pool
        for buf in pool:
            if sys.getrefcount(buf) <= 3:  # the pool's list, this loop and the call's argument
                buf.fill(0.0)
                return buf
        buf = np.zeros(self.band_shape, order="F")
        if len(pool) < self.BAND_POOL:
            pool.append(buf)
        return buf

    def free_free_band(self, K, sigma: float = 0.0) -> np.ndarray:
        """The lower band of K_FF - sigma I (see set_band), in a reused array where one is
        free (the band Cholesky factors overwrite it and keep it)."""
        self._check(K)
        ab = self._band_buffer()
        scatter_entries(K.data, self.band_source, self.band_target, ab.ravel(order="K"))
        if sigma:
            ab[0] -= sigma
        return ab

    @staticmethod
    def general_band(ab: np.ndarray) -> np.ndarray:
        """A symmetric matrix's lower band (ab[i - j, j] = K[i, j], b + 1 rows) in LAPACK's
        general band storage for dgbtrf: K[i, j] at g[2 b + i - j, j], 3 b + 1 rows (the top
        b rows for the fill), Fortran order; the upper band by symmetry, K[i, j] = K[j, i]."""
        b, n = ab.shape[0] - 1, ab.shape[1]
        g = np.zeros((3 * b + 1, n), order="F")
        lower_to_general_band(ab, g)
        return g

    def _check(self, K):
        if K.indices is self.indices and K.indptr.shape == self.indptr.shape:
            return  # the tangents of a model share their index array (tangent._indices_buffer)
        if K.indptr.shape != self.indptr.shape or not np.array_equal(K.indices, self.indices):
            raise ValueError("tangent sparsity pattern changed")

    def free_free_csr(self, K) -> sp.csr_matrix:
        """K_FF in csr (its rows in K's order): enough where a pattern or the transpose of a
        symmetric K_FF will do, without the csc gather."""
        self._check(K)
        m, i, p, shape = self.ff_csr
        return sp.csr_matrix((K.data[m], i, p), shape=shape)

    def free_free(self, K) -> sp.csc_matrix:
        self._check(K)
        m, i, p, shape = self.ff
        return sp.csc_matrix((K.data[m], i, p), shape=shape)

    def free_free_ordered(self, K) -> sp.csc_matrix:
        self._check(K)
        m, i, p, shape = self.ff_ordered
        return sp.csc_matrix((K.data[m], i, p), shape=shape)

    def free_prescribed(self, K) -> sp.csr_matrix:
        self._check(K)
        m, i, p, shape = self.fp
        return sp.csr_matrix((K.data[m], i, p), shape=shape)


def anderson_step(iterates: list, corrections: list, weights: np.ndarray) -> np.ndarray:
    """Anderson-accelerated correction of a fixed-point iteration x_k+1 = x_k + f(x_k)
    (Anderson 1965; Walker & Ni 2011, Eq. 1.2 in the "type II" form): from the last m + 1
    iterates x_j and their corrections f_j = f(x_j), the combination of the differences
    dF = [f_j+1 - f_j] that best cancels f_k in the weighted norm, gamma = argmin
    |W^1/2 (f_k - dF gamma)|, gives the step f_k - (dX + dF) gamma. On a linear problem it is
    GMRES with the fixed point's preconditioner (Walker & Ni 2011, Sec. 2); here the
    preconditioner is the factorised tangent of modified Newton."""
    f = corrections[-1]
    if len(iterates) < 2:
        return f
    dF = np.diff(np.stack(corrections, axis=1), axis=1)
    dX = np.diff(np.stack(iterates, axis=1), axis=1)
    sw = np.sqrt(weights)
    gamma = np.linalg.lstsq(sw[:, None] * dF, sw * f, rcond=None)[0]
    return f - (dX + dF) @ gamma


def response_step(curve, tolerance: float, ds: float) -> float:
    """Largest next arc length that keeps the sampled extremum of y(s) within tolerance |y|.

    From the last three (arc length, y) samples: the chord slope y' and the second divided
    difference y''. Where y heads for an extremum (y' y'' < 0) less than two steps ds ahead
    (|y' / y''| < 2 ds), the distance from the extremum to the nearest sample, at most ds/2,
    costs |y''| ds^2 / 8 of y, so ds <= sqrt(8 tolerance |y| / |y''|). Elsewhere: inf.
    """
    if tolerance <= 0 or len(curve) < 3:
        return math.inf
    (s0, y0), (s1, y1), (s2, y2) = curve[-3:]
    if not (s1 > s0 and s2 > s1):
        return math.inf
    slope = (y2 - y1) / (s2 - s1)
    y2nd = 2.0 * (slope - (y1 - y0) / (s1 - s0)) / (s2 - s0)
    if slope * y2nd >= 0.0 or abs(slope) >= 2.0 * ds * abs(y2nd) or y2 == 0.0:
        return math.inf
    return math.sqrt(8.0 * tolerance * abs(y2) / abs(y2nd))


class StaticSolver:
    """Equilibrium path of a model under the (scaled) loads and prescribed motions of a case.

    Offers the attributes the history requests read (``state``, ``ws.reaction_force``,
    ``model``, ``energies``), so the explicit outputs apply unchanged; ``state.t`` is lambda.
    """

    def __init__(self, model: Model, conditions, settings: StaticSettings):
        self.model = model
        self.settings = settings
        self.boundary: BoundaryArrays = compile_boundary(model, conditions)
        self.mech = Mechanics(model, model.mass, model.rotary_inertia, settings.hourglass, 0.0)
        self.state = State.reference(model)
        self.ws = Workspace.allocate(model.n)
        self.lpf = 0.0
        self.step_count = 0
        n = model.n
        axes = self.axes()
        constrained, value, force = reference_state(model, self.boundary, axes)
        fixed_rot = self._fixed_rotations()
        constrained[:, 3:] |= fixed_rot
        self.constrained = constrained.ravel()
        self.free = ~self.constrained
        self.u_hat = value.ravel()  # prescribed generalised displacement at lambda = 1
        self.f_hat = force.ravel()  # reference external force at lambda = 1
        Lc = float(np.mean(model.spacing))
        self.weight = np.tile([1.0, 1.0, 1.0, Lc * Lc, Lc * Lc], n)
        self.u_total = np.zeros(5 * n)  # accumulated generalised displacement (for the norm)
        self.threads = default_threads(n)
        self._lu = None
        self._ds0 = None  # the first arc length (run): the scale of cut-backs under Newton
        self.tangent_current = False
        if settings.newton not in ("modified", "full"):
            raise ValueError(f"newton must be 'modified' or 'full', got {settings.newton!r}")
        self.prescribed = self.constrained & (self.u_hat != 0.0)  # driven by lambda
        P = self.prescribed  # |u_hat_P|^2 in the weighted norm of the arc length
        self.prescribed_norm2 = float(np.sum(self.weight[P] * self.u_hat[P] ** 2))
        self._refresh()
        # roundoff floor of the residual: the total Lagrangian forces are formed from absolute
        # positions, so they carry an error of about eps |x| K_ii (moments: eps |x| K_rr / L_c);
        # measured 0.3 of it on the pinched hemisphere at 1/10 000 of its load, where
        # force_tolerance * |f| was 10 times below it and Newton could never converge
        diag = np.abs(self.K.diagonal()).reshape(n, 5)
        self.force_floor = (4.0 * np.finfo(float).eps * float(np.max(np.abs(model.positions)))
                            * max(float(diag[:, :3].max()), float(diag[:, 3:].max()) / Lc))
        self._blocks = SubmatrixMaps(self.K, self.free, self.prescribed)
        # tangents are factorised in band storage where that is cheaper (band_is_cheaper; 9 x 93
        # arch: 0.016 s against the sparse LU's 0.11 s), by Cholesky where positive definite
        K_ff = self._blocks.free_free_csr(self.K)  # (a pattern and a shape will do here)
        band_order, b = band_layout(K_ff, np.flatnonzero(self.free) // 5)
        self.use_band = band_is_cheaper(K_ff, b)
        if self.use_band:
            self._blocks.set_band(band_order, b)
            check_supported(K_ff, self.free, n, self._band_factors)
        else:
            K_ff = self._Kff()
            lu = check_supported(K_ff, self.free, n)  # its factorisation's ordering
            self._blocks.set_ordering(fill_reducing_order(K_ff) if lu is None
                                      else np.argsort(lu.perm_c))

    # ------------------------------------------------------------------ state
    def _fixed_rotations(self) -> np.ndarray:
        bc = self.boundary
        fixed = np.zeros((self.model.n, 2), bool)
        fixed[(bc.rot_mode == 2) | (bc.rot_mode == 3)] = True
        for a in np.flatnonzero(bc.rot_mode == 1):
            k = len(self._rot1_basis(a)) - 1
            fixed[a, :min(k, 2)] = True
        return fixed

    def _rot1_basis(self, a):
        bc, st = self.boundary, self.state
        vecs = [st.d[a]]
        for ax, material in bc.fixed_axes(a):
            vecs.append(st.R[a] @ ax if material else ax)
        return _gram_schmidt(vecs)

    def axes(self) -> np.ndarray:
        """Rotation axes per particle: the turned frame, or the fixed axes of partial supports."""
        st = self.state
        axes = rotation_axes(self.model, st.d, st.R)
        for a in np.flatnonzero(self.boundary.rot_mode == 1):
            basis = self._rot1_basis(a)
            if len(basis) >= 2:
                axes[a, 0] = basis[1]
                axes[a, 1] = np.cross(st.d[a], basis[1])
        return axes

    def _refresh(self, tangent: bool = True):
        """Forces and reactions of the current state, and its tangent (unless tangent is
        False: modified Newton iterations keep the factorised tangent of an earlier state)."""
        st = self.state
        self._axes = self.axes()
        if tangent:  # the tangent pass also fills self.ws with the internal forces
            self.K, self.f_int, _ = tangent_and_forces(self.mech, st.x, st.d,
                                                       frames_now=self._axes,
                                                       threads=self.threads, ws=self.ws)
            self._lu = None  # the factorisation belongs to the previous tangent
        else:
            internal_forces(self.mech, st.x, st.d, None, self.ws, threads=self.threads)
            self.f_int = generalized_forces_of(self.ws, self._axes)
        self.tangent_current = tangent
        total = self.f_int + self.lpf * self.f_hat
        r = np.where(self.constrained, -total, 0.0).reshape(-1, 5)
        self.ws.reaction_force[:] = r[:, :3]
        self.ws.reaction_moment[:] = (r[:, 3, None] * self._axes[:, 0]
                                      + r[:, 4, None] * self._axes[:, 1])
        st.t = self.lpf

    def residual(self) -> np.ndarray:
        return (self.f_int + self.lpf * self.f_hat)[self.free]

    @property
    def energies(self) -> Energies:
        internal = float(np.sum(self.ws.energy))
        hourglass = float(np.sum(self.ws.e_hg))
        work = self._work
        return Energies(internal, hourglass, 0.0, work, 0.0, 0.0, 0.0, 0.0)

    _work = 0.0

    def _apply(self, du_free: np.ndarray, dlpf: float, tangent: bool = True):
        dq = np.zeros_like(self.u_hat)
        dq[self.free] = du_free
        dq[self.constrained] = dlpf * self.u_hat[self.constrained]
        st = self.state
        st.x, st.d, st.R = apply_increment(st.x, st.d, st.R, dq, self._axes)
        self.lpf += dlpf
        self.u_total += dq
        self._refresh(tangent)

    def _external(self) -> np.ndarray:
        """Generalised external forces of the current state: loads and support reactions."""
        total = self.f_int + self.lpf * self.f_hat
        return np.where(self.constrained, -total, 0.0) + self.lpf * self.f_hat

    def _add_work(self, ext_start: np.ndarray, u_start: np.ndarray):
        """External work from a converged state to the current one, by the trapezoid rule on
        the generalised displacement between them. Only converged states enter: the predictor
        and corrector states are out of balance, and their reactions are not the path's (a
        rotation-controlled strip's work came out twice its strain energy when they were
        used)."""
        self._work += 0.5 * float((ext_start + self._external()) @ (self.u_total - u_start))

    def snapshot(self):
        st = self.state
        lu = self._lu if self.tangent_current else None  # factors of this state's tangent
        return (st.x.copy(), st.d.copy(), st.R.copy(), self.lpf, self.u_total.copy(), self._work,
                lu)

    def restore(self, snap):
        st = self.state
        st.x, st.d, st.R = snap[0].copy(), snap[1].copy(), snap[2].copy()
        self.lpf, self.u_total, self._work = snap[3], snap[4].copy(), snap[5]
        self._refresh()
        self._lu = snap[6]  # the same state: its factors, if it had them, need not be redone

    # ------------------------------------------------------------------ linear algebra
    def _Kff(self):
        return self._blocks.free_free(self.K)

    def _band_factors(self, sigma: float = 0.0):
        """Band factors of K_FF - sigma I of the current tangent: Cholesky, or where that does
        not exist (not positive definite) the band LU."""
        m = self._blocks
        try:
            return BandCholesky(m.free_free_band(self.K, sigma), m.band_order)
        except NotPositiveDefinite:
            ab = m.general_band(m.free_free_band(self.K, sigma))
            return BandLU(ab, m.band, m.band_order)

    def _factor(self):
        """Factors of K_FF of the current state (computed once per state): band factors where
        the model chose them, else the sparse LU."""
        if self._lu is None:
            if self.use_band:
                self._lu = self._band_factors()
            else:
                self._lu = OrderedFactors(self._blocks.free_free_ordered(self.K),
                                          self._blocks.order)
        return self._lu

    def _load_vector(self):
        q = self.f_hat[self.free].copy()
        P = self.prescribed
        if np.any(P):
            q -= self._blocks.free_prescribed(self.K) @ self.u_hat[P]
        return q

    def stability(self):
        """(lowest eigenvalue, mode) of K_FF, or (inf, None) where its factors show it positive
        definite (a band Cholesky exists, or the LU's pivots are all positive): what the
        path-following loop needs is the sign of the lowest eigenvalue, and its value only where
        it has changed sign (9 x 93 arch: 21 eigenvalue computations, 3.4 s of a 9.4 s run,
        none of them negative). (nan, None) for a singular tangent."""
        try:
            lu = self._factor()
        except RuntimeError:
            return float("nan"), None
        if lu.positive_definite:
            return math.inf, None
        return self._lowest_of(lu)

    def _lowest_of(self, lu):
        """The algebraically lowest of the three eigenvalues of K_FF nearest zero, and its mode
        (shift-invert about 0 with the factors lu). Just past a bifurcation the critical
        eigenvalue is negative while the next one may be closer to zero: the lowest, not the
        nearest, is the one whose mode starts the secondary branch."""
        n = int(np.count_nonzero(self.free))
        if n < 3:
            return float("nan"), None
        k = min(3, n - 2)
        try:
            vals, vecs = lu.eigenpairs_nearest_zero(k)
        except (RuntimeError, spla.ArpackNoConvergence):
            return float("nan"), None
        i = int(np.argmin(vals))
        return float(vals[i]), vecs[:, i]

    def _norm2(self, du_free, dlpf):
        w = self.weight[self.free]
        return float(np.sum(w * du_free ** 2)) + dlpf * dlpf * self.prescribed_norm2

    # ------------------------------------------------------------------ path following
    def run(self, monitor=None, checkpoint=None, resume: PathState | None = None
            ) -> StaticResult:
        """Follow the path to lpf_max. ``monitor(solver)`` sees every converged state;
        ``checkpoint(PathState)`` receives the loop's state after every converged increment;
        ``resume`` continues from such a state (the monitor is not called for it again)."""
        with one_blas_thread():
            return self._run(monitor, checkpoint, resume)

    def _run(self, monitor, checkpoint, resume) -> StaticResult:
        s = self.settings
        response = s.response if s.response is not None else (lambda sv: sv.lpf)
        closing_in = 0  # step cuts towards the current zero crossing of the lowest eigenvalue
        if resume is None:
            res = StaticResult()
            if monitor is not None:
                monitor(self)
            # first arc length from the first load increment along the initial tangent
            lu = self._factor()
            q = self._load_vector()
            du_t = lu.solve(q)
            ds0 = math.sqrt(self._norm2(s.initial_increment * du_t, s.initial_increment))
            ds = self._ds0 = ds0
            prev = (s.initial_increment * du_t, s.initial_increment)
            eig_prev, _ = (self.stability() if s.detect_bifurcation else (float("nan"), None))
            curve = [(0.0, float(response(self)))]  # (arc length, response), smooth stretch
            lpf_hist = [0.0]
            switched = just_switched = False
            ds_uncut = ds
            first = 1
        else:
            self.restore((resume.x, resume.d, resume.R, resume.lpf, resume.u_total, resume.work,
                          None))
            self.step_count = resume.step_count
            res, ds, ds0 = resume.result, resume.ds, resume.ds0
            self._ds0 = ds0
            prev = (resume.prev_du.copy(), resume.prev_dl)
            eig_prev, curve, lpf_hist = resume.eig_prev, list(resume.curve), list(resume.lpf_hist)
            switched, just_switched = resume.switched, resume.just_switched
            ds_uncut = resume.ds_uncut
            first = resume.attempt + 1
        for inc in range(first, s.max_increments + 1):
            try:
                self._factor()  # (the predictor's), so that the snapshot keeps them
            except RuntimeError:
                pass
            snap = self.snapshot()
            ok, iters, step = self._increment(ds, prev)
            if not ok and s.newton == "modified":
                # modified Newton can diverge where full Newton converges (a stale tangent
                # far from the state, e.g. under prescribed rotations): retry the same step
                # with a fresh tangent every iteration before cutting it
                self.restore(snap)
                ok, iters, step = self._increment(ds, prev, modified=False)
            if ok and self.lpf > s.lpf_max + 1e-12:
                # the arc-length corrections carried lambda past its end: land on lpf_max
                # (by Newton at fixed lambda) from the same start instead
                self.restore(snap)
                ok, iters, step = self._increment(ds, prev, land=True)
            if not ok:
                self.restore(snap)
                ds *= 0.5
                if ds < s.min_arc_fraction * ds0:
                    res.converged = False
                    res.message = (f"no convergence at lambda = {self.lpf:.6g} even with the arc "
                                   f"length cut to {ds:.3g}")
                    break
                continue
            eig, mode = self.stability() if s.detect_bifurcation else (float("nan"), None)
            if eig < 0 and math.isinf(eig_prev):
                # the start of the step was positive definite, its eigenvalue not computed:
                # compute it now from the start state's factors, kept by the snapshot
                eig_prev = self._lowest_of(snap[6])[0] if snap[6] is not None else float("nan")
            if (s.method != "newton" and eig_prev > 0 > eig and self.lpf > lpf_hist[-1]
                    and closing_in < 3 and eig_prev / (eig_prev - eig) < 0.75):
                # the lowest eigenvalue crossed zero early in the step (a long step may even
                # land on the unstable side of a knee): go back and retry with the step cut
                # so that the (linearly interpolated) crossing falls at 7/8 of it
                self.restore(snap)
                if closing_in == 0:
                    ds_uncut = ds  # the branch switch is scaled to the step before the cuts
                ds *= max(eig_prev / (eig_prev - eig) / 0.875, 0.05)
                closing_in += 1
                continue
            ds_switch = max(ds, ds_uncut) if closing_in else ds
            closing_in = 0
            prev = step
            res.lpf.append(self.lpf)
            accepted = len(res.lpf)  # converged increments (retries and cut-backs not counted)
            self.step_count = accepted
            arc = math.sqrt(self._norm2(step[0], step[1]))
            # the branch switch is scaled to the step: under Newton, to the increment just
            # taken (its ds only counts cut-backs and grows with easy increments: on the rolled
            # strip it reached 8 ds0 and the switched state was out of reach of Newton)
            if s.method == "newton":
                ds_switch = arc
            curve.append((curve[-1][0] + arc, float(response(self))))
            res.iterations.append(iters)
            res.lowest_eigenvalue.append(eig)
            if (len(lpf_hist) >= 2 and lpf_hist[-1] > lpf_hist[-2] and self.lpf < lpf_hist[-1]
                    and not just_switched):  # (a switch drops lambda to the branch: no limit)
                res.critical_points.append(CriticalPoint("limit", lpf_hist[-1], accepted - 1))
            just_switched = False
            eig_before = eig_prev
            eig_prev = eig
            lpf_hist.append(self.lpf)
            if monitor is not None:
                monitor(self)  # converged states only: before any branch switch
            if (np.sign(eig) != np.sign(eig_before) and eig_before > 0
                    and self.lpf > lpf_hist[-2] and not self._along_the_load(mode)):
                # eigenvalue crosses zero while the load still rises, with a critical mode that
                # does no work on the load: bifurcation (a mode along the load is a limit point
                # being passed: the hinged roof at 41 x 41 was switched back down its own path)
                lam_c = lpf_hist[-2] + (self.lpf - lpf_hist[-2]) * eig_before / (eig_before - eig)
                res.critical_points.append(CriticalPoint("bifurcation", lam_c, accepted,
                                                         eig_before, eig))
                if s.branch_switch and not switched and mode is not None:
                    prev = (self._switch_branch(mode, ds_switch), 0.0)  # go on along the mode
                    switched = just_switched = True
                    curve = [(0.0, float(response(self)))]  # the switch is a jump in y
            if self.lpf >= s.lpf_max - 1e-12 or (s.stop is not None and s.stop(self)):
                break
            target = (s.target_iterations_modified if s.newton == "modified"
                      else s.target_iterations)
            ds = min(ds * math.sqrt(target / max(iters, 1)), s.max_arc_factor * ds0)
            ds = max(min(ds, response_step(curve, s.response_tolerance, ds)), min(ds, ds0 / 8.0))
            if checkpoint is not None:
                st = self.state
                checkpoint(PathState(st.x.copy(), st.d.copy(), st.R.copy(), self.u_total.copy(),
                                     self._work, self.lpf, self.step_count, inc, ds, ds0,
                                     np.array(prev[0], copy=True), float(prev[1]), eig_prev,
                                     list(curve), list(lpf_hist), switched, just_switched,
                                     ds_uncut, res))
        return res

    def _switch_branch(self, mode, ds):
        """Add the critical mode, scaled to the arc length, to the state."""
        w = self.weight[self.free]
        scale = ds / math.sqrt(float(np.sum(w * mode ** 2)))
        ext_start, u_start = self._external(), self.u_total.copy()
        self._apply(scale * mode, 0.0)
        self._add_work(ext_start, u_start)
        return scale * mode

    def _along_the_load(self, mode) -> bool:
        """Whether a critical mode is the path's own tangent direction, K^-1 q (q the load
        vector of lambda), to within 60 degrees in the arc's weighted norm: a limit point being
        passed, not a bifurcation. Near a limit point K^-1 q is dominated by the critical mode
        (amplified by 1 / eigenvalue); at a bifurcation the mode does no work on the load
        (phi . q = 0, the column's sway against its axial load) and K^-1 q has none of it.
        (The cosine of phi with q itself is no test: under a point load it is small for any
        smooth mode.) Seen on the hinged roof at 41 x 41: its limit point was taken for a
        bifurcation, and the branch switch sent the path back down its own branch."""
        if mode is None:
            return False
        try:
            du_t = self._factor().solve(self._load_vector())
        except RuntimeError:
            return False
        w = self.weight[self.free]
        dot = float(np.sum(w * mode * du_t))
        norms = math.sqrt(float(np.sum(w * mode ** 2)) * float(np.sum(w * du_t ** 2)))
        return norms > 0 and abs(dot) > LIMIT_MODE_COSINE * norms

    def _left_the_path(self, Du, Dl, Du_pred, dl_pred) -> bool:
        """Whether a converged arc-length increment (Du, Dl) has left the path its predictor
        (Du_pred, dl_pred) was on, and converged elsewhere:

        * it points more than 60 degrees away from the predictor (weighted norm of the arc), or
        * under prescribed motions only (no loads), the corrections moved lambda by more than
          the whole predicted increment. Seen on a strip rolled up under rotation control:
          lambda went 0.93 -> 1.14 in one long step and ended off the circle, and another run
          turned back; the increment's direction hardly showed it, as lambda drives only the
          few prescribed degrees of freedom. Under loads, lambda has limit points, where the
          predicted increment of lambda vanishes, so the second test is not applied there.
        """
        w, up = self.weight[self.free], self.prescribed_norm2
        dot = float(np.sum(w * Du * Du_pred)) + Dl * dl_pred * up
        norms = math.sqrt(self._norm2(Du, Dl) * self._norm2(Du_pred, dl_pred))
        if norms > 0 and dot / norms < MIN_TURN_COSINE:
            return True
        return up > 0 and not np.any(self.f_hat) and abs(Dl - dl_pred) > abs(dl_pred)

    def _increment(self, ds, prev, modified: bool | None = None, land: bool = False):
        """One converged increment of arc length ds (or of lambda for Newton control; land: of
        lambda up to lpf_max, by Newton at fixed lambda).

        Returns (converged, iterations, (Du, Dlambda)). The predictor uses the factorised tangent
        of the start state; corrections are Newton iterations which, with newton = "modified",
        keep that factorisation while the residual falls by at least refactor_ratio per
        iteration (Crisfield 1981 uses modified Newton-Raphson throughout), its corrections
        Anderson-accelerated (:func:`anderson_step`, depth ``acceleration``). At convergence the
        tangent of the new state is formed (for the eigenvalue check and the next predictor).

        Anderson acceleration, measured on the 13 x 139 arch: plain modified Newton converged
        at 0.6-0.7 per iteration, with lambda's corrections alternating in sign, so that every
        increment formed a second tangent (46 tangents for 19 increments); accelerated, the
        residual falls by about 5 per iteration and 33 tangents serve 23 increments.
        """
        s = self.settings
        if modified is None:
            modified = s.newton == "modified"
        try:
            lu = self._factor()
        except RuntimeError:  # singular tangent (exactly at a critical point): cut back
            return False, 0, prev
        q = self._load_vector()
        du_t = lu.solve(q)
        ext_start, u_start = self._external(), self.u_total.copy()
        fixed_lpf = s.method == "newton" or land
        if land:
            dl = s.lpf_max - self.lpf
        elif fixed_lpf:
            # load / displacement control: the increment of lambda, cut back with the arc
            # length (a cut used to leave it unchanged, so a failed increment was retried as is)
            cut = 1.0 if not self._ds0 or ds <= 0 else min(1.0, ds / self._ds0)
            dl = min(s.initial_increment * cut, s.lpf_max - self.lpf)
        else:
            dl = ds / math.sqrt(self._norm2(du_t, 1.0))
            # keep going forward along the path
            d_sign = 1.0 if (float(np.sum(self.weight[self.free] * du_t * prev[0]))
                             + prev[1] >= 0) else -1.0
            dl *= d_sign
            if self.lpf + dl > s.lpf_max:
                dl = s.lpf_max - self.lpf  # last increment: land on lpf_max by Newton
                fixed_lpf = True
        Du = dl * du_t
        predictor = (Du.copy(), dl)  # the direction the converged increment is checked against
        self._apply(Du, dl, tangent=not modified)
        Dl = dl
        scale_f = max(float(np.max(np.abs(self.f_int))), float(np.max(np.abs(self.f_hat))), 1e-30)
        w = self.weight[self.free]
        up = self.prescribed_norm2
        factorisations = 1 if modified else 0  # full Newton: one per correction
        max_total = s.max_iterations * (5 if modified else 1)
        g_prev = math.inf
        refactor = not modified
        depth = s.acceleration if modified else 0
        slow = 0  # iterations in a row whose residual fell by less than refactor_ratio
        iterates, corrections = [], []  # (Du, Dl) and their corrections, same factors
        for it in range(1, max_total + 1):
            g = self.residual()
            if not np.all(np.isfinite(g)):
                return False, it, prev
            gnorm = float(np.max(np.abs(g))) if g.size else 0.0
            slow = slow + 1 if modified and it > 1 and gnorm > s.refactor_ratio * g_prev else 0
            # (accelerated iterations need not decrease monotonically: one slow one is allowed)
            if slow >= (2 if depth else 1):
                refactor = True
                slow = 0
            g_prev = gnorm
            fresh = False
            if refactor and (it > 1 or not modified):
                if factorisations >= s.max_iterations:
                    return False, it, prev
                if not self.tangent_current:
                    self._refresh(tangent=True)
                try:
                    lu = self._factor()
                except RuntimeError:
                    return False, it, prev
                factorisations += 1
                fresh = True
                iterates, corrections = [], []  # a new fixed-point map
                if not fixed_lpf:
                    du_t = lu.solve(self._load_vector())
                refactor = not modified
            du_g = lu.solve(g)
            if fixed_lpf:
                dlam = 0.0
            else:
                a = float(np.sum(w * du_t ** 2)) + up
                b = 2.0 * float(np.sum(w * (Du + du_g) * du_t)) + 2.0 * Dl * up
                c = float(np.sum(w * (Du + du_g) ** 2)) + Dl * Dl * up - ds * ds
                disc = b * b - 4 * a * c
                if disc < 0:
                    if modified and not fresh and factorisations < s.max_iterations:
                        refactor = True  # the stale tangent misses the arc: form a new one
                        continue
                    return False, it, prev
                roots = [(-b + math.sqrt(disc)) / (2 * a), (-b - math.sqrt(disc)) / (2 * a)]
                # Crisfield: the root whose new increment is closest in direction to the old
                dots = [float(np.sum(w * Du * (Du + du_g + r * du_t))) + Dl * (Dl + r) * up
                        for r in roots]
                dlam = roots[int(np.argmax(dots))]
            step = du_g + dlam * du_t
            stale = modified and not fresh
            if depth:
                iterates.append(np.append(Du, Dl))
                corrections.append(np.append(step, dlam))
                del iterates[:-depth - 1], corrections[:-depth - 1]
                # lambda weighted as in the arc length, or (load control) by its displacement
                wl = up if up > 0 else float(np.sum(w * du_t ** 2))
                acc = anderson_step(iterates, corrections, np.append(w, wl))
                step, dlam = acc[:-1], float(acc[-1])
            if stale:
                st = self.state
                before = (st.x.copy(), st.d.copy(), st.R.copy(), self.lpf, self.u_total.copy())
            self._apply(step, dlam, tangent=not modified)
            gn = float(np.max(np.abs(self.residual()))) if self.free.any() else 0.0
            if stale and gn > gnorm and factorisations < s.max_iterations:
                # a step with the tangent of an earlier state made the residual grow: undo it and
                # take it again with the tangent of this state. (Continuing from the worse state
                # diverged on thin strips: the tangent of the unloaded strip turns the membrane
                # residual of a bent predictor into bending, 150 -> 1e8 on a cantilever under an
                # end load, and full Newton had to redo every increment.)
                st.x, st.d, st.R, self.lpf, self.u_total = before
                self._refresh(tangent=True)
                refactor = True
                g_prev = gnorm
                continue
            Du = Du + step
            Dl += dlam
            un = math.sqrt(float(np.sum(w * step ** 2)))
            Un = math.sqrt(float(np.sum(w * Du ** 2))) or 1.0
            # at the roundoff floor of the residual the corrections are noise: accept them
            floor = gn <= self.force_floor
            if (gn <= max(s.force_tolerance * scale_f, self.force_floor)
                    and (floor or un <= max(s.displacement_tolerance * Un, 1e-14))):
                if not fixed_lpf and self._left_the_path(Du, Dl, *predictor):
                    return False, it, prev  # converged elsewhere: cut the step
                if not self.tangent_current:
                    self._refresh(tangent=True)
                self._add_work(ext_start, u_start)
                return True, it, (Du, Dl)
        return False, max_total, prev
