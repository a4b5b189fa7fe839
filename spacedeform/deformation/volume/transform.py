"""A grid's linear transform between index and world space."""
import numpy as np

from ...geometry.volume import affine_of


class IndexTransform:
    """``to_world`` and ``to_index`` for a grid's linear transform; ``inverse`` is A^-1 (world to index)."""

    def __init__(self, grid):
        self.matrix, self.origin = affine_of(grid)
        self.inverse = np.linalg.inv(self.matrix)

    def to_index(self, world):
        return (world - self.origin) @ self.inverse.T

    def to_world(self, index):
        return index @ self.matrix.T + self.origin
