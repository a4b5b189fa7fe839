"""The voxel grid of harmonic coordinates: placement, robust cell classification, point location
and trilinear interpolation (with its gradient).

Cells are cubes of side ``h = (longest side of the cage's bounding box) / resolution``; the grid
covers the bounding box plus ``MARGIN`` cells on every side, centred on the box (so a cage
symmetric about its box's centre gets a symmetric grid), each axis' cell count rounded up to a
multiple of ``ALIGN`` for the multigrid levels.

Classification. A cell is *boundary* when the cage surface touches the closed cell, enlarged by
``1e-6`` cells: a conservative triangle-box overlap test (separating axes). Any path of
face-adjacent cells from inside the cage to outside crosses the surface in a point of one of its
cells, so boundary cells separate the two: the exterior is the 6-connected flood fill of the
other cells from the grid's border, and what remains is interior. A part of the cage thinner than
a cell has no interior cells, a face exactly on a grid plane makes the cells on both sides
boundary, and a gap narrower than a cell is all boundary cells: none of them leak.

Nodes: a node is *boundary* (its value is imposed) when it is a corner of a boundary cell,
*unknown* when all eight cells around it are interior, and *exterior* otherwise. Interior and
exterior cells never share a face, so the neighbours of an unknown node are unknown or boundary
nodes, and the corners of every interior or boundary cell have values.
"""
import numpy as np
from scipy import ndimage, sparse

from ...mesh.queries import closest_cage_points, winding_numbers
from ...tolerances import INSIDE_SLACK

#: Cells of margin around the cage's bounding box.
MARGIN = 2
#: Each axis' cell count is a multiple of this (three coarse multigrid levels at least).
ALIGN = 8
#: Cell labels.
EXTERIOR, BOUNDARY, INTERIOR = 0, 1, 2
#: Node labels (UNKNOWN is the solver's).
FIXED, UNKNOWN = 1, 2
#: Enlargement of each cell in the overlap test, in cells.
OVERLAP_EPSILON = 1e-6
#: Candidate cells per block of the overlap test.
BLOCK = 1 << 20


class Grid:
    """Placement of the grid: ``origin`` (node (0, 0, 0)), ``spacing`` and ``cells`` (x, y, z).

    Node (i, j, k) is at ``origin + spacing * (i, j, k)``; node arrays are (nz, ny, nx) in C
    order, so the flat index of node (i, j, k) is ``(k * ny + j) * nx + i``.
    """

    def __init__(self, origin, spacing, cells):
        self.origin = np.asarray(origin, dtype=np.float64)
        self.spacing = float(spacing)
        self.cells = np.asarray(cells, dtype=np.int64)

    @classmethod
    def around(cls, cage, resolution):
        if not isinstance(resolution, (int, np.integer)) or resolution < 4:
            raise ValueError(f"resolution must be an integer of at least 4, not {resolution!r}")
        used = np.unique(cage.triangles)
        lo, hi = cage.vertices[used].min(axis=0), cage.vertices[used].max(axis=0)
        extent = hi - lo
        h = extent.max() / resolution
        centre = 0.5 * (lo + hi)
        needed = np.ceil(extent / h - 1e-9).astype(np.int64) + 2 * MARGIN
        cells = -(-needed // ALIGN) * ALIGN
        return cls(centre - 0.5 * h * cells, h, cells)

    @property
    def node_shape(self):
        """(nz, ny, nx)."""
        return tuple(int(c) + 1 for c in self.cells[::-1])

    @property
    def cell_shape(self):
        return tuple(int(c) for c in self.cells[::-1])

    @property
    def n_nodes(self):
        return int(np.prod(self.node_shape))

    def index_coordinates(self, points):
        """Points in grid units: node (i, j, k) is at (i, j, k)."""
        return (np.asarray(points, dtype=np.float64) - self.origin) / self.spacing

    def node_positions(self, flat_indices):
        nz, ny, nx = self.node_shape
        k, rest = np.divmod(np.asarray(flat_indices, dtype=np.int64), ny * nx)
        j, i = np.divmod(rest, nx)
        return self.origin + self.spacing * np.stack([i, j, k], axis=1).astype(np.float64)

    def to_dict(self):
        return {"origin": self.origin.tolist(), "spacing": self.spacing, "cells": self.cells.tolist()}


def boundary_cells(grid, cage):
    """(nz, ny, nx) bool: cells the closed cage surface touches (conservative overlap test)."""
    out = np.zeros(grid.cell_shape, dtype=bool)
    q = grid.index_coordinates(cage.vertices)
    cells = grid.cells
    eps = OVERLAP_EPSILON
    half = 0.5 + eps
    for tri in cage.triangles:
        v = q[tri]                                            # (3, 3) corners in grid units
        lo = np.clip(np.floor(v.min(axis=0) - eps).astype(np.int64), 0, cells - 1)
        hi = np.clip(np.floor(v.max(axis=0) + eps).astype(np.int64), 0, cells - 1)
        edges = np.array([v[1] - v[0], v[2] - v[1], v[0] - v[2]])
        normal = np.cross(edges[0], edges[1])
        axes = [normal] + [np.cross(np.eye(3)[a], e) for a in range(3) for e in edges]
        axes = np.array(axes)                                 # (10, 3)
        radius = half * np.abs(axes).sum(axis=1)              # box projection radius per axis
        projected = v @ axes.T                                # (3 corners, 10 axes)
        pmin, pmax = projected.min(axis=0), projected.max(axis=0)
        ranges = [np.arange(lo[d], hi[d] + 1) for d in range(3)]
        # chunk along z so that the candidate block stays small
        per_slice = len(ranges[0]) * len(ranges[1])
        step = max(1, BLOCK // max(per_slice, 1))
        for z0 in range(0, len(ranges[2]), step):
            zs = ranges[2][z0:z0 + step]
            cz, cy, cx = np.meshgrid(zs, ranges[1], ranges[0], indexing="ij")
            centres = np.stack([cx, cy, cz], axis=-1).reshape(-1, 3) + 0.5
            c = centres @ axes.T                              # (m, 10)
            overlap = np.all((pmin[None] - c <= radius[None]) & (pmax[None] - c >= -radius[None]), axis=1)
            hit = overlap.reshape(cz.shape)
            out[zs[0]:zs[-1] + 1, lo[1]:hi[1] + 1, lo[0]:hi[0] + 1] |= hit
    return out


def classify_cells(grid, cage):
    """(nz, ny, nx) uint8 cell labels: EXTERIOR, BOUNDARY or INTERIOR."""
    boundary = boundary_cells(grid, cage)
    labels, count = ndimage.label(~boundary)                  # 6-connected components
    border = np.zeros_like(boundary)
    border[[0, -1], :, :] = border[:, [0, -1], :] = border[:, :, [0, -1]] = True
    outside_labels = np.unique(labels[border & ~boundary])
    exterior = np.isin(labels, outside_labels) & ~boundary
    out = np.full(boundary.shape, INTERIOR, dtype=np.uint8)
    out[exterior] = EXTERIOR
    out[boundary] = BOUNDARY
    return out


def node_labels(cell_labels):
    """(nz+1, ny+1, nx+1) uint8: FIXED (corner of a boundary cell), UNKNOWN (all eight cells
    interior) or EXTERIOR."""
    shape = tuple(n + 1 for n in cell_labels.shape)
    touches_boundary = np.zeros(shape, dtype=bool)
    all_interior = np.ones(shape, dtype=bool)
    padded_interior = np.zeros(shape, dtype=bool)
    for dz in (0, 1):
        for dy in (0, 1):
            for dx in (0, 1):
                window = (slice(dz, dz + cell_labels.shape[0]), slice(dy, dy + cell_labels.shape[1]),
                          slice(dx, dx + cell_labels.shape[2]))
                touches_boundary[window] |= cell_labels == BOUNDARY
                padded_interior[...] = False
                padded_interior[window] = cell_labels == INTERIOR
                all_interior &= padded_interior
    out = np.full(shape, EXTERIOR, dtype=np.uint8)
    out[all_interior] = UNKNOWN
    out[touches_boundary] = FIXED
    return out


def locate(grid, points):
    """Cell of each point as (nz, ny, nx) indices, its fractional position, and whether it is on
    the grid at all. Points on the far face of the last cell belong to that cell."""
    q = grid.index_coordinates(points)
    cell = np.floor(q).astype(np.int64)
    on_grid = np.all((q >= 0) & (q <= grid.cells), axis=1)
    cell = np.clip(cell, 0, grid.cells - 1)
    return cell, q - cell, on_grid


def points_inside(grid, cell_labels, points, cage):
    """Which points lie inside the cage (or within INSIDE_SLACK cage sizes of its surface).

    Points in interior cells are inside and points off the grid or in exterior cells outside,
    from the classification alone; points in boundary cells get an exact test (generalized
    winding number above one half, or on the surface).
    """
    cell, _, on_grid = locate(grid, points)
    label = np.where(on_grid, cell_labels[cell[:, 2], cell[:, 1], cell[:, 0]], EXTERIOR)
    inside = label == INTERIOR
    near = np.flatnonzero(label == BOUNDARY)
    if near.size:
        p = points[near]
        exact = winding_numbers(p, cage) > 0.5
        undecided = np.flatnonzero(~exact)
        if undecided.size:
            exact[undecided] = closest_cage_points(p[undecided], cage)[2] <= INSIDE_SLACK * cage.scale
        inside[near] = exact
    return inside


def interpolation_matrices(grid, points, *, gradients=False):
    """Trilinear interpolation ``T`` (n, nodes) at ``points`` (CSR, 8 entries a row) and, with
    ``gradients``, its derivatives d/dx, d/dy, d/dz in world units."""
    cell, f, _ = locate(grid, points)
    nz, ny, nx = grid.node_shape
    n = len(points)
    rows = np.repeat(np.arange(n), 8)
    columns, values = [], []
    derivative = [[], [], []]
    for dz in (0, 1):
        for dy in (0, 1):
            for dx in (0, 1):
                offset = np.array([dx, dy, dz])
                node = ((cell[:, 2] + dz) * ny + cell[:, 1] + dy) * nx + cell[:, 0] + dx
                factors = np.where(offset == 1, f, 1 - f)       # (n, 3)
                columns.append(node)
                values.append(factors.prod(axis=1))
                if gradients:
                    for axis in range(3):
                        others = np.prod(np.delete(factors, axis, axis=1), axis=1)
                        sign = 1.0 if offset[axis] else -1.0
                        derivative[axis].append(sign * others / grid.spacing)
    columns = np.stack(columns, axis=1).ravel()

    def matrix(parts):
        return sparse.csr_matrix((np.stack(parts, axis=1).ravel(), (rows, columns)),
                                 shape=(n, grid.n_nodes))

    T = matrix(values)
    return (T, [matrix(d) for d in derivative]) if gradients else (T, None)


# --- the boundary scheme: crossings of grid edges with the cage (symmetric Shortley-Weller) ----------

#: A node closer than this (in cells, along a grid axis) to the cage becomes a Dirichlet node.
THETA_MIN = 1e-4
#: Inclusive tolerance of the line-triangle test (barycentric units), so that shared edges and
#: vertices are found by every triangle around them.
CROSSING_EPSILON = 1e-10


def axis_crossings(grid, cage):
    """Every intersection of a grid line (parallel to an axis, through nodes) with a cage triangle.

    Returns a dict of arrays, one entry per intersection: ``axis`` (0, 1, 2 = x, y, z), ``node``
    (flat index of the node at the floor of the intersection along the line), ``fraction`` (its
    position past that node, in [0, 1)), ``triangle`` and ``bary`` (barycentric coordinates in the
    triangle, (m, 3), non-negative, summing to one). Lines lying in a triangle's plane skip it
    (the other axes find that triangle).
    """
    q = grid.index_coordinates(cage.vertices)
    tris = np.asarray(cage.triangles, dtype=np.int64)
    nz, ny, nx = grid.node_shape
    size = np.array([nx, ny, nz])
    out = {k: [] for k in ("axis", "node", "fraction", "triangle", "bary")}
    for d in range(3):
        a, b = (d + 1) % 3, (d + 2) % 3
        P = q[tris][:, :, [a, b]]                                   # (T, 3, 2)
        lo = np.ceil(P.min(axis=1) - 1e-9).astype(np.int64)
        hi = np.floor(P.max(axis=1) + 1e-9).astype(np.int64)
        lo = np.maximum(lo, 0)
        hi = np.minimum(hi, size[[a, b]] - 1)
        na, nb = np.maximum(hi[:, 0] - lo[:, 0] + 1, 0), np.maximum(hi[:, 1] - lo[:, 1] + 1, 0)
        counts = na * nb
        e1, e2 = P[:, 1] - P[:, 0], P[:, 2] - P[:, 0]
        area = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
        scale = np.abs(e1).sum(axis=1) * np.abs(e2).sum(axis=1)
        counts[np.abs(area) <= 1e-12 * np.maximum(scale, 1e-300)] = 0
        total = int(counts.sum())
        if total == 0:
            continue
        t = np.repeat(np.arange(len(tris)), counts)
        offset = np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts)
        ja = lo[t, 0] + offset % na[t]
        jb = lo[t, 1] + offset // na[t]
        r = np.stack([ja, jb], axis=1) - P[t, 0]
        l1 = (r[:, 0] * e2[t, 1] - r[:, 1] * e2[t, 0]) / area[t]
        l2 = (e1[t, 0] * r[:, 1] - e1[t, 1] * r[:, 0]) / area[t]
        bary = np.stack([1 - l1 - l2, l1, l2], axis=1)
        hit = np.all(bary >= -CROSSING_EPSILON, axis=1)
        t, ja, jb, bary = t[hit], ja[hit], jb[hit], np.clip(bary[hit], 0, None)
        bary /= bary.sum(axis=1, keepdims=True)
        along = np.einsum("mk,mk->m", bary, q[tris[t], d])
        keep = (along >= 0) & (along <= size[d] - 1)
        t, ja, jb, bary, along = t[keep], ja[keep], jb[keep], bary[keep], along[keep]
        base = np.minimum(np.floor(along).astype(np.int64), size[d] - 2)
        ijk = np.zeros((len(t), 3), dtype=np.int64)
        ijk[:, d], ijk[:, a], ijk[:, b] = base, ja, jb
        out["axis"].append(np.full(len(t), d))
        out["node"].append((ijk[:, 2] * ny + ijk[:, 1]) * nx + ijk[:, 0])
        out["fraction"].append(along - base)
        out["triangle"].append(t)
        out["bary"].append(bary)
    if not out["axis"]:
        return {"axis": np.zeros(0, np.int64), "node": np.zeros(0, np.int64), "fraction": np.zeros(0),
                "triangle": np.zeros(0, np.int64), "bary": np.zeros((0, 3))}
    return {k: np.concatenate(v) for k, v in out.items()}


class BoundaryScheme:
    """The grid system of harmonic coordinates with the cage's hat functions imposed on the cage.

    Built by :func:`boundary_scheme`. Node arrays are flat (C order); directions are numbered
    ``2 * axis + (0 for -, 1 for +)``.

    Attributes
    ----------
    labels : (nz+1, ny+1, nx+1) uint8
        UNKNOWN (inside the cage, solved), FIXED (within THETA_MIN cells of the cage along an
        axis: Dirichlet value = the hat functions at that crossing) or EXTERIOR.
    theta : (nodes, 6) float64
        First crossing of the edge from each node in each direction, in cells (inf: none).
    diag : (nodes,) float64
        Diagonal of the operator at the unknowns (sum of the coupling weights), 0 elsewhere.
    links : (nodes,) uint8
        Bit ``direction`` set where an unknown is coupled (weight 1) to an unknown neighbour.
    rhs : (nodes, V) sparse CSR
        Right-hand sides: sum over crossings of (1/theta) x hat values, plus the values of
        Dirichlet neighbours (weight 1).
    known : (nodes, V) sparse CSR
        Values of the FIXED nodes and the extension at EXTERIOR corners of non-exterior cells
        (zero rows elsewhere).
    repaired : int
        Unknown-exterior edges with no crossing found (rounding; given a crossing at mid-edge
        with the hat functions at the cage point closest to it).
    """

    def __init__(self, **fields):
        self.__dict__.update(fields)


def _hat_rows(triangles, bary, cage, weights=None):
    """(m, 3) column indices and values of the hat functions of the given triangles/barycentrics."""
    cols = np.asarray(cage.triangles, dtype=np.int64)[triangles]
    vals = bary if weights is None else bary * weights[:, None]
    return cols, vals


def boundary_scheme(grid, cage, cell_labels):
    """The symmetric Shortley-Weller system (see :class:`BoundaryScheme` and harmonic.py)."""
    nz, ny, nx = grid.node_shape
    n_nodes = nz * ny * nx
    V = cage.n_vertices
    strides = np.array([1, nx, nx * ny])
    X = axis_crossings(grid, cage)
    # candidate entries: (node, direction, theta, crossing index)
    m = len(X["axis"])
    idx = np.arange(m)
    node = np.concatenate([X["node"], X["node"] + strides[X["axis"]]])
    direction = np.concatenate([2 * X["axis"] + 1, 2 * X["axis"]])
    theta = np.concatenate([X["fraction"], 1 - X["fraction"]])
    crossing = np.concatenate([idx, idx])
    key = node * 6 + direction
    order = np.lexsort((theta, key))
    key, theta_s, crossing_s = key[order], theta[order], crossing[order]
    first = np.ones(len(key), dtype=bool)
    first[1:] = key[1:] != key[:-1]
    key, theta_s, crossing_s = key[first], theta_s[first], crossing_s[first]
    first_theta = np.full((n_nodes, 6), np.inf)
    first_crossing = np.full((n_nodes, 6), -1, dtype=np.int64)
    first_theta.ravel()[key] = theta_s
    first_crossing.ravel()[key] = crossing_s

    # node labels: Dirichlet where a crossing is within THETA_MIN, else inside / exterior
    nearest_dir = np.argmin(first_theta, axis=1)
    nearest = first_theta[np.arange(n_nodes), nearest_dir]
    fixed = nearest < THETA_MIN
    cells = np.asarray(cell_labels)
    shape = grid.node_shape
    touches = {lab: np.zeros(shape, dtype=bool) for lab in (BOUNDARY, INTERIOR)}
    all_interior = np.ones(shape, dtype=bool)
    for dz in (0, 1):
        for dy in (0, 1):
            for dx in (0, 1):
                window = (slice(dz, dz + cells.shape[0]), slice(dy, dy + cells.shape[1]),
                          slice(dx, dx + cells.shape[2]))
                for lab in touches:
                    touches[lab][window] |= cells == lab
                padded = np.zeros(shape, dtype=bool)
                padded[window] = cells == INTERIOR
                all_interior &= padded
    near = np.flatnonzero(touches[BOUNDARY].ravel() & ~fixed)
    inside = all_interior.ravel() & ~fixed
    if near.size:
        inside[near] = winding_numbers(grid.node_positions(near), cage) > 0.5
    labels = np.zeros(n_nodes, dtype=np.uint8)
    labels[inside] = UNKNOWN
    labels[fixed] = FIXED

    tri = np.asarray(cage.triangles, dtype=np.int64)
    rows, cols, vals = [], [], []                      # known values (FIXED and extension)
    fixed_nodes = np.flatnonzero(fixed)
    c = first_crossing[fixed_nodes, nearest_dir[fixed_nodes]]
    rows.append(np.repeat(fixed_nodes, 3))
    cols.append(tri[X["triangle"][c]].ravel())
    vals.append(X["bary"][c].ravel())

    # the operator at the unknowns
    unknown = np.flatnonzero(inside)
    diag = np.zeros(n_nodes)
    links = np.zeros(n_nodes, dtype=np.uint8)
    r_rows, r_cols, r_vals = [], [], []
    repaired = []
    signs = np.array([-1, 1])
    for direction in range(6):
        axis, sign = divmod(direction, 2)
        neighbour = unknown + signs[sign] * strides[axis]
        th = first_theta[unknown, direction]
        crossed = th <= 1
        w = np.where(crossed, 1 / np.where(crossed, th, 1), 1.0)
        diag[unknown] += w
        lab = labels[neighbour]
        linked = ~crossed & (lab == UNKNOWN)
        links[unknown[linked]] |= np.uint8(1 << direction)
        cu = first_crossing[unknown[crossed], direction]
        r_rows.append(np.repeat(unknown[crossed], 3))
        r_cols.append(tri[X["triangle"][cu]].ravel())
        r_vals.append((X["bary"][cu] * w[crossed][:, None]).ravel())
        to_fixed = ~crossed & (lab == FIXED)
        if to_fixed.any():
            r_rows.append(("fixed", unknown[to_fixed], neighbour[to_fixed]))
        leak = ~crossed & (lab == EXTERIOR)
        if leak.any():
            repaired.append((unknown[leak], neighbour[leak], direction))
    n_repaired = 0
    for i, nb, direction in repaired:
        n_repaired += len(i)
        mid = 0.5 * (grid.node_positions(i) + grid.node_positions(nb))
        t, bary, _ = closest_cage_points(mid, cage)
        diag[i] += 2.0 - 1.0                            # weight 1/0.5 instead of the 1 counted
        r_rows.append(np.repeat(i, 3))
        r_cols.append(tri[t].ravel())
        r_vals.append((2 * bary).ravel())
    known = sparse.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                              shape=(n_nodes, V))
    rhs_parts = []
    for a in r_rows:
        if isinstance(a, tuple):
            _, i, nb = a
            block = known[nb].tocoo()
            rhs_parts.append(sparse.csr_matrix((block.data, (i[block.row], block.col)), shape=(n_nodes, V)))
    coo_rows = [a for a in r_rows if not isinstance(a, tuple)]
    rhs = sparse.csr_matrix((np.concatenate(r_vals) if r_vals else np.zeros(0),
                             (np.concatenate(coo_rows) if coo_rows else np.zeros(0, np.int64),
                              np.concatenate(r_cols) if r_cols else np.zeros(0, np.int64))),
                            shape=(n_nodes, V))
    for part in rhs_parts:
        rhs = rhs + part

    # extension at the exterior corners of non-exterior cells: the hat values at the node's own
    # crossings within one cell (constant extension across the cage along the axis), weighted by
    # 1/theta; nodes with none get the hat values at their closest cage point
    needed = np.flatnonzero((touches[BOUNDARY] | touches[INTERIOR]).ravel() & (labels == EXTERIOR))
    if needed.size:
        th = first_theta[needed]
        has = np.isfinite(th) & (th <= 1)
        with_crossing = has.any(axis=1)
        e_rows, e_cols, e_vals = [], [], []
        sub = np.flatnonzero(with_crossing)
        if sub.size:
            weight = np.where(has[sub], 1 / np.maximum(np.where(has[sub], th[sub], 1), THETA_MIN), 0)
            weight /= weight.sum(axis=1, keepdims=True)
            for direction in range(6):
                ok = has[sub, direction]
                cu = first_crossing[needed[sub[ok]], direction]
                e_rows.append(np.repeat(needed[sub[ok]], 3))
                e_cols.append(tri[X["triangle"][cu]].ravel())
                e_vals.append((X["bary"][cu] * weight[ok, direction][:, None]).ravel())
        rest = needed[~with_crossing]
        if rest.size:
            t, bary, _ = closest_cage_points(grid.node_positions(rest), cage)
            e_rows.append(np.repeat(rest, 3))
            e_cols.append(tri[t].ravel())
            e_vals.append(bary.ravel())
        known = known + sparse.csr_matrix((np.concatenate(e_vals), (np.concatenate(e_rows),
                                                                    np.concatenate(e_cols))),
                                          shape=(n_nodes, V))
    known.sum_duplicates()
    rhs.sum_duplicates()
    return BoundaryScheme(labels=labels.reshape(shape), theta=first_theta, diag=diag, links=links,
                          rhs=rhs.tocsr(), known=known.tocsr(), repaired=n_repaired,
                          fixed_nodes=fixed_nodes, unknown_nodes=unknown)
