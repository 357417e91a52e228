"""Reading shell mid-surface meshes into particles, and writing structured quad meshes.

:func:`read_surface_mesh` turns a surface mesh (anything meshio reads: Abaqus .inp, Gmsh .msh
v2 and v4, VTK .vtk/.vtu, ...) into a :class:`~sphshell.geometry.SurfaceGeometry`: one
particle per mesh node used by a surface cell, as the generators of
:mod:`sphshell.geometry` do for structured grids. :func:`write_quad_mesh` writes a quad grid
(e.g. a generator's) to a file, with its named node sets.
"""

from __future__ import annotations

import contextlib
import io
import warnings
from collections import deque
from pathlib import Path

import numpy as np

from .geometry import SurfaceGeometry, cell_area_vectors, nodal_areas, particle_spacing
from .neighbours import PARALLEL_FROM

# Surface cell types and the number of corner nodes kept (meshio orders corners first).
_SURFACE_CORNERS = {"triangle": 3, "triangle6": 3, "triangle7": 3,
                    "quad": 4, "quad8": 4, "quad9": 4}


def _corners(cell_type: str, data: np.ndarray):
    """Corner connectivity of a surface cell block, or None for a non-surface block."""
    if cell_type in _SURFACE_CORNERS:
        return data[:, :_SURFACE_CORNERS[cell_type]]
    if cell_type == "polygon" and data.ndim == 2 and data.shape[1] in (3, 4):
        return data
    if cell_type.startswith(("triangle", "quad")):  # higher-order Lagrange: corners first
        return data[:, :3 if cell_type.startswith("triangle") else 4]
    return None


def _orient(cells: list[np.ndarray]) -> tuple[list[np.ndarray], int, bool]:
    """Make the cell orientations consistent across shared edges.

    cells: connectivity rows (3 or 4 nodes). In each connected part (cells joined through
    edges shared by exactly two cells) the first cell keeps its node order and the others are
    flipped where needed so that neighbours run through their shared edge in opposite
    directions. A flipped cell [a, b, c(, d)] becomes [b, a(, d), c]: the same first edge
    reversed. Returns (cells, number flipped, orientable).
    """
    n = len(cells)
    cid, u, v = [], [], []
    for c, row in enumerate(cells):
        k = len(row)
        for m in range(k):
            cid.append(c)
            u.append(row[m])
            v.append(row[(m + 1) % k])
    cid, u, v = np.array(cid), np.array(u), np.array(v)
    key = np.minimum(u, v).astype(np.int64) * (int(max(u.max(), v.max())) + 1) + np.maximum(u, v)
    forward = u < v
    _, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    inverse = inverse.ravel()
    order = np.argsort(inverse, kind="stable")
    adj = [[] for _ in range(n)]
    shared = np.flatnonzero(counts == 2)
    first = np.searchsorted(inverse[order], shared)
    for e0 in first:
        h0, h1 = order[e0], order[e0 + 1]
        c0, c1 = cid[h0], cid[h1]
        if c0 == c1:
            continue
        same = bool(forward[h0] == forward[h1])  # same direction: one of the two must flip
        adj[c0].append((c1, same))
        adj[c1].append((c0, same))
    flip = np.full(n, -1)
    orientable = True
    for seed in range(n):
        if flip[seed] >= 0:
            continue
        flip[seed] = 0
        queue = deque([seed])
        while queue:
            c = queue.popleft()
            for d, same in adj[c]:
                want = flip[c] ^ int(same)
                if flip[d] < 0:
                    flip[d] = want
                    queue.append(d)
                elif flip[d] != want:
                    orientable = False
    out = []
    for row, f in zip(cells, flip):
        if f:
            row = np.concatenate([row[1::-1], row[:1:-1]])
        out.append(row)
    return out, int(flip.sum()), orientable


def read_surface_mesh(path, *, orient: bool = True, file_format: str | None = None,
                      normals=None, return_node_map: bool = False):
    """Read a shell mid-surface mesh: one particle per node of a surface cell.

    Cells: triangle, triangle6/7 and quad, quad8/9 (and higher-order Lagrange triangles and
    quads) are kept through their corner nodes; other cells (vertices, lines, volumes) are
    not surface cells, but still serve to define named sets. A quad with one repeated node
    (a collapsed quad) becomes a triangle; cells with fewer than 3 distinct nodes are dropped.
    Nodes not used by any kept cell (mid-side nodes, reference nodes, geometry points) are
    dropped and the rest renumbered: particle k is meshio point node_map[k]. The particles
    keep the file's order unless the mesh has at least PARALLEL_FROM (4 000) of them, the size
    from which the time loop runs on all threads, and the file order's bandwidth (the largest
    index difference of two nodes of a cell) exceeds twice that of the reverse Cuthill-McKee
    order of the cell graph; then they follow the latter (:func:`banded_node_order`), the
    geometry's ``file_order`` says where each particle is in the file's order (a CSV
    imperfection's rows are read in that order), and the named sets list their particles in
    the file's node order (a history's "index within the set" names the same node as in file
    order); the random imperfection draws its values in particle order. Mesh generators often
    number boundary nodes first, which puts neighbours at opposite ends of the arrays: the time
    loop's force pass then finds one or two chunks of NeighbourList.chunks, one band
    (sphshell.kernels.band_count), and runs on one thread, and the passes lose their cache
    locality.

    Orientation: a cell's normal follows the right-hand rule of its node order. With
    orient=True (default) the cells of each connected part are made consistent with the
    first cell of that part (flipping the others as needed; a warning says how many), so the
    normals follow the first cell's orientation; with orient=False the file's orders are
    kept as they are.

    Particle data: areas are lumped (a quarter of each adjacent quad's area, a third of each
    adjacent triangle's); the normal is the area-weighted average of the adjacent cells'
    normals, normalised (exact at interior nodes of a uniform grid on a cylinder or sphere,
    but at a boundary node of a curved surface it is the normal of the boundary cell row,
    tilted by half a cell angle); t1 is the first edge (node 0 -> node 1) of the first cell
    containing the particle, projected onto the tangent plane; spacing is the mean length of
    the cell sides at the particle (see :func:`sphshell.geometry.particle_spacing`).
    normals: optionally a callable positions (n, 3) -> normals (n, 3) for a surface whose
    normal is known exactly (e.g. a cylinder); its result (normalised) replaces the
    averaged normals and t1 is projected on it.

    Named sets: meshio's point_sets (Abaqus *NSET) and cell_sets (Abaqus *ELSET and
    ELSET= on *ELEMENT, Gmsh 4 physical groups), and, for Gmsh files, the physical groups
    ($PhysicalNames with the gmsh:physical cell tags, lines and points included) become
    particle index sets: the nodes of the set's cells, restricted to the particles. Where a
    cell set has the name of a point set and other nodes, it is stored as name + '_elset'.
    Point data arrays named 'set:NAME' (as :func:`write_quad_mesh` writes for VTK/VTU) give
    the set NAME of the nodes where they are nonzero. Sets whose nodes are all dropped are
    kept, empty.

    Returns the SurfaceGeometry, or (SurfaceGeometry, node_map) with return_node_map=True.
    Raises FileNotFoundError for a missing file, ValueError (naming the file) when meshio
    cannot read it or when it has no surface cells.
    """
    import meshio

    normals_given = normals
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"surface mesh file not found: {path}")
    out = io.StringIO()
    try:
        # meshio prints its readers' errors and then calls sys.exit: capture both
        with warnings.catch_warnings(), contextlib.redirect_stdout(out), \
                contextlib.redirect_stderr(out):
            warnings.simplefilter("ignore")
            m = meshio.read(path, file_format=file_format)
    except (Exception, SystemExit) as exc:  # ReadError, KeyError, ValueError, SystemExit...
        detail = " ".join(out.getvalue().split())
        if not isinstance(exc, SystemExit):
            detail = f"{detail} {type(exc).__name__}: {exc}".strip()
        raise ValueError(f"cannot read the mesh file {path} (format "
                         f"{file_format or path.suffix or 'unknown'}): "
                         f"{detail or 'unknown error'}") from exc

    points = np.asarray(m.points, dtype=float)
    if points.ndim != 2 or points.shape[1] not in (2, 3):
        raise ValueError(f"{path}: points must have 2 or 3 coordinates, got shape "
                         f"{points.shape}")
    if points.shape[1] == 2:
        points = np.column_stack([points, np.zeros(len(points))])

    # surface cells (corner nodes), in file order
    rows = []
    for block in m.cells:
        corners = _corners(block.type, np.asarray(block.data))
        if corners is None or len(corners) == 0:
            continue
        corners = corners.astype(np.intp)
        plain = np.all(np.diff(np.sort(corners, axis=1), axis=1) != 0, axis=1)
        block_rows = list(corners)
        for r in np.flatnonzero(~plain):  # repeated nodes: a collapsed quad is a triangle
            row = corners[r]
            distinct = [x for i, x in enumerate(row) if x != row[i - 1]]  # cyclic dedupe
            ok = len(set(distinct)) == len(distinct) >= 3  # else dropped
            block_rows[r] = np.asarray(distinct, dtype=np.intp) if ok else None
        rows.extend(row for row in block_rows if row is not None)
    if not rows:
        types = sorted({block.type for block in m.cells}) or ["none"]
        hint = (" (a Gmsh file with physical groups keeps only the elements of physical "
                "groups: add a Physical Surface or set Mesh.SaveAll = 1)"
                if path.suffix.lower() == ".msh" else "")
        raise ValueError(f"{path}: no surface cells (triangles or quads) in the mesh; "
                         f"cell types found: {', '.join(types)}{hint}")

    if orient:
        rows, n_flipped, orientable = _orient(rows)
        if not orientable:
            warnings.warn(f"{path}: the surface is not orientable; normals are unreliable")
        elif n_flipped:
            warnings.warn(f"{path}: flipped {n_flipped} of {len(rows)} cells to make the "
                          "orientation consistent")

    node_map = banded_node_order(np.unique(np.concatenate(rows)), rows)
    new_index = np.full(len(points), -1, dtype=np.intp)
    new_index[node_map] = np.arange(len(node_map))
    pos = points[node_map]

    is_tri = np.array([len(r) == 3 for r in rows])
    tri_rows = [new_index[r] for r, t in zip(rows, is_tri) if t]
    quad_rows = [new_index[r] for r, t in zip(rows, is_tri) if not t]
    cells = []
    if tri_rows:
        cells.append(("triangle", np.array(tri_rows, dtype=np.intp)))
    if quad_rows:
        cells.append(("quad", np.array(quad_rows, dtype=np.intp)))

    # normals: area-weighted average of the adjacent cells' normals
    n = len(pos)
    normals = np.zeros((n, 3))
    for _, conn in cells:
        av = cell_area_vectors(pos, conn)
        for k in range(conn.shape[1]):
            np.add.at(normals, conn[:, k], av)
    norm = np.linalg.norm(normals, axis=1)
    bad = np.flatnonzero(norm <= 1e-12 * max(norm.max(), 1e-300))
    if len(bad) and normals_given is None:
        raise ValueError(f"{path}: the normal is undefined at {len(bad)} node(s), e.g. "
                         f"meshio point {node_map[bad[0]]} (adjacent cells cancel out or "
                         "are degenerate)")
    normals /= np.maximum(norm, 1e-300)[:, None]
    if normals_given is not None:
        given = np.asarray(normals_given(pos), dtype=float)
        if given.shape != pos.shape:
            raise ValueError(f"normals(positions) must return shape {pos.shape}, got "
                             f"{given.shape}")
        normals = given / np.linalg.norm(given, axis=1, keepdims=True)

    # t1: first edge of the first cell containing the node, projected on the tangent plane
    first_cell = np.full(n, -1)
    cell_list = [new_index[r] for r in rows]
    for c in range(len(cell_list) - 1, -1, -1):  # reverse so that the first cell wins
        first_cell[cell_list[c]] = c
    edge = np.array([pos[r[1]] - pos[r[0]] for r in cell_list])[first_cell]
    tangents = edge - np.sum(edge * normals, axis=1)[:, None] * normals
    tn = np.linalg.norm(tangents, axis=1)
    if np.any(tn <= 1e-12 * np.linalg.norm(edge, axis=1)):
        tangents = None  # an edge along the normal: let the model choose
    else:
        tangents /= tn[:, None]

    sets = _named_sets(m, new_index)
    in_file_order = np.sort(node_map)
    file_order = None if np.array_equal(node_map, in_file_order) else \
        np.searchsorted(in_file_order, node_map)
    geom = SurfaceGeometry(pos, normals, nodal_areas(pos, cells), tangents, cells, sets,
                           particle_spacing(pos, cells), file_order)
    return (geom, node_map) if return_node_map else geom


def _cells_by_size(rows) -> list[np.ndarray]:
    """The cells' node rows stacked into one (m, k) array per node count k."""
    groups: dict[int, list] = {}
    for r in rows:
        groups.setdefault(len(r), []).append(r)
    return [np.array(g, dtype=np.int64) for g in groups.values()]


def _bandwidth(blocks, rank) -> int:
    """Largest |rank[i] - rank[j]| over the node pairs of the cells."""
    return max(int(np.max(np.ptp(rank[b], axis=1))) for b in blocks)


def banded_node_order(nodes: np.ndarray, rows) -> np.ndarray:
    """The nodes (sorted meshio point numbers) in file order, or, for PARALLEL_FROM nodes or
    more, in reverse Cuthill-McKee order of the cell graph (two nodes adjacent when they share
    a cell) where the file order's bandwidth is more than twice the latter's."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import reverse_cuthill_mckee

    n = len(nodes)
    if n < max(PARALLEL_FROM, 3):
        return nodes
    rank = np.zeros(int(nodes.max()) + 1, dtype=np.int64)  # meshio point -> file position
    rank[nodes] = np.arange(n)
    blocks = [rank[b] for b in _cells_by_size(rows)]
    i = np.concatenate([np.repeat(b, b.shape[1], axis=1).ravel() for b in blocks])
    j = np.concatenate([np.tile(b, (1, b.shape[1])).ravel() for b in blocks])
    graph = coo_matrix((np.ones(len(i), np.int8), (i, j)), shape=(n, n)).tocsr()
    order = reverse_cuthill_mckee(graph, symmetric_mode=True)
    position = np.empty(n, dtype=np.int64)  # file position -> reverse Cuthill-McKee position
    position[order] = np.arange(n)
    identity = np.arange(n)
    if _bandwidth(blocks, identity) > 2 * _bandwidth(blocks, position):
        return nodes[order]
    return nodes


def _named_sets(m, new_index: np.ndarray) -> dict:
    """Particle index sets from a meshio mesh's point sets, cell sets and Gmsh groups."""

    def particles(nodes) -> np.ndarray:
        nodes = np.unique(np.asarray(nodes, dtype=np.intp).ravel())
        nodes = nodes[(nodes >= 0) & (nodes < len(new_index))]
        p = new_index[nodes]
        return p[p >= 0]  # in file order (a renumbered mesh's "index within the set" keeps)

    sets = {}
    for name, nodes in (m.point_sets or {}).items():
        sets[str(name)] = particles(nodes)
    for name, data in (m.point_data or {}).items():
        data = np.asarray(data)
        if str(name).startswith("set:") and data.ndim == 1 and len(data) == len(new_index):
            sets.setdefault(str(name)[4:], particles(np.flatnonzero(data)))

    def add_cell_set(name, nodes):
        p = particles(nodes)
        if name in sets and not np.array_equal(sets[name], p):
            name = name + "_elset"
        sets[name] = p

    for name, per_block in (m.cell_sets or {}).items():
        if str(name).startswith("gmsh:"):
            continue
        nodes = []
        for b, idx in enumerate(per_block or []):
            if idx is None or b >= len(m.cells):
                continue
            try:
                idx = np.asarray(idx, dtype=np.intp).ravel()
            except (TypeError, ValueError):
                continue  # ragged (meshio nests sets defined by set names): skip
            data = np.asarray(m.cells[b].data)
            idx = idx[(idx >= 0) & (idx < len(data))]
            if len(idx):
                nodes.append(np.asarray(data[idx]).ravel())
        add_cell_set(str(name), np.concatenate(nodes) if nodes else [])

    # Gmsh physical groups (MSH 2 and 4.0 carry them only as cell tags)
    physical = m.cell_data.get("gmsh:physical")
    if physical is not None and m.field_data:
        for name, value in m.field_data.items():
            value = np.asarray(value).ravel()
            if name in sets or len(value) < 2:
                continue
            tag, dim = int(value[0]), int(value[1])
            nodes = []
            for block, tags in zip(m.cells, physical):
                if getattr(block, "dim", None) != dim:
                    continue
                sel = np.asarray(tags) == tag
                if np.any(sel):
                    nodes.append(np.asarray(block.data)[sel].ravel())
            add_cell_set(str(name), np.concatenate(nodes) if nodes else [])
    return sets


def write_quad_mesh(path, points, quads, point_sets=None, *, element_type: str = "S4R",
                    file_format: str | None = None) -> None:
    """Write a quadrilateral surface mesh with named node sets.

    points: (n, 3) (or (n, 2)) node coordinates; quads: (m, 4) 0-based node indices (e.g. a
    generator's geom.cells[0][1]); point_sets: {name: node indices} (e.g. geom.sets).

    Abaqus .inp (by extension or file_format='abaqus') is written here: *NODE (labels 1..n,
    coordinates with 17 significant digits, so a read gives back the same numbers),
    *ELEMENT, TYPE=element_type (default S4R; meshio's own writer would call a quad CAX4P),
    ELSET=SHELL, and one *NSET per point set. Gmsh .msh (file_format 'gmsh' or by
    extension) is written as MSH 2.2 ASCII with each point set as a physical group of
    vertex elements, which :func:`read_surface_mesh` reads back as the same sets. Any other
    format goes through meshio.write, each point set as a 0/1 point data array 'set:NAME'
    (VTK and VTU have no node sets), which :func:`read_surface_mesh` reads back as sets.
    """
    import meshio

    path = Path(path)
    points = np.asarray(points, dtype=float)
    quads = np.asarray(quads)
    if points.ndim != 2 or points.shape[1] not in (2, 3):
        raise ValueError(f"points must be (n, 3) or (n, 2), got shape {points.shape}")
    if points.shape[1] == 2:
        points = np.column_stack([points, np.zeros(len(points))])
    if quads.ndim != 2 or quads.shape[1] != 4 or not np.issubdtype(quads.dtype, np.integer):
        raise ValueError(f"quads must be an (m, 4) integer array, got {quads.shape} "
                         f"{quads.dtype}")
    if len(quads) and (quads.min() < 0 or quads.max() >= len(points)):
        raise ValueError("quads refer to nodes outside 0 .. len(points) - 1")
    point_sets = {str(k): np.unique(np.asarray(v, dtype=np.intp).ravel())
                  for k, v in (point_sets or {}).items()}
    for k, v in point_sets.items():
        if len(v) and (v.min() < 0 or v.max() >= len(points)):
            raise ValueError(f"point set {k!r} refers to nodes outside the mesh")

    fmt = (file_format or "").lower()
    suffix = path.suffix.lower()
    if fmt == "abaqus" or (not fmt and suffix == ".inp"):
        _write_abaqus(path, points, quads, point_sets, element_type)
    elif fmt in ("gmsh", "gmsh22") or (not fmt and suffix == ".msh"):
        cells = [("quad", quads)]
        physical = [np.zeros(len(quads), dtype=int)]
        field_data = {}
        for tag, (name, nodes) in enumerate(point_sets.items(), start=1):
            if " " in name or '"' in name:
                raise ValueError(f"set name {name!r}: Gmsh names here may not contain "
                                 "spaces or quotes")
            cells.append(("vertex", nodes[:, None]))
            physical.append(np.full(len(nodes), tag, dtype=int))
            field_data[name] = np.array([tag, 0])
        mesh = meshio.Mesh(points, cells, field_data=field_data,
                           cell_data={"gmsh:physical": physical,
                                      "gmsh:geometrical": [np.ones(len(quads), dtype=int)]
                                      + [p.copy() for p in physical[1:]]})
        meshio.write(path, mesh, file_format="gmsh22", binary=False)
    else:
        point_data = {}
        for name, nodes in point_sets.items():
            flag = np.zeros(len(points), dtype=np.int32)
            flag[nodes] = 1
            point_data["set:" + name] = flag
        mesh = meshio.Mesh(points, [("quad", quads)], point_data=point_data)
        meshio.write(path, mesh, file_format=file_format)


def _write_abaqus(path: Path, points, quads, point_sets, element_type: str) -> None:
    def rows(ids, per_line=8):
        ids = [str(int(i) + 1) for i in ids]
        return "".join(", ".join(ids[i:i + per_line]) + "\n"
                       for i in range(0, len(ids), per_line))

    with open(path, "w") as f:
        f.write("*HEADING\nsphshell quad mid-surface mesh\n")
        f.write("*NODE\n")
        for k, (x, y, z) in enumerate(points):
            f.write(f"{k + 1}, {x:.17g}, {y:.17g}, {z:.17g}\n")
        f.write(f"*ELEMENT, TYPE={element_type}, ELSET=SHELL\n")
        for e, q in enumerate(quads):
            f.write(f"{e + 1}, " + ", ".join(str(int(i) + 1) for i in q) + "\n")
        for name, nodes in point_sets.items():
            f.write(f"*NSET, NSET={name}\n")
            f.write(rows(nodes))
