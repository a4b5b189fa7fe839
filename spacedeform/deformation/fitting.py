"""The posed cage whose deformation best matches target positions of bound points: the course's
cage-based reverse engineering and animation transfer (Thiery, Tierny & Boubekeur, "CageR: cage-based
reverse engineering of animated 3D shapes", Computer Graphics Forum 2012; Ben-Chen, Weber & Gotsman,
"Spatial deformation transfer", SCA 2009).

Implementation notes: ``docs/guide/implementation.md``.
"""
import numpy as np
from scipy import linalg, sparse

from ..coordinates.base import apply_weights
from ..coordinates.outside import deformed_points
from ..editing.arap import rigid_fit
from ..mesh.operators import laplacian

#: Targets whose weight rows are turned into the normal equations at once (memory: BLOCK x V float64).
BLOCK = 65_536


def fitted_pose(coordinates, points, targets, *, indices=None, smoothness=1e-3, rigid=False):
    """Posed cage vertices ``(V, 3)`` (module docstring). ``points`` are the bound geometry's rest
    points (needed where the deformation keeps them: displacement form, fixed outside points; else
    ``None`` will do); ``targets`` ``(m, 3)`` are where the points at ``indices`` (all the bound
    points when ``None``) should go."""
    if coordinates.face_weights is not None:
        raise ValueError(f"{coordinates.method} coordinates have face weights: their deformation is not linear "
                         f"in the cage vertices, so a pose cannot be fitted from them (bind with mvc, harmonic "
                         f"or pmvc)")
    if isinstance(smoothness, bool) or not (np.isfinite(smoothness) and smoothness >= 0):
        raise ValueError(f"smoothness must be a non-negative number, not {smoothness!r}")
    n = coordinates.weights.shape[0]
    indices = _target_indices(indices, n)
    targets = np.asarray(targets, dtype=np.float64)
    count = n if indices is None else len(indices)
    if targets.shape != (count, 3):
        raise ValueError(f"targets must have shape ({count}, 3), one per {'bound point' if indices is None else 'index'}, "
                         f"got {targets.shape}")
    bad = np.flatnonzero(~np.isfinite(targets).all(axis=1))
    if bad.size:
        raise ValueError(f"targets {bad[:10].tolist()} are not finite")
    cage = coordinates.cage
    weights = coordinates.weights if indices is None else coordinates.weights[indices]
    rest = deformed_points(coordinates, cage.vertices, points)
    rest = rest if indices is None else rest[indices]
    moving = np.flatnonzero(_row_sums(weights) != 0)      # points left fixed outside the cage do not pull
    if moving.size == 0:
        raise ValueError("no target point moves with the cage (all lie outside it, left fixed)")
    if moving.size < len(targets):
        weights, rest, targets = weights[moving], rest[moving], targets[moving]
    if rigid:
        image = apply_weights(weights, cage, cage.vertices)             # W C: where a rigid motion acts
        rotation, translation = rigid_fit(image, targets - rest + image)
        return cage.vertices @ rotation.T + translation
    normal, rhs = _normal_equations(weights, targets - rest)
    normal /= len(targets)
    rhs /= len(targets)
    if smoothness > 0:
        L = laplacian(cage.vertices, cage.triangles)
        normal += (smoothness / len(cage.vertices)) * (L.T @ L).toarray()
    try:
        displacement = linalg.cho_solve(linalg.cho_factor(normal), rhs)
    except linalg.LinAlgError:
        raise ValueError("the targets do not determine every cage vertex (some have no weight at the target "
                         "points): give smoothness > 0, or more targets around the cage") from None
    return cage.vertices + displacement


def _target_indices(indices, n):
    if indices is None:
        return None
    indices = np.asarray(indices)
    if indices.ndim != 1 or not np.issubdtype(indices.dtype, np.integer):
        raise ValueError(f"indices must be a 1-d sequence of point indices, got {indices.dtype} {indices.shape}")
    out = np.flatnonzero((indices < 0) | (indices >= n))
    if out.size:
        raise ValueError(f"indices {indices[out][:10].tolist()} (rows {out[:10].tolist()}) are not bound points "
                         f"(0 to {n - 1})")
    values, counts = np.unique(indices, return_counts=True)
    if np.any(counts > 1):
        raise ValueError(f"indices repeat points {values[counts > 1][:10].tolist()}")
    return indices.astype(np.int64)


def _row_sums(weights):
    return np.asarray(weights.sum(axis=1)).reshape(-1)


def _normal_equations(weights, offsets):
    """``W^T W`` ``(V, V)`` and ``W^T offsets`` ``(V, 3)`` in float64, a block of rows at a time."""
    V = weights.shape[1]
    normal, rhs = np.zeros((V, V)), np.zeros((V, 3))
    for start in range(0, weights.shape[0], BLOCK):
        block = weights[start:start + BLOCK]
        block = block.toarray() if sparse.issparse(block) else block
        block = np.asarray(block, dtype=np.float64)
        normal += block.T @ block
        rhs += block.T @ offsets[start:start + BLOCK]
    return normal, rhs
