"""Geometric queries on a cage: its normalized frame, edge table, generalized winding numbers (the
inside test), and distances and closest points from points to its triangles.

Implementation notes: ``docs/guide/implementation.md``.
"""
import numpy as np

from ..backend.engine import LANES, NUMPY, resolve_device
from ..backend.kernel_host import item_sizes
from ..tolerances import AMBIGUOUS_WINDING

#: Point x triangle pairs per NumPy block.
BLOCK = 1 << 20
#: Winding numbers of at least this many point x triangle pairs are computed by the kernel (NumPy
#: takes about 0.6 s a million pairs, the warm kernel a millisecond for the first hundred thousand).
KERNEL_PAIRS = 1 << 14


def normalized_cage_frame(cage, points):
    """Points and cage vertices about the cage's centre, in units of its size."""
    return (points - cage.centre) / cage.scale, (cage.vertices - cage.centre) / cage.scale


def triangle_edge_table(triangles):
    """Unique undirected edges ``(E, 2)`` and, per triangle, the edge opposite each corner ``(F, 3)``."""
    triangles = np.asarray(triangles, dtype=np.int64)
    opposite = np.stack([triangles[:, [1, 2]], triangles[:, [2, 0]], triangles[:, [0, 1]]], axis=1)
    keys = np.sort(opposite.reshape(-1, 2), axis=1)
    edges, inverse = np.unique(keys, axis=0, return_inverse=True)
    return edges, inverse.reshape(-1, 3)


def _blocks(n, triangles):
    """Slices of at most BLOCK point x triangle pairs."""
    step = max(1, BLOCK // max(1, triangles))
    return (slice(start, min(start + step, n)) for start in range(0, n, step))


def winding_numbers(points, cage, *, device=None):
    """Generalized winding numbers ``(n,)`` float64 of ``points`` with respect to ``cage``: the sum
    of the signed solid angles of its triangles over 4 pi (1 inside, 0 outside, 1/2 on the
    surface; Van Oosterom & Strackee's formula, Jacobson et al. 2013), in the cage's normalized frame.
    In the float64 OpenCL kernel ``kernels/winding.cl`` on ``device`` (as the coordinates take it;
    the default device when None) for more than KERNEL_PAIRS point-triangle pairs, else, or where
    the device has no float64, in NumPy (:func:`winding_numbers_numpy`)."""
    local, vertices = normalized_cage_frame(cage, np.asarray(points, dtype=np.float64))
    corners = vertices[cage.triangles]
    engine = None if len(local) * len(corners) < KERNEL_PAIRS else resolve_device(device)
    if engine is None or engine == NUMPY or not engine.has_float64:
        return winding_numbers_numpy(local, corners)
    import pyopencl as cl

    kernel = cl.Kernel(engine.program("winding", "float64"), "winding_numbers")
    flags = cl.mem_flags
    out = np.empty(len(local))
    step = max(1, min(len(local), int(engine.device.max_mem_alloc_size) // 24))
    corner_buffer = cl.Buffer(engine.context, flags.READ_ONLY | flags.COPY_HOST_PTR,
                              hostbuf=np.ascontiguousarray(corners))
    for start in range(0, len(local), step):
        part = np.ascontiguousarray(local[start:start + step])
        point_buffer = cl.Buffer(engine.context, flags.READ_ONLY | flags.COPY_HOST_PTR, hostbuf=part)
        out_buffer = cl.Buffer(engine.context, flags.WRITE_ONLY, part.nbytes // 3)
        kernel(engine.queue, *item_sizes(-(-len(part) // LANES["float64"])), point_buffer, corner_buffer,
               np.int32(len(part)), np.int32(len(corners)), out_buffer)
        cl.enqueue_copy(engine.queue, out[start:start + len(part)], out_buffer)
    engine.queue.finish()
    return out


def winding_numbers_numpy(local, corners):
    """The NumPy twin of ``kernels/winding.cl``: winding numbers of normalized points ``local``
    ``(n, 3)`` for the triangles ``corners`` ``(T, 3, 3)`` of the same frame."""
    out = np.empty(len(local))
    for rows in _blocks(len(local), len(corners)):
        p = local[rows, None, :]
        a, b, c = (corners[None, :, k] - p for k in range(3))
        la, lb, lc = (np.linalg.norm(x, axis=2) for x in (a, b, c))
        det = _dot(a, np.cross(b, c))
        denominator = la * lb * lc + _dot(a, b) * lc + _dot(a, c) * lb + _dot(b, c) * la
        out[rows] = 2.0 * np.arctan2(det, denominator).sum(axis=1) / (4.0 * np.pi)
    return out


def inside_cage(points, cage, *, winding=None):
    """``(n,)`` bool: which points lie inside ``cage`` (winding number above 1/2).

    ``winding``: winding numbers already computed (e.g. by a float32 kernel); those within
    :data:`~spacedeform.tolerances.AMBIGUOUS_WINDING` of 1/2 are recomputed here in float64.
    """
    points = np.asarray(points, dtype=np.float64)
    if winding is None:
        winding = winding_numbers(points, cage)
    else:
        winding = np.array(winding, dtype=np.float64)
        unsure = np.flatnonzero(np.abs(winding - 0.5) < AMBIGUOUS_WINDING)
        if unsure.size:
            winding[unsure] = winding_numbers(points[unsure], cage)
    return winding > 0.5


def _dot(x, y):
    return np.einsum("...k,...k->...", x, y)


def _closest_candidates(p, a, b, c, normal):
    """For points ``p`` ``(P, 1, 3)`` and triangles (corners ``a, b, c`` and unit ``normal``,
    ``(T, 3)`` each): the closest points on the three edges and the foot on the plane
    ``(4, P, T, 3)``, their distances ``(4, P, T)`` (the foot's infinite where it falls outside
    the triangle), and the signed height above the plane ``(P, T)``."""
    candidates, lengths = [], []
    for u, w in ((a, b), (b, c), (c, a)):
        e = w - u
        with np.errstate(invalid="ignore", divide="ignore"):
            t = np.clip(_dot(p - u, e) / _dot(e, e), 0, 1)
        q = u + t[..., None] * e
        candidates.append(q)
        lengths.append(np.linalg.norm(p - q, axis=2))
    height = _dot(p - a, normal)
    foot = p - height[..., None] * normal
    inside = np.ones(height.shape, dtype=bool)
    for u, w in ((a, b), (b, c), (c, a)):
        inside &= _dot(np.cross(w - u, foot - u), normal) >= 0
    candidates.append(foot)
    lengths.append(np.where(inside, np.abs(height), np.inf))
    return np.stack(candidates), np.stack(lengths), height


def _unit_normals(corners):
    normal = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    return normal / np.linalg.norm(normal, axis=1, keepdims=True)


def triangle_distances(points, corners):
    """Distance ``(n, T)`` from each point to each triangle (corners ``(T, 3, 3)``), and the signed
    height ``(n, T)`` of each point above each triangle's plane (along its unit normal)."""
    points = np.asarray(points, dtype=np.float64)
    normal = _unit_normals(corners)
    a, b, c = corners[:, 0], corners[:, 1], corners[:, 2]
    distance = np.empty((len(points), len(corners)))
    height = np.empty((len(points), len(corners)))
    for rows in _blocks(len(points), len(corners)):
        _, lengths, height[rows] = _closest_candidates(points[rows, None, :], a, b, c, normal)
        distance[rows] = lengths.min(axis=0)
    return distance, height


def candidate_triangles(points, corners, slack=1e-9):
    """``(point, triangle)`` index pairs ``(2, k)``, sorted by point then triangle, holding for each
    point every triangle (corners ``(T, 3, 3)``) whose distance can be within a factor ``1 + slack``
    of its nearest: those whose bounding sphere comes no farther than the nearest corner. A few
    per point near a cage, where :func:`triangle_distances` computes them all."""
    from scipy.spatial import cKDTree

    points = np.asarray(points, dtype=np.float64)
    nearest_corner = cKDTree(corners.reshape(-1, 3)).query(points)[0]           # >= the nearest distance
    centre = corners.mean(axis=1)
    radius = np.linalg.norm(corners - centre[:, None], axis=2).max(axis=1)
    centre_squared = np.einsum("ij,ij->i", centre, centre)
    pairs = []
    for rows in _blocks(len(points), len(corners)):
        # |x - centre| - radius <= each distance: kept where |x - centre|^2 <= (bound + radius)^2
        p = points[rows]
        magnitude = np.einsum("ij,ij->i", p, p)[:, None] + centre_squared        # bounds the rounding
        squared = magnitude - 2.0 * (p @ centre.T)
        reach = nearest_corner[rows, None] * (1 + slack) + 1e-300 + radius
        point, triangle = np.nonzero(squared <= reach * reach + 1e-12 * magnitude)
        pairs.append(np.stack([point + rows.start, triangle]))
    return np.concatenate(pairs, axis=1) if pairs else np.zeros((2, 0), dtype=np.int64)


def pair_distances(points, corners, pairs):
    """Distance ``(k,)`` of each ``(point, triangle)`` pair (:func:`candidate_triangles`) and the
    point's signed height above the triangle's plane ``(k,)``: the values of :func:`triangle_distances`."""
    point, triangle = pairs
    found = corners[triangle][:, :, None, :]                                      # (k, 3, 1, 3)
    normal = _unit_normals(corners)[triangle][:, None, :]
    _, lengths, height = _closest_candidates(np.asarray(points, dtype=np.float64)[point][:, None, :],
                                             found[:, 0], found[:, 1], found[:, 2], normal)
    return lengths.min(axis=0)[:, 0], height[:, 0]


def closest_cage_points(points, cage):
    """Closest point of the cage surface to each point: ``(triangle, barycentric (n, 3), distance)``;
    of equally near triangles, the first. Measured on :func:`candidate_triangles` only (a few per
    point where the brute force measured every triangle: 9,071 points by 320 triangles, 2.3 s)."""
    points = np.asarray(points, dtype=np.float64)
    corners = cage.vertices[cage.triangles]
    point, triangle = candidate_triangles(points, corners)
    found = corners[triangle][:, :, None, :]                                      # (k, 3, 1, 3)
    normal = _unit_normals(corners)[triangle][:, None, :]
    candidates, lengths, _ = _closest_candidates(points[point][:, None, :], found[:, 0], found[:, 1],
                                                 found[:, 2], normal)
    which = np.argmin(lengths[:, :, 0], axis=0)                                  # (k,): edge or foot
    pair = np.arange(len(point))
    distance = lengths[which, pair, 0]
    # per point, its pair of least distance (pairs sorted by point, then triangle)
    order = np.lexsort((triangle, distance, point))
    nearest = order[np.searchsorted(point[order], np.arange(len(points)))]
    best_triangle, best = triangle[nearest], distance[nearest]
    best_point = candidates[which[nearest], nearest, 0]
    found = corners[best_triangle]                                   # (n, 3, 3)
    e1, e2 = found[:, 1] - found[:, 0], found[:, 2] - found[:, 0]
    r = best_point - found[:, 0]
    d11, d12, d22 = _dot(e1, e1), _dot(e1, e2), _dot(e2, e2)
    r1, r2 = _dot(r, e1), _dot(r, e2)
    det = d11 * d22 - d12 * d12
    beta, gamma = (d22 * r1 - d12 * r2) / det, (d11 * r2 - d12 * r1) / det
    bary = np.clip(np.stack([1 - beta - gamma, beta, gamma], axis=1), 0, None)
    return best_triangle, bary / bary.sum(axis=1, keepdims=True), best


def projected_barycentric(points, corners):
    """Barycentric coordinates ``(m, 3)`` (clamped to the triangle) of points ``(m, 3)`` projected
    on their triangles ``(m, 3, 3)``, one triangle per point."""
    a, b, c = corners[:, 0], corners[:, 1], corners[:, 2]
    normal = np.cross(b - a, c - a)
    area2 = _dot(normal, normal)
    bary = np.stack([_dot(np.cross(c - b, points - b), normal), _dot(np.cross(a - c, points - c), normal),
                     _dot(np.cross(b - a, points - a), normal)], axis=1) / area2[:, None]
    bary = np.clip(bary, 0.0, None)
    return bary / bary.sum(axis=1, keepdims=True)
