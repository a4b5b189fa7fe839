"""Cage coordinates of a set of points, and the deformation they define."""
import numpy as np

from .geometry import GeometryError, check_finite


def as_query_points(points, name="points"):
    """``points`` as a read-only ``(n, 3)`` float64 array, refusing other shapes and non-finite values."""
    array = np.asarray(points, dtype=np.float64)
    if array.ndim != 2 or array.shape[1] != 3:
        raise GeometryError(f"{name} must have shape (n, 3), got {array.shape}")
    check_finite(array, name)
    return array


class Coordinates:
    """Generalized barycentric coordinates of ``n`` points with respect to a cage.

    Attributes
    ----------
    weights : (n, V) ndarray
        One row per point, one column per cage vertex; rows sum to one.
    cage : Cage
        The rest cage the weights were computed for.
    method : str
        ``"mvc"``, ...
    parameters : dict
        The method's parameters (dtype, ...), recorded in binding files.
    """

    def __init__(self, weights, cage, method, parameters=None):
        if weights.ndim != 2 or weights.shape[1] != len(cage.vertices):
            raise ValueError(f"weights must have shape (n, {len(cage.vertices)}), got {weights.shape}")
        self.weights = weights
        self.cage = cage
        self.method = method
        self.parameters = dict(parameters or {})

    def __len__(self):
        return self.weights.shape[0]

    def __repr__(self):
        return f"Coordinates(method={self.method!r}, points={len(self)}, cage_vertices={self.weights.shape[1]})"

    def deform(self, posed):
        """Deformed positions ``(n, 3)`` float64 of the points for a posed cage.

        ``posed`` is a :class:`Cage` or a ``(V, 3)`` array of posed vertex positions.
        """
        return apply_weights(self.weights, self.cage, self.cage.posed_vertices(posed))


def apply_weights(weights, cage, posed_vertices):
    """``weights @ posed_vertices``, in the weights' precision, about the rest cage's centre.

    Offsetting by the rest cage's centre keeps georeferenced coordinates (values of 1e5 and more)
    exact to the weights' precision relative to the cage's size: rows sum to one, so
    ``W @ P = c + W @ (P - c)``.
    """
    centre = cage.centre
    offsets = (posed_vertices - centre).astype(weights.dtype)
    return weights @ offsets + centre
