"""Operators on triangle meshes for the surface deformers: the mesh arrays, per-edge weights
(cotangent or uniform) and the Laplacian they make.

Implementation notes: ``docs/guide/implementation.md``.
"""
import numpy as np
from scipy import sparse

from ..geometry import GeometryError, TriangleMesh

#: Edge weightings of the surface deformers.
WEIGHTS = ("cotangent", "uniform")
#: A triangle is degenerate when its area is at most this times the squared bounding-box diagonal.
DEGENERATE_AREA = 1e-14


def mesh_arrays(mesh):
    """``(vertices (V, 3) float64, triangles (F, 3) int64)`` of a TriangleMesh, a Cage (anything
    with ``vertices`` and ``triangles``) or a ``(vertices, triangles)`` pair; refuses bad shapes,
    non-finite coordinates, indices out of range and degenerate triangles, naming them."""
    if isinstance(mesh, TriangleMesh) or (hasattr(mesh, "vertices") and hasattr(mesh, "triangles")):
        vertices, triangles = mesh.vertices, mesh.triangles
    else:
        try:
            vertices, triangles = mesh
        except (TypeError, ValueError):
            raise TypeError("mesh must be a TriangleMesh, a Cage or a (vertices, triangles) pair, "
                            f"not {type(mesh).__name__}") from None
    vertices = np.array(vertices, dtype=np.float64)
    triangles = np.array(triangles)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise GeometryError(f"vertices must have shape (V, 3), got {vertices.shape}")
    if triangles.ndim != 2 or triangles.shape[1] != 3 or triangles.dtype.kind not in "iu":
        raise GeometryError(f"triangles must be an (F, 3) array of vertex indices, got {triangles.dtype} "
                            f"{triangles.shape}")
    triangles = triangles.astype(np.int64)
    if len(triangles) == 0:
        raise GeometryError("the mesh has no triangles")
    bad = np.flatnonzero(~np.isfinite(vertices).all(axis=1))
    if bad.size:
        raise GeometryError(f"{bad.size} vertices with non-finite coordinates: {bad[:10].tolist()}")
    out = np.flatnonzero(((triangles < 0) | (triangles >= len(vertices))).any(axis=1))
    if out.size:
        raise GeometryError(f"{out.size} triangles with vertex indices out of range [0, {len(vertices)}): "
                            f"{out[:10].tolist()}")
    corners = vertices[triangles]
    area = 0.5 * np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
    used = vertices[np.unique(triangles)]
    size2 = float(np.sum((used.max(axis=0) - used.min(axis=0)) ** 2))
    degenerate = np.flatnonzero(area <= DEGENERATE_AREA * max(size2, np.finfo(float).tiny))
    if degenerate.size:
        raise GeometryError(f"{degenerate.size} degenerate triangles (zero area or a repeated vertex): "
                            f"{degenerate[:10].tolist()}")
    return vertices, triangles


def half_edge_weights(vertices, triangles, weights="cotangent"):
    """``(F, 3)`` weight of the edge opposite each corner in its triangle: ``cot / 2`` clamped at
    zero (``"cotangent"``) or ``1 / 2`` (``"uniform"``: an interior edge, in two triangles, weighs 1)."""
    if weights not in WEIGHTS:
        raise ValueError(f"weights must be one of {WEIGHTS}, not {weights!r}")
    if weights == "uniform":
        return np.full(triangles.shape, 0.5)
    corners = vertices[triangles]
    out = np.empty(triangles.shape)
    for k in range(3):
        u = corners[:, (k + 1) % 3] - corners[:, k]
        v = corners[:, (k + 2) % 3] - corners[:, k]
        out[:, k] = 0.5 * np.einsum("ij,ij->i", u, v) / np.linalg.norm(np.cross(u, v), axis=1)
    return np.maximum(out, 0.0)


def triangle_edges(triangles):
    """``(F, 3, 2)``: the edge opposite each corner, as (from, to) vertex indices."""
    return np.stack([triangles[:, [1, 2]], triangles[:, [2, 0]], triangles[:, [0, 1]]], axis=1)


def laplacian(vertices, triangles, weights="cotangent"):
    """The ``(V, V)`` symmetric positive semi-definite Laplacian ``L = sum_edges w_ij (e_i - e_j)(e_i - e_j)^T``
    (CSR), so that ``(L x)_i = sum_j w_ij (x_i - x_j)``: minus libigl's ``cotmatrix`` (clamped)."""
    w = half_edge_weights(vertices, triangles, weights).reshape(-1)
    edges = triangle_edges(triangles).reshape(-1, 2)
    return incidence(edges, len(vertices)).T @ sparse.diags(w) @ incidence(edges, len(vertices))


def incidence(edges, n_vertices):
    """``(E, V)`` sparse matrix with +1 at each edge's first vertex and -1 at its second (``D x`` is
    the edge vectors ``x_a - x_b``)."""
    rows = np.repeat(np.arange(len(edges)), 2)
    values = np.tile([1.0, -1.0], len(edges))
    return sparse.csr_matrix((values, (rows, np.asarray(edges).reshape(-1))), shape=(len(edges), n_vertices))


#: The six edges of a tetrahedron (a, b, c, d), and for each the opposite edge.
TET_EDGES = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]])
TET_OPPOSITE = np.array([[2, 3], [1, 3], [1, 2], [0, 3], [0, 2], [0, 1]])


def tet_edge_weights(vertices, tets, weights="cotangent"):
    """``(T, 6)`` weight of each edge of each tetrahedron (order of :data:`TET_EDGES`): the volume
    cotangent weight ``|e_opposite| cot(dihedral angle at the opposite edge) / 6`` clamped at zero
    (``"cotangent"``; 28 % of the edges of a typical tetrahedralised scan are negative), or ``1 / 6``."""
    if weights not in WEIGHTS:
        raise ValueError(f"weights must be one of {WEIGHTS}, not {weights!r}")
    if weights == "uniform":
        return np.full((len(tets), 6), 1.0 / 6.0)
    corners = vertices[tets]                                           # (T, 4, 3)
    out = np.empty((len(tets), 6))
    for k, ((i, j), (c, d)) in enumerate(zip(TET_EDGES, TET_OPPOSITE)):
        axis = corners[:, d] - corners[:, c]
        length = np.linalg.norm(axis, axis=1)
        unit = axis / length[:, None]
        # the two faces at the opposite edge (c, d) hold i and j: the dihedral angle between them
        u = corners[:, i] - corners[:, c]
        v = corners[:, j] - corners[:, c]
        u -= np.einsum("ij,ij->i", u, unit)[:, None] * unit
        v -= np.einsum("ij,ij->i", v, unit)[:, None] * unit
        cotangent = np.einsum("ij,ij->i", u, v) / np.linalg.norm(np.cross(u, v), axis=1)
        out[:, k] = length * cotangent / 6.0
    return np.maximum(out, 0.0)


def cell_edges(cells):
    """``(C, k, 2)`` the edges of each cell: the 3 of a triangle (opposite each corner) or the 6 of a
    tetrahedron (:data:`TET_EDGES`)."""
    return triangle_edges(cells) if cells.shape[1] == 3 else cells[:, TET_EDGES]
