"""The face vectors of Green coordinates' deformation: posed unit normals times stretch factors
(Lipman, Levin, Cohen-Or, "Green coordinates", SIGGRAPH 2008, eq. 5)."""
import numpy as np


def stretched_face_normals(cage, posed_vertices):
    """``s_j n'_j`` per face ``(F, 3)``: the posed unit normals times the paper's stretch factors.

    s_j = sqrt(|u'|^2 |v|^2 - 2 (u'.v')(u.v) + |v'|^2 |u|^2) / (sqrt(8) area_j), with u, v the rest
    edge vectors v1 - v0, v2 - v0 of face j and u', v' the posed ones (Lipman et al. 2008, eq. 5).
    """
    rest = cage.vertices[cage.triangles]
    posed = np.asarray(posed_vertices, dtype=np.float64)[cage.triangles]
    u, v = rest[:, 1] - rest[:, 0], rest[:, 2] - rest[:, 0]
    u2, v2 = posed[:, 1] - posed[:, 0], posed[:, 2] - posed[:, 0]

    def dot(a, b):
        return np.einsum("ij,ij->i", a, b)

    area = 0.5 * np.linalg.norm(np.cross(u, v), axis=1)
    stretch = np.sqrt(np.maximum(dot(u2, u2) * dot(v, v) - 2 * dot(u2, v2) * dot(u, v) + dot(v2, v2) * dot(u, u),
                                 0.0)) / (np.sqrt(8.0) * area)
    normal = np.cross(u2, v2)
    length = np.linalg.norm(normal, axis=1, keepdims=True)
    return stretch[:, None] * normal / np.where(length > 0, length, 1.0)
