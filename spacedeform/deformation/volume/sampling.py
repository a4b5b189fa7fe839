"""Stage 3: trilinear samples of the input from dense blocks, and dense blocks written into the output."""
import numpy as np

from .keys import BLOCK, CORNERS, linear_keys


class BlockSampler:
    """Trilinear samples of a grid at index-space points (OpenVDB's BoxSampler), from dense blocks
    of ``BLOCK + 1`` voxels per axis copied out of the tree where samples fall."""

    def __init__(self, grid, kind):
        self.grid = grid
        self.kind = kind
        self.shape = (BLOCK + 1,) * 3 + ((3,) if kind == "vec3s" else ())
        self.copies = 0

    def __call__(self, index_points):
        n = len(index_points)
        vector = self.kind == "vec3s"
        sampled = np.zeros((n, 3) if vector else n)      # in block order, then put back in the points'
        if n == 0:
            return sampled
        keys = np.floor_divide(np.floor(index_points).astype(np.int64), BLOCK)
        linear = linear_keys(keys)
        order = np.argsort(linear, kind="stable")
        _, starts = np.unique(linear[order], return_index=True)
        ends = np.append(starts[1:], n)
        points = index_points[order]            # block by block: each block's work stays in the cache
        block = np.empty(self.shape, dtype=np.float32)
        stride = np.array([(BLOCK + 1) ** 2, BLOCK + 1, 1])
        values = block.reshape(-1, 3) if vector else block.reshape(-1)
        for s, e in zip(starts, ends):
            origin = keys[order[s]] * BLOCK
            self.grid.copyToArray(block, ijk=tuple(int(v) for v in origin))
            self.copies += 1
            base = np.floor(points[s:e])
            f = points[s:e] - base
            flat = (base.astype(np.int64) - origin) @ stride
            factors = [(1.0 - f[:, axis], f[:, axis]) for axis in range(3)]
            acc = sampled[s:e]
            for corner in CORNERS:
                weight = factors[0][corner[0]] * factors[1][corner[1]] * factors[2][corner[2]]
                acc += (weight[:, None] if vector else weight) * values[flat + corner @ stride]
        out = np.empty_like(sampled)
        out[order] = sampled
        return out


def write_blocks(grid, ijk, values, background, kind):
    """Scatter voxel values at integer index coordinates into ``grid`` by dense blocks;
    voxels equal to the background stay inactive."""
    if len(ijk) == 0:
        return
    keys = np.floor_divide(ijk, BLOCK)
    linear = linear_keys(keys)
    order = np.argsort(linear, kind="stable")
    _, starts = np.unique(linear[order], return_index=True)
    ends = np.append(starts[1:], len(ijk))
    shape = (BLOCK,) * 3 + ((3,) if kind == "vec3s" else ())
    block = np.empty(shape, dtype=np.float32)
    tolerance = (0.0, 0.0, 0.0) if kind == "vec3s" else 0.0
    for s, e in zip(starts, ends):
        rows = order[s:e]
        origin = keys[rows[0]] * BLOCK
        block[...] = background
        local = ijk[rows] - origin
        block[local[:, 0], local[:, 1], local[:, 2]] = values[rows]
        grid.copyFromArray(block, ijk=tuple(int(v) for v in origin), tolerance=tolerance)
