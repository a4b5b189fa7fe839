"""Laplacian surface editing (Sorkine, Cohen-Or, Lipman, Alexa, Rössl, Seidel, "Laplacian surface
editing", SGP 2004): the Laplacian coordinates ``delta = L V`` of the rest shape are kept in the least
squares sense while handle vertices are pulled to their targets (the slides' extra weighted rows
L', D').

Implementation notes: ``docs/guide/implementation.md``.
"""
import numpy as np
from scipy import sparse

from ..mesh.operators import laplacian, mesh_arrays
from .arap import check_components, check_targets, handle_indices
from .cholesky import NotPositiveDefinite, SparseCholesky

#: How :class:`LaplacianEditor` treats the detail's orientation.
ROTATIONS = ("none", "implicit")


def one_rings(triangles, n_vertices):
    """CSR adjacency ``(V, V)`` of the mesh's edges: row ``i`` lists the one-ring of vertex ``i``."""
    edges = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])
    adjacency = sparse.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n_vertices,) * 2)
    adjacency = (adjacency + adjacency.T).tocsr()
    adjacency.data[:] = 1.0
    adjacency.sort_indices()
    return adjacency


def _fit_rows(points):
    """``(g, 3 m, 7)``: the rows of ``T p + t`` in the unknowns (s, h1, h2, h3, tx, ty, tz) for
    ``m`` points ``(g, m, 3)`` (Sorkine et al. 2004, eq. 8), x, y and z rows of each point in turn."""
    x, y, z = points[..., 0], points[..., 1], points[..., 2]
    zero, one = np.zeros_like(x), np.ones_like(x)
    rows = np.stack([np.stack([x, zero, z, -y, one, zero, zero], -1),
                     np.stack([y, -z, zero, x, zero, one, zero], -1),
                     np.stack([z, y, -x, zero, zero, zero, one], -1)], axis=2)   # (g, m, 3, 7)
    return rows.reshape(points.shape[0], -1, 7)


def implicit_transform_matrix(vertices, delta, rings):
    """``(3V, 3V)`` sparse ``M`` with ``vec(T(V') delta) = M vec(V')`` (coordinates interleaved x, y,
    z per vertex): each vertex's similarity fitted by least squares to its one-ring and itself."""
    n = len(vertices)
    degree = np.diff(rings.indptr)
    rows, columns, values = [], [], []
    for d in np.unique(degree[degree > 0]):
        group = np.flatnonzero(degree == d)
        ring = np.hstack([group[:, None], rings.indices[rings.indptr[group][:, None] + np.arange(d)]])  # (g, d+1)
        fit = np.linalg.pinv(_fit_rows(vertices[ring]))                                    # (g, 7, 3(d+1))
        dx, dy, dz = delta[group, 0], delta[group, 1], delta[group, 2]
        zero = np.zeros_like(dx)
        apply = np.stack([np.stack([dx, zero, dz, -dy], -1), np.stack([dy, -dz, zero, dx], -1),
                          np.stack([dz, dy, -dx, zero], -1)], axis=1)                       # (g, 3, 4)
        block = apply @ fit[:, :4]                                                          # (g, 3, 3(d+1))
        rows.append(np.broadcast_to((3 * group[:, None] + np.arange(3))[:, :, None], block.shape).reshape(-1))
        cols = (3 * ring[:, :, None] + np.arange(3)).reshape(len(group), -1)               # (g, 3(d+1))
        columns.append(np.broadcast_to(cols[:, None, :], block.shape).reshape(-1))
        values.append(block.reshape(-1))
    return sparse.csr_matrix((np.concatenate(values), (np.concatenate(rows), np.concatenate(columns))),
                             shape=(3 * n, 3 * n))


class LaplacianEditor:
    """Laplacian editing of a triangle mesh by handle vertices (Sorkine, Cohen-Or, Lipman, Alexa,
    Rössl, Seidel, "Laplacian surface editing", SGP 2004; user guide: :doc:`/guide/handles`).

    Parameters
    ----------
    mesh : TriangleMesh, Cage or (vertices, triangles)
    handles : (k,) sequence of int
    weights : {"cotangent", "uniform"}
        The Laplacian's edge weights (:func:`spacedeform.mesh.operators.laplacian`).
    rotations : {"none", "implicit"}

    Attributes
    ----------
    factorizations : int
        How many systems were factorised: one per ``handle_weight`` used, reused by every pose.
    """

    def __init__(self, mesh, handles, *, weights="cotangent", rotations="none"):
        if rotations not in ROTATIONS:
            raise ValueError(f"rotations must be one of {ROTATIONS}, not {rotations!r}")
        self.vertices, self.triangles = mesh_arrays(mesh)
        n = len(self.vertices)
        self.handles = handle_indices(handles, n)
        check_components(self.triangles, n, self.handles)
        self.rotations = rotations
        self.moving = np.unique(self.triangles)     # vertices in no triangle stay where they are
        L = laplacian(self.vertices, self.triangles, weights)
        self.delta = L @ self.vertices
        if rotations == "none":
            self.operator = L[self.moving][:, self.moving]
        else:   # (L - M) vec(V') = 0 keeps the transformed Laplacian coordinates
            M = implicit_transform_matrix(self.vertices, self.delta, one_rings(self.triangles, n))
            coordinates = (3 * self.moving[:, None] + np.arange(3)).reshape(-1)
            self.operator = (sparse.kron(L, sparse.identity(3)) - M).tocsr()[coordinates][:, coordinates]
        self.handle_rows = np.searchsorted(self.moving, self.handles)
        self._factors = {}
        self.factorizations = 0

    def _factor(self, handle_weight):
        if handle_weight not in self._factors:
            size = len(self.moving)
            selection = sparse.csr_matrix((np.ones(len(self.handle_rows)), (self.handle_rows, self.handle_rows)),
                                          shape=(size, size))
            if self.rotations == "implicit":
                selection = sparse.kron(selection, sparse.identity(3))
            normal = self.operator.T @ self.operator + handle_weight ** 2 * selection
            try:
                self._factors[handle_weight] = SparseCholesky(normal)
            except NotPositiveDefinite:
                raise ValueError("the handles do not determine the edit: its least-squares matrix is singular "
                                 "(a part of the mesh with only zero weights? try weights='uniform')") from None
            self.factorizations += 1
        return self._factors[handle_weight]

    def solve(self, targets, *, handle_weight=10.0):
        """Least-squares positions ``(V, 3)`` for the handles' ``targets`` ``(k, 3)``; ``handle_weight``
        weighs the handle rows against the Laplacian's (larger: handles closer to their targets)."""
        targets = check_targets(targets, len(self.handles))
        if not (np.isfinite(handle_weight) and handle_weight > 0):
            raise ValueError(f"handle_weight must be a positive number, not {handle_weight!r}")
        factor = self._factor(float(handle_weight))
        pulled = np.zeros((len(self.moving), 3))
        pulled[self.handle_rows] = handle_weight ** 2 * targets
        out = self.vertices.copy()
        if self.rotations == "none":
            rhs = self.operator.T @ self.delta[self.moving] + pulled
            out[self.moving] = factor.solve(rhs)
        else:
            out[self.moving] = factor.solve(pulled.reshape(-1)).reshape(-1, 3)
        return out
