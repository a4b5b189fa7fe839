"""Mean value coordinates (Ju, Schaefer, Warren, "Mean value coordinates for closed triangular
meshes", SIGGRAPH 2005), in OpenCL (``kernels/mvc.cl``) and in its NumPy float64 twin.

Implementation notes: ``docs/guide/implementation.md``.
"""
from collections import namedtuple

import numpy as np
from scipy import sparse

from ..backend.engine import NUMPY, canonical_dtype, resolve_device, resolve_precision, storage_lanes
from ..backend.kernel_host import KernelHost, KernelOutput, aligned_empty, lane_padded, points_soa
from ..backend.progress import progress_bar
from ..mesh.queries import normalized_cage_frame, projected_barycentric, triangle_edge_table
from ..tolerances import INSIDE_STEP, ON_CAGE
from .base import Coordinates, as_query_points
from .method import Method

#: Query points x triangles evaluated per NumPy block.
TWIN_BLOCK = 1 << 20
#: The shared-corner kernels keep their corners and edges in local memory when those fit in
#: about a CPU core's L2 cache (2 MiB here); beyond, recomputing them per triangle is faster.
#: Measured: the gradient kernel with a 642-vertex cage, 1.6 MiB of local data with its sums,
#: 100,000 points: 0.70 s shared, 0.83 s per triangle (it was 1.3x slower shared before the
#: gradient sums moved to local memory).
SHARED_BYTES = 2 << 20
#: Beyond this much shared corner and edge data a weight kernel's work-item takes half the lanes on
#: a CPU (8 float32 points, not 16), halving its working set. Measured, 200,000 points in a
#: 642-vertex icosphere cage (820 KiB at 16 lanes): 1.5x faster at 8 (1.93 against 2.97 s); the
#: shared cages of 144-342 vertices (180-440 KiB) showed no steady difference either way. Not the
#: gradient kernel, whose sums are in local memory: 1.14x slower at 8 with the 642-vertex cage.
HALF_LANES_BYTES = 512 << 10
#: Taylor coefficients of P(z) = (asin(sqrt z) / sqrt z - 1) / z, used below z = 0.05.
_ASIN_RATIO_TAYLOR = np.array([
    0.16666666666666666, 0.075, 0.044642857142857144, 0.030381944444444444, 0.022372159090909092,
    0.017352764423076924, 0.01396484375, 0.011551800896139705, 0.009761609529194078,
    0.008390335809616815, 0.0073125258735988454])

#: One chunk of coordinates: points ``start:stop``, their ``(m, V)`` weights and, when asked
#: for, their gradients (three ``(m, V)`` matrices, d/dx, d/dy, d/dz), else None.
Chunk = namedtuple("Chunk", "start stop weights gradients reevaluated", defaults=(0,))


def mean_value_weights_numpy(points, vertices, triangles, *, gradients=False):
    """Mean value coordinates ``(n, V)`` float64 of ``points`` (the NumPy twin of the kernels).

    Parameters
    ----------
    points : (n, 3) ndarray of float64
    vertices : (V, 3) ndarray of float64
        Cage vertices, best expressed in the same normalized frame as the points.
    triangles : (F, 3) ndarray of int
        Outward-oriented triangles of a closed cage.
    gradients : bool
        Also return the gradients, a ``(3, n, V)`` array (d/dx, d/dy, d/dz).
    """
    points = np.asarray(points, dtype=np.float64)
    vertices = np.asarray(vertices, dtype=np.float64)
    triangles = np.asarray(triangles, dtype=np.int64)
    n_vertices, n_triangles = len(vertices), len(triangles)
    corner_matrices = [
        sparse.csr_matrix((np.ones(n_triangles), (np.arange(n_triangles), triangles[:, k])),
                          shape=(n_triangles, n_vertices)) for k in range(3)]
    weights = np.empty((len(points), n_vertices))
    derivatives = np.empty((3, len(points), n_vertices)) if gradients else None
    block = max(1, TWIN_BLOCK // max(n_triangles, 1) // (4 if gradients else 1))
    for start in range(0, len(points), block):
        stop = min(start + block, len(points))
        result = _twin_block(points[start:stop], vertices, triangles, corner_matrices, gradients)
        weights[start:stop] = result[0]
        if gradients:
            derivatives[:, start:stop] = result[1]
    return (weights, derivatives) if gradients else weights


def _edge_terms(half_chord2, half_sum, derivatives=False):
    """theta, q = theta / sin(theta), q - 1, G = theta sin(theta) - l^2 and L = 1 - cos(theta) of
    edges from a^2 = (l / 2)^2 = sin^2(theta/2) and cos(theta/2), the small ones without cancellation (as ``EDGE`` in mvc.cl); with
    ``derivatives``, also dq/da^2 and dG/da^2 (as ``EDGE_GRADIENT``)."""
    a2 = np.minimum(half_chord2, 1.0)
    a, b = np.sqrt(a2), np.minimum(half_sum, 1.0)
    m = np.minimum(a, b)
    z = m * m
    with np.errstate(divide="ignore", invalid="ignore"):
        asin_over_m = np.arcsin(m) / m
        P = np.where(z < 0.05, np.polynomial.polynomial.polyval(z, _ASIN_RATIO_TAYLOR), (asin_over_m - 1.0) / z)
    asin_m = m + m * z * P
    small = a <= b
    theta = 2.0 * np.where(small, asin_m, 0.5 * np.pi - asin_m)
    sine = 2.0 * a * b
    inv_1b = 1.0 / (1.0 + b)
    with np.errstate(divide="ignore", invalid="ignore"):
        q_large = np.where(sine > 1e-300, theta / sine, 1.0)
        qm1 = np.where(small, a2 * (inv_1b + P) / b, q_large - 1.0)
    G = np.where(small, 4.0 * a2 * a2 * (P * b - inv_1b), theta * sine - 4.0 * a2)
    terms = (theta, 1.0 + qm1, qm1, G, 2.0 * a2)
    if not derivatives:
        return terms
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        taylor = np.polynomial.polynomial.polyval(z, np.polynomial.polynomial.polyder(_ASIN_RATIO_TAYLOR))
        dP = np.where(z < 0.05, taylor, ((0.5 / np.sqrt(1.0 - z) - 0.5 * asin_over_m) / z - P) / z)
        inv_b = 1.0 / b
        d_inv_1b = 0.5 * inv_b * inv_1b ** 2
        dq_small = (inv_1b + P) * inv_b + a2 * ((d_inv_1b + dP) * inv_b + 0.5 * (inv_1b + P) * inv_b ** 3)
        dG_small = 8.0 * a2 * (P * b - inv_1b) + 4.0 * a2 * a2 * (dP * b - 0.5 * P * inv_b - d_inv_1b)
        t_cos_ab = np.where(sine > 1e-300, theta * (1.0 - 2.0 * a2) / (a * b), 0.0)
        dq = np.where(small, dq_small, (2.0 - t_cos_ab) / np.maximum(sine * sine, 1e-300))
        dG = np.where(small, dG_small, t_cos_ab - 2.0)
    return terms + (dq, dG)


def _dot(a, b):
    return np.einsum("...d,...d->...", a, b)


def _twin_block(points, vertices, triangles, corner_matrices, gradients):
    offsets = vertices[None, :, :] - points[:, None, :]
    distance = np.linalg.norm(offsets, axis=2)
    safe = np.maximum(distance, 1e-150)
    unit = offsets / safe[:, :, None]
    corners = [triangles[:, k] for k in range(3)]
    u = [unit[:, c] for c in corners]
    inv_d = [1.0 / safe[:, c] for c in corners]

    def edge(j, k):
        # |u_j - u_k| from the exact edge vector: u_j - u_k = (delta - u_k (d_j - d_k)) / d_j,
        # d_j - d_k = delta . (e_j + e_k) / (d_j + d_k); no cancellation between nearby unit vectors.
        delta = vertices[corners[j]] - vertices[corners[k]]
        dj, dk = safe[:, corners[j]], safe[:, corners[k]]
        gap = _dot(delta[None], offsets[:, corners[j]] + offsets[:, corners[k]]) / (dj + dk)
        chord = (delta[None] - u[k] * gap[:, :, None]) / dj[:, :, None]
        a2 = 0.25 * np.sum(chord ** 2, axis=2)
        half_sum = 0.5 * np.linalg.norm(u[j] + u[k], axis=2)  # cos(theta/2), exact near theta = pi
        terms = _edge_terms(a2, half_sum, derivatives=gradients)
        if not gradients:
            return terms
        spread = gap * inv_d[j] * inv_d[k]
        grad_a2 = 0.5 * (chord * spread[:, :, None]
                         + 2.0 * np.minimum(a2, 1.0)[:, :, None] * (u[j] * inv_d[j][:, :, None] + u[k] * inv_d[k][:, :, None]))
        return terms + (grad_a2,)

    edges = [edge((k + 1) % 3, (k + 2) % 3) for k in range(3)]
    theta, q, qm1, G, L = (tuple(e[i] for e in edges) for i in range(5))
    # det[u_0 u_1 u_2] = n . u_0 / (d_1 d_2) with the triangle's exact normal n = (v1 - v0) x (v2 - v0)
    normals = np.cross(vertices[corners[1]] - vertices[corners[0]], vertices[corners[2]] - vertices[corners[0]])
    nu = _dot(normals[None], u[0])
    det = nu * inv_d[1] * inv_d[2]
    # coplanar with the point (to rounding): no contribution, as COPLANAR in mvc.cl
    noncoplanar = np.abs(nu) > 16 * np.finfo(float).eps / 2 * np.linalg.norm(normals, axis=1)[None]
    inv_det = np.divide(1.0, det, out=np.zeros_like(det), where=noncoplanar)
    if gradients:
        dq, dG, grad_a2 = (tuple(e[i] for e in edges) for i in range(5, 8))
        grad_det = ((u[0] * nu[:, :, None] - normals[None]) * (inv_d[0] * inv_d[1] * inv_d[2])[:, :, None]
                    + (nu * inv_d[1] ** 2 * inv_d[2])[:, :, None] * u[1]
                    + (nu * inv_d[1] * inv_d[2] ** 2)[:, :, None] * u[2])
    n_points, n_vertices = len(points), len(vertices)
    weights = np.zeros((n_points, n_vertices))
    derivative = np.zeros((3, n_points, n_vertices)) if gradients else None
    # points on the cage divide by zero here; they are replaced below
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        for i in range(3):
            j, k = (i + 1) % 3, (i + 2) % 3
            # theta_i sin(theta_i) - N_j q_k - N_k q_j from O(l^4) terms (NUMERATOR in mvc.cl)
            numerator = (G[i] - (L[k] + L[i] - L[j]) * qm1[k] + L[k] * L[i] * q[k]
                         - (L[i] + L[j] - L[k]) * qm1[j] + L[i] * L[j] * q[j])
            w = numerator * inv_d[i] * inv_det
            weights += (corner_matrices[i].T @ w.T).T
            if gradients:
                # NUMERATOR_PARTIALS and CORNER_GRADIENT in mvc.cl
                s_i = dG[i] - 2 * qm1[k] + 2 * L[k] * q[k] - 2 * qm1[j] + 2 * L[j] * q[j]
                s_j = 2 * qm1[k] - 2 * qm1[j] - (L[i] + L[j] - L[k]) * dq[j] + 2 * L[i] * q[j] + L[i] * L[j] * dq[j]
                s_k = -2 * qm1[k] - (L[k] + L[i] - L[j]) * dq[k] + 2 * L[i] * q[k] + L[k] * L[i] * dq[k] + 2 * qm1[j]
                grad_numerator = (s_i[:, :, None] * grad_a2[i] + s_j[:, :, None] * grad_a2[j]
                                  + s_k[:, :, None] * grad_a2[k])
                grad_w = (grad_numerator * (inv_d[i] * inv_det)[:, :, None]
                          + (numerator * inv_det * inv_d[i] ** 2)[:, :, None] * u[i]
                          - (w * inv_det)[:, :, None] * grad_det)
                for axis in range(3):
                    derivative[axis] += (corner_matrices[i].T @ grad_w[:, :, axis].T).T
        total = weights.sum(axis=1, keepdims=True)
        weights /= total
        if gradients:
            derivative = (derivative - weights[None] * derivative.sum(axis=2, keepdims=True)) / total[None]

    gap = np.pi - 0.5 * (theta[0] + theta[1] + theta[2])
    nearest_vertex = np.argmin(distance, axis=1)
    on_vertex = distance[np.arange(n_points), nearest_vertex] < ON_CAGE
    closest_face = np.argmin(gap, axis=1)
    on_face = (gap[np.arange(n_points), closest_face] < ON_CAGE) & ~on_vertex
    if on_vertex.any():
        weights[on_vertex] = 0.0
        weights[on_vertex, nearest_vertex[on_vertex]] = 1.0
    if on_face.any():
        rows = np.flatnonzero(on_face)
        faces = triangles[closest_face[rows]]
        weights[rows] = 0.0
        bary = projected_barycentric(points[rows], vertices[faces])
        for k in range(3):
            np.add.at(weights, (rows, faces[:, k]), bary[:, k])
    if gradients and (on_vertex.any() or on_face.any()):
        rows = np.flatnonzero(on_vertex | on_face)
        inward = -normals[closest_face[rows]]
        inward[on_vertex[rows]] = -points[rows][on_vertex[rows]]
        inward /= np.linalg.norm(inward, axis=1, keepdims=True)
        derivative[:, rows] = _twin_block(points[rows] + INSIDE_STEP * inward, vertices, triangles,
                                          corner_matrices, True)[1]
    bad = ~np.all(np.isfinite(weights), axis=1)
    if gradients:
        bad |= ~np.all(np.isfinite(derivative), axis=(0, 2))
    if bad.any():
        raise ValueError(
            f"mean value coordinates are undefined at {bad.sum()} points (total weight zero): "
            f"first block-local indices {np.flatnonzero(bad)[:10].tolist()}")
    return weights, derivative


def weight_storage(n_points, n_vertices, dtype, device=None, *, gradients=False):
    """Vertex-major storage for the weights of ``n_points``: ``(V, m)``, or ``(4, V, m)`` with the
    three gradient planes after the weights; ``m`` is padded to the device's vector lanes."""
    engine, dtype = resolve_precision(device, dtype)
    columns = lane_padded(n_points, storage_lanes(engine, dtype))
    return aligned_empty(((4,) if gradients else ()) + (n_vertices, columns), dtype)


def _chunk_views(storage, column, count):
    """Weights (and gradients) ``(count, V)`` views of storage columns."""
    if storage.ndim == 2:
        return storage[:, column:column + count].T, None
    planes = storage[:, :, column:column + count]
    return planes[0].T, tuple(planes[k].T for k in (1, 2, 3))


def _host(points, cage, dtype, engine, gradients):
    """``(local_points, local_vertices, host)``: the points and cage in the cage's normalized frame, and the
    kernel (or, for ``device="numpy"``, the twin) that evaluates them."""
    local_points, local_vertices = normalized_cage_frame(cage, points)
    if engine == NUMPY:
        return local_points, local_vertices, MeanValueTwin(local_vertices, cage.triangles, gradients=gradients,
                                                           scale=cage.scale)
    return local_points, local_vertices, MeanValueKernel(engine, local_vertices, cage.triangles,
                                                         canonical_dtype(dtype), gradients=gradients,
                                                         scale=cage.scale)


def mean_value_weight_chunks(points, cage, *, dtype="float32", device=None, progress=True, out=None,
                             gradients=False):
    """Mean value coordinates chunk by chunk: yields :data:`Chunk` ``(start, stop, weights, gradients,
    reevaluated)``, the last how many of its points the kernel handed to float64.

    ``weights`` is ``(stop - start, V)`` in ``dtype`` (float64 for ``device="numpy"``), a view of
    vertex-major storage; ``gradients`` three such views (or None without ``gradients=True``).
    Chunks fit the device's max allocation, so memory stays bounded whatever the point count.
    Without ``out`` one chunk's storage is reused by the next, so use each chunk before asking
    for the next; with ``out`` (from :func:`weight_storage` for all the points) the weights are
    also copied into its columns (or, with gradients, written there directly). Gradients are in
    the caller's units (d/dx of the weights, x in the points' frame).
    """
    points = as_query_points(points)
    dtype = canonical_dtype(dtype)
    engine = resolve_device(device)
    local_points, local_vertices, host = _host(points, cage, dtype, engine, gradients)
    chunk = min(host.chunk_points, lane_padded(max(len(points), 1), host.lanes))       # no points: no chunk
    # Without gradients each chunk is computed into storage of its own size: a kernel writing
    # rows as long as the whole point set thrashes the TLB (measured 1.7x slower at 1e6 points),
    # so several chunks are computed apart and copied into ``out``. With gradients (4x the rows,
    # written once each) straight into ``out`` is faster: 100,000 points and 642 vertices 0.81 s
    # against 1.31 s, 1e6 points and 162 vertices 1.92 s against 2.90 s.
    direct = out is not None and (len(points) <= chunk or gradients)
    work = out if direct else weight_storage(min(chunk, len(points)), len(local_vertices), dtype, engine,
                                             gradients=gradients)
    with progress_bar(len(points), "mean value coordinates", progress) as bar:
        for start in range(0, len(points), chunk):
            stop = min(start + chunk, len(points))
            count = stop - start
            column = start if direct else 0
            reevaluated = host.evaluate(local_points[start:stop], work, column)
            weights, derivatives = _chunk_views(work, column, count)
            if out is not None and not direct:
                out[..., start:stop] = work[..., :count]
                weights, derivatives = _chunk_views(out, start, count)
            bar.update(count)
            yield Chunk(start, stop, weights, derivatives, reevaluated)


def mean_value_coordinates(points, cage, *, dtype="float32", device=None, progress=True, gradients=False):
    """Mean value coordinates of ``points`` with respect to ``cage`` (Ju, Schaefer, Warren 2005).

    Parameters
    ----------
    points : (n, 3) array_like of float64
        Query points, inside or outside the cage.
    cage : Cage
    dtype : {"float32", "float64"}
        Precision on the OpenCL device (``device="numpy"`` always computes in float64).
    device : str or pyopencl.Device, optional
        See :mod:`spacedeform.backend.engine`; ``"numpy"`` selects the float64 NumPy twin.
    progress : bool
        Show a progress bar (only on a terminal).
    gradients : bool
        Also compute the weights' exact gradients (3x the memory), for
        :meth:`Coordinates.jacobians`.

    Returns
    -------
    Coordinates
        ``weights`` is ``(n, V)`` (a transposed view of vertex-major storage); rows sum to one.
        ``parameters["reevaluated"]`` counts the points the kernel handed to float64.
    """
    points = as_query_points(points)
    engine, used_dtype = resolve_precision(device, dtype)
    storage = weight_storage(len(points), len(cage.vertices), used_dtype, engine, gradients=gradients)
    reevaluated = sum(chunk.reevaluated for chunk in mean_value_weight_chunks(
        points, cage, dtype=used_dtype, device=engine, progress=progress, out=storage, gradients=gradients))
    weights, derivatives = _chunk_views(storage, 0, len(points))
    parameters = {"dtype": used_dtype, "gradients": bool(gradients), "reevaluated": int(reevaluated)}
    return Coordinates(weights, cage, "mvc", parameters, gradients=derivatives)


def mean_value_positions(points, cage, posed, *, dtype="float32", device=None, progress=True):
    """``points`` deformed from ``cage`` to the posed vertices ``posed`` by their mean value coordinates,
    without the weights: each triangle's three weights times the posed offsets are summed in the kernel
    (``mean_value_positions``), chunk by chunk, in the same float32 tolerance as the weights (points the
    kernel flags are re-evaluated in float64). The same deformation as
    ``mean_value_coordinates(points, cage).deform(posed)``, in a fraction of the memory and time.

    Parameters
    ----------
    points : (n, 3) array_like of float64
    cage : Cage
    posed : (V, 3) array_like of float64
        The posed cage's vertices.
    dtype, device, progress
        As for :func:`mean_value_coordinates`.

    Returns
    -------
    (n, 3) ndarray of float64
    """
    points = as_query_points(points)
    local_points, _, host = _host(points, cage, dtype, resolve_device(device), False)
    offsets = np.asarray(posed, dtype=np.float64) - cage.centre
    moved = np.empty((len(points), 3))
    with progress_bar(len(points), "mean value coordinates", progress) as bar:
        for start in range(0, len(points), host.position_chunk_points):
            rows = slice(start, min(start + host.position_chunk_points, len(points)))
            moved[rows] = host.positions(local_points[rows], offsets)
            bar.update(rows.stop - rows.start)
    moved += cage.centre
    return moved


class MeanValueKernel(KernelHost):
    """The mean value kernel (``kernels/mvc.cl``) bound to one cage on one device."""

    def __init__(self, engine, local_vertices, triangles, dtype, *, shared=None, gradients=False, local_sums=None,
                 scale=1.0, point_vectors=2):
        """``shared``: force the shared-corner kernel on (True) or off (False); default by device.
        ``gradients``: the kernel that also writes the weights' gradients, divided by ``scale``
        (the cage size: gradients in the caller's units). ``local_sums``: their sums in local
        memory, one work-item per work-group (default on CPUs), or in the output. ``point_vectors``:
        vectors of points per work-item of the shared gradient kernel with local sums (fewer where
        their sums would not fit; at most 16)."""
        import pyopencl as cl

        super().__init__(engine, dtype)
        self.gradients = gradients
        self.scale = float(scale)
        self.rows = 4 if gradients else 1  # output planes of (V, ncols): weights [, d/dx, d/dy, d/dz]
        defines = {}
        if self.dtype == "float64":
            defines["DOUBLE_ASIN"] = 1
        self.local_sums = self.cpu if local_sums is None else bool(local_sums)
        if self.local_sums:  # gradient kernels: sums in local memory, rows written once
            defines["LOCAL_ACCUMULATE"] = 1
        if self.cpu:  # streaming stores of the rows written once
            defines["NONTEMPORAL"] = 1
        self.local_vertices = local_vertices
        self.triangles = triangles
        itemsize = np.dtype(self.real).itemsize
        self.n_vertices = len(local_vertices)
        self.chunk_points = engine.chunk_points((self.rows * self.n_vertices + 3) * itemsize + 4, self.dtype)
        edges, triangle_edges = triangle_edge_table(triangles)
        self.n_edges = len(edges)
        v = np.asarray(local_vertices, dtype=np.float64)
        corners = [v[triangles[:, k]] for k in range(3)]
        normals = np.cross(corners[1] - corners[0], corners[2] - corners[0])
        normals = np.hstack([normals, np.linalg.norm(normals, axis=1, keepdims=True)])
        triangle_edge_vectors = np.stack([corners[1] - corners[2], corners[2] - corners[0],
                                          corners[0] - corners[1]], axis=1)
        self.vertices_buffer = self.constant(v, self.real, 4)
        self.triangles_buffer = self.constant(triangles, np.int32, 4)
        self.normals_buffer = self.constant(normals, self.real, 4)
        edge_values = 10 if gradients else 5  # EDGE_GRADIENT_VALUES, EDGE_VALUES in mvc.cl

        def local_bytes(lanes):                # the shared corners and edges of one work-item
            return 5 * itemsize * lanes * self.n_vertices, edge_values * itemsize * lanes * self.n_edges

        self.local_bytes = local_bytes(self.lanes)
        if self.cpu and not gradients and self.lanes > 8 and sum(self.local_bytes) > HALF_LANES_BYTES:
            self.lanes //= 2
            self.local_bytes = local_bytes(self.lanes)
        vector_bytes = itemsize * self.lanes
        # the gradient sums (LOCAL_ACCUMULATE): 4 vectors per vertex, or a placeholder
        self.accumulator_bytes = 4 * vector_bytes * self.n_vertices if gradients and self.local_sums else vector_bytes
        fits = (self.fits_local(sum(self.local_bytes), SHARED_BYTES) and
                self.fits_local(sum(self.local_bytes) + self.accumulator_bytes))
        self.shared = (fits and self.cpu) if shared is None else (shared and fits)
        # the shared gradient kernel with local sums: vectors of points per work-item, their rows
        # stored side by side (kernels/mvc.cl), up to point_vectors whose sums fit
        self.point_vectors = 1
        if self.shared and gradients and self.local_sums:
            while (self.point_vectors < min(16, int(point_vectors)) and
                   self.fits_local(sum(self.local_bytes) + (self.point_vectors + 1) * self.accumulator_bytes)):
                self.point_vectors += 1
            self.accumulator_bytes *= self.point_vectors
        defines["POINT_VECTORS"] = self.point_vectors
        self.program = engine.program("mvc", self.dtype, lanes=self.lanes, **defines)
        name = "mean_value_weights_gradients" if gradients else "mean_value_weights"
        if self.shared:
            self.kernel = cl.Kernel(self.program, name + "_shared")
            self.edges_buffer = self.constant(edges, np.int32)
            self.edge_vectors_buffer = self.constant(v[edges[:, 0]] - v[edges[:, 1]], self.real, 4)
            self.triangle_edges_buffer = self.constant(triangle_edges, np.int32, 4)
        else:
            self.kernel = cl.Kernel(self.program, name)
            self.triangle_edge_vectors_buffer = self.constant(triangle_edge_vectors, self.real, 4)
        self.output = KernelOutput(engine)
        # positions: the points, their three results and a flag each
        self.position_chunk_points = engine.chunk_points(6 * itemsize + 4, self.dtype)
        self._positions_kernel = None

    def positions(self, local_points, offsets):
        """Normalized points deformed by the posed ``offsets`` ``(V, 3)`` (posed vertices minus the rest
        cage's centre): ``(m, 3)`` float64, minus the centre (the ``mean_value_positions`` kernel, the points
        it flags re-evaluated in float64). Weight kernels only (``gradients=False``)."""
        import pyopencl as cl

        count = len(local_points)
        padded = lane_padded(count, self.lanes)
        context, queue = self.engine.context, self.engine.queue
        mf = cl.mem_flags
        if self._positions_kernel is None:
            self._positions_kernel = cl.Kernel(self.program, "mean_value_positions_shared" if self.shared
                                               else "mean_value_positions")
        points_buffer = cl.Buffer(context, mf.READ_ONLY | mf.COPY_HOST_PTR,
                                  hostbuf=points_soa(local_points, self.lanes, self.real))
        offsets_buffer = self.constant(offsets, self.real, 4)
        moved = np.empty((3, padded), dtype=self.real)
        moved_buffer = cl.Buffer(context, mf.WRITE_ONLY, moved.nbytes)
        flags_buffer = cl.Buffer(context, mf.WRITE_ONLY, padded * 4)
        counts = (np.int32(self.n_vertices), np.int32(len(self.triangles)))
        if self.shared:
            self._positions_kernel(queue, (padded // self.lanes,), (1,), points_buffer, self.vertices_buffer,
                                   self.triangles_buffer, self.normals_buffer, self.edges_buffer,
                                   self.edge_vectors_buffer, self.triangle_edges_buffer, *counts,
                                   np.int32(self.n_edges), np.int32(padded), offsets_buffer, moved_buffer,
                                   flags_buffer, cl.LocalMemory(self.local_bytes[0]),
                                   cl.LocalMemory(self.local_bytes[1]))
        else:
            self._positions_kernel(queue, (padded // self.lanes,), None, points_buffer, self.vertices_buffer,
                                   self.triangles_buffer, self.normals_buffer, self.triangle_edge_vectors_buffer,
                                   *counts, np.int32(padded), offsets_buffer, moved_buffer, flags_buffer)
        flags = np.empty(padded, dtype=np.int32)
        cl.enqueue_copy(queue, moved, moved_buffer)
        cl.enqueue_copy(queue, flags, flags_buffer)
        result = moved[:, :count].T.astype(np.float64)
        flagged = np.flatnonzero(flags[:count])
        if flagged.size:
            result[flagged] = _rows_times(self.reevaluate(local_points[flagged]), offsets)
        return result

    def evaluate(self, local_points, out, column):
        """Weights of normalized points into columns ``column:column + m`` of ``out``: ``(V, ncols)``,
        or ``(4, V, ncols)`` for the gradient kernel.

        On a CPU device the kernel writes straight into ``out`` (a buffer over host memory);
        elsewhere into a device buffer, read back by a rectangular copy.
        """
        import pyopencl as cl

        count = len(local_points)
        padded = lane_padded(count, self.lanes)
        if out.shape[:-1] != ((4,) if self.gradients else ()) + (self.n_vertices,):
            raise ValueError(f"weight storage must have shape {'(4, V, m)' if self.gradients else '(V, m)'}")
        rows = out.reshape(-1, out.shape[-1])  # a view: (planes x V, m)
        self.output.check(rows, column, padded, self.lanes)
        context, queue = self.engine.context, self.engine.queue
        mf = cl.mem_flags
        points_buffer = cl.Buffer(context, mf.READ_ONLY | mf.COPY_HOST_PTR,
                                  hostbuf=points_soa(local_points, self.lanes, self.real))
        flags_buffer = cl.Buffer(context, mf.WRITE_ONLY, padded * 4)
        weights_buffer, stride, offset = self.output.target(rows, column, padded, len(rows))
        counts = (np.int32(self.n_vertices), np.int32(len(self.triangles)))
        layout = (np.int32(padded), weights_buffer, np.int32(stride), np.int32(offset), flags_buffer)
        if self.gradients:
            layout += (self.real(1.0 / self.scale),)
        accumulator = (cl.LocalMemory(self.accumulator_bytes),) if self.gradients else ()
        if self.shared:
            items = -(-padded // (self.lanes * self.point_vectors))
            self.kernel(queue, (items,), (1,), points_buffer, self.vertices_buffer,
                        self.triangles_buffer, self.normals_buffer, self.edges_buffer,
                        self.edge_vectors_buffer, self.triangle_edges_buffer,
                        *counts, np.int32(self.n_edges), *layout,
                        cl.LocalMemory(self.local_bytes[0]), cl.LocalMemory(self.local_bytes[1]), *accumulator)
        else:  # one work-item per work-group where the gradient sums are in local memory
            local_size = (1,) if self.gradients and self.local_sums else None
            self.kernel(queue, (padded // self.lanes,), local_size, points_buffer, self.vertices_buffer,
                        self.triangles_buffer, self.normals_buffer, self.triangle_edge_vectors_buffer,
                        *counts, *layout, *accumulator)
        flags = np.empty(padded, dtype=np.int32)
        cl.enqueue_copy(queue, flags, flags_buffer)
        self.output.finish(weights_buffer, rows, column, count, padded, len(rows))
        flagged = np.flatnonzero(flags[:count])
        if flagged.size:
            out[..., column + flagged] = self.reevaluate(local_points[flagged])
        return flagged.size

    # float64 re-evaluation (KernelHost.reevaluate): weights (V, m), or (4, V, m) with gradients

    def in_float64(self):
        return MeanValueKernel(self.engine, self.local_vertices, self.triangles, "float64",
                               gradients=self.gradients, scale=self.scale)

    def float64_values(self, local_points):
        storage = weight_storage(len(local_points), self.n_vertices, "float64", self.engine, gradients=self.gradients)
        self.evaluate(local_points, storage, 0)
        return storage[..., :len(local_points)]

    def twin(self, local_points):
        return mean_value_rows(local_points, self.local_vertices, self.triangles, self.gradients, self.scale)


def mean_value_rows(local_points, local_vertices, triangles, gradients, scale):
    """The twin's weights in the kernels' layout: ``(V, m)``, or ``(4, V, m)`` with the gradients
    after them, divided by ``scale`` (the cage size: gradients in the caller's units)."""
    result = mean_value_weights_numpy(local_points, local_vertices, triangles, gradients=gradients)
    if gradients:
        return np.concatenate([result[0].T[None], result[1].transpose(0, 2, 1) / scale])
    return result.T


class MeanValueTwin:
    """``device="numpy"``: the float64 twin behind :class:`MeanValueKernel`'s interface."""

    lanes = 1

    def __init__(self, local_vertices, triangles, *, gradients, scale):
        self.local_vertices, self.triangles = local_vertices, triangles
        self.gradients, self.scale = gradients, scale
        self.chunk_points = self.position_chunk_points = max(1, 8 * TWIN_BLOCK // max(len(triangles), 1))

    def evaluate(self, local_points, out, column):
        """Weights of normalized points into columns ``column:column + m`` of ``out``."""
        out[..., column:column + len(local_points)] = mean_value_rows(
            local_points, self.local_vertices, self.triangles, self.gradients, self.scale)
        return 0

    def positions(self, local_points, offsets):
        """Normalized points deformed by the posed ``offsets`` (:meth:`MeanValueKernel.positions`)."""
        return _rows_times(mean_value_rows(local_points, self.local_vertices, self.triangles, False, self.scale),
                           offsets)


def _rows_times(rows, offsets):
    """``rows.T @ offsets`` ``(m, 3)`` for weight rows ``(V, m)``, each point's sum in the same order whatever
    ``m`` (BLAS may sum differently for other shapes: a point must not depend on its chunk)."""
    return np.einsum("vm,vd->md", rows, offsets)


METHOD = Method(name="mvc", title="mean value coordinates", reference="Ju, Schaefer, Warren, SIGGRAPH 2005",
                coordinates=mean_value_coordinates, domain="everywhere", gradients=True, face_weights=False,
                storage="vertex-major", weight_chunks=mean_value_weight_chunks, positions=mean_value_positions)
