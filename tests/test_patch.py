"""Membrane patch test in equilibrium: the integration-corrected gradient weights.

A flat patch whose boundary particles are given the displacement of a uniform strain must, at
equilibrium (K u = 0 on the free particles), take that linear displacement everywhere and a
uniform membrane force. With the energy-based forces f_b = -sum_a A_a P_a dF_a/dx_b this holds
only if the gradient weights satisfy the integration constraint (sphshell.model.
integration_consistent_weights); the Randles-Libersky weights of Eqs. (4)-(5) alone fail it
near boundaries and wherever the particles are irregular, which the second half checks (so the
test can fail).
"""

import numpy as np
import pytest

from sphshell.cases import STEEL
from sphshell.explicit import Mechanics, internal_forces
from sphshell.geometry import SurfaceGeometry, lumped_nodal_areas, rectangular_plate
from sphshell.model import boundary_vectors, model_from_geometry
from sphshell.tangent import tangent_stiffness

STRAIN = np.array([[1e-3, 2e-4], [2e-4, -5e-4]])  # du/dX in the plane (not symmetric)


def _patch(irregular):
    g = rectangular_plate(40.0, 40.0, 11, 11)
    if irregular:  # interior particles moved by up to 0.3 spacings; areas from the moved cells
        rng = np.random.default_rng(7)
        X = g.positions.copy()
        edge = np.unique(np.concatenate([g.sets[k] for k in ("x0", "x1", "y0", "y1")]))
        inner = np.setdiff1d(np.arange(len(X)), edge)
        X[inner, :2] += rng.uniform(-1.2, 1.2, (len(inner), 2))
        g = SurfaceGeometry(X, g.normals, lumped_nodal_areas(X, g.cells[0][1]), g.tangents,
                            g.cells, g.sets, g.spacing)
    return g


def _equilibrium(g, integration, order=1):
    m = model_from_geometry(g, 1.0, STEEL, integration_correction=integration,
                            gradient_order=order)
    mech = Mechanics(m, m.mass, m.rotary_inertia, 0.05, 0.0)
    K = tangent_stiffness(mech, m.positions.copy(), m.normals.copy()).tocsr()
    n = m.n
    X = m.positions
    edge = np.unique(np.concatenate([g.sets[k] for k in ("x0", "x1", "y0", "y1")]))
    exact = np.zeros((n, 5))
    exact[:, :2] = X[:, :2] @ STRAIN.T
    fixed = np.zeros((n, 5), bool)
    fixed[edge, :2] = True
    fixed[:, 2:] = True  # a membrane problem: no deflection, no rotation
    c, f = fixed.ravel(), ~fixed.ravel()
    u = exact.ravel().copy()
    u[f] = 0.0
    from scipy.sparse.linalg import spsolve
    u[f] = spsolve(K[f][:, f].tocsc(), -(K[f][:, c] @ u[c]))
    u = u.reshape(n, 5)
    ws = internal_forces(mech, X + u[:, :3], m.normals)
    return m, u, exact, ws


# Quadratic weights (order 2) on the irregular patch: the constraint cannot hold together with
# exact quadratic reproduction, because then sum_b R_b f_b = sum_a A_a grad f(X_a) for quadratic
# f, which equals the trapezoidal boundary sum only if the nodal areas integrate linear
# functions exactly (they do on the regular grid, not on the moved particles: residual left
# 6e-4 spacings, displacement error 2e-4). Measured, not asserted; order 2 is tested regular.
@pytest.mark.parametrize("irregular, order", [(False, 1), (True, 1), (False, 2)])
def test_uniform_strain_is_the_equilibrium_state(irregular, order):
    g = _patch(irregular)
    m, u, exact, ws = _equilibrium(g, True, order)
    scale = np.max(np.abs(exact[:, :2]))
    assert np.max(np.abs(u[:, :2] - exact[:, :2])) < 1e-9 * scale
    # uniform membrane forces N = C eps (eps the symmetric part, small strain)
    E, nu, t = STEEL.E, STEEL.nu, 1.0
    eps = 0.5 * (STRAIN + STRAIN.T)
    C = E * t / (1 - nu ** 2)
    N11 = C * (eps[0, 0] + nu * eps[1, 1])
    assert np.allclose(ws.resultants[:, 0], N11, rtol=2e-3)  # Green-Lagrange: O(strain)
    assert np.ptp(ws.resultants[:, 0]) < 1e-6 * abs(N11) + 2e-3 * abs(N11)


@pytest.mark.parametrize("irregular", [False, True])
def test_eq4_weights_alone_fail_the_patch_test(irregular):
    g = _patch(irregular)
    _, u, exact, _ = _equilibrium(g, False)
    scale = np.max(np.abs(exact[:, :2]))
    assert np.max(np.abs(u[:, :2] - exact[:, :2])) > 1e-3 * scale


def test_boundary_vectors_integrate_the_position_gradient():
    """sum_b B_b (x) X_b = A I and sum_b B_b = 0 (divergence theorem for X), curved edges too."""
    g = _patch(True)
    B = boundary_vectors(g.positions, g.normals, g.cells)
    assert np.allclose(B.sum(axis=0), 0.0, atol=1e-12)
    M = B[:, :2].T @ g.positions[:, :2]
    assert np.allclose(M, 1600.0 * np.eye(2), rtol=1e-12)
    interior = np.linalg.norm(B, axis=1) == 0
    assert interior.sum() == 81


def _residual_spy(monkeypatch):
    """The list that receives the constraint residual of every integration correction."""
    import sphshell.model as model
    found = []
    correct = model.integration_consistent_weights

    def spy(*args, **kwargs):
        G, residual = correct(*args, **kwargs)
        found.append(residual)
        return G, residual

    monkeypatch.setattr(model, "integration_consistent_weights", spy)
    return found


def test_integration_constraint_holds_to_roundoff_on_a_larger_plate(monkeypatch):
    """The correction's linear system is regularised (flat sets have 6 dependent rows); its
    refinement step against the unregularised system brings the constraint to roundoff. Without
    it the residual grew with the plate (measured max |R - B| / spacing: 2.3e-12 / 2.6e-11 /
    1.0e-10 / 5.6e-10 at 11 x 11 / 41 x 41 / 81 x 81 / 250 x 100), above the tolerance 1e-10
    that decides which particles need a correction; with it 8e-16 / 1.1e-14 / 3.7e-14 / 2.5e-13."""
    import sphshell.model as model
    monkeypatch.setattr(model, "MATRIX_FREE_ROWS", 0)  # the factorised path and its refinement
    found = _residual_spy(monkeypatch)
    model_from_geometry(rectangular_plate(40.0, 40.0, 81, 81), 1.0, STEEL)
    assert len(found) == 1 and found[0] < 1e-12


def test_the_correction_system_is_formed_and_solved_block_by_block():
    """S = C diag(w) C^T by column blocks equals the one-product form; a singular, consistent,
    block-diagonal system (S held as S + eps I) is solved component by component to roundoff
    against S without eps."""
    import scipy.sparse as sp

    from sphshell.model import _solve_by_components, _weighted_gram

    rng = np.random.default_rng(2)
    C = sp.random(300, 900, density=0.01, random_state=3, format="csr")
    C = sp.block_diag([C, C[:200]], format="csr")  # two components in S's graph
    w = rng.uniform(0.5, 2.0, C.shape[1])
    S = _weighted_gram(C, w, blocks=7)
    ref = (C @ sp.diags(w) @ C.T).tocsc()
    assert abs(S - ref).max() < 1e-14 * abs(ref).max()
    keep = np.flatnonzero(np.asarray(abs(S).sum(axis=1)).ravel() > 0)  # rows that occur
    S = S[keep][:, keep].tocsc()
    target = S @ rng.standard_normal(S.shape[0])  # consistent: in the range of S
    eps = 1e-12 * S.diagonal().max()
    S.setdiag(S.diagonal() + eps)
    lam = _solve_by_components(S, target, eps)
    assert np.max(np.abs(S @ lam - eps * lam - target)) < 1e-11 * np.max(np.abs(target))


@pytest.mark.parametrize("irregular, order", [(True, 1), (False, 2)])
def test_matrix_free_and_factorised_corrections_agree(monkeypatch, irregular, order):
    """Small correction systems are solved matrix-free (conjugate gradients on C W C^T, never
    formed); the factorised solution of the same system gives the same weights, and both meet
    the integration constraint to roundoff."""
    import sphshell.model as model
    g = _patch(irregular)
    found = _residual_spy(monkeypatch)
    gram = model._weighted_gram
    grams = []
    monkeypatch.setattr(model, "_weighted_gram", lambda *a, **k: grams.append(1) or gram(*a, **k))
    free = model_from_geometry(g, 1.0, STEEL, gradient_order=order)
    assert not grams  # matrix-free: S was not formed
    monkeypatch.setattr(model, "MATRIX_FREE_ROWS", 0)
    factorised = model_from_geometry(g, 1.0, STEEL, gradient_order=order)
    assert grams
    scale = np.max(np.abs(factorised.grad_weights))
    assert np.max(np.abs(free.grad_weights - factorised.grad_weights)) < 1e-11 * scale
    assert len(found) == 2 and max(found) < 1e-12


def test_matrix_free_correction_falls_back_to_the_factorisation(monkeypatch):
    """Where the conjugate gradients do not converge within MATRIX_FREE_ITERATIONS, S is formed
    and factorised: the weights are those of the factorised path."""
    import sphshell.model as model
    g = _patch(True)
    monkeypatch.setattr(model, "MATRIX_FREE_ROWS", 0)
    factorised = model_from_geometry(g, 1.0, STEEL)
    monkeypatch.setattr(model, "MATRIX_FREE_ROWS", 10 ** 9)
    monkeypatch.setattr(model, "MATRIX_FREE_ITERATIONS", 2)
    fallback = model_from_geometry(g, 1.0, STEEL)
    assert np.array_equal(fallback.grad_weights, factorised.grad_weights)


def test_matrix_free_correction_gives_up_early_on_a_nearly_flat_curved_set(monkeypatch):
    """The Euler column with its imperfection (L/1000) is nearly flat: its correction system is
    slightly inconsistent, and conjugate gradients diverge after a while. They are abandoned
    within a few hundred iterations (the residual is watched), not after MATRIX_FREE_ITERATIONS,
    and the factorised solution is used: the same weights as with the factorisation alone."""
    import scipy.sparse.linalg as spla

    import sphshell.model as model

    iterations = []
    cg = spla.cg

    def counting_cg(A, b, **kwargs):
        inner = kwargs["callback"]

        def callback(x):
            iterations.append(1)
            inner(x)
        kwargs["callback"] = callback
        return cg(A, b, **kwargs)

    monkeypatch.setattr(model.spla, "cg", counting_cg)
    g = rectangular_plate(200.0, 10.0, 50, 5)  # the paper's column, 0.2 mm mode-1 imperfection
    x = g.positions[:, 0]
    g.positions[:, 2] = 0.1 * (1.0 - np.cos(2.0 * np.pi * x / 200.0))
    slope = 0.1 * 2.0 * np.pi / 200.0 * np.sin(2.0 * np.pi * x / 200.0)
    g.normals[:] = np.stack([-slope, 0.0 * slope, 1.0 + 0.0 * slope], axis=1)
    g.normals[:] /= np.linalg.norm(g.normals, axis=1, keepdims=True)
    free = model_from_geometry(g, 1.0, STEEL)
    assert 0 < len(iterations) <= 2 * model.MATRIX_FREE_STALL
    monkeypatch.setattr(model, "MATRIX_FREE_ROWS", 0)
    factorised = model_from_geometry(g, 1.0, STEEL)
    assert np.array_equal(free.grad_weights, factorised.grad_weights)


@pytest.mark.parametrize("quadratic, warp", [(False, 0.0), (True, 0.0), (True, 0.05)])
def test_the_compiled_constraint_operator_is_the_integration_constraint(quadratic, warp):
    """The correction's constraint matrix C is never stored on the matrix-free path: compiled
    passes form its columns (sphshell.kernels.constraint_pass). Checked
    against the constraint itself, formed independently in NumPy for a random weight change
    dG on an irregular patch (some particles with quadratic monomials): C dG gives, row by row,
    sum_b dG_ab m_ab / spacing_a (m: the tangent coordinates, and their quadratic monomials over
    h_a) and the tangent components of the change of R_b = sum_a A_a G_ab - A_b sum_c G_bc,
    over A_b; and the operator's product, diagonal and update against the assembled C. Each
    particle's tangent t1 is turned by a random angle, and one patch is warped, so that the
    frames of a pair differ (with the generator's common frames t_k(b) . t_i(a) is 0 or 1)."""
    from sphshell.model import _ConstraintOperator, model_from_arrays

    g = _patch(True)
    rng = np.random.default_rng(11)
    X = g.positions.copy()
    X[:, 2] = warp * (X[:, 0] - 20.0) * (X[:, 1] - 20.0) / 40.0  # a saddle, slopes up to 0.05
    N = np.stack([-warp * (X[:, 1] - 20.0) / 40.0, -warp * (X[:, 0] - 20.0) / 40.0,
                  np.ones(len(X))], axis=1)
    N /= np.linalg.norm(N, axis=1, keepdims=True)
    angle = rng.uniform(0.0, 2.0 * np.pi, len(X))
    T = np.stack([np.cos(angle), np.sin(angle), np.zeros(len(X))], axis=1)
    m = model_from_arrays(X, N, g.areas, 1.0, STEEL, tangents=T, spacing=g.spacing,
                          cells=g.cells, integration_correction=False)
    n, nb, X, F = m.n, m.neighbours, m.positions, m.frames[:, :2]
    need = np.sort(rng.choice(n, n // 2, replace=False))
    quad = rng.random(n) < 0.5 if quadratic else None
    op = _ConstraintOperator(need, nb, X, F, m.areas, m.h, m.spacing, quad)
    C = op.matrix()
    pairs = np.concatenate([np.arange(nb.ptr[a], nb.ptr[a + 1]) for a in need])
    a, b = nb.owner[pairs], nb.idx[pairs]
    assert C.shape == (len(op.used), 2 * len(pairs))
    dG = rng.standard_normal((len(pairs), 2))
    # the constraint rows of dG, in NumPy, in the full numbering of op.used
    nm, base = op.nm, op.base
    expect = np.zeros(base + 2 * n)
    xi = np.einsum("pik,pk->pi", F[a], X[b] - X[a])
    mono = [xi[:, 0], xi[:, 1], xi[:, 0] ** 2 / m.h[a], xi[:, 0] * xi[:, 1] / m.h[a],
            xi[:, 1] ** 2 / m.h[a]]
    has = np.zeros(n, bool) if quad is None else quad
    for i in range(2):
        for k in range(nm):
            keep = slice(None) if k < 2 else has[a]
            np.add.at(expect, ((2 * a + i) * nm + k)[keep],
                      (dG[:, i] * mono[k] / m.spacing[a])[keep])
    g3 = dG[:, :1] * F[a, 0] + dG[:, 1:] * F[a, 1]  # the 3-D weight change of each pair
    dR = np.zeros((n, 3))
    np.add.at(dR, b, m.areas[a, None] * g3)
    np.add.at(dR, a, -m.areas[a, None] * g3)
    for k in range(2):
        expect[base + 2 * np.arange(n) + k] = np.einsum("nk,nk->n", F[:, k], dR) / m.areas
    occurs = np.zeros(base + 2 * n, bool)
    occurs[op.used] = True
    assert not np.any(expect[~occurs])  # no row outside the ones found to occur
    got = C @ dG.ravel()
    assert np.max(np.abs(got - expect[op.used])) < 1e-13 * np.max(np.abs(expect))
    # the matrix-free operator against the assembled matrix
    w = op.weights()
    v = rng.standard_normal(len(op.used))
    ref = C @ (w * (C.T @ v))
    assert np.max(np.abs(op.product(v) - ref)) < 1e-13 * np.max(np.abs(ref))
    diag = C.multiply(C) @ w
    assert np.max(np.abs(op.diagonal() - diag)) < 1e-13 * np.max(diag)
    G = rng.standard_normal((len(nb.idx), 2))
    G_new = G.copy()
    op.add_change(G_new, v)
    change = np.zeros_like(G)
    change[pairs] = (w * (C.T @ v)).reshape(-1, 2)
    assert np.max(np.abs(G_new - G - change)) < 1e-13 * np.max(np.abs(change))
    assert np.array_equal(w[::2], w[1::2])  # one metric W_ab A_b per pair
    assert np.allclose(w[::2], m.pair_kernel[pairs] * m.areas[b], rtol=1e-14, atol=0.0)
