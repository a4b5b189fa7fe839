"""The boundary scheme of harmonic coordinates: crossings of grid lines with the cage and the
symmetric Shortley-Weller system with the cage's hat functions imposed on the cage."""
from typing import NamedTuple

import numpy as np
from scipy import sparse

from ...mesh.queries import closest_cage_points, winding_numbers
from .grid import BOUNDARY, EXTERIOR, FIXED, INTERIOR, classify_cells
from .laplace import UNKNOWN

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
    fixed_nodes, unknown_nodes : int64 ndarrays
        Flat indices of the FIXED and of the UNKNOWN nodes, ascending.
    """

    def __init__(self, **fields):
        self.__dict__.update(fields)


class _FirstCrossings(NamedTuple):
    """Per node and direction, the first crossing of the edge from the node: ``theta`` (nodes, 6), in
    cells (inf: none), and ``index`` (nodes, 6) (-1: none) into the crossings' cage vertices
    ``columns`` and barycentric coordinates ``bary`` ((crossings, 3) each)."""
    theta: np.ndarray
    index: np.ndarray
    columns: np.ndarray
    bary: np.ndarray


def boundary_scheme(grid, cage, cell_labels):
    """The symmetric Shortley-Weller system (see :class:`BoundaryScheme`)."""
    shape = (grid.n_nodes, cage.n_vertices)
    first, (corner_boundary, corner_interior, _), labels = _labelled(grid, cage, cell_labels)
    fixed_nodes, unknown = np.flatnonzero(labels == FIXED), np.flatnonzero(labels == UNKNOWN)
    known = _coo([_fixed_values(first, fixed_nodes)], shape)
    diag, links, terms = _operator(grid, first, labels, unknown)
    couplings = _fixed_couplings(grid, first, labels, unknown, known)
    repaired, repairs = _repairs(grid, cage, first, labels, unknown)
    np.add.at(diag, repaired, 1.0)                      # weight 1/0.5 instead of the 1 counted
    rhs = sum((_coo([c], shape) for c in couplings), _coo(terms + repairs, shape))
    extension = _extension(grid, cage, first, labels, corner_boundary | corner_interior)
    if extension:
        known = known + _coo(extension, shape)
    return BoundaryScheme(labels=labels.reshape(grid.node_shape), theta=first.theta, diag=diag, links=links,
                          rhs=rhs, known=known, repaired=len(repaired), fixed_nodes=fixed_nodes,
                          unknown_nodes=unknown)


def coarse_operator(grid, cage):
    """The scheme's operator on a coarse multigrid level's ``grid`` (the same cage at a multiple of
    the spacing): ``(labels, diag, links)`` as :func:`boundary_scheme` builds them, without its
    right-hand side. As the multigrid's coarse operators they took the CG from 6-7 iterations a
    batch to 5 at 32^3-128^3 (162-vertex cage), where the plain 7-point Laplacian on the coarsened
    unknowns puts the boundary up to a coarse cell away."""
    first, _, labels = _labelled(grid, cage, classify_cells(grid, cage))
    unknown = np.flatnonzero(labels == UNKNOWN)
    diag, links, _ = _operator(grid, first, labels, unknown)
    for inner, _ in _leaks(grid, first, labels, unknown):
        np.add.at(diag, inner, 1.0)                    # as boundary_scheme's repairs
    return labels.reshape(grid.node_shape), diag, links


def _labelled(grid, cage, cell_labels):
    """The first crossings, the corner masks of the cell labels and the node labels."""
    first = _first_crossings(grid, cage)
    corners = _corner_masks(cell_labels)
    return first, corners, _node_labels(grid, cage, first, corners[0], corners[2])


def _first_crossings(grid, cage):
    """The first crossing of the edge from each node in each direction (a :class:`_FirstCrossings`)."""
    nz, ny, nx = grid.node_shape
    X = axis_crossings(grid, cage)
    strides = np.array([1, nx, nx * ny])
    node = np.concatenate([X["node"], X["node"] + strides[X["axis"]]])
    direction = np.concatenate([2 * X["axis"] + 1, 2 * X["axis"]])
    theta = np.concatenate([X["fraction"], 1 - X["fraction"]])
    crossing = np.tile(np.arange(len(X["axis"])), 2)
    key = node * 6 + direction
    order = np.lexsort((theta, key))
    key, theta, crossing = key[order], theta[order], crossing[order]
    first = np.ones(len(key), dtype=bool)
    first[1:] = key[1:] != key[:-1]
    first_theta = np.full((grid.n_nodes, 6), np.inf)
    first_index = np.full((grid.n_nodes, 6), -1, dtype=np.int64)
    first_theta.ravel()[key[first]] = theta[first]
    first_index.ravel()[key[first]] = crossing[first]
    columns = np.asarray(cage.triangles, dtype=np.int64)[X["triangle"]]
    return _FirstCrossings(first_theta, first_index, columns, X["bary"])


def _corner_masks(cell_labels):
    """Flat node masks: corner of a boundary cell, corner of an interior cell, all eight cells interior."""
    cells = np.asarray(cell_labels)
    shape = tuple(n + 1 for n in cells.shape)
    corner_boundary, corner_interior = np.zeros(shape, dtype=bool), np.zeros(shape, dtype=bool)
    all_interior = np.ones(shape, dtype=bool)
    for offset in np.ndindex(2, 2, 2):
        window = tuple(slice(d, d + n) for d, n in zip(offset, cells.shape))
        corner_boundary[window] |= cells == BOUNDARY
        corner_interior[window] |= cells == INTERIOR
        padded = np.zeros(shape, dtype=bool)
        padded[window] = cells == INTERIOR
        all_interior &= padded
    return corner_boundary.ravel(), corner_interior.ravel(), all_interior.ravel()


def _node_labels(grid, cage, first, corner_boundary, all_interior):
    """Flat node labels: FIXED within THETA_MIN of a crossing, else UNKNOWN inside the cage, else EXTERIOR."""
    fixed = first.theta.min(axis=1) < THETA_MIN
    inside = all_interior & ~fixed
    near = np.flatnonzero(corner_boundary & ~fixed)
    if near.size:
        inside[near] = winding_numbers(grid.node_positions(near), cage) > 0.5
    labels = np.full(grid.n_nodes, EXTERIOR, dtype=np.uint8)
    labels[inside] = UNKNOWN
    labels[fixed] = FIXED
    return labels


def _fixed_values(first, fixed_nodes):
    """Triplets of the known values of the fixed nodes: the hat values at their nearest crossing."""
    c = first.index[fixed_nodes, np.argmin(first.theta[fixed_nodes], axis=1)]
    return _hat_triplets(fixed_nodes, first.columns[c], first.bary[c])


def _operator(grid, first, labels, unknown):
    """The operator at the unknowns: diagonal, links to unknown neighbours and rhs triplets of the crossings."""
    diag = np.zeros(grid.n_nodes)
    links = np.zeros(grid.n_nodes, dtype=np.uint8)
    terms = []
    for direction, neighbour, theta, crossed in _edges(grid, first, unknown):
        w = np.where(crossed, 1 / np.where(crossed, theta, 1), 1.0)
        diag[unknown] += w
        links[unknown[~crossed & (labels[neighbour] == UNKNOWN)]] |= np.uint8(1 << direction)
        c = first.index[unknown[crossed], direction]
        terms.append(_hat_triplets(unknown[crossed], first.columns[c], first.bary[c] * w[crossed][:, None]))
    return diag, links, terms


def _fixed_couplings(grid, first, labels, unknown, known):
    """Rhs triplets of the uncut edges from unknowns to fixed neighbours (weight 1), one per direction."""
    couplings = []
    for _, neighbour, _, crossed in _edges(grid, first, unknown):
        to_fixed = ~crossed & (labels[neighbour] == FIXED)
        if to_fixed.any():
            block = known[neighbour[to_fixed]].tocoo()
            couplings.append((unknown[to_fixed][block.row], block.col, block.data))
    return couplings


def _leaks(grid, first, labels, unknown):
    """Unknown-exterior edges with no crossing, direction by direction: their unknown and exterior ends."""
    for _, neighbour, _, crossed in _edges(grid, first, unknown):
        leak = ~crossed & (labels[neighbour] == EXTERIOR)
        if leak.any():
            yield unknown[leak], neighbour[leak]


def _repairs(grid, cage, first, labels, unknown):
    """Unknown-exterior edges with no crossing: their unknowns and rhs triplets of a mid-edge crossing."""
    nodes, repairs = [np.zeros(0, dtype=np.int64)], []
    for inner, outer in _leaks(grid, first, labels, unknown):
        mid = 0.5 * (grid.node_positions(inner) + grid.node_positions(outer))
        columns, bary = _closest_hats(cage, mid)
        nodes.append(inner)
        repairs.append(_hat_triplets(inner, columns, 2 * bary))
    return np.concatenate(nodes), repairs


def _extension(grid, cage, first, labels, corners):
    """Triplets of the extension at exterior corners: hat values at their crossings or closest cage points."""
    needed = np.flatnonzero(corners & (labels == EXTERIOR))
    theta = first.theta[needed]
    has = np.isfinite(theta) & (theta <= 1)
    with_crossing = has.any(axis=1)
    extension = []
    sub, has, theta = needed[with_crossing], has[with_crossing], theta[with_crossing]
    if sub.size:
        weight = np.where(has, 1 / np.maximum(np.where(has, theta, 1), THETA_MIN), 0)
        weight /= weight.sum(axis=1, keepdims=True)
        for direction in range(6):
            ok = has[:, direction]
            c = first.index[sub[ok], direction]
            extension.append(_hat_triplets(sub[ok], first.columns[c], first.bary[c] * weight[ok, direction][:, None]))
    rest = needed[~with_crossing]
    if rest.size:
        extension.append(_hat_triplets(rest, *_closest_hats(cage, grid.node_positions(rest))))
    return extension


def _edges(grid, first, unknown):
    """Per direction: the unknowns' neighbours, the first crossing's theta and whether it cuts the edge."""
    nz, ny, nx = grid.node_shape
    strides = (1, nx, nx * ny)
    for direction in range(6):
        axis, sign = divmod(direction, 2)
        theta = first.theta[unknown, direction]
        yield direction, unknown + (2 * sign - 1) * strides[axis], theta, theta <= 1


def _hat_triplets(nodes, columns, values):
    """COO triplets (rows, columns, values) of hat values ``values`` at cage vertices ``columns`` ((m, 3))."""
    return np.repeat(nodes, 3), columns.ravel(), values.ravel()


def _closest_hats(cage, points):
    """Cage vertices (m, 3) and hat values (m, 3) at the cage points closest to ``points``."""
    triangle, bary, _ = closest_cage_points(points, cage)
    return np.asarray(cage.triangles, dtype=np.int64)[triangle], bary


def _coo(triplets, shape):
    """CSR matrix summing a list of COO triplets (rows, columns, values)."""
    if not triplets:
        return sparse.csr_matrix(shape)
    rows, columns, values = (np.concatenate(part) for part in zip(*triplets))
    return sparse.csr_matrix((values, (rows, columns)), shape=shape)
