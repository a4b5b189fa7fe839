"""Block sizes of the volume deformation and integer keys of voxel blocks."""
import numpy as np

#: Output leaf size (voxels per axis) and lattice spacing of the inverse map.
LEAF = 8
LATTICE = 4
#: Block size (voxels per axis) of the content and inside/outside tests, in input index space.
CELL = 4
#: Dense blocks copied out of the input tree for sampling, and written into the output tree.
BLOCK = 32

#: The 8 corners of a unit cube, ``(8, 3)`` int64, x slowest.
CORNERS = np.array([[a, b, c] for a in (0, 1) for b in (0, 1) for c in (0, 1)], dtype=np.int64)


def box_keys(lo, hi):
    """Unique integer keys ``(m, 3)`` of all cells ``lo <= key <= hi`` of a set of boxes (inclusive)."""
    lo, hi = np.asarray(lo, dtype=np.int64), np.asarray(hi, dtype=np.int64)
    span = np.maximum(hi - lo + 1, 0)
    count = span.prod(axis=1)
    owner = np.repeat(np.arange(len(lo)), count)
    local = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
    sy, sz = span[owner, 1], span[owner, 2]
    offsets = np.stack([local // (sy * sz), (local // sz) % sy, local % sz], axis=1)
    return np.unique(lo[owner] + offsets, axis=0)


def linear_keys(keys):
    """One int64 per integer key ``(n, 3)`` (21 bits per axis)."""
    keys = np.asarray(keys, dtype=np.int64) + (1 << 20)
    return (keys[:, 0] << 42) | (keys[:, 1] << 21) | keys[:, 2]


def unlinear_keys(linear):
    """The integer keys ``(n, 3)`` of :func:`linear_keys`."""
    mask = (1 << 21) - 1
    return np.stack([linear >> 42, (linear >> 21) & mask, linear & mask], axis=1) - (1 << 20)


def in_sorted(sorted_keys, keys):
    """``(len(keys),)`` bool: which keys occur in ``sorted_keys``, and their positions there."""
    if len(sorted_keys) == 0:
        return np.zeros(len(keys), dtype=bool), np.zeros(len(keys), dtype=np.int64)
    at = np.clip(np.searchsorted(sorted_keys, keys), 0, len(sorted_keys) - 1)
    return sorted_keys[at] == keys, at
