"""Tests of surface mesh reading and writing (sphshell.mesh)."""

import warnings

import meshio
import numpy as np
import pytest

from sphshell.geometry import arch_strip, cylindrical_panel, rectangular_plate, spherical_cap
from sphshell.mesh import read_surface_mesh, write_quad_mesh

# A 2 x 1 m plate of 2 x 2 S4R quads (nodes 1..9, non-contiguous labels via node 100, an
# unused reference node), with node and element sets.
PLATE_INP = """\
*HEADING
hand-written test plate
** a comment
*NODE
1, 0.0, 0.0, 0.0
2, 1.0, 0.0, 0.0
3, 2.0, 0.0, 0.0
4, 0.0, 0.5, 0.0
100, 5.0, 5.0, 5.0
5, 1.0, 0.5, 0.0
6, 2.0, 0.5, 0.0
7, 0.0, 1.0, 0.0
8, 1.0, 1.0, 0.0
9, 2.0, 1.0, 0.0
*ELEMENT, TYPE=S4R, ELSET=PLATE
11, 1, 2, 5, 4
12, 2, 3, 6, 5
13, 4, 5, 8, 7
14, 5, 6, 9, 8
*NSET, NSET=CLAMPED
1, 4, 7
*NSET, NSET=BOTTOM, GENERATE
1, 3, 1
*NSET, NSET=REF
100
*ELSET, ELSET=RIGHT
12, 14
*MATERIAL, NAME=STEEL
*ELASTIC
210000., 0.3
"""

# Gmsh 2.2: a 2 x 1 plate of two quads (tags 1, 2), a physical line on the left edge, a
# physical point at a corner, and a geometry point (node 7) used by no element.
PLATE_MSH22 = """\
$MeshFormat
2.2 0 8
$EndMeshFormat
$PhysicalNames
3
0 10 "load"
1 20 "clamped"
2 30 "plate"
$EndPhysicalNames
$Nodes
7
1 0 0 0
2 1 0 0
3 2 0 0
4 0 1 0
5 1 1 0
6 2 1 0
7 9 9 9
$EndNodes
$Elements
4
1 15 2 10 1 6
2 1 2 20 4 1 4
3 3 2 30 1 1 2 5 4
4 3 2 30 1 2 3 6 5
$EndElements
"""

# Gmsh 4.1: the same plate with entities.
PLATE_MSH41 = """\
$MeshFormat
4.1 0 8
$EndMeshFormat
$PhysicalNames
3
0 3 "corner"
1 1 "clamped"
2 2 "plate"
$EndPhysicalNames
$Entities
1 1 1 0
1 0 0 0 1 3
1 0 0 0 0 1 0 1 1 0
1 0 0 0 2 1 0 1 2 0
$EndEntities
$Nodes
3 7 1 7
0 1 0 1
7
5 5 5
1 1 0 2
1
2
0 0 0
0 1 0
2 1 0 4
3
4
5
6
1 0 0
1 1 0
2 0 0
2 1 0
$EndNodes
$Elements
3 4 1 4
0 1 15 1
4 1
1 1 1 1
3 1 2
2 1 3 2
1 1 3 4 2
2 3 5 6 4
$EndElements
"""


def write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_read_abaqus_plate(tmp_path):
    g, node_map = read_surface_mesh(write(tmp_path, "plate.inp", PLATE_INP),
                                    return_node_map=True)
    assert len(g.positions) == 9  # node 100 dropped
    np.testing.assert_array_equal(node_map, [0, 1, 2, 3, 5, 6, 7, 8, 9])
    assert g.areas.sum() == pytest.approx(2.0)
    np.testing.assert_allclose(g.areas[4], 0.5)  # interior node: 4 quarters of 0.5
    np.testing.assert_allclose(g.normals, [[0, 0, 1]] * 9)
    np.testing.assert_allclose(g.tangents, [[1, 0, 0]] * 9)
    assert g.cells[0][0] == "quad" and g.cells[0][1].shape == (4, 4)
    np.testing.assert_array_equal(g.sets["CLAMPED"], [0, 3, 6])
    np.testing.assert_array_equal(g.sets["BOTTOM"], [0, 1, 2])
    np.testing.assert_array_equal(g.sets["RIGHT"], [1, 2, 4, 5, 7, 8])
    np.testing.assert_array_equal(g.sets["PLATE"], np.arange(9))
    assert len(g.sets["REF"]) == 0  # the reference node is not a particle
    np.testing.assert_allclose(g.spacing[4], 0.75)  # mean of 1, 1, 0.5, 0.5


def test_read_abaqus_mixed_and_quadratic(tmp_path):
    # one S8R quad (mid-side nodes dropped) and two S3 triangles, a cylinder-free flat mesh
    text = """*NODE
1, 0, 0, 0
2, 2, 0, 0
3, 2, 2, 0
4, 0, 2, 0
5, 1, 0, 0
6, 2, 1, 0
7, 1, 2, 0
8, 0, 1, 0
9, 3, 0, 0
10, 3, 2, 0
*ELEMENT, TYPE=S8R
1, 1, 2, 3, 4, 5, 6, 7, 8
*ELEMENT, TYPE=S3
2, 2, 9, 10
3, 2, 10, 3
*ELSET, ELSET=TRIS
2, 3
"""
    g, node_map = read_surface_mesh(write(tmp_path, "mixed.inp", text), return_node_map=True)
    assert len(g.positions) == 6
    np.testing.assert_array_equal(node_map, [0, 1, 2, 3, 8, 9])
    assert sorted(t for t, _ in g.cells) == ["quad", "triangle"]
    assert g.areas.sum() == pytest.approx(6.0)
    np.testing.assert_allclose(g.normals, [[0, 0, 1]] * 6)
    np.testing.assert_array_equal(g.sets["TRIS"], [1, 2, 4, 5])


def test_collapsed_quad_becomes_triangle(tmp_path):
    text = """*NODE
1, 0, 0, 0
2, 1, 0, 0
3, 0, 1, 0
4, 5, 5, 5
*ELEMENT, TYPE=S4R
1, 1, 2, 3, 3
2, 1, 4, 1, 4
"""
    g = read_surface_mesh(write(tmp_path, "collapsed.inp", text))
    assert len(g.cells) == 1 and g.cells[0][0] == "triangle"  # element 2 dropped
    assert len(g.positions) == 3
    assert g.areas.sum() == pytest.approx(0.5)


def test_read_gmsh22_physical_groups(tmp_path):
    g, node_map = read_surface_mesh(write(tmp_path, "plate.msh", PLATE_MSH22),
                                    return_node_map=True)
    assert len(g.positions) == 6  # node 7 dropped
    np.testing.assert_array_equal(node_map, np.arange(6))
    assert g.areas.sum() == pytest.approx(2.0)
    np.testing.assert_allclose(g.normals, [[0, 0, 1]] * 6)
    np.testing.assert_array_equal(g.sets["clamped"], [0, 3])
    np.testing.assert_array_equal(g.sets["load"], [5])
    np.testing.assert_array_equal(g.sets["plate"], np.arange(6))


def test_read_gmsh41_physical_groups(tmp_path):
    g, node_map = read_surface_mesh(write(tmp_path, "plate41.msh", PLATE_MSH41),
                                    return_node_map=True)
    assert len(g.positions) == 6
    assert g.areas.sum() == pytest.approx(2.0)
    np.testing.assert_allclose(g.normals, [[0, 0, 1]] * 6)
    np.testing.assert_array_equal(g.sets["corner"], [0])
    np.testing.assert_array_equal(g.sets["clamped"], [0, 1])
    np.testing.assert_array_equal(g.sets["plate"], np.arange(6))
    assert not any(k.startswith("gmsh:") for k in g.sets)


@pytest.mark.parametrize("fmt", ["gmsh22", "gmsh"])  # MSH 2.2 and 4.1 written by meshio
def test_read_gmsh_written_by_meshio(tmp_path, fmt):
    c = cylindrical_panel(1.0, 2.0, 1.0, 9, 5)
    quads = c.cells[0][1]
    mesh = meshio.Mesh(c.positions, [("quad", quads)],
                       cell_data={"gmsh:physical": [np.ones(len(quads), int)],
                                  "gmsh:geometrical": [np.ones(len(quads), int)]},
                       field_data={"panel": np.array([1, 2])})
    path = tmp_path / "panel.msh"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        meshio.write(path, mesh, file_format=fmt, binary=False)
    g = read_surface_mesh(path)
    np.testing.assert_allclose(g.positions, c.positions)
    np.testing.assert_allclose(g.areas, c.areas, rtol=1e-12)
    if fmt == "gmsh22":  # meshio's MSH 4.1 writer writes no $Entities: groups are lost
        assert len(g.sets["panel"]) == len(c.positions)


@pytest.mark.parametrize("ext", ["inp", "msh", "vtk", "vtu"])
def test_write_read_roundtrip_formats(tmp_path, ext):
    c = cylindrical_panel(2.0, 1.0, 1.5, 11, 4, axis="y")
    path = tmp_path / f"panel.{ext}"
    write_quad_mesh(path, c.positions, c.cells[0][1], c.sets)
    g = read_surface_mesh(path)
    np.testing.assert_allclose(g.positions, c.positions, rtol=0, atol=1e-15)
    np.testing.assert_allclose(g.areas, c.areas, rtol=1e-13)
    for name, idx in c.sets.items():
        np.testing.assert_array_equal(g.sets[name], np.sort(idx))
    assert np.all(np.sum(g.normals * c.normals, axis=1) > 0.99)


def test_arch_strip_roundtrip(tmp_path):
    """The paper's 5 x 47 arch mesh written as Abaqus .inp reads back as the generator's grid."""
    R, w, n_arc, n_w = 100.0, 20.0, 47, 5
    a = arch_strip(R, np.pi, w, n_arc, n_w)
    path = tmp_path / "arch.inp"
    write_quad_mesh(path, a.positions, a.cells[0][1], a.sets)
    text = path.read_text()
    assert "TYPE=S4R" in text and "*NSET, NSET=crown" in text
    g = read_surface_mesh(path)
    np.testing.assert_array_equal(g.positions, a.positions)
    np.testing.assert_allclose(g.areas, a.areas, rtol=1e-14)
    np.testing.assert_allclose(g.spacing, a.spacing, rtol=1e-14)
    np.testing.assert_array_equal(g.cells[0][1], a.cells[0][1])
    for name, idx in a.sets.items():
        np.testing.assert_array_equal(g.sets[name], np.sort(idx))
    np.testing.assert_array_equal(g.sets["SHELL"], np.arange(len(a.positions)))
    # normals and t1: exact away from the arch ends; at the ends the averaged normal is the
    # end cell's, tilted by half the cell angle
    ends = np.r_[a.sets["end0"], a.sets["end1"]]
    inner = np.setdiff1d(np.arange(len(a.positions)), ends)
    np.testing.assert_allclose(g.normals[inner], a.normals[inner], atol=1e-13)
    np.testing.assert_allclose(g.tangents[inner], a.tangents[inner], atol=1e-13)
    half_cell = 0.5 * np.pi / (n_arc - 1)
    cos = np.clip(np.sum(g.normals[ends] * a.normals[ends], axis=1), -1, 1)
    np.testing.assert_allclose(np.arccos(cos), half_cell, rtol=1e-6)
    # with the exact normal function the round trip is exact everywhere
    g2 = read_surface_mesh(path, normals=lambda p: p * [1.0, 0.0, 1.0])
    np.testing.assert_allclose(g2.normals, a.normals, atol=1e-14)
    np.testing.assert_allclose(g2.tangents, a.tangents, atol=1e-13)


def test_triangles_roundtrip_spherical_cap(tmp_path):
    s = spherical_cap(1.0, np.pi / 2, 9, 32)
    path = tmp_path / "cap.vtu"
    meshio.write(path, meshio.Mesh(s.positions, s.cells))
    g = read_surface_mesh(path)
    np.testing.assert_allclose(g.areas, s.areas, rtol=1e-12)
    np.testing.assert_allclose(g.positions, s.positions)
    assert np.all(np.sum(g.normals * s.normals, axis=1) > np.cos(np.pi / 16))
    np.testing.assert_allclose(g.normals[0], [0, 0, 1], atol=1e-14)  # pole
    assert g.areas.sum() == pytest.approx(2 * np.pi, rel=0.02)


def test_inconsistent_orientation_is_fixed(tmp_path):
    c = cylindrical_panel(1.0, 1.0, 1.0, 5, 4)
    quads = c.cells[0][1].copy()
    quads[1::2] = quads[1::2, ::-1]  # flip every other cell
    path = tmp_path / "flipped.vtu"
    meshio.write(path, meshio.Mesh(c.positions, [("quad", quads)]))
    with pytest.warns(UserWarning, match="flipped"):
        g = read_surface_mesh(path)
    assert np.all(np.sum(g.normals * c.normals, axis=1) > 0.99)  # the first cell's side
    with pytest.raises(ValueError, match="normal is undefined"):
        read_surface_mesh(path, orient=False)  # interior normals cancel out


def test_no_surface_cells(tmp_path):
    text = """*NODE
1, 0, 0, 0
2, 1, 0, 0
*ELEMENT, TYPE=B31
1, 1, 2
"""
    path = write(tmp_path, "beam.inp", text)
    with pytest.raises(ValueError, match="no surface cells") as err:
        read_surface_mesh(path)
    assert "beam.inp" in str(err.value)


@pytest.mark.parametrize("name,text", [("mesh.xyz", "1 2 3\n"),
                                       ("broken.msh", "not a gmsh file\n"),
                                       ("broken.inp", "*NODE\n1, 0, 0\n*ELEMENT, TYPE=XYZ9\n"
                                                      "1, 1\n")])
def test_unreadable(tmp_path, name, text):
    path = write(tmp_path, name, text)
    with pytest.raises(ValueError, match="cannot read") as err:
        read_surface_mesh(path)
    assert name in str(err.value)


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="nothere.inp"):
        read_surface_mesh(tmp_path / "nothere.inp")


def test_write_quad_mesh_checks(tmp_path):
    pts = np.zeros((4, 3))
    with pytest.raises(ValueError):
        write_quad_mesh(tmp_path / "a.inp", pts, np.array([[0, 1, 2, 4]]))
    with pytest.raises(ValueError):
        write_quad_mesh(tmp_path / "a.inp", pts, np.array([[0, 1, 2]]))
    with pytest.raises(ValueError):
        write_quad_mesh(tmp_path / "a.inp", pts, np.array([[0, 1, 2, 3]]), {"s": [7]})


def test_write_quad_mesh_2d_points(tmp_path):
    pts = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
    path = tmp_path / "sq.inp"
    write_quad_mesh(path, pts, np.array([[0, 1, 2, 3]]), {"left": [0, 3]})
    g = read_surface_mesh(path)
    assert g.areas.sum() == pytest.approx(1.0)
    np.testing.assert_array_equal(g.sets["left"], [0, 3])


def test_a_scrambled_node_order_is_renumbered_banded(tmp_path):
    """A 80 x 60 plate (4 800 nodes) written with its nodes in random order reads back in
    reverse Cuthill-McKee order: node_map maps it to the file, the sets follow, and the
    neighbour lists are banded enough for many chunks of the parallel hourglass pass."""
    from sphshell.material import ElasticMaterial
    from sphshell.model import model_from_geometry
    from sphshell.neighbours import PARALLEL_FROM

    nx, ny = 80, 60
    assert nx * ny >= PARALLEL_FROM
    p = rectangular_plate(79.0, 59.0, nx, ny)
    perm = np.random.default_rng(5).permutation(nx * ny)  # file node k is grid node perm[k]
    where = np.empty_like(perm)
    where[perm] = np.arange(len(perm))
    path = tmp_path / "scrambled.inp"
    write_quad_mesh(path, p.positions[perm], where[p.cells[0][1]],
                    {"x0": where[p.sets["x0"]]})
    g, node_map = read_surface_mesh(path, return_node_map=True)
    assert sorted(node_map) == list(range(nx * ny)) and not np.array_equal(node_map,
                                                                           np.arange(nx * ny))
    np.testing.assert_array_equal(g.positions, p.positions[perm][node_map])
    np.testing.assert_allclose(np.sort(g.positions[g.sets["x0"], 1]), np.arange(60.0))
    np.testing.assert_allclose(g.positions[g.sets["x0"], 0], 0.0)
    # every node is kept, so a particle's place in the file's node order is its file node
    np.testing.assert_array_equal(g.file_order, node_map)
    # the sets list their particles in the file's node order ("index within the set")
    np.testing.assert_array_equal(node_map[g.sets["x0"]], np.sort(where[p.sets["x0"]]))
    # a CSV imperfection's rows are in the file's node order
    import types

    from sphshell.build import apply_imperfections
    from sphshell.case import ImperfectionSpec
    rows = np.zeros((nx * ny, 3))
    rows[:, 2] = 1e-3 * np.arange(nx * ny)  # dz = 1e-3 x file node number
    np.savetxt(tmp_path / "imp.csv", rows, delimiter=",")
    case = types.SimpleNamespace(imperfections=[ImperfectionSpec(type="file", file="imp.csv")])
    g2 = apply_imperfections(case, g, tmp_path / "case.toml")
    np.testing.assert_allclose(g2.positions[:, 2], 1e-3 * node_map, atol=1e-12)
    m = model_from_geometry(g, 1.0, ElasticMaterial(210000.0, 0.3, 7.85e-9))
    assert len(m.neighbours.chunks) - 1 >= 10
    # in the file's order the lists are not banded: one chunk, a serial hourglass pass
    from sphshell.neighbours import find_neighbours
    assert len(find_neighbours(p.positions[perm], m.h[np.argsort(node_map)]).chunks) - 1 <= 2


def test_a_model_in_an_unbanded_order_is_warned_about():
    from sphshell.material import ElasticMaterial
    from sphshell.model import model_from_arrays

    p = rectangular_plate(79.0, 59.0, 80, 60)
    perm = np.random.default_rng(5).permutation(len(p.positions))
    with pytest.warns(UserWarning, match="not banded"):
        model_from_arrays(p.positions[perm], p.normals[perm], p.areas[perm], 1.0,
                          ElasticMaterial(210000.0, 0.3, 7.85e-9), spacing=p.spacing[perm])
