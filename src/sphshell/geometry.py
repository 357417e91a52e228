"""Particle geometries on a shell mid-surface.

A generator returns a :class:`SurfaceGeometry`: particle positions on the mid-surface, unit
normals, the mid-surface area each particle represents (lumped nodal areas of the generating
quadrilateral grid), a preferred first tangent direction per particle (so that the local frame
{t1, t2, n} of Eq. (13) is aligned with the structure), the surface connectivity (for ParaView),
and named particle sets (edges).

Particles sit at the nodes of a structured grid, as in the paper (Sec. 5.2: "only the nodes of
the mesh are kept"); the area of a particle is the sum of a quarter of each adjacent cell's area.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class SurfaceGeometry:
    """Particles on a mid-surface, with what is needed to build a model and to draw it.

    positions: (n, 3) reference mid-surface positions
    normals: (n, 3) unit normals of the mid-surface
    areas: (n,) mid-surface area represented by each particle
    tangents: (n, 3) preferred first tangent direction t1 (projected onto the tangent plane
        when the frame is built); None lets the model choose
    cells: list of (meshio cell type, (m, k) int32 array) surface connectivity (output and
        boundary term)
    sets: named particle sets (index arrays), e.g. a generator's edges
    spacing: (n,) characteristic particle spacing (used for the smoothing length)
    file_order: (n,) for a mesh whose particles were renumbered (sphshell.mesh): each
        particle's position in the file's order of the nodes kept, the order of per-particle
        input files (a CSV imperfection); None where the particles are in that order
    """

    positions: np.ndarray
    normals: np.ndarray
    areas: np.ndarray
    tangents: np.ndarray | None = None
    cells: list = field(default_factory=list)
    sets: dict = field(default_factory=dict)
    spacing: np.ndarray | None = None
    file_order: np.ndarray | None = None

    def __post_init__(self):
        # 4-byte node indices (the model keeps the cells for the boundary term and the output:
        # 16 bytes per particle less than int64 on a quad grid)
        if len(self.positions) < 2 ** 31:
            self.cells = [(t, np.asarray(c, dtype=np.int32)) for t, c in self.cells]


def _grid_quads(n1: int, n2: int) -> np.ndarray:
    """Quadrilateral connectivity of an n1 x n2 node grid numbered i + n1*j."""
    i, j = np.meshgrid(np.arange(n1 - 1), np.arange(n2 - 1), indexing="ij")
    a = (i + n1 * j).ravel()
    return np.stack([a, a + 1, a + 1 + n1, a + n1], axis=1)


def lumped_nodal_areas(points: np.ndarray, quads: np.ndarray) -> np.ndarray:
    """Area of each node: a quarter of the area of every adjacent quadrilateral."""
    p = points[quads]
    # area of a (possibly warped) quad from the cross product of its diagonals
    cell_area = 0.5 * np.linalg.norm(np.cross(p[:, 2] - p[:, 0], p[:, 3] - p[:, 1]), axis=1)
    areas = np.zeros(len(points))
    np.add.at(areas, quads.ravel(), np.repeat(cell_area / 4.0, 4))
    return areas


def rectangular_plate(length: float, width: float, nx: int, ny: int,
                      origin=(0.0, 0.0, 0.0)) -> SurfaceGeometry:
    """Flat rectangular strip or plate in the x-y plane, nx x ny particles at grid nodes.

    x runs along the length from origin[0] to origin[0] + length, y across the width; the
    normal is +z and t1 = +x. Named sets: x0, x1 (the ends), y0, y1 (the long edges).
    """
    if nx < 2 or ny < 2:
        raise ValueError(f"a plate needs at least 2 x 2 particles, got {nx} x {ny}")
    xs = origin[0] + np.linspace(0.0, length, nx)
    ys = origin[1] + np.linspace(0.0, width, ny)
    X, Y = np.meshgrid(xs, ys, indexing="ij")  # node (i, j) -> index i + nx*j after transpose
    pos = np.zeros((nx * ny, 3))
    pos[:, 0] = X.T.ravel()
    pos[:, 1] = Y.T.ravel()
    pos[:, 2] = origin[2]
    quads = _grid_quads(nx, ny)
    normals = np.tile([0.0, 0.0, 1.0], (nx * ny, 1))
    tangents = np.tile([1.0, 0.0, 0.0], (nx * ny, 1))
    idx = np.arange(nx * ny).reshape(ny, nx)
    sets = {"x0": idx[:, 0].copy(), "x1": idx[:, -1].copy(),
            "y0": idx[0, :].copy(), "y1": idx[-1, :].copy()}
    spacing = np.full(nx * ny, np.sqrt((length / (nx - 1)) * (width / (ny - 1))))
    return SurfaceGeometry(pos, normals, lumped_nodal_areas(pos, quads), tangents,
                           [("quad", quads)], sets, spacing)


# ---------------------------------------------------------------------------------------------
# Helpers shared by the generators and by :mod:`sphshell.mesh`
# ---------------------------------------------------------------------------------------------

def _structured_quads(n1: int, n2: int, wrap1: bool = False, wrap2: bool = False) -> np.ndarray:
    """Quadrilaterals of an n1 x n2 node grid numbered i + n1*j, optionally periodic.

    With wrap1 (wrap2) the last node line in direction 1 (2) is joined to the first one, so
    the grid closes on itself without duplicate nodes. The node order of every quad is
    (i, j), (i+1, j), (i+1, j+1), (i, j+1): its right-hand normal is d1 x d2, with d1, d2 the
    two grid directions (the same as :func:`_grid_quads`, which it equals without wrapping).
    """
    i, j = np.meshgrid(np.arange(n1 if wrap1 else n1 - 1), np.arange(n2 if wrap2 else n2 - 1),
                       indexing="ij")
    i, j = i.ravel(), j.ravel()  # same cell order as _grid_quads
    ip, jp = (i + 1) % n1, (j + 1) % n2
    return np.stack([i + n1 * j, ip + n1 * j, ip + n1 * jp, i + n1 * jp], axis=1)


def cell_area_vectors(points: np.ndarray, cells: np.ndarray) -> np.ndarray:
    """Area vectors (area times right-hand unit normal) of triangles (m, 3) or quads (m, 4).

    A quad's is half the cross product of its diagonals: exact for planar quads, the
    projected area for warped ones (the same area as :func:`lumped_nodal_areas`).
    """
    p = points[cells]
    if cells.shape[1] == 3:
        return 0.5 * np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    if cells.shape[1] == 4:
        return 0.5 * np.cross(p[:, 2] - p[:, 0], p[:, 3] - p[:, 1])
    raise ValueError(f"cells must have 3 or 4 nodes, got {cells.shape[1]}")


def nodal_areas(points: np.ndarray, cells: list) -> np.ndarray:
    """Lumped nodal areas of a mesh of triangles and quads given as [(type, array), ...].

    A node gets a quarter of the area of each adjacent quad (:func:`lumped_nodal_areas`) and
    a third of the area of each adjacent triangle.
    """
    areas = np.zeros(len(points))
    for _, conn in cells:
        conn = np.asarray(conn)
        if len(conn) == 0:
            continue
        if conn.shape[1] == 4:
            areas += lumped_nodal_areas(points, conn)
        else:
            a = np.linalg.norm(cell_area_vectors(points, conn), axis=1)
            np.add.at(areas, conn.ravel(), np.repeat(a / conn.shape[1], conn.shape[1]))
    return areas


def mesh_edges(cells: list) -> np.ndarray:
    """The unique undirected edges (sides, not diagonals) of the cells, as (e, 2) sorted pairs."""
    edges = []
    for _, conn in cells:
        conn = np.asarray(conn)
        if len(conn) == 0:
            continue
        k = conn.shape[1]
        for m in range(k):
            edges.append(np.stack([conn[:, m], conn[:, (m + 1) % k]], axis=1))
    if not edges:
        return np.zeros((0, 2), dtype=np.intp)
    e = np.sort(np.concatenate(edges), axis=1).astype(np.int64)
    n = int(e.max()) + 1
    key = np.unique(e[:, 0] * n + e[:, 1])  # faster than np.unique(axis=0)
    return np.stack([key // n, key % n], axis=1).astype(np.intp)


def particle_spacing(points: np.ndarray, cells: list) -> np.ndarray:
    """Characteristic spacing of each particle: the mean length of the mesh edges at it.

    This is the mean distance to the particle's grid neighbours (the nodes it shares a cell
    side with; diagonals do not count). On a uniform grid of square cells of side h it is h
    at every particle, edges and corners included; on a graded or curvilinear grid it follows
    the local size; on a stretched grid it lies between the short and the long side (for a
    rectangular dx x dy grid it is (dx + dy)/2 in the interior, while :func:`rectangular_plate`
    uses sqrt(dx*dy); the two agree for square cells). Near a pole of a polar grid it stays of
    the order of the meridional step even though the circumferential step goes to zero, which
    keeps the pole particles' smoothing length large enough to reach their neighbours.
    """
    n = len(points)
    e = mesh_edges(cells)
    if len(e) == 0:
        return np.full(n, np.nan)
    length = np.linalg.norm(points[e[:, 1]] - points[e[:, 0]], axis=1)
    total = np.bincount(e.ravel(), weights=np.repeat(length, 2), minlength=n)
    count = np.bincount(e.ravel(), minlength=n)
    with np.errstate(invalid="ignore", divide="ignore"):
        return total / count


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _surface(points, normals, tangents, cells, sets) -> SurfaceGeometry:
    cells = [(t, np.asarray(c, dtype=np.intp)) for t, c in cells if len(c)]
    sets = {k: np.asarray(v, dtype=np.intp) for k, v in sets.items()}
    return SurfaceGeometry(points, _unit(normals), nodal_areas(points, cells), _unit(tangents),
                           cells, sets, particle_spacing(points, cells))


_AXES = {"x": 0, "y": 1, "z": 2}


def _cylinder_frame(axis: str):
    """(e1, e2, e3): e3 the cylinder axis, e1 the direction of angle 0, right-handed.

    e1 = +x for axis 'z' and 'y', e1 = +y for axis 'x' (x being then the axis); e2 = e3 x e1.
    """
    if axis not in _AXES:
        raise ValueError(f"axis must be 'x', 'y' or 'z', got {axis!r}")
    e3 = np.eye(3)[_AXES[axis]]
    e1 = np.eye(3)[1] if axis == "x" else np.eye(3)[0]
    return e1, np.cross(e3, e1), e3


def _check_counts(**counts):
    for name, (value, least) in counts.items():
        if int(value) != value or value < least:
            raise ValueError(f"{name} must be an integer >= {least}, got {value}")


# ---------------------------------------------------------------------------------------------
# Generators
# ---------------------------------------------------------------------------------------------

def cylindrical_panel(radius: float, length: float, angle: float, n_arc: int, n_axial: int,
                      axis: str = "z") -> SurfaceGeometry:
    """Panel of a circular cylinder of the given radius, n_arc x n_axial particles at grid nodes.

    The cylinder's axis passes through the origin along `axis` ('x', 'y' or 'z'); the axial
    coordinate runs from 0 to `length`. The arc spans the angle theta from -angle/2 to
    +angle/2 (radians), measured in the plane normal to the axis from e1 towards e2, where
    e1 = +x (axis 'z' or 'y') or +y (axis 'x'), and e2 = axis x e1 (so e2 = +y for axis 'z',
    -z for axis 'y', +z for axis 'x'): a particle is at R (cos theta e1 + sin theta e2) + s e3.
    With angle = 2*pi the tube is closed: n_arc distinct angles, the circumference wraps
    around (no duplicate nodes) and there are no 'arc' sets.

    Grid: i along the arc (first direction, fastest), j along the axis: particle i + n_arc*j.
    Normal: outward radial. t1: d/dtheta (along the arc). Area: exact R*angle*length.
    Named sets: 'arc0', 'arc1' (the straight edges at theta = -angle/2 and +angle/2),
    'ax0', 'ax1' (the curved edges at axial coordinate 0 and length).
    """
    _check_counts(n_arc=(n_arc, 2), n_axial=(n_axial, 2))
    if radius <= 0 or length <= 0:
        raise ValueError(f"radius and length must be positive, got {radius}, {length}")
    closed = bool(np.isclose(angle, 2 * np.pi))
    if not 0 < angle <= 2 * np.pi + 1e-12:
        raise ValueError(f"angle must be in (0, 2*pi], got {angle}")
    if closed:
        _check_counts(n_arc=(n_arc, 3))
        theta = -np.pi + 2 * np.pi * np.arange(n_arc) / n_arc
    else:
        theta = np.linspace(-angle / 2, angle / 2, n_arc)
    s = np.linspace(0.0, length, n_axial)
    e1, e2, e3 = _cylinder_frame(axis)
    T, S = np.meshgrid(theta, s)  # (n_axial, n_arc): index i + n_arc*j after ravel
    T, S = T.ravel(), S.ravel()
    radial = np.cos(T)[:, None] * e1 + np.sin(T)[:, None] * e2
    pos = radius * radial + S[:, None] * e3
    tangents = -np.sin(T)[:, None] * e1 + np.cos(T)[:, None] * e2
    quads = _structured_quads(n_arc, n_axial, wrap1=closed)
    idx = np.arange(n_arc * n_axial).reshape(n_axial, n_arc)
    sets = {"ax0": idx[0, :], "ax1": idx[-1, :]}
    if not closed:
        sets = {"arc0": idx[:, 0], "arc1": idx[:, -1], **sets}
    return _surface(pos, radial, tangents, [("quad", quads)], sets)


def arch_strip(radius: float, angle: float, width: float, n_arc: int, n_width: int,
               centered: bool = True) -> SurfaceGeometry:
    """Circular arch strip in the x-z plane, n_arc x n_width particles at grid nodes.

    The mid-surface is a cylinder of radius R about the y axis, centre at the origin. The
    arc runs over the polar angle phi (measured from +z, positive towards +x) from -angle/2
    to +angle/2: a particle is at (R sin phi, y, R cos phi). For angle = pi it is a
    semicircle with ends at (-R, y, 0), (+R, y, 0) and crown at (0, y, R). The width runs
    along y from -width/2 to +width/2 (centered=True) or from 0 to width (centered=False).

    Grid: i along the arc from end0 (phi = -angle/2) to end1, first direction and fastest;
    j across the width: particle i + n_arc*j. Normal: (sin phi, 0, cos phi), away from the
    centre. t1 = (cos phi, 0, -sin phi), along the arc. Area: exact R*angle*width.
    Named sets: 'end0', 'end1' (the two ends, phi = -angle/2 and +angle/2), 'crown' (the line
    i = (n_arc-1)//2: exactly the crown phi = 0 when n_arc is odd; for even n_arc no line is
    on the crown and this is the nearer-to-end0 of the two lines next to it), 'edge0',
    'edge1' (the long free edges at the smallest and largest y).
    """
    _check_counts(n_arc=(n_arc, 2), n_width=(n_width, 2))
    if radius <= 0 or width <= 0:
        raise ValueError(f"radius and width must be positive, got {radius}, {width}")
    if not 0 < angle < 2 * np.pi:
        raise ValueError(f"angle must be in (0, 2*pi), got {angle}")
    phi = np.linspace(-angle / 2, angle / 2, n_arc)
    y0 = -width / 2 if centered else 0.0
    y = np.linspace(y0, y0 + width, n_width)
    P, Y = np.meshgrid(phi, y)
    P, Y = P.ravel(), Y.ravel()
    normals = np.stack([np.sin(P), np.zeros_like(P), np.cos(P)], axis=1)
    pos = radius * normals + Y[:, None] * np.array([0.0, 1.0, 0.0])
    tangents = np.stack([np.cos(P), np.zeros_like(P), -np.sin(P)], axis=1)
    quads = _structured_quads(n_arc, n_width)
    idx = np.arange(n_arc * n_width).reshape(n_width, n_arc)
    sets = {"end0": idx[:, 0], "end1": idx[:, -1], "crown": idx[:, (n_arc - 1) // 2],
            "edge0": idx[0, :], "edge1": idx[-1, :]}
    return _surface(pos, normals, tangents, [("quad", quads)], sets)


def annular_plate(r_inner: float, r_outer: float, n_radial: int, n_circ: int,
                  slit: bool = False) -> SurfaceGeometry:
    """Flat annulus r_inner <= r <= r_outer in the x-y plane (z = 0), centred at the origin.

    Grid: i radial (first direction, fastest) with n_radial particles from r_inner to
    r_outer, j circumferential with n_circ node lines: particle i + n_radial*j (with a slit),
    always n_radial * n_circ particles. Without a slit the angles are 2*pi*j/n_circ and the
    ring wraps around (n_circ cells around, no duplicate nodes); its node lines are stored in
    the order j = 0, n_circ - 1, 1, n_circ - 2, 2, ... (particle i + n_radial*k holds line
    j = k/2 for even k, n_circ - 1 - (k - 1)/2 for odd k), so that the lines j = 0 and
    n_circ - 1, neighbours across the wrap, are stored together and every particle's neighbours
    lie within a few lines of it in the arrays (banded neighbour lists: the time loop's parallel
    force pass needs them, NeighbourList.chunks). With slit=True the ring is cut
    along the +x radius: the angles are 2*pi*j/(n_circ - 1), so the lines j = 0 (slit face
    at angle 0, set 'slit0') and j = n_circ - 1 (face at angle 2*pi, set 'slit1') coincide
    in space but are distinct particles, not connected by any cell (n_circ - 1 cells around).

    Normal +z; t1 = radial direction. Area: exact pi*(r_outer^2 - r_inner^2).
    Named sets: 'inner', 'outer' (the two circular edges), and 'slit0', 'slit1' with a slit.
    Note: the two slit faces are at zero distance; a neighbour search by distance alone will
    couple them, so the solver has to keep them apart (e.g. by connectivity/visibility).
    """
    _check_counts(n_radial=(n_radial, 2), n_circ=(n_circ, 3))
    if not 0 <= r_inner < r_outer:
        raise ValueError(f"need 0 <= r_inner < r_outer, got {r_inner}, {r_outer}")
    if r_inner == 0:
        raise ValueError("r_inner = 0 would collapse the inner ring onto one point")
    r = np.linspace(r_inner, r_outer, n_radial)
    theta = 2 * np.pi * np.arange(n_circ) / (n_circ - 1 if slit else n_circ)
    R, T = np.meshgrid(r, theta)
    R, T = R.ravel(), T.ravel()
    radial = np.stack([np.cos(T), np.sin(T), np.zeros_like(T)], axis=1)
    if slit:  # exact duplicates on the slit faces (cos/sin of 2*pi are not exactly 1, 0)
        radial[T == theta[-1]] = [1.0, 0.0, 0.0]
    pos = R[:, None] * radial
    normals = np.tile([0.0, 0.0, 1.0], (len(R), 1))
    quads = _structured_quads(n_radial, n_circ, wrap2=not slit)
    idx = np.arange(n_radial * n_circ).reshape(n_circ, n_radial)
    sets = {"inner": idx[:, 0], "outer": idx[:, -1]}
    if slit:
        sets.update(slit0=idx[0, :], slit1=idx[-1, :])
    else:  # closed: interleave the lines from both ends (docstring)
        k = np.arange(n_circ)
        line = np.where(k % 2 == 0, k // 2, n_circ - 1 - k // 2)  # stored position k: line j
        where = np.empty(n_circ, dtype=np.intp)
        where[line] = k
        new = (np.arange(n_radial)[None, :] + n_radial * where[:, None]).ravel()  # i + nr*j ->
        order = np.empty_like(new)
        order[new] = np.arange(len(new))
        pos, normals, radial = pos[order], normals[order], radial[order]
        quads = new[quads]
        sets = {name: np.sort(new[v]) for name, v in sets.items()}
    return _surface(pos, normals, radial, [("quad", quads)], sets)


def _zip_rings(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Triangles joining two closed rings of node indices a (inner) and b (outer).

    Both rings start at angle 0 and are uniformly spaced in angle; the merge walks both rings
    in increasing angle, always advancing the one whose next node comes first. The triangles
    are ordered (inner, outer, next) so that their right-hand normal is d_meridian x
    d_circumferential.
    """
    na, nb = len(a), len(b)
    tris = []
    ia = ib = 0
    while ia < na or ib < nb:
        if ib == nb or (ia < na and (ia + 1) / na <= (ib + 1) / nb):
            tris.append((a[ia % na], b[ib % nb], a[(ia + 1) % na]))
            ia += 1
        else:
            tris.append((a[ia % na], b[ib % nb], b[(ib + 1) % nb]))
            ib += 1
    return np.array(tris, dtype=np.intp)


def spherical_cap(radius: float, polar_angle: float, n_meridian: int, n_circ: int,
                  hole_angle: float = 0.0, uniform: bool = False) -> SurfaceGeometry:
    """Spherical cap about +z, centre at the origin: polar angles hole_angle <= phi <= polar_angle.

    polar_angle = pi/2 is a hemisphere (rim on the equator z = 0); polar_angle < pi. There
    are n_meridian node rings, at phi_k = hole_angle + k*(polar_angle - hole_angle)/
    (n_meridian - 1), k = 0 .. n_meridian - 1; a particle is at R (sin phi cos theta,
    sin phi sin theta, cos phi). Without a hole (hole_angle = 0) ring 0 is the pole, one
    particle; with a hole it is the hole edge.

    uniform=False (structured): every ring other than the pole has n_circ particles at
    theta = 2*pi*m/n_circ (wrapping around); rings are joined by quads and the pole by a fan
    of n_circ triangles (no degenerate cells). Near the pole the circumferential spacing goes
    to zero, as on any polar grid.
    uniform=True: ring k has max(3, round(n_circ * sin phi_k / max sin phi)) particles, so the
    particle spacing is about the same everywhere (n_circ on the widest ring); the rings are
    joined by triangles.

    Particle order: the pole (if any) first, then ring by ring from the pole/hole outwards,
    within a ring by increasing theta from theta = 0 (the +x side).
    Normal: outward radial. t1: the meridian direction d/dphi (away from the pole; +x at the
    pole). Area: exact 2*pi*R^2*(cos hole_angle - cos polar_angle).
    Named sets: 'rim' (the ring at polar_angle), 'hole' (the ring at hole_angle, with a hole)
    or 'pole' (the pole particle, without a hole).
    """
    _check_counts(n_meridian=(n_meridian, 2), n_circ=(n_circ, 3))
    if radius <= 0:
        raise ValueError(f"radius must be positive, got {radius}")
    if not 0 <= hole_angle < polar_angle < np.pi:
        raise ValueError("need 0 <= hole_angle < polar_angle < pi, got "
                         f"hole_angle={hole_angle}, polar_angle={polar_angle}")
    phi = np.linspace(hole_angle, polar_angle, n_meridian)
    has_pole = hole_angle == 0.0
    ring_phi = phi[1:] if has_pole else phi
    if uniform:
        s = np.sin(ring_phi)
        counts = np.maximum(3, np.rint(n_circ * s / s.max()).astype(int))
    else:
        counts = np.full(len(ring_phi), n_circ)
    P = [np.array([0.0])] if has_pole else []
    T = [np.array([0.0])] if has_pole else []
    for f, c in zip(ring_phi, counts):
        P.append(np.full(c, f))
        T.append(2 * np.pi * np.arange(c) / c)
    P, T = np.concatenate(P), np.concatenate(T)
    normals = np.stack([np.sin(P) * np.cos(T), np.sin(P) * np.sin(T), np.cos(P)], axis=1)
    tangents = np.stack([np.cos(P) * np.cos(T), np.cos(P) * np.sin(T), -np.sin(P)], axis=1)
    pos = radius * normals
    start = np.concatenate([[int(has_pole)], int(has_pole) + np.cumsum(counts)])
    rings = [np.arange(start[k], start[k + 1]) for k in range(len(counts))]
    tris, quads = [], []
    if has_pole:
        r1 = rings[0]
        tris.append(np.stack([np.zeros_like(r1), r1, np.roll(r1, -1)], axis=1))
    for a, b in zip(rings[:-1], rings[1:]):
        if uniform:
            tris.append(_zip_rings(a, b))
        else:
            quads.append(np.stack([a, b, np.roll(b, -1), np.roll(a, -1)], axis=1))
    cells = []
    if tris:
        cells.append(("triangle", np.concatenate(tris)))
    if quads:
        cells.append(("quad", np.concatenate(quads)))
    sets = {"rim": rings[-1]}
    if has_pole:
        sets["pole"] = np.array([0])
    else:
        sets["hole"] = rings[0]
    return _surface(pos, normals, tangents, cells, sets)
