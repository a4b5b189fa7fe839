"""Harmonic coordinates (Joshi, Meyer, DeRose, Green, Sanocki, "Harmonic coordinates for character
articulation", SIGGRAPH 2007): a Laplace solve on a voxel grid, in OpenCL, with sparse weights.

Steps (see :func:`harmonic_coordinates`): a grid over the cage (:mod:`spacedeform.grid`: cubic
cells, robust exterior / boundary / interior classification); boundary values at the nodes of
boundary cells; one Laplace solve per cage vertex, LANES vertices at a time
(:mod:`spacedeform.laplace`: multigrid-preconditioned conjugate gradients); trilinear
interpolation at the query points; small weights dropped and the rows corrected.
"""
import numpy as np
from scipy import sparse

from .coordinates import Coordinates, as_query_points
from .engine import NUMPY, canonical_dtype, resolve_device
from .grid import (FIXED, UNKNOWN, Grid, classify_cells, closest_cage_points, interpolation_matrices, locate, node_labels,
                   points_inside)
from .laplace import LaplaceSolver
from .mvc import mean_value_coordinates, mean_value_weights_numpy, normalized_cage_frame
from .outside import OUTSIDE_POLICIES, check_outside_policy, outside_message
from .progress import progress_bar

#: Every kept weight may move by (|w| + CORRECTION_FLOOR) times the correction's factor.
CORRECTION_FLOOR = 1e-3
#: Largest relative change of a kept weight allowed by the row correction (else: sum only).
CORRECTION_LIMIT = 0.5
#: Boundary values missing linear precision by more than this (cage sizes) are re-evaluated.
REPRODUCTION_CHECK = 1e-10
#: Boundary nodes whose mean value coordinates go below minus this get hat functions instead.
MVC_NEGATIVE_LIMIT = 0.05
#: Vertices that carry most of the correction of those hat functions.
LOCAL_VERTICES = 8
#: Offset (cage sizes) of that re-evaluation.
OFFSET_STEP = 1e-5
#: Step of the finite differences giving MVC gradients outside the cage (cage sizes).
MVC_GRADIENT_STEP = 1e-5


class HarmonicGrid:
    """Solved harmonic coordinate functions on the grid: coordinates anywhere are a trilinear look-up.

    Attributes
    ----------
    grid : Grid
        Placement (``origin``, ``spacing``, ``cells``).
    cage : Cage
    node_labels : (nz+1, ny+1, nx+1) uint8 ndarray
        EXTERIOR (0), FIXED (1: boundary values) or UNKNOWN (2: solved).
    cell_labels : (nz, ny, nx) uint8 ndarray
        EXTERIOR (0), BOUNDARY (1) or INTERIOR (2).
    values : (nodes, V) sparse CSR matrix
        The coordinate functions at the nodes (flat C order), values below ``threshold`` dropped.
    threshold : float
    """

    def __init__(self, grid, cage, node_labels, cell_labels, values, threshold):
        self.grid = grid
        self.cage = cage
        self.node_labels = node_labels
        self.cell_labels = cell_labels
        self.values = values
        self.threshold = float(threshold)

    def __repr__(self):
        return (f"HarmonicGrid(cells={self.grid.cells.tolist()}, spacing={self.grid.spacing:.4g}, "
                f"stored={self.values.nnz})")

    def defined(self, points):
        """(n,) bool: points whose cell has values at all eight corners (inside the cage, and
        outside it within a boundary cell)."""
        points = as_query_points(points)
        cell, _, on_grid = locate(self.grid, points)
        label = self.cell_labels[cell[:, 2], cell[:, 1], cell[:, 0]]
        return on_grid & (label != 0)

    def coordinates(self, points, *, gradients=False, threshold=None):
        """Coordinates of any points by trilinear look-up in the solved grid.

        Parameters
        ----------
        points : (n, 3) array_like of float64
        gradients : bool
            Also the weights' gradients (the trilinear gradient of the grid functions).
        threshold : float, optional
            Weights below it are dropped and rows corrected as at bind (default: the bind's);
            0 keeps the raw interpolated values.

        Returns
        -------
        Coordinates
            ``method="harmonic"``; ``inside`` marks the points where the grid has values
            (:meth:`defined`); the other rows are zero.
        """
        points = as_query_points(points)
        threshold = self.threshold if threshold is None else float(threshold)
        defined = self.defined(points)
        rows = np.flatnonzero(defined)
        T, dT = interpolation_matrices(self.grid, points[rows], gradients=gradients)
        weights = (T @ self.values).tocsr()
        grads = [(d @ self.values).tocsr() for d in dT] if gradients else None
        weights, grads = sparse_weights(weights, grads, points[rows], self.cage, threshold)
        weights = _scatter_rows(weights, rows, len(points))
        grads = None if grads is None else [_scatter_rows(g, rows, len(points)) for g in grads]
        return Coordinates(weights, self.cage, "harmonic", {"threshold": threshold}, gradients=grads,
                           inside=defined)


def _scatter_rows(matrix, rows, n):
    """A (n, columns) CSR matrix with ``matrix``'s rows at ``rows`` and zero rows elsewhere."""
    matrix = matrix.tocoo()
    return sparse.csr_matrix((matrix.data, (rows[matrix.row], matrix.col)), shape=(n, matrix.shape[1]))


def sparse_weights(weights, gradients, points, cage, threshold):
    """Drop weights below ``threshold`` and correct each row (module doc of :func:`harmonic_coordinates`).

    ``weights`` is a sparse (n, V) matrix of raw interpolated values; ``gradients`` three such
    matrices or None. Returns CSR matrices (the gradients on the weights' pattern).
    """
    weights = sparse.csr_matrix(weights)
    if threshold <= 0:
        return weights, None if gradients is None else [sparse.csr_matrix(g) for g in gradients]
    weights.data[np.abs(weights.data) < threshold] = 0
    weights.eliminate_zeros()
    weights.sort_indices()
    n, V = weights.shape
    row = np.repeat(np.arange(n), np.diff(weights.indptr))
    col = weights.indices
    local_points, local_vertices = normalized_cage_frame(cage, points)
    d = local_vertices[col] - local_points[row]                   # (nnz, 3)
    w = weights.data.astype(np.float64)
    s = np.bincount(row, weights=w, minlength=n)
    m = np.stack([np.bincount(row, weights=w * d[:, a], minlength=n) for a in range(3)], axis=1)
    omega = np.abs(w) + CORRECTION_FLOOR
    K = _moment_matrices(omega, d, row, n)
    rhs = np.concatenate([(1 - s)[:, None], -m], axis=1)
    lam = _solve_rows(K, rhs)
    change = lam[row, 0] + np.einsum("ij,ij->i", lam[row, 1:], d)
    bad_rows = np.unique(row[np.abs(change) > CORRECTION_LIMIT])
    corrected = w + omega * change
    fallback = np.isin(row, bad_rows)
    if bad_rows.size:  # fall back to the sum alone for rows the affine factor would distort
        sums = np.bincount(row, weights=w, minlength=n)
        corrected[fallback] = w[fallback] / sums[row[fallback]]
    weights = sparse.csr_matrix((corrected.astype(weights.dtype), weights.indices, weights.indptr),
                                shape=weights.shape)
    if gradients is None:
        return weights, None
    # gradients on the weights' pattern, corrected so that sum_i grad w_i = 0 and
    # sum_i grad w_i (v_i - x)^T = I (the derivatives of both reproduction identities)
    K = _moment_matrices(omega, d, row, n)
    out = []
    for axis, g in enumerate(gradients):
        raw_values = _on_pattern(sparse.csr_matrix(g), weights)
        values = raw_values
        e = np.zeros((n, 3))
        e[:, axis] = 1.0 / cage.scale
        rhs = np.concatenate([-np.bincount(row, weights=values, minlength=n)[:, None],
                              e - np.stack([np.bincount(row, weights=values * d[:, a], minlength=n)
                                            for a in range(3)], axis=1)], axis=1)
        mu = _solve_rows(K, rhs)
        values = values + omega * (mu[row, 0] + np.einsum("ij,ij->i", mu[row, 1:], d))
        if bad_rows.size:
            values[fallback] = raw_values[fallback]
        out.append(sparse.csr_matrix((values.astype(weights.dtype), weights.indices, weights.indptr),
                                     shape=weights.shape))
    return weights, out


def _on_pattern(matrix, pattern):
    """Values of ``matrix`` at the stored entries of ``pattern`` (CSR, sorted indices), 0 where absent."""
    rows = np.repeat(np.arange(pattern.shape[0]), np.diff(pattern.indptr))
    return np.asarray(matrix[rows, pattern.indices]).ravel().astype(np.float64)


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


def _boundary_values(grid, fixed_nodes, cage, engine):
    """Mean value coordinates (float64) of the fixed nodes: (len(fixed_nodes), V).

    Nodes often lie (to rounding) in the plane of a cage face outside that face (grid planes
    through symmetric cages), where the MVC formulas lose accuracy as rounding / distance to the
    plane. Every node whose weights miss linear precision by more than REPRODUCTION_CHECK (cage
    sizes) is re-evaluated as the mean of its MVC at x + s and x - s, a small fixed offset s
    (off the plane, MVC smooth there): that mean reproduces x exactly and differs from MVC(x)
    by O(|s|^2).
    """
    positions = grid.node_positions(fixed_nodes)
    local_points, local_vertices = normalized_cage_frame(cage, positions)
    if engine != NUMPY and engine.has_float64:
        coordinates = mean_value_coordinates(positions, cage, dtype="float64", device=engine, progress=False)
        values = np.array(coordinates.weights, dtype=np.float64)
    else:
        values = mean_value_weights_numpy(local_points, local_vertices, cage.triangles)
    error = np.abs(values @ local_vertices - local_points).max(axis=1)
    bad = np.flatnonzero(error > REPRODUCTION_CHECK)
    if bad.size:
        offset = OFFSET_STEP * np.array([0.5773502691896258, 0.6172133998483676, 0.5345224838248488])
        values[bad] = 0.5 * (
            mean_value_weights_numpy(local_points[bad] + offset, local_vertices, cage.triangles)
            + mean_value_weights_numpy(local_points[bad] - offset, local_vertices, cage.triangles))
    wild = np.flatnonzero(values.min(axis=1) < -MVC_NEGATIVE_LIMIT)
    if wild.size:
        values[wild] = _local_linear_values(positions[wild], cage)
    return values, wild.size


def _local_linear_values(positions, cage):
    """Boundary values near the hat functions at the closest cage point, corrected to reproduce
    the node exactly: the least change (weighted towards the nearest LOCAL_VERTICES vertices)
    that restores the partition of unity and linear precision."""
    triangle, bary, _ = closest_cage_points(positions, cage)
    n, V = len(positions), cage.n_vertices
    hat = np.zeros((n, V))
    for k in range(3):
        np.add.at(hat, (np.arange(n), cage.triangles[triangle, k]), bary[:, k])
    local_vertices = (cage.vertices - cage.centre) / cage.scale
    local = (positions - cage.centre) / cage.scale
    distance = np.linalg.norm(local_vertices[None] - local[:, None], axis=2)        # (n, V)
    reach = np.sort(distance, axis=1)[:, min(LOCAL_VERTICES, V) - 1]
    omega = np.exp(-(distance / reach[:, None]) ** 2)
    A = np.concatenate([np.ones((V, 1)), local_vertices], axis=1)                   # (V, 4)
    target = np.concatenate([np.ones((n, 1)), local], axis=1)                       # (n, 4)
    residual = target - hat @ A                                                     # (n, 4)
    M = np.einsum("nv,va,vb->nab", omega, A, A)
    lam = np.linalg.solve(M + 1e-14 * np.eye(4), residual[..., None])[..., 0]
    return hat + omega * (lam @ A.T)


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
                         max_iterations=200):
    """Harmonic coordinates of ``points`` inside ``cage``, by a grid Laplace solve.

    **Grid.** Cubic cells, ``resolution`` of them along the cage's longest side, plus a margin;
    cells touched by the cage are *boundary* cells, the exterior is flood-filled from the grid's
    border, the rest is interior (see :mod:`spacedeform.grid`: thin parts, faces on grid planes
    and narrow gaps do not leak).

    **Boundary values.** Every corner of a boundary cell gets the cage vertices' *mean value
    coordinates* there (float64). MVC reproduce linear functions exactly, and so does the 7-point
    Laplacian, so the discrete coordinates keep linear precision (affine cage motions are
    reproduced to the solver's tolerance); MVC also interpolate the cage, so on the surface they
    are the vertices' hat functions, as the paper asks. The price: within one cell of a concave
    part of the cage MVC may be slightly negative, so the grid functions may be too (by far less
    than the threshold below in the cages tested); taking the hat function at the nearest cage
    point instead would keep signs but lose linear precision by O(h).

    **Solve.** One Laplace solve per cage vertex, all sharing one operator, LANES (16 in float32)
    vertices at a time: multigrid-preconditioned conjugate gradients (why: see
    :mod:`spacedeform.laplace`), until every lane's relative residual ``||b - Ax|| / ||b||`` is
    at most ``tolerance``. Memory: five grid vectors of LANES values, whatever V.

    **Weights.** Trilinear interpolation of the grid functions at the points; weights below
    ``threshold`` in magnitude are dropped (as Blender's Mesh Deform does, 1e-5) and each row
    corrected: every kept weight moves by ``(|w_i| + 1e-3) (a + b.(v_i - x))``, the least such change that
    restores both the partition of unity and the reproduction of the point (Blender restores only
    the sum). Signs and sparsity are kept; a row whose change would exceed CORRECTION_LIMIT
    relative is only rescaled to sum to one.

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
        new points (and their gradients); costs the grid values' memory (sparse, thresholded).
    gradients : bool
        Also the weights' gradients (trilinear gradients of the grid functions, corrected like the
        weights), so that ``Coordinates.jacobians`` works.
    max_iterations : int
        Conjugate gradient iterations per batch at most.

    Returns
    -------
    Coordinates
        ``weights`` a sparse CSR (n, V) matrix; ``inside`` the points inside the cage;
        ``parameters`` records resolution, tolerance, threshold, dtype, outside, the grid, the
        solver's iterations (total and per batch) and its largest final relative residual;
        ``grid`` is the :class:`HarmonicGrid` when ``keep_grid``, else None.
    """
    points = as_query_points(points)
    check_outside_policy(outside)
    if not (isinstance(tolerance, (float, int)) and 0 < tolerance < 1):
        raise ValueError(f"tolerance must be a number in (0, 1), not {tolerance!r}")
    if not (isinstance(threshold, (float, int)) and 0 <= threshold < 1):
        raise ValueError(f"threshold must be a number in [0, 1), not {threshold!r}")
    engine = resolve_device(device)
    used_dtype = "float64" if engine == NUMPY else engine.check_dtype(canonical_dtype(dtype))
    grid = Grid.around(cage, resolution)
    cells = classify_cells(grid, cage)
    nodes = node_labels(cells)
    inside = points_inside(grid, cells, points, cage)
    if outside == "error" and not inside.all():
        raise ValueError(outside_message(points, inside, "harmonic"))

    flat = nodes.ravel()
    fixed_nodes = np.flatnonzero(flat == FIXED)
    boundary, hat_nodes = _boundary_values(grid, fixed_nodes, cage, engine)
    solver = LaplaceSolver(nodes == UNKNOWN, engine, used_dtype, tolerance=tolerance,
                           max_iterations=max_iterations)
    lanes = solver.lanes
    real = np.float64 if engine == NUMPY else np.dtype(used_dtype).type
    rows = np.flatnonzero(inside)
    T, dT = interpolation_matrices(grid, points[rows], gradients=gradients)
    V = cage.n_vertices
    raw, raw_gradients, kept = [], [[], [], []], []
    iterations, residual = [], 0.0
    fixed_values = np.zeros((grid.n_nodes, lanes), dtype=real)
    with progress_bar(V, "harmonic coordinates", progress) as bar:
        for first in range(0, V, lanes):
            count = min(lanes, V - first)
            fixed_values[...] = 0
            fixed_values[fixed_nodes, :count] = boundary[:, first:first + count]
            values, its, res = solver.solve(fixed_values)
            values = values[:, :count]
            iterations.append(its)
            residual = max(residual, float(res[:count].max()))
            raw.append(sparse.csr_matrix(np.asarray(T @ values)))
            if gradients:
                for axis in range(3):
                    raw_gradients[axis].append(sparse.csr_matrix(np.asarray(dT[axis] @ values)))
            if keep_grid:
                values = np.where(np.abs(values) >= threshold, values, 0)
                kept.append(sparse.csr_matrix(values))
            bar.update(count)
    weights = sparse.hstack(raw, format="csr") if raw else sparse.csr_matrix((0, V))
    grads = [sparse.hstack(g, format="csr") for g in raw_gradients] if gradients else None
    weights, grads = sparse_weights(weights, grads, points[rows], cage, threshold)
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

    parameters = {
        "resolution": int(resolution), "tolerance": float(tolerance), "threshold": float(threshold),
        "dtype": used_dtype, "outside": outside, "grid": grid.to_dict(),
        "solver": "multigrid-preconditioned conjugate gradients",
        "multigrid_levels": len(solver.masks),
        "iterations": int(sum(iterations)), "batch_iterations": [int(i) for i in iterations],
        "residual": residual, "unknown_nodes": int((flat == UNKNOWN).sum()),
        "fixed_nodes": int(fixed_nodes.size), "hat_nodes": int(hat_nodes),
    }
    coordinates = Coordinates(weights, cage, "harmonic", parameters, gradients=grads, inside=inside,
                              fixed_points=fixed_points)
    coordinates.grid = None
    if keep_grid:
        values = sparse.hstack(kept, format="csr") if kept else sparse.csr_matrix((grid.n_nodes, V))
        coordinates.grid = HarmonicGrid(grid, cage, nodes, cells, values, threshold)
    return coordinates


def _replace_rows(matrix, rows, dense_rows):
    """``matrix`` (CSR) with ``rows`` replaced by ``dense_rows`` (stored as they are, zeros dropped)."""
    matrix = sparse.csr_matrix(matrix)
    keep = np.ones(matrix.shape[0], dtype=bool)
    keep[rows] = False
    selector = sparse.diags(keep.astype(np.float64))
    replacement = sparse.csr_matrix(dense_rows.astype(matrix.dtype))
    placed = _scatter_rows(replacement, rows, matrix.shape[0])
    return (selector @ matrix + placed).tocsr()
