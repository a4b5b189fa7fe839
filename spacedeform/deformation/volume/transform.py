"""A grid's linear transform between index and world space."""
import numpy as np

from ...geometry.volume import VolumeError


def affine_of(grid):
    """``(A, b)``: world = A @ index + b, for the grid's (linear) transform."""
    transform = grid.transform
    if not transform.isLinear:
        raise VolumeError(f"grid {grid.name!r} has a non-linear transform ({transform.typeName}); "
                          f"spacedeform handles linear (affine) transforms only")
    origin = np.array(transform.indexToWorld((0.0, 0.0, 0.0)), dtype=np.float64)
    columns = [np.array(transform.indexToWorld(tuple(e)), dtype=np.float64) - origin for e in np.eye(3)]
    matrix = np.stack(columns, axis=1)
    if not np.isfinite(matrix).all() or abs(np.linalg.det(matrix)) < 1e-300:
        raise VolumeError(f"grid {grid.name!r} has a singular transform")
    return matrix, origin


class IndexTransform:
    """``to_world`` and ``to_index`` for a grid's linear transform; ``inverse`` is A^-1 (world to index)."""

    def __init__(self, grid):
        self.matrix, self.origin = affine_of(grid)
        self.inverse = np.linalg.inv(self.matrix)

    def to_index(self, world):
        return (world - self.origin) @ self.inverse.T

    def to_world(self, index):
        return index @ self.matrix.T + self.origin
