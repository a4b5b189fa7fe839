"""Tetrahedral meshes, for volume ARAP: ``TetMesh(vertices, tets)``."""
import copy

import numpy as np

from .kinds import GeometryError, check_finite

#: A tetrahedron is degenerate when its volume is at most this times the bounding-box diagonal cubed.
DEGENERATE_VOLUME = 1e-15


def signed_volumes(vertices, tets):
    """``(T,)`` signed volumes of the tetrahedra (positive when (b - a, c - a, d - a) is right-handed)."""
    a, b, c, d = (vertices[tets[:, k]] for k in range(4))
    return np.einsum("ij,ij->i", b - a, np.cross(c - a, d - a)) / 6.0


class TetMesh:
    """A tetrahedral mesh: ``vertices`` ``(V, 3)`` float64 and ``tets`` ``(T, 4)`` int64, each
    tetrahedron positively oriented (those given the other way round are reordered, so that every
    signed volume is positive), plus per-vertex attributes kept as they are.

    Tetrahedra with indices out of range, repeated vertices or no volume are refused by index.
    """

    def __init__(self, vertices, tets, *, vertex_attributes=None, source=None):
        vertices = np.array(vertices, dtype=np.float64)
        tets = np.array(tets)
        if vertices.ndim != 2 or vertices.shape[1] != 3:
            raise GeometryError(f"vertices must have shape (V, 3), got {vertices.shape}")
        check_finite(vertices, "vertices")
        if tets.ndim != 2 or tets.shape[1] != 4 or tets.dtype.kind not in "iu" or len(tets) == 0:
            raise GeometryError(f"tets must be a non-empty (T, 4) array of vertex indices, got {tets.dtype} "
                                f"{tets.shape}")
        tets = tets.astype(np.int64)
        out = np.flatnonzero(((tets < 0) | (tets >= len(vertices))).any(axis=1))
        if out.size:
            raise GeometryError(f"{out.size} tetrahedra with vertex indices out of range [0, {len(vertices)}): "
                                f"{out[:10].tolist()}")
        volume = signed_volumes(vertices, tets)
        used = vertices[np.unique(tets)]
        size = float(np.linalg.norm(used.max(axis=0) - used.min(axis=0)))
        with np.errstate(over="ignore"):            # a huge mesh: every tetrahedron is then below inf
            flat = np.flatnonzero(np.abs(volume) <= DEGENERATE_VOLUME * np.float64(max(size, np.finfo(float).tiny)) ** 3)
        if flat.size:
            raise GeometryError(f"{flat.size} degenerate tetrahedra (no volume or a repeated vertex): "
                                f"{flat[:10].tolist()}")
        inverted = volume < 0
        tets[inverted] = tets[inverted][:, [0, 2, 1, 3]]
        self.vertices = vertices
        self.tets = tets
        self.vertex_attributes = {name: np.array(value, copy=True)
                                  for name, value in (vertex_attributes or {}).items()}
        self.source = source

    @property
    def points(self):
        return self.vertices

    def __len__(self):
        return len(self.vertices)

    def __repr__(self):
        return f"TetMesh({len(self.vertices)} vertices, {len(self.tets)} tetrahedra)"

    def volume(self):
        """The total volume."""
        return float(signed_volumes(self.vertices, self.tets).sum())

    def boundary_triangles(self):
        """``(B, 3)`` the faces that belong to one tetrahedron only, oriented outwards."""
        faces = self.tets[:, [[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]]].reshape(-1, 3)
        _, first, counts = np.unique(np.sort(faces, axis=1), axis=0, return_index=True, return_counts=True)
        return faces[np.sort(first[counts == 1])]

    def moved(self, new_points):
        """A copy with the vertices replaced, tetrahedra and attributes kept."""
        new_points = np.array(new_points, dtype=np.float64)
        if new_points.shape != self.vertices.shape:
            raise GeometryError(f"new points must have shape {self.vertices.shape}, got {new_points.shape}")
        out = copy.copy(self)
        out.vertices = new_points
        return out
