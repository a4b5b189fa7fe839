"""Automatic enclosing cages: an alpha wrap of any geometry (MeshLab's, through pymeshlab), its
vertex count searched, its enclosure of every input point checked exactly and repaired, then pulled
in towards the points (:mod:`.cage_shrink`) and checked again.

Implementation notes: ``docs/guide/implementation.md``.
"""
import time

import numpy as np
from scipy.sparse import coo_matrix

from ..geometry import GeometryError, PointCloud, PolygonSoup, TriangleMesh, Volume, check_finite
from ..geometry.foreign import from_foreign
from ..geometry.volume import affine_of, import_openvdb
from .cage import Cage
from .cage_shrink import shrink_cage
from .queries import triangle_distances, winding_numbers
from .validation import plural, signed_volume

__all__ = ["make_cage", "MAKE_CAGE_METHODS"]

#: The ways :func:`make_cage` can build a cage.
MAKE_CAGE_METHODS = ("wrap",)
#: Default margin, as a fraction of the input's bounding-box diagonal.
DEFAULT_MARGIN = 0.0025
#: The wrap's offset as a fraction of its alpha.
OFFSET_PER_ALPHA = 0.2
#: The vertex count is searched until it is within this fraction of the one asked for...
VERTEX_TOLERANCE = 0.05
#: ...or this many wraps were made; the nearest one is kept.
SEARCH_WRAPS = 6
#: Rounds of repairs before giving up; each gives the failing points guards of their own, of
#: inradius the margin (at least GUARD_CELL_FLOOR of the diagonal) times this, and this again for
#: a point that fails with one.
REPAIR_ROUNDS = 6
GUARD_GROWTH = 1.25
#: The guards' cells start at this times the margin (and at least GUARD_CELL_FLOOR times the
#: diagonal), and grow until there are at most :data:`GUARD_CELLS` guards.
GUARD_CELL = 2.0
GUARD_CELL_FLOOR = 1e-3
GUARD_CELLS = 30_000
#: Added to every guard's inradius and to the side of the tiny triangles, as a fraction of the
#: diagonal, so that no guard or triangle is degenerate.
GUARD_FLOOR = 1e-5
#: Bound on the error of MeshLab's point-to-mesh distances (about 1e-7 of the distance here), as a
#: fraction of the diagonal; distances closer than this to the margin are recomputed in float64.
DISTANCE_SLACK = 1e-5
#: The check bins the points into at most this many cells.
CHECK_CELLS = 50_000
#: Neighbours of each point in the k-d tree that groups the points lying on one side of the cage.
NEIGHBOURS = 8
#: The reference wrap that measures the volume of a shape with no closed surface: alpha as a
#: fraction of the diagonal (and at least 3 times the median spacing of the points), offset as a
#: fraction of alpha, and at most this many points (a voxel-grid subsample of larger sets).
REFERENCE_ALPHA = 0.02
REFERENCE_OFFSET = 0.05
REFERENCE_POINTS = 150_000
#: Seconds the pulling in of the enclosing wrap may take (:func:`.cage_shrink.shrink_cage`), at most,
#: and at most what is left of this many seconds since make_cage began, less the time of a check.
SHRINK_SECONDS = 3.0
SHRINK_DEADLINE = 7.5


def make_cage(geometry, *, vertices=200, margin=None, method="wrap"):
    """A cage that encloses ``geometry`` tightly: an alpha wrap with its enclosure checked.

    Built on MeshLab's alpha wrap (pymeshlab's ``generate_alpha_wrap``; Portaneri, Rouxel-Labbé,
    Hemmer, Cohen-Steiner and Alliez, "Alpha Wrapping with an Offset", ACM Transactions on Graphics
    (SIGGRAPH) 41(4), 2022). The result is watertight, 2-manifold and free of self-intersections,
    and its genus follows the shape where alpha allows. What is wrapped is the input's guards:
    icosahedra that hold the margin (see the module's text). Alpha is searched to give about
    ``vertices`` vertices, with an offset of alpha / 5. Every input point is then checked to lie
    inside, at least ``margin`` from the cage. Any that fail get guards of their own and the wrap is
    done again. The enclosing wrap is then pulled in towards the points, keeping the margin and the
    vertex count (:func:`.cage_shrink.shrink_cage`: a flow down the gradient of its volume and edge
    flips, after Sacht et al., "Nested Cages", 2015), and checked again; a pulled-in cage that
    failed the check would give way to the wrap. ``cage.notes`` says what was done and what was
    measured.

    Parameters
    ----------
    geometry : TriangleMesh, PolygonSoup, PointCloud, Volume or (n, 3) array_like of float
        What to enclose: a mesh's vertices and triangles, a soup's corners, a cloud's points, an
        array's rows, or a volume's active voxel centres in world space (for a level set, its
        active voxels with a negative value: the inner half of the narrow band, whose cage encloses
        the whole interior). Open3D point clouds and triangle meshes and pymeshlab meshes are read
        as these.
    vertices : int, keyword-only
        About how many vertices the cage should have (at least 4). The count reached is in the notes.
    margin : float, optional, keyword-only
        Smallest distance from any input point to the cage, in the input's units (default: 0.25 % of
        the diagonal of the points' bounding box).
    method : {"wrap"}, keyword-only
        How the cage is built: ``"wrap"``, the alpha wrap.

    Returns
    -------
    Cage
        Its ``notes`` give the vertex count, the alpha and offset, the repairs, the smallest and
        largest point-to-cage distances and the cage/shape volume ratio. The shape's volume is the
        enclosed volume of a closed, consistently oriented input mesh, or a Volume's largest grid's
        (its active voxels, or the inside of a level set's zero isosurface). Otherwise it is the
        volume of a fine alpha wrap of the points.

    Raises
    ------
    TypeError
        A ``geometry`` of another type.
    GeometryError
        No points, non-finite points, fewer than 4 points, all points at one place, or a wrap that
        could not be repaired.
    ValueError
        ``vertices`` below 4, ``margin`` negative or not finite, or an unknown ``method``.
    ImportError
        When pymeshlab is missing (``pip install pymeshlab``).
    """
    try:
        import pymeshlab
    except ImportError as error:
        raise ImportError(f"make_cage needs pymeshlab: pip install pymeshlab (or spacedeform[cage]) "
                          f"({error})") from None
    if method not in MAKE_CAGE_METHODS:
        raise ValueError(f"method must be one of {', '.join(MAKE_CAGE_METHODS)}, not {method!r}")
    if isinstance(vertices, bool) or not isinstance(vertices, (int, np.integer)) or vertices < 4:
        raise ValueError(f"vertices must be an integer of at least 4, not {vertices!r}")
    start = time.perf_counter()
    points, triangles, what, grids_volume = _input_of(geometry)
    lo, hi = points.min(axis=0), points.max(axis=0)
    centre, diagonal = (lo + hi) / 2.0, float(np.linalg.norm(hi - lo))
    if not diagonal > 0:
        raise GeometryError(f"the {len(points)} points of the {what} all coincide: there is nothing to enclose")
    if margin is None:
        margin = DEFAULT_MARGIN * diagonal
    elif not (np.isfinite(margin) and margin >= 0):
        raise ValueError(f"margin must be a finite distance of 0 or more, not {margin!r}")
    margin = float(margin)
    local = points - centre
    guards = _Guards(diagonal)
    cover, cell, notes = guards.cover(local, margin)
    big = _longest_edges(local, triangles) > cell   # smaller triangles lie within their vertices' guards
    wrapper = _Wrapper(pymeshlab, *_joined([cover, (local, triangles[big])]), diagonal)
    shape_volume, shape = grids_volume or _shape_volume(pymeshlab, local, triangles, diagonal)
    alpha = 0.1 * diagonal * (100.0 / vertices) ** (1 / 1.6)
    grown = np.zeros(len(points))      # each point's own guard, in units of the repair's radius
    for round_ in range(REPAIR_ROUNDS + 1):
        alpha, wrap = wrapper.search(vertices, alpha)
        cage = Cage.oriented(wrap.vertices + centre, wrap.triangles)
        if len(cage.self_intersections):
            pairs = plural(len(cage.self_intersections), "self-intersecting triangle pair")
            raise GeometryError(f"the alpha wrap has {pairs} (alpha {alpha:.4g}, offset {wrap.offset:.4g})")
        check = _Enclosure(pymeshlab, points, cage, margin, diagonal)
        if check.ok:
            break
        if round_ == REPAIR_ROUNDS:
            raise GeometryError(f"could not enclose the {what}: after {REPAIR_ROUNDS} repairs "
                                f"{plural(int((~check.passed).sum()), 'point')} still fail the margin {margin:.4g} "
                                f"(smallest distance {check.smallest:.4g})")
        failing = ~check.passed
        grown[failing] = np.where(grown[failing] > 0, grown[failing], 1.0) * GUARD_GROWTH
        radius = max(margin, GUARD_CELL_FLOOR * diagonal) * grown[failing]
        wrapper.add(guards.around(local[failing], radius))
        notes.append(f"repair {round_ + 1}: {plural(int(failing.sum()), 'point')} closer than the margin to the cage "
                     f"({int((~check.inside).sum())} outside it): wrapped again with a guard of inradius "
                     f"{radius.min():.4g} to {radius.max():.4g} around each")
    cage, check = _pulled_in(pymeshlab, cage, check, points, margin, diagonal, shape_volume, start, notes)
    count = f"{len(cage.vertices)} vertices, {len(cage.triangles)} triangles (asked for {vertices} vertices"
    count += ")" if abs(len(cage.vertices) - vertices) <= VERTEX_TOLERANCE * vertices else (
        f"; the nearest of {wrapper.last_search} wraps)")
    notes.insert(0, f"alpha wrap (Portaneri et al. 2022, pymeshlab) of the {what}: {count}; alpha {alpha:.4g} "
                    f"({100 * alpha / diagonal:.3g} % of the diagonal), offset {wrap.offset:.4g}, margin {margin:.4g}")
    notes.append(f"encloses all {len(points)} points (winding numbers), no self-intersecting triangle pair; "
                 f"point-to-cage distance from {check.smallest:.4g} to {check.largest:.4g} "
                 f"({100 * check.largest / diagonal:.3g} % of the diagonal)")
    notes.append(f"cage/shape volume ratio {cage.signed_volume() / shape_volume:.3g} (shape: {shape}, "
                 f"volume {shape_volume:.4g})")
    cage.notes.extend(notes)
    return cage


def _pulled_in(pymeshlab, cage, check, points, margin, diagonal, shape_volume, start, notes):
    """``(cage, check)``: the enclosing ``cage`` pulled in by :func:`.cage_shrink.shrink_cage`,
    keeping the margin (and at least :data:`GUARD_CELL_FLOOR` of the diagonal where the margin is
    smaller and the cage already keeps that), and its exact check. The given ones when the pulled-in
    cage fails that check (a note says so)."""
    keep = min(max(margin + DISTANCE_SLACK * diagonal, GUARD_CELL_FLOOR * diagonal), check.smallest)
    seconds = min(SHRINK_SECONDS, SHRINK_DEADLINE - (time.perf_counter() - start) - check.seconds)
    if keep <= 2.0 * DISTANCE_SLACK * diagonal or seconds <= 0:
        notes.append("not pulled in: " + ("no time left" if seconds <= 0 else "the wrap touches the points"))
        return cage, check
    began = time.perf_counter()
    lower = check.distance - DISTANCE_SLACK * diagonal
    vertices, triangles, steps, flips = shrink_cage(cage.vertices, cage.triangles, points, lower, keep,
                                                    seconds=seconds)
    took = time.perf_counter() - began
    pulled = Cage.oriented(vertices, triangles)
    pulled_check = _Enclosure(pymeshlab, points, pulled, margin, diagonal)
    done = (f"{steps} steps of the vertices down the volume's gradient and {plural(flips, 'edge flip')}, "
            f"each undone where it came closer than {keep:.4g} to a point or made the cage meet itself "
            f"(after Sacht et al. 2015, libigl)")
    if len(pulled.self_intersections) or not pulled_check.ok:
        notes.append(f"not pulled in: the cage after {done} failed the check")
        return cage, check
    notes.append(f"pulled in by {done}, in {took:.2f} s: the cage's volume from "
                 f"{cage.signed_volume() / shape_volume:.3g} to {pulled.signed_volume() / shape_volume:.3g} "
                 f"times the shape's")
    return pulled, pulled_check


def _input_of(geometry):
    """``(points (n, 3) float64, triangles (m, 3) int64, what, volume)``: the points to enclose,
    the triangles among them (none for point sets), what the input is (for messages) and, for a
    Volume, ``(volume, what it is)`` of its largest grid (else None). Open3D and pymeshlab objects
    are read as their kinds."""
    volume = None
    geometry = from_foreign(geometry)[0]
    if isinstance(geometry, TriangleMesh):
        points, triangles, what = geometry.vertices, geometry.triangles, "mesh"
    elif isinstance(geometry, PolygonSoup):
        points = geometry.points
        triangles, what = np.arange(len(points)).reshape(-1, 3), "polygon soup"
    elif isinstance(geometry, PointCloud):
        points, triangles, what = geometry.points, None, "point cloud"
    elif isinstance(geometry, Volume):
        (points, volume), triangles, what = _volume_points(geometry), None, "volume"
    else:
        try:
            points = np.array(geometry, dtype=np.float64)
        except (TypeError, ValueError) as error:
            raise TypeError(f"geometry must be a TriangleMesh, PolygonSoup, PointCloud, Volume or an (n, 3) "
                            f"array of points, not {type(geometry).__name__} ({error})") from None
        if points.ndim != 2 or points.shape[1] != 3:
            raise GeometryError(f"points must have shape (n, 3), got {points.shape}")
        triangles, what = None, "points"
    if len(points) == 0:
        raise GeometryError(f"the {what} has no points: there is nothing to enclose")
    if len(points) < 4:
        raise GeometryError(f"the {what} has {plural(len(points), 'point')}; a cage needs at least 4")
    check_finite(points, "points")
    if triangles is None:
        triangles = np.zeros((0, 3), dtype=np.int64)
    return np.asarray(points, dtype=np.float64), np.asarray(triangles, dtype=np.int64), what, volume


def _volume_points(volume):
    """``(points, (volume, what it is))``: world positions ``(n, 3)`` of every grid's active voxels
    (tiles expanded to their voxels; for a level set, the active voxels of negative value), and the
    largest of the grids' own volumes (a fog or vector grid's active voxels, the inside of a level
    set's zero isosurface)."""
    vdb = import_openvdb()
    found, volumes = [], []
    for grid in volume.grids:
        matrix, origin = affine_of(grid)
        level_set = grid.gridClass == vdb.GridClass.LEVEL_SET
        rows = np.fromiter((v for item in grid.iterOnValues()
                            for v in (*item["min"], item["depth"], item["value"] if level_set else -1.0)),
                           dtype=np.float64).reshape(-1, 5)
        rows = rows[rows[:, 4] < 0]
        # sides[d + 1]: the voxels along a side of a tile at depth d (voxels are at the last depth)
        sides = 1 << np.cumsum(np.array(grid.nodeLog2Dims()[::-1]))[::-1]
        single = rows[:, 3] == len(sides) - 1
        voxels = [rows[single, :3]]
        for corner, depth in zip(rows[~single, :3], rows[~single, 3].astype(int)):
            axes = [corner[k] + np.arange(sides[depth + 1]) for k in range(3)]
            voxels.append(np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3))
        voxels = np.concatenate(voxels)
        if len(voxels):
            found.append(voxels @ matrix.T + origin)
        if level_set:
            points, triangles, quads = grid.convertToPolygons(isovalue=0.0)
            surface = np.concatenate([triangles, quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]]).astype(np.int64)
            volumes.append((abs(signed_volume(np.asarray(points, dtype=np.float64), surface, origin)),
                            f"the inside of grid {grid.name!r}'s zero isosurface"))
        else:
            volumes.append((len(voxels) * abs(np.linalg.det(matrix)),
                            f"the {len(voxels)} active voxels of grid {grid.name!r}"))
    if not found:
        raise GeometryError(f"the volume ({', '.join(volume.names) or 'no grids'}) has no active voxels "
                            f"(of negative value, for a level set): there is nothing to enclose")
    return np.concatenate(found), max(volumes)


def _longest_edges(points, triangles):
    """``(m,)``: the longest edge of each triangle."""
    corners = points[triangles]
    return np.max([np.linalg.norm(corners[:, k] - corners[:, (k + 1) % 3], axis=1) for k in range(3)], axis=0)


def _joined(parts):
    """One ``(vertices, triangles)`` from several."""
    vertices, triangles, base = [], [], 0
    for v, t in parts:
        vertices.append(v)
        triangles.append(np.asarray(t, dtype=np.int64).reshape(-1, 3) + base)
        base += len(v)
    return np.concatenate(vertices), np.concatenate(triangles)


def _points_as_triangles(points, triangles, diagonal):
    """The given triangles, and a tiny triangle at each point that no triangle uses (a voxel-grid
    subsample of at most :data:`REFERENCE_POINTS` of them), for an alpha wrap of the points alone
    (a mesh without faces crashes MeshLab's)."""
    loose = np.ones(len(points), dtype=bool)
    loose[triangles.reshape(-1)] = False
    alone = points[loose]
    if len(alone) > REFERENCE_POINTS:
        alone = alone[np.sort(_binned(alone, REFERENCE_POINTS, diagonal * GUARD_CELL_FLOOR)[0])]
    side = GUARD_FLOOR * diagonal
    tiny = np.concatenate([alone, alone + (side, 0.0, 0.0), alone + (0.0, side, 0.0)])
    meshed = (points, triangles) if len(triangles) else (np.zeros((0, 3)), triangles)
    return _joined([meshed, (tiny, np.arange(len(tiny)).reshape(3, -1).T)])


class _Wrap:
    """One alpha wrap: vertices and triangles (in the wrapper's frame) and its offset."""

    def __init__(self, vertices, triangles, offset):
        self.vertices, self.triangles, self.offset = vertices, triangles, offset


class _Wrapper:
    """Alpha wraps of one input (to which guards can be added), and the search of alpha for a
    vertex count."""

    def __init__(self, pymeshlab, vertices, triangles, diagonal):
        self.pymeshlab, self.diagonal = pymeshlab, diagonal
        self.vertices, self.triangles = vertices, triangles
        self.last_search = 0
        self._set = None

    def add(self, parts):
        """Add ``(vertices, triangles)`` to the input of the next wraps."""
        vertices, triangles = parts
        self.triangles = np.concatenate([self.triangles, triangles + len(self.vertices)])
        self.vertices = np.concatenate([self.vertices, vertices])
        self._set = None

    def wrap(self, alpha, offset):
        pymeshlab = self.pymeshlab
        if self._set is None:
            self._set = pymeshlab.MeshSet()
            self._set.add_mesh(pymeshlab.Mesh(self.vertices, self.triangles.astype(np.int32)))
        meshes = self._set
        meshes.set_current_mesh(0)
        meshes.generate_alpha_wrap(alpha=pymeshlab.PureValue(alpha), offset=pymeshlab.PureValue(offset))
        mesh = meshes.current_mesh()
        wrap = _Wrap(mesh.vertex_matrix().astype(np.float64), mesh.face_matrix().astype(np.int64), offset)
        meshes.delete_current_mesh()
        return wrap

    def search(self, target, alpha):
        """``(alpha, wrap)``: the wrap whose vertex count is nearest ``target``, alpha searched from
        ``alpha`` by secant steps on log(count) against log(alpha), inside a bracket once found."""
        tried, too_fine, too_coarse, slope = [], None, None, 1.6
        lowest, highest = 1e-3 * self.diagonal, 2.0 * self.diagonal
        for _ in range(SEARCH_WRAPS):
            wrap = self.wrap(alpha, OFFSET_PER_ALPHA * alpha)
            count = len(wrap.vertices)
            tried.append((abs(np.log(count / target)), alpha, wrap))
            if abs(count - target) <= VERTEX_TOLERANCE * target:
                break
            if len(tried) > 1 and tried[-2][1] != alpha and len(tried[-2][2].vertices) != count:
                previous = tried[-2]
                slope = float(np.clip(-np.log(len(previous[2].vertices) / count) / np.log(previous[1] / alpha),
                                      0.5, 4.0))
            if count > target:
                too_fine = alpha
            else:
                too_coarse = alpha
            step = alpha * (count / target) ** (1.0 / slope)
            if too_fine is not None and too_coarse is not None and not too_fine < step < too_coarse:
                step = np.sqrt(too_fine * too_coarse)
            alpha = float(np.clip(step, lowest, highest))
        self.last_search = len(tried)
        _, alpha, wrap = min(tried, key=lambda item: item[0])
        return alpha, wrap


class _Guards:
    """Icosahedra that keep the cage at least a given distance from the points they surround."""

    def __init__(self, diagonal):
        phi = (1.0 + 5.0 ** 0.5) / 2.0
        unit = np.array([(0, s, t * phi) for s in (-1, 1) for t in (-1, 1)], dtype=np.float64)
        unit = np.concatenate([np.roll(unit, k, axis=1) for k in range(3)])
        from scipy.spatial import ConvexHull  # 0.17 s: imported by the first cage, not with spacedeform

        hull = ConvexHull(unit)
        self._vertices = unit / -hull.equations[:, 3].max()   # inradius 1
        self._triangles = hull.simplices.astype(np.int64)
        self._diagonal = diagonal

    def _icosahedra(self, centres, inradius):
        k = len(self._vertices)
        vertices = (centres[:, None, :] + self._vertices[None] * inradius[:, None, None]).reshape(-1, 3)
        triangles = (self._triangles[None] + k * np.arange(len(centres))[:, None, None]).reshape(-1, 3)
        return vertices, triangles

    def around(self, points, radius):
        """``(vertices, triangles)``: an icosahedron of inradius ``radius`` (one per point) about each point."""
        return self._icosahedra(points, radius + GUARD_FLOOR * self._diagonal)

    def cover(self, points, margin):
        """``((vertices, triangles), cell, notes)``: one icosahedron per cell of side ``cell`` that
        holds points and has an empty face neighbour. Each is centred on its points' mean and its
        inradius is ``margin`` plus their largest distance from it. The cell starts at
        :data:`GUARD_CELL` times the margin and grows until there are at most :data:`GUARD_CELLS`
        guards."""
        cell = max(GUARD_CELL * margin, GUARD_CELL_FLOOR * self._diagonal)
        while True:
            keys, _, which = _cells(points, cell)
            low = keys.min(axis=0) - 1
            extent = keys.max(axis=0) - low + 2
            linear = np.ravel_multi_index((keys - low).T, extent)      # sorted, as the keys are
            buried = np.ones(len(keys), dtype=bool)
            for step in np.concatenate([np.eye(3, dtype=np.int64), -np.eye(3, dtype=np.int64)]):
                neighbour = np.ravel_multi_index((keys - low + step).T, extent)
                at = np.minimum(np.searchsorted(linear, neighbour), len(linear) - 1)
                buried &= linear[at] == neighbour
            if (~buried).sum() <= GUARD_CELLS:
                break
            cell *= 1.25 * ((~buried).sum() / GUARD_CELLS) ** 0.5
        mean, reach = _means(points, which)
        kept = ~buried
        notes = [f"guards: {plural(int(kept.sum()), 'icosahedron', 'icosahedra')} around the points of the "
                 f"cells of side {cell:.4g} that have an empty neighbour ({int(buried.sum())} without one), each "
                 f"of inradius the margin plus its cell's reach"]
        return self._icosahedra(mean[kept], margin + reach[kept] + GUARD_FLOOR * self._diagonal), cell, notes


class _Enclosure:
    """Whether every point is inside ``cage`` (winding number above 1/2) at least ``margin`` from it.

    The points are binned into at most :data:`CHECK_CELLS` cells. The distance from a cell's mean
    to the cage, less a point's distance from that mean, bounds the point's distance from below,
    and the sum bounds it from above. Exact distances are taken only where the bounds leave the
    margin, the smallest or the largest distance in doubt.

    ``inside`` and ``passed`` per point; ``distance``, exact where it decides and a lower bound
    elsewhere; ``smallest`` and ``largest``; ``groups``, the winding numbers taken; ``ok`` when every
    point passed; ``seconds``, the time the check took.
    """

    def __init__(self, pymeshlab, points, cage, margin, diagonal):
        began = time.perf_counter()
        self._meshes = pymeshlab.MeshSet()
        self._meshes.add_mesh(pymeshlab.Mesh(np.asarray(cage.vertices), np.asarray(cage.triangles, dtype=np.int32)))
        self._pymeshlab, self._reach = pymeshlab, 4.0 * (diagonal + 2.0 * cage.scale)
        self._slack = DISTANCE_SLACK * diagonal
        which = _binned(points, CHECK_CELLS, diagonal * GUARD_CELL_FLOOR)[1]
        means, reach = _means(points, which)
        centre_distance = self._distances(means)
        offset = np.linalg.norm(points - means[which], axis=1)
        lower, upper = centre_distance[which] - offset, centre_distance[which] + offset
        doubt = np.flatnonzero((lower < margin + self._slack) | (lower <= upper.min()) | (upper >= lower.max()))
        distance = lower
        distance[doubt] = self._distances(points[doubt])
        close = doubt[(distance[doubt] < margin + self._slack) | (distance[doubt] <= distance[doubt].min() + self._slack)]
        corners = cage.vertices[cage.triangles]
        for rows in np.array_split(close, max(1, len(close) * len(corners) // (1 << 20))):
            distance[rows] = triangle_distances(points[rows], corners)[0].min(axis=1)
        self.distance = distance
        self.smallest, self.largest = float(distance[doubt].min()), float(distance[doubt].max())
        self.inside = self._inside(points, cage, which, means, centre_distance - reach > self._slack,
                                   centre_distance)
        self.passed = self.inside & (distance >= margin)
        self.ok = bool(self.passed.all())
        self.seconds = time.perf_counter() - began

    def _distances(self, points):
        """Distances from ``points`` to the cage, by MeshLab (within :data:`DISTANCE_SLACK` of the
        diagonal)."""
        meshes = self._meshes
        meshes.add_mesh(self._pymeshlab.Mesh(np.ascontiguousarray(points, dtype=np.float64)))
        meshes.compute_scalar_by_distance_from_another_mesh_per_vertex(
            measuremesh=meshes.current_mesh_id(), refmesh=0, signeddist=False,
            maxdist=self._pymeshlab.PureValue(self._reach))
        distance = meshes.current_mesh().vertex_scalar_array().astype(np.float64)
        meshes.delete_current_mesh()
        return distance

    def _inside(self, points, cage, which, means, clear, centre_distance):
        """Which points have a winding number above 1/2. A ball that does not meet the cage lies
        on one side of it, and so do two such balls that overlap. The balls are those about the
        means of the ``clear`` cells (which hold all their points) and about each point of the
        other cells; one winding number is taken per group of overlapping balls (k-d tree
        neighbours), and one per point whose ball is empty."""
        from scipy.sparse.csgraph import connected_components
        from scipy.spatial import cKDTree

        loose = np.flatnonzero(~clear[which])
        centres = np.concatenate([means[clear], points[loose]])
        radius = np.concatenate([centre_distance[clear], self.distance[loose]]) - self._slack
        node = np.empty(len(points), dtype=np.int64)
        node[~clear[which]] = len(means[clear]) + np.arange(len(loose))
        node[clear[which]] = np.cumsum(clear)[which[clear[which]]] - 1
        k = min(NEIGHBOURS + 1, len(centres))
        gap, neighbour = cKDTree(centres).query(centres, k=k, workers=-1)
        rows = np.repeat(np.arange(len(centres)), k)
        neighbour = neighbour.reshape(-1)
        linked = (gap.reshape(-1) < radius[rows] + radius[neighbour]) & (radius[rows] > 0) & (radius[neighbour] > 0)
        graph = coo_matrix((np.ones(int(linked.sum())), (rows[linked], neighbour[linked])),
                           shape=(len(centres), len(centres)))
        self.groups, group = connected_components(graph, directed=False)
        first = np.unique(group, return_index=True)[1]
        return (winding_numbers(centres[first], cage) > 0.5)[group][node]


def _cells(points, size):
    """The cells of side ``size`` (integer coordinates ``(m, 3)``, sorted) that hold ``points``,
    the first point in each, and the cell of each point."""
    keys = np.floor(points / size).astype(np.int64)
    low = keys.min(axis=0)
    extent = keys.max(axis=0) - low + 1
    linear = np.ravel_multi_index((keys - low).T, extent)
    unique, first, which = np.unique(linear, return_index=True, return_inverse=True)
    return np.stack(np.unravel_index(unique, extent), axis=1) + low, first, which.reshape(-1)


def _binned(points, limit, size):
    """``(first, which)`` of :func:`_cells`, for cells whose side is grown from ``size`` until at
    most ``limit`` of them hold points."""
    while True:
        keys, first, which = _cells(points, size)
        if len(keys) <= limit:
            return first, which
        size *= 1.25 * (len(keys) / limit) ** 0.5


def _means(points, which):
    """The mean ``(m, 3)`` of the points of each cell and their largest distance ``(m,)`` from it."""
    cells = int(which.max()) + 1
    count = np.bincount(which, minlength=cells)
    mean = np.stack([np.bincount(which, points[:, k], cells) for k in range(3)], axis=1) / count[:, None]
    reach = np.zeros(cells)
    np.maximum.at(reach, which, np.linalg.norm(points - mean[which], axis=1))
    return mean, reach


def _shape_volume(pymeshlab, points, triangles, diagonal):
    """``(volume, what it is)``: the enclosed volume of a closed, consistently oriented input mesh,
    else that of a fine alpha wrap of the input."""
    from scipy.spatial import cKDTree

    if len(triangles):
        directed = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])
        undirected = np.unique(np.sort(directed, axis=1), axis=0, return_counts=True)[1]
        if (undirected == 2).all() and len(np.unique(directed, axis=0)) == len(directed):
            volume = abs(signed_volume(points, triangles, np.zeros(3)))
            if volume > 0:
                return volume, "the input mesh's enclosed volume"
    sample = points[np.random.default_rng(0).choice(len(points), min(len(points), 2000), replace=False)]
    spacing = float(np.median(cKDTree(points).query(sample, k=2)[0][:, 1]))
    alpha = max(REFERENCE_ALPHA * diagonal, 3.0 * spacing)
    wrap = _Wrapper(pymeshlab, *_points_as_triangles(points, triangles, diagonal), diagonal).wrap(
        alpha, REFERENCE_OFFSET * alpha)
    return (abs(signed_volume(wrap.vertices, wrap.triangles, np.zeros(3))),
            f"an alpha wrap of the input with alpha {alpha:.4g} and offset {REFERENCE_OFFSET * alpha:.4g}, "
            f"as it has no closed surface")
