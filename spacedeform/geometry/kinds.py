"""Geometry kinds that a cage deforms: point clouds, triangle meshes and polygon soups.

Implementation notes: ``docs/guide/implementation.md``.
"""
import copy

import numpy as np

from .normals import face_normals, transported_normals, vertex_normals

__all__ = ["GeometryError", "check_finite", "PointCloud", "TriangleMesh", "PolygonSoup", "fan_triangulate"]


class GeometryError(ValueError):
    """Bad geometry: wrong shapes, non-finite coordinates, indices out of range."""


def check_finite(points, name="points"):
    """Raise :class:`GeometryError` if ``points`` holds a NaN or an infinity.

    Parameters
    ----------
    points : ndarray
        Any array; rows (first axis) with a non-finite entry are reported.
    name : str
        The parameter name used in the message.

    Returns
    -------
    points : ndarray
        The input, unchanged, so that the call can be chained.
    """
    arr = np.asarray(points)
    if arr.dtype.kind not in "fc":
        return points
    bad = ~np.isfinite(arr)
    if bad.ndim > 1:
        bad = bad.any(axis=tuple(range(1, bad.ndim)))
    if bad.any():
        idx = np.flatnonzero(bad)
        first = ", ".join(str(int(i)) for i in idx[:10])
        more = ", ..." if idx.size > 10 else ""
        raise GeometryError(
            f"{name}: {idx.size} of {bad.size} rows have non-finite coordinates "
            f"(indices {first}{more})"
        )
    return points


def _points_array(points, name, width=3):
    arr = np.array(points, dtype=np.float64, copy=True)
    if arr.ndim != 2 or arr.shape[1] != width:
        raise GeometryError(f"{name} must have shape (n, {width}), got {arr.shape}")
    check_finite(arr, name)
    return arr


def _new_points(new_points, count):
    """``new_points`` for ``moved``: a finite ``(count, 3)`` float64 copy, or a GeometryError."""
    new_points = _points_array(new_points, "new_points")
    if len(new_points) != count:
        raise GeometryError(f"new_points has {len(new_points)} rows, expected {count}")
    return new_points


def _copy_attributes(attributes, count, name):
    out = {}
    if attributes is None:
        return out
    for key, value in attributes.items():
        arr = np.array(value, copy=True)
        if arr.ndim == 0 or arr.shape[0] != count:
            raise GeometryError(
                f"{name}[{key!r}] must have {count} entries along its first axis, "
                f"got shape {arr.shape}"
            )
        out[str(key)] = arr
    return out


class PointCloud:
    """A point cloud: points, optional normals, and per-point attributes kept as they are.

    Parameters
    ----------
    points : (n, 3) array_like of float
    normals : (n, 3) array_like of float, optional
    attributes : dict of str to ndarray, optional
        Per-point arrays of any dtype with first axis ``n`` (colours, intensity,
        classification, LAS extra dimensions, ...), in file order.
    source : object, optional
        Opaque format-specific state a writer uses to write the file back losslessly.
    allow_missing : bool
        Rows with a NaN coordinate are *missing* points (an organized cloud's pixels without a
        return, as PCL writes them) rather than an error: they keep their place, are never
        deformed, and pass through every deformation unchanged. Infinities are still refused.

    Attributes
    ----------
    missing : (n,) ndarray of bool
        The missing rows (all False unless ``allow_missing``).
    """

    def __init__(self, points, normals=None, attributes=None, source=None, *, allow_missing=False):
        points = np.array(points, dtype=np.float64, copy=True)
        self.missing = (np.isnan(points).any(axis=1) if allow_missing and points.ndim == 2
                        else np.zeros(points.shape[0] if points.ndim else 0, dtype=bool))
        self._points = points
        _points_array(np.where(self.missing[:, None], 0.0, points), "points")
        n = self._points.shape[0]
        if normals is not None:
            normals = np.array(normals, dtype=np.float64, copy=True)
            _points_array(np.where(self.missing[:, None], 0.0, normals) if normals.shape[:1] == (n,) else normals,
                          "normals")
            if normals.shape[0] != n:
                raise GeometryError(f"normals has {normals.shape[0]} rows, points has {n}")
        self.normals = normals
        self.attributes = _copy_attributes(attributes, n, "attributes")
        self.source = source

    @property
    def points(self):
        """(n, 3) ndarray of float64: the query points."""
        return self._points

    def __len__(self):
        return self._points.shape[0]

    def __repr__(self):
        missing = f", missing={int(self.missing.sum())}" if self.missing.any() else ""
        return (f"PointCloud({len(self)} points{missing}, normals={self.normals is not None}, "
                f"attributes={list(self.attributes)})")

    def present_part(self):
        """The cloud without its missing rows (points, normals and attributes of the others)."""
        keep = ~self.missing
        return PointCloud(self._points[keep], normals=None if self.normals is None else self.normals[keep],
                          attributes={name: value[keep] for name, value in self.attributes.items()})

    def with_present_part(self, part):
        """This cloud with its present rows replaced by ``part`` (a :meth:`present_part`, moved): the
        missing rows keep their NaN points and their values; attributes that ``part`` adds (e.g.
        ``jacobian_det``) are NaN there (0 for integer ones)."""
        keep = ~self.missing
        points = self._points.copy()
        points[keep] = part.points
        normals = None
        if part.normals is not None:
            normals = np.full_like(points, np.nan) if self.normals is None else self.normals.copy()
            normals[keep] = part.normals
        attributes = {}
        for name, value in part.attributes.items():
            full = (self.attributes[name].copy() if name in self.attributes
                    else np.zeros((len(points),) + value.shape[1:], dtype=value.dtype))
            if name not in self.attributes and full.dtype.kind in "fc":
                full[:] = np.nan
            full[keep] = value
            attributes[name] = full
        return PointCloud(points, normals=normals, attributes=attributes, source=copy.deepcopy(self.source),
                          allow_missing=True)

    def moved(self, new_points, *, normals=None):
        """A copy with the points replaced.

        Parameters
        ----------
        new_points : (n, 3) array_like of float
        normals : (n, 3) array_like of float, optional
            Exact normals of the deformed cloud (e.g. from the deformation's Jacobian). When
            omitted and this cloud has normals, they are re-estimated from the deformed
            neighbourhoods and oriented by the local rotation; see
            :func:`transported_normals`.

        Returns
        -------
        PointCloud
        """
        if self.missing.any():   # the present rows move; the missing ones stay as they are
            keep = ~self.missing
            new_points = np.asarray(new_points, dtype=np.float64)
            if new_points.shape != self._points.shape:
                raise GeometryError(f"new_points has shape {new_points.shape}, expected {self._points.shape}")
            part = self.present_part().moved(new_points[keep],
                                             normals=None if normals is None else np.asarray(normals)[keep])
            return self.with_present_part(part)
        new_points = _new_points(new_points, len(self._points))
        if normals is None and self.normals is not None:
            normals = transported_normals(self._points, new_points, self.normals)
        return PointCloud(new_points, normals=normals, attributes=self.attributes,
                          source=copy.deepcopy(self.source))


def _as_faces(faces):
    """Faces as an (m, k) int64 array when all have k corners, else a list of int64 arrays."""
    if isinstance(faces, np.ndarray) and faces.ndim == 2:
        return np.array(faces, dtype=np.int64, copy=True)
    faces = [np.array(f, dtype=np.int64, copy=True).reshape(-1) for f in faces]
    sizes = {f.size for f in faces}
    if len(sizes) == 1:
        return np.stack(faces)
    if not faces:
        return np.zeros((0, 3), dtype=np.int64)
    return faces


def fan_triangulate(faces):
    """Fan-triangulate polygons.

    Parameters
    ----------
    faces : (m, k) ndarray or sequence of index arrays

    Returns
    -------
    triangles : (t, 3) ndarray of int64
    face_of_triangle : (t,) ndarray of int64
        Index of the face each triangle comes from.
    split : int
        Number of faces with more than 3 corners.
    """
    if isinstance(faces, np.ndarray) and faces.ndim == 2:
        m, kk = faces.shape
        if kk < 3:
            raise GeometryError(f"faces have {kk} corners, need at least 3")
        j = np.arange(1, kk - 1)
        tri = np.stack([np.repeat(faces[:, :1], kk - 2, axis=1), faces[:, j], faces[:, j + 1]],
                       axis=-1).reshape(-1, 3)
        owner = np.repeat(np.arange(m, dtype=np.int64), kk - 2)
        return tri.astype(np.int64), owner, (m if kk > 3 else 0)
    tris, owners, split = [], [], 0
    for i, f in enumerate(faces):
        if f.size < 3:
            raise GeometryError(f"face {i} has {f.size} corners, need at least 3")
        if f.size > 3:
            split += 1
        for j in range(1, f.size - 1):
            tris.append((f[0], f[j], f[j + 1]))
            owners.append(i)
    return (np.array(tris, dtype=np.int64).reshape(-1, 3),
            np.array(owners, dtype=np.int64), split)


class TriangleMesh:
    """An indexed triangle mesh, remembering the polygons the file stored.

    Parameters
    ----------
    vertices : (n, 3) array_like of float
    triangles : (m, 3) array_like of int, optional
        Fan-triangulated faces. When omitted they are made from ``faces``.
    normals : (n, 3) array_like of float, optional
        Per-vertex normals.
    vertex_attributes : dict of str to ndarray, optional
        Per-vertex arrays (first axis ``n``).
    face_attributes : dict of str to ndarray, optional
        Per-face arrays, one entry per face of ``faces`` (as stored in the file).
    faces : (f, k) array_like of int or sequence of index arrays, optional
        The polygons as stored in the file; defaults to ``triangles``.
    triangulated : int, optional
        Number of input faces with more than 3 corners that were split.
    source : object, optional
        Opaque format-specific state for writers.
    """

    def __init__(self, vertices, triangles=None, normals=None, vertex_attributes=None,
                 face_attributes=None, faces=None, triangulated=0, source=None):
        self.vertices = _points_array(vertices, "vertices")
        n = self.vertices.shape[0]
        if triangles is None and faces is None:
            raise GeometryError("a TriangleMesh needs triangles or faces")
        if triangles is None:
            faces = _as_faces(faces)
            triangles, _, triangulated = fan_triangulate(faces)
        tri = np.array(triangles, copy=True)
        if tri.size == 0:
            tri = tri.reshape(0, 3)
        if tri.ndim != 2 or tri.shape[1] != 3 or (tri.size and tri.dtype.kind not in "iu"):
            raise GeometryError(f"triangles must be an (m, 3) integer array, got {tri.shape} "
                                f"{tri.dtype}")
        self.triangles = tri.astype(np.int64)
        self.faces = self.triangles.copy() if faces is None else _as_faces(faces)
        for label, arrays in (("triangles", [self.triangles]),
                              ("faces", [self.faces] if isinstance(self.faces, np.ndarray)
                               else self.faces)):
            for arr in arrays:
                if arr.size and (arr.min() < 0 or arr.max() >= n):
                    bad = np.flatnonzero((arr < 0) | (arr >= n))
                    raise GeometryError(
                        f"{label} index vertices outside 0..{n - 1} (e.g. {arr.flat[bad[0]]})")
        if normals is not None:
            normals = _points_array(normals, "normals")
            if normals.shape[0] != n:
                raise GeometryError(f"normals has {normals.shape[0]} rows, vertices has {n}")
        self.normals = normals
        self.vertex_attributes = _copy_attributes(vertex_attributes, n, "vertex_attributes")
        self.face_attributes = _copy_attributes(face_attributes, len(self.faces),
                                                "face_attributes")
        self.triangulated = int(triangulated)
        self.source = source

    @property
    def points(self):
        """(n, 3) ndarray of float64: the vertices."""
        return self.vertices

    def __repr__(self):
        return (f"TriangleMesh({self.vertices.shape[0]} vertices, {self.triangles.shape[0]} "
                f"triangles, {len(self.faces)} faces, triangulated={self.triangulated})")

    def moved(self, new_points):
        """A copy with the vertices replaced; vertex normals recomputed (area-weighted, from
        the deformed triangles) when the mesh has normals.

        Parameters
        ----------
        new_points : (n, 3) array_like of float

        Returns
        -------
        TriangleMesh
        """
        new_points = _new_points(new_points, len(self.vertices))
        normals = None
        if self.normals is not None:
            normals = vertex_normals(new_points, self.triangles)
            # Vertices in no triangle keep their old normal.
            lonely = ~normals.any(axis=1)
            normals[lonely] = self.normals[lonely]
        return TriangleMesh(new_points, self.triangles, normals=normals,
                            vertex_attributes=self.vertex_attributes,
                            face_attributes=self.face_attributes, faces=self.faces,
                            triangulated=self.triangulated, source=copy.deepcopy(self.source))


class PolygonSoup:
    """Unindexed triangles: non-manifold, several components, duplicated corners all fine.

    Parameters
    ----------
    corners : (m, 3, 3) array_like of float
        The three corners of every triangle.
    face_attributes : dict of str to ndarray, optional
        Per-triangle arrays (first axis ``m``).
    source : object, optional
        Opaque format-specific state for writers.

    Face normals (e.g. for STL) are not stored: writers recompute them from the corners.
    """

    def __init__(self, corners, face_attributes=None, source=None):
        c = np.array(corners, dtype=np.float64, copy=True)
        if c.size == 0:
            c = c.reshape(0, 3, 3)
        if c.ndim != 3 or c.shape[1:] != (3, 3):
            raise GeometryError(f"corners must have shape (m, 3, 3), got {c.shape}")
        check_finite(c.reshape(-1, 3), "corners")
        self.corners = c
        self.face_attributes = _copy_attributes(face_attributes, c.shape[0], "face_attributes")
        self.source = source

    @property
    def points(self):
        """(3 m, 3) ndarray of float64: every corner, triangle by triangle."""
        return self.corners.reshape(-1, 3)

    @property
    def face_normals(self):
        """(m, 3) ndarray of float64: unit normals of the triangles."""
        return face_normals(self.corners)

    def __len__(self):
        return self.corners.shape[0]

    def __repr__(self):
        return f"PolygonSoup({self.corners.shape[0]} triangles)"

    def moved(self, new_points):
        """A copy with the corners replaced by ``new_points`` reshaped to ``(m, 3, 3)``."""
        new_points = _new_points(new_points, 3 * self.corners.shape[0])
        return PolygonSoup(new_points.reshape(-1, 3, 3), face_attributes=self.face_attributes,
                           source=copy.deepcopy(self.source))
