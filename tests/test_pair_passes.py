"""The half-pair hourglass pass (each pair visited once, added to both ends, chunks of two
colours in parallel) against a gather-form NumPy evaluation of the same formulas, pair by
ordered pair; and the chunks' colouring property."""

import numpy as np
import pytest

from sphshell import kernels
from sphshell.material import membrane_stiffness, shear_to_membrane_rigidity
from sphshell.neighbours import CHUNK_TARGET, find_neighbours


def _chunk_of(chunks, a):
    return np.searchsorted(chunks, a, side="right") - 1


@pytest.mark.parametrize("permute", [False, True])
def test_chunks_let_a_pair_reach_only_its_own_or_the_next_chunk(permute):
    nx, ny = 120, 40  # 4 800 particles, rows of 120: the bandwidth sets the chunk size
    X = np.zeros((nx * ny, 3))
    X[:, 0] = np.tile(np.arange(nx), ny) * 1.0
    X[:, 1] = np.repeat(np.arange(ny), nx) * 1.0
    if permute:  # no spatial order: the bandwidth is about n, one chunk or a few
        X = X[np.random.default_rng(3).permutation(len(X))]
    nb = find_neighbours(X, np.full(len(X), 1.3))
    c = nb.chunks
    assert c[0] == 0 and c[-1] == len(X) and np.all(np.diff(c) > 0)
    assert np.all(np.diff(c)[:-1] >= CHUNK_TARGET)
    a = nb.owner
    up = nb.idx > a
    step = _chunk_of(c, nb.idx[up]) - _chunk_of(c, a[up])
    assert np.all((step == 0) | (step == 1))
    if not permute:
        assert len(c) - 1 >= 10  # a banded list gives many chunks (parallel work)


def _gather_form(m, Binv, x, v, d, gx, c_hg, mode, mu, rho, c_sound):
    """f_cons, f_visc, P, S, e_hg of the hourglass pass, ordered pair by ordered pair (the
    gather form the half-pair pass replaced)."""
    nb, mat = m.neighbours, m.material
    a, b = nb.owner, nb.idx.astype(np.int64)
    X, N0 = m.positions, m.normals
    DX, dx = X[b] - X[a], x[b] - x[a]
    c = np.einsum("pij,pj->pi", Binv[a], DX)
    r = np.einsum("pij,pj->pi", Binv[b], DX)
    Fc = lambda q, s: q[:, 0, None] * gx[s, :, 0] + q[:, 1, None] * gx[s, :, 1] \
        + q[:, 2, None] * d[s]  # noqa: E731
    e = dx - 0.5 * (Fc(c, a) + Fc(r, b))
    rr = np.sum(DX * DX, axis=1)
    tab = 0.5 * (m.thickness[a] + m.thickness[b])
    k = c_hg * membrane_stiffness(mat.E, mat.nu, 1.0) * tab * m.areas[a] * m.areas[b] \
        * m.pair_kernel / rr
    n = m.n
    f = np.zeros((n, 3))
    S = np.zeros((n, 3))
    eh = np.zeros(n)
    if mode == 2:
        mm = 0.5 * (d[a] + d[b])
        gs = np.sum(e * mm, axis=1)
        ke = k[:, None] * (e - gs[:, None] * mm)
        np.add.at(S, a, -k[:, None] * gs[:, None] * e)
        kn = k * shear_to_membrane_rigidity(mat.shear_factor, mat.nu)
        cn = np.sum(dx * mm, axis=1) - 0.5 * np.sum(DX * (N0[a] + N0[b]), axis=1)
        np.add.at(f, a, 2.0 * (kn * cn)[:, None] * mm)
        np.add.at(S, a, (kn * cn)[:, None] * dx)
        np.add.at(eh, a, 0.5 * kn * cn * cn)
    else:
        ke = k[:, None] * e
    np.add.at(f, a, 2.0 * ke)
    np.add.at(eh, a, 0.5 * np.sum(ke * e, axis=1))
    P = np.zeros((n, 3, 2))
    np.add.at(P, a, -ke[:, :, None] * c[:, None, :2])
    np.add.at(S, a, -ke * c[:, 2, None])
    # Eq. (8)-(10): approaching pairs only, kernel slope at the reference separation
    w = v[a] - v[b]
    wd = np.sum(w * dx, axis=1)
    rc = np.linalg.norm(dx, axis=1)
    th = -wd / rc
    pi_ab = mu * (-c_sound * th + 2.0 * th * th)
    hab = 0.5 * (m.h[a] + m.h[b])
    dw = np.array([kernels._spline_slope(q, 1.0 / hh) for q, hh in zip(np.sqrt(rr) / hab, hab)])
    coef = np.where(wd > 0.0, rho * tab * m.areas[a] * m.areas[b] * pi_ab * (-dw) / rc, 0.0)
    fv = np.zeros((n, 3))
    np.add.at(fv, a, -coef[:, None] * dx)
    return f, fv, P, S, eh


@pytest.mark.parametrize("mode", [0, 2])
@pytest.mark.parametrize("single_chunk", [False, True])
def test_half_pair_hourglass_pass_matches_the_gather_form(panel_model, mode, single_chunk):
    m = panel_model
    nb, mat = m.neighbours, m.material
    rng = np.random.default_rng(7)
    n = m.n
    x = m.positions + 0.05 * rng.standard_normal((n, 3))
    d = m.normals + 0.1 * rng.standard_normal((n, 3))
    d /= np.linalg.norm(d, axis=1)[:, None]
    v = rng.standard_normal((n, 3))
    gx = m.basis_ref_inverse.transpose(0, 2, 1)[:, :, :2] + 0.05 * rng.standard_normal((n, 3, 2))
    # perturbed bases: on the cylinder the chord makes equal angles with both ends' tangents,
    # so the coordinates of a pair in the two bases would agree where a swap must show
    Binv = m.basis_ref_inverse + 0.05 * rng.standard_normal((n, 3, 3))
    c_hg, mu, rho, c_sound = 0.3, 1.0, 7.85e-9, 5000.0
    chunks = np.array([0, n], dtype=np.int64) if single_chunk else nb.chunks
    if not single_chunk:
        assert len(chunks) > 3  # the two colours both run
    P, S = np.zeros((n, 3, 2)), np.zeros((n, 3))
    f, fv, eh = np.full((n, 3), np.nan), np.full((n, 3), np.nan), np.full(n, np.nan)
    kernels.hourglass_and_viscosity(x, v, d, m.positions, m.normals, nb.ptr, nb.idx, chunks,
                                    Binv, m.pair_kernel, m.h, c_hg, float(mode),
                                    m.areas, m.thickness, mat.E, mat.nu, mat.shear_factor, rho,
                                    mu, c_sound, gx, P, S, f, fv, eh)
    ref = _gather_form(m, Binv, x, v, d, gx, c_hg, mode, mu, rho, c_sound)
    for got, want in zip((f, fv, P, S, eh), ref):
        scale = np.max(np.abs(want))
        assert scale > 0.0
        assert np.max(np.abs(got - want)) < 1e-12 * scale
