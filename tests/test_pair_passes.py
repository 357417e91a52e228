"""The half-pair hourglass pass (each pair visited once, added to both ends, chunks of two
colours in parallel) against a gather-form NumPy evaluation of the same formulas, pair by
ordered pair; the chunks' colouring property; and the fused force pass (the three passes chunk
by chunk, in bands) against the three passes run one after the other."""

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


def test_band_count_gives_bands_of_enough_chunks():
    from sphshell.model import POOR_ORDER_CHUNKS
    assert POOR_ORDER_CHUNKS == 2 * kernels.BAND_MIN_CHUNKS  # warned: one band, one thread
    for nc in range(1, 3000):
        nb = kernels.band_count(nc)
        assert nb >= 1 and nb & (nb - 1) == 0 and nb <= kernels.MAX_BANDS
        assert (nb == 1) == (nc < 2 * kernels.BAND_MIN_CHUNKS)
        if nb > 1:
            sizes = np.diff([r * nc // nb for r in range(nb + 1)])
            assert sizes.min() >= kernels.BAND_MIN_CHUNKS
            assert nb == kernels.MAX_BANDS or nc < 2 * nb * kernels.BAND_CHUNKS


def _steel_plate(nx, ny):
    """A 0.5 mm steel plate of nx x ny particles 2 mm apart."""
    from sphshell.geometry import rectangular_plate
    from sphshell.material import ElasticMaterial
    from sphshell.model import model_from_geometry
    return model_from_geometry(rectangular_plate(2.0 * (nx - 1), 2.0 * (ny - 1), nx, ny), 0.5,
                               ElasticMaterial(E=210000.0, nu=0.3, rho=7.85e-9))


@pytest.mark.parametrize("threads", [1, 2])
@pytest.mark.parametrize("nx, ny", [(10, 500), (12, 30), (10, 2100)])
def test_fused_force_pass_equals_the_passes_one_after_the_other(nx, ny, threads):
    """The fused pass (bands of chunks, each chunk's passes 1-3 staggered, the band edges
    after) gives the forces of strains_and_resultants, hourglass_and_viscosity and
    gather_forces run in sequence over the whole model: a 10 x 500 plate (several bands), a
    12 x 30 one (fewer than 2 BAND_MIN_CHUNKS chunks: one band) and a 10 x 2 100 one (above
    PREFETCH_FROM: the gathers prefetch), in a deformed, moving state."""
    import numba

    from sphshell.explicit import Mechanics, Workspace, force_call_arguments, internal_forces
    m = _steel_plate(nx, ny)
    nc = len(m.neighbours.chunks) - 1
    assert (kernels.band_count(nc) >= 4) == (ny >= 500)
    assert (m.n >= kernels.PREFETCH_FROM) == (ny == 2100)
    mech = Mechanics(m, np.ones(m.n), np.ones(m.n), 0.1, 1.0)
    rng = np.random.default_rng(11)
    u = rng.standard_normal((m.n, 3))
    x = m.positions + 0.05 * u + 0.01 * np.sin(m.positions[:, [1, 0, 1]])
    d = m.normals + 0.05 * rng.standard_normal((m.n, 3))
    d /= np.linalg.norm(d, axis=1)[:, None]
    v = 100.0 * rng.standard_normal((m.n, 3))
    fused = internal_forces(mech, x, d, v, threads=threads)
    ws = Workspace.allocate(m.n)
    args = force_call_arguments(mech, x, v, d, ws)
    (x_, v_, d_, X, N0, ptr, idx, rev, chunks, G, gsum, K, mref, cref, sref, Binv, wk, h, area,
     thick, E, nu, ks, rho, c_hg, hg_mode, mu, c_sound, grad_x, grad_d, P, Q, S, res, strain,
     energy, f_visc, e_hg, f_cons, tau) = args
    saved = numba.get_num_threads()
    numba.set_num_threads(threads)
    try:
        kernels.strains_and_resultants(x_, d_, ptr, idx, G, K, mref, cref, sref, area, thick, E,
                                       nu, ks, grad_x, grad_d, P, Q, S, res, strain, energy)
        kernels.hourglass_and_viscosity(x_, v_, d_, X, N0, ptr, idx, chunks, Binv, wk, h, c_hg,
                                        hg_mode, area, thick, E, nu, ks, rho, mu, c_sound,
                                        grad_x, P, S, f_cons, f_visc, e_hg)
        kernels.gather_forces(d_, ptr, idx, rev, G, gsum, P, Q, S, f_cons, tau)
    finally:
        numba.set_num_threads(saved)
    for name in ("f_cons", "tau", "f_visc", "e_hg", "energy", "P", "S", "resultants"):
        got, want = getattr(fused, name), getattr(ws, name)
        scale = np.max(np.abs(want))
        assert scale > 0.0, name
        assert np.max(np.abs(got - want)) < 1e-12 * scale, name


def test_gathers_of_a_large_model_match_their_numpy_form():
    """Above PREFETCH_FROM the gathers (pass 3) prefetch the reverse-pair weights (a hint, which
    the compiled code must contain): their forces and moments equal a NumPy evaluation of
    Eqs. (21) and (23) over the pairs, f_b = -sum_c P_c G_cb + P_b sum_c G_bc added to f_cons and
    m_b = -d_b x (S_b - Q_b sum_c G_bc + sum_c Q_c G_cb), on random stresses."""
    import numba
    m = _steel_plate(10, 2100)
    assert m.n >= kernels.PREFETCH_FROM
    nb = m.neighbours
    rng = np.random.default_rng(5)
    n = m.n
    d = m.normals + 0.1 * rng.standard_normal((n, 3))
    P, Q = rng.standard_normal((n, 3, 2)), rng.standard_normal((n, 3, 2))
    S = rng.standard_normal((n, 3))
    G, gsum = m.grad_weights, m.grad_weight_sums
    f0 = rng.standard_normal((n, 3))
    f_cons, tau = f0.copy(), np.zeros((n, 3))
    kernels.gather_forces(d, nb.ptr, nb.idx, nb.rev, G, gsum, P, Q, S, f_cons, tau)
    b, c = nb.owner, nb.idx.astype(np.int64)
    Gcb = G[nb.rev]
    g = -np.einsum("nij,nj->ni", P, gsum)
    h = S - np.einsum("nij,nj->ni", Q, gsum)
    np.add.at(g, b, np.einsum("pij,pj->pi", P[c], Gcb))
    np.add.at(h, b, np.einsum("pij,pj->pi", Q[c], Gcb))
    for got, want in ((f_cons, f0 - g), (tau, -np.cross(d, h))):
        assert np.max(np.abs(got - want)) < 1e-12 * np.max(np.abs(want))
    # the hint in the compiled code: a fresh, uncached compilation (numba does not keep the
    # LLVM IR of code loaded from its cache)
    fresh = numba.njit(kernels._gather_range.py_func)
    fresh(0, 0, d, nb.ptr, nb.idx, nb.rev, G, gsum, P, Q, S, f_cons, tau)
    assert "llvm.prefetch" in fresh.inspect_llvm(fresh.signatures[0])
