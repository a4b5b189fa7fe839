"""OpenVDB volumes deformed through a cage, by inverse mapping.

A deformed volume is sampled at its own voxels: every output voxel centre ``y`` (deformed space,
the grid's own index space and transform) needs the rest-space point ``x`` with ``f(x) = y``,
where ``f`` is the cage deformation (coordinates w.r.t. the rest cage applied to the posed cage).
The input grid is then sampled at ``x``. Per grid, the stages are:

1. **Active region.** The input's leaf nodes and active tiles are found by probing the tree
   (one accessor probe per internal node, then per leaf position inside the nodes that have
   children: work per leaf, never per voxel). The corners and centres of those leaves are mapped
   forward by ``f``; each leaf's image box, widened by a margin (1 voxel for the trilinear
   support, plus twice the deviation of the mapped centre from the mean of the mapped corners,
   a measure of the map's curvature over the leaf), marks the output leaves to look at. The
   input's content (values other than the background) is read once by dense 32³ pieces
   (:class:`Content`): the 4³ blocks with content, and a sparse mask of the voxels within
   ``SUPPORT_MARGIN`` (2) voxels of content.
2. **Inverse map.** On a lattice of every 4th voxel of those output leaves, ``x`` is found by
   Newton's method with the exact Jacobians (the gradients of the rest-cage coordinates at
   ``x``), from the first guess "coordinates of ``y`` w.r.t. the posed cage, applied to the rest
   cage". Lattice cells whose rest-space image (the box of their nodes' ``x`` widened by one
   voxel) touches no 4³ input block with content are dropped; in the others, ``x`` is
   interpolated trilinearly from the cell's nodes and voxels whose interpolated ``x`` is not
   near content (the mask) are dropped too (all keep the background). The remaining voxels are
   refined by Newton steps: with exact Jacobians from the first step where ``J`` is used later
   (``preserve_mass`` fog, vec3s grids: so det J and J v are exact at each voxel's converged
   ``x``), else with the interpolated inverse Jacobian (exact after ``CHORD_STEPS``). MVC is
   evaluated through :func:`~spacedeform.coordinates.mvc.mean_value_weight_chunks` (one kernel set-up,
   weights and gradients used chunk by chunk). A voxel is converged when its residual
   ``|f(x) - y|``, measured in output voxels, is below ``tolerance`` (default 0.01 voxel). Voxels
   that do not converge within ``max_iterations``, and voxels whose ``x`` lies outside the rest
   cage (:func:`inside_rest_cage`, tested only where the value differs from the background),
   get the background and are counted in the report.
3. **Sampling**: trilinear in the input's index space (OpenVDB's ``BoxSampler``: voxel centres at
   integer index coordinates, values of active and inactive voxels and tiles alike), from dense
   blocks of 32³ (+1) voxels copied out of the tree only where samples fall.
4. **Values**: fog with ``preserve_mass=True`` is divided by ``det J`` of the forward map;
   vec3s grids are transformed by ``J`` (``J^-T``, normalised where asked, for covariant
   vector types); output voxels are active where their value differs from the background; the
   tree is pruned.
5. **Level sets** are rebuilt as narrow bands with the input's half width and class: the
   warped values are sign-flood-filled, meshed at the zero crossing and the mesh converted back
   into a signed distance field (OpenVDB's mesh round trip).

Names, grid classes, vector types, transforms, per-grid and file metadata survive.
"""
import time
import warnings

import numpy as np

from ...coordinates.registry import method_named
from ...geometry.volume import Volume, VolumeError, grid_kind, import_openvdb
from ...mesh.cage import Cage, CageError, as_cage, posed_positions
from ...mesh.queries import inside_cage

__all__ = ["GridReport", "deform_volume", "OutsideCageWarning"]

#: Output leaf size (voxels per axis) and lattice spacing of the inverse map.
LEAF = 8
LATTICE = 4
#: Block size (voxels per axis) of the content and inside/outside tests, in input index space.
CELL = 4
#: Dense blocks copied out of the input tree for sampling, and written into the output tree.
BLOCK = 32
#: Points per call of the coordinate function (bounds the weight matrices held at once).
CHUNK = 1 << 16
GRADIENT_CHUNK = 1 << 14
#: Newton steps with the interpolated inverse Jacobian before exact Jacobians are computed.
CHORD_STEPS = 3


class OutsideCageWarning(UserWarning):
    """Active voxels of the input lie outside the rest cage."""


class GridReport:
    """What the deformation did to one grid; ``str()`` gives a one-paragraph summary."""

    def __init__(self, name, kind, grid_class):
        self.name, self.kind, self.grid_class = name, kind, grid_class
        self.deformed = True
        self.input_active = 0
        self.input_leaves = 0
        self.active_outside_cage = 0
        self.output_leaves = 0
        self.content_blocks = 0
        self.inside_tested = 0
        self.exact_jacobians = 0
        self.lattice_nodes = 0
        self.evaluated = 0
        self.converged = 0
        self.not_converged = 0
        self.outside_cage = 0
        self.max_residual = 0.0
        self.tolerance = 0.0
        self.evaluations = 0
        self.output_active = 0
        self.timings = {}

    def as_dict(self):
        return dict(vars(self))

    def __str__(self):
        if not self.deformed:
            return f"grid {self.name!r} ({self.kind}, {self.grid_class}): copied unchanged (not selected)"
        stages = ", ".join(f"{k} {v:.2f} s" for k, v in self.timings.items())
        return (f"grid {self.name!r} ({self.kind}, {self.grid_class}): {self.input_active:,} active voxels in, "
                f"{self.output_active:,} out; {self.evaluated:,} voxels evaluated in {self.output_leaves:,} "
                f"leaves ({self.lattice_nodes:,} lattice nodes), {self.converged:,} converged to "
                f"{self.tolerance:g} voxel (max residual {self.max_residual:.2g}), {self.not_converged:,} not "
                f"converged, {self.outside_cage:,} outside the rest cage (background); "
                f"{self.active_outside_cage:,} input active voxels outside the rest cage; {stages}")


# --------------------------------------------------------------------------- transforms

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


# --------------------------------------------------------------------------- the map f

class CageMap:
    """The deformation ``f`` of a cage method, evaluated chunk by chunk, with its Jacobians."""

    def __init__(self, cage, posed, method, *, dtype, device, options):
        self.method = method_named(method)
        self.function = self.method.coordinates
        self.cage, self.posed = cage, posed
        self.dtype, self.device = dtype, device
        self.has_gradients = self.method.gradients
        self.options = dict(self.method.check_options(options))
        if self.method.domain == "inside" and "outside" not in self.options:
            # inside-only methods: points outside the cage get background anyway; MVC keeps the
            # map defined there, so that the forward image and Newton's iterates can cross it
            self.options["outside"] = "mvc"
        self.options.pop("gradients", None)
        self.evaluations = 0
        self._chunked = self.method.weight_chunks is not None and not self.options
        self._offsets = np.asarray(posed, dtype=np.float64) - cage.centre
        self._storage = {}   # reusable storage (Green's): one for every chunk, per gradients flag

    def _coordinates(self, points, gradients):
        extra = {"gradients": True} if gradients else {}
        if self.method.reusable_storage is not None:
            # one storage for all the chunks: fresh memory for each would cost more than the
            # kernel's writes (Green, 1.5e6 points, 162 vertices: 1.22 s against 0.88 s kernel time)
            if gradients not in self._storage:
                self._storage[gradients] = self.method.reusable_storage(
                    GRADIENT_CHUNK if gradients else CHUNK, self.cage, dtype=self.dtype, device=self.device,
                    gradients=gradients)
            extra["out"] = self._storage[gradients]
        return self.function(points, self.cage, dtype=self.dtype, device=self.device, progress=False,
                             **self.options, **extra)

    def __call__(self, points, jacobians=False):
        """``f(points)`` ``(n, 3)``, and with ``jacobians`` also ``J (n, 3, 3)``."""
        points = np.ascontiguousarray(points, dtype=np.float64)
        n = len(points)
        moved = np.empty((n, 3))
        result = np.empty((n, 3, 3)) if jacobians else None
        self.evaluations += n
        if n == 0:
            return (moved, result) if jacobians else moved
        exact = jacobians and self.has_gradients
        if self._chunked:
            self._mvc_chunks(points, moved, result if exact else None)
            return (moved, result) if jacobians else moved
        step = GRADIENT_CHUNK if exact else CHUNK
        for start in range(0, n, step):
            rows = slice(start, min(start + step, n))
            coordinates = self._coordinates(points[rows], exact)
            moved[rows] = coordinates.deform(self.posed)
            if exact:
                result[rows] = coordinates.jacobians(self.posed)
        if jacobians and not exact:
            result[:] = self._finite_difference_jacobians(points)
        return (moved, result) if jacobians else moved

    def _mvc_chunks(self, points, moved, jacobians):
        """Through the method's weight chunks (MVC's): one kernel set-up for all the points,
        weights (and gradients) used chunk by chunk and never held all at once."""
        for chunk in self.method.weight_chunks(points, self.cage, dtype=self.dtype, device=self.device,
                                              progress=False, gradients=jacobians is not None):
            offsets = self._offsets.astype(chunk.weights.dtype)
            rows = slice(chunk.start, chunk.stop)
            moved[rows] = chunk.weights @ offsets
            moved[rows] += self.cage.centre
            if jacobians is not None:
                for axis, gradient in enumerate(chunk.gradients):
                    jacobians[rows, :, axis] = gradient @ offsets

    def _finite_difference_jacobians(self, points):
        """Central differences, for methods without gradients (1e-4 cage sizes)."""
        h = 1e-4 * self.cage.scale
        columns = []
        for axis in range(3):
            e = np.zeros(3)
            e[axis] = h
            columns.append((self(points + e) - self(points - e)) / (2 * h))
        return np.stack(columns, axis=2)

    def posed_guess(self, targets):
        """First guess of f^-1: coordinates of the targets w.r.t. the posed cage, applied to the rest cage
        (the targets themselves where the posed cage is not a valid cage)."""
        try:
            posed_cage = Cage(self.posed, self.cage.triangles)
        except CageError:
            return np.array(targets, dtype=np.float64)
        guess = np.empty((len(targets), 3))
        for start in range(0, len(targets), CHUNK):
            rows = slice(start, min(start + CHUNK, len(targets)))
            coordinates = self.function(targets[rows], posed_cage, dtype=self.dtype, device=self.device,
                                        progress=False, **self.options)
            guess[rows] = coordinates.deform(self.cage.vertices)
        return guess


# --------------------------------------------------------------------------- active region

def _occupied_leaves(grid):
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


_CORNERS = np.array([[a, b, c] for a in (0, 1) for b in (0, 1) for c in (0, 1)], dtype=np.int64)


def _box_keys(lo, hi):
    """Unique integer keys ``(m, 3)`` of all cells ``lo <= key <= hi`` of a set of boxes (inclusive)."""
    lo, hi = np.asarray(lo, dtype=np.int64), np.asarray(hi, dtype=np.int64)
    span = np.maximum(hi - lo + 1, 0)
    count = span.prod(axis=1)
    owner = np.repeat(np.arange(len(lo)), count)
    local = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
    sy, sz = span[owner, 1], span[owner, 2]
    offsets = np.stack([local // (sy * sz), (local // sz) % sy, local % sz], axis=1)
    return np.unique(lo[owner] + offsets, axis=0)


def _linear_keys(keys):
    keys = np.asarray(keys, dtype=np.int64) + (1 << 20)
    return (keys[:, 0] << 42) | (keys[:, 1] << 21) | keys[:, 2]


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
            reach = (leaves[:, None, :] + _CORNERS[None] * (LEAF - 1 + 2 * r) - r).reshape(-1, 3)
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
            keys.append(_linear_keys(piece[None])[0])
            masks.append(dilated[r:r + BLOCK, r:r + BLOCK, r:r + BLOCK])
        self.blocks = (np.unique(_linear_keys(np.concatenate(blocks))) if blocks
                       else np.zeros(0, dtype=np.int64))
        order = np.argsort(np.array(keys, dtype=np.int64))
        self.piece_keys = np.array(keys, dtype=np.int64)[order]
        self.masks = (np.stack(masks)[order] if masks else np.zeros((0,) + (BLOCK,) * 3, dtype=bool))

    def supports(self, index_points):
        """``(n,)`` bool: whether the voxel nearest each input index-space point is near content."""
        voxel = np.floor(index_points + 0.5).astype(np.int64)
        shift = BLOCK.bit_length() - 1  # BLOCK is a power of two
        found, at = _in_sorted(self.piece_keys, _linear_keys(voxel >> shift))
        local = voxel & (BLOCK - 1)
        flat = (at << (3 * shift)) | (local[:, 0] << (2 * shift)) | (local[:, 1] << shift) | local[:, 2]
        return found & self.masks.reshape(-1)[np.where(found, flat, 0)] if len(self.piece_keys) else found


def _unlinear_keys(linear):
    mask = (1 << 21) - 1
    return np.stack([linear >> 42, (linear >> 21) & mask, linear & mask], axis=1) - (1 << 20)


def _in_sorted(sorted_keys, keys):
    """``(len(keys),)`` bool: which keys occur in ``sorted_keys``, and their positions there."""
    if len(sorted_keys) == 0:
        return np.zeros(len(keys), dtype=bool), np.zeros(len(keys), dtype=np.int64)
    at = np.clip(np.searchsorted(sorted_keys, keys), 0, len(sorted_keys) - 1)
    return sorted_keys[at] == keys, at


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


def inside_rest_cage(index_points, cage, to_world, to_index):
    """``(n,)`` bool: which input index-space points lie inside the rest cage, and how many were
    tested point by point. Hierarchical: points are grouped by boxes of 32, then 8, then 4 voxels;
    a box that no cage triangle can cut (:func:`_boxes_cut`) takes the winding number at its
    centre, the points of boxes cut at the finest level are tested one by one."""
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
        linear, inverse = np.unique(_linear_keys(np.floor_divide(voxel[pending], size)), return_inverse=True)
        unique = _unlinear_keys(linear)
        cut = _boxes_cut(unique, size, triangles)
        uniform = np.flatnonzero(~cut)
        if uniform.size:
            centres = unique[uniform] * float(size) + (size / 2.0 - 0.5)
            answer = np.zeros(len(unique), dtype=bool)
            answer[uniform] = inside_cage(to_world(centres), cage)
            settled = ~cut[inverse]
            result[pending[settled]] = answer[inverse[settled]]
            pending = pending[~settled]
    if pending.size:
        result[pending] = inside_cage(to_world(index_points[pending]), cage)
    return result, int(pending.size)


# --------------------------------------------------------------------------- sampling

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
        width = 3 if self.kind == "vec3s" else 1
        out = np.empty((n, width), dtype=np.float64)
        if n == 0:
            return out if width == 3 else out[:, 0]
        base = np.floor(index_points).astype(np.int64)
        frac = index_points - base
        keys = np.floor_divide(base, BLOCK)
        linear = _linear_keys(keys)
        order = np.argsort(linear, kind="stable")
        unique, starts = np.unique(linear[order], return_index=True)
        ends = np.append(starts[1:], n)
        block = np.empty(self.shape, dtype=np.float32)
        for s, e in zip(starts, ends):
            rows = order[s:e]
            origin = keys[rows[0]] * BLOCK
            self.grid.copyToArray(block, ijk=tuple(int(v) for v in origin))
            self.copies += 1
            local = base[rows] - origin
            f = frac[rows]
            values = block.reshape(-1, width) if width == 3 else block.reshape(-1, 1)
            stride = np.array([(BLOCK + 1) ** 2, BLOCK + 1, 1])
            flat = local @ stride
            acc = np.zeros((len(rows), width))
            for corner in _CORNERS:
                weight = np.prod(np.where(corner == 1, f, 1.0 - f), axis=1)
                acc += weight[:, None] * values[flat + corner @ stride]
            out[rows] = acc
        return out if width == 3 else out[:, 0]


def _write_blocks(grid, ijk, values, background, kind):
    """Scatter voxel values at integer index coordinates into ``grid`` by dense blocks;
    voxels equal to the background stay inactive."""
    if len(ijk) == 0:
        return
    keys = np.floor_divide(ijk, BLOCK)
    linear = _linear_keys(keys)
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


# --------------------------------------------------------------------------- one grid

def _matvec(matrices, vectors):
    """``M v`` for stacks ``(n, 3, 3)`` and ``(n, 3)`` (faster than einsum or matmul for 3x3)."""
    return (matrices[:, :, 0] * vectors[:, :1] + matrices[:, :, 1] * vectors[:, 1:2]
            + matrices[:, :, 2] * vectors[:, 2:])


def _solve(jacobians, residuals):
    """Newton steps ``J^-1 r`` (zero where J is singular)."""
    step = np.zeros_like(residuals)
    det = np.linalg.det(jacobians)
    ok = np.abs(det) > 1e-300
    if ok.any():
        step[ok] = np.linalg.solve(jacobians[ok], residuals[ok][:, :, None])[:, :, 0]
    return step


def _inverse(jacobians):
    out = np.zeros_like(jacobians)
    ok = np.abs(np.linalg.det(jacobians)) > 1e-300
    out[ok] = np.linalg.inv(jacobians[ok])
    return out


def _newton(fmap, targets, x, to_voxels, tolerance, iterations, jacobian_inverse=None, chord_steps=0):
    """Refine ``x`` towards ``f(x) = targets``: ``chord_steps`` steps with the given inverse Jacobians,
    then exact Newton steps. Returns ``x``, ``J`` at the last exact evaluation (or None where
    none was made), converged mask, residual (voxels)."""
    n = len(targets)
    x = np.array(x, dtype=np.float64)
    converged = np.zeros(n, dtype=bool)
    residual = np.full(n, np.inf)
    jac = np.full((n, 3, 3), np.nan)
    active = np.arange(n)
    for iteration in range(iterations):
        if active.size == 0:
            break
        exact = iteration >= chord_steps or jacobian_inverse is None
        if exact:
            fx, j = fmap(x[active], jacobians=True)
            jac[active] = j
        else:
            fx = fmap(x[active])
        r = fx - targets[active]
        norm = np.linalg.norm(r @ to_voxels.T, axis=1)
        residual[active] = norm
        done = norm < tolerance
        converged[active[done]] = True
        keep = ~done
        if exact:
            step = _solve(j[keep], r[keep])
        else:
            step = _matvec(jacobian_inverse(active[keep]), r[keep])
        # a step longer than 8 voxels is cut back (Newton far from the root)
        length = np.linalg.norm(step @ to_voxels.T, axis=1)
        step *= np.minimum(1.0, 8.0 / np.maximum(length, 1e-300))[:, None]
        x[active[keep]] -= step
        active = active[keep]
    return x, jac, converged, residual


def deform_grid(grid, fmap, *, tolerance=0.01, max_iterations=12, preserve_mass=False, progress=False):
    """The grid deformed by ``fmap`` (a :class:`CageMap`), and its :class:`GridReport`."""
    kind = grid_kind(grid)
    report = GridReport(grid.name, kind, grid.gridClass)
    report.tolerance = tolerance
    level_set = kind == "float" and grid.gridClass == "level set"
    background = np.array(grid.background, dtype=np.float64)
    A, b = affine_of(grid)
    A_inv = np.linalg.inv(A)
    to_index = lambda world: (world - b) @ A_inv.T  # noqa: E731
    to_world = lambda index: index @ A.T + b  # noqa: E731
    cage = fmap.cage
    t0 = time.perf_counter()
    report.input_active = grid.activeVoxelCount()

    # 1. active region: input leaves mapped forward
    leaves = _occupied_leaves(grid)
    report.input_leaves = len(leaves)
    corner_index = (leaves[:, None, :] + _CORNERS[None] * LEAF - 0.5).reshape(-1, 3)
    centre_index = leaves + (LEAF - 1) / 2.0
    corner_keys, corner_inverse = np.unique(corner_index, axis=0, return_inverse=True)
    corner_world = to_world(corner_keys)
    mapped = to_index(fmap(np.concatenate([corner_world, to_world(centre_index)])))
    mapped_corners = mapped[:len(corner_keys)][corner_inverse.reshape(-1)].reshape(-1, 8, 3)
    mapped_centres = mapped[len(corner_keys):]
    bend = np.abs(mapped_centres - mapped_corners.mean(axis=1)).max(axis=1)
    margin = (1.0 + 2.0 * bend)[:, None]
    lo = np.floor_divide(np.ceil(mapped_corners.min(axis=1) - margin).astype(np.int64), LEAF)
    hi = np.floor_divide(np.floor(mapped_corners.max(axis=1) + margin).astype(np.int64), LEAF)
    out_leaves = _box_keys(lo, hi) * LEAF if len(leaves) else np.zeros((0, 3), dtype=np.int64)
    report.output_leaves = len(out_leaves)
    content = Content(grid, kind, leaves, background)
    report.content_blocks = len(content.blocks)

    # input voxels outside the rest cage: leaves with a corner outside are checked voxel by voxel
    if len(leaves):
        corner_inside = inside_cage(corner_world, cage)[corner_inverse.reshape(-1)].reshape(-1, 8)
        partial = np.flatnonzero(~corner_inside.all(axis=1))
        if partial.size:
            report.active_outside_cage = _count_outside(grid, kind, leaves[partial], background, to_world, cage)
    report.timings["active region"] = time.perf_counter() - t0
    if report.active_outside_cage:
        warnings.warn(f"grid {grid.name!r}: {report.active_outside_cage} active voxels lie outside the rest "
                      f"cage; output voxels that map there get the background", OutsideCageWarning,
                      stacklevel=3)

    # 2. inverse map on the lattice, then at the voxels of the cells that can see input leaves
    t0 = time.perf_counter()
    steps = np.arange(0, LEAF, LATTICE)
    cell_offsets = np.stack(np.meshgrid(steps, steps, steps, indexing="ij"), -1).reshape(-1, 3)
    cells = (out_leaves[:, None, :] + cell_offsets[None]).reshape(-1, 3)
    node_coords = (cells[:, None, :] + _CORNERS[None] * LATTICE).reshape(-1, 3)
    nodes, node_of = np.unique(node_coords, axis=0, return_inverse=True)
    node_of = node_of.reshape(-1, 8)
    report.lattice_nodes = len(nodes)
    node_targets = to_world(nodes.astype(np.float64))
    guess = fmap.posed_guess(node_targets)
    node_x, node_j, node_ok, _ = _newton(fmap, node_targets, guess, A_inv, tolerance, max_iterations)
    missing = np.isnan(node_j).any(axis=(1, 2))
    if missing.any():  # Jacobians where Newton stopped before evaluating one (never, in practice)
        node_j[missing] = fmap(node_x[missing], jacobians=True)[1]
    # cells whose rest-space image (the box of its nodes' x, widened by the trilinear support of
    # one voxel) touches an input block of CELL^3 voxels with content
    cell_x = to_index(node_x)[node_of]  # (cells, 8, 3) input index coordinates
    finite = np.isfinite(cell_x).all(axis=(1, 2))
    cell_x[~finite] = 0.0
    lo = np.floor_divide(np.floor(cell_x.min(axis=1) - 1.0).astype(np.int64), CELL)
    hi = np.floor_divide(np.ceil(cell_x.max(axis=1) + 1.0).astype(np.int64), CELL)
    touches = np.zeros(len(cells), dtype=bool)
    wide = np.any(hi - lo > 3, axis=1)
    touches[wide] = True  # big rest-space cells (strong compression): kept
    for corner in np.ndindex(4, 4, 4):
        key = lo + np.array(corner)
        valid = ~wide & ~touches & np.all(key <= hi, axis=1)
        touches[valid] |= _in_sorted(content.blocks, _linear_keys(key[valid]))[0]
    touches &= finite
    cells, node_of = cells[touches], node_of[touches]
    voxel_offsets = np.stack(np.meshgrid(*(np.arange(LATTICE),) * 3, indexing="ij"), -1).reshape(-1, 3)
    ijk = (cells[:, None, :] + voxel_offsets[None]).reshape(-1, 3)
    t = voxel_offsets / LATTICE
    weights = np.prod(np.where(_CORNERS[None] == 1, t[:, None, :], 1.0 - t[:, None, :]), axis=2)  # (64, 8)
    node_jinv = _inverse(node_j)

    def interpolate(values):
        gathered = values[node_of]  # (cells, 8, ...)
        return np.einsum("vc,nc...->nv...", weights, gathered).reshape((-1,) + values.shape[1:])

    def interpolate_rows(values, rows):
        """``interpolate(values)[rows]`` without interpolating the other voxels."""
        cell, voxel = np.divmod(rows, len(voxel_offsets))
        gathered = values[node_of[cell]]  # (m, 8, ...)
        w = weights[voxel]
        return np.einsum("mc,mc...->m...", w, gathered)

    x0 = interpolate(node_x)
    # voxels whose first guess lies near no content keep the background, unevaluated
    kept = np.flatnonzero(content.supports(to_index(x0)) & np.isfinite(x0).all(axis=1))
    ijk, x0 = ijk[kept], x0[kept]
    jinv0 = lambda rows: interpolate_rows(node_jinv, kept[rows])  # noqa: E731
    targets = to_world(ijk.astype(np.float64))
    report.evaluated = len(ijk)
    # fog with preserve_mass and vector grids use J at every voxel: Newton with exact Jacobians
    # from the first step (the J of the last evaluation, at the converged x); otherwise chord
    # steps with the interpolated inverse Jacobian (plain evaluations, no gradients)
    needs_j = kind == "vec3s" or (preserve_mass and not level_set)
    x, exact_j, ok, residual = _newton(fmap, targets, x0, A_inv, tolerance, max_iterations,
                                       jacobian_inverse=jinv0, chord_steps=0 if needs_j else CHORD_STEPS)
    report.converged = int(ok.sum())
    report.not_converged = int((~ok).sum())
    report.max_residual = float(residual[ok].max()) if ok.any() else 0.0
    report.timings["inverse map"] = time.perf_counter() - t0

    # 3. sampling (voxels whose x is outside the rest cage, tested where a cell node is outside)
    t0 = time.perf_counter()
    sampler = BlockSampler(grid, kind)
    sample_at = to_index(x[ok])
    # within a tenth of the tolerance of a voxel centre, sample at the centre: identities and
    # whole-voxel motions come out exact instead of picking up 1e-5 of the neighbours
    nearest = np.round(sample_at)
    snap = np.all(np.abs(sample_at - nearest) < 0.1 * tolerance, axis=1)
    sample_at[snap] = nearest[snap]
    values = sampler(sample_at)
    single = values.astype(np.float32) != background.astype(np.float32)  # as stored
    differs = single if kind == "float" else np.any(single, axis=1)
    # outside the rest cage (only voxels with content): by CELL^3 blocks of the input, voxel by
    # voxel in the blocks the cage's surface passes through
    outside = np.zeros(len(values), dtype=bool)
    rows = np.flatnonzero(differs)
    inside, report.inside_tested = inside_rest_cage(sample_at[rows], cage, to_world, to_index)
    outside[rows] = ~inside
    values[outside] = background
    report.outside_cage = int(outside.sum())
    if needs_j:
        j_ok = exact_j[ok]  # exact at every converged voxel (evaluated at its final x)
        report.exact_jacobians = int(np.isfinite(j_ok).all(axis=(1, 2)).sum())
    if kind == "float" and preserve_mass and not level_set:
        det = np.linalg.det(j_ok)
        values = np.where(det > 0, values / np.where(det > 0, det, 1.0), background)
    elif kind == "vec3s":
        vector_type = grid.vectorType
        if vector_type in ("covariant", "covariant normalize"):
            carried = _matvec(np.swapaxes(_inverse(j_ok), 1, 2), values)
            if vector_type == "covariant normalize":
                length = np.linalg.norm(carried, axis=1, keepdims=True)
                carried = np.where(length > 0, carried / np.where(length > 0, length, 1.0), carried)
        else:
            carried = _matvec(j_ok, values)
        values = np.where(np.all(values == background, axis=1, keepdims=True), values, carried)
    report.timings["sampling"] = time.perf_counter() - t0

    # 4. the output grid
    out = type(grid)()
    out.background = grid.background
    out.transform = grid.transform.deepCopy()
    out.name = grid.name
    out.gridClass = grid.gridClass
    if kind == "vec3s":
        out.vectorType = grid.vectorType
    _write_blocks(out, ijk[ok], values, background, kind)
    if level_set:
        t0 = time.perf_counter()
        out = _rebuild_level_set(out, grid, background)
        report.timings["level-set rebuild"] = time.perf_counter() - t0
    out.prune(tolerance=(0.0, 0.0, 0.0) if kind == "vec3s" else 0.0)
    _copy_metadata(grid, out)
    out.saveFloatAsHalf = grid.saveFloatAsHalf
    report.output_active = out.activeVoxelCount()
    report.evaluations = fmap.evaluations
    return out, report


def _count_outside(grid, kind, leaves, background, to_world, cage):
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


def _rebuild_level_set(warped, grid, background):
    """A narrow-band level set with the input's half width from warped signed values (mesh round trip)."""
    vdb = import_openvdb()
    warped.signedFloodFill()
    points, triangles, quads = warped.convertToPolygons(isovalue=0.0, adaptivity=0.0)
    voxel = float(np.mean(grid.transform.voxelSize()))
    half_width = float(background) / voxel
    rebuilt = vdb.FloatGrid.createLevelSetFromPolygons(points, triangles=triangles, quads=quads,
                                                       transform=grid.transform.deepCopy(),
                                                       halfWidth=half_width)
    rebuilt.name = grid.name
    rebuilt.gridClass = grid.gridClass
    return rebuilt


#: Metadata that OpenVDB writes itself (file statistics) or that the grid object carries.
_OWN_METADATA = ("class", "name", "vector_type", "is_saved_as_half_float")


def _copy_metadata(source, target):
    for key, value in dict(source.metadata).items():
        if key.startswith("file_") or key in _OWN_METADATA:
            continue
        try:
            target[key] = value
        except (TypeError, ValueError):  # a metadata type the Python module cannot set
            pass


# --------------------------------------------------------------------------- the volume

def deform_volume(volume, cage, posed_cage, method="mvc", *, grids=None, preserve_mass=False, tolerance=0.01,
                  max_iterations=12, dtype="float32", device=None, progress=True, **options):
    """``volume`` deformed from ``cage`` to ``posed_cage`` by inverse mapping (see the module docstring).

    Parameters
    ----------
    volume : Volume
    cage : Cage or path
    posed_cage : Cage, (V, 3) array_like or path
    method : str
        A key of :data:`spacedeform.coordinates.METHODS`.
    grids : sequence of str, optional
        Names of the grids to deform (default: all); the others are copied unchanged.
    preserve_mass : bool
        Divide fog density (float grids that are not level sets) by ``det J`` of the forward map.
    tolerance : float
        Residual ``|f(x) - y|`` at which a voxel's inverse map has converged, in output voxels.
    max_iterations : int
        Newton steps at most per voxel.
    dtype, device, progress, **options
        As for :func:`spacedeform.deform`; ``options`` go to the coordinate method.

    Returns
    -------
    Volume
        With ``report``: a :class:`GridReport` per grid.
    """
    if not isinstance(volume, Volume):
        raise TypeError(f"volume must be a Volume, not {type(volume).__name__}")
    if not (np.isfinite(tolerance) and tolerance > 0):
        raise ValueError(f"tolerance must be a positive number of voxels, got {tolerance}")
    cage = as_cage(cage)
    posed = posed_positions(cage, posed_cage)
    names = volume.names
    selected = names if grids is None else list(grids)
    unknown = [name for name in selected if name not in names]
    if unknown:
        raise ValueError(f"grids {unknown} are not in the volume, which has {names}")
    fmap = CageMap(cage, posed, method, dtype=dtype, device=device, options=options)
    out_grids, reports = [], []
    for grid in volume.grids:
        if grid.name not in selected:
            copy = grid.deepCopy()
            report = GridReport(grid.name, grid_kind(grid), grid.gridClass)
            report.deformed = False
            out_grids.append(copy)
            reports.append(report)
            continue
        start = fmap.evaluations
        fmap.evaluations = 0
        deformed, report = deform_grid(grid, fmap, tolerance=tolerance, max_iterations=max_iterations,
                                       preserve_mass=preserve_mass, progress=progress)
        fmap.evaluations += start
        out_grids.append(deformed)
        reports.append(report)
    result = Volume(out_grids, volume.metadata, source=None)
    result.report = reports
    return result
