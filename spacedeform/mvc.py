"""Mean value coordinates (Ju, Schaefer, Warren, "Mean value coordinates for closed triangular
meshes", SIGGRAPH 2005), in OpenCL (``kernels/mvc.cl``) and in its NumPy float64 twin.

Both use the same reformulation of the paper's weights (see ``kernels/mvc.cl``): per edge, the
angle and its functions from the chord between unit vectors; the spherical law of cosines for
the paper's c_i and the triple product for its s_i; one division per triangle; a numerator
summed from its O(theta^4) terms only, so that small spherical triangles lose nothing.

Points are first expressed about the cage's centre and in units of its size (the coordinates
do not change under a similarity), so float32 kernels keep their precision for georeferenced
data. Points the float32 kernel cannot resolve — within 1e-3 cage sizes of the surface, farther
than 50 cage sizes, or where its own rounding-error estimate exceeds 1e-5 of the total weight
(typically outside the cage, where front and back faces cancel) — are flagged by the kernel and
re-evaluated in float64: by the float64 kernel where the device has it, then by the NumPy twin
for the few the float64 kernel flags in turn (within 1e-8 cage sizes of the surface).
A point on a face, an edge or a vertex gets the interpolating limit: the barycentric
coordinates of its projection onto that face.
"""
import numpy as np
from scipy import sparse

from .coordinates import Coordinates, as_query_points
from .engine import LANES, NUMPY, canonical_dtype, resolve_device
from .progress import progress_bar

#: Within this distance (cage sizes) of a vertex, or this angular gap of a face or edge
#: (pi minus the half perimeter of the spherical triangle), the twin interpolates on the face.
ON_CAGE = 1e-10
#: Kernel tolerances by float type: near the cage and far from it (cage sizes), the largest
#: estimated relative rounding error of the weights, and the unit roundoff.
KERNEL_TOLERANCES = {
    "float32": dict(NEAR_TOLERANCE=1e-3, FAR_TOLERANCE=50.0, ERROR_TOLERANCE=1e-5, ROUNDING=6e-8),
    "float64": dict(NEAR_TOLERANCE=1e-8, FAR_TOLERANCE=1e100, ERROR_TOLERANCE=1e-12, ROUNDING=1.2e-16),
}
#: Query points x triangles evaluated per NumPy block.
TWIN_BLOCK = 1 << 20


def normalized_cage_frame(cage, points):
    """Points and cage vertices about the cage's centre, in units of its size."""
    return (points - cage.centre) / cage.scale, (cage.vertices - cage.centre) / cage.scale


def mean_value_weights_numpy(points, vertices, triangles):
    """Mean value coordinates ``(n, V)`` float64 of ``points`` (the NumPy twin of the kernel).

    Parameters
    ----------
    points : (n, 3) ndarray of float64
    vertices : (V, 3) ndarray of float64
        Cage vertices, best expressed in the same normalized frame as the points.
    triangles : (F, 3) ndarray of int
        Outward-oriented triangles of a closed cage.
    """
    points = np.asarray(points, dtype=np.float64)
    vertices = np.asarray(vertices, dtype=np.float64)
    triangles = np.asarray(triangles, dtype=np.int64)
    n_vertices, n_triangles = len(vertices), len(triangles)
    corner_matrices = [
        sparse.csr_matrix((np.ones(n_triangles), (np.arange(n_triangles), triangles[:, k])),
                          shape=(n_triangles, n_vertices)) for k in range(3)]
    out = np.empty((len(points), n_vertices))
    block = max(1, TWIN_BLOCK // max(n_triangles, 1))
    for start in range(0, len(points), block):
        stop = min(start + block, len(points))
        out[start:stop] = _twin_block(points[start:stop], vertices, triangles, corner_matrices)
    return out


#: Taylor coefficients of P(z) = (asin(sqrt z) / sqrt z - 1) / z, used below z = 0.05.
_ASIN_RATIO_TAYLOR = [0.16666666666666666, 0.075, 0.044642857142857144, 0.030381944444444444,
                      0.022372159090909092, 0.017352764423076924, 0.01396484375, 0.011551800896139705,
                      0.009761609529194078, 0.008390335809616815, 0.0073125258735988454]


def _edge_terms(half_chord2):
    """theta, q = theta / sin(theta), q - 1, G = theta sin(theta) - l^2 and L = 1 - cos(theta) of
    edges from a^2 = (l / 2)^2, the small ones without cancellation (as ``EDGE`` in mvc.cl)."""
    a2 = np.minimum(half_chord2, 1.0)
    a, b = np.sqrt(a2), np.sqrt(1.0 - a2)
    m = np.minimum(a, b)
    z = m * m
    with np.errstate(divide="ignore", invalid="ignore"):
        direct = (np.arcsin(m) / m - 1.0) / z
    P = np.where(z < 0.05, np.polynomial.polynomial.polyval(z, _ASIN_RATIO_TAYLOR), direct)
    asin_m = m + m * z * P
    small = a <= b
    theta = 2.0 * np.where(small, asin_m, 0.5 * np.pi - asin_m)
    sine = 2.0 * a * b
    inv_1b = 1.0 / (1.0 + b)
    with np.errstate(divide="ignore", invalid="ignore"):
        q_large = np.where(sine > 1e-300, theta / sine, 1.0)
        qm1 = np.where(small, a2 * (inv_1b + P) / b, q_large - 1.0)
    G = np.where(small, 4.0 * a2 * a2 * (P * b - inv_1b), theta * sine - 4.0 * a2)
    return theta, 1.0 + qm1, qm1, G, 2.0 * a2


def _twin_block(points, vertices, triangles, corner_matrices):
    offsets = vertices[None, :, :] - points[:, None, :]
    distance = np.linalg.norm(offsets, axis=2)
    unit = offsets / np.maximum(distance, 1e-300)[:, :, None]
    corners = [triangles[:, k] for k in range(3)]

    def half_chord2(j, k):
        # |u_j - u_k|^2 / 4 from the exact edge vector: u_j - u_k = (delta - u_k (d_j - d_k)) / d_j,
        # d_j - d_k = delta . (e_j + e_k) / (d_j + d_k); no cancellation between nearby unit vectors.
        delta = vertices[corners[j]] - vertices[corners[k]]
        dj, dk = np.maximum(distance[:, corners[j]], 1e-150), distance[:, corners[k]]
        gap = np.einsum("td,ptd->pt", delta, offsets[:, corners[j]] + offsets[:, corners[k]]) / (dj + dk)
        chord = (delta[None] - unit[:, corners[k]] * gap[:, :, None]) / dj[:, :, None]
        return 0.25 * np.sum(chord ** 2, axis=2)

    theta, q, qm1, G, L = zip(*(_edge_terms(half_chord2((k + 1) % 3, (k + 2) % 3)) for k in range(3)))
    # det[u_0 u_1 u_2] = n . u_0 / (d_1 d_2) with the triangle's exact normal n = (v1 - v0) x (v2 - v0)
    normals = np.cross(vertices[corners[1]] - vertices[corners[0]], vertices[corners[2]] - vertices[corners[0]])
    det = np.einsum("td,ptd->pt", normals, unit[:, corners[0]]) / (distance[:, corners[1]] * distance[:, corners[2]])
    inv_det = np.divide(1.0, det, out=np.zeros_like(det), where=np.abs(det) > 1e-300)
    inv_distance = 1.0 / np.maximum(distance, 1e-300)
    weights = np.zeros((len(points), len(vertices)))
    for i in range(3):
        j, k = (i + 1) % 3, (i + 2) % 3
        # theta_i sin(theta_i) - N_j q_k - N_k q_j from O(l^4) terms (NUMERATOR in mvc.cl)
        w = (G[i] - (L[k] + L[i] - L[j]) * qm1[k] + L[k] * L[i] * q[k]
             - (L[i] + L[j] - L[k]) * qm1[j] + L[i] * L[j] * q[j]) * inv_det
        w *= inv_distance[:, triangles[:, i]]
        weights += (corner_matrices[i].T @ w.T).T
    total = weights.sum(axis=1, keepdims=True)
    with np.errstate(divide="ignore", invalid="ignore"):
        weights /= total

    gap = np.pi - 0.5 * (theta[0] + theta[1] + theta[2])
    nearest_vertex = np.argmin(distance, axis=1)
    on_vertex = distance[np.arange(len(points)), nearest_vertex] < ON_CAGE
    closest_face = np.argmin(gap, axis=1)
    on_face = (gap[np.arange(len(points)), closest_face] < ON_CAGE) & ~on_vertex
    if on_vertex.any():
        weights[on_vertex] = 0.0
        weights[on_vertex, nearest_vertex[on_vertex]] = 1.0
    if on_face.any():
        rows = np.flatnonzero(on_face)
        faces = triangles[closest_face[rows]]
        weights[rows] = 0.0
        bary = _projected_barycentric(points[rows], vertices[faces])
        for k in range(3):
            np.add.at(weights, (rows, faces[:, k]), bary[:, k])
    bad = ~np.all(np.isfinite(weights), axis=1)
    if bad.any():
        raise ValueError(
            f"mean value coordinates are undefined at {bad.sum()} points (total weight zero): "
            f"first block-local indices {np.flatnonzero(bad)[:10].tolist()}")
    return weights


def _projected_barycentric(points, corners):
    """Barycentric coordinates (clamped to the triangle) of points projected on triangles."""
    a, b, c = corners[:, 0], corners[:, 1], corners[:, 2]
    normal = np.cross(b - a, c - a)
    area2 = np.einsum("ij,ij->i", normal, normal)
    bary = np.stack([
        np.einsum("ij,ij->i", np.cross(c - b, points - b), normal),
        np.einsum("ij,ij->i", np.cross(a - c, points - c), normal),
        np.einsum("ij,ij->i", np.cross(b - a, points - a), normal)], axis=1) / area2[:, None]
    bary = np.clip(bary, 0.0, None)
    return bary / bary.sum(axis=1, keepdims=True)


def mean_value_weight_chunks(points, cage, *, dtype="float32", device=None, progress=True, out=None):
    """Mean value coordinates chunk by chunk: yields ``(start, stop, weights)``.

    ``weights`` is ``(stop - start, V)`` in ``dtype`` (float64 for ``device="numpy"``), a view
    of vertex-major storage. Chunks fit the device's max allocation, so memory stays bounded
    whatever the point count. Without ``out`` one chunk's storage is reused by the next, so use
    each chunk before asking for the next; with ``out``, a vertex-major ``(V, m)`` array with
    ``m >= n`` (a multiple of the device's vector lanes for OpenCL, see :func:`weight_storage`),
    the weights are written into its columns.
    """
    points = as_query_points(points)
    dtype = canonical_dtype(dtype)
    engine = resolve_device(device)
    local_points, local_vertices = normalized_cage_frame(cage, points)
    triangles = cage.triangles
    if engine == NUMPY:
        kernel, chunk = None, max(1, 8 * TWIN_BLOCK // max(len(triangles), 1))
    else:
        kernel = _OpenCLMeanValue(engine, local_vertices, triangles, dtype)
        chunk = min(kernel.chunk_points, -(-len(points) // kernel.lanes) * kernel.lanes)
        if out is None:
            out = np.empty((len(local_vertices), chunk), dtype=kernel.real)
    with progress_bar(len(points), "mean value coordinates", progress) as bar:
        for start in range(0, len(points), chunk):
            stop = min(start + chunk, len(points))
            if kernel is None:
                weights = mean_value_weights_numpy(local_points[start:stop], local_vertices, triangles)
                if out is not None:
                    out[:, start:stop] = weights.T
                    weights = out[:, start:stop].T
            else:
                column = start if out.shape[1] >= len(points) else 0
                kernel.evaluate(local_points[start:stop], out, column)
                weights = out[:, column:column + stop - start].T
            bar.update(stop - start)
            yield start, stop, weights


def weight_storage(n_points, n_vertices, dtype, device=None):
    """Vertex-major storage ``(V, m)`` for the weights of ``n_points`` (m padded to the lanes)."""
    engine = resolve_device(device)
    if engine == NUMPY:
        return np.empty((n_vertices, n_points), dtype=np.float64)
    lanes = LANES[engine.check_dtype(dtype)]
    return np.empty((n_vertices, -(-n_points // lanes) * lanes), dtype=dtype)


def mean_value_coordinates(points, cage, *, dtype="float32", device=None, progress=True):
    """Mean value coordinates of ``points`` with respect to ``cage`` (Ju, Schaefer, Warren 2005).

    Parameters
    ----------
    points : (n, 3) array_like of float64
        Query points, inside or outside the cage.
    cage : Cage
    dtype : {"float32", "float64"}
        Precision on the OpenCL device (``device="numpy"`` always computes in float64).
    device : str or pyopencl.Device, optional
        See :mod:`spacedeform.engine`; ``"numpy"`` selects the float64 NumPy twin.
    progress : bool
        Show a progress bar (only on a terminal).

    Returns
    -------
    Coordinates
        ``weights`` is ``(n, V)`` (a transposed view of vertex-major storage); rows sum to one.
    """
    points = as_query_points(points)
    engine = resolve_device(device)
    used_dtype = "float64" if engine == NUMPY else engine.check_dtype(dtype)
    storage = weight_storage(len(points), len(cage.vertices), used_dtype, engine)
    for _ in mean_value_weight_chunks(points, cage, dtype=used_dtype, device=engine, progress=progress,
                                      out=storage):
        pass
    return Coordinates(storage[:, :len(points)].T, cage, "mvc", {"dtype": used_dtype})


def triangle_edge_table(triangles):
    """Unique undirected edges ``(E, 2)`` and, per triangle, the edge opposite each corner ``(F, 3)``."""
    triangles = np.asarray(triangles, dtype=np.int64)
    opposite = np.stack([triangles[:, [1, 2]], triangles[:, [2, 0]], triangles[:, [0, 1]]], axis=1)
    keys = np.sort(opposite.reshape(-1, 2), axis=1)
    edges, inverse = np.unique(keys, axis=0, return_inverse=True)
    return edges, inverse.reshape(-1, 3)


class _OpenCLMeanValue:
    """The mean value kernel bound to one cage on one device."""

    def __init__(self, engine, local_vertices, triangles, dtype, *, shared=None):
        """``shared``: force the shared-corner kernel on (True) or off (False); default by device."""
        import pyopencl as cl

        self.engine = engine
        self.dtype = engine.check_dtype(dtype)
        self.real = np.dtype(self.dtype).type
        defines = dict(KERNEL_TOLERANCES[self.dtype])
        defines["GAP_TOLERANCE"] = defines["NEAR_TOLERANCE"]
        if self.dtype == "float64":
            defines["DOUBLE_ASIN"] = 1
        self.program = engine.program("mvc", self.dtype, **defines)
        self.local_vertices = local_vertices
        self.triangles = triangles
        itemsize = np.dtype(self.real).itemsize
        self.n_vertices = len(local_vertices)
        self.chunk_points = engine.chunk_points((self.n_vertices + 3) * itemsize + 4, self.dtype)
        self.lanes = LANES[self.dtype]
        edges, triangle_edges = triangle_edge_table(triangles)
        self.n_edges = len(edges)
        v = np.asarray(local_vertices, dtype=np.float64)
        corners = [v[triangles[:, k]] for k in range(3)]
        normals = np.cross(corners[1] - corners[0], corners[2] - corners[0])
        normals = np.hstack([normals, np.linalg.norm(normals, axis=1, keepdims=True)])
        triangle_edge_vectors = np.stack([corners[1] - corners[2], corners[2] - corners[0],
                                          corners[0] - corners[1]], axis=1)
        mf = cl.mem_flags

        def constant(array, dtype):
            """A read-only device copy of ``array`` padded with zeros to 4 in its last axis."""
            array = np.asarray(array)
            padded = np.zeros(array.shape[:-1] + (4,), dtype=dtype)
            padded[..., :array.shape[-1]] = array
            return cl.Buffer(engine.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=padded)

        self.vertices_buffer = constant(v, self.real)
        self.triangles_buffer = constant(triangles, np.int32)
        self.normals_buffer = constant(normals, self.real)
        vector_bytes = itemsize * self.lanes
        self.local_bytes = (5 * vector_bytes * self.n_vertices, 5 * vector_bytes * self.n_edges)
        device = engine.device
        fits = sum(self.local_bytes) <= device.local_mem_size
        self.shared = (fits and bool(device.type & cl.device_type.CPU)) if shared is None else (shared and fits)
        if self.shared:
            self.kernel = cl.Kernel(self.program, "mean_value_weights_shared")
            self.edges_buffer = cl.Buffer(engine.context, mf.READ_ONLY | mf.COPY_HOST_PTR,
                                          hostbuf=np.ascontiguousarray(edges, dtype=np.int32))
            self.edge_vectors_buffer = constant(v[edges[:, 0]] - v[edges[:, 1]], self.real)
            self.triangle_edges_buffer = constant(triangle_edges, np.int32)
        else:
            self.kernel = cl.Kernel(self.program, "mean_value_weights")
            self.triangle_edge_vectors_buffer = constant(triangle_edge_vectors, self.real)
        self.host_memory = bool(device.type & cl.device_type.CPU)
        self._precise = None
        self._host = (None, None)

    def evaluate(self, local_points, out, column):
        """Weights of normalized points into columns ``column:column + m`` of ``out`` ``(V, ncols)``.

        On a CPU device the kernel writes straight into ``out`` (a buffer over host memory);
        elsewhere into a device buffer, read back by a rectangular copy.
        """
        import pyopencl as cl

        count = len(local_points)
        padded = -(-count // self.lanes) * self.lanes
        if column % self.lanes or column + padded > out.shape[1] or not out.flags.c_contiguous:
            raise ValueError("weight storage must be C-contiguous with lane-aligned, padded columns")
        soa = np.full((3, padded), 0.5, dtype=self.real)  # padding lanes: any point off the cage
        soa[:, :count] = local_points.T
        context, queue = self.engine.context, self.engine.queue
        mf = cl.mem_flags
        points_buffer = cl.Buffer(context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=soa)
        flags_buffer = cl.Buffer(context, mf.WRITE_ONLY, padded * 4)
        itemsize = np.dtype(self.real).itemsize
        if self.host_memory and out.nbytes <= self.engine.device.max_mem_alloc_size:
            weights_buffer = self._host_buffer(out)
            stride, offset = out.shape[1], column
        else:
            weights_buffer = cl.Buffer(context, mf.READ_WRITE, self.n_vertices * padded * itemsize)
            stride, offset = padded, 0
        counts = (np.int32(self.n_vertices), np.int32(len(self.triangles)))
        layout = (np.int32(padded), weights_buffer, np.int32(stride), np.int32(offset), flags_buffer)
        if self.shared:
            self.kernel(queue, (padded // self.lanes,), (1,), points_buffer, self.vertices_buffer,
                        self.triangles_buffer, self.normals_buffer, self.edges_buffer,
                        self.edge_vectors_buffer, self.triangle_edges_buffer,
                        *counts, np.int32(self.n_edges), *layout,
                        cl.LocalMemory(self.local_bytes[0]), cl.LocalMemory(self.local_bytes[1]))
        else:
            self.kernel(queue, (padded // self.lanes,), None, points_buffer, self.vertices_buffer,
                        self.triangles_buffer, self.normals_buffer, self.triangle_edge_vectors_buffer,
                        *counts, *layout)
        flags = np.empty(padded, dtype=np.int32)
        cl.enqueue_copy(queue, flags, flags_buffer)
        if weights_buffer is self._host[1]:
            mapped, _ = cl.enqueue_map_buffer(queue, weights_buffer, cl.map_flags.READ, 0,
                                              out.shape, out.dtype)
            del mapped  # unmapping makes the kernel's writes visible in host memory
        else:
            cl.enqueue_copy(queue, out, weights_buffer, buffer_origin=(0, 0),
                            host_origin=(column * itemsize, 0), region=(count * itemsize, self.n_vertices),
                            buffer_pitches=(padded * itemsize,), host_pitches=(out.strides[0],))
        queue.finish()
        flagged = np.flatnonzero(flags[:count])
        if flagged.size:
            out[:, column + flagged] = self._reevaluate(local_points[flagged])
        return flagged.size

    def _reevaluate(self, local_points):
        """float64 weights ``(V, m)`` of points this kernel flagged: by the float64 kernel when
        this kernel is float32 and the device has float64, else by the NumPy twin."""
        if self.dtype == "float32" and self.engine.has_float64:
            if self._precise is None:
                self._precise = _OpenCLMeanValue(self.engine, self.local_vertices, self.triangles, "float64")
            storage = np.empty((self.n_vertices, -(-len(local_points) // LANES["float64"]) * LANES["float64"]))
            self._precise.evaluate(local_points, storage, 0)
            return storage[:, :len(local_points)]
        return mean_value_weights_numpy(local_points, self.local_vertices, self.triangles).T

    def _host_buffer(self, out):
        """A device buffer over the host array ``out``, made once per array."""
        import pyopencl as cl

        if self._host[0] is not out:
            flags = cl.mem_flags.READ_WRITE | cl.mem_flags.USE_HOST_PTR
            self._host = (out, cl.Buffer(self.engine.context, flags, hostbuf=out))
        return self._host[1]
