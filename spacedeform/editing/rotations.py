"""The local step of ARAP: the rotation closest to each covariance ``S = sum_j w_j e'_j e_j^T``.

Implementation notes: ``docs/guide/implementation.md``.
"""
import numpy as np
from scipy import sparse

from ..backend.engine import NUMPY, resolve_device
from ..backend.kernel_host import KernelHost, item_sizes, lane_padded

#: The most Newton steps of the kernel's eigenvalue (it stops at rounding: 1 for a scaled rotation,
#: 7-8 for ARAP's covariances on a surface, near rank 2, about 5-10 for a random covariance).
NEWTON_STEPS = 50
#: Work-items a work-group in :class:`LocalGlobalKernel` (global sizes padded to it): left to PoCL,
#: sizes like 40,962 got groups of their small divisors and the kernels took 1.5-2x as long.
GROUP = 32


def best_rotations(covariances):
    """``(n, 3, 3)`` rotations maximising ``trace(R^T S)`` for each covariance ``S`` ``(n, 3, 3)``
    (the NumPy float64 twin)."""
    u, _, vt = np.linalg.svd(covariances)
    d = np.sign(np.linalg.det(u @ vt))
    d[d == 0] = 1.0
    u[:, :, 2] *= d[:, None]          # the smallest singular value's column (numpy sorts them down)
    return u @ vt


class RotationKernel(KernelHost):
    """The local step on an OpenCL device: ``kernel(covariances)`` gives the rotations ``(n, 3, 3)``
    float64 (computed in the kernel's ``dtype``, ``lanes`` rotations a work-item)."""

    def __init__(self, engine, dtype="float64"):
        import pyopencl as cl

        super().__init__(engine, dtype)
        self.kernel = cl.Kernel(engine.program("rotations", self.dtype, NEWTON_STEPS=NEWTON_STEPS), "best_rotations")
        self.chunk = engine.chunk_points(2 * 9 * np.dtype(self.real).itemsize, self.dtype)

    def __call__(self, covariances):
        import pyopencl as cl

        flat = np.ascontiguousarray(np.asarray(covariances).reshape(-1, 9), dtype=self.real)
        out = np.empty_like(flat)
        context, queue = self.engine.context, self.engine.queue
        # on a CPU device the kernel reads and writes the host arrays themselves (no copies)
        host = bool(self.engine.device.type & cl.device_type.CPU)
        for start in range(0, len(flat), self.chunk):
            part, into = flat[start:start + self.chunk], out[start:start + self.chunk]
            if host:
                source = cl.Buffer(context, cl.mem_flags.READ_ONLY | cl.mem_flags.USE_HOST_PTR, hostbuf=part)
                target = cl.Buffer(context, cl.mem_flags.WRITE_ONLY | cl.mem_flags.USE_HOST_PTR, hostbuf=into)
            else:
                source = cl.Buffer(context, cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR, hostbuf=part)
                target = cl.Buffer(context, cl.mem_flags.WRITE_ONLY, part.nbytes)
            self.kernel(queue, *item_sizes(-(-len(part) // self.lanes)), source, target, np.int32(len(part)))
            if host:
                mapped, _ = cl.enqueue_map_buffer(queue, target, cl.map_flags.READ, 0, into.shape, into.dtype)
                del mapped      # unmapping makes the kernel's writes visible in the host array
            else:
                cl.enqueue_copy(queue, into, target)
        queue.finish()
        return out.reshape(-1, 3, 3).astype(np.float64, copy=False)


class LocalGlobalKernel(KernelHost):
    """ARAP's local step with the products around it on an OpenCL device, in float64:
    ``kernel(positions)`` gives the global step's right-hand side ``(V, 3)``, the stretch
    ``sum w |p_a - p_b|^2`` for ``positions`` ``(V, 3)`` and the smooth-rotation term. Per
    rotation it sums its terms' covariance, takes the closest rotation (:class:`RotationKernel`'s
    code, ``lanes`` rotations a work-item) and keeps it on the device; per vertex it sums the
    right-hand side from them, so the host sees neither the covariances nor the rotations. Both
    run in the reverse Cuthill-McKee order of the vertices (SciPy's; rotations by their first
    vertex in it), so that neighbouring work-items read neighbouring memory: on the shared bunny,
    whose file order is scattered, the step takes 40-50 % less time than in the file's order.

    With a ``coupling`` (Levi & Gotsman's smooth-rotation term) the rotations stay on the device
    across calls and the local step goes one colour class after another (its terms and coupling
    rows stored class after class, the rotations in the vertices' order), each rotation the closest
    to its covariance plus the pull ``2 sum_j c_ij R_j`` of its coupled rotations, written in place,
    with its share of the term ``sum c_ij |R_i - R_j|^2`` (its pairs with the classes before). The
    NumPy twin is :meth:`RigidityEnergy.step <spacedeform.editing.arap.RigidityEnergy.step>` with
    :func:`best_rotations`.

    Parameters
    ----------
    engine
        A device with float64.
    owner : (T,) int
        The rotation of each term.
    ends : (T, 2) int
        Each term's edge ``(a, b)``.
    rest_edges : (T, 3) float64
        Each term's ``rest_a - rest_b``.
    weights : (T,) float64
        Each term's weight ``w``.
    edges_to_rotations : (V, 3 R) scipy.sparse.csr_matrix
        The right-hand side's matrix (rows sorted), as :class:`~spacedeform.editing.arap.RigidityEnergy` builds it.
    coupling : (R, R) scipy.sparse.csr_matrix, optional
        The smooth-rotation term's weights ``c_ij`` (symmetric, no diagonal).
    colour : (R,) int, optional
        With ``coupling``: each rotation's colour class (no two coupled rotations in one), the
        classes updated in increasing colour.
    """

    def __init__(self, engine, owner, ends, rest_edges, weights, edges_to_rotations, coupling=None, colour=None):
        import pyopencl as cl

        super().__init__(engine, "float64")
        program = engine.program("rotations", self.dtype, NEWTON_STEPS=NEWTON_STEPS)
        self.local_step, self.rhs_step = cl.Kernel(program, "arap_local_step"), cl.Kernel(program, "arap_rhs")
        self.smooth_step, self.fill_step = (cl.Kernel(program, "arap_smooth_local_step"),
                                            cl.Kernel(program, "fill_rotations"))
        self.group = min([GROUP] + [kernel.get_work_group_info(cl.kernel_work_group_info.WORK_GROUP_SIZE,
                                                               engine.device)
                                    for kernel in (self.local_step, self.rhs_step, self.smooth_step,
                                                   self.fill_step)])
        self.n_vertices, width = edges_to_rotations.shape
        self.n_rotations = width // 3
        # the vertices in reverse Cuthill-McKee order (order[i]: the vertex in place i), the
        # rotations by the place of one of their terms' vertices; the local step sweeps them in
        # that order, or with a coupling class after class (members[i]: the rotation in sweep
        # place i), and its terms and coupling rows are stored in the sweep's order, read straight
        # through
        graph = sparse.coo_matrix((np.ones(len(ends)), (ends[:, 0], ends[:, 1])),
                                  shape=(self.n_vertices, self.n_vertices)).tocsr()
        from scipy.sparse.csgraph import reverse_cuthill_mckee  # 0.08 s: not imported with spacedeform

        self.order = reverse_cuthill_mckee(graph + graph.T, symmetric_mode=True).astype(np.int64)
        place = np.empty_like(self.order)
        place[self.order] = np.arange(self.n_vertices)
        anchor = np.full(self.n_rotations, self.n_vertices)
        anchor[owner] = place[ends[:, 0]]
        rotation_order = np.argsort(anchor, kind="stable")
        self.rotation_place = np.empty(self.n_rotations, dtype=np.int64)
        self.rotation_place[rotation_order] = np.arange(self.n_rotations)
        rotation_place = self.rotation_place
        colour = np.zeros(self.n_rotations, dtype=np.int64) if coupling is None else np.asarray(colour)[rotation_order]
        members = np.argsort(colour, kind="stable")
        sweep_place = np.empty_like(members)
        sweep_place[members] = np.arange(self.n_rotations)
        owner, ends = sweep_place[rotation_place[owner]], place[ends]
        # the terms of one rotation on one edge (a spoke in two triangles) as one, summing their
        # weights, each edge from its lower end (w e (p_a - p_b)^T is the same from either end):
        # half the terms of "spokes" to read
        flip = ends[:, 0] > ends[:, 1]
        ends = np.where(flip[:, None], ends[:, ::-1], ends)
        rest_edges = np.where(flip[:, None], -rest_edges, rest_edges)
        order = np.lexsort((ends[:, 1], owner * self.n_vertices + ends[:, 0]))
        key = np.column_stack([owner, ends])[order]
        first = np.flatnonzero(np.concatenate([[True], (key[1:] != key[:-1]).any(axis=1)]))
        merged = np.add.reduceat(weights[order], first)
        rest = np.column_stack([merged[:, None] * rest_edges[order[first]], merged])
        term_start = np.searchsorted(key[first, 0], np.arange(self.n_rotations + 1)).astype(np.int32)
        # the right-hand side's matrix by blocks: (place, rotation) and the three coefficients
        rows = place[np.repeat(np.arange(self.n_vertices), np.diff(edges_to_rotations.indptr))]
        columns = rotation_place[edges_to_rotations.indices // 3]
        block, index = np.unique(rows * self.n_rotations + columns, return_inverse=True)
        coefficients = np.zeros((len(block), 4))
        coefficients[index, edges_to_rotations.indices % 3] = edges_to_rotations.data
        row_start = np.searchsorted(block // self.n_rotations, np.arange(self.n_vertices + 1)).astype(np.int32)
        self.buffers = [self.constant(term_start), self.constant(key[first, 1:], np.int32), self.constant(rest),
                        self.constant(row_start), self.constant(block % self.n_rotations, np.int32),
                        self.constant(coefficients), self.constant(self.order, np.int32)]
        flags = cl.mem_flags.READ_WRITE
        self.positions = cl.Buffer(engine.context, flags, 24 * self.n_vertices)
        self.rotations = cl.Buffer(engine.context, flags, 72 * max(1, self.n_rotations))
        self.stretch = cl.Buffer(engine.context, flags, 8 * max(1, self.n_rotations))
        self.rhs = cl.Buffer(engine.context, flags, 24 * self.n_vertices)
        self.coupling = None
        if coupling is not None:
            # the coupling's rows in the sweep's order, its columns the rotations' places, each
            # row's pairs with the classes before its own first (up to earlier_end); each class's
            # range of the sweep
            ordered = sparse.csr_matrix(coupling)[rotation_order][:, rotation_order][members].tocoo()
            earlier = colour[ordered.col] < colour[members[ordered.row]]
            by_row = np.lexsort((ordered.col, ~earlier, ordered.row))
            row_start = np.concatenate([[0], np.cumsum(np.bincount(ordered.row, minlength=self.n_rotations))])
            earlier_end = row_start[:-1] + np.bincount(ordered.row[earlier], minlength=self.n_rotations)
            self.class_start = np.searchsorted(colour[members], np.arange(colour.max() + 2)).tolist()
            # (one more entry at the end, unread: no empty buffer where nothing is coupled)
            self.coupling = [self.constant(row_start, np.int32), self.constant(earlier_end, np.int32),
                             self.constant(np.append(ordered.col[by_row], 0), np.int32),
                             self.constant(np.append(ordered.data[by_row], 0.0)), self.constant(members, np.int32)]
            self.roughness = cl.Buffer(engine.context, flags, 8 * max(1, self.n_rotations))
            self.fill_rotations(np.eye(3))

    def read_rotations(self):
        """``(R, 3, 3)`` float64: the rotations on the device (as the local step leaves them, the
        transposes ``R_r^T``), in the caller's order."""
        import pyopencl as cl

        rotations = np.empty((self.n_rotations, 3, 3))
        cl.enqueue_copy(self.engine.queue, rotations, self.rotations)
        return np.take(rotations, self.rotation_place, axis=0)

    def write_rotations(self, rotations):
        """Put ``rotations`` ``(R, 3, 3)`` (in the caller's order) on the device, where the
        smooth-rotation local step starts from them."""
        import pyopencl as cl

        ordered = np.empty((self.n_rotations, 3, 3))
        ordered[self.rotation_place] = rotations
        cl.enqueue_copy(self.engine.queue, self.rotations, ordered)
        self.engine.queue.finish()

    def fill_rotations(self, rotation):
        """Set every rotation on the device to ``rotation`` ``(3, 3)`` (a kernel: writing them from
        the host took 5 ms a pose on the armadillo)."""
        import pyopencl as cl

        rotation = np.ascontiguousarray(rotation, dtype=np.float64)
        source = cl.Buffer(self.engine.context, cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR, hostbuf=rotation)
        self.launch(self.fill_step, self.n_rotations, source, self.rotations, np.int32(self.n_rotations))
        self.engine.queue.finish()

    def launch(self, kernel, items, *args):
        """Run ``kernel`` on ``items`` work-items (padded to whole groups of :attr:`group`: the
        kernels leave the padding alone)."""
        kernel(self.engine.queue, (lane_padded(items, self.group),), (self.group,), *args)

    def __call__(self, positions):
        """``(rhs, stretch, roughness)``: the right-hand side ``(V, 3)`` float64 of the new
        rotations, the stretch (float) for ``positions`` ``(V, 3)`` and the smooth-rotation term of
        the new rotations (0.0 without a coupling)."""
        import pyopencl as cl

        queue = self.engine.queue
        term_start, ends, rest, row_start, block_rotation, coefficients, vertex = self.buffers
        # one wait a call: the copies do not block, and the host arrays live until queue.finish()
        ordered = np.take(np.asarray(positions, dtype=np.float64), self.order, axis=0)
        cl.enqueue_copy(queue, self.positions, ordered, is_blocking=False)
        if self.coupling is not None:
            for begin, end in zip(self.class_start[:-1], self.class_start[1:]):
                if end > begin:
                    self.launch(self.smooth_step, -(-(end - begin) // self.lanes), term_start, ends, rest,
                                self.positions, *self.coupling, self.rotations, self.stretch, self.roughness,
                                np.int32(begin), np.int32(end))
        else:
            self.launch(self.local_step, -(-self.n_rotations // self.lanes), term_start, ends, rest, self.positions,
                        self.rotations, self.stretch, np.int32(self.n_rotations))
        self.launch(self.rhs_step, self.n_vertices, row_start, block_rotation, coefficients, vertex,
                    self.rotations, self.rhs, np.int32(self.n_vertices))
        stretch, rhs, per_rotation = np.empty(self.n_rotations), np.empty((self.n_vertices, 3)), None
        cl.enqueue_copy(queue, rhs, self.rhs, is_blocking=False)
        if self.coupling is not None:
            per_rotation = np.empty(self.n_rotations)
            cl.enqueue_copy(queue, per_rotation, self.roughness, is_blocking=False)
        cl.enqueue_copy(queue, stretch, self.stretch, is_blocking=False)
        queue.finish()
        return rhs, float(stretch.sum()), 0.0 if per_rotation is None else float(per_rotation.sum())


def rotation_solver(device=None, dtype="float64"):
    """The local step for ``device`` (as the coordinates take it): :func:`best_rotations` for
    ``"numpy"``, else a :class:`RotationKernel` in ``dtype``."""
    engine = resolve_device(device)
    return best_rotations if engine == NUMPY else RotationKernel(engine, dtype)
