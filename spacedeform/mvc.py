"""Mean value coordinates (Ju, Schaefer, Warren, "Mean value coordinates for closed triangular
meshes", SIGGRAPH 2005), in OpenCL (``kernels/mvc.cl``) and in its NumPy float64 twin.

Both use the same reformulation of the paper's weights (see ``kernels/mvc.cl``): per edge the
angle theta, sin(theta) and 1 - cos(theta) from the chord between unit vectors; the spherical law
of cosines for the paper's c_i; the triple product for its s_i; one division per triangle.

Points are first expressed about the cage's centre and in units of its size (the coordinates
do not change under a similarity), so float32 kernels keep their precision for georeferenced
data. Points the float32 kernel cannot resolve — within 1e-3 cage sizes of the surface, or
farther than 50 cage sizes — are flagged by the kernel and re-evaluated by the float64 twin.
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
#: Kernel tolerances by float type: (near the cage, far from the cage), in cage sizes.
KERNEL_TOLERANCES = {"float32": (1e-3, 50.0), "float64": (1e-8, 1e6)}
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


def _twin_block(points, vertices, triangles, corner_matrices):
    offsets = vertices[None, :, :] - points[:, None, :]
    distance = np.linalg.norm(offsets, axis=2)
    unit = offsets / np.maximum(distance, 1e-300)[:, :, None]
    u = [unit[:, triangles[:, k]] for k in range(3)]
    theta, sine, ratio, one_minus_cos = [], [], [], []
    for k in range(3):
        chord2 = np.minimum(np.sum((u[(k + 1) % 3] - u[(k + 2) % 3]) ** 2, axis=2), 4.0)
        chord = np.sqrt(chord2)
        t = 2.0 * np.arcsin(0.5 * chord)
        s = chord * np.sqrt(1.0 - 0.25 * chord2)
        theta.append(t)
        sine.append(s)
        ratio.append(np.divide(t, s, out=np.ones_like(t), where=s > 1e-300))
        one_minus_cos.append(0.5 * chord2)
    det = np.einsum("ptk,ptk->pt", np.cross(u[0], u[1]), u[2])
    inv_det = np.divide(1.0, det, out=np.zeros_like(det), where=np.abs(det) > 1e-300)
    L = one_minus_cos
    N = [L[(k + 1) % 3] + L[(k + 2) % 3] - L[k] - L[(k + 1) % 3] * L[(k + 2) % 3] for k in range(3)]
    inv_distance = 1.0 / np.maximum(distance, 1e-300)
    weights = np.zeros((len(points), len(vertices)))
    for i in range(3):
        j, k = (i + 1) % 3, (i + 2) % 3
        w = (theta[i] * sine[i] - N[j] * ratio[k] - N[k] * ratio[j]) * inv_det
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

    def __init__(self, engine, local_vertices, triangles, dtype):
        import pyopencl as cl

        self.engine = engine
        self.dtype = engine.check_dtype(dtype)
        self.real = np.dtype(self.dtype).type
        near, far = KERNEL_TOLERANCES[self.dtype]
        defines = dict(NEAR_TOLERANCE=near, GAP_TOLERANCE=near, FAR_TOLERANCE=far)
        if self.dtype == "float64":
            defines["USE_BUILTIN_ASIN"] = 1
        self.program = engine.program("mvc", self.dtype, **defines)
        self.local_vertices = local_vertices
        self.triangles = triangles
        itemsize = np.dtype(self.real).itemsize
        self.n_vertices = len(local_vertices)
        self.chunk_points = engine.chunk_points((self.n_vertices + 3) * itemsize + 4, self.dtype)
        self.lanes = LANES[self.dtype]
        vertices4 = np.zeros((self.n_vertices, 4), dtype=self.real)
        vertices4[:, :3] = local_vertices
        triangles4 = np.zeros((len(triangles), 4), dtype=np.int32)
        triangles4[:, :3] = triangles
        flags = cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR
        self.vertices_buffer = cl.Buffer(engine.context, flags, hostbuf=vertices4)
        self.triangles_buffer = cl.Buffer(engine.context, flags, hostbuf=triangles4)
        edges, triangle_edges = triangle_edge_table(triangles)
        self.n_edges = len(edges)
        vector_bytes = itemsize * self.lanes
        self.local_bytes = (4 * vector_bytes * self.n_vertices, 4 * vector_bytes * self.n_edges)
        device = engine.device
        self.shared = bool(device.type & cl.device_type.CPU) and sum(self.local_bytes) <= device.local_mem_size
        self.host_memory = bool(device.type & cl.device_type.CPU)
        self._host = (None, None)
        if self.shared:
            self.kernel = cl.Kernel(self.program, "mean_value_weights_shared")
            table = np.zeros((len(triangles), 4), dtype=np.int32)
            table[:, :3] = triangle_edges
            self.edges_buffer = cl.Buffer(engine.context, flags, hostbuf=edges.astype(np.int32))
            self.triangle_edges_buffer = cl.Buffer(engine.context, flags, hostbuf=table)
        else:
            self.kernel = cl.Kernel(self.program, "mean_value_weights")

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
                        self.triangles_buffer, self.edges_buffer, self.triangle_edges_buffer,
                        *counts, np.int32(self.n_edges), *layout,
                        cl.LocalMemory(self.local_bytes[0]), cl.LocalMemory(self.local_bytes[1]))
        else:
            self.kernel(queue, (padded // self.lanes,), None, points_buffer, self.vertices_buffer,
                        self.triangles_buffer, *counts, *layout)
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
            out[:, column + flagged] = mean_value_weights_numpy(
                local_points[flagged], self.local_vertices, self.triangles).T
        return flagged.size

    def _host_buffer(self, out):
        """A device buffer over the host array ``out``, made once per array."""
        import pyopencl as cl

        if self._host[0] is not out:
            flags = cl.mem_flags.READ_WRITE | cl.mem_flags.USE_HOST_PTR
            self._host = (out, cl.Buffer(self.engine.context, flags, hostbuf=out))
        return self._host[1]
