"""Linear buckling analysis with the exact tangent of :mod:`sphshell.tangent`.

Problem. About the reference (stress-free) configuration, with K0 the tangent there,

    (K0 + lambda K1) phi = 0,

solved for the lowest k positive factors lambda on the free degrees of freedom (5 per particle:
u_x, u_y, u_z, theta_1, theta_2, see :mod:`sphshell.tangent`).

Reference state. The linear static solution of K0 u = f_ref with the conditions of
:mod:`sphshell.boundary` at amplitude 1 (the time histories are ignored): Force vectors as given
(``ld_vec``), prescribed displacements at their values (``pt_val``), prescribed rotations at
their rotation vectors (``pr_vec``, linearised: theta_k = pr_vec . e_k; the drilling part about
the normal is not a degree of freedom and is dropped), supports fixed. An extra reference load
(array or callable of the model) may be added.

K1. ``method="derivative"`` (default): K1 = dK_T(s u_ref)/ds at s = 0, by a central difference
of the exact tangent with a small step (max |s u| = 1e-4 of the smallest particle spacing and
max |s theta| <= 1e-4). K_T is a polynomial of degree two in the translations, so this is exact
up to rounding for translational reference states. It is the initial-stress matrix of the
linear pre-buckling stresses plus the initial-displacement (K_L) terms linear in u_ref, i.e.
the same linearisation as the secant K_T(u_ref) - K0 of a small reference state
(``method="secant"``, which uses u_ref as given; use it with a small reference amplitude).
The rotation axes of the perturbed states turn with the particles (e_k = Q e_k^0).

Constraints. trans_mode > 0 (fixed or prescribed translations) and rot_mode 2 (all rotations
fixed) or 3 (prescribed rotation) are eliminated. rot_mode 1 (rotation about given axes fixed)
is exact: the rotation axes of such a particle are chosen by Gram-Schmidt on {d, fixed axes}
exactly as the explicit time loop does, so the fixed components are theta_1 (and theta_2 when
two independent axes are fixed); a fixed axis along the normal (drilling) is inert.

Buckling loads. The factors multiply the whole reference state; the reaction of the reference
state on the supports (``reaction_force``, ``reaction_moment``: forces the supports exert on the
structure, K0 u - f_ref on the constrained degrees of freedom) turns a factor into a load:
buckling load = lambda * reference reaction (or lambda * reference load for force control).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as sla

from .boundary import BoundaryArrays, compile_boundary
from .explicit import Mechanics
from .tangent import rodrigues_array, rotation_axes, rotation_vectors, tangent_and_forces

__all__ = ["BucklingResult", "BucklingError", "linear_buckling", "constraint_axes",
           "reference_state"]


class BucklingError(RuntimeError):
    """The buckling problem cannot be set up or solved."""


@dataclass
class BucklingResult:
    """Buckling factors, modes and the reference state they multiply.

    factors (k,) ascending; displacements (k, n, 3) and rotations (k, n, 3) (rotation vectors,
    global components) of the modes, each scaled so that its largest translation component is
    +1 (largest rotation component where it has no translation); reference_* the linear
    reference state; reaction_* the reaction of the reference state (zero on free dofs).
    """

    factors: np.ndarray
    displacements: np.ndarray
    rotations: np.ndarray
    reference_displacement: np.ndarray
    reference_rotation: np.ndarray
    reaction_force: np.ndarray
    reaction_moment: np.ndarray
    reference_force: np.ndarray
    axes: np.ndarray
    free: np.ndarray
    sigma: float
    method: str
    matrices: dict = field(default_factory=dict)

    def reaction(self, particles) -> np.ndarray:
        """Total reference reaction force (3,) on a particle set."""
        return self.reaction_force[np.asarray(particles)].sum(axis=0)

    def loads(self, particles) -> np.ndarray:
        """Buckling loads (k, 3): factor times the reference reaction force on a set."""
        return self.factors[:, None] * self.reaction(particles)[None, :]


def _gram_schmidt(vectors, tol=1e-10):
    out = []
    for v in vectors:
        e = np.array(v, float)
        for b in out:
            e -= (e @ b) * b
        ne = np.linalg.norm(e)
        if ne > tol:
            out.append(e / ne)
    return out


def constraint_axes(model, bc: BoundaryArrays, d=None):
    """Rotation axes (n, 2, 3) adapted to the supports, and the fixed rotation dofs (n, 2).

    Default axes: :func:`sphshell.tangent.rotation_axes` (the frame t1, t2 in the reference
    state). For rot_mode 1 the axes come from Gram-Schmidt on {d, fixed axes}: theta_1 (and
    theta_2 with two independent fixed axes) is then the fixed component. rot_mode 2 and 3 fix
    (or prescribe) both.
    """
    d = model.normals if d is None else np.asarray(d, float)
    axes = rotation_axes(model, d)
    fixed = np.zeros((model.n, 2), bool)
    for a in np.flatnonzero(bc.rot_mode == 1):
        # reference state: material axes (r1, r2) are the stored frame vectors (R = I)
        vecs = [d[a]] + [ax for ax, _ in bc.fixed_axes(a)]
        basis = _gram_schmidt(vecs)
        if len(basis) >= 2:
            e1 = basis[1]
            axes[a, 0] = e1
            axes[a, 1] = np.cross(d[a], e1)
            fixed[a, 0] = True
        if len(basis) >= 3:
            fixed[a, 1] = True
    fixed[(bc.rot_mode == 2) | (bc.rot_mode == 3)] = True
    return axes, fixed


def reference_state(model, bc: BoundaryArrays, axes, reference_load=None):
    """Constrained dofs, their values and the reference force (5n,) at amplitude 1."""
    n = model.n
    constrained = np.zeros((n, 5), bool)
    value = np.zeros((n, 5))
    constrained[:, :3] = bc.trans_mode > 0
    for p, c, v in zip(bc.pt_p, bc.pt_c, bc.pt_val):
        value[p, c] = v
    for p, vec in zip(bc.pr_p, bc.pr_vec):
        value[p, 3] = vec @ axes[p, 0]
        value[p, 4] = vec @ axes[p, 1]
    force = np.zeros((n, 5))
    if len(bc.ld_p):
        np.add.at(force[:, :3], bc.ld_p, bc.ld_vec)
    if reference_load is not None:
        extra = reference_load(model) if callable(reference_load) else reference_load
        extra = np.asarray(extra, float)
        if extra.shape == (n, 3):
            force[:, :3] += extra
        else:
            force += extra.reshape(n, 5)
    return constrained, value, force


def _state(model, axes, dq):
    q = dq.reshape(-1, 5)
    Q = rodrigues_array(rotation_vectors(q, axes))
    x = model.positions + q[:, :3]
    d = np.einsum("nij,nj->ni", Q, model.normals)
    return x, d, np.einsum("nij,nkj->nki", Q, axes)


def _same_pattern(A, B):
    return (A.shape == B.shape and np.array_equal(A.indptr, B.indptr)
            and np.array_equal(A.indices, B.indices))


def _difference(A, B, scale):
    if _same_pattern(A, B):
        return sp.csr_matrix(((A.data - B.data) * scale, A.indices, A.indptr), shape=A.shape)
    return ((A - B) * scale).tocsr()


def _reduced(K, free, scale=1.0):
    """K[free][:, free] (csc) without stored zeros (the flat-state decoupling leaves many)."""
    A = K[free][:, free].tocsc()
    if scale != 1.0:
        A = A * scale
    A.eliminate_zeros()
    return A


def _factor(A):
    """LU of a symmetric matrix, symmetric ordering and no pivoting (A positive definite here)."""
    return sla.splu(A, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                    options=dict(SymmetricMode=True))


def _normalise(u, r):
    big = np.max(np.abs(u))
    if big > 0:
        i = np.argmax(np.abs(u))
        s = u.flat[i]
    else:
        i = np.argmax(np.abs(r))
        s = r.flat[i]
    s = s if s != 0 else 1.0
    return u / s, r / s


def linear_buckling(mech: Mechanics, conditions, k: int = 5, *, reference_load=None,
                    method: str = "derivative", sigma: float | None = None,
                    step: float | None = None, tol: float = 0.0, ncv: int | None = None,
                    keep_matrices: bool = False) -> BucklingResult:
    """Lowest k positive buckling factors of (K0 + lambda K1) phi = 0 (see module doc).

    mech: the :class:`~sphshell.explicit.Mechanics` (model, hourglass coefficient);
    conditions: a list of boundary conditions or compiled :class:`BoundaryArrays`;
    reference_load: optional extra reference force, (n, 3) forces or (n, 5) / (5n,)
    generalised, or a callable model -> array; method: "derivative" or "secant";
    sigma: shift of the buckling-mode shift-invert (default: 0.8 x an estimate of the first
    factor); step: the central-difference step of the derivative method (a factor on u_ref).
    """
    model = mech.model
    n = model.n
    bc = conditions if isinstance(conditions, BoundaryArrays) else compile_boundary(model,
                                                                                    conditions)
    axes, rot_fixed = constraint_axes(model, bc)
    constrained, value, force = reference_state(model, bc, axes, reference_load)
    constrained[:, 3:] |= rot_fixed
    K0, _, _ = tangent_and_forces(mech, model.positions, model.normals, axes)
    cons = constrained.ravel()
    free = ~cons
    if not np.any(free):
        raise BucklingError("every degree of freedom is constrained")
    K0 = K0.tocsr()
    Kff = _reduced(K0, free)
    Kfc = K0[free][:, cons]
    try:
        lu = _factor(Kff)
    except RuntimeError as exc:
        raise BucklingError("K0 is singular on the free degrees of freedom: the supports do not "
                            "remove every rigid-body (or zero-energy) mode") from exc
    if np.any(lu.U.diagonal() <= 0):
        raise BucklingError("K0 is not positive definite on the free degrees of freedom: the "
                            "supports do not remove every rigid-body (or zero-energy) mode")
    u = value.ravel().copy()
    u[free] = lu.solve(force.ravel()[free] - Kfc @ u[cons])
    res = K0 @ u - force.ravel()
    if np.max(np.abs(res[free])) > 1e-6 * max(np.max(np.abs(res)), np.max(np.abs(force)), 1e-300):
        raise BucklingError("K0 is singular or ill-conditioned on the free degrees of freedom (the "
                            "linear reference solution is inaccurate): do the supports remove "
                            "every rigid-body mode?")
    if not np.any(u):
        raise BucklingError("the reference state is zero: give a Force, a prescribed "
                            "displacement or rotation, or a reference_load")
    reaction = np.where(cons, res, 0.0).reshape(n, 5)
    q = u.reshape(n, 5)
    if method == "derivative":
        if step is None:
            ut = np.max(np.abs(q[:, :3]))
            ur = np.max(np.abs(q[:, 3:]))
            s_min = float(np.min(model.min_pair_distance))
            step = min(1e-4 * s_min / ut if ut > 0 else np.inf, 1e-4 / ur if ur > 0 else np.inf)
        xp, dp, ap = _state(model, axes, step * u)
        xm, dm, am = _state(model, axes, -step * u)
        Kp = tangent_and_forces(mech, xp, dp, ap)[0]
        Km = tangent_and_forces(mech, xm, dm, am)[0]
        K1 = _difference(Kp, Km, 0.5 / step)
    elif method == "secant":
        x1, d1, a1 = _state(model, axes, u)
        K1 = _difference(tangent_and_forces(mech, x1, d1, a1)[0], K0, 1.0)
    else:
        raise ValueError(f"method must be 'derivative' or 'secant', got {method!r}")
    G = _reduced(K1, free, -1.0)  # -K1: K0 phi = lambda G phi
    nf = int(np.count_nonzero(free))
    k = int(min(k, nf - 1))
    if sigma is None:
        # estimate of the first factor: largest mu of G phi = mu K0 phi (lambda = 1/mu)
        Minv = sla.LinearOperator(Kff.shape, matvec=lu.solve, dtype=float)
        try:
            mu = sla.eigsh(G, k=1, M=Kff, Minv=Minv, which="LA", tol=1e-4,
                           return_eigenvectors=False)
        except sla.ArpackNoConvergence as exc:
            raise BucklingError("no estimate of the first buckling factor (ARPACK did not "
                                "converge); give sigma") from exc
        if not mu[0] > 0:
            raise BucklingError("no positive buckling factor under this reference state")
        sigma = 0.8 / float(mu[0])
    if not sigma > 0:
        raise ValueError(f"sigma must be > 0, got {sigma}")
    # shift-invert, buckling mode: OP = (K0 - sigma G)^-1 K0 = (K0 + sigma K1)^-1 K0; 'LA' on
    # lambda / (lambda - sigma) gives the lowest factors above sigma. K0 + sigma K1 is positive
    # definite exactly when no factor lies in (0, sigma] (Sylvester: the signs of the pivots of
    # the unpivoted symmetric factorisation), which is checked.
    lu_s = _factor((Kff - sigma * G).tocsc())
    below = int(np.count_nonzero(lu_s.U.diagonal() <= 0))
    if below:
        raise BucklingError(f"{below} buckling factor(s) lie below the shift sigma = {sigma:g}; "
                            f"give a smaller sigma")
    OPinv = sla.LinearOperator(Kff.shape, matvec=lu_s.solve, dtype=float)
    lam, vec = sla.eigsh(Kff, k=k, M=G, sigma=sigma, mode="buckling", which="LA", tol=tol,
                         ncv=ncv, OPinv=OPinv)
    keep = lam > 0
    lam, vec = lam[keep], vec[:, keep]
    order = np.argsort(lam)
    lam, vec = lam[order], vec[:, order]
    disp = np.zeros((len(lam), n, 3))
    rot = np.zeros((len(lam), n, 3))
    for i in range(len(lam)):
        phi = np.zeros(5 * n)
        phi[free] = vec[:, i]
        disp[i], rot[i] = _normalise(phi.reshape(n, 5)[:, :3],
                                     rotation_vectors(phi, axes))
    mats = {}
    if keep_matrices:
        mats = {"K0": K0, "K1": K1}
    return BucklingResult(lam, disp, rot, q[:, :3].copy(), rotation_vectors(q, axes),
                          reaction[:, :3].copy(),
                          reaction[:, 3, None] * axes[:, 0] + reaction[:, 4, None] * axes[:, 1],
                          force[:, :3].copy(), axes, free, float(sigma), method, mats)
