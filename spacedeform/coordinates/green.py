"""Green coordinates (Lipman, Levin, Cohen-Or, "Green coordinates", SIGGRAPH 2008), inside and
outside the cage, with their exact gradients; OpenCL kernel (``kernels/green.cl``) and NumPy
float64 twin.

Implementation notes: ``docs/guide/implementation.md``.
"""
import numpy as np
from scipy import sparse

from ..backend.engine import LANES, NUMPY, resolve_precision, storage_lanes
from ..backend.kernel_host import KernelHost, KernelOutput, aligned_empty, lane_padded, points_soa, touch_in_background
from ..backend.progress import progress_bar
from ..mesh.cage import warn_if_self_intersecting
from ..mesh.queries import candidate_triangles, normalized_cage_frame, pair_distances, triangle_edge_table
from ..tolerances import ON_CAGE
from .base import Coordinates, as_query_points
from .method import Method

#: Query points x triangles per NumPy block.
TWIN_BLOCK = 1 << 17
#: Coordinates per point (blocks x (V + F)) beyond which the storage is point-major, each point's
#: coordinates contiguous, instead of coordinate-major (benchmarks/RESULTS.md, bench_green:
#: 7,688 per point at 642 vertices with gradients, a bind 20-25% faster; 1,922 and fewer, 6-17%
#: slower, the transposes costing more than the row stores they replace).
POINT_MAJOR_ROWS = 4096
FOUR_PI = 4.0 * np.pi
#: Faces whose distances are within this relative difference are tied for the exterior rule.
TIE = 1e-9


def _dot(a, b):
    return np.einsum("...k,...k->...", a, b)


def triangle_constants(vertices, triangles):
    """Per-triangle float64 constants: corners, edge vectors d_v = c_{v+1} - c_{v+2} and lengths,
    unit normal N, twice the area, m_v = d_v x N and the Gram matrix G_uv = d_u . d_v."""
    vertices = np.asarray(vertices, dtype=np.float64)
    triangles = np.asarray(triangles, dtype=np.int64)
    c = [vertices[triangles[:, k]] for k in range(3)]
    d = np.stack([c[1] - c[2], c[2] - c[0], c[0] - c[1]], axis=1)
    n = np.cross(c[1] - c[0], c[2] - c[0])
    two_area = np.linalg.norm(n, axis=1)
    normal = n / two_area[:, None]
    return dict(corners=np.stack(c, axis=1), d=d, length=np.linalg.norm(d, axis=2), normal=normal,
                two_area=two_area, m=np.cross(d, normal[:, None, :]), gram=np.einsum("fuk,fvk->fuv", d, d),
                triangles=triangles, n_vertices=len(vertices))


def _interior_terms(points, k, gradients):
    """Per point and triangle: phi terms (p, F, 3), psi (p, F), and with ``gradients`` their
    gradients (p, F, 3, 3) and (p, F, 3); also the solid angles / 4 pi and the nearness to an
    edge or a corner (squared distance; 1e300 when not near)."""
    e = k["corners"][None] - points[:, None, None, :]
    r = np.linalg.norm(e, axis=3)
    N = k["normal"][None]
    h = _dot(N, e[:, :, 0])
    a, b = e[:, :, [1, 2, 0]], e[:, :, [2, 0, 1]]
    ra, rb = r[:, :, [1, 2, 0]], r[:, :, [2, 0, 1]]
    D = _dot(a, b)
    ab = ra * rb
    cross = np.cross(a, b)
    c2 = _dot(cross, cross)
    L = k["length"][None]
    R = ra + rb
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        P = np.where(D < 0, c2 / (ab - D), ab + D)
        C = np.log1p(L * (R + L) / P) / (FOUR_PI * L)
    div = r[..., 0] * r[..., 1] * r[..., 2] + D[..., 0] * r[..., 0] + D[..., 1] * r[..., 1] + D[..., 2] * r[..., 2]
    omega = np.arctan2(k["two_area"][None] * h, div) / (2 * np.pi)
    l = _dot(k["m"][None], b)                        # l_v = m_v . e_{v+2}
    s = np.einsum("pfu,fuv->pfv", C, k["gram"])
    inv2a = 1.0 / k["two_area"][None, :, None]
    with np.errstate(invalid="ignore"):   # NaN only on an edge or a corner, finished later
        phi = (h[..., None] * s - omega[..., None] * l) * inv2a
        psi = -omega * h - np.sum(C * l, axis=2)
    near = np.minimum(np.where(D < 0, c2 / (L * L), 1e300).min(axis=2), (r * r).min(axis=2))
    out = dict(phi=phi, psi=psi, omega=omega, near=near)
    if gradients:
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            K = cross * (R / (ab * P))[..., None]
            gC = (a / ra[..., None] + b / rb[..., None]) / (FOUR_PI * P)[..., None]
        g_omega = K.sum(axis=2) / FOUR_PI
        m = k["m"][None]
        gs = np.einsum("pfuk,fuv->pfvk", gC, k["gram"])
        out["gphi"] = (-g_omega[:, :, None, :] * l[..., None] + omega[..., None, None] * m
                       - N[:, :, None, :] * s[..., None] + h[..., None, None] * gs) * inv2a[..., None]
        out["gpsi"] = (-g_omega * h[..., None] + omega[..., None] * N
                       - np.sum(gC * l[..., None] - C[..., None] * m, axis=2))
    return out


def _corner_matrices(k):
    F, V = len(k["triangles"]), k["n_vertices"]
    return [sparse.csr_matrix((np.ones(F), (np.arange(F), k["triangles"][:, c])), shape=(F, V)) for c in range(3)]


def _scatter(terms, corner_matrices):
    """Sum per-triangle corner terms (p, F, 3) into per-vertex values (p, V)."""
    return sum((cm.T @ terms[:, :, c].T).T for c, cm in enumerate(corner_matrices))


def green_weights_numpy(points, vertices, triangles, *, gradients=False):
    """Green coordinates in float64 (the NumPy twin of the kernel), inside and outside.

    Parameters
    ----------
    points : (n, 3) ndarray of float64
    vertices : (V, 3) ndarray of float64
        Cage vertices, best in the same normalized frame as the points.
    triangles : (F, 3) ndarray of int
    gradients : bool

    Returns
    -------
    phi : (n, V) ndarray, psi : (n, F) ndarray, gradients : (3, n, V) and (3, n, F) ndarrays or
    None, None; inside : (n,) bool ndarray
        In the frame of ``vertices`` (psi scales with length).
    """
    points = np.asarray(points, dtype=np.float64)
    k = triangle_constants(vertices, triangles)
    phi, psi, gphi, gpsi, winding, near = interior_numpy(points, k, gradients)
    inside = winding > 0.5
    finish_coordinates(points, k, phi, psi, gphi, gpsi, inside, near < ON_CAGE ** 2)
    return phi, psi, gphi, gpsi, inside


def interior_numpy(points, k, gradients):
    """The paper's interior formula alone, in float64 (``k`` from :func:`triangle_constants`):
    phi ``(n, V)``, psi ``(n, F)``, with ``gradients`` their ``(3, n, .)`` gradients (else None),
    the winding numbers ``(n,)`` and each point's nearness to an edge or a corner (squared)."""
    n, V, F = len(points), k["n_vertices"], len(k["triangles"])
    corner_matrices = _corner_matrices(k)
    phi, psi = np.empty((n, V)), np.empty((n, F))
    gphi = np.empty((3, n, V)) if gradients else None
    gpsi = np.empty((3, n, F)) if gradients else None
    winding, near = np.empty(n), np.empty(n)
    block = max(1, TWIN_BLOCK // max(F, 1))
    for start in range(0, n, block):
        rows = slice(start, min(start + block, n))
        t = _interior_terms(points[rows], k, gradients)
        phi[rows] = _scatter(t["phi"], corner_matrices)
        psi[rows] = t["psi"]
        winding[rows] = t["omega"].sum(axis=1)
        near[rows] = t["near"].min(axis=1)
        if gradients:
            for axis in range(3):
                gphi[axis, rows] = _scatter(t["gphi"][..., axis], corner_matrices)
                gpsi[axis, rows] = t["gpsi"][..., axis]
    return phi, psi, gphi, gpsi, winding, near


def nearest_faces(points, k):
    """Per point, the face of the exterior rule (docs/guide/implementation.md): the nearest (distance to the
    triangle), then among those equally near the one whose plane the point lies farthest in front
    of, then the lowest index. Only the few triangles that can be nearest are measured
    (:func:`~spacedeform.mesh.queries.candidate_triangles`)."""
    points = np.asarray(points, dtype=np.float64)
    if len(points) == 0:
        return np.zeros(0, dtype=np.int64)
    pairs = candidate_triangles(points, k["corners"], slack=TIE)
    distance, height = pair_distances(points, k["corners"], pairs)
    point, triangle = pairs
    starts = np.flatnonzero(np.r_[True, point[1:] != point[:-1]])
    nearest = np.minimum.reduceat(distance, starts)[np.cumsum(np.r_[False, point[1:] != point[:-1]])]
    key = np.where(distance <= nearest * (1 + TIE) + 1e-300, height, -np.inf)
    first = np.lexsort((triangle, -key, point))              # per point: the highest key, then the lowest index
    chosen = first[np.r_[True, point[first][1:] != point[first][:-1]]]
    return triangle[chosen]


def _face_frame(points, k, face):
    """alpha (m, 3) barycentric of the projection, alpha_4 (m,) outward signed distance, and their
    gradients (m, 3, 3) and (m, 3)."""
    c = k["corners"][face]
    N = k["normal"][face]
    m = k["m"][face]
    inv2a = 1.0 / k["two_area"][face]
    e = c - points[:, None, :]
    alpha = -_dot(m, e[:, [1, 2, 0]]) * inv2a[:, None]
    alpha4 = -_dot(N, e[:, 0])
    return alpha, alpha4, m * inv2a[:, None, None], N


def finish_coordinates(points, k, phi, psi, gphi, gpsi, inside, on_edge, rows=None, scale=1.0):
    """Add the exterior extension to the outside points and replace points on an edge or a corner
    by their face's interpolation; in place on rows ``rows`` (default all) of the arrays.

    ``phi``, ``psi`` are ``(n, V)``, ``(n, F)`` (or transposed views), ``gphi``/``gpsi``
    ``(3, n, .)`` sequences or None; ``points`` are the points of those rows, in the frame of
    ``k``; ``psi`` and ``gphi`` are in units ``scale`` times that frame's (psi times ``scale``,
    phi's gradients divided by it).
    """
    rows = np.arange(len(points)) if rows is None else np.asarray(rows)
    outside = ~np.asarray(inside) | np.asarray(on_edge)
    if not outside.any():
        return
    sel = np.flatnonzero(outside)
    pts, target = points[sel], rows[sel]
    face = nearest_faces(pts, k)
    alpha, alpha4, galpha, gN = _face_frame(pts, k, face)
    corners = k["triangles"][face]
    on = np.asarray(on_edge)[sel]
    if on.any():
        # moved with its face: clamped barycentric coordinates of the nearest point, psi = 0
        idx = target[on]
        phi[idx] = 0.0
        psi[idx] = 0.0
        clamped = np.clip(alpha[on], 0.0, None)
        alpha[on] = clamped / clamped.sum(axis=1, keepdims=True)
        alpha4[on] = 0.0
        if gphi is not None:
            for axis in range(3):
                gphi[axis][idx] = 0.0
                gpsi[axis][idx] = 0.0
    for c in range(3):
        # a face's corners are distinct: plain fancy-index adds are safe per corner
        phi[target, corners[:, c]] += alpha[:, c]
    psi[target, face] += alpha4 * scale
    if gphi is not None:
        for axis in range(3):
            for c in range(3):
                gphi[axis][target, corners[:, c]] += galpha[:, c, axis] / scale
            gpsi[axis][target, face] += gN[:, axis]


def point_major(rows):
    """Whether storage of ``rows`` coordinates per point is point-major (:func:`storage_shape`)."""
    return rows > POINT_MAJOR_ROWS


def storage_shape(rows, points, lanes=1):
    """Shape of the storage of ``points`` points' ``rows`` coordinates each: ``(rows, points)``
    coordinate-major, or beyond :data:`POINT_MAJOR_ROWS` ``(points, rows)`` point-major, both
    padded to ``lanes``."""
    if point_major(rows):
        return lane_padded(points, lanes), lane_padded(rows, lanes)
    return rows, lane_padded(points, lanes)


def coordinates_of(storage, major, rows, points):
    """``(points, rows)`` coordinates (slices or index arrays) of storage of :func:`storage_shape`,
    point-major if ``major``: a view of it for slices (transposed if coordinate-major)."""
    return storage[points, rows] if major else storage[rows, points].T


class GreenKernel(KernelHost):
    """The Green kernel (``kernels/green.cl``) bound to one cage on one device."""

    def __init__(self, engine, local_vertices, triangles, dtype, *, gradients=False, shared=None, scale=1.0,
                 defines=None):
        """``shared``: force the shared-corner kernel on or off (default: on CPUs where its local
        arrays fit). Either kernel writes storage of :func:`storage_shape`, point-major beyond
        :data:`POINT_MAJOR_ROWS` coordinates per point. ``defines``: more build options (tests:
        ``PORTABLE_SHUFFLES``)."""
        import pyopencl as cl

        super().__init__(engine, dtype)
        self.scale = float(scale)      # psi is stored times scale, phi's gradients divided by it
        self.gradients = bool(gradients)
        options = dict(defines or {})
        if self.gradients:
            options["GRADIENTS"] = 1
        if self.dtype == "float32":
            options["FLOAT_ATAN2"] = 1
            options["FLOAT_LOG1P"] = 1
        if self.cpu:
            options["NONTEMPORAL"] = 1      # streaming row stores in the shared kernel
        self.local_vertices = np.asarray(local_vertices, dtype=np.float64)
        self.triangles = np.asarray(triangles, dtype=np.int64)
        self.n_vertices, self.n_triangles = len(local_vertices), len(triangles)
        blocks = 4 if self.gradients else 1
        self.rows = blocks * (self.n_vertices + self.n_triangles)
        self.psi_row = blocks * self.n_vertices
        self.point_major = point_major(self.rows)
        if self.point_major:
            options["POINT_MAJOR"] = 1
        itemsize = np.dtype(self.real).itemsize
        self.chunk_points = engine.chunk_points(lane_padded(self.rows, self.lanes) * itemsize + 4 * itemsize + 4,
                                                self.dtype)
        k = triangle_constants(self.local_vertices, self.triangles)
        constants = np.zeros((self.n_triangles, 24))
        constants[:, 0:3] = k["normal"]
        constants[:, 3] = k["two_area"]
        constants[:, 4] = 1.0 / k["two_area"]
        inv2a = constants[:, 4:5]      # kernels/green.cl, ADD_TRIANGLE: m and G come divided by 2A
        constants[:, 5] = np.abs(k["gram"]).max(axis=(1, 2)) * inv2a[:, 0]
        constants[:, 8:17] = k["m"].reshape(-1, 9) * inv2a
        g = k["gram"] * inv2a[:, :, None]
        constants[:, 17:23] = np.stack([g[:, 0, 0], g[:, 1, 1], g[:, 2, 2], g[:, 0, 1], g[:, 0, 2], g[:, 1, 2]], axis=1)
        self.vertices_buffer = self.constant(self.local_vertices, self.real, 4)
        self.triangles_buffer = self.constant(self.triangles, np.int32, 4)
        self.constants_buffer = self.constant(constants, self.real)
        edges, triangle_edges = triangle_edge_table(self.triangles)
        self.n_edges = len(edges)
        vector_bytes = itemsize * self.lanes
        edge_values = 6 if self.gradients else 2
        local_rows = lane_padded(self.rows, self.lanes) if self.point_major else blocks * self.n_vertices
        self.local_bytes = (5 * vector_bytes * self.n_vertices, edge_values * vector_bytes * self.n_edges,
                            local_rows * vector_bytes)     # the shared kernel's corners, edges, rows
        fits = self.fits_local(sum(self.local_bytes))
        self.shared = (fits and self.cpu) if shared is None else (shared and fits)
        self.program = engine.program("green", self.dtype, **options)
        if self.shared:
            self.kernel = cl.Kernel(self.program, "green_coordinates_shared")
            starts = self.triangles[:, [1, 2, 0]]          # edge v runs from corner v+1 to v+2
            signed = np.where(starts == edges[triangle_edges, 0], triangle_edges, ~triangle_edges)
            self.edges_buffer = self.constant(edges, np.int32)
            v = self.local_vertices
            self.edge_lengths_buffer = self.constant(np.linalg.norm(v[edges[:, 0]] - v[edges[:, 1]], axis=1),
                                                     self.real)
            self.triangle_edges_buffer = self.constant(signed, np.int32, 4)
        else:
            self.kernel = cl.Kernel(self.program, "green_coordinates")
            self.transpose = cl.Kernel(self.program, "rows_to_points")
            self.edge_lengths_buffer = self.constant(k["length"], self.real, 4)
        self.output = KernelOutput(engine, point_major=self.point_major)

    def evaluate(self, local_points, out, start):
        """Interior coordinates of normalized points ``start:start + m`` into ``out`` (of
        :func:`storage_shape`; psi times ``scale``, phi's gradients divided by it);
        re-evaluates flagged points in float64. Returns ``(on_edge, winding)``: ``(m,)`` bool, the
        points within ON_CAGE of an edge or a corner (found by the twin), to finish on the host, and
        ``(m,)`` float64, the winding numbers (sum of phi; zero for the points on an edge)."""
        import pyopencl as cl

        count = len(local_points)
        padded = lane_padded(count, self.lanes)
        self.output.check(out, start, padded, self.lanes)
        per_point = lane_padded(self.rows, self.lanes) if self.point_major else self.rows
        if out.shape[1 if self.point_major else 0] != per_point:
            raise ValueError(f"output storage must have {per_point} coordinates per point, got shape {out.shape}")
        context, queue = self.engine.context, self.engine.queue
        mf = cl.mem_flags
        points_buffer = cl.Buffer(context, mf.READ_ONLY | mf.COPY_HOST_PTR,
                                  hostbuf=points_soa(local_points, self.lanes, self.real))
        flags = np.empty(padded, dtype=np.int32)
        winding = np.empty(padded, dtype=self.real)
        flags_buffer = cl.Buffer(context, mf.WRITE_ONLY | mf.USE_HOST_PTR, hostbuf=flags)
        winding_buffer = cl.Buffer(context, mf.WRITE_ONLY | mf.USE_HOST_PTR, hostbuf=winding)
        target, stride, offset = self.output.target(out, start, padded, self.rows)
        tail = (np.int32(self.psi_row), flags_buffer, winding_buffer, self.real(self.scale), self.real(1.0 / self.scale))
        if self.shared:
            self.kernel(queue, (padded // self.lanes,), (1,), points_buffer, self.vertices_buffer,
                        self.triangles_buffer, self.constants_buffer, self.edges_buffer,
                        self.edge_lengths_buffer, self.triangle_edges_buffer, np.int32(self.n_vertices),
                        np.int32(self.n_triangles), np.int32(self.n_edges), np.int32(padded),
                        target, np.int32(stride), np.int32(offset), *tail,
                        *(cl.LocalMemory(size) for size in self.local_bytes))
        else:
            common = (points_buffer, self.vertices_buffer, self.triangles_buffer, self.constants_buffer,
                      self.edge_lengths_buffer, np.int32(self.n_vertices), np.int32(self.n_triangles), np.int32(padded))
            if self.point_major:   # coordinate-major rows, then transposed into the target
                scratch = cl.Buffer(context, mf.READ_WRITE, self.rows * padded * np.dtype(self.real).itemsize)
                self.kernel(queue, (padded // self.lanes,), None, *common, scratch, np.int32(padded), np.int32(0),
                            *tail)
                self.transpose(queue, (padded, self.rows), None, scratch, np.int32(padded), target,
                               np.int32(stride), np.int32(offset))
            else:
                self.kernel(queue, (padded // self.lanes,), None, *common, target, np.int32(stride), np.int32(offset),
                            *tail)
        for buffer, array in ((flags_buffer, flags), (winding_buffer, winding)):
            mapped, _ = cl.enqueue_map_buffer(queue, buffer, cl.map_flags.READ, 0, array.shape, array.dtype)
            del mapped  # unmapping makes the kernel's writes visible in host memory
        self.output.finish(target, out, start, count, padded, self.rows)
        flagged = np.flatnonzero(flags[:count])
        self.flagged = flagged.size
        on_edge = np.zeros(count, dtype=bool)
        winding = winding[:count].astype(np.float64)
        if flagged.size:
            values, on_edge[flagged] = self.reevaluate(local_points[flagged])
            if self.point_major:
                out[start + flagged, :self.rows] = values
            else:
                out[:self.rows, start + flagged] = values.T
            winding[flagged] = values[:, :self.n_vertices].sum(axis=1)
        return on_edge, winding

    # float64 re-evaluation (KernelHost.reevaluate): interior values (m, rows) and the (m,) points
    # on an edge or a corner, finished on the host

    def in_float64(self):
        return GreenKernel(self.engine, self.local_vertices, self.triangles, "float64", gradients=self.gradients,
                           scale=self.scale)

    def float64_values(self, local_points):
        storage = np.empty(storage_shape(self.rows, len(local_points), LANES["float64"]))
        on_edge, _ = self.evaluate(local_points, storage, 0)
        return coordinates_of(storage, self.point_major, slice(0, self.rows), slice(0, len(local_points))), on_edge

    def twin(self, local_points):
        stacked, on_edge, _ = green_rows(local_points, triangle_constants(self.local_vertices, self.triangles),
                                         self.gradients, self.scale)
        return stacked, on_edge


def green_rows(local_points, k, gradients, scale):
    """The twin's interior values in the kernel's layout ``(m, rows)`` (psi times ``scale``, phi's
    gradients divided by it; zero rows for the points within ON_CAGE of an edge or a corner, which
    are finished on the host), those points ``(m,)`` bool, and the winding numbers ``(m,)``."""
    phi, psi, gphi, gpsi, winding, near = interior_numpy(local_points, k, gradients)
    blocks = ([phi] + ([g / scale for g in gphi] if gradients else []) + [psi * scale]
              + (list(gpsi) if gradients else []))
    on_edge = near < ON_CAGE ** 2
    stacked = np.hstack(blocks)
    stacked[on_edge] = 0.0
    return stacked, on_edge, winding


class GreenTwin:
    """``device="numpy"``: the float64 twin behind :class:`GreenKernel`'s interface."""

    lanes = 1

    def __init__(self, local_vertices, triangles, *, gradients, scale):
        self.k = triangle_constants(local_vertices, triangles)
        self.gradients, self.scale = gradients, scale
        self.point_major = point_major((4 if gradients else 1) * (len(local_vertices) + len(triangles)))
        self.chunk_points = max(1, 8 * TWIN_BLOCK // max(len(triangles), 1))

    def evaluate(self, local_points, out, start):
        """As :meth:`GreenKernel.evaluate`, the winding numbers exact."""
        stacked, on_edge, winding = green_rows(local_points, self.k, self.gradients, self.scale)
        coordinates_of(out, self.point_major, slice(0, stacked.shape[1]),
                       slice(start, start + len(local_points)))[...] = stacked
        return on_edge, winding


def green_storage(n_points, cage, *, dtype="float32", device=None, gradients=False):
    """Storage for the Green coordinates of ``n_points`` (the ``out=`` of :func:`green_coordinates`):
    ``blocks * (V + F)`` coordinates per point (phi, with gradients their d/dx, d/dy, d/dz, then psi
    and theirs: blocks 4 with gradients, else 1), coordinate-major ``(rows, m)`` or, beyond
    :data:`POINT_MAJOR_ROWS` coordinates, point-major ``(m, r)`` (:func:`storage_shape`), padded to
    the device's vector lanes; float64 for ``device="numpy"``."""
    return aligned_empty(*_storage_layout(n_points, cage, dtype, device, gradients))


def _storage_layout(n_points, cage, dtype, device, gradients):
    """``(shape, dtype)`` of :func:`green_storage`."""
    rows = (4 if gradients else 1) * (len(cage.vertices) + len(cage.triangles))
    engine, dtype = resolve_precision(device, dtype)
    return storage_shape(rows, n_points, storage_lanes(engine, dtype)), np.dtype(dtype)


def green_coordinates(points, cage, *, dtype="float32", device=None, progress=True, gradients=False, out=None):
    """Green coordinates of ``points`` with respect to ``cage`` (Lipman, Levin, Cohen-Or 2008),
    inside and outside (the exterior rule and points on the cage: :doc:`/guide/methods`).

    Parameters
    ----------
    points : (n, 3) array_like of float64
    cage : Cage
    dtype : {"float32", "float64"}
        Precision on the OpenCL device (``device="numpy"`` always computes in float64).
    device : str or pyopencl.Device, optional
        See :mod:`spacedeform.backend.engine`; ``"numpy"`` selects the float64 NumPy twin.
    progress : bool
        Show a progress bar (only on a terminal).
    gradients : bool
        Also compute d(phi)/dx, d(phi)/dy, d(phi)/dz and the same of psi (for ``jacobians``).
    out : ndarray, optional
        Storage to write into, from :func:`green_storage` for at least as many points (same
        cage size, dtype, device and ``gradients``): repeated calls on chunks of points reuse
        it instead of fresh memory each time (the returned coordinates are views of it).

    Returns
    -------
    Coordinates
        ``weights`` phi ``(n, V)`` (sum to one inside, zero plus the extension's barycentric
        coordinates outside), ``face_weights`` psi ``(n, F)``, ``inside`` ``(n,)`` bool, and with
        ``gradients`` ``gradients``/``face_gradients``. Matrices are views of the storage
        (:func:`green_storage`), in ``dtype`` (float64 for ``device="numpy"``).
    """
    points = as_query_points(points)
    warn_if_self_intersecting(cage, "Green coordinates (their exterior extension)")
    engine, used_dtype = resolve_precision(device, dtype)
    local_points, local_vertices = normalized_cage_frame(cage, points)
    triangles = cage.triangles
    V, F, n = len(local_vertices), len(triangles), len(points)
    blocks = 4 if gradients else 1
    major = point_major(blocks * (V + F))
    k = triangle_constants(local_vertices, triangles)
    scale = cage.scale     # psi scales with length, phi's gradients with 1 / length
    if out is None:
        storage = green_storage(n, cage, dtype=used_dtype, device=engine, gradients=gradients)
    else:
        shape, storage_dtype = _storage_layout(n, cage, used_dtype, engine, gradients)
        points_axis = 0 if major else 1
        expected = tuple(f">= {size}" if axis == points_axis else str(size) for axis, size in enumerate(shape))
        if not (isinstance(out, np.ndarray) and out.ndim == 2 and out.shape[points_axis] >= shape[points_axis]
                and out.shape[1 - points_axis] == shape[1 - points_axis]
                and out.dtype == storage_dtype and out.flags.c_contiguous):
            raise ValueError(f"out must be C-contiguous {storage_dtype} storage of shape ({', '.join(expected)}) "
                             f"from green_storage(); got {getattr(out, 'dtype', type(out).__name__)} "
                             f"{getattr(out, 'shape', '')}")
        storage = out
    # either host stores psi and phi's gradients already scaled, and gives the winding numbers
    if engine == NUMPY:
        host = GreenTwin(local_vertices, triangles, gradients=gradients, scale=scale)
    else:
        host = GreenKernel(engine, local_vertices, triangles, used_dtype, gradients=gradients, scale=scale)
    chunk = min(host.chunk_points, lane_padded(max(n, 1), host.lanes))       # no points: no chunk
    on_edge = np.zeros(n, dtype=bool)
    winding = np.empty(n)
    with progress_bar(n, "green coordinates", progress) as bar:
        for start in range(0, n, chunk):
            stop = min(start + chunk, n)
            # fresh point-major storage: the next chunk's pages are first touched while this one computes
            toucher = (touch_in_background(storage[stop:stop + chunk]) if major and out is None and stop < n
                       else None)
            on_edge[start:stop], winding[start:stop] = host.evaluate(local_points[start:stop], storage, start)
            if toucher is not None:
                toucher.join()
            bar.update(stop - start)
    inside = winding > 0.5
    views = [coordinates_of(storage, major, slice(b * V, (b + 1) * V), slice(0, n)) for b in range(blocks)]
    face_views = [coordinates_of(storage, major, slice(blocks * V + b * F, blocks * V + (b + 1) * F), slice(0, n))
                  for b in range(blocks)]
    finish_coordinates(local_points, k, views[0], face_views[0], views[1:] if gradients else None,
                       face_views[1:] if gradients else None, inside, on_edge, scale=scale)
    return Coordinates(views[0], cage, "green", {"dtype": used_dtype}, face_weights=face_views[0],
                       gradients=views[1:] if gradients else None,
                       face_gradients=face_views[1:] if gradients else None, inside=inside)


METHOD = Method(name="green", title="Green coordinates", reference="Lipman, Levin, Cohen-Or, SIGGRAPH 2008",
                coordinates=green_coordinates, domain="everywhere", gradients=True, face_weights=True,
                storage="coordinate-or-point-major", reusable_storage=green_storage)
