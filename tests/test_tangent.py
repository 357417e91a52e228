"""Exact tangent stiffness (sphshell.tangent) against finite differences of the forces.

The generalised force -dPi/dq at a perturbed state (rotation vector w = theta_1 e_1 +
theta_2 e_2 on the perturbed particle) is tau . (J_l(w) e_k), J_l the left Jacobian of the
exponential map (dd/dtheta_k = (J_l e_k) x d); at w = 0 it is generalized_forces. Central
differences of it are the true Hessian of Pi(q); the plain "tau . e_k at the rotated state"
differs from it by an antisymmetric term, which symmetrising removes (the convention of
examples/column_linear_buckling.py).
"""

import time

import numba
import numpy as np
import pytest

from sphshell import tangent as tg
from sphshell.cases import STEEL
from sphshell.explicit import Mechanics, internal_forces
from sphshell.geometry import cylindrical_panel, rectangular_plate
from sphshell.model import model_from_geometry


def _left_jacobian(w, v):
    th = np.linalg.norm(w, axis=1, keepdims=True)
    small = th < 1e-12
    ths = np.where(small, 1.0, th)
    c1 = np.where(small, 0.5, (1.0 - np.cos(ths)) / ths ** 2)
    c2 = np.where(small, 1.0 / 6.0, (ths - np.sin(ths)) / ths ** 3)
    return v + c1 * np.cross(w, v) + c2 * np.cross(w, np.cross(w, v))


def _forces(mech, x0, d0, axes, dq, consistent=True):
    x, d, _ = tg.apply_increment(x0, d0, None, dq, axes)
    ws = internal_forces(mech, x, d)
    w = tg.rotation_vectors(dq, axes) if consistent else np.zeros_like(x)
    f = np.empty((len(x), 5))
    f[:, :3] = ws.f_cons
    for k in range(2):
        f[:, 3 + k] = np.sum(ws.tau * _left_jacobian(w, axes[:, k]), axis=1)
    return f.ravel()


def _fd_tangent(mech, x0, d0, axes, eps_t, eps_r, consistent=True):
    n5 = 5 * len(x0)
    K = np.zeros((n5, n5))
    saved = numba.get_num_threads()
    numba.set_num_threads(1)  # small model: thread start-up would dominate
    try:
        for j in range(n5):
            e = eps_t if j % 5 < 3 else eps_r
            dq = np.zeros(n5)
            dq[j] = e
            K[:, j] = -(_forces(mech, x0, d0, axes, dq, consistent)
                        - _forces(mech, x0, d0, axes, -dq, consistent)) / (2.0 * e)
    finally:
        numba.set_num_threads(saved)
    return K


def _deformed(model, seed=0, du=0.01, dth=0.05):
    """Random displacements (du x spacing) and director rotations (dth rad)."""
    rng = np.random.default_rng(seed)
    s = float(np.mean(model.spacing))
    x = model.positions + du * s * rng.standard_normal((model.n, 3))
    w = dth * rng.standard_normal((model.n, 3))
    w -= np.sum(w * model.normals, 1, keepdims=True) * model.normals
    R = tg.rodrigues_array(w)
    d = np.einsum("nij,nj->ni", R, model.normals)
    return x, d, R


def _block_errors(K, Kfd, n):
    idx = np.arange(5 * n).reshape(n, 5)
    t, r = idx[:, :3].ravel(), idx[:, 3:].ravel()
    out = {}
    for name, I, J in (("tt", t, t), ("tr", t, r), ("rr", r, r)):
        A, B = K[np.ix_(I, J)], Kfd[np.ix_(I, J)]
        out[name] = np.max(np.abs(A - B)) / np.max(np.abs(B))
    return out


@pytest.fixture(scope="module")
def small_panel():
    """Cylindrical panel (radius 50, 60 degrees), 10 x 7 particles, 1 mm thick."""
    return model_from_geometry(cylindrical_panel(50.0, 20.0, np.pi / 3, 10, 7), 1.0, STEEL)


@pytest.fixture(scope="module")
def small_plate():
    return model_from_geometry(rectangular_plate(40.0, 12.0, 12, 6), 2.0, STEEL)


@pytest.mark.parametrize("hourglass", [0.05, 0.0])
def test_tangent_matches_fd_on_deformed_curved_panel(small_panel, hourglass):
    m = small_panel
    mech = Mechanics(m, m.mass, m.rotary_inertia, hourglass, 0.0)
    x, d, R = _deformed(m)
    axes = tg.rotation_axes(m, d, R)
    K = tg.tangent_stiffness(mech, x, d, axes).toarray()
    s = float(np.mean(m.spacing))
    Kfd = _fd_tangent(mech, x, d, axes, 1e-5 * s, 1e-5)
    err = _block_errors(K, Kfd, m.n)
    assert max(err.values()) < 1e-6, err  # measured ~7e-11
    assert np.max(np.abs(K - K.T)) <= 1e-12 * np.max(np.abs(K))


@pytest.mark.parametrize("normal", ["bending", "director"])
@pytest.mark.parametrize("geometry", ["panel", "plate"])
def test_tangent_with_anisotropic_hourglass_matches_fd(geometry, normal):
    """The normal penalties "bending" (e_ab . m_ab, m the mean current director, scaled) and
    "director" (that part removed, the chord (x_b - x_a) . m penalised instead): rank-one terms
    outside the (x) I_3 structure of the isotropic one (a large coefficient, so that they
    weigh; without the rank-one parts the error was 0.6 / 0.4)."""
    g = (cylindrical_panel(50.0, 20.0, np.pi / 3, 10, 7) if geometry == "panel"
         else rectangular_plate(40.0, 12.0, 12, 6))
    m = model_from_geometry(g, 1.0 if geometry == "panel" else 2.0, STEEL,
                            hourglass_normal=normal)
    mech = Mechanics(m, m.mass, m.rotary_inertia, 0.5, 0.0)
    x, d, R = _deformed(m, du=0.05, dth=0.2)
    axes = tg.rotation_axes(m, d, R)
    K = tg.tangent_stiffness(mech, x, d, axes)
    again = tg.tangent_stiffness(mech, m.positions, m.normals)  # another state, one pattern
    assert np.array_equal(K.indptr, again.indptr) and np.array_equal(K.indices, again.indices)
    K = K.toarray()
    s = float(np.mean(m.spacing))
    Kfd = _fd_tangent(mech, x, d, axes, 1e-5 * s, 1e-5)
    err = _block_errors(K, Kfd, m.n)
    assert max(err.values()) < 1e-6, err  # measured ~7e-11
    assert np.max(np.abs(K - K.T)) <= 1e-12 * np.max(np.abs(K))
    iso = model_from_geometry(g, 1.0 if geometry == "panel" else 2.0, STEEL)
    Kiso = tg.tangent_stiffness(Mechanics(iso, iso.mass, iso.rotary_inertia, 0.5, 0.0), x, d,
                                axes).toarray()
    assert _block_errors(Kiso, Kfd, m.n)["tt"] > 0.1  # the option changes the penalty


def test_tangent_matches_fd_on_deformed_flat_plate(small_plate):
    m = small_plate
    mech = Mechanics(m, m.mass, m.rotary_inertia, 0.05, 0.0)
    x, d, R = _deformed(m, seed=3)
    K, axes = tg.tangent_stiffness(mech, x, d, return_axes=True)  # default axes
    assert np.allclose(np.sum(axes * d[:, None, :], axis=2), 0.0, atol=1e-12)
    assert np.allclose(np.einsum("nik,njk->nij", axes, axes), np.eye(2), atol=1e-12)
    K = K.toarray()
    s = float(np.mean(m.spacing))
    Kfd = _fd_tangent(mech, x, d, axes, 1e-5 * s, 1e-5)
    err = _block_errors(K, Kfd, m.n)
    assert max(err.values()) < 1e-6, err
    # the plain FD of tau . e_k (fixed axes) differs by an antisymmetric part only
    Kplain = _fd_tangent(mech, x, d, axes, 1e-5 * s, 1e-5, consistent=False)
    assert np.max(np.abs(0.5 * (Kplain + Kplain.T) - K)) < 1e-6 * np.max(np.abs(K))


def test_tangent_matches_fd_at_reference_plate(small_plate):
    m = small_plate
    mech = Mechanics(m, m.mass, m.rotary_inertia, 0.05, 0.0)
    K, axes = tg.tangent_stiffness(mech, m.positions, m.normals, return_axes=True)
    assert np.allclose(axes, m.frames[:, :2])  # reference: the model's t1, t2 (r1, r2)
    K = K.toarray()
    s = float(np.mean(m.spacing))
    Kfd = _fd_tangent(mech, m.positions, m.normals, axes, 1e-5 * s, 1e-5)
    assert max(_block_errors(K, Kfd, m.n).values()) < 1e-6


def test_generalized_forces_consistent(small_panel):
    m = small_panel
    mech = Mechanics(m, m.mass, m.rotary_inertia, 0.05, 0.0)
    x, d, R = _deformed(m, seed=5)
    axes = tg.rotation_axes(m, d, R)
    K, f, ax = tg.tangent_and_forces(mech, x, d, axes)
    assert np.array_equal(ax, axes)
    g = tg.generalized_forces(mech, x, d, axes)
    assert np.array_equal(f, g)
    ws = internal_forces(mech, x, d)
    g = g.reshape(-1, 5)
    assert np.array_equal(g[:, :3], ws.f_cons)
    assert np.allclose(g[:, 3], np.sum(ws.tau * axes[:, 0], 1))
    # the energy: Pi(q + e v) - Pi(q - e v) = -2 e f.v + O(e^3)
    rng = np.random.default_rng(1)
    v = rng.standard_normal(5 * m.n)
    v.reshape(-1, 5)[:, :3] *= 1e-3 * float(np.mean(m.spacing))
    v.reshape(-1, 5)[:, 3:] *= 1e-3

    def energy(t):
        xx, dd, _ = tg.apply_increment(x, d, None, t * v, axes)
        w = internal_forces(mech, xx, dd)
        return np.sum(w.energy) + np.sum(w.e_hg)

    e = 1e-3
    dPi = (energy(e) - energy(-e)) / (2 * e)
    assert dPi == pytest.approx(-f @ v, rel=1e-6)
    d2Pi = (energy(e) - 2 * energy(0.0) + energy(-e)) / e ** 2
    assert d2Pi == pytest.approx(v @ (K @ v), rel=1e-4)


def test_rigid_modes_in_reference_kernel(small_panel):
    """Pi is invariant under rigid motions: at the stress-free state they are zero modes."""
    m = small_panel
    mech = Mechanics(m, m.mass, m.rotary_inertia, 0.05, 0.0)
    K, axes = tg.tangent_stiffness(mech, m.positions, m.normals, return_axes=True)
    scale = abs(K).max()
    c = m.positions.mean(axis=0)
    for k in range(3):
        t = np.zeros((m.n, 5))
        t[:, k] = 1.0
        assert np.max(np.abs(K @ t.ravel())) < 1e-9 * scale
        om = np.eye(3)[k]
        r = np.zeros((m.n, 5))
        r[:, :3] = np.cross(om, m.positions - c)
        r[:, 3] = axes[:, 0] @ om
        r[:, 4] = axes[:, 1] @ om
        assert np.max(np.abs(K @ r.ravel())) < 1e-9 * scale * np.max(np.abs(r))


def test_estimate_kernels_form_rotation_axes_bit_for_bit(small_panel, small_plate):
    """The time-step estimate's compiled products form the rotation axes themselves
    (kernels._axes_entries, no (n, 2, 3) array held): the same bits as rotation_axes, at the
    reference and at rotated states (with R), also where t_1 degenerates along d."""
    from sphshell import kernels

    @numba.njit
    def axes_of(d, R, t1):
        out = np.empty((d.shape[0], 2, 3))
        for a in range(d.shape[0]):
            e = kernels._axes_entries(a, d, R, t1)
            for k in range(3):
                out[a, 0, k] = e[k]
                out[a, 1, k] = e[3 + k]
        return out

    none = np.empty((0, 3, 3))
    for m in (small_panel, small_plate):
        x, d, R = _deformed(m, seed=4, dth=0.3)
        d = d * (1.0 + 0.01 * np.random.default_rng(5).standard_normal((m.n, 1)))  # not unit
        for dd, RR in ((m.normals, None), (d, None), (d, R)):
            ref = tg.rotation_axes(m, dd, RR)
            new = axes_of(np.ascontiguousarray(dd), none if RR is None else RR, m.tangent1)
            assert ref.tobytes() == new.tobytes()
    # t_1 along d at some particles: the fallback axis (least aligned with d)
    m = small_plate
    d = m.normals.copy()
    d[:3] = m.tangent1[:3]
    ref = tg.rotation_axes(m, d)
    assert ref.tobytes() == axes_of(d, none, m.tangent1).tobytes()


def test_apply_increment():
    m = model_from_geometry(cylindrical_panel(50.0, 20.0, np.pi / 3, 6, 4), 1.0, STEEL)
    x, d, R = _deformed(m, seed=2)
    axes = tg.rotation_axes(m, d, R)
    assert np.allclose(axes[:, 0], np.einsum("nij,nj->ni", R, m.frames[:, 0]))
    rng = np.random.default_rng(4)
    dq = rng.standard_normal((m.n, 5)) * 0.1
    x1, d1, R1 = tg.apply_increment(x, d, R, dq, axes)
    assert np.allclose(x1, x + dq[:, :3])
    assert np.allclose(np.linalg.norm(d1, axis=1), 1.0)
    assert np.allclose(d1, np.einsum("nij,nj->ni", R1, m.normals))
    assert np.allclose(np.einsum("nji,njk->nik", R1, R1), np.eye(3))
    # first order: d1 - d = theta_k e_k x d
    x2, d2, _ = tg.apply_increment(x, d, None, 1e-7 * dq, axes)
    w = tg.rotation_vectors(dq, axes)
    assert np.allclose((d2 - d) / 1e-7, np.cross(w, d), atol=1e-6)


@pytest.mark.slow
def test_assembly_time_25000_particles():
    g = cylindrical_panel(500.0, 500.0, np.pi / 2, 158, 158)
    m = model_from_geometry(g, 1.0, STEEL)
    mech = Mechanics(m, m.mass, m.rotary_inertia, 0.05, 0.0)
    tg.tangent_stiffness(mech, m.positions[:], m.normals)  # compile, pattern
    t0 = time.perf_counter()
    K = tg.tangent_stiffness(mech, m.positions, m.normals)
    elapsed = time.perf_counter() - t0
    assert K.shape == (5 * m.n, 5 * m.n)
    assert elapsed < 30.0  # measured 6-7 s on 2 cores
