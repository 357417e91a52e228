"""Kernel and corrected gradients (Eqs. 2-5)."""

import numpy as np
import pytest
from scipy.integrate import quad

from sphshell.geometry import rectangular_plate
from sphshell.kernel import cubic_spline, cubic_spline_array, cubic_spline_derivative_array
from sphshell.model import ModelError, model_from_arrays


def test_cubic_spline_is_normalised_in_2d():
    h = 1.7
    total, _ = quad(lambda r: 2 * np.pi * r * cubic_spline(r, h), 0, 2 * h)
    assert total == pytest.approx(1.0, rel=1e-10)


def test_kernel_derivative_matches_finite_difference():
    h = 1.3
    r = np.linspace(0.05, 2.5, 50)
    fd = (cubic_spline_array(r + 1e-6, h) - cubic_spline_array(r - 1e-6, h)) / 2e-6
    assert np.allclose(cubic_spline_derivative_array(r, h), fd, atol=1e-6)


def _gradient(model, f):
    nb = model.neighbours
    out = np.zeros((model.n, 2))
    np.add.at(out, nb.owner, (f[nb.idx] - f[nb.owner])[:, None] * model.grad_weights)
    return out


def test_linear_field_reproduced_at_every_particle_of_a_plate(plate_model):
    X = plate_model.positions
    f = 3.0 + 2.0 * X[:, 0] - 5.0 * X[:, 1]
    g = _gradient(plate_model, f)
    boundary = (X[:, 0] < 1e-9) | (X[:, 1] < 1e-9) | (X[:, 0] > 40 - 1e-9) | (X[:, 1] > 12 - 1e-9)
    assert boundary.sum() > 0
    assert np.allclose(g[:, 0], 2.0, atol=1e-10)
    assert np.allclose(g[:, 1], -5.0, atol=1e-10)


def test_linear_field_in_tangent_coordinates_on_a_curved_panel(panel_model):
    """On a curved surface, grad X = A is the reference tangent basis; the corrected gradient
    of a field linear in each particle's own tangent coordinates is exact."""
    m = panel_model
    nb = m.neighbours
    a, b = nb.owner, nb.idx
    dX = m.positions[b] - m.positions[a]
    xi1 = np.einsum("pk,pk->p", m.frames[a, 0], dX)
    xi2 = np.einsum("pk,pk->p", m.frames[a, 1], dX)
    g = np.zeros((m.n, 2))
    np.add.at(g, a, (1.5 * xi1 - 0.5 * xi2)[:, None] * m.grad_weights)
    assert np.allclose(g, [1.5, -0.5], atol=1e-10)
    # the reference basis is the tangent frame up to the curvature (2nd order) terms
    J = np.einsum("nik,nkj->nij", m.frames[:, :2], m.basis_ref)
    assert np.allclose(J, np.eye(2), atol=1e-10)


def test_single_row_of_particles_is_a_clear_error(steel):
    x = np.zeros((10, 3))
    x[:, 0] = np.arange(10.0)
    with pytest.raises(ModelError, match=r"particle \d+ at \("):
        model_from_arrays(x, np.tile([0, 0, 1.0], (10, 1)), np.ones(10), 1.0, steel)


def test_neighbour_lists_are_symmetric(plate_model):
    nb = plate_model.neighbours
    assert np.array_equal(nb.owner[nb.rev], nb.idx)
    assert np.array_equal(nb.idx[nb.rev], nb.owner)


def _search_cases():
    """(positions, h) of small models: regular grids whose h puts grid distances on the
    cut-off 2 h (ties decided by rounding), a random cloud with varying h, a curved panel."""
    from sphshell.geometry import cylindrical_panel
    rng = np.random.default_rng(3)
    out = []
    for spacing in (1.0, 0.1, 200.0 / 49.0):
        X = rectangular_plate(29 * spacing, 19 * spacing, 30, 20).positions
        out += [(X, np.full(len(X), f * spacing)) for f in (1.0, 1.5, 1.3, 0.5 * np.sqrt(5.0))]
    X = rng.random((800, 3)) * [30.0, 20.0, 1.0]
    out.append((X, 1.0 + rng.random(800)))
    out.append((cylindrical_panel(40.0, 60.0, 2.0, 40, 30, axis="z").positions,
                np.full(1200, 1.3 * 80.0 / 39.0)))
    return out


@pytest.mark.parametrize("case", range(len(_search_cases())))
def test_kdtree_search_gives_the_cell_search_lists(case):
    from sphshell import neighbours as nbs
    X, h = _search_cases()[case]
    assert len(X) < nbs.COMPILED_SEARCH_FROM  # find_neighbours takes the k-d tree here
    small = nbs.find_neighbours(X, h)
    ptr, idx = nbs._cell_search(np.ascontiguousarray(X, dtype=float), h)
    rev = np.empty(len(idx), dtype=nbs.INDEX)  # by the compiled bisection (large models)
    nbs._reverse(ptr, idx, rev)
    assert len(idx) > 4 * len(X)
    for a, b in ((small.ptr, ptr), (small.idx, idx), (small.rev, rev)):
        assert a.dtype == b.dtype and np.array_equal(a, b)


def test_quadratic_weights_fall_back_to_linear_where_neighbours_are_too_few(steel):
    """gradient_order = 2 on a coarse strip (25 x 3): the corners have too few neighbours for
    the five quadratic monomials; they keep the Eq. (4)-(5) weights instead of failing, and
    the particles with enough neighbours differentiate a quadratic field exactly."""
    from sphshell.model import model_from_geometry, quadratic_gradient_weights
    from sphshell.model import MIN_CORRECTION_EIGENVALUE
    g = rectangular_plate(200.0, 10.0, 25, 3)
    m = model_from_geometry(g, 5.0, steel, gradient_order=2, integration_correction=False)
    X = m.positions
    _, eig2 = quadratic_gradient_weights(X, m.frames, m.areas, m.h, m.neighbours)
    quadratic = eig2 >= MIN_CORRECTION_EIGENVALUE
    assert 0 < np.count_nonzero(~quadratic) < m.n // 4
    corners = [int(np.argmin(np.hypot(X[:, 0] - cx, X[:, 1] - cy)))
               for cx in (0.0, 200.0) for cy in (0.0, 10.0)]
    assert not np.any(quadratic[corners])
    lin = _gradient(m, 1.0 + 0.3 * X[:, 0] - 2.0 * X[:, 1])
    assert np.allclose(lin, [0.3, -2.0], atol=1e-10)  # linear: exact everywhere
    f = 0.01 * X[:, 0] ** 2 - 0.02 * X[:, 0] * X[:, 1] + 0.05 * X[:, 1] ** 2
    exact = np.stack([0.02 * X[:, 0] - 0.02 * X[:, 1], -0.02 * X[:, 0] + 0.1 * X[:, 1]], axis=1)
    err = np.abs(_gradient(m, f) - exact).max(axis=1)
    assert np.all(err[quadratic] < 1e-9)
    assert np.all(err[~quadratic] > 1e-6)  # first order at the fallback particles
