"""Stage 1: the active region, the input's leaves and tiles and where it holds content."""
import numpy as np

from ...geometry.volume import VolumeError
from .keys import BLOCK, CELL, CORNERS, LEAF, in_sorted, linear_keys


def occupied_leaves(grid):
    """Origins ``(n, 3)`` int64 of the grid's leaf-sized blocks that hold a leaf node or an active tile.

    One accessor probe per internal node of the second level (128³ voxels) inside the active
    bounding box, and one per leaf position inside the nodes that have children.
    """
    dims = grid.nodeLog2Dims()
    leaf = 1 << dims[-1]
    if leaf != LEAF or len(dims) < 2:
        raise VolumeError(f"grid {grid.name!r} has tree configuration {dims}; spacedeform handles 5-4-3 trees")
    node = leaf << dims[-2]
    if grid.activeVoxelCount() == 0:
        return np.zeros((0, 3), dtype=np.int64)
    lo, hi = (np.array(c, dtype=np.int64) for c in grid.evalActiveVoxelBoundingBox())
    accessor = grid.getConstAccessor()
    node_lo, node_hi = np.floor_divide(lo, node) * node, np.floor_divide(hi, node) * node
    steps = np.arange(0, node, leaf)
    inner = np.stack(np.meshgrid(steps, steps, steps, indexing="ij"), axis=-1).reshape(-1, 3)
    origins = []
    for i in range(node_lo[0], node_hi[0] + 1, node):
        for j in range(node_lo[1], node_hi[1] + 1, node):
            for k in range(node_lo[2], node_hi[2] + 1, node):
                depth = accessor.getValueDepth((i, j, k))
                if depth <= 1:  # background, or a tile covering the whole node (or more)
                    if depth >= 0 and accessor.isValueOn((i, j, k)):
                        origins.append(np.array([i, j, k]) + inner)
                    continue
                keep = []
                for offset in inner:
                    ijk = (int(i + offset[0]), int(j + offset[1]), int(k + offset[2]))
                    d = accessor.getValueDepth(ijk)
                    if d == 3 or (d >= 0 and accessor.isValueOn(ijk)):
                        keep.append(ijk)
                if keep:
                    origins.append(np.array(keep, dtype=np.int64))
    if not origins:
        return np.zeros((0, 3), dtype=np.int64)
    origins = np.concatenate(origins).astype(np.int64)
    # clip to the active bounding box (tiles may extend past it)
    inside = np.all((origins + leaf > lo) & (origins <= hi), axis=1)
    return origins[inside]


#: Dilation (voxels) of the input's content for the per-voxel support test: the trilinear support
#: (1 voxel) plus 1 voxel for the error of the interpolated first guess (about 0.01 voxel here).
SUPPORT_MARGIN = 2


class Content:
    """Where the input holds values other than the background (active or not, voxels or tiles),
    from dense copies of ``BLOCK``-sized pieces of the tree around the occupied leaves (one copy
    per piece, not per leaf): ``blocks``, the sorted linear keys of the ``CELL``-voxel blocks with
    content, and ``supports(points)``, whether a point's nearest voxel lies within
    ``SUPPORT_MARGIN`` voxels (per axis) of content, held as one dense boolean piece of ``BLOCK^3``
    per piece that has any (sparse: no array of the bounding box)."""

    def __init__(self, grid, kind, leaves, background):
        r = SUPPORT_MARGIN
        if len(leaves):
            reach = (leaves[:, None, :] + CORNERS[None] * (LEAF - 1 + 2 * r) - r).reshape(-1, 3)
            pieces = np.unique(np.floor_divide(reach, BLOCK), axis=0)
        else:
            pieces = np.zeros((0, 3), dtype=np.int64)
        size = BLOCK + 2 * r
        block = np.empty((size,) * 3 + ((3,) if kind == "vec3s" else ()), dtype=np.float32)
        stored = np.asarray(background, dtype=np.float32)
        per = BLOCK // CELL
        offsets = np.stack(np.meshgrid(*(np.arange(per),) * 3, indexing="ij"), -1).reshape(-1, 3)
        keys, masks, blocks = [], [], []
        for piece in pieces:
            grid.copyToArray(block, ijk=tuple(int(v) for v in piece * BLOCK - r))
            differs = block != stored
            if kind == "vec3s":
                differs = differs.any(axis=3)
            if not differs.any():
                continue
            core = differs[r:r + BLOCK, r:r + BLOCK, r:r + BLOCK]
            occupied = core.reshape(per, CELL, per, CELL, per, CELL).any(axis=(1, 3, 5)).reshape(-1)
            if occupied.any():
                blocks.append(piece * per + offsets[occupied])
            dilated = differs
            for axis in range(3):  # box dilation by r, axis by axis
                grown = dilated.copy()
                for shift in range(1, r + 1):
                    lo = [slice(None)] * 3
                    hi = [slice(None)] * 3
                    lo[axis], hi[axis] = slice(shift, None), slice(None, -shift)
                    grown[tuple(lo)] |= dilated[tuple(hi)]
                    grown[tuple(hi)] |= dilated[tuple(lo)]
                dilated = grown
            keys.append(linear_keys(piece[None])[0])
            masks.append(dilated[r:r + BLOCK, r:r + BLOCK, r:r + BLOCK])
        self.blocks = (np.unique(linear_keys(np.concatenate(blocks))) if blocks
                       else np.zeros(0, dtype=np.int64))
        order = np.argsort(np.array(keys, dtype=np.int64))
        self.piece_keys = np.array(keys, dtype=np.int64)[order]
        self.masks = (np.stack(masks)[order] if masks else np.zeros((0,) + (BLOCK,) * 3, dtype=bool))

    def supports(self, index_points):
        """``(n,)`` bool: whether the voxel nearest each input index-space point is near content."""
        voxel = np.floor(index_points + 0.5).astype(np.int64)
        shift = BLOCK.bit_length() - 1  # BLOCK is a power of two
        found, at = in_sorted(self.piece_keys, linear_keys(voxel >> shift))
        local = voxel & (BLOCK - 1)
        flat = (at << (3 * shift)) | (local[:, 0] << (2 * shift)) | (local[:, 1] << shift) | local[:, 2]
        return found & self.masks.reshape(-1)[np.where(found, flat, 0)] if len(self.piece_keys) else found
