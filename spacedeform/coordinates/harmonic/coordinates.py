"""Harmonic coordinates (Joshi, Meyer, DeRose, Green, Sanocki, "Harmonic coordinates for character
articulation", SIGGRAPH 2007): a Laplace solve on a voxel grid, in OpenCL, with sparse weights.

Implementation notes: ``docs/guide/implementation.md``.
"""
import time

import numpy as np
from scipy import sparse

from ...backend.engine import NUMPY, resolve_precision
from ...backend.kernel_host import item_sizes
from ...backend.memory import shares_host_memory
from ...backend.progress import progress_bar
from ...mesh.cage import warn_if_self_intersecting
from ...mesh.queries import normalized_cage_frame
from ..base import Coordinates, as_query_points
from ..footprint import check_harmonic_memory
from ..mvc import mean_value_coordinates, mean_value_weights_numpy
from ..method import Method, Option
from ..outside import OUTSIDE_POLICIES, check_outside_policy, outside_message
from .boundary import boundary_scheme, coarse_operator
from .grid import Grid, classify_cells, interpolation_matrices, locate, points_inside
from .laplace import UNKNOWN, LaplaceSolver, multigrid_masks

#: Every kept weight's gradient may move by (|w| + CORRECTION_FLOOR) times the correction's factor.
CORRECTION_FLOOR = 1e-3
#: Newton iterations of the positive row correction at most.
CORRECTION_ITERATIONS = 60
#: The row correction stops when the point is reproduced to this (cage sizes).
CORRECTION_TOLERANCE = 1e-13
#: Halvings of the correction's line search at most.
CORRECTION_SEARCH_STEPS = 30
#: Stored weights per pass of the correction kernel (its buffers: about 40 bytes each).
CORRECTION_CHUNK = 1 << 23
#: Step of the finite differences giving MVC gradients outside the cage (cage sizes).
MVC_GRADIENT_STEP = 1e-5


class HarmonicGrid:
    """Solved harmonic coordinate functions on the grid: coordinates anywhere are a trilinear look-up.

    A look-up (:meth:`coordinates`) runs the bind's own interpolation, row correction and
    ``outside`` policy on the values kept as the solve gave them, so it gives the weights of
    :func:`harmonic_coordinates` at the same points, bit for bit.

    Attributes
    ----------
    grid : Grid
        Placement (``origin``, ``spacing``, ``cells``).
    cage : Cage
    node_labels : (nz+1, ny+1, nx+1) uint8 ndarray
        EXTERIOR (0), FIXED (1: boundary values) or UNKNOWN (2: solved).
    cell_labels : (nz, ny, nx) uint8 ndarray
        EXTERIOR (0), BOUNDARY (1) or INTERIOR (2).
    solved : list of (unknown nodes, k) ndarray
        The solution at the UNKNOWN nodes (flat C order), one array per batch of solved cage
        vertices, in the solve's precision.
    known : (nodes, V) sparse CSR matrix of float64
        The boundary values (FIXED nodes and the exterior corners of cut cells).
    threshold : float
    parameters : dict
        The solve's options and record (``resolution``, ``tolerance``, ``max_iterations``,
        ``dtype``, iterations, residual, node counts: as in the bind's ``parameters``).
    """

    def __init__(self, grid, cage, node_labels, cell_labels, solved, known, threshold, parameters):
        self.grid = grid
        self.cage = cage
        self.node_labels = node_labels
        self.cell_labels = cell_labels
        self.solved = solved
        self.known = known
        self.threshold = float(threshold)
        self.parameters = parameters

    def __repr__(self):
        return (f"HarmonicGrid(cells={self.grid.cells.tolist()}, spacing={self.grid.spacing:.4g}, "
                f"stored={sum(block.size for block in self.solved) + self.known.nnz})")

    @property
    def values(self):
        """(nodes, V) sparse CSR matrix of float64: the coordinate functions at the nodes (flat C
        order), values below ``threshold`` dropped."""
        unknown = np.flatnonzero(self.node_labels.ravel() == UNKNOWN)
        solved = sparse.csr_matrix(np.hstack(self.solved).astype(np.float64))
        values = (_scatter_rows(solved, unknown, self.grid.n_nodes) + self.known).tocsr()
        values.data[np.abs(values.data) < self.threshold] = 0
        values.eliminate_zeros()
        return values

    def batches(self, nodes):
        """Yields the solved values of each batch at ``nodes`` (flat indices), (len(nodes), k), zero off
        the UNKNOWN nodes."""
        unknown = np.flatnonzero(self.node_labels.ravel() == UNKNOWN)
        place = np.minimum(np.searchsorted(unknown, nodes), max(len(unknown) - 1, 0))
        solved_at = np.flatnonzero(unknown[place] == nodes) if len(unknown) else np.zeros(0, dtype=np.int64)
        for solved in self.solved:
            values = np.zeros((len(nodes), solved.shape[1]), dtype=solved.dtype)
            values[solved_at] = solved[place[solved_at]]
            yield values

    def defined(self, points):
        """(n,) bool: points whose cell has values at all eight corners (inside the cage, and
        outside it within a boundary cell)."""
        points = as_query_points(points)
        cell, _, on_grid = locate(self.grid, points)
        label = self.cell_labels[cell[:, 2], cell[:, 1], cell[:, 0]]
        return on_grid & (label != 0)

    def coordinates(self, points, *, gradients=False, threshold=None, outside="fixed", device=None):
        """Coordinates of any points by trilinear look-up in the solved grid: those of
        :func:`harmonic_coordinates` with ``grid=self``.

        Parameters
        ----------
        points : (n, 3) array_like of float64
        gradients : bool
            Also the weights' gradients (the trilinear gradient of the grid functions).
        threshold : float, optional
            Weights below it are dropped and rows corrected as at bind (default: the bind's);
            0 keeps the raw interpolated values.
        outside : {"fixed", "error", "mvc"}
            Points outside the cage (winding number, as at bind): by default zero rows, the
            points kept where they are.
        device : optional
            Where the row correction runs (as for :func:`harmonic_coordinates`).

        Returns
        -------
        Coordinates
            ``method="harmonic"``; ``inside`` marks the points inside the cage.
        """
        solve = self.parameters
        return harmonic_coordinates(points, self.cage, resolution=solve["resolution"], tolerance=solve["tolerance"],
                                    threshold=self.threshold if threshold is None else threshold,
                                    dtype=solve["dtype"], device=device, progress=False, outside=outside,
                                    gradients=gradients, max_iterations=solve["max_iterations"], grid=self)


def _read_nodes(matrices):
    """The grid nodes (sorted flat indices) that the interpolation matrices read: only their solved
    values leave the device."""
    return np.unique(np.concatenate([matrix.indices for matrix in matrices]))


def _interpolated(matrices, batches, known, nodes):
    """Raw interpolated weights ``M @ (solved + known)`` for each interpolation matrix ``M``
    (n, nodes): the boundary values' part, then each batch of solved values at the matrices'
    ``nodes`` (:func:`_read_nodes`; (len(nodes), k) ndarrays) interpolated on its own and added to
    its columns, by the matrices' entries in their own order (the same sums as with every node).
    The bind and the look-up in a kept grid both go through here, so they round alike. Returns one (n, V) float64 ndarray per matrix: harmonic
    functions are positive inside the cage, so the raw values are dense, and a dense array takes
    8 bytes a value where CSR took 12 (and 0.45 s at 64^3 for 41k points and 162 vertices to stack)."""
    out = [np.asarray((matrix @ known).todense()) for matrix in matrices]
    packed = [sparse.csr_matrix((matrix.data, np.searchsorted(nodes, matrix.indices), matrix.indptr),
                                shape=(matrix.shape[0], len(nodes))) for matrix in matrices]
    first = 0
    for values in batches:
        columns = slice(first, first + values.shape[1])
        for interpolated, matrix in zip(out, packed):
            interpolated[:, columns] += matrix @ values
        first = columns.stop
    return out


def _scatter_rows(matrix, rows, n):
    """A (n, columns) CSR matrix with ``matrix``'s rows at ``rows`` (sorted) and zero rows elsewhere."""
    if len(rows) == n:                  # every row: ``matrix`` itself
        return matrix
    matrix = matrix.tocoo()
    return sparse.csr_matrix((matrix.data, (rows[matrix.row], matrix.col)), shape=(n, matrix.shape[1]))


def sparse_weights(weights, gradients, points, cage, threshold, report=None, engine=None):
    """Drop weights below ``threshold`` and correct each row (module doc of :func:`harmonic_coordinates`).

    ``weights`` is a dense (n, V) array of raw interpolated values (:func:`_interpolated`);
    ``gradients`` three such arrays or None. Returns CSR matrices (the gradients on the weights'
    pattern). ``report`` (a dict), if given, receives ``unreproduced`` (rows whose point the
    correction could not reproduce to CORRECTION_TOLERANCE) and ``reproduction_deviation`` (their largest error, in
    cage sizes). The correction runs in ``kernels/correction.cl`` on ``engine`` where it has float64,
    else in its NumPy twin.
    """
    if report is not None:
        report.update(unreproduced=0, reproduction_deviation=0.0)
    if threshold <= 0:
        return sparse.csr_matrix(weights), None if gradients is None else [sparse.csr_matrix(g) for g in gradients]
    weights = _kept_entries(weights, threshold)
    n, V = weights.shape
    local_points, local_vertices = normalized_cage_frame(cage, points)
    corrected, deviation = positive_correction(weights.data.astype(np.float64), weights.indices, local_vertices,
                                               local_points, weights.indptr, engine)
    if report is not None:
        bad = deviation > CORRECTION_TOLERANCE
        report.update(unreproduced=int(bad.sum()),
                      reproduction_deviation=float(deviation.max()) if n else 0.0)
    weights = sparse.csr_matrix((corrected.astype(weights.dtype), weights.indices, weights.indptr),
                                shape=weights.shape)
    if gradients is None:
        return weights, None
    # gradients on the weights' pattern, corrected so that sum_i grad w_i = 0 and
    # sum_i grad w_i (v_i - x)^T = I (the derivatives of both reproduction identities)
    row, d = _row_offsets(weights.indices, local_vertices, local_points, weights.indptr)
    omega = np.abs(corrected) + CORRECTION_FLOOR
    K = _moment_matrices(omega, d, row, n)
    out = []
    for axis, g in enumerate(gradients):
        values = _on_pattern(g, weights)
        e = np.zeros((n, 3))
        e[:, axis] = 1.0 / cage.scale
        rhs = np.concatenate([-np.bincount(row, weights=values, minlength=n)[:, None],
                              e - np.stack([np.bincount(row, weights=values * d[:, a], minlength=n)
                                            for a in range(3)], axis=1)], axis=1)
        mu = _solve_rows(K, rhs)
        values = values + omega * (mu[row, 0] + np.einsum("ij,ij->i", mu[row, 1:], d))
        out.append(sparse.csr_matrix((values.astype(weights.dtype), weights.indices, weights.indptr),
                                     shape=weights.shape))
    return weights, out


def _kept_entries(dense, threshold):
    """The CSR matrix of the entries of ``dense`` (n, V) not below ``threshold`` (negative values from the
    solver's rounding are dropped too), built straight from the mask: SciPy's conversion of a dense
    array took 0.55 s for 41k points and 162 vertices, this about 0.1 s."""
    keep = ~(dense < threshold)
    indptr = np.zeros(len(dense) + 1, dtype=np.int64)
    np.cumsum(np.count_nonzero(keep, axis=1), out=indptr[1:])
    indices = (np.flatnonzero(keep) % dense.shape[1]).astype(np.int32)
    return sparse.csr_matrix((dense[keep], indices, indptr), shape=dense.shape)


def _row_offsets(indices, vertices, points, indptr):
    """Each stored weight's row and ``d = v - x`` ``(nnz, 3)``: its vertex (``indices`` into
    ``vertices``) minus its row's point (``points``)."""
    row = np.repeat(np.arange(len(indptr) - 1), np.diff(indptr))
    return row, vertices[indices] - points[row]


def positive_correction(w, indices, vertices, points, indptr, engine=None):
    """The row correction of :func:`_positive_correction` (its twin) in the OpenCL kernel
    ``kernels/correction.cl``, one work-item per row, on ``engine`` when it has float64; else the
    twin. ``w`` are the rows' weights (CSR ``indices`` and ``indptr``), ``vertices`` ``(V, 3)`` and
    ``points`` ``(n, 3)`` float64 in the normalized cage frame. The kernel computes each weight's
    ``d = v - x`` itself: stored, it took 24 bytes a weight (160 MB, 0.6-0.8 s at 64^3 and 162 cage
    vertices). Returns the corrected weights and each row's remaining reproduction error."""
    if engine is None or engine == NUMPY or not engine.has_float64:
        return _positive_correction(w, indices, vertices, points, indptr)
    import pyopencl as cl

    program = engine.program("correction", "float64", ITERATIONS=CORRECTION_ITERATIONS,
                             CORRECTION_TOL=repr(CORRECTION_TOLERANCE), SEARCH_STEPS=CORRECTION_SEARCH_STEPS)
    kernel = cl.Kernel(program, "positive_correction")
    context, queue, flags = engine.context, engine.queue, cl.mem_flags
    # a CPU device reads the host arrays themselves (no copy of the weights, indices and points);
    # they are kept until the queue finishes
    source = flags.READ_ONLY | (flags.USE_HOST_PTR if shares_host_memory(engine) else flags.COPY_HOST_PTR)
    indptr, indices = np.asarray(indptr, dtype=np.int64), np.asarray(indices, dtype=np.int32)
    n = len(indptr) - 1
    out, deviation = np.empty_like(w), np.zeros(n)
    vertex_buffer = cl.Buffer(context, flags.READ_ONLY | flags.COPY_HOST_PTR,
                              hostbuf=np.ascontiguousarray(vertices, dtype=np.float64))
    inputs = []
    first = 0
    while first < n:           # rows in passes of about CORRECTION_CHUNK stored weights
        last = max(int(np.searchsorted(indptr, indptr[first] + CORRECTION_CHUNK, side="right")) - 1, first + 1)
        last = min(last, n)
        begin, end = int(indptr[first]), int(indptr[last])
        inputs.append([np.ascontiguousarray(a) for a in (w[begin:end], indices[begin:end], points[first:last],
                                                         indptr[first:last + 1] - begin)])
        w_in, indices_in, points_in, indptr_in = (cl.Buffer(context, source, hostbuf=a) for a in inputs[-1])
        weights_out = cl.Buffer(context, flags.WRITE_ONLY, max(end - begin, 1) * 8)
        deviation_out = cl.Buffer(context, flags.WRITE_ONLY, (last - first) * 8)
        kernel(queue, *item_sizes(last - first), w_in, indices_in, vertex_buffer, points_in, indptr_in, weights_out,
               deviation_out, np.int32(last - first))
        if end > begin:
            cl.enqueue_copy(queue, out[begin:end], weights_out)
        cl.enqueue_copy(queue, deviation[first:last], deviation_out)
        first = last
    queue.finish()
    return out, deviation


def _positive_correction(w, indices, vertices, points, indptr):
    """Exponential tilting of each row: ``w_i exp(mu . d_i) / Z``, with ``mu`` minimising the
    convex ``log sum_i w_i exp(mu . d_i)``, whose stationary point reproduces the point exactly
    (``sum w_i d_i = 0``) with an exact partition of unity; the result is the closest positive
    weights to ``w`` in relative entropy with both properties. It exists when the point lies
    strictly inside the convex hull of the row's kept vertices (relative interior); otherwise the
    minimisation moves towards the nearest face of that hull and stops after
    CORRECTION_ITERATIONS. Damped Newton, vectorised over rows. Returns the weights and each row's
    remaining reproduction error (normalised cage frame)."""
    n = len(indptr) - 1
    _, d = _row_offsets(indices, vertices, points, indptr)
    out = w.copy()
    deviation = np.zeros(n)
    active = np.flatnonzero(np.diff(indptr) > 0)
    mu = np.zeros((n, 3))

    def entries(rows):
        counts = indptr[rows + 1] - indptr[rows]
        first = np.repeat(indptr[rows] - np.cumsum(counts) + counts, counts)
        return np.arange(counts.sum()) + first, np.repeat(np.arange(len(rows)), counts), counts

    def evaluate(mu_rows, idx, local, counts):
        s = np.einsum("ij,ij->i", d[idx], mu_rows[local])
        starts = np.cumsum(counts) - counts
        top = np.maximum.reduceat(s, starts)
        e = w[idx] * np.exp(s - top[local])
        Z = np.bincount(local, weights=e, minlength=len(counts))
        return e, Z, np.log(Z) + top

    for iteration in range(CORRECTION_ITERATIONS + 1):
        if active.size == 0:
            break
        idx, local, counts = entries(active)
        m = len(active)
        e, Z, F = evaluate(mu[active], idx, local, counts)
        p = e / Z[local]
        dd = d[idx]
        g = np.stack([np.bincount(local, weights=p * dd[:, a], minlength=m) for a in range(3)], axis=1)
        out[idx] = p
        deviation[active] = np.abs(g).max(axis=1)
        going = deviation[active] > CORRECTION_TOLERANCE
        if iteration == CORRECTION_ITERATIONS or not going.any():
            break
        if not going.all():                            # continue with the rows left
            active = active[going]
            idx, local, counts = entries(active)
            m = len(active)
            e, Z, F = evaluate(mu[active], idx, local, counts)
            p = e / Z[local]
            dd = d[idx]
            g = g[going]
        H = np.zeros((m, 3, 3))
        for a in range(3):
            for b in range(a, 3):
                H[:, a, b] = H[:, b, a] = np.bincount(local, weights=p * dd[:, a] * dd[:, b], minlength=m)
        H -= g[:, :, None] * g[:, None, :]
        scale = np.trace(H, axis1=1, axis2=2)
        H += (1e-12 * np.maximum(scale, 1e-300))[:, None, None] * np.eye(3)
        step = -np.linalg.solve(H, g[..., None])[..., 0]
        slope = np.einsum("ij,ij->i", g, step)
        base = mu[active]
        new = base.copy()
        trying = np.arange(m)                          # rows of the line search left (local)
        t = 1.0
        for _ in range(30):
            trial = base[trying] + t * step[trying]
            sub = entries(active[trying])
            F_trial = evaluate(trial, *sub)[2]
            # Armijo's decrease, or one below F's rounding (near the optimum: Newton's full step)
            ok = (F_trial <= F[trying] + 1e-4 * t * slope[trying]) | (-slope[trying] <= 1e-15 * (np.abs(F[trying]) + 1))
            new[trying[ok]] = trial[ok]
            trying = trying[~ok]
            if trying.size == 0:
                break
            t *= 0.5
        stuck = np.all(new == base, axis=1)
        mu[active] = new
        active = active[~stuck] if not stuck.all() else active[:0]
    return out, deviation


def _on_pattern(matrix, pattern):
    """Values of the dense ``matrix`` at the stored entries of ``pattern`` (CSR)."""
    rows = np.repeat(np.arange(pattern.shape[0]), np.diff(pattern.indptr))
    return np.asarray(matrix[rows, pattern.indices], dtype=np.float64)


def _moment_matrices(w, d, row, n):
    """Per row, [[sum w, sum w d^T], [sum w d, sum w d d^T]] (n, 4, 4)."""
    K = np.zeros((n, 4, 4))
    ones = np.concatenate([np.ones((len(w), 1)), d], axis=1)
    for a in range(4):
        for b in range(a, 4):
            K[:, a, b] = K[:, b, a] = np.bincount(row, weights=w * ones[:, a] * ones[:, b], minlength=n)
    return K


def _solve_rows(K, rhs):
    """Solutions of n small systems, regularised where a row's moment matrix is singular
    (its kept vertices coplanar with the point: the system is then consistent)."""
    scale = np.trace(K, axis1=1, axis2=2)
    regular = K + (1e-12 * np.maximum(scale, 1e-300))[:, None, None] * np.eye(4)
    return np.linalg.solve(regular, rhs[..., None])[..., 0]


def _mvc_gradients(points, cage):
    """Gradients of mean value coordinates by central differences of the float64 twin."""
    local_points, local_vertices = normalized_cage_frame(cage, points)
    step = MVC_GRADIENT_STEP
    out = []
    for axis in range(3):
        offset = np.zeros(3)
        offset[axis] = step
        plus = mean_value_weights_numpy(local_points + offset, local_vertices, cage.triangles)
        minus = mean_value_weights_numpy(local_points - offset, local_vertices, cage.triangles)
        out.append((plus - minus) / (2 * step * cage.scale))
    return out


def harmonic_coordinates(points, cage, *, resolution=64, tolerance=1e-6, threshold=1e-5, dtype="float32",
                         device=None, progress=True, outside="error", keep_grid=False, gradients=False,
                         max_iterations=200, grid=None):
    """Harmonic coordinates of ``points`` inside ``cage``, by a grid Laplace solve (Joshi, Meyer,
    DeRose, Green, Sanocki, "Harmonic coordinates for character articulation", SIGGRAPH 2007).

    **Grid.** Cubic cells, ``resolution`` of them along the cage's longest side, plus a margin;
    cells touched by the cage are *boundary* cells, the exterior is flood-filled from the grid's
    border, the rest is interior (see :mod:`~spacedeform.coordinates.harmonic.grid`: thin parts, faces on grid planes
    and narrow gaps do not leak).

    **Boundary values: the cage's hat functions on the cage** (a symmetric Shortley-Weller
    scheme, :func:`~spacedeform.coordinates.harmonic.boundary.boundary_scheme`). The unknowns are the grid
    nodes inside the cage (winding number). For an unknown node i and each axis neighbour n: if the edge i -> n
    crosses the cage at a fraction theta in (0, 1] of the spacing (first crossing), n is replaced
    by the crossing point, whose value is known (the barycentric hat values of the crossed face:
    three non-zeros) with coupling weight 1/theta; otherwise the coupling to n has weight 1. The
    equation is ``sum_n w_n (u_n - u_i) = 0``. It is exact on linear functions (along each axis,
    ``(u_E - u_i)/theta_E + (u_W - u_i)/theta_W = 0`` holds for linear u), symmetric positive
    definite between the unknowns (the cut edges go to the right-hand side) and an M-matrix, so
    by the discrete maximum principle every grid value lies in [0, 1] (to the solver's tolerance)
    and the values reproduce affine functions at the nodes (to the solver's tolerance).
    A node within THETA_MIN (1e-4) cells of the cage along an axis becomes a Dirichlet node with
    that crossing's hat values (costing at most 1e-4 cells of linear precision there).

    **Exterior corners.** Cells cut by the cage have corners outside it. Each such corner gets the
    hat values at its own crossings within one cell (a constant extension across the cage along
    each axis), averaged with weights 1/theta, or the hat values at its closest cage point if no
    axis edge from it crosses the cage. These are non-negative and sum to one, but are not
    linear-precise: raw interpolated weights (``threshold=0``) in those cells miss affine
    reproduction by up to about 1e-2 of the cage size at 32^3 (measured), which the row
    correction below removes.

    **Solve.** One Laplace solve per cage vertex, all sharing one operator, LANES (16 in float32)
    vertices at a time: multigrid-preconditioned conjugate gradients (why: see
    :mod:`~spacedeform.coordinates.harmonic.laplace`), until every lane's relative residual
    ``||b - Ax|| / ||b||`` is at most ``tolerance`` (residuals scaled by the inverse diagonal). Memory:
    six grid vectors of LANES values, whatever V.

    **Weights.** Trilinear interpolation of the grid functions at the points; weights below
    ``threshold`` are dropped (as Blender's Mesh Deform does, 1e-5) and each row corrected by an
    exponential tilting ``w_i exp(mu . (v_i - x)) / Z`` (the closest weights to the kept ones in
    relative entropy that sum to one and reproduce the point; Blender restores only the sum).
    The tilting keeps every weight positive, so the correction never introduces negative weights;
    it reproduces the point exactly whenever the point lies strictly inside the convex hull of
    the row's kept vertices. Otherwise (a point within rounding of a face of that hull) it stops
    after CORRECTION_ITERATIONS Newton steps; ``parameters`` reports the number of rows left above
    CORRECTION_TOLERANCE (``unreproduced``) and their largest error (``reproduction_deviation``,
    in cage sizes: at most about 1e-8 in the cages tested).

    Parameters
    ----------
    points : (n, 3) array_like of float64
    cage : Cage
    resolution : int
        Cells along the longest side of the cage's bounding box.
    tolerance : float
        Relative residual of the solve.
    threshold : float
        Weights below it are dropped (0: keep the raw interpolated values, no correction).
    dtype : {"float32", "float64"}
        Device precision of the solve (the NumPy twin, ``device="numpy"``, is float64).
    device, progress
        As for :func:`spacedeform.mean_value_coordinates`.
    outside : {"error", "fixed", "mvc"}
        Points outside the cage have no harmonic coordinates. ``"error"`` raises a ValueError
        counting them and giving the first ones. ``"fixed"`` leaves them where they are (zero
        weight rows and ``Coordinates.fixed_points``): the deformation tears at the cage surface
        (points just inside move with the cage, points just outside do not). ``"mvc"`` gives them
        mean value coordinates: continuous across the surface (both interpolate the cage's hat
        functions there) but only C0, the derivative jumps; their rows are dense.
    keep_grid : bool
        Keep the solved grid as ``coordinates.grid`` (a :class:`HarmonicGrid`), for look-ups at
        new points (and their gradients); costs the solved values' memory (the unknown nodes times
        V, in ``dtype``).
    gradients : bool
        Also the weights' gradients (trilinear gradients of the grid functions, corrected like the
        weights), so that ``Coordinates.jacobians`` works.
    max_iterations : int
        Conjugate gradient iterations per batch at most.
    grid : HarmonicGrid, optional
        A grid solved before for this cage (``keep_grid``): its values are interpolated instead of
        solving again, giving the same weights, bit for bit, as a bind of the same points would
        (``resolution``, ``tolerance``, ``max_iterations`` and ``dtype`` must be the grid's).

    Returns
    -------
    Coordinates
        ``weights`` a sparse CSR (n, V) matrix; ``inside`` the points inside the cage;
        ``parameters`` records resolution, tolerance, threshold, dtype, outside, the grid, the
        solver's iterations (total and per batch) and its largest final relative residual,
        the node counts, the row correction's ``unreproduced`` / ``reproduction_deviation``, and
        ``stage_seconds``: the time of each stage (``classify``: the grid's cells and the points'
        inside test; ``boundary``: the cut-cell scheme and the interpolation matrices; ``solve``:
        the Laplace solves with the values interpolated at the points; ``weights``: thresholding,
        the row correction and the outside points);
        ``grid`` is the :class:`HarmonicGrid` when ``keep_grid`` (or the one given), else None.
    """
    points = as_query_points(points)
    check_outside_policy(outside)
    if not (isinstance(tolerance, (float, int)) and 0 < tolerance < 1):
        raise ValueError(f"tolerance must be a number in (0, 1), not {tolerance!r}")
    if not (isinstance(threshold, (float, int)) and 0 <= threshold < 1):
        raise ValueError(f"threshold must be a number in [0, 1), not {threshold!r}")
    engine, used_dtype = resolve_precision(device, dtype)
    if grid is None:
        warn_if_self_intersecting(cage, "harmonic coordinates (their grid's inside cells)")
        placement = Grid.around(cage, resolution)
    else:
        _check_kept_grid(grid, cage, resolution=int(resolution), tolerance=float(tolerance),
                         max_iterations=max_iterations, dtype=used_dtype)
        placement = grid.grid
    check_harmonic_memory(placement, resolution, len(points), cage, used_dtype, engine, gradients,
                          keep_grid and grid is None)
    stages, clock = {}, time.perf_counter()
    cells = classify_cells(placement, cage) if grid is None else grid.cell_labels
    inside = points_inside(placement, cells, points, cage)
    if outside == "error" and not inside.all():
        raise ValueError(outside_message(points, inside, "harmonic"))
    stages["classify"], clock = time.perf_counter() - clock, time.perf_counter()

    rows = np.flatnonzero(inside)
    T, dT = interpolation_matrices(placement, points[rows], gradients=gradients)
    matrices = [T] + (dT if gradients else [])
    nodes = _read_nodes(matrices)
    if grid is None:
        scheme = boundary_scheme(placement, cage, cells)
        unknown = scheme.labels == UNKNOWN
        solver = LaplaceSolver(unknown, scheme.diag, scheme.links, engine, used_dtype, tolerance=tolerance,
                               max_iterations=max_iterations, coarse=_coarse_operators(placement, cage, unknown))
        iterations, kept = [], []
        stages["boundary"], clock = time.perf_counter() - clock, time.perf_counter()
        batches = _solved_batches(solver, scheme, cage.n_vertices, iterations, kept if keep_grid else None,
                                  progress, nodes)
        known = scheme.known
    else:
        stages["boundary"], clock = time.perf_counter() - clock, time.perf_counter()
        batches, known = grid.batches(nodes), grid.known
    weights, *grads = _interpolated(matrices, batches, known, nodes)
    grads = grads if gradients else None
    stages["solve"], clock = time.perf_counter() - clock, time.perf_counter()
    report = {}
    weights, grads = sparse_weights(weights, grads, points[rows], cage, threshold, report, engine=engine)
    weights = _scatter_rows(weights, rows, len(points))
    grads = None if grads is None else [_scatter_rows(g, rows, len(points)) for g in grads]

    fixed_points = None
    outside_rows = np.flatnonzero(~inside)
    if outside_rows.size and outside == "mvc":
        mvc = mean_value_coordinates(points[outside_rows], cage, dtype=used_dtype, device=engine,
                                     progress=False)
        weights = _replace_rows(weights, outside_rows, np.asarray(mvc.weights, dtype=np.float64))
        if gradients:
            grads = [_replace_rows(g, outside_rows, m) for g, m in
                     zip(grads, _mvc_gradients(points[outside_rows], cage))]
    elif outside_rows.size and outside == "fixed":
        fixed_points = (outside_rows, points[outside_rows].copy())
    stages["weights"] = time.perf_counter() - clock

    if grid is None:
        solve = {
            "resolution": int(resolution), "tolerance": float(tolerance), "max_iterations": int(max_iterations),
            "dtype": used_dtype, "grid": placement.to_dict(),
            "solver": "multigrid-preconditioned conjugate gradients",
            "boundary": "symmetric Shortley-Weller (hat functions at the edge crossings)",
            "multigrid_levels": len(solver.masks),
            "iterations": int(sum(i for i, _ in iterations)), "batch_iterations": [int(i) for i, _ in iterations],
            "residual": max((r for _, r in iterations), default=0.0),
            "unknown_nodes": int(scheme.unknown_nodes.size),
            "fixed_nodes": int(scheme.fixed_nodes.size), "cut_edges": int(np.isfinite(scheme.theta[
                scheme.unknown_nodes]).sum() if scheme.unknown_nodes.size else 0),
            "repaired_edges": int(scheme.repaired),
        }
    else:
        solve = grid.parameters
    parameters = dict(solve, threshold=float(threshold), outside=outside, unreproduced=report["unreproduced"],
                      reproduction_deviation=report["reproduction_deviation"],
                      stage_seconds={name: round(seconds, 6) for name, seconds in stages.items()})
    coordinates = Coordinates(weights, cage, "harmonic", parameters, gradients=grads, inside=inside,
                              fixed_points=fixed_points)
    coordinates.grid = grid
    if keep_grid and grid is None:
        coordinates.grid = HarmonicGrid(placement, cage, scheme.labels, cells, kept, known, threshold, solve)
    return coordinates


def _coarse_operators(grid, cage, unknown):
    """The boundary scheme's operator on each coarse multigrid level of ``grid``
    (:func:`~.boundary.coarse_operator`; the levels' cells are the fine ones halved)."""
    return [coarse_operator(Grid(grid.origin, grid.spacing * 2 ** level, grid.cells // 2 ** level), cage)
            for level in range(1, len(multigrid_masks(unknown)))]


def _solved_batches(solver, scheme, V, iterations, kept, progress, nodes):
    """Solve the Laplace equation for the cage's ``V`` hat functions, ``solver.lanes`` at a time;
    yields each batch's values at ``nodes``, (len(nodes), k).
    Appends ``(iterations, residual)`` of each batch to ``iterations`` and, if ``kept`` is a list,
    the values at the unknown nodes to it."""
    rhs = scheme.rhs.tocsc()
    unknown = np.flatnonzero(scheme.labels.ravel() == UNKNOWN)
    with progress_bar(V, "harmonic coordinates", progress) as bar:
        for first in range(0, V, solver.lanes):
            count = min(solver.lanes, V - first)
            batch_solver = solver if count == solver.lanes else solver.narrowed(count)
            values, its, res = batch_solver.solve(rhs[:, first:first + count], None if kept is not None else nodes)
            values = values[:, :count]
            iterations.append((its, float(res[:count].max())))
            if kept is not None:
                kept.append(values[unknown])
                values = values[nodes]
            yield values
            bar.update(count)


def _check_kept_grid(grid, cage, **solve):
    """Refuse a kept grid (``grid=``) of another cage or solved with other options."""
    if not isinstance(grid, HarmonicGrid):
        raise TypeError(f"grid must be a HarmonicGrid (keep_grid=True), not {type(grid).__name__}")
    if grid.cage.hash() != cage.hash():
        raise ValueError("grid was solved for another cage (its rest cage's hash differs)")
    for name, value in solve.items():
        if grid.parameters[name] != value:
            raise ValueError(f"{name}={value!r} differs from the grid's {name} ({grid.parameters[name]!r}): "
                             f"solve the grid again")


def _replace_rows(matrix, rows, dense_rows):
    """``matrix`` (CSR) with ``rows`` replaced by ``dense_rows`` (stored as they are, zeros dropped).
    The result is canonical (sorted columns in each row), so each row's products sum in an order
    of its own, whatever the other rows."""
    kept = sparse.coo_matrix(matrix)
    stay = ~np.isin(kept.row, rows)
    placed = _scatter_rows(sparse.csr_matrix(dense_rows.astype(kept.dtype)), rows, matrix.shape[0]).tocoo()
    return sparse.csr_matrix((np.concatenate([kept.data[stay], placed.data]),
                              (np.concatenate([kept.row[stay], placed.row]),
                               np.concatenate([kept.col[stay], placed.col]))), shape=matrix.shape)


METHOD = Method(
    name="harmonic", title="harmonic coordinates",
    reference="Joshi, Meyer, DeRose, Green, Sanocki, SIGGRAPH 2007",
    coordinates=harmonic_coordinates, domain="inside", gradients=True, face_weights=False, storage="sparse",
    options=(Option("resolution", "grid cells along the cage's longest side (default 64)", flag="--resolution",
                    type=int),
             Option("outside", "points outside the cage: error, fixed or mvc (default error)", flag="--outside",
                    choices=OUTSIDE_POLICIES),
             Option("tolerance", "relative residual of the Laplace solves (default 1e-6)"),
             Option("threshold", "weights below it are dropped (default 1e-5)"),
             Option("max_iterations", "conjugate-gradient iterations at most per batch of vertices (default 200)"),
             Option("keep_grid", "keep the solved grid for look-ups at new points"),
             Option("grid", "a HarmonicGrid solved before (keep_grid) to interpolate instead of solving")))
