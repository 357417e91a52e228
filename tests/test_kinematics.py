"""Strain measures and resultants (Eqs. 11-19): rigid motions, membrane and bending patches."""

import numpy as np
import pytest

from sphshell import kernels
from sphshell.explicit import Mechanics, internal_forces
from sphshell.geometry import rectangular_plate
from sphshell.model import model_from_geometry


GAMMA_BOUND = 0.5  # max |gamma| / (h / R) of the rolled strip, see below


def _mech(model, hourglass=0.05):
    return Mechanics(model, model.mass, model.rotary_inertia, hourglass, 0.0)


@pytest.mark.parametrize("name", ["plate_model", "panel_model"])
def test_rigid_motion_gives_zero_strain_and_force(name, request):
    m = request.getfixturevalue(name)
    mech = _mech(m)
    axis = np.array([1.0, -2.0, 0.7])
    R = kernels.rodrigues(*(0.5 * np.pi * axis / np.linalg.norm(axis)))  # 90 degrees
    x = m.positions @ R.T + np.array([3.0, -1.0, 8.0])
    ws = internal_forces(mech, x, m.normals @ R.T)
    scale = m.material.E * float(m.thickness.max()) * float(m.spacing.max())
    assert np.max(np.abs(ws.strains)) < 1e-12
    assert np.max(np.abs(ws.f_cons)) < 1e-10 * scale
    assert np.max(np.abs(ws.tau)) < 1e-10 * scale * float(m.spacing.max())
    assert np.sum(ws.energy) + np.sum(ws.e_hg) < 1e-18 * scale * m.n


def test_uniform_stretch_gives_exact_membrane_resultant(plate_model):
    m = plate_model
    ex, ey = 2e-3, -1e-3
    x = m.positions.copy()
    x[:, 0] *= 1 + ex
    x[:, 1] *= 1 + ey
    ws = internal_forces(_mech(m), x, m.normals)
    E, nu, t = m.material.E, m.material.nu, 2.0
    gx, gy = ex + ex ** 2 / 2, ey + ey ** 2 / 2  # Green-Lagrange
    C = E * t / (1 - nu ** 2)
    assert np.allclose(ws.resultants[:, 0], C * (gx + nu * gy), rtol=1e-9)
    assert np.allclose(ws.resultants[:, 1], C * (gy + nu * gx), rtol=1e-9)
    assert np.allclose(ws.resultants[:, 2:], 0.0, atol=1e-6)
    assert np.sum(ws.e_hg) < 1e-12 * np.sum(ws.energy)


@pytest.mark.parametrize("order, integration", [(1, False), (1, True), (2, True)])
def test_pure_bending_of_a_strip_gives_exact_moment(steel, order, integration):
    """Roll a flat strip onto a cylinder of radius R (cylindrical bending, kappa22 = 0).

    The moments are exact at every particle with both gradient orders; the transverse shear
    is exact everywhere with quadratic-consistent gradients, but only away from the boundary
    (beyond the kernel support) with the linear (Randles-Libersky) correction, whose one-sided
    gradient of the curved mid-surface is first-order accurate there. The integration
    correction keeps linear (order 1) or quadratic (order 2) exactness but changes the weights
    of the particles within two kernel radii of the boundary, where the symmetric stencils
    of order 1 were exact for the quadratic field: there the shear strain is first order, of
    the size it has at the boundary particles anyway (max |gamma| 0.474 h / R with the
    correction, 0.480 h / R without, both at the boundary).
    """
    g = rectangular_plate(40.0, 10.0, 41, 11)
    t = 1.0
    m = model_from_geometry(g, t, steel, gradient_order=order,
                            integration_correction=integration)
    R = 500.0
    X = m.positions
    phi = X[:, 0] / R
    x = np.stack([R * np.sin(phi), X[:, 1], R * (1 - np.cos(phi))], axis=1)
    d = np.stack([-np.sin(phi), np.zeros_like(phi), np.cos(phi)], axis=1)
    ws = internal_forces(_mech(m), x, d)
    D = steel.E * t ** 3 / (12 * (1 - steel.nu ** 2))
    # kappa = a1 . d,1 = -1/R exactly for the continuous field; SPH error O(h^2/R^2)
    assert np.allclose(ws.resultants[:, 3], -D / R, rtol=1e-4)
    assert np.allclose(ws.resultants[:, 4], -steel.nu * D / R, rtol=1e-4)
    X = m.positions
    r = 2 * m.h.max()
    inner = (X[:, 0] > r) & (X[:, 0] < 40 - r) & (X[:, 1] > r) & (X[:, 1] < 10 - r)
    check = np.ones(m.n, bool) if order == 2 else inner
    if order == 1 and integration:
        gamma = ws.resultants[:, 6:] / (steel.shear_factor * steel.G * t)
        assert np.max(np.abs(gamma)) < GAMMA_BOUND * m.h.max() / R
        check = np.zeros(m.n, bool)
    assert np.allclose(ws.resultants[check, 6:], 0.0, atol=1e-3 * D / R)
    # inextensional up to the O(h^2/R^2) interpolation error of the circular arc
    assert np.max(np.abs(ws.strains[check | (order == 1 and integration), :3])) < 1e-5


def _strong_bending_errors(steel, nx, ny, kappa):
    """Interior particles of the Euler column's strip (200 x 10 mm, nx x ny) rolled to the
    curvature kappa: relative error of kappa11, and the membrane strain eps11 (exactly 0)."""
    m = model_from_geometry(rectangular_plate(200.0, 10.0, nx, ny), 5.0, steel)
    s = m.positions[:, 0]
    x = np.stack([np.sin(kappa * s) / kappa, m.positions[:, 1], (1 - np.cos(kappa * s)) / kappa],
                 axis=1)
    d = np.stack([-np.sin(kappa * s), np.zeros_like(s), np.cos(kappa * s)], axis=1)
    ws = internal_forces(_mech(m, 0.0), x, d)
    inner = (s > 30.0) & (s < 170.0)
    return (float(np.mean(np.abs(ws.strains[inner, 3]))) / kappa - 1.0,
            float(np.mean(ws.strains[inner, 0])))


def test_strong_bending_errors_fall_as_the_spacing_squared(steel):
    """Where the column's static path is soft at large shortening (50 x 5: -2.26 % against the
    elastica at 60 mm, -0.8 % of it discretisation): at the elastica's largest curvature there,
    kappa = 0.0437 / mm (kappa dx = 0.18 along the 50-particle length), the corrected gradients
    of the rolled-up x and d carry their cubic truncation error. The curvature reads about 1 %
    low and a membrane strain of -5.3e-3 appears (the real one under the 25.5 kN load is
    -2.4e-3), so the strip bends with less moment and stretches where it is curved, both soft;
    both fall as the spacing squared (measured ratio 4.1-4.4 at 100 x 10)."""
    k50, e50 = _strong_bending_errors(steel, 50, 5, 0.0437)
    k100, e100 = _strong_bending_errors(steel, 100, 10, 0.0437)
    assert -0.012 < k50 < -0.009 and -6e-3 < e50 < -4.5e-3  # measured -1.04 %, -5.30e-3
    assert k50 / k100 > 3.5 and e50 / e100 > 3.5


def test_forces_are_the_derivative_of_the_energy(panel_model):
    """Variationally consistent form: f = -dPi/dx (directional derivative check)."""
    m = panel_model
    mech = _mech(m, hourglass=0.1)
    rng = np.random.default_rng(1)
    x = m.positions + 0.05 * rng.standard_normal(m.positions.shape)
    d = m.normals.copy()
    u = rng.standard_normal(x.shape)
    ws = internal_forces(mech, x, d)
    work = float(np.sum(ws.f_cons * u))
    eps = 1e-6
    e = []
    for s in (1, -1):
        w2 = internal_forces(mech, x + s * eps * u, d)
        e.append(np.sum(w2.energy) + np.sum(w2.e_hg))
    assert -(e[0] - e[1]) / (2 * eps) == pytest.approx(work, rel=1e-6)
    # moments: rotate each director by eps * theta
    th = rng.standard_normal(x.shape)
    th -= np.sum(th * d, 1, keepdims=True) * d
    ws = internal_forces(mech, x, d)
    work = float(np.sum(ws.tau * th))
    e = []
    for s in (1, -1):
        dd = np.array([kernels.rodrigues(*(s * eps * th[i])) @ d[i] for i in range(m.n)])
        w2 = internal_forces(mech, x, dd)
        e.append(np.sum(w2.energy) + np.sum(w2.e_hg))
    assert -(e[0] - e[1]) / (2 * eps) == pytest.approx(work, rel=1e-6)


@pytest.mark.parametrize("angle", [0.0, 1e-9, 1e-3, 1.0, 3.0, np.pi - 1e-5, np.pi - 1e-7,
                                   np.pi - 1e-8, np.pi])
@pytest.mark.parametrize("axis", [(1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0),
                                  (0.3, -0.5, 0.8), (-0.7, 0.7, 0.1)])
def test_rotation_vector_inverts_rodrigues(angle, axis):
    # every branch of the inverse, to about the rounding of R's entries: small angles, the
    # general case, and near pi (axis from the symmetric part); at pi itself both signs are
    # the same rotation
    t = angle * np.array(axis) / np.linalg.norm(axis)
    w = np.array(kernels.rotation_vector(kernels.rodrigues(*t)))
    err = np.linalg.norm(w - t)
    if angle == np.pi:
        err = min(err, np.linalg.norm(w + t))
    assert err < 1e-9
