"""Simple procedural shapes: icospheres (benchmark cages) and uniform points in a ball (queries)."""
import numpy as np

__all__ = ["icosphere", "uniform_ball"]


def _icosahedron():
    phi = (1.0 + 5.0 ** 0.5) / 2.0
    vertices = np.array(
        [
            [-1, phi, 0], [1, phi, 0], [-1, -phi, 0], [1, -phi, 0],
            [0, -1, phi], [0, 1, phi], [0, -1, -phi], [0, 1, -phi],
            [phi, 0, -1], [phi, 0, 1], [-phi, 0, -1], [-phi, 0, 1],
        ],
        dtype=np.float64,
    )
    triangles = np.array(
        [
            [0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11],
            [1, 5, 9], [5, 11, 4], [11, 10, 2], [10, 7, 6], [7, 1, 8],
            [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9],
            [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1],
        ],
        dtype=np.int64,
    )
    return vertices / np.linalg.norm(vertices, axis=1, keepdims=True), triangles


def _subdivide(vertices, triangles):
    """Split every triangle into four, sharing one new vertex per undirected edge."""
    n = len(vertices)
    a, b, c = triangles[:, 0], triangles[:, 1], triangles[:, 2]
    # the three edges of every face, in face order: (a,b), (b,c), (c,a)
    edges = np.stack([np.stack([a, b], 1), np.stack([b, c], 1), np.stack([c, a], 1)], 1).reshape(-1, 2)
    unique, inverse = np.unique(np.sort(edges, axis=1), axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    midpoints = 0.5 * (vertices[unique[:, 0]] + vertices[unique[:, 1]])
    midpoints /= np.linalg.norm(midpoints, axis=1, keepdims=True)
    mid = (inverse + n).reshape(-1, 3)  # mid[:, 0] on ab, mid[:, 1] on bc, mid[:, 2] on ca
    ab, bc, ca = mid[:, 0], mid[:, 1], mid[:, 2]
    new_triangles = np.concatenate(
        [
            np.stack([a, ab, ca], 1),
            np.stack([b, bc, ab], 1),
            np.stack([c, ca, bc], 1),
            np.stack([ab, bc, ca], 1),
        ]
    )
    return np.concatenate([vertices, midpoints]), new_triangles.astype(np.int64)


def icosphere(subdivisions=1, radius=1.0):
    """A closed, outward-oriented triangulated sphere made by subdividing an icosahedron.

    Parameters
    ----------
    subdivisions : int
        Number of 1-to-4 subdivisions: 0, 1, 2, 3 give 12, 42, 162, 642 vertices
        (``10 * 4**subdivisions + 2``) and ``20 * 4**subdivisions`` triangles.
    radius : float
        Radius of the sphere (every vertex lies on it); centred at the origin.

    Returns
    -------
    vertices : (V, 3) ndarray of float64
    triangles : (F, 3) ndarray of int64
        Counter-clockwise seen from outside (outward normals, positive signed volume).
    """
    if isinstance(subdivisions, bool) or not isinstance(subdivisions, (int, np.integer)):
        raise TypeError(f"subdivisions must be an integer, got {type(subdivisions).__name__}")
    if subdivisions < 0 or subdivisions > 8:
        raise ValueError(f"subdivisions must be between 0 and 8, got {subdivisions}")
    radius = float(radius)
    if not np.isfinite(radius) or radius <= 0:
        raise ValueError(f"radius must be a positive finite number, got {radius}")
    vertices, triangles = _icosahedron()
    for _ in range(int(subdivisions)):
        vertices, triangles = _subdivide(vertices, triangles)
    # orientation safeguard: every face normal must point away from the centre
    v0, v1, v2 = (vertices[triangles[:, k]] for k in range(3))
    inward = np.einsum("ij,ij->i", np.cross(v1 - v0, v2 - v0), v0 + v1 + v2) < 0
    triangles[inward] = triangles[inward][:, ::-1]
    return np.ascontiguousarray(vertices * radius), np.ascontiguousarray(triangles, dtype=np.int64)


def uniform_ball(n, radius=1.0, seed=0):
    """``n`` points drawn uniformly inside the ball of ``radius`` centred at the origin.

    Parameters
    ----------
    n : int
        Number of points.
    radius : float
        Radius of the ball.
    seed : int or numpy.random.Generator
        Seed of the generator; the same seed gives the same points.

    Returns
    -------
    points : (n, 3) ndarray of float64
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
        raise ValueError(f"n must be a non-negative integer, got {n!r}")
    radius = float(radius)
    if not np.isfinite(radius) or radius <= 0:
        raise ValueError(f"radius must be a positive finite number, got {radius}")
    rng = np.random.default_rng(seed)
    directions = rng.standard_normal((int(n), 3))
    norms = np.linalg.norm(directions, axis=1, keepdims=True)
    norms[norms == 0] = 1.0
    directions /= norms
    radii = radius * rng.random((int(n), 1)) ** (1.0 / 3.0)
    return directions * radii
