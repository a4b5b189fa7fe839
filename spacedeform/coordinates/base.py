"""Cage coordinates of a set of points, and the deformation they define."""
import numpy as np

from ..geometry import GeometryError, check_finite
from .stretch import stretched_face_normals


def as_query_points(points, name="points"):
    """``points`` as a read-only ``(n, 3)`` float64 array, refusing other shapes and non-finite values."""
    array = np.asarray(points, dtype=np.float64)
    if array.ndim != 2 or array.shape[1] != 3:
        raise GeometryError(f"{name} must have shape (n, 3), got {array.shape}")
    check_finite(array, name)
    return array


class GradientsMissing(ValueError):
    """Jacobians were asked of coordinates computed without their gradients."""


class Coordinates:
    """Generalized barycentric coordinates of ``n`` points with respect to a cage.

    Every matrix below is ``(n, columns)``, dense (possibly a transposed view of vertex-major
    storage) or a SciPy sparse matrix.

    Attributes
    ----------
    weights : (n, V) matrix
        Vertex weights; for every method but Green's, rows sum to one.
    cage : Cage
        The rest cage the weights were computed for.
    method : str
        ``"mvc"``, ``"green"``, ...
    parameters : dict
        The method's parameters (dtype, ...), recorded in binding files.
    gradients : tuple of three (n, V) matrices, or None
        d(weights)/dx, d/dy, d/dz, when computed (``gradients=True``).
    face_weights : (n, F) matrix or None
        Green coordinates' face weights psi.
    face_gradients : tuple of three (n, F) matrices, or None
    inside : (n,) bool ndarray or None
        Which points lie inside the cage, for methods defined only there.
    fixed_points : tuple (indices, positions) or None
        Points the deformation leaves where they are (e.g. harmonic coordinates' points outside
        the cage with ``outside="fixed"``): ``indices`` (k,) int and ``positions`` (k, 3)
        float64; their weight rows are zero, ``deform`` returns ``positions`` for them and
        ``jacobians`` the identity.
    """

    def __init__(self, weights, cage, method, parameters=None, *, gradients=None, face_weights=None,
                 face_gradients=None, inside=None, fixed_points=None):
        n_vertices, n_faces = len(cage.vertices), len(cage.triangles)
        n = weights.shape[0]
        _check_shape("weights", weights, (n, n_vertices))
        if face_weights is not None:
            _check_shape("face_weights", face_weights, (n, n_faces))
        for name, matrices, columns in (("gradients", gradients, n_vertices),
                                        ("face_gradients", face_gradients, n_faces)):
            if matrices is not None:
                if len(matrices) != 3:
                    raise ValueError(f"{name} must hold three matrices (d/dx, d/dy, d/dz)")
                for matrix in matrices:
                    _check_shape(name, matrix, (n, columns))
        if inside is not None and np.shape(inside) != (n,):
            raise ValueError(f"inside must have shape ({n},), got {np.shape(inside)}")
        self.weights = weights
        self.cage = cage
        self.method = method
        self.parameters = dict(parameters or {})
        self.gradients = None if gradients is None else tuple(gradients)
        self.face_weights = face_weights
        self.face_gradients = None if face_gradients is None else tuple(face_gradients)
        self.inside = inside
        if fixed_points is not None:
            indices = np.asarray(fixed_points[0], dtype=np.int64)
            positions = np.asarray(fixed_points[1], dtype=np.float64).reshape(-1, 3)
            if len(indices) != len(positions) or (indices.size and not 0 <= indices.min() <= indices.max() < n):
                raise ValueError("fixed_points must be (indices, positions) with one position per index "
                                 f"and indices in [0, {n})")
            fixed_points = (indices, positions)
        self.fixed_points = fixed_points

    def __len__(self):
        return self.weights.shape[0]

    def __repr__(self):
        return (f"Coordinates(method={self.method!r}, points={len(self)}, cage_vertices={self.weights.shape[1]}"
                f"{', gradients' if self.gradients is not None else ''})")

    def deform(self, posed):
        """Deformed positions ``(n, 3)`` float64 of the points for a posed cage.

        ``posed`` is a :class:`Cage` or a ``(V, 3)`` array of posed vertex positions.
        """
        posed = self.cage.posed_vertices(posed)
        moved = apply_weights(self.weights, self.cage, posed)
        if self.face_weights is not None:
            moved += _product(self.face_weights, self._face_vectors(posed))
        if self.fixed_points is not None:
            moved[self.fixed_points[0]] = self.fixed_points[1]
        return moved

    def jacobians(self, posed):
        """Derivative ``(n, 3, 3)`` of the deformation at each point: ``J[p, a, b] = dx'_a / dx_b``.

        Exact (from the stored weight gradients), so it needs coordinates computed with
        ``gradients=True``.
        """
        if self.gradients is None:
            raise GradientsMissing(
                f"these {self.method} coordinates were computed without gradients; compute them with "
                f"gradients=True (spacedeform.bind(..., gradients=True), or 'spacedeform bind --gradients')")
        posed = self.cage.posed_vertices(posed)
        face_vectors = self._face_vectors(posed) if self.face_gradients is not None else None
        jacobians = jacobians_from_gradients(self.gradients, self.cage, posed, self.face_gradients, face_vectors)
        if self.fixed_points is not None:
            jacobians[self.fixed_points[0]] = np.eye(3)
        return jacobians

    def _face_vectors(self, posed):
        return stretched_face_normals(self.cage, posed)


def _check_shape(name, matrix, shape):
    if matrix.ndim != 2 or matrix.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {matrix.shape}")


def vertex_major(matrix):
    """Whether an ``(n, V)`` dense matrix is a transposed view of ``(V, n)`` storage (as the kernels write it)."""
    return isinstance(matrix, np.ndarray) and matrix.flags.f_contiguous and not matrix.flags.c_contiguous


def product(matrix, vectors, out=None):
    """``matrix @ vectors`` ``(n, 3)`` in the matrix's precision (dense or sparse ``(n, V)``, ``vectors``
    ``(V, 3)``). A vertex-major matrix is multiplied as ``vectors.T @ matrix.T``, about 4x faster; ``out``,
    reused storage: ``(3, n)`` for a vertex-major matrix, else ``(n, 3)`` (the result is then a view)."""
    vectors = vectors.astype(matrix.dtype)
    if vertex_major(matrix):
        return np.matmul(vectors.T, matrix.T, out=out).T
    if not isinstance(matrix, np.ndarray):      # sparse
        if out is None:
            return matrix @ vectors
        out[...] = matrix @ vectors
        return out
    return np.matmul(matrix, vectors, out=out)


def _product(matrix, vectors):
    """:func:`product`, returned as float64."""
    return np.asarray(product(matrix, vectors), dtype=np.float64)


def jacobians_from_gradients(gradients, cage, posed_vertices, face_gradients=None, face_vectors=None):
    """``J[p, a, b] = dx'_a / dx_b`` ``(n, 3, 3)`` from weight gradients (three (n, V) matrices),
    plus Green's face terms when given. Uses ``posed - centre``: gradients of weights that sum to
    one sum to zero."""
    offsets = posed_vertices - cage.centre
    columns = [_product(g, offsets) for g in gradients]
    if face_gradients is not None:
        columns = [c + _product(g, face_vectors) for c, g in zip(columns, face_gradients)]
    return np.stack(columns, axis=2)


def apply_weights(weights, cage, posed_vertices):
    """``weights @ posed_vertices``, in the weights' precision, about the rest cage's centre.

    Offsetting by the rest cage's centre keeps georeferenced coordinates (values of 1e5 and more)
    exact to the weights' precision relative to the cage's size: rows sum to one, so
    ``W @ P = c + W @ (P - c)``.
    """
    return _product(weights, posed_vertices - cage.centre) + cage.centre
