"""Positive mean value coordinates (Lipman, Kopf, Cohen-Or, Levin, "GPU-assisted positive mean
value coordinates for mesh deformations", SGP 2007), in OpenCL (``kernels/pmvc.cl``) and in a
NumPy float64 ray-casting twin.

Implementation notes: ``docs/guide/implementation.md``.
"""
import numpy as np

from ..backend.engine import NUMPY, resolve_precision
from ..backend.kernel_host import KernelHost
from ..backend.progress import progress_bar
from ..mesh.cage import warn_if_self_intersecting
from ..mesh.queries import inside_cage, normalized_cage_frame
from .base import as_query_points
from .footprint import check_pmvc_memory
from .method import Method, Option
from .outside import FORMS, OUTSIDE_POLICIES, AnchoredCoordinates, apply_outside_policy, check_outside_policy

__all__ = ["positive_mean_value_coordinates", "positive_mean_value_weights_numpy"]

RESOLUTIONS = (8, 128)
QUADRATURES = ("midpoint", "moment")
#: Work-items per work-group of the work-group variant on GPUs (one when forced on a CPU).
GPU_GROUP = 64
#: Points of one NumPy twin block (rays x triangles per point are the cost).
TWIN_POINTS = 1


def _face_pixels(resolution):
    """Pixel edges and centres of the +w face, in face coordinates in [-1, 1]."""
    edges = np.linspace(-1.0, 1.0, resolution + 1)
    centres = 0.5 * (edges[:-1] + edges[1:])
    return edges, centres


def pixel_solid_angles(resolution):
    """Exact solid angles ``(res, res)`` [j, i] of the pixels of one cube-map face (they sum to 4 pi / 6)."""
    edges, _ = _face_pixels(resolution)
    u, v = np.meshgrid(edges, edges)  # [j, i]
    F = np.arctan(u * v / np.sqrt(1.0 + u * u + v * v))
    return F[1:, 1:] - F[1:, :-1] - F[:-1, 1:] + F[:-1, :-1]


def pixel_moments(resolution):
    """Exact moments ``(res, res, 3)`` of the pixels of the +w face: the integral of the unit
    direction over each pixel, in face coordinates (u, v, w)."""
    edges, _ = _face_pixels(resolution)
    u, v = np.meshgrid(edges, edges)
    corners = np.stack([u, v, np.ones_like(u)], axis=-1)
    corners /= np.linalg.norm(corners, axis=-1, keepdims=True)
    loop = [corners[:-1, :-1], corners[:-1, 1:], corners[1:, 1:], corners[1:, :-1]]
    moment = np.zeros((resolution, resolution, 3))
    for k in range(4):
        p, q = loop[k], loop[(k + 1) % 4]
        normal = np.cross(p, q)
        sine = np.linalg.norm(normal, axis=-1, keepdims=True)
        angle = np.arctan2(sine, np.sum(p * q, axis=-1, keepdims=True))
        moment += 0.5 * angle * normal / sine
    return moment  # (the loop is counter-clockwise seen from outside: moments point outwards)


def pixel_table(resolution, quadrature="midpoint"):
    """The per-pixel vectors m_p ``(res, res, 3)`` of the +w face in face coordinates (u, v, w)."""
    if quadrature == "moment":
        return pixel_moments(resolution)
    _, centres = _face_pixels(resolution)
    u, v = np.meshgrid(centres, centres)
    direction = np.stack([u, v, np.ones_like(u)], axis=-1)
    direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
    return pixel_solid_angles(resolution)[..., None] * direction


def cube_map_rays(resolution):
    """Pixel-centre directions ``(6 * res * res, 3)`` (not unit) in the kernel's pixel order
    (face f, row j, column i) and the matching face-to-world permutation data."""
    _, centres = _face_pixels(resolution)
    u, v = np.meshgrid(centres, centres)
    rays = np.empty((6, resolution, resolution, 3))
    for f in range(6):
        axis, s = f >> 1, (-1.0 if f & 1 else 1.0)
        rays[f, ..., axis] = s
        rays[f, ..., (axis + 1) % 3] = u
        rays[f, ..., (axis + 2) % 3] = v
    return rays.reshape(-1, 3)


def _world_table(resolution, quadrature):
    """m_p for every pixel of the cube map ``(6 * res * res, 3)`` in world coordinates."""
    face = pixel_table(resolution, quadrature)
    out = np.empty((6, resolution, resolution, 3))
    for f in range(6):
        axis, s = f >> 1, (-1.0 if f & 1 else 1.0)
        out[f, ..., axis] = s * face[..., 2]
        out[f, ..., (axis + 1) % 3] = face[..., 0]
        out[f, ..., (axis + 2) % 3] = face[..., 1]
    return out.reshape(-1, 3)


def _edge_vectors(a, b, c, triangles):
    """The canonical oriented edge cross products (b x c, c x a, a x b) of the kernel."""
    def edge(p, q, ip, iq):
        swap = (ip > iq)[..., None]
        x, y = np.where(swap, q, p), np.where(swap, p, q)
        cr = np.cross(x, y)
        return np.where(swap, -cr, cr)
    t = triangles
    return edge(b, c, t[:, 1], t[:, 2]), edge(c, a, t[:, 2], t[:, 0]), edge(a, b, t[:, 0], t[:, 1])


def positive_mean_value_weights_numpy(points, vertices, triangles, *, resolution=32, quadrature="midpoint",
                                      return_index=False):
    """PMVC weights ``(n, V)`` float64 by casting one ray per cube-map pixel centre (the kernel's twin).

    Slow (rays x triangles per point): for tests on small cases. ``return_index`` also returns
    the visible triangle of every pixel ``(n, 6 * res * res)`` (-1 where nothing is hit), in the
    kernel's pixel order.
    """
    points = np.asarray(points, dtype=np.float64)
    vertices = np.asarray(vertices, dtype=np.float64)
    triangles = np.asarray(triangles, dtype=np.int64)
    rays = cube_map_rays(resolution)
    table = _world_table(resolution, quadrature)
    n_vertices, n_triangles = len(vertices), len(triangles)
    weights = np.zeros((len(points), n_vertices))
    index = np.full((len(points), len(rays)), -1, dtype=np.int64)
    for p, eta in enumerate(points):
        a, b, c = (vertices[triangles[:, k]] - eta for k in range(3))
        e = _edge_vectors(a, b, c, triangles)
        det = np.einsum("td,td->t", a, np.cross(b, c))
        scale = np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1) * np.linalg.norm(c, axis=1)
        usable = np.abs(det) > 1e-12 * scale
        s = np.where(det > 0, 1.0, -1.0)
        E = [(rays @ (s[:, None] * ek).T) for ek in e]  # (rays, F): edge functions
        covered = (E[0] >= 0) & (E[1] >= 0) & (E[2] >= 0) & usable[None]
        q = np.where(covered, (E[0] + E[1] + E[2]) / np.where(usable, np.abs(det), 1.0)[None], -np.inf)
        nearest = np.argmax(q, axis=1)  # ties: the smaller triangle index, as the kernel
        hit = np.isfinite(q[np.arange(len(rays)), nearest])
        index[p, hit] = nearest[hit]
        moments = np.zeros((n_triangles, 3))
        np.add.at(moments, nearest[hit], table[hit])
        for k in range(3):
            w = np.maximum(np.einsum("td,td->t", e[k], moments) / np.where(usable, det, 1.0), 0.0)
            w[~usable] = 0.0
            np.add.at(weights[p], triangles[:, k], w)
    total = weights.sum(axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        weights = np.where(total > 0, weights / total, 0.0)
    return (weights, index) if return_index else weights


def _incidence(triangles, n_vertices):
    """Per vertex, its (triangle, corner) pairs as CSR: ``(entries (3F, 2) int32, start (V + 1) int32)``."""
    corner_vertex = triangles.reshape(-1)
    order = np.argsort(corner_vertex, kind="stable")
    entries = np.stack([order // 3, order % 3], axis=1).astype(np.int32)
    start = np.zeros(n_vertices + 1, dtype=np.int32)
    np.cumsum(np.bincount(corner_vertex, minlength=n_vertices), out=start[1:])
    return np.ascontiguousarray(entries), start


def pixel_prefix_table(resolution, quadrature="midpoint"):
    """Prefix sums ``(res, res + 1, 3)`` of the +w face's m_p along each row (entry i: pixels 0..i-1),
    summed in float64: a run of pixels [i0, i1) of row j adds ``P[j, i1] - P[j, i0]``."""
    table = pixel_table(resolution, quadrature)
    prefix = np.zeros((resolution, resolution + 1, 3))
    np.cumsum(table, axis=1, out=prefix[:, 1:])
    return prefix


#: Per-triangle records of the CPU kernel's set-up: REAL and uint rows (kernels/pmvc.cl,
#: RECORDS, FACE_RECORDS).
TRIANGLE_RECORDS, FACE_RECORDS = 13, 7


def triangle_soa(vertices, triangles, lanes):
    """``(12, F')`` float64, F' = F padded to a multiple of ``lanes`` with degenerate triangles: the
    corners' coordinates (rows 0-8: ax, ay, az, bx, ..., cz) and, per edge (b, c), (c, a), (a, b),
    1 where its first corner has the larger vertex index (rows 9-11; kernels/pmvc.cl, SETUP)."""
    triangles = np.asarray(triangles, dtype=np.int64)
    padded = -(-max(len(triangles), 1) // lanes) * lanes
    soa = np.zeros((12, padded))
    corners = np.asarray(vertices, dtype=np.float64)[triangles]          # (F, 3 corners, 3)
    soa[:9, :len(triangles)] = corners.reshape(len(triangles), 9).T
    soa[9:, :len(triangles)] = (triangles[:, [1, 2, 0]] > triangles[:, [2, 0, 1]]).T
    return soa


#: Kernel decompositions: one work-item per point (CPUs) or one work-group per point (GPUs).
VARIANTS = ("items", "work-group")


class PositiveMeanValueKernel(KernelHost):
    """The PMVC kernel (``kernels/pmvc.cl``) bound to one cage, resolution and quadrature on one device.

    ``variant``: ``"items"`` (one work-item per point with its cube map in a global scratch
    slab, no barriers or atomics; the default on CPUs) or ``"work-group"`` (one work-group per
    point, cube map in local memory, atomics when ``group > 1``; the default elsewhere).
    ``group`` and ``local_map`` apply to the work-group variant.
    """

    def __init__(self, engine, local_vertices, triangles, dtype, resolution, quadrature, *, variant=None,
                 group=None, local_map=None, cull=True, defines=None):
        import pyopencl as cl

        super().__init__(engine, dtype)
        device = engine.device
        cpu = self.cpu
        if variant is None:
            variant = "items" if cpu and group is None and local_map is None else "work-group"
        if variant not in VARIANTS:
            raise ValueError(f"variant must be one of {VARIANTS}, not {variant!r}")
        self.variant = variant
        self.resolution = resolution
        self.n_vertices, self.n_triangles = len(local_vertices), len(triangles)
        itemsize = np.dtype(self.real).itemsize
        mf = cl.mem_flags
        context = engine.context
        v4 = np.zeros((self.n_vertices, 4), dtype=self.real)
        v4[:, :3] = local_vertices
        t4 = np.zeros((self.n_triangles, 4), dtype=np.int32)
        t4[:, :3] = triangles
        # chunk: weights (V reals), a point and a winding number per point, within the max allocation
        self.chunk_points = engine.chunk_points((self.n_vertices + 5) * itemsize, self.dtype)
        if variant == "items":
            # front faces seen from inside: det > 0 for an outward-oriented cage (positive volume)
            volume = np.einsum("td,td->", v4[t4[:, 0], :3].astype(np.float64),
                               np.cross(v4[t4[:, 1], :3].astype(np.float64), v4[t4[:, 2], :3].astype(np.float64)))
            self.facing = float(np.sign(volume)) if cull else 0.0
            self.stride = -(-resolution // self.lanes) * self.lanes
            self.map_pixels = 6 * resolution * self.stride
            self.items = max(1, device.max_compute_units) * 16
            float_atan2 = {"FLOAT_ATAN2": 1} if self.dtype == "float32" else {}   # the winding number
            self.program = engine.program("pmvc", self.dtype, RES=resolution, STRIDE=self.stride,
                                          PREFIX=resolution + 1, ITEMS=1, GROUP=1, LOCAL_MAP=0, ATOMICS=0,
                                          DOUBLE_REAL=int(self.dtype == "float64"), **float_atan2,
                                          **(defines or {}))
            self.kernel = cl.Kernel(self.program, "positive_mean_value_weights_items")
            prefix = np.zeros((resolution, resolution + 1, 4), dtype=self.real)
            prefix[..., :3] = pixel_prefix_table(resolution, quadrature)
            soa = triangle_soa(local_vertices, triangles, self.lanes)
            self.padded_triangles = soa.shape[1]
            self.buffers = [self.constant(t4), self.constant(prefix), self.constant(soa, self.real)]
            slab = self.map_pixels + self.lanes       # kernels/pmvc.cl: the index slab has LANES more in front
            self.scratch = [cl.Buffer(context, mf.READ_WRITE, self.items * slab * itemsize),
                            cl.Buffer(context, mf.READ_WRITE, self.items * (slab + self.lanes) * 4)]
            moments = np.zeros((self.items * self.padded_triangles, 4), dtype=self.real)
            self.scratch.append(cl.Buffer(context, mf.READ_WRITE | mf.COPY_HOST_PTR, hostbuf=moments))
            records = self.items * self.padded_triangles
            self.scratch += [cl.Buffer(context, mf.READ_WRITE, records * TRIANGLE_RECORDS * itemsize),
                             cl.Buffer(context, mf.READ_WRITE, records * FACE_RECORDS * 4)]
            return
        self.group = group if group is not None else (1 if cpu else GPU_GROUP)
        self.stride = -(-resolution // 8) * 8
        self.map_pixels = 6 * resolution * self.stride
        self.scratch_bytes = (8 * self.map_pixels, 4 * itemsize * self.n_triangles)
        fits = self.fits_local(sum(self.scratch_bytes) + itemsize * self.group + 1024)
        self.local_map = fits if local_map is None else (local_map and fits)
        self.groups = max(1, device.max_compute_units) * (16 if cpu else 8)
        atomics = self.group > 1
        if atomics and self.dtype != "float32":
            raise ValueError("the multi-work-item PMVC kernel (GPU) is float32 only")
        self.program = engine.program("pmvc", self.dtype, RES=resolution, STRIDE=self.stride, GROUP=self.group,
                                      LOCAL_MAP=int(self.local_map), ATOMICS=int(atomics), ITEMS=0,
                                      **(defines or {}))
        self.kernel = cl.Kernel(self.program, "positive_mean_value_weights")
        table = np.zeros((resolution, self.stride, 4), dtype=self.real)
        table[:, :resolution, :3] = pixel_table(resolution, quadrature)
        entries, start = _incidence(np.asarray(triangles, dtype=np.int64), self.n_vertices)
        self.buffers = [self.constant(array) for array in (v4, t4, table, entries, start)]
        if self.local_map:
            self.scratch = [cl.LocalMemory(self.scratch_bytes[0]), cl.LocalMemory(self.scratch_bytes[1])]
        else:
            self.scratch = [cl.Buffer(context, mf.READ_WRITE, self.groups * b) for b in self.scratch_bytes]

    def evaluate(self, local_points, keep_index=False, out=None):
        """``(weights (m, V), winding (m,), index (m, 6 res^2) or None)`` of normalized points;
        the weights written into ``out`` (C-contiguous ``(m, V)`` of the kernel's dtype) when given.
        On CPU devices the kernel writes straight into the weights' host memory."""
        import pyopencl as cl

        count = len(local_points)
        context, queue = self.engine.context, self.engine.queue
        mf = cl.mem_flags
        p4 = np.zeros((count, 4), dtype=self.real)
        p4[:, :3] = local_points
        points_buffer = cl.Buffer(context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=p4)
        weights = np.empty((count, self.n_vertices), dtype=self.real) if out is None else out
        if weights.shape != (count, self.n_vertices) or weights.dtype != self.real or not weights.flags.c_contiguous:
            raise ValueError(f"out must be C-contiguous {np.dtype(self.real)} of shape {(count, self.n_vertices)}")
        winding = np.empty(count, dtype=self.real)
        host_memory = self.cpu and weights.size > 0
        if host_memory:
            weights_buffer = cl.Buffer(context, mf.WRITE_ONLY | mf.USE_HOST_PTR, hostbuf=weights)
        else:
            weights_buffer = cl.Buffer(context, mf.WRITE_ONLY, max(1, weights.nbytes))
        index_size = count * 6 * self.resolution ** 2 if keep_index else 1
        index_buffer = cl.Buffer(context, mf.WRITE_ONLY, 4 * index_size)
        if self.variant == "items":
            winding_buffer = cl.Buffer(context, mf.WRITE_ONLY, max(1, winding.nbytes))
            items = min(self.items, count)
            self.kernel(queue, (items,), (1,), points_buffer, *self.buffers,
                        np.int32(count), np.int32(self.n_vertices), np.int32(self.n_triangles),
                        np.int32(self.padded_triangles), self.real(self.facing),
                        weights_buffer, winding_buffer, index_buffer, np.int32(bool(keep_index)), *self.scratch)
            cl.enqueue_copy(queue, winding, winding_buffer)
        else:
            winding_buffer = cl.Buffer(context, mf.WRITE_ONLY, max(1, winding.nbytes))
            groups = min(self.groups, count)
            self.kernel(queue, (groups * self.group,), (self.group,), points_buffer, *self.buffers,
                        np.int32(count), np.int32(self.n_vertices), np.int32(self.n_triangles),
                        weights_buffer, winding_buffer, index_buffer, np.int32(bool(keep_index)),
                        *self.scratch, cl.LocalMemory(np.dtype(self.real).itemsize * self.group))
            cl.enqueue_copy(queue, winding, winding_buffer)
        if host_memory:
            mapped, _ = cl.enqueue_map_buffer(queue, weights_buffer, cl.map_flags.READ, 0, weights.shape, weights.dtype)
            del mapped  # unmapping makes the kernel's writes visible in host memory
        else:
            cl.enqueue_copy(queue, weights, weights_buffer)
        index = None
        if keep_index:
            index = np.empty(index_size, dtype=np.uint32)
            cl.enqueue_copy(queue, index, index_buffer)
            index = np.where(index == 0xFFFFFFFF, -1, index.astype(np.int64)).reshape(count, -1)
        queue.finish()
        return weights, winding, index


def _check_options(resolution, quadrature, form, outside):
    if isinstance(resolution, bool) or not isinstance(resolution, (int, np.integer)) or not (
            RESOLUTIONS[0] <= resolution <= RESOLUTIONS[1]):
        raise ValueError(f"resolution must be an integer from {RESOLUTIONS[0]} to {RESOLUTIONS[1]} "
                         f"(cube-map pixels per face side), not {resolution!r}")
    if quadrature not in QUADRATURES:
        raise ValueError(f"quadrature must be one of {QUADRATURES}, not {quadrature!r}")
    if form not in FORMS:
        raise ValueError(f"form must be one of {FORMS}, not {form!r}")
    check_outside_policy(outside)


def positive_mean_value_coordinates(points, cage, *, resolution=32, dtype="float32", device=None, progress=True,
                                    outside="error", form="position", quadrature="midpoint"):
    """Positive mean value coordinates of ``points`` inside ``cage`` (Lipman et al. 2007).

    Parameters
    ----------
    points : (n, 3) array_like of float64
        Query points, inside the cage (see ``outside``).
    cage : Cage
    resolution : int
        Cube-map pixels per face side, 8 to 128 (6 resolution^2 pixels per point).
    dtype : {"float32", "float64"}
        Precision on the OpenCL device (``device="numpy"``: the float64 ray-casting twin, slow).
    device : str or pyopencl.Device, optional
        See :mod:`spacedeform.backend.engine`.
    progress : bool
        Show a progress bar (only on a terminal).
    outside : {"error", "fixed", "mvc"}
        Points outside the cage: see :mod:`spacedeform.coordinates.outside`.
    form : {"position", "displacement"}
        How :meth:`Coordinates.deform` uses the weights (see the module's documentation).
    quadrature : {"midpoint", "moment"}
        Per-pixel rule: exact pixel solid angle times the integrand at the pixel centre's hit
        point, or the exact integral of the integrand over the pixel.

    Returns
    -------
    AnchoredCoordinates
        ``weights`` ``(n, V)`` dense, non-negative, rows of interior points sum to one;
        ``inside`` the interior mask; ``parameters`` records resolution, dtype, quadrature, form
        and the outside policy.
    """
    points = as_query_points(points)
    _check_options(resolution, quadrature, form, outside)
    warn_if_self_intersecting(cage, "positive mean value coordinates")
    resolution = int(resolution)
    engine, used_dtype = resolve_precision(device, dtype)
    check_pmvc_memory(len(points), cage, resolution, used_dtype, engine)
    local_points, local_vertices = normalized_cage_frame(cage, points)
    n = len(points)
    if engine == NUMPY:
        inside = inside_cage(points, cage)
        weights = np.zeros((n, len(cage.vertices)))
        rows = np.flatnonzero(inside)
        with progress_bar(n, "positive mean value coordinates", progress) as bar:
            for start in range(0, rows.size, TWIN_POINTS):
                chunk = rows[start:start + TWIN_POINTS]
                weights[chunk] = positive_mean_value_weights_numpy(
                    local_points[chunk], local_vertices, cage.triangles, resolution=resolution,
                    quadrature=quadrature)
                bar.update(chunk.size)
            bar.update(n - rows.size)
    else:
        kernel = PositiveMeanValueKernel(engine, local_vertices, cage.triangles, used_dtype, resolution,
                                          quadrature)
        weights = np.empty((n, len(cage.vertices)), dtype=kernel.real)
        winding = np.empty(n)
        with progress_bar(n, "positive mean value coordinates", progress) as bar:
            for start in range(0, n, kernel.chunk_points):
                stop = min(n, start + kernel.chunk_points)
                _, winding[start:stop], _ = kernel.evaluate(local_points[start:stop], out=weights[start:stop])
                bar.update(stop - start)
        inside = inside_cage(points, cage, winding=winding)
        bad = inside & ~np.all(np.isfinite(weights), axis=1)
        bad |= inside & ~(weights.sum(axis=1) > 0.5)
        if bad.any():  # no visible triangle (a point on the cage): the twin's verdict
            rows = np.flatnonzero(bad)
            weights[rows] = positive_mean_value_weights_numpy(local_points[rows], local_vertices, cage.triangles,
                                                              resolution=resolution, quadrature=quadrature)
    apply_outside_policy(weights, points, cage, inside, outside, "positive mean value", dtype=used_dtype,
                         device=device, progress=progress)
    parameters = {"dtype": used_dtype, "resolution": resolution, "quadrature": quadrature, "form": form,
                  "outside": outside}
    return AnchoredCoordinates(weights, cage, "pmvc", parameters, rest_points=points, inside=inside)


METHOD = Method(
    name="pmvc", title="positive mean value coordinates", reference="Lipman, Kopf, Cohen-Or, Levin, SGP 2007",
    coordinates=positive_mean_value_coordinates, domain="inside", gradients=False, face_weights=False,
    storage="point-major",
    options=(Option("resolution", "cube-map pixels per face side, 8 to 128 (default 32)", flag="--resolution",
                    type=int),
             Option("outside", "points outside the cage: error, fixed or mvc (default error)", flag="--outside",
                    choices=OUTSIDE_POLICIES),
             Option("form", "position: p' = sum w c'; displacement: p' = p + sum w (c' - c) (default position)",
                    flag="--form", choices=FORMS),
             Option("quadrature", "per-pixel rule: midpoint or moment (default midpoint)", flag="--quadrature",
                    choices=QUADRATURES)))
