"""Which input index-space points lie inside the rest cage, hierarchically by boxes."""
import numpy as np

from ...mesh.queries import inside_cage
from .keys import LEAF, in_sorted, linear_keys, unlinear_keys


#: Box sizes (voxels) of the hierarchical inside/outside test, coarse to fine.
INSIDE_LEVELS = (32, 8, 4)


def _boxes_cut(boxes, size, triangles):
    """``(m,)`` bool: which boxes (keys, index space ``[k * size - 0.5, (k + 1) * size - 0.5)``) the
    cage's triangles (``(T, 3, 3)``, index space) may cut: their bounding boxes overlap and the
    triangle's plane passes through the box (a conservative separating-axis test: a box that is
    not flagged is not cut, so the winding number is the same everywhere in it)."""
    lo_t, hi_t = triangles.min(axis=1), triangles.max(axis=1)
    normal = np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0])
    offset = np.einsum("td,td->t", normal, triangles[:, 0])
    half = size / 2.0 + 1e-6 * size
    reach = half * np.abs(normal).sum(axis=1)
    cut = np.zeros(len(boxes), dtype=bool)
    step = max(1, (1 << 20) // max(1, len(triangles)))
    for start in range(0, len(boxes), step):
        centre = boxes[start:start + step, None, :] * float(size) + (size / 2.0 - 0.5)
        overlap = np.all((lo_t[None] <= centre + half) & (hi_t[None] >= centre - half), axis=2)
        plane = np.abs(np.einsum("ptd,td->pt", np.broadcast_to(centre, centre.shape[:1] + normal.shape),
                                 normal) - offset[None]) <= reach[None]
        cut[start:start + step] = np.any(overlap & plane, axis=1)
    return cut


def inside_rest_cage(index_points, cage, to_world, to_index, boxes=None):
    """``(n,)`` bool: which input index-space points lie inside the rest cage, and how many were
    tested point by point. Hierarchical: points are grouped by boxes of 32, then 8, then 4 voxels;
    a box that no cage triangle can cut (:func:`_boxes_cut`) takes the winding number at its
    centre, the points of boxes cut at the finest level are tested one by one. ``boxes`` (a dict,
    optional) keeps the boxes' states from call to call (the frames of an animation: the rest cage
    and the grid's transform must stay the same), so that each box is classified once."""
    n = len(index_points)
    result = np.zeros(n, dtype=bool)
    if n == 0:
        return result, 0
    triangles = to_index(cage.vertices)[cage.triangles]
    pending = np.arange(n)
    voxel = np.floor(index_points + 0.5).astype(np.int64)
    for size in INSIDE_LEVELS:
        if pending.size == 0:
            break
        linear, inverse = np.unique(linear_keys(np.floor_divide(voxel[pending], size)), return_inverse=True)
        state = _box_states(linear, size, triangles, cage, to_world, {} if boxes is None else boxes)
        settled = state[inverse] >= 0
        result[pending[settled]] = state[inverse[settled]] == 1
        pending = pending[~settled]
    if pending.size:
        result[pending] = inside_cage(to_world(index_points[pending]), cage)
    return result, int(pending.size)


def _box_states(linear, size, triangles, cage, to_world, known):
    """``(m,)`` int8 of the boxes ``linear`` (sorted linear keys) of ``size`` voxels: -1 where a cage
    triangle may cut the box, else 1 inside and 0 outside (the winding number at its centre); the
    states in ``known[size]`` are used and the new ones added there."""
    keys, states = known.get(size, (np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int8)))
    found, at = in_sorted(keys, linear)
    state = np.where(found, states[at] if len(keys) else 0, -1).astype(np.int8)
    new = np.flatnonzero(~found)
    if new.size:
        unique = unlinear_keys(linear[new])
        cut = _boxes_cut(unique, size, triangles)
        uniform = np.flatnonzero(~cut)
        centres = unique[uniform] * float(size) + (size / 2.0 - 0.5)
        state[new[uniform]] = inside_cage(to_world(centres), cage) if uniform.size else 0
        merged = np.concatenate([keys, linear[new]])
        order = np.argsort(merged, kind="stable")
        known[size] = (merged[order], np.concatenate([states, state[new]])[order])
    return state


def count_outside(grid, kind, leaves, background, to_world, cage):
    """Active (non-background) voxels of these leaves that lie outside the rest cage."""
    shape = (LEAF,) * 3 + ((3,) if kind == "vec3s" else ())
    block = np.empty(shape, dtype=np.float32)
    offsets = np.stack(np.meshgrid(*(np.arange(LEAF),) * 3, indexing="ij"), -1).reshape(-1, 3)
    points = []
    for origin in leaves:
        grid.copyToArray(block, ijk=tuple(int(v) for v in origin))
        flat = block.reshape(LEAF ** 3, -1)
        live = np.any(flat != background, axis=1)
        if live.any():
            points.append(origin + offsets[live])
    if not points:
        return 0
    points = np.concatenate(points).astype(np.float64)
    return int((~inside_cage(to_world(points), cage)).sum())
