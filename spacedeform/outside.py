"""Points outside the cage, for the methods defined only inside it (harmonic, positive mean value).

One implementation of the inside test and of the ``outside=`` policies, shared by those methods:

``"error"`` (the default)
    Raise a ``ValueError`` that counts the outside points and locates the first of them.
``"fixed"``
    Outside points do not move: their weight rows are zero and the deformation leaves them at
    their rest position (:class:`AnchoredCoordinates`; a binding file records the policy and its
    ``inside`` mask, and :meth:`Binding.apply` uses the geometry's own points). Cheap, but the
    deformation is discontinuous across the cage surface.
``"mvc"``
    Outside points get mean value coordinates (defined everywhere, with linear precision): the
    deformation is continuous across the cage wherever the inside method meets MVC on the
    surface (both interpolate the cage there), but not smooth, and the outside weights may be
    negative. Costs one MVC evaluation of the outside points.

Inside means a generalized winding number above one half (the sum of the signed solid angles of
the cage triangles over 4 pi: 1 inside, 0 outside, 1/2 on the surface), so the test is robust for
points near the surface and needs no ray parity.
"""
import numpy as np

from .coordinates import Coordinates, apply_weights

OUTSIDE_POLICIES = ("error", "fixed", "mvc")
#: NumPy winding-number evaluations per block (points x triangles).
_BLOCK = 1 << 21
#: Winding numbers this close to 1/2 from a float32 kernel are recomputed in float64.
AMBIGUOUS = 1e-3


def check_outside_policy(outside):
    """``outside`` if it is one of :data:`OUTSIDE_POLICIES`, else a ValueError."""
    if outside not in OUTSIDE_POLICIES:
        raise ValueError(f"outside must be one of {', '.join(map(repr, OUTSIDE_POLICIES))}, not {outside!r}")
    return outside


def winding_numbers(points, cage):
    """Generalized winding numbers ``(n,)`` float64 of ``points`` with respect to ``cage``."""
    points = np.asarray(points, dtype=np.float64)
    local = (points - cage.centre) / cage.scale
    vertices = (cage.vertices - cage.centre) / cage.scale
    corners = [vertices[cage.triangles[:, k]] for k in range(3)]
    out = np.empty(len(points))
    block = max(1, _BLOCK // max(1, len(cage.triangles)))
    for start in range(0, len(points), block):
        p = local[start:start + block, None, :]
        a, b, c = (corner[None] - p for corner in corners)
        la, lb, lc = (np.linalg.norm(x, axis=2) for x in (a, b, c))
        det = np.einsum("ptd,ptd->pt", a, np.cross(b, c))
        dot = lambda x, y: np.einsum("ptd,ptd->pt", x, y)  # noqa: E731
        denominator = la * lb * lc + dot(a, b) * lc + dot(a, c) * lb + dot(b, c) * la
        out[start:start + block] = 2.0 * np.arctan2(det, denominator).sum(axis=1) / (4.0 * np.pi)
    return out


def inside_cage(points, cage, *, winding=None):
    """``(n,)`` bool: which points lie inside ``cage`` (winding number above 1/2).

    ``winding``: winding numbers already computed (e.g. by a float32 kernel); those within
    :data:`AMBIGUOUS` of 1/2 are recomputed here in float64.
    """
    points = np.asarray(points, dtype=np.float64)
    if winding is None:
        winding = winding_numbers(points, cage)
    else:
        winding = np.array(winding, dtype=np.float64)
        unsure = np.flatnonzero(np.abs(winding - 0.5) < AMBIGUOUS)
        if unsure.size:
            winding[unsure] = winding_numbers(points[unsure], cage)
    return winding > 0.5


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
        from .mvc import mean_value_coordinates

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
        return points + _displacement(coordinates.weights, posed - cage.vertices)
    moved = apply_weights(coordinates.weights, cage, posed)
    fixed = ~np.asarray(coordinates.inside, dtype=bool)
    moved[fixed] = points[fixed]
    return moved


def _displacement(weights, offsets):
    return np.asarray(weights @ offsets.astype(weights.dtype), dtype=np.float64)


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
