"""The rest-side work of a grid's deformation: what depends on the input grid and the rest cage only,
done once and reused for every pose of an animation."""
import numpy as np

from ...mesh.queries import inside_cage
from .inside import count_outside
from .keys import CORNERS, LEAF
from .region import Content, occupied_leaves


class RestWork:
    """One grid's occupied leaves, their corners and centres (world space), its :class:`~.region.Content`,
    the count of its active voxels outside the rest cage, and the states of the inside test's boxes
    (:func:`~.inside.inside_rest_cage`), for a rest cage.

    Parameters
    ----------
    grid : pyopenvdb.FloatGrid or pyopenvdb.Vec3SGrid
    kind : {"float", "vec3s"}
    background : ndarray of float64
    transform : IndexTransform
    cage : Cage
        The rest cage.
    """

    def __init__(self, grid, kind, background, transform, cage):
        self.grid, self.cage_hash = grid, cage.hash()
        leaves = occupied_leaves(grid)
        self.leaves = leaves
        corner_index = (leaves[:, None, :] + CORNERS[None] * LEAF - 0.5).reshape(-1, 3)
        corner_keys, corner_inverse = np.unique(corner_index, axis=0, return_inverse=True)
        self.corner_world = transform.to_world(corner_keys)
        self.corner_inverse = corner_inverse.reshape(-1)
        self.centre_world = transform.to_world(leaves + (LEAF - 1) / 2.0)
        self.content = Content(grid, kind, leaves, background)
        self.active_outside_cage = 0
        if len(leaves):
            corner_inside = inside_cage(self.corner_world, cage)[self.corner_inverse].reshape(-1, 8)
            partial = np.flatnonzero(~corner_inside.all(axis=1))
            if partial.size:
                self.active_outside_cage = count_outside(grid, kind, leaves[partial], background,
                                                         transform.to_world, cage)
        self.boxes = {}

    def serves(self, grid, cage):
        """Whether this is the work of ``grid`` (the same object) with the rest cage ``cage``."""
        return grid is self.grid and cage.hash() == self.cage_hash
