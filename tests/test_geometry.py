"""Tests of the particle geometry generators (sphshell.geometry)."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from sphshell.geometry import (
    SurfaceGeometry,
    _grid_quads,
    _structured_quads,
    annular_plate,
    arch_strip,
    cell_area_vectors,
    cylindrical_panel,
    lumped_nodal_areas,
    nodal_areas,
    particle_spacing,
    rectangular_plate,
    spherical_cap,
)


def check_common(g: SurfaceGeometry, allow_duplicates=()):
    """Invariants every generator must satisfy."""
    n = len(g.positions)
    assert g.positions.shape == (n, 3) and g.normals.shape == (n, 3)
    assert g.areas.shape == (n,) and g.spacing.shape == (n,)
    assert g.tangents is not None and g.tangents.shape == (n, 3)
    np.testing.assert_allclose(np.linalg.norm(g.normals, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(g.tangents, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.sum(g.normals * g.tangents, axis=1), 0.0, atol=1e-12)
    assert np.all(g.areas > 0)
    assert np.all(np.isfinite(g.spacing)) and np.all(g.spacing > 0)
    # cells: valid indices, every particle used, non-degenerate, oriented along the normal
    used = np.zeros(n, bool)
    for ctype, conn in g.cells:
        assert ctype in ("quad", "triangle")
        assert conn.shape[1] == (4 if ctype == "quad" else 3)
        assert np.issubdtype(conn.dtype, np.integer)
        assert conn.min() >= 0 and conn.max() < n
        assert all(len(set(row)) == len(row) for row in conn.tolist())
        used[conn.ravel()] = True
        av = cell_area_vectors(g.positions, conn)
        assert np.all(np.linalg.norm(av, axis=1) > 0)
        for k in range(conn.shape[1]):
            assert np.all(np.sum(av * g.normals[conn[:, k]], axis=1) > 0)
    assert used.all()
    # sets: non-empty valid index arrays
    for name, idx in g.sets.items():
        assert len(idx) > 0, name
        assert np.issubdtype(idx.dtype, np.integer)
        assert idx.min() >= 0 and idx.max() < n
        assert len(np.unique(idx)) == len(idx)
    # no duplicate particles, except those explicitly allowed (slit faces)
    pairs = cKDTree(g.positions).query_pairs(1e-9 * np.ptp(g.positions, axis=0).max())
    allowed = set()
    for a, b in allow_duplicates:
        allowed |= {tuple(sorted(p)) for p in zip(g.sets[a], g.sets[b])}
    assert pairs <= allowed


def convergence(make, exact, ns):
    errs = [abs(make(n).areas.sum() - exact) / exact for n in ns]
    assert errs[0] < 0.02
    for e0, e1 in zip(errs, errs[1:]):
        assert e1 < e0 / 3.0  # second order: / 4 for each halving of the spacing
    return errs


# ------------------------------------------------------------------ existing helpers

def test_structured_quads_matches_grid_quads():
    np.testing.assert_array_equal(_structured_quads(5, 3), _grid_quads(5, 3))
    q = _structured_quads(4, 3, wrap2=True)
    assert q.max() == 11 and len(q) == 3 * 3
    q = _structured_quads(4, 3, wrap1=True)
    assert len(q) == 4 * 2 and [3, 0, 4, 7] in q.tolist()


def test_rectangular_plate_unchanged():
    g = rectangular_plate(2.0, 1.0, 5, 3)
    check_common(g)
    assert g.areas.sum() == pytest.approx(2.0)
    np.testing.assert_allclose(g.spacing, np.sqrt(0.5 * 0.5))


def test_nodal_areas_mixed_cells():
    pts = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [2, 0, 0]], float)
    cells = [("quad", np.array([[0, 1, 2, 3]])), ("triangle", np.array([[1, 4, 2]]))]
    a = nodal_areas(pts, cells)
    np.testing.assert_allclose(a, [0.25, 0.25 + 1 / 6, 0.25 + 1 / 6, 0.25, 1 / 6])
    np.testing.assert_allclose(nodal_areas(pts, cells[:1]),
                               lumped_nodal_areas(pts, cells[0][1]))


def test_particle_spacing_uniform_grid_is_h_everywhere():
    g = rectangular_plate(1.0, 1.0, 11, 11)
    np.testing.assert_allclose(particle_spacing(g.positions, g.cells), 0.1)


# ------------------------------------------------------------------ cylindrical panel

@pytest.mark.parametrize("axis", ["x", "y", "z"])
def test_cylindrical_panel(axis):
    R, L, ang = 2.0, 3.0, 1.2
    g = cylindrical_panel(R, L, ang, 13, 7, axis=axis)
    check_common(g)
    assert len(g.positions) == 13 * 7
    a = "xyz".index(axis)
    s = g.positions[:, a]
    radial = g.positions.copy()
    radial[:, a] = 0.0
    np.testing.assert_allclose(np.linalg.norm(radial, axis=1), R)
    np.testing.assert_allclose(g.normals, radial / R, atol=1e-14)  # outward
    assert s.min() == pytest.approx(0.0) and s.max() == pytest.approx(L)
    np.testing.assert_allclose(g.tangents[:, a], 0.0, atol=1e-15)  # t1 along the arc
    # arc measured from e1 (+x, or +y for axis x) towards e2 = axis x e1
    e1 = np.eye(3)[1 if axis == "x" else 0]
    e2 = np.cross(np.eye(3)[a], e1)
    theta = np.arctan2(radial @ e2, radial @ e1)
    assert theta.min() == pytest.approx(-ang / 2) and theta.max() == pytest.approx(ang / 2)
    np.testing.assert_allclose(theta[g.sets["arc0"]], -ang / 2)
    np.testing.assert_allclose(theta[g.sets["arc1"]], ang / 2)
    np.testing.assert_allclose(s[g.sets["ax0"]], 0.0, atol=1e-15)
    np.testing.assert_allclose(s[g.sets["ax1"]], L)
    assert len(g.sets["arc0"]) == 7 and len(g.sets["ax0"]) == 13
    # t1 points towards increasing theta
    d = g.positions[1] - g.positions[0]
    assert d @ g.tangents[0] > 0
    assert g.areas.sum() == pytest.approx(R * ang * L, rel=2e-3)
    assert g.areas.sum() < R * ang * L  # chords cut the arc


def test_cylindrical_panel_area_converges():
    R, L, ang = 1.0, 2.0, 2.0
    convergence(lambda n: cylindrical_panel(R, L, ang, n, 4), R * ang * L, [5, 9, 17, 33])


def test_closed_cylinder_wraps():
    g = cylindrical_panel(1.0, 1.0, 2 * np.pi, 24, 5)
    check_common(g)
    assert len(g.positions) == 24 * 5 and set(g.sets) == {"ax0", "ax1"}
    assert len(g.cells[0][1]) == 24 * 4
    edge = np.isin(np.arange(120), np.r_[g.sets["ax0"], g.sets["ax1"]])
    np.testing.assert_allclose(g.areas, g.areas[~edge][0] * np.where(edge, 0.5, 1.0))
    assert g.areas.sum() == pytest.approx(2 * np.pi, rel=0.02)


# ------------------------------------------------------------------ arch strip

def test_arch_strip_semicircle():
    R, w = 1.5, 0.4
    g = arch_strip(R, np.pi, w, 47, 5)
    check_common(g)
    p = g.positions
    assert len(p) == 47 * 5
    np.testing.assert_allclose(np.hypot(p[:, 0], p[:, 2]), R)
    np.testing.assert_allclose(g.normals, p * [1, 0, 1] / R, atol=1e-14)
    assert np.all(g.normals[:, 2] >= -1e-15)
    np.testing.assert_allclose(p[g.sets["end0"]][:, [0, 2]], [[-R, 0]] * 5, atol=1e-14)
    np.testing.assert_allclose(p[g.sets["end1"]][:, [0, 2]], [[R, 0]] * 5, atol=1e-14)
    np.testing.assert_allclose(p[g.sets["crown"]][:, [0, 2]], [[0, R]] * 5, atol=1e-14)
    np.testing.assert_allclose(p[g.sets["edge0"], 1], -w / 2)
    np.testing.assert_allclose(p[g.sets["edge1"], 1], w / 2)
    assert len(g.sets["edge0"]) == 47 and len(g.sets["crown"]) == 5
    np.testing.assert_allclose(g.tangents[:, 1], 0.0)
    np.testing.assert_allclose(g.tangents[g.sets["crown"]], [[1, 0, 0]] * 5, atol=1e-14)
    assert g.areas.sum() == pytest.approx(R * np.pi * w, rel=1e-3)


def test_arch_strip_options():
    g = arch_strip(1.0, 2.0, 1.0, 10, 3, centered=False)
    check_common(g)
    assert g.positions[:, 1].min() == 0.0 and g.positions[:, 1].max() == 1.0
    # even n_arc: the crown line is the one just on the end0 side of the crown
    phi = np.arctan2(g.positions[:, 0], g.positions[:, 2])
    assert np.all(phi[g.sets["crown"]] < 0)
    assert np.allclose(phi[g.sets["crown"]], -1.0 / 9)


def test_arch_strip_area_converges():
    convergence(lambda n: arch_strip(1.0, np.pi, 0.3, n, 3), np.pi * 0.3, [7, 13, 25, 49])


# ------------------------------------------------------------------ annular plate

def test_annular_plate_closed():
    ri, ro = 6.0, 10.0
    g = annular_plate(ri, ro, 5, 40)
    check_common(g)
    r = np.linalg.norm(g.positions[:, :2], axis=1)
    np.testing.assert_allclose(g.positions[:, 2], 0.0)
    np.testing.assert_allclose(g.normals, [[0, 0, 1]] * len(r))
    np.testing.assert_allclose(r[g.sets["inner"]], ri)
    np.testing.assert_allclose(r[g.sets["outer"]], ro)
    np.testing.assert_allclose(g.tangents, g.positions / r[:, None], atol=1e-14)
    assert set(g.sets) == {"inner", "outer"}
    assert len(g.cells[0][1]) == 4 * 40  # wraps around
    assert g.areas.sum() == pytest.approx(np.pi * (ro**2 - ri**2), rel=5e-3)


def test_annular_plate_slit():
    ri, ro = 6.0, 10.0
    g = annular_plate(ri, ro, 5, 41, slit=True)
    check_common(g, allow_duplicates=[("slit0", "slit1")])
    assert len(g.positions) == 5 * 41 and len(g.cells[0][1]) == 4 * 40
    s0, s1 = g.sets["slit0"], g.sets["slit1"]
    np.testing.assert_array_equal(g.positions[s0], g.positions[s1])  # exact duplicates
    np.testing.assert_allclose(g.positions[s0][:, 1], 0.0)
    assert np.all(g.positions[s0][:, 0] > 0)  # along the +x radius
    # the slit faces are not connected by any cell
    for q in g.cells[0][1]:
        assert not (set(q) & set(s0) and set(q) & set(s1))
    # same total area as the closed ring with the same number of cells around
    closed = annular_plate(ri, ro, 5, 40)
    assert g.areas.sum() == pytest.approx(closed.areas.sum(), rel=1e-12)
    # slit-face particles carry half the area of their closed-ring counterparts
    np.testing.assert_allclose(g.areas[s0] + g.areas[s1], closed.areas[:5], rtol=1e-12)


def test_annular_plate_area_converges():
    convergence(lambda n: annular_plate(1.0, 2.0, n, 24 * (n - 1) + 1, slit=True),
                3 * np.pi, [3, 5, 9, 17])


# ------------------------------------------------------------------ spherical cap

@pytest.mark.parametrize("uniform", [False, True])
def test_spherical_cap_with_pole(uniform):
    R, alpha = 10.0, np.pi / 2
    g = spherical_cap(R, alpha, 13, 48, uniform=uniform)
    check_common(g)
    p = g.positions
    np.testing.assert_allclose(np.linalg.norm(p, axis=1), R)
    np.testing.assert_allclose(g.normals, p / R, atol=1e-14)
    assert set(g.sets) == {"rim", "pole"}
    np.testing.assert_allclose(p[g.sets["pole"]], [[0, 0, R]])
    np.testing.assert_allclose(p[g.sets["rim"], 2], 0.0, atol=1e-12)
    assert len(g.sets["rim"]) == 48
    # t1 along the meridian, away from the pole (z decreases)
    assert np.all(g.tangents[1:, 2] < 0)
    assert np.sum(p[:, 2] == R) == 1  # one pole particle
    exact = 2 * np.pi * R**2 * (1 - np.cos(alpha))
    assert g.areas.sum() == pytest.approx(exact, rel=0.01)
    if uniform:  # quasi-uniform: spacing varies little
        assert g.spacing.max() / g.spacing.min() < 1.6
        assert g.cells[0][0] == "triangle" and len(g.cells) == 1
    else:
        assert [t for t, _ in g.cells] == ["triangle", "quad"]
        assert len(g.cells[0][1]) == 48 and len(g.positions) == 1 + 12 * 48


@pytest.mark.parametrize("uniform", [False, True])
def test_spherical_cap_with_hole(uniform):
    R, alpha, hole = 10.0, np.pi / 2, np.radians(18)
    g = spherical_cap(R, alpha, 9, 64, hole_angle=hole, uniform=uniform)
    check_common(g)
    p = g.positions
    assert set(g.sets) == {"rim", "hole"}
    np.testing.assert_allclose(p[g.sets["hole"], 2], R * np.cos(hole))
    np.testing.assert_allclose(p[g.sets["rim"], 2], 0.0, atol=1e-12)
    np.testing.assert_allclose(g.normals, p / R, atol=1e-14)
    exact = 2 * np.pi * R**2 * (np.cos(hole) - np.cos(alpha))
    assert g.areas.sum() == pytest.approx(exact, rel=0.01)


@pytest.mark.parametrize("uniform", [False, True])
@pytest.mark.parametrize("hole", [0.0, 0.3])
def test_spherical_cap_area_converges(uniform, hole):
    alpha = 2.0  # beyond the hemisphere
    exact = 2 * np.pi * (np.cos(hole) - np.cos(alpha))
    convergence(lambda n: spherical_cap(1.0, alpha, n, 4 * (n - 1), hole_angle=hole,
                                        uniform=uniform), exact, [9, 17, 33])


def test_spherical_cap_beyond_hemisphere():
    g = spherical_cap(1.0, 2.0, 11, 40, uniform=True)
    check_common(g)
    assert g.positions[g.sets["rim"], 2].max() == pytest.approx(np.cos(2.0))


# ------------------------------------------------------------------ input checks

@pytest.mark.parametrize("call", [
    lambda: cylindrical_panel(1.0, 1.0, 1.0, 1, 3),
    lambda: cylindrical_panel(1.0, 1.0, 7.0, 4, 3),
    lambda: cylindrical_panel(1.0, 1.0, 1.0, 4, 3, axis="w"),
    lambda: arch_strip(1.0, 0.0, 1.0, 5, 3),
    lambda: annular_plate(2.0, 1.0, 3, 8),
    lambda: annular_plate(0.0, 1.0, 3, 8),
    lambda: annular_plate(1.0, 2.0, 3, 2),
    lambda: spherical_cap(1.0, np.pi, 5, 8),
    lambda: spherical_cap(1.0, 1.0, 5, 8, hole_angle=1.0),
    lambda: spherical_cap(1.0, 1.0, 5, 2.5),
])
def test_bad_input(call):
    with pytest.raises(ValueError):
        call()


def test_closed_annulus_is_stored_banded():
    """The closed ring's node lines are interleaved from both ends (line k/2 at even k,
    n_circ - 1 - (k-1)/2 at odd k), so its neighbour lists are banded: many chunks for the
    parallel hourglass pass, and no warning."""
    import warnings

    from sphshell.material import ElasticMaterial
    from sphshell.model import model_from_geometry
    n_r, n_c = 40, 150
    g = annular_plate(10.0, 50.0, n_r, n_c)
    theta = np.mod(np.arctan2(g.positions[::n_r, 1], g.positions[::n_r, 0]), 2 * np.pi)
    k = np.arange(n_c)
    line = np.where(k % 2 == 0, k // 2, n_c - 1 - k // 2)
    np.testing.assert_allclose(theta, 2 * np.pi * line / n_c, atol=1e-12)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        m = model_from_geometry(g, 1.0, ElasticMaterial(210000.0, 0.3, 7.85e-9))
    assert len(m.neighbours.chunks) - 1 >= 10
