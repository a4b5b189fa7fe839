"""The grid Laplace solve of harmonic coordinates: multigrid-preconditioned conjugate gradients,
in OpenCL (``kernels/harmonic.cl``) and in its NumPy twin, for many right-hand sides at once.

Implementation notes: ``docs/guide/implementation.md``.
"""
import numpy as np

from ...backend.engine import LANES, NUMPY
from ...backend.kernel_host import item_sizes, lane_padded

#: Label of the nodes solved for in the masks (kernels/harmonic.cl has the same value).
UNKNOWN = 2
#: Fewest cells a coarse level may have along an axis.
COARSEST_CELLS = 4
#: Work-items of the dot-product kernel.
DOT_ITEMS = 4096
#: The one work-group size (along x) of every grid kernel, on a CPU and on a GPU (kernels/harmonic.cl).
GROUP = {"cpu": 16, "gpu": 64}
#: Symmetric red-black sweeps of a V-cycle on each level before the coarse correction, and as many
#: after: 2 took 7 iterations instead of 11 at 64^3 (a batch 0.35 against 0.41-0.45 s).
SWEEPS = 2


def last_batch_lanes(count, lanes):
    """The lanes of a solve of a last batch of ``count`` right-hand sides (``count % lanes`` of a
    cage's vertices, or ``lanes`` when that is 0): the fewest, a power of two from 2, that hold them,
    ``lanes`` where that is no fewer."""
    count = count % lanes or lanes
    return min(lanes, 1 << max(1, int(count - 1).bit_length()))


def multigrid_masks(unknown):
    """Unknown-node masks of every level, finest first: a coarse node is unknown where the fine
    node under it is; coarsening stops when an axis' cell count gets odd or below COARSEST_CELLS."""
    masks = [np.ascontiguousarray(unknown, dtype=bool)]
    while True:
        cells = np.array(masks[-1].shape) - 1
        if np.any(cells % 2) or np.any(cells // 2 < COARSEST_CELLS) or len(masks) >= 8:
            break
        masks.append(np.ascontiguousarray(masks[-1][::2, ::2, ::2]))
    return masks


def coarse_operators(masks, rediscretised=None):
    """(diag, links) of every coarse level: the plain 7-point Laplacian on its unknown nodes, or the
    fine operator's scheme rediscretised on that level (``rediscretised``: one ``(labels, diag, links)``
    per coarse level, :func:`~.boundary.coarse_operator`) at the level's unknowns that it solves for
    too, the plain operator at the others, and a link only where both of its nodes keep it (a
    symmetric operator)."""
    out = []
    for level, mask in enumerate(masks[1:]):
        diag = np.where(mask, 6.0, 0.0)
        links = np.where(mask, 0x3F, 0).astype(np.uint8)
        if rediscretised is not None:
            labels, scheme_diag, scheme_links = rediscretised[level]
            own = mask & (labels == UNKNOWN)
            diag = np.where(own, np.asarray(scheme_diag).reshape(mask.shape), diag)
            links = _symmetric_links(np.where(own, np.asarray(scheme_links).reshape(mask.shape), links), mask)
        out.append((diag.ravel(), links.ravel()))
    return out


def _symmetric_links(links, mask):
    """``links`` (nz, ny, nx) kept where the neighbour is an unknown of ``mask`` that links back (unknowns
    are never on the border, so the wrap of ``np.roll`` reaches no unknown)."""
    out = np.zeros_like(links)
    for axis in range(3):                       # bit 2 * axis + side: axis 0 is x, the last array axis
        for side in (0, 1):
            bit, back = np.uint8(1 << (2 * axis + side)), np.uint8(1 << (2 * axis + 1 - side))
            step = 1 if side else -1
            neighbour_links = np.roll(links, -step, axis=2 - axis)
            neighbour_mask = np.roll(mask, -step, axis=2 - axis)
            keep = ((links & bit) != 0) & neighbour_mask & ((neighbour_links & back) != 0)
            out |= np.where(keep, bit, np.uint8(0))
    return np.where(mask, out, np.uint8(0))


def laplace_system(unknown, diag, links):
    """The grid operator as a SciPy matrix, for direct solves (tests, benchmarks).

    Parameters
    ----------
    unknown : (nz, ny, nx) bool ndarray
        Nodes solved for (never on the border).
    diag : (nodes,) ndarray
        Diagonal at the unknowns (sum of the coupling weights of the boundary scheme).
    links : (nodes,) uint8 ndarray
        Bit ``2 * axis + (0: -, 1: +)`` set where an unknown is coupled (weight 1) to the
        unknown neighbour in that direction.

    Returns
    -------
    A : (u, u) sparse CSR matrix
        ``diag`` on the diagonal, -1 per linked unknown neighbour, in C order of the nodes
        (symmetric: links are symmetric).
    index : (u,) ndarray of int64
        Flat node index of each unknown; the right-hand sides are ``rhs[index]``.
    """
    from scipy import sparse

    shape = unknown.shape
    index = np.flatnonzero(unknown)
    position = np.full(unknown.size, -1, dtype=np.int64)
    position[index] = np.arange(len(index))
    strides = [1, shape[2], shape[1] * shape[2]]
    rows, cols = [np.arange(len(index))], [np.arange(len(index))]
    data = [np.asarray(diag, dtype=np.float64)[index]]
    own = np.asarray(links)[index]
    for direction in range(6):
        axis, sign = divmod(direction, 2)
        neighbour = index + (1 if sign else -1) * strides[axis]
        linked = (own >> direction) & 1 == 1
        rows.append(np.flatnonzero(linked))
        cols.append(position[neighbour[linked]])
        data.append(np.full(int(linked.sum()), -1.0))
    A = sparse.csr_matrix((np.concatenate(data), (np.concatenate(rows), np.concatenate(cols))),
                          shape=(len(index), len(index)))
    return A, index


class _NumpyBackend:
    """Float64 NumPy twin of the kernels; vectors are (nz, ny, nx, lanes) arrays."""

    def __init__(self, masks, operators, lanes, real):
        self.masks = masks
        self.lanes = lanes
        self.real = real
        self.colours = []
        self.diag, self.couplings, self.weight = [], [], None
        for mask, (diag, links) in zip(masks, operators):
            k, j, i = np.indices(mask.shape)
            parity = (i + j + k) % 2
            self.colours.append([mask & (parity == c) for c in (0, 1)])
            links = np.asarray(links).reshape(mask.shape)
            self.couplings.append([((links >> d) & 1).astype(real)[..., None] for d in range(6)])
            d = np.asarray(diag, dtype=real).reshape(mask.shape)[..., None]
            self.diag.append(np.where(d > 0, d, 1))
        d0 = np.asarray(operators[0][0], dtype=np.float64).reshape(masks[0].shape)
        self.weight = np.where(d0 > 0, 1 / np.where(d0 > 0, d0, 1), 0)[masks[0]][:, None] ** 2

    def vector(self, level):
        return np.zeros(self.masks[level].shape + (self.lanes,), dtype=self.real)

    def write_entries(self, vector, nodes, lanes, values):
        vector[...] = 0
        vector.reshape(-1, self.lanes)[nodes, lanes] = values

    def read(self, vector, nodes=None):
        values = vector.reshape(-1, self.lanes)
        return values.copy() if nodes is None else values[nodes]

    def zero(self, vector):
        vector[...] = 0

    def copy(self, source, target):
        target[...] = source

    def _neighbour_sum(self, level, u):
        c = self.couplings[level]
        s = np.zeros_like(u)
        inner = (slice(1, -1),) * 3
        shifted = [u[1:-1, 1:-1, :-2], u[1:-1, 1:-1, 2:], u[1:-1, :-2, 1:-1], u[1:-1, 2:, 1:-1],
                   u[:-2, 1:-1, 1:-1], u[2:, 1:-1, 1:-1]]
        for d in range(6):
            s[inner] += c[d][inner] * shifted[d]
        return s

    def laplacian(self, level, p, q):
        mask = self.masks[level]
        q[mask] = (self.diag[level] * p - self._neighbour_sum(level, p))[mask]

    def residual(self, level, u, f, r):
        mask = self.masks[level]
        r[mask] = (f + self._neighbour_sum(level, u) - self.diag[level] * u)[mask]

    def smooth(self, level, u, f, colour):
        where = self.colours[level][colour]
        u[where] = ((f + self._neighbour_sum(level, u)) / self.diag[level])[where]

    def smooth_from_zero(self, level, u, f):
        self.zero(u)
        self.smooth(level, u, f, 0)

    def restrict(self, level, r, fc):
        a = r
        for axis in range(3):
            a = np.moveaxis(a, axis, 0)
            a = np.concatenate([a[:1] * 0, a[1:-2:2] + 2 * a[2:-1:2] + a[3::2], a[:1] * 0])
            a = np.moveaxis(a, 0, axis)
        mask = self.masks[level + 1]
        fc[mask] = (a / 16)[mask]

    def prolong_add(self, level, ec, u):
        a = ec
        for axis in range(3):
            a = np.moveaxis(a, axis, 0)
            fine = np.empty((2 * len(a) - 1,) + a.shape[1:], dtype=a.dtype)
            fine[0::2] = a
            fine[1::2] = 0.5 * (a[:-1] + a[1:])
            a = np.moveaxis(fine, 0, axis)
        mask = self.masks[level - 1]
        u[mask] += a[mask]

    def update_solution(self, x, r, p, q, alpha):
        mask = self.masks[0]
        x[mask] += alpha * p[mask]
        r[mask] -= alpha * q[mask]

    def update_direction(self, p, z, beta):
        mask = self.masks[0]
        p[mask] = z[mask] + beta * p[mask]

    def dot_pair(self, a, b, c):
        """a.b and the diagonally scaled a.c, sum a c / diag^2, per lane."""
        mask = self.masks[0]
        am = a[mask].astype(np.float64)
        return np.einsum("nl,nl->l", am, b[mask]), np.einsum("nl,nl->l", am * self.weight, c[mask])

    def laplacian_dot(self, p, q):
        """q = A p on the finest level, and p . q per lane."""
        self.laplacian(0, p, q)
        return self.dot_pair(p, q, q)[0]

    def smooth_dot(self, u, f, colour):
        """A half sweep on the finest level, then f . u and sum f^2 / diag^2 per lane."""
        self.smooth(0, u, f, colour)
        return self.dot_pair(f, u, f)


class _OpenCLBackend:
    """The kernels of ``harmonic.cl`` on one device; vectors are device buffers."""

    def __init__(self, engine, masks, operators, dtype, lanes):
        import pyopencl as cl

        self.cl = cl
        self.engine = engine
        self.masks = masks
        self.lanes = lanes
        self.real = np.dtype(dtype).type
        self.program = engine.program("harmonic", dtype, lanes=lanes)
        self.kernels = {name: cl.Kernel(self.program, name) for name in (
            "laplacian", "residual", "smooth", "smooth_from_zero", "restrict_residual", "prolong_add",
            "update_solution", "update_direction", "dot_pair", "gather_nodes", "scatter_entries",
            "laplacian_dot", "smooth_dot")}
        mf = cl.mem_flags
        self.mask_buffers = [cl.Buffer(engine.context, mf.READ_ONLY | mf.COPY_HOST_PTR,
                                       hostbuf=np.where(m, UNKNOWN, 0).astype(np.uint8)) for m in masks]
        self.real = np.dtype(dtype).type
        self.diag_buffers = [cl.Buffer(engine.context, mf.READ_ONLY | mf.COPY_HOST_PTR,
                                       hostbuf=np.where(np.asarray(d) > 0, d, 1).astype(self.real))
                             for d, _ in operators]
        self.link_buffers = [cl.Buffer(engine.context, mf.READ_ONLY | mf.COPY_HOST_PTR,
                                       hostbuf=np.ascontiguousarray(l, dtype=np.uint8)) for _, l in operators]
        self.dims = [tuple(np.int32(n) for n in m.shape[::-1]) for m in masks]  # nx, ny, nz
        self.group = GROUP["gpu" if engine.device.type & cl.device_type.GPU else "cpu"]
        self.itemsize = np.dtype(self.real).itemsize
        n = masks[0].size
        self.dot_items = int(min(DOT_ITEMS, lane_padded(n, self.group)))
        self.partial = cl.Buffer(engine.context, mf.READ_WRITE, 2 * self.dot_items * self.lanes * self.itemsize)
        _, ny, nz = (int(d) for d in self.dims[0])
        self.rows = ny * nz                     # the fused products' work-items: one per grid row
        self.row_sizes = ((lane_padded(ny, self.group), nz), (self.group, 1))
        self.row_partial = cl.Buffer(engine.context, mf.READ_WRITE, 2 * self.rows * self.lanes * self.itemsize)
        self.scalar = [cl.Buffer(engine.context, mf.READ_ONLY, self.lanes * self.itemsize) for _ in range(2)]

    @property
    def queue(self):
        return self.engine.queue

    def vector(self, level):
        buffer = self.cl.Buffer(self.engine.context, self.cl.mem_flags.READ_WRITE,
                                self.masks[level].size * self.lanes * self.itemsize)
        self.zero(buffer)
        return buffer

    def write_entries(self, vector, nodes, lanes, values):
        self.zero(vector)
        if len(values):
            mf = self.cl.mem_flags
            entries = [self.cl.Buffer(self.engine.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=a)
                       for a in (nodes.astype(np.int32), lanes.astype(np.int32), values.astype(self.real))]
            self.kernels["scatter_entries"](self.queue, *self._items(len(values)), vector, *entries,
                                            np.int32(len(values)))

    def read(self, vector, nodes=None):
        if nodes is None:
            out = np.empty((self.masks[0].size, self.lanes), dtype=self.real)
            self.cl.enqueue_copy(self.queue, out, vector)
            return out
        out = np.empty((len(nodes), self.lanes), dtype=self.real)
        if len(nodes):
            mf = self.cl.mem_flags
            listed = self.cl.Buffer(self.engine.context, mf.READ_ONLY | mf.COPY_HOST_PTR,
                                    hostbuf=np.ascontiguousarray(nodes, dtype=np.int32))
            packed = self.cl.Buffer(self.engine.context, mf.WRITE_ONLY, out.nbytes)
            self.kernels["gather_nodes"](self.queue, *self._items(len(nodes)), vector, listed, packed,
                                         np.int32(len(nodes)))
            self.cl.enqueue_copy(self.queue, out, packed)
        return out

    def zero(self, vector):
        self.cl.enqueue_fill_buffer(self.queue, vector, self.real(0), 0, vector.size)

    def copy(self, source, target):
        self.cl.enqueue_copy(self.queue, target, source)

    def _grid(self, level, half_x=False):
        """The global and local sizes of a kernel over a level's nodes (half the x's: one colour)."""
        nx, ny, nz = (int(d) for d in self.dims[level])
        x = (nx + 1) // 2 if half_x else nx
        return (lane_padded(x, self.group), ny, nz), (self.group, 1, 1)

    def _items(self, count):
        return item_sizes(count, self.group)

    def _operator(self, level):
        return self.mask_buffers[level], self.diag_buffers[level], self.link_buffers[level]

    def laplacian(self, level, p, q):
        self.kernels["laplacian"](self.queue, *self._grid(level), p, q, *self._operator(level),
                                  *self.dims[level])

    def residual(self, level, u, f, r):
        self.kernels["residual"](self.queue, *self._grid(level), u, f, r, *self._operator(level),
                                 *self.dims[level])

    def smooth(self, level, u, f, colour):
        self.kernels["smooth"](self.queue, *self._grid(level, half_x=True), u, f,
                               *self._operator(level), *self.dims[level], np.int32(colour))

    def smooth_from_zero(self, level, u, f):
        self.kernels["smooth_from_zero"](self.queue, *self._grid(level), u, f, self.mask_buffers[level],
                                         self.diag_buffers[level], *self.dims[level], np.int32(0))

    def restrict(self, level, r, fc):
        self.kernels["restrict_residual"](self.queue, *self._grid(level + 1), r, fc,
                                          self.mask_buffers[level + 1], *self.dims[level],
                                          *self.dims[level + 1])

    def prolong_add(self, level, ec, u):
        self.kernels["prolong_add"](self.queue, *self._grid(level - 1), ec, u,
                                    self.mask_buffers[level - 1], *self.dims[level - 1], *self.dims[level])

    def _set_scalar(self, k, values):
        self.cl.enqueue_copy(self.queue, self.scalar[k], np.ascontiguousarray(values, dtype=self.real))
        return self.scalar[k]

    def update_solution(self, x, r, p, q, alpha):
        self.kernels["update_solution"](self.queue, *self._items(self.masks[0].size), x, r, p, q,
                                        self._set_scalar(0, alpha), self.mask_buffers[0], np.int32(self.masks[0].size))

    def update_direction(self, p, z, beta):
        self.kernels["update_direction"](self.queue, *self._items(self.masks[0].size), p, z,
                                         self._set_scalar(1, beta), self.mask_buffers[0],
                                         np.int32(self.masks[0].size))

    def laplacian_dot(self, p, q):
        self.kernels["laplacian_dot"](self.queue, *self.row_sizes, p, q, *self._operator(0), *self.dims[0],
                                      self.row_partial)
        return self._row_sums(1)[0]

    def smooth_dot(self, u, f, colour):
        self.kernels["smooth_dot"](self.queue, *self.row_sizes, u, f, *self._operator(0), *self.dims[0],
                                   np.int32(colour), self.row_partial)
        return tuple(self._row_sums(2))

    def _row_sums(self, count):
        partial = np.empty((self.rows, count, self.lanes), dtype=self.real)
        self.cl.enqueue_copy(self.queue, partial, self.row_partial)
        return partial.astype(np.float64).sum(axis=0)

    def dot_pair(self, a, b, c):
        self.kernels["dot_pair"](self.queue, (self.dot_items,), (self.group,), a, b, c, self.partial,
                                 self.mask_buffers[0], self.diag_buffers[0], np.int32(self.masks[0].size))
        partial = np.empty((self.dot_items, 2, self.lanes), dtype=self.real)
        self.cl.enqueue_copy(self.queue, partial, self.partial)
        sums = partial.astype(np.float64).sum(axis=0)
        return sums[0], sums[1]


class LaplaceSolver:
    """Multigrid-preconditioned conjugate gradients for LANES right-hand sides at a time.

    Parameters
    ----------
    unknown : (nz, ny, nx) bool ndarray
        Nodes solved for; none on the grid's border. Cell counts ``shape - 1`` divisible by a
        power of two give the multigrid its levels.
    diag, links : (nodes,) ndarrays
        The fine operator (see :func:`laplace_system`): ``(A u)_i = diag_i u_i - sum of the
        linked neighbours``. Coarse levels use the plain 7-point Laplacian on their unknowns.
    engine : Engine or "numpy"
    dtype : {"float32", "float64"}
        Device precision (the NumPy twin computes in float64).
    tolerance : float
        Relative residual at which every lane stops.
    max_iterations : int
    lanes : int, optional
        Right-hand sides a solve takes (a power of two up to 16); default :data:`LANES` of the
        precision (8 in the NumPy twin).
    coarse : list, optional
        The operator rediscretised on each coarse level, as :func:`coarse_operators` takes it;
        default the plain 7-point Laplacian there.
    """

    def __init__(self, unknown, diag, links, engine, dtype, *, tolerance=1e-6, max_iterations=200, lanes=None,
                 coarse=None):
        self.system = (unknown, diag, links, engine, dtype)
        self.coarse_schemes = coarse
        self.masks = multigrid_masks(unknown)
        self.tolerance = float(tolerance)
        self.max_iterations = int(max_iterations)
        diag = np.where(np.asarray(unknown).ravel(), np.asarray(diag, dtype=np.float64).ravel(), 0.0)
        links = np.where(np.asarray(unknown).ravel(), np.asarray(links, dtype=np.uint8).ravel(), 0).astype(np.uint8)
        operators = [(diag, links)] + coarse_operators(self.masks, coarse)
        if engine == NUMPY:
            self.backend = _NumpyBackend(self.masks, operators, lanes or LANES["float64"], np.float64)
        else:
            self.backend = _OpenCLBackend(engine, self.masks, operators, dtype, lanes or LANES[dtype])
        self.lanes = self.backend.lanes
        self.levels = len(self.masks)
        b = self.backend
        self.x, self.r, self.p, self.q, self.z, self.f = (b.vector(0) for _ in range(6))
        # per coarse level: correction u, right-hand side f, residual scratch
        self.coarse = [(b.vector(level), b.vector(level), b.vector(level)) for level in range(1, self.levels)]
        last = np.array(self.masks[-1].shape) - 1
        #: symmetric red-black sweeps on the coarsest level (enough for its size)
        self.coarsest_sweeps = int(2 * last.max())

    def narrowed(self, count):
        """A solver of the same system for a last batch of ``count`` right-hand sides, in
        :func:`last_batch_lanes` lanes (this one where that is no fewer). A solve costs about its
        lanes' bytes per node: a 162-vertex cage's last two vertices in 2 float32 lanes rather than
        16 took 99 against 315 ms at resolution 64."""
        lanes = last_batch_lanes(count, self.lanes)
        if lanes == self.lanes:
            return self
        return LaplaceSolver(*self.system, tolerance=self.tolerance, max_iterations=self.max_iterations, lanes=lanes,
                             coarse=self.coarse_schemes)

    @property
    def level_shapes(self):
        return [m.shape for m in self.masks]

    def _vcycle(self, level, u, f, scratch):
        """u = (approximate inverse of A) f, from u = 0; symmetric in f. On the finest level its
        last half sweep also sums ``(f . u, f . f / diag^2)`` per lane, which it returns."""
        b = self.backend
        b.smooth_from_zero(level, u, f)          # red, then black: the first sweep
        if level == self.levels - 1:
            for _ in range(self.coarsest_sweeps):
                b.smooth(level, u, f, 1)
                b.smooth(level, u, f, 0)
            return
        b.smooth(level, u, f, 1)
        for _ in range(SWEEPS - 1):
            b.smooth(level, u, f, 0)
            b.smooth(level, u, f, 1)
        b.residual(level, u, f, scratch)
        uc, fc, sc = self.coarse[level]
        b.restrict(level, scratch, fc)
        self._vcycle(level + 1, uc, fc, sc)
        b.prolong_add(level + 1, uc, u)
        for _ in range(SWEEPS - 1):              # black, then red: the adjoint of the sweeps before
            b.smooth(level, u, f, 1)
            b.smooth(level, u, f, 0)
        b.smooth(level, u, f, 1)
        if level == 0:
            return b.smooth_dot(u, f, 0)
        b.smooth(level, u, f, 0)

    def solve(self, rhs, nodes=None):
        """Solve ``A x = rhs`` for one batch.

        Parameters
        ----------
        rhs : (nodes, k) SciPy sparse matrix, k <= lanes
            Right-hand sides at the unknown nodes (ignored elsewhere), nodes in C order; lanes
            beyond k solve for zero. Only its entries are sent: a dense batch cost four passes
            over (nodes, lanes) on the host (164 MB at 128^3).
        nodes : (m,) ndarray of int, optional
            Return the solution at these nodes only (gathered on the device: the points'
            interpolation reads about a sixth of a 64^3 grid).

        Returns
        -------
        values : (nodes, lanes) or (m, lanes) ndarray
            The solution at the unknown nodes, zero elsewhere (at ``nodes`` where given).
        iterations : int
        residual : (lanes,) ndarray of float64
            Final relative residual per lane, ``||D^-1 (b - A x)|| / ||D^-1 b||`` (D: the
            diagonal), recomputed from the solution (0 where b = 0).
        """
        b = self.backend
        x, r, p, q, z, f = self.x, self.r, self.p, self.q, self.z, self.f
        # only x needs zeroing: f, r, p and z are written whole before they are read, and the kernels
        # write nothing at the nodes that are not unknowns, which stay zero in every vector (q too)
        b.zero(x)
        entries = rhs.tocoo()
        at_unknown = self.masks[0].ravel()[entries.row]
        b.write_entries(f, entries.row[at_unknown], entries.col[at_unknown], entries.data[at_unknown])
        b.copy(f, r)                                  # r = b - A x0, x0 = 0
        rz, rr = self._vcycle(0, z, r, q)
        norm_b = np.sqrt(rr)
        target = self.tolerance * norm_b
        b.copy(z, p)
        iterations = 0
        while np.any(np.sqrt(rr) > target) and iterations < self.max_iterations:
            pq = b.laplacian_dot(p, q)
            alpha = np.divide(rz, pq, out=np.zeros_like(rz), where=pq > 0)
            b.update_solution(x, r, p, q, alpha)
            rz_new, rr = self._vcycle(0, z, r, q)
            beta = np.divide(rz_new, rz, out=np.zeros_like(rz), where=rz > 0)
            rz = rz_new
            b.update_direction(p, z, beta)
            iterations += 1
        b.residual(0, x, f, r)
        _, rr = b.dot_pair(r, r, r)
        residual = np.divide(np.sqrt(rr), norm_b, out=np.zeros_like(norm_b), where=norm_b > 0)
        return b.read(x, nodes), iterations, residual
