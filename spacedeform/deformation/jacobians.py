"""What the Jacobian J of a deformation gives the geometry: exact normals, transformed vectors,
and a per-point distortion measure."""
import numpy as np

from ..geometry import GeometryError, PointCloud, TriangleMesh

#: Scalar attributes written by ``distortion=True``.
DISTORTION_ATTRIBUTES = ("jacobian_det", "distortion")


#: Points per block of :func:`transformed_normals` (its temporaries stay in the cache).
NORMAL_BLOCK = 8192


def transformed_normals(jacobians, normals):
    """Normals carried exactly by the deformation: cof(J) n, normalised (cof(J) = det(J) J^-T).

    ``jacobians`` ``(n, 3, 3)`` is read entry by entry as ``(n,)`` views, by the cyclic cofactor formula
    ``cof_ia = J_(i+1)(a+1) J_(i+2)(a+2) - J_(i+1)(a+2) J_(i+2)(a+1)``, in blocks of ``NORMAL_BLOCK`` points:
    a Jacobian array stored entry-major (``np.empty((3, 3, n)).transpose(2, 0, 1)``, as
    :meth:`Binding.apply_sequence` keeps it) is read in contiguous rows; any layout gives the same values."""
    out = np.empty((len(normals), 3))
    for start in range(0, len(normals), NORMAL_BLOCK):
        block = slice(start, start + NORMAL_BLOCK)
        j = [[jacobians[block, i, a] for a in range(3)] for i in range(3)]
        n = [normals[block, a] for a in range(3)]
        carried = [sum(n[a] * (j[(i + 1) % 3][(a + 1) % 3] * j[(i + 2) % 3][(a + 2) % 3]
                               - j[(i + 1) % 3][(a + 2) % 3] * j[(i + 2) % 3][(a + 1) % 3]) for a in range(3))
                   for i in range(3)]
        length = np.sqrt(carried[0] * carried[0] + carried[1] * carried[1] + carried[2] * carried[2])
        scale = np.where(length > 0, length, 1.0)
        for i in range(3):
            out[block, i] = np.where(length > 0, carried[i] / scale, n[i])
    return out


def distortion_measures(jacobians):
    """``det J`` (volume change; negative where the deformation folds) and ``s_max / s_min``, the
    ratio of J's extreme singular values (1 for a similarity, growing with anisotropic stretch)."""
    singular = np.linalg.svd(jacobians, compute_uv=False)
    ratio = singular[:, 0] / np.maximum(singular[:, -1], np.finfo(float).tiny)
    return np.linalg.det(jacobians), ratio


class DerivedAttributes:
    """Per-point results of the Jacobian for one geometry, filled chunk by chunk.

    Parameters
    ----------
    geometry : PointCloud, TriangleMesh, PolygonSoup or ndarray
    vectors : sequence of str
        Names of ``(n, 3)`` attributes (point-cloud attributes, mesh vertex attributes) that are
        vectors, transformed by J (e.g. a velocity).
    distortion : bool
        Add the scalar attributes of :data:`DISTORTION_ATTRIBUTES`.
    """

    def __init__(self, geometry, vectors=(), distortion=False):
        self.attributes = _attributes_of(geometry)
        n = len(getattr(geometry, "points", geometry))
        if (vectors or distortion) and self.attributes is None:
            raise GeometryError(f"vector attributes and distortion need a point cloud or a triangle mesh, "
                                f"not a {type(geometry).__name__}")
        for name in vectors:
            if self.attributes is None or name not in self.attributes:
                raise GeometryError(f"no vector attribute {name!r} to transform; the geometry has "
                                    f"{sorted(self.attributes or [])}")
            if np.shape(self.attributes[name]) != (n, 3):
                raise GeometryError(f"attribute {name!r} has shape {np.shape(self.attributes[name])}, "
                                    f"a vector attribute needs ({n}, 3)")
        self.normals = getattr(geometry, "normals", None) if isinstance(geometry, PointCloud) else None
        self.vectors = {name: np.empty((n, 3)) for name in vectors}
        self.new_normals = None if self.normals is None else np.empty((n, 3))
        self.distortion = {name: np.empty(n) for name in DISTORTION_ATTRIBUTES} if distortion else {}

    @property
    def needed(self):
        """Whether anything here needs the Jacobian."""
        return bool(self.vectors or self.distortion or self.new_normals is not None)

    @property
    def needs_jacobian(self):
        """Whether something was asked for that only the Jacobian gives (not the normals)."""
        return bool(self.vectors or self.distortion)

    def add(self, rows, jacobians):
        """Fill the results of points ``rows`` (a slice) from their Jacobians."""
        if self.new_normals is not None:
            self.new_normals[rows] = transformed_normals(jacobians, self.normals[rows])
        for name, out in self.vectors.items():
            out[rows] = np.einsum("pab,pb->pa", jacobians, self.attributes[name][rows])
        if self.distortion:
            det, ratio = distortion_measures(jacobians)
            self.distortion["jacobian_det"][rows] = det
            self.distortion["distortion"][rows] = ratio

    def moved(self, geometry, new_points, *, exact_normals):
        """``geometry`` at ``new_points`` with the results attached (exact normals when filled)."""
        if not hasattr(geometry, "moved"):
            return new_points
        if isinstance(geometry, PointCloud):
            result = geometry.moved(new_points, normals=self.new_normals if exact_normals else None)
        else:
            result = geometry.moved(new_points)
        target = _attributes_of(result)
        for name, values in list(self.vectors.items()) + list(self.distortion.items()):
            target[name] = values.astype(self.attributes[name].dtype) if name in self.vectors else values
        return result


def _attributes_of(geometry):
    if isinstance(geometry, PointCloud):
        return geometry.attributes
    if isinstance(geometry, TriangleMesh):
        return geometry.vertex_attributes
    return None
