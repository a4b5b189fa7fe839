"""Points outside the cage, for the methods defined only inside it (harmonic, positive mean value).

Implementation notes: ``docs/guide/implementation.md``.
"""
import numpy as np

from .base import Coordinates, _product, apply_weights
from .mvc import mean_value_coordinates

OUTSIDE_POLICIES = ("error", "fixed", "mvc")


def check_outside_policy(outside):
    """``outside`` if it is one of :data:`OUTSIDE_POLICIES`, else a ValueError."""
    if outside not in OUTSIDE_POLICIES:
        raise ValueError(f"outside must be one of {', '.join(map(repr, OUTSIDE_POLICIES))}, not {outside!r}")
    return outside


def outside_message(points, inside, method):
    """The ``outside="error"`` message: how many points are outside, and where the first are."""
    outside = np.flatnonzero(~inside)
    first = points[outside[0]]
    return (f"{outside.size} of {len(points)} points lie outside the cage, where {method} coordinates "
            f"are undefined: indices {outside[:10].tolist()}{' ...' if outside.size > 10 else ''} "
            f"(the first at ({first[0]:.6g}, {first[1]:.6g}, {first[2]:.6g})); pass outside='fixed' "
            f"to leave them in place or outside='mvc' to give them mean value coordinates")


def apply_outside_policy(weights, points, cage, inside, outside, method, *, dtype="float32", device=None,
                         progress=True):
    """Fill the rows of outside points of ``weights`` ``(n, V)`` (in place) by the policy.

    Raises ValueError for ``"error"`` when any point is outside; zero rows for ``"fixed"``;
    mean value coordinates for ``"mvc"``. Returns ``weights``.
    """
    check_outside_policy(outside)
    rows = np.flatnonzero(~inside)
    if rows.size == 0:
        return weights
    if outside == "error":
        raise ValueError(outside_message(points, inside, method))
    if outside == "fixed":
        weights[rows] = 0
    else:
        mvc = mean_value_coordinates(points[rows], cage, dtype=dtype, device=device, progress=progress)
        weights[rows] = np.asarray(mvc.weights, dtype=weights.dtype)
    return weights


FORMS = ("position", "displacement")


def needs_rest_points(coordinates):
    """Whether deforming ``coordinates`` needs the rest points (displacement form, fixed points)."""
    parameters = coordinates.parameters
    fixed = (parameters.get("outside") == "fixed" and coordinates.inside is not None
             and getattr(coordinates, "fixed_points", None) is None  # (those deform themselves)
             and not np.all(coordinates.inside))
    return parameters.get("form") == "displacement" or fixed


def deformed_points(coordinates, posed, points):
    """Deformed positions ``(n, 3)`` of the rest ``points`` bound by ``coordinates`` for a posed cage.

    ``form="position"`` (``coordinates.parameters``): p' = sum_i lambda_i c'_i, and points left
    fixed by ``outside="fixed"`` stay at p. ``form="displacement"``: p' = p + sum_i lambda_i
    (c'_i - c_i), exact for the rest cage and for translations even where the coordinates lack
    linear precision (fixed points have zero rows, so they stay at p too).
    """
    cage = coordinates.cage
    posed = cage.posed_vertices(posed)
    if not needs_rest_points(coordinates):
        return coordinates.deform(posed)
    points = np.asarray(points, dtype=np.float64)
    if coordinates.parameters.get("form") == "displacement":
        return points + _product(coordinates.weights, posed - cage.vertices)
    moved = apply_weights(coordinates.weights, cage, posed)
    fixed = ~np.asarray(coordinates.inside, dtype=bool)
    moved[fixed] = points[fixed]
    return moved


class AnchoredCoordinates(Coordinates):
    """Coordinates that keep their rest points, for the displacement form and for fixed points.

    ``deform(posed)`` follows ``parameters["form"]`` and ``parameters["outside"]`` as
    :func:`deformed_points` says. Everything else is a :class:`Coordinates`.
    """

    def __init__(self, weights, cage, method, parameters=None, *, rest_points, **kwargs):
        super().__init__(weights, cage, method, parameters, **kwargs)
        rest_points = np.asarray(rest_points, dtype=np.float64)
        if rest_points.shape != (weights.shape[0], 3):
            raise ValueError(f"rest_points must have shape ({weights.shape[0]}, 3), got {rest_points.shape}")
        self.rest_points = rest_points

    def deform(self, posed):
        if needs_rest_points(self):
            return deformed_points(self, posed, self.rest_points)
        return super().deform(posed)
