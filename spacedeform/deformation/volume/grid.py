"""One grid deformed by inverse mapping, stage by stage (see the package docstring)."""
import time
import warnings

import numpy as np

from ...backend.memory import check_memory
from ...geometry.volume import grid_kind
from .inside import inside_rest_cage
from .keys import CELL, CORNERS, LATTICE, LEAF, box_keys, in_sorted, linear_keys, unlinear_keys
from .level_set import rebuild_level_set
from .newton import CHORD_STEPS, inverse, matvec, newton
from .report import GridReport, OutsideCageWarning
from .rest import RestWork
from .sampling import BlockSampler, write_blocks
from .transform import IndexTransform

#: The LATTICE^3 voxels of a lattice cell (offsets from its first node), and their trilinear weights
#: ``(LATTICE^3, 8)`` of the cell's 8 nodes (in the order of ``CORNERS``).
VOXEL_OFFSETS = np.stack(np.meshgrid(*(np.arange(LATTICE),) * 3, indexing="ij"), -1).reshape(-1, 3)
VOXEL_WEIGHTS = np.prod(np.where(CORNERS[None] == 1, (VOXEL_OFFSETS / LATTICE)[:, None, :],
                                 1.0 - (VOXEL_OFFSETS / LATTICE)[:, None, :]), axis=2)
#: The 12 edges of a lattice cell: their end nodes (indices into ``CORNERS``) and the axis each runs along.
EDGE_ENDS = np.array([(a, b) for a in range(8) for b in range(a + 1, 8)
                      if np.abs(CORNERS[a] - CORNERS[b]).sum() == 1])
EDGE_AXES = np.argmax(CORNERS[EDGE_ENDS[:, 1]] != CORNERS[EDGE_ENDS[:, 0]], axis=1)
#: A lattice cell's voxels take ``x`` interpolated from its nodes, with no evaluation of their own,
#: where :func:`interpolation_bounds` is at most this fraction of the tolerance.
INTERPOLATION_MARGIN = 0.5
#: The lattice nodes converge to this fraction of the tolerance: their residuals enter every voxel
#: interpolated from them (at the tolerance itself, a near-identity pose stopped them at up to 0.01
#: voxel and failed the bound in 40 % of smoke.vdb's cells).
NODE_TOLERANCE = 0.1
#: Peak bytes per output leaf of the active region and lattice stages (keys, lattice cells and nodes, their
#: Newton state), and per voxel of the inverse map, sampling and output (measured: 460 to 570 in all).
OUTPUT_LEAF_BYTES, VOXEL_BYTES = 16 << 10, 600
ADVICE = ("use a grid with coarser voxels or cropped to the region of interest, or a posed cage that expands "
          "space less")
#: Metadata that OpenVDB writes itself (file statistics) or that the grid object carries.
_OWN_METADATA = ("class", "name", "vector_type", "is_saved_as_half_float")


#: The report's counters that stages 2-4 fill, summed over the blocks of a grid deformed block by block
#: (lattice nodes shared by two blocks are counted in each); ``max_residual`` is their maximum.
BLOCK_COUNTS = ("lattice_nodes", "evaluated", "interpolated", "converged", "not_converged", "inside_tested",
                "outside_cage", "exact_jacobians", "evaluations")


def deform_grid(grid, fmap, *, tolerance=0.01, max_iterations=12, preserve_mass=False, progress=False,
                rest_work=None):
    """The grid deformed by ``fmap`` (a :class:`CageMap`), and its :class:`GridReport`: the stages of a
    :class:`GridDeformation` in turn. ``rest_work`` (a dict, optional) keeps the grid's
    :class:`~.rest.RestWork` under its name for later poses, and takes it from there when it is this grid's
    with ``fmap``'s rest cage."""
    deformation = GridDeformation(grid, fmap, tolerance=tolerance, max_iterations=max_iterations,
                                  preserve_mass=preserve_mass, rest_work=rest_work)
    ijk, values = deformation.block(deformation.region(), deformation.report)
    return deformation.finish(ijk, values), deformation.report


class GridDeformation:
    """One grid's deformation by ``fmap`` (a :class:`CageMap`), stage by stage: :meth:`region` (stage 1),
    :meth:`block` (stages 2-4 of any set of output leaves, so that blocks of them can be computed apart),
    :meth:`finish` (stage 5). ``rest_work``: as for :func:`deform_grid`."""

    def __init__(self, grid, fmap, *, tolerance=0.01, max_iterations=12, preserve_mass=False, rest_work=None):
        self.grid, self.fmap = grid, fmap
        self.tolerance, self.max_iterations = tolerance, max_iterations
        self.kind = grid_kind(grid)
        self.report = GridReport(grid.name, self.kind, grid.gridClass)
        self.report.tolerance = tolerance
        self.level_set = self.kind == "float" and grid.gridClass == "level set"
        self.use = jacobian_use(self.kind, preserve_mass, self.level_set)
        self.background = np.array(grid.background, dtype=np.float64)
        self.transform = IndexTransform(grid)
        t0 = time.perf_counter()
        rest = None if rest_work is None else rest_work.get(grid.name)
        if rest is None or not rest.serves(grid, fmap.cage):
            rest = RestWork(grid, self.kind, self.background, self.transform, fmap.cage)
            if rest_work is not None:
                rest_work[grid.name] = rest
        self.rest = rest
        self._rest_seconds = time.perf_counter() - t0

    def region(self):
        """Stage 1: the output leaves ``(m, 3)`` int64 to look at (:func:`active_region`); warns
        (:class:`OutsideCageWarning`) when input active voxels lie outside the rest cage."""
        report, start = self.report, self.fmap.evaluations
        t0 = time.perf_counter()
        report.input_active = self.grid.activeVoxelCount()
        out_leaves, _ = active_region(self.grid, self.fmap, self.transform, report, self.rest)
        report.timings["active region"] = self._rest_seconds + time.perf_counter() - t0
        report.evaluations += self.fmap.evaluations - start
        if report.active_outside_cage:
            warnings.warn(f"grid {self.grid.name!r}: {report.active_outside_cage} active voxels lie outside the "
                          f"rest cage; output voxels that map there get the background", OutsideCageWarning,
                          stacklevel=4)
        return out_leaves

    def block(self, out_leaves, report):
        """Stages 2-4 at the output leaves ``out_leaves`` ``(m, 3)`` int64 (any subset of :meth:`region`'s):
        the voxels ``ijk`` ``(n, 3)`` int64 that got a value and their ``values`` ``(n,)`` or ``(n, 3)``
        float64; the counters of :data:`BLOCK_COUNTS`, ``max_residual`` and the stages' timings go to
        ``report`` (a :class:`GridReport`)."""
        start = self.fmap.evaluations
        t0 = time.perf_counter()
        # where J is used, Newton with exact Jacobians from the first step (J of the last evaluation,
        # at the converged x); otherwise chord steps with the interpolated inverse Jacobian
        ijk, x, exact_j, ok = inverse_map(out_leaves, self.rest.content, self.fmap, self.transform, self.tolerance,
                                          self.max_iterations, 0 if self.use else CHORD_STEPS, report,
                                          interpolate=not self.use)
        report.timings["inverse map"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        values = sample(self.grid, self.kind, self.background, x[ok], self.transform, self.fmap.cage,
                        self.tolerance, report, self.rest.boxes)
        if self.use:
            jacobians = exact_j[ok]  # exact at every converged voxel (evaluated at its final x)
            report.exact_jacobians = int(np.isfinite(jacobians).all(axis=(1, 2)).sum())
            values = carried_values(self.grid, self.use, values, jacobians, self.background)
        report.timings["sampling"] = time.perf_counter() - t0
        report.evaluations += self.fmap.evaluations - start
        return ijk[ok], values

    def finish(self, ijk, values):
        """Stage 5: the output grid of the voxels ``ijk`` and their ``values`` (:func:`output_grid`)."""
        out = output_grid(self.grid, self.kind, self.level_set, ijk, values, self.background, self.report)
        self.report.output_active = out.activeVoxelCount()
        return out


def add_block_report(report, block):
    """Add the counters of a block's report (``block``: a dict of :data:`BLOCK_COUNTS`, ``max_residual`` and
    ``timings``) to the grid's ``report``; timings are summed (seconds of all the workers)."""
    for name in BLOCK_COUNTS:
        setattr(report, name, getattr(report, name) + int(block[name]))
    report.max_residual = max(report.max_residual, float(block["max_residual"]))
    for stage, seconds in block["timings"].items():
        report.timings[stage] = report.timings.get(stage, 0.0) + float(seconds)


def jacobian_use(kind, preserve_mass, level_set):
    """What J at the output voxels is for: ``"vectors"`` (vec3s grids), ``"mass"`` (fog with
    ``preserve_mass``), or None (not used)."""
    if kind == "vec3s":
        return "vectors"
    return "mass" if preserve_mass and not level_set else None


def active_region(grid, fmap, transform, report, rest):
    """Stage 1: the output leaves ``(m, 3)`` that the input's leaves (``rest``, a :class:`~.rest.RestWork`)
    reach (their corners mapped by ``f``, with a margin for the support and the map's bend) and the input's
    :class:`~.region.Content`; the input active voxels outside the rest cage are counted by ``rest`` (voxel by voxel
    in leaves with a corner outside)."""
    leaves = rest.leaves
    report.input_leaves = len(leaves)
    corners = len(rest.corner_world)
    mapped = transform.to_index(fmap(np.concatenate([rest.corner_world, rest.centre_world])))
    mapped_corners = mapped[:corners][rest.corner_inverse].reshape(-1, 8, 3)
    mapped_centres = mapped[corners:]
    bend = np.abs(mapped_centres - mapped_corners.mean(axis=1)).max(axis=1)
    margin = (1.0 + 2.0 * bend)[:, None]
    lo = np.floor_divide(np.ceil(mapped_corners.min(axis=1) - margin).astype(np.int64), LEAF)
    hi = np.floor_divide(np.floor(mapped_corners.max(axis=1) + margin).astype(np.int64), LEAF)
    spans = np.prod(np.maximum(hi - lo + 1, 0).astype(np.float64), axis=1)
    check_memory(int(spans.sum() * OUTPUT_LEAF_BYTES), f"grid {grid.name!r}: mapping its {len(leaves)} leaves to "
                                                       f"{spans.sum():.3g} output leaves", ADVICE)
    out_leaves = box_keys(lo, hi) * LEAF if len(leaves) else np.zeros((0, 3), dtype=np.int64)
    report.output_leaves = len(out_leaves)
    report.content_blocks = len(rest.content.blocks)
    report.active_outside_cage = rest.active_outside_cage
    return out_leaves, rest.content


def inverse_map(out_leaves, content, fmap, transform, tolerance, max_iterations, chord_steps, report,
                interpolate=False):
    """Stage 2: ``x = f^-1(y)`` at the output voxels that can see content: Newton on the lattice, then at
    the voxels of the cells whose image touches content whose interpolated first guess is near content,
    with ``chord_steps`` chord steps first. With ``interpolate``, the voxels of the cells whose
    :func:`interpolation_bounds` are within ``INTERPOLATION_MARGIN`` of the tolerance keep the
    interpolated ``x`` (converged, no Jacobian); the others go through Newton. Returns the voxels
    ``ijk``, their ``x``, ``J`` at the last exact evaluation (NaN where none) and the converged mask."""
    cells, node_of, node_x, node_j = lattice_map(out_leaves, fmap, transform, NODE_TOLERANCE * tolerance,
                                                 max_iterations, report)
    touches = cells_near_content(transform.to_index(node_x)[node_of], content)
    voxels = int(touches.sum()) * len(VOXEL_OFFSETS)
    check_memory(voxels * VOXEL_BYTES, f"grid {report.name!r}: the inverse map at {voxels:.3g} voxels", ADVICE)
    cells, interpolation = cells[touches], CellInterpolation(node_of[touches])
    bounds = np.full(len(cells), np.inf)
    if interpolate:
        bounds = interpolation_bounds(cells, interpolation.node_of, node_x, fmap, transform)
    ijk = (cells[:, None, :] + VOXEL_OFFSETS[None]).reshape(-1, 3)
    x0 = interpolation(node_x)
    # voxels whose first guess lies near no content keep the background, unevaluated
    kept = np.flatnonzero(content.supports(transform.to_index(x0)) & np.isfinite(x0).all(axis=1))
    ijk, x = ijk[kept], x0[kept]
    voxel_bound = bounds[kept // len(VOXEL_OFFSETS)]
    held = voxel_bound <= INTERPOLATION_MARGIN * tolerance
    solved = np.flatnonzero(~held)
    targets = transform.to_world(ijk[solved].astype(np.float64))
    report.evaluated = len(ijk)
    report.interpolated = int(held.sum())
    chord = InterpolatedInverse(interpolation, inverse(node_j) if solved.size else None, kept[solved])
    x[solved], exact_j, ok, residual = newton(fmap, targets, x[solved], transform.inverse, tolerance,
                                              max_iterations, jacobian_inverse=chord, chord_steps=chord_steps)
    converged = held.copy()
    converged[solved] = ok
    jacobians = np.full((len(ijk), 3, 3), np.nan)
    jacobians[solved] = exact_j
    report.converged = int(converged.sum())
    report.not_converged = int((~converged).sum())
    residuals = np.concatenate([voxel_bound[held], residual[ok]])
    report.max_residual = float(residuals.max()) if residuals.size else 0.0
    return ijk, x, jacobians, converged


def interpolation_bounds(cells, node_of, node_x, fmap, transform):
    """``(c,)`` an estimate, in output voxels, of the largest residual ``|f(x) - y|`` over each lattice
    cell of ``x`` interpolated trilinearly from its nodes (``node_of`` ``(c, 8)``, ``node_x``): the
    residuals at the midpoints of its 12 edges (each evaluated once for the cells that share it), the
    largest of the four along each axis, summed over the three axes, and at least the residual at its
    centre. Where the inverse map is quadratic over the cell, the interpolation's error is one parabola
    per axis (trilinear interpolation reproduces the mixed terms), each largest at the edges' midpoints,
    so that this sum bounds it; the nodes' own residuals are included."""
    lower, axes = node_of[:, EDGE_ENDS[:, 0]], np.broadcast_to(EDGE_AXES, (len(cells), len(EDGE_AXES)))
    midpoints, first, shared = np.unique((3 * lower + axes).reshape(-1), return_index=True, return_inverse=True)
    ends = node_x[node_of[:, EDGE_ENDS].reshape(-1, 2)]                         # (c * 12, 2, 3)
    middle = (cells[:, None, :] + LATTICE * CORNERS[EDGE_ENDS[:, 0]][None] + 0.5 * LATTICE * np.eye(3)[axes])
    points = np.concatenate([ends[first].mean(axis=1), node_x[node_of].mean(axis=1)])
    targets = np.concatenate([middle.reshape(-1, 3)[first], cells + LATTICE / 2.0])
    residual = np.linalg.norm(transform.to_index(fmap(points)) - targets, axis=1)
    edges = residual[:len(midpoints)][shared].reshape(-1, len(EDGE_ENDS))
    bound = sum(edges[:, EDGE_AXES == axis].max(axis=1) for axis in range(3))
    bound = np.maximum(bound, residual[len(midpoints):])
    return np.where(np.isfinite(bound), bound, np.inf)


def lattice_map(out_leaves, fmap, transform, tolerance, max_iterations, report):
    """The lattice cells ``(c, 3)`` of every LATTICE-th voxel of the output leaves, their node indices
    ``(c, 8)``, and ``x`` and ``J`` at the nodes (Newton with exact Jacobians from the posed guess)."""
    steps = np.arange(0, LEAF, LATTICE)
    cell_offsets = np.stack(np.meshgrid(steps, steps, steps, indexing="ij"), -1).reshape(-1, 3)
    cells = (out_leaves[:, None, :] + cell_offsets[None]).reshape(-1, 3)
    node_coords = (cells[:, None, :] + CORNERS[None] * LATTICE).reshape(-1, 3)
    # one int64 key per node: np.unique over rows (axis=0) sorts them far more slowly
    linear, node_of = np.unique(linear_keys(node_coords), return_inverse=True)
    nodes = unlinear_keys(linear)
    report.lattice_nodes = len(nodes)
    node_targets = transform.to_world(nodes.astype(np.float64))
    guess = fmap.posed_guess(node_targets)
    node_x, node_j, _, _ = newton(fmap, node_targets, guess, transform.inverse, tolerance, max_iterations)
    missing = np.isnan(node_j).any(axis=(1, 2))
    if missing.any():  # Jacobians where Newton stopped before evaluating one (never, in practice)
        node_j[missing] = fmap(node_x[missing], jacobians=True)[1]
    return cells, node_of.reshape(-1, 8), node_x, node_j


def cells_near_content(cell_x, content):
    """``(c,)`` bool: which cells (their nodes' ``x`` ``(c, 8, 3)``, input index space) have a rest-space
    image (the box of the nodes widened by the trilinear support of one voxel) that touches an input block
    of CELL^3 voxels with content; big images (strong compression) are kept, non-finite ones dropped."""
    finite = np.isfinite(cell_x).all(axis=(1, 2))
    cell_x[~finite] = 0.0
    lo = np.floor_divide(np.floor(cell_x.min(axis=1) - 1.0).astype(np.int64), CELL)
    hi = np.floor_divide(np.ceil(cell_x.max(axis=1) + 1.0).astype(np.int64), CELL)
    touches = np.zeros(len(cell_x), dtype=bool)
    wide = np.any(hi - lo > 3, axis=1)
    touches[wide] = True
    for corner in np.ndindex(4, 4, 4):
        key = lo + np.array(corner)
        valid = ~wide & ~touches & np.all(key <= hi, axis=1)
        touches[valid] |= in_sorted(content.blocks, linear_keys(key[valid]))[0]
    return touches & finite


class CellInterpolation:
    """Trilinear interpolation from the 8 nodes of each lattice cell (``node_of`` ``(c, 8)``) to its
    LATTICE^3 voxels (row ``cell * LATTICE^3 + voxel``, voxels in the order of ``VOXEL_OFFSETS``)."""

    def __init__(self, node_of):
        self.node_of = node_of

    def __call__(self, values):
        """``values`` ``(nodes, ...)`` interpolated at every voxel of the cells."""
        gathered = values[self.node_of].reshape(len(self.node_of), 8, -1)  # (cells, 8, entries)
        # one batched matrix product (BLAS), faster than the equivalent einsum
        return np.matmul(VOXEL_WEIGHTS, gathered).reshape((-1,) + values.shape[1:])

    def rows(self, values, rows):
        """``self(values)[rows]`` without interpolating the other voxels."""
        cell, voxel = np.divmod(rows, len(VOXEL_OFFSETS))
        gathered = values[self.node_of[cell]]  # (m, 8, ...)
        return np.einsum("mc,mc...->m...", VOXEL_WEIGHTS[voxel], gathered)


class InterpolatedInverse:
    """The chord steps' inverse Jacobians: the nodes' ``J^-1`` interpolated, on demand, at rows of the
    evaluated ``voxels`` (rows of the :class:`CellInterpolation`)."""

    def __init__(self, interpolation, node_jinv, voxels):
        self.interpolation, self.node_jinv, self.voxels = interpolation, node_jinv, voxels

    def __call__(self, rows):
        return self.interpolation.rows(self.node_jinv, self.voxels[rows])


def sample(grid, kind, background, x, transform, cage, tolerance, report, boxes=None):
    """Stage 3: the input sampled at the world points ``x``, with the background where ``x`` lies outside
    the rest cage (tested only where the value differs from the background; ``boxes``: the inside test's
    box states kept from frame to frame, :func:`~.inside.inside_rest_cage`)."""
    sampler = BlockSampler(grid, kind)
    sample_at = transform.to_index(x)
    # within a tenth of the tolerance of a voxel centre, sample at the centre: identities and
    # whole-voxel motions come out exact instead of picking up 1e-5 of the neighbours
    nearest = np.round(sample_at)
    snap = np.all(np.abs(sample_at - nearest) < 0.1 * tolerance, axis=1)
    sample_at[snap] = nearest[snap]
    values = sampler(sample_at)
    single = values.astype(np.float32) != background.astype(np.float32)  # as stored
    differs = single if kind == "float" else np.any(single, axis=1)
    outside = np.zeros(len(values), dtype=bool)
    rows = np.flatnonzero(differs)
    inside, report.inside_tested = inside_rest_cage(sample_at[rows], cage, transform.to_world, transform.to_index,
                                                    boxes)
    outside[rows] = ~inside
    values[outside] = background
    report.outside_cage = int(outside.sum())
    return values


def carried_values(grid, use, values, jacobians, background):
    """Stage 4: fog density divided by ``det J`` (``use == "mass"``), or vectors carried by ``J``
    (``J^-T``, normalised where asked, for covariant types); ``jacobians`` at each value's voxel."""
    if use == "mass":
        det = np.linalg.det(jacobians)
        return np.where(det > 0, values / np.where(det > 0, det, 1.0), background)
    vector_type = grid.vectorType
    if vector_type in ("covariant", "covariant normalize"):
        carried = matvec(np.swapaxes(inverse(jacobians), 1, 2), values)
        if vector_type == "covariant normalize":
            length = np.linalg.norm(carried, axis=1, keepdims=True)
            carried = np.where(length > 0, carried / np.where(length > 0, length, 1.0), carried)
    else:
        carried = matvec(jacobians, values)
    return np.where(np.all(values == background, axis=1, keepdims=True), values, carried)


def output_grid(grid, kind, level_set, ijk, values, background, report):
    """Stage 5: the output grid with the input's name, class, vector type, transform and metadata, the
    values at ``ijk`` (active where not the background), level sets rebuilt, pruned."""
    out = type(grid)()
    out.background = grid.background
    out.transform = grid.transform.deepCopy()
    out.name = grid.name
    out.gridClass = grid.gridClass
    if kind == "vec3s":
        out.vectorType = grid.vectorType
    write_blocks(out, ijk, values, background, kind)
    if level_set:
        t0 = time.perf_counter()
        out = rebuild_level_set(out, grid, background)
        report.timings["level-set rebuild"] = time.perf_counter() - t0
    out.prune(tolerance=(0.0, 0.0, 0.0) if kind == "vec3s" else 0.0)
    _copy_metadata(grid, out)
    out.saveFloatAsHalf = grid.saveFloatAsHalf
    return out


def _copy_metadata(source, target):
    for key, value in dict(source.metadata).items():
        if key.startswith("file_") or key in _OWN_METADATA:
            continue
        try:
            target[key] = value
        except (TypeError, ValueError):  # a metadata type the Python module cannot set
            pass
