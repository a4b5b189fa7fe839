"""Harmonic coordinates: invariants, the solve against direct and FEM solves, the grid's cell
classification on awkward cages, outside policies, gradients, keep_grid and bindings."""
import numpy as np
import pytest
from scipy import sparse
from scipy.sparse.linalg import spsolve

import spacedeform as sd
from conftest import box_cage, ico_cage, inside_points, random_affine, shared_data
from spacedeform.datasets import uniform_ball
from spacedeform.backend.engine import resolve_device
from spacedeform.coordinates.harmonic.boundary import THETA_MIN, boundary_scheme
from spacedeform.coordinates.harmonic.grid import (BOUNDARY, EXTERIOR, FIXED, INTERIOR, Grid, classify_cells,
                                                   interpolation_matrices, locate)
from spacedeform.coordinates.harmonic.laplace import UNKNOWN, LaplaceSolver, laplace_system

REAL_CAGES = {
    "horse": "cages-mvc-horse/Horse_2_Cage.obj",
    "bunny": "cages-tri-misc/bunny-cage-robust.obj",
    "hand": "cages-tri-misc/hand_bones_bounding-proxy.obj",
    "bar": "cages-gc-bar/bar_cage_3d.obj",
}
QUIET = dict(progress=False)
#: Non-negativity "to the solver's tolerance" (float32 solve, 1e-6 relative residual).
SIGN_TOLERANCE = 1e-6


def node_labels(grid, cage, cells):
    return boundary_scheme(grid, cage, cells).labels


def u_cage(gap):
    """A U: two arms 1 x 0.6 x 1 joined at the bottom, facing each other across ``gap``."""
    xs = [0.0, 1.0, 1.0 + gap, 2.0 + gap]
    ys = [0.0, 0.6]
    zs = [0.0, 0.4, 1.4]
    grid = {(i, j, k): n for n, (i, j, k) in enumerate(
        (i, j, k) for k in range(3) for j in range(2) for i in range(4))}
    v = np.array([[xs[i], ys[j], zs[k]] for (i, j, k) in grid])
    solid = {(i, k) for i in range(3) for k in range(1)} | {(0, 1), (2, 1)}   # (x cell, z cell)
    triangles = []

    def face(corners):
        a, b, c, d = (grid[x] for x in corners)
        triangles.extend([(a, b, c), (a, c, d)])

    for (i, k) in solid:
        for j in range(1):
            # faces of the block (i, j, k) that border empty space
            if (i - 1, k) not in solid:
                face([(i, 0, k), (i, 0, k + 1), (i, 1, k + 1), (i, 1, k)])
            if (i + 1, k) not in solid:
                face([(i + 1, 0, k), (i + 1, 1, k), (i + 1, 1, k + 1), (i + 1, 0, k + 1)])
            if (i, k - 1) not in solid:
                face([(i, 0, k), (i, 1, k), (i + 1, 1, k), (i + 1, 0, k)])
            if (i, k + 1) not in solid:
                face([(i, 0, k + 1), (i + 1, 0, k + 1), (i + 1, 1, k + 1), (i, 1, k + 1)])
            face([(i, 0, k), (i + 1, 0, k), (i + 1, 0, k + 1), (i, 0, k + 1)])
            face([(i, 1, k), (i, 1, k + 1), (i + 1, 1, k + 1), (i + 1, 1, k)])
    used = np.unique(triangles)
    remap = np.full(len(v), -1)
    remap[used] = np.arange(len(used))
    return sd.Cage.oriented(v[used], remap[np.array(triangles)])


def load_real(name):
    return sd.Cage.load(shared_data(REAL_CAGES[name]))


def check_affine(coordinates, points, cage, rng, tol=1e-5, rows=None):
    A, t = random_affine(rng)
    posed = cage.vertices @ A.T + t
    moved = coordinates.deform(posed)
    size = np.linalg.norm(posed.max(axis=0) - posed.min(axis=0))
    rows = slice(None) if rows is None else rows
    error = np.abs(moved[rows] - (points[rows] @ A.T + t)).max() / size
    assert error < tol, error
    return error


def inner_cell_rows(grid, points):
    """Points whose cell has all eight corners inside the cage (solved or Dirichlet nodes): there
    the raw trilinear values inherit the grid's linear precision; in the other cells the exterior
    corners carry the extension, which costs linear precision until the row correction."""
    cell, _, _ = locate(grid.grid, points)
    labels = grid.node_labels
    ok = np.ones(len(points), dtype=bool)
    for dz in (0, 1):
        for dy in (0, 1):
            for dx in (0, 1):
                ok &= labels[cell[:, 2] + dz, cell[:, 1] + dy, cell[:, 0] + dx] != EXTERIOR
    return ok


def check_grid(coordinates, cage, rng, tol=1e-5):
    """Grid functions at the solved and Dirichlet nodes: non-negative and at most one (discrete
    maximum principle), partition of unity, and affine reproduction of the raw solution."""
    grid = coordinates.grid
    labels = grid.node_labels.ravel()
    nodes = np.flatnonzero((labels == UNKNOWN) | (labels == FIXED))
    G = grid.values[nodes].toarray()
    assert G.min() > -SIGN_TOLERANCE, G.min()
    assert G.max() < 1 + SIGN_TOLERANCE
    assert np.abs(G.sum(axis=1) - 1).max() < 1e-5
    A, t = random_affine(rng)
    posed = cage.vertices @ A.T + t
    size = np.linalg.norm(posed.max(axis=0) - posed.min(axis=0))
    positions = grid.grid.node_positions(nodes)
    error = np.abs(G @ posed - (positions @ A.T + t)).max() / size
    assert error < tol, error
    return error


def check_corrected(coords, points, cage, rng):
    """Thresholded and corrected weights: non-negative, exact partition of unity, point reproduction."""
    W = coords.weights
    assert W.data.min() >= 0
    assert np.abs(np.asarray(W.sum(axis=1)).ravel() - 1).max() < 1e-6
    check_affine(coords, points, cage, rng, tol=1e-6)
    assert coords.parameters["reproduction_deviation"] < 1e-7
    stages = coords.parameters["stage_seconds"]
    assert set(stages) == {"classify", "boundary", "solve", "weights"} and min(stages.values()) >= 0


# --- invariants --------------------------------------------------------------------------------

@pytest.mark.parametrize("resolution", [32, pytest.param(64, marks=pytest.mark.slow)])
def test_icosphere_invariants_and_affine_reproduction(resolution):
    rng = np.random.default_rng(0)
    cage = ico_cage(1)
    points = uniform_ball(1500, 1.05, seed=2)
    raw = sd.harmonic_coordinates(points, cage, resolution=resolution, threshold=0, keep_grid=True, **QUIET)
    W = raw.weights
    assert sparse.issparse(W) and W.shape == (len(points), cage.n_vertices)
    assert np.abs(np.asarray(W.sum(axis=1)).ravel() - 1).max() < 1e-5
    assert W.min() > -SIGN_TOLERANCE
    check_grid(raw, cage, rng)                     # the raw grid solution itself
    inner = inner_cell_rows(raw.grid, points)
    assert inner.mean() > 0.8
    check_affine(raw, points, cage, rng, rows=inner)
    # thresholded weights: sparse, non-negative, exact partition of unity and point reproduction
    coords = sd.harmonic_coordinates(points, cage, resolution=resolution, **QUIET)
    check_corrected(coords, points, cage, rng)
    p = coords.parameters
    assert p["resolution"] == resolution and p["iterations"] > 0 and p["residual"] <= 1e-5
    assert max(p["batch_iterations"]) <= 20 and p["repaired_edges"] == 0
    assert np.all(coords.inside)


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(REAL_CAGES))
def test_real_cages_signs_and_affine_reproduction(name):
    rng = np.random.default_rng(1)
    cage = load_real(name)
    points = inside_points(cage, 400, rng, candidates=30 * 400)
    raw = sd.harmonic_coordinates(points, cage, resolution=32, threshold=0, keep_grid=True, **QUIET)
    assert np.abs(np.asarray(raw.weights.sum(axis=1)).ravel() - 1).max() < 1e-5
    assert raw.weights.min() > -SIGN_TOLERANCE
    check_grid(raw, cage, rng)
    inner = inner_cell_rows(raw.grid, points)
    if inner.any():
        check_affine(raw, points, cage, rng, rows=inner)
    coords = sd.harmonic_coordinates(points, cage, resolution=32, **QUIET)
    check_corrected(coords, points, cage, rng)


def test_real_cage_64():
    rng = np.random.default_rng(2)
    cage = load_real("bar")
    points = inside_points(cage, 500, rng, candidates=30 * 500)
    raw = sd.harmonic_coordinates(points, cage, resolution=64, threshold=0, keep_grid=True, **QUIET)
    assert raw.weights.min() > -SIGN_TOLERANCE
    check_grid(raw, cage, rng)
    check_affine(raw, points, cage, rng, rows=inner_cell_rows(raw.grid, points))


def test_symmetric_cage_gives_symmetric_weights():
    cage = ico_cage(1)
    mirrored = cage.vertices * [-1, 1, 1]
    order = np.array([np.argmin(np.linalg.norm(cage.vertices - m, axis=1)) for m in mirrored])
    assert np.allclose(cage.vertices[order], mirrored)
    points = uniform_ball(300, 1.0, seed=5)
    both = np.vstack([points, points * [-1, 1, 1]])
    W = sd.harmonic_coordinates(both, cage, resolution=24, threshold=0, **QUIET).weights.toarray()
    # w_{sigma(i)}(sigma(x)) = w_i(x)
    np.testing.assert_allclose(W[300:][:, order], W[:300], atol=2e-6)


# --- the solve -----------------------------------------------------------------------------------

def _small_system(resolution=12, subdivisions=1):
    cage = ico_cage(subdivisions)
    grid = Grid.around(cage, resolution)
    scheme = boundary_scheme(grid, cage, classify_cells(grid, cage))
    return cage, grid, scheme


def test_scheme_is_exact_on_linear_functions_and_an_m_matrix():
    """The direct solve of the symmetric Shortley-Weller system reproduces the node positions to
    rounding (linear precision of the scheme itself), its operator is a symmetric M-matrix and the
    solutions lie in [0, 1]."""
    cage, grid, scheme = _small_system(16, subdivisions=2)
    unknown = scheme.labels == UNKNOWN
    A, index = laplace_system(unknown, scheme.diag, scheme.links)
    assert abs(A - A.T).max() == 0
    off = A - sparse.diags(A.diagonal())
    assert off.max() <= 0 and np.all(A.diagonal() >= -np.asarray(off.sum(axis=1)).ravel() - 1e-12)
    X = spsolve(A.tocsc(), scheme.rhs[index].toarray())
    np.testing.assert_allclose(X @ cage.vertices, grid.node_positions(index), atol=1e-12 * cage.scale)
    np.testing.assert_allclose(X.sum(axis=1), 1, atol=1e-12)
    assert X.min() > -1e-13 and X.max() < 1 + 1e-13
    # Dirichlet nodes: on the cage to THETA_MIN cells, values are hat functions (3 per row at most)
    fixed = scheme.fixed_nodes
    K = scheme.known[fixed]
    assert K.min() >= 0 and np.all(np.diff(K.indptr) <= 3)
    np.testing.assert_allclose(K @ cage.vertices, grid.node_positions(fixed), atol=THETA_MIN * grid.spacing)
    assert scheme.repaired == 0


@pytest.mark.parametrize("device, dtype, tol", [(None, "float32", 1e-5), (None, "float64", 1e-9),
                                                ("numpy", "float64", 1e-9)])
def test_solve_matches_direct_sparse_solve(device, dtype, tol):
    cage, grid, scheme = _small_system()
    unknown = scheme.labels == UNKNOWN
    A, index = laplace_system(unknown, scheme.diag, scheme.links)
    B = scheme.rhs[index].toarray()
    direct = spsolve(A.tocsc(), B)
    engine = resolve_device(device)
    if engine != "numpy" and dtype == "float64" and not engine.has_float64:
        pytest.skip("device without float64")
    solver = LaplaceSolver(unknown, scheme.diag, scheme.links, engine, dtype,
                           tolerance=1e-7 if dtype == "float32" else 1e-11)
    lanes = solver.lanes
    solved, iterations, residual = solver.solve(scheme.rhs[:, :lanes])
    assert iterations < 40 and residual.max() < (1e-5 if dtype == "float32" else 1e-10)
    np.testing.assert_allclose(solved[index], direct[:, :lanes], atol=tol)
    assert np.all(solved[~unknown.ravel()] == 0)


@pytest.mark.parametrize("device", [None, "numpy"])
def test_rediscretised_coarse_levels_solve_alike_in_fewer_iterations(device):
    """The multigrid's coarse levels with the boundary scheme rediscretised there (what the bind
    uses): symmetric coarse operators, the direct solution, and no more iterations than with the
    plain Laplacian on the coarse levels."""
    from spacedeform.coordinates.harmonic.coordinates import _coarse_operators
    from spacedeform.coordinates.harmonic.laplace import coarse_operators, multigrid_masks

    cage, grid, scheme = _small_system(32, subdivisions=2)
    unknown = scheme.labels == UNKNOWN
    engine = resolve_device(device)
    if engine != "numpy" and not engine.has_float64:
        pytest.skip("device without float64")
    A, index = laplace_system(unknown, scheme.diag, scheme.links)
    direct = spsolve(A.tocsc(), scheme.rhs[index].toarray()[:, :8])
    coarse = _coarse_operators(grid, cage, unknown)
    masks = multigrid_masks(unknown)
    assert len(coarse) == len(masks) - 1 >= 2
    for mask, (diag, links) in zip(masks[1:], coarse_operators(masks, coarse)):
        Ac, _ = laplace_system(mask, diag, links)
        assert abs(Ac - Ac.T).max() == 0 and Ac.diagonal().min() > 0
    solved = {}
    for name, levels in (("plain", None), ("rediscretised", coarse)):
        solver = LaplaceSolver(unknown, scheme.diag, scheme.links, engine, "float64", tolerance=1e-11,
                               coarse=levels)
        values, iterations, residual = solver.solve(scheme.rhs[:, :8])
        np.testing.assert_allclose(values[index][:, :8], direct, atol=1e-9)
        solved[name] = iterations
    assert solved["rediscretised"] <= solved["plain"]


@pytest.mark.parametrize("device, dtype", [(None, "float32"), (None, "float64"), ("numpy", "float64")])
def test_a_narrowed_solver_solves_alike(device, dtype):
    """LaplaceSolver.narrowed (a last batch of a few cage vertices in fewer lanes) gives the wide
    solver's values bit for bit, lane by lane: the lanes never mix."""
    cage, grid, scheme = _small_system()
    engine = resolve_device(device)
    if engine != "numpy" and dtype == "float64" and not engine.has_float64:
        pytest.skip("device without float64")
    wide = LaplaceSolver(scheme.labels == UNKNOWN, scheme.diag, scheme.links, engine, dtype)
    narrow = wide.narrowed(3)
    assert narrow.lanes == 4 and wide.narrowed(wide.lanes - 1) is wide
    (a, its_a, res_a), (b, its_b, res_b) = wide.solve(scheme.rhs[:, :3]), narrow.solve(scheme.rhs[:, :3])
    assert its_a == its_b and np.array_equal(res_a[:3], res_b[:3]) and np.abs(a).max() > 0
    np.testing.assert_array_equal(a[:, :3], b[:, :3])


def test_numpy_twin_matches_opencl():
    cage = ico_cage(1)
    points = uniform_ball(200, 1.0, seed=3)
    a = sd.harmonic_coordinates(points, cage, resolution=16, threshold=0, device="numpy", **QUIET)
    b = sd.harmonic_coordinates(points, cage, resolution=16, threshold=0, dtype="float32", **QUIET)
    np.testing.assert_allclose(a.weights.toarray(), b.weights.toarray(), atol=1e-5)


def test_agrees_with_finite_elements_on_a_tetrahedral_mesh():
    """Linear FEM (libigl's harmonic) on a Delaunay tetrahedralisation of the (convex) cage's
    interior: its boundary faces are the cage's triangles, so both solve the same problem."""
    igl = pytest.importorskip("igl")
    from scipy.spatial import Delaunay

    cage = ico_cage(1)
    interior = uniform_ball(2500, 1.3 * 0.93, seed=7)
    vertices = np.vstack([cage.vertices, interior])
    tets = Delaunay(vertices).simplices.astype(np.int64)
    boundary = np.arange(cage.n_vertices, dtype=np.int64)
    fem = igl.harmonic(vertices, tets, boundary, np.eye(cage.n_vertices), 1)
    queries = interior[np.linalg.norm(interior, axis=1) < 1.0][:300]
    rows = cage.n_vertices + np.flatnonzero(np.linalg.norm(interior, axis=1) < 1.0)[:300]
    grid = sd.harmonic_coordinates(queries, cage, resolution=32, threshold=0, **QUIET).weights.toarray()
    difference = np.abs(grid - fem[rows])
    # both discretisation errors are O(h^2) here (grid h = 0.08, tet edges about 0.15)
    assert difference.max() < 0.06, difference.max()
    assert difference.mean() < 2e-3, difference.mean()


# --- cell classification ---------------------------------------------------------------------

def test_face_on_grid_plane():
    cage = box_cage([0, 0, 0], [2.0, 1.0, 1.0])
    grid = Grid.around(cage, 16)
    q = grid.index_coordinates(cage.vertices)
    assert np.allclose(q, np.round(q))                       # every face lies on a grid plane
    cells = classify_cells(grid, cage)
    nodes = node_labels(grid, cage, cells)
    lo, hi = np.round(q.min(axis=0)).astype(int), np.round(q.max(axis=0)).astype(int)
    # the interior is exactly the cells strictly inside, minus the layer touching the faces
    expected = np.zeros(cells.shape, dtype=bool)
    expected[lo[2] + 1:hi[2] - 1, lo[1] + 1:hi[1] - 1, lo[0] + 1:hi[0] - 1] = True
    np.testing.assert_array_equal(cells == INTERIOR, expected)
    # nodes on the faces are fixed, cells on both sides of each face are boundary
    assert np.all(nodes[lo[2], lo[1]:hi[1] + 1, lo[0]:hi[0] + 1] == FIXED)
    assert cells[lo[2] - 1, lo[1] + 2, lo[0] + 2] == BOUNDARY and cells[lo[2], lo[1] + 2, lo[0] + 2] == BOUNDARY
    points = np.array([[1.0, 0.5, 0.5], [0.0, 0.5, 0.5], [1.0, 0.5, 1.0], [1.0, 0.5, 1.0 + 1e-3]])
    coords = sd.harmonic_coordinates(points, cage, resolution=16, outside="fixed", **QUIET)
    np.testing.assert_array_equal(coords.inside, [True, True, True, False])
    rng = np.random.default_rng(3)
    inner = inside_points(cage, 300, rng, candidates=30 * 300)
    check_affine(sd.harmonic_coordinates(inner, cage, resolution=16, **QUIET), inner, cage, rng)


def test_thin_part_does_not_leak():
    # a slab a third of a cell thick, off the grid planes
    cage = box_cage([0, 0, 0.37], [2.0, 2.0, 0.37 + 2.0 / 16 / 3])
    grid = Grid.around(cage, 16)
    cells = classify_cells(grid, cage)
    assert not np.any(cells == INTERIOR)
    # every grid-border cell is exterior, and the exterior surrounds the slab on both sides
    assert np.all(cells[0] == EXTERIOR) and np.all(cells[-1] == EXTERIOR)
    points = np.array([[1.0, 1.0, 0.37 + 1.0 / 48], [0.5, 1.5, 0.375]])
    coords = sd.harmonic_coordinates(points, cage, resolution=16, **QUIET)
    assert np.all(coords.inside)
    assert np.all(np.isfinite(coords.weights.data))
    np.testing.assert_allclose(coords.deform(cage.vertices * 2), points * 2, atol=1e-6)


def test_narrow_gap_does_not_leak():
    h = 2.0 / 32
    cage = u_cage(gap=0.3 * h)
    grid = Grid.around(cage, 32)
    cells = classify_cells(grid, cage)
    scheme = boundary_scheme(grid, cage, cells)
    nodes = scheme.labels
    # no interior cell or unknown node in the gap between the arms (x in [1, 1 + gap], z > 0.4)
    k0 = grid.index_coordinates([[1.0, 0.3, 0.5]])[0]
    k1 = grid.index_coordinates([[1.0 + 0.3 * h, 0.3, 1.4]])[0]
    i0, i1 = int(np.floor(k0[0])), int(np.floor(k1[0]))
    z0, z1 = int(np.floor(k0[2])) + 1, int(np.floor(k1[2]))
    assert not np.any(cells[z0:z1, :, i0:i1 + 1] == INTERIOR)
    # no unknown node in the gap, and no grid edge across the gap couples two unknowns
    positions = grid.node_positions(np.arange(grid.n_nodes))
    in_gap = (positions[:, 0] > 1.0) & (positions[:, 0] < 1.0 + 0.3 * h) & (positions[:, 2] > 0.4 + h)
    assert not np.any(nodes.ravel()[in_gap] == UNKNOWN)
    left_arm = (positions[:, 0] <= 1.0) & (positions[:, 0] > 1.0 - h) & (positions[:, 2] > 0.4 + h)
    assert np.any(nodes.ravel()[left_arm] == UNKNOWN)
    assert not np.any(scheme.links[left_arm] & 2)           # bit 1: the +x neighbour
    # both arms still have interior cells (two arms, one interior component through the base)
    from scipy import ndimage
    assert ndimage.label(cells == INTERIOR)[1] == 1
    gap_point = np.array([[1.0 + 0.15 * h, 0.3, 1.0]])
    coords = sd.harmonic_coordinates(gap_point, cage, resolution=32, outside="fixed", **QUIET)
    assert not coords.inside[0]
    # arm points: coordinates reproduce affine motions
    rng = np.random.default_rng(4)
    inner = inside_points(cage, 300, rng, candidates=30 * 300)
    check_affine(sd.harmonic_coordinates(inner, cage, resolution=32, **QUIET), inner, cage, rng)


# --- outside policies -------------------------------------------------------------------------

def test_outside_policies():
    cage = ico_cage(1)
    points = np.vstack([uniform_ball(50, 1.0, seed=1), [[2.0, 0, 0], [0, 1.4, 0.1], [0, 0, 5.0]]])
    with pytest.raises(ValueError, match=r"3 of 53 points lie outside.*\[50, 51, 52\]"):
        sd.harmonic_coordinates(points, cage, resolution=16, **QUIET)
    rng = np.random.default_rng(5)
    A, t = random_affine(rng)
    posed = cage.vertices @ A.T + t
    fixed = sd.harmonic_coordinates(points, cage, resolution=16, outside="fixed", gradients=True, **QUIET)
    np.testing.assert_array_equal(fixed.inside, [True] * 50 + [False] * 3)
    moved = fixed.deform(posed)
    np.testing.assert_allclose(moved[50:], points[50:])
    np.testing.assert_allclose(moved[:50], points[:50] @ A.T + t, atol=1e-5)
    assert fixed.weights[50:].nnz == 0
    np.testing.assert_allclose(fixed.jacobians(posed)[50:], np.broadcast_to(np.eye(3), (3, 3, 3)))
    mvc = sd.harmonic_coordinates(points, cage, resolution=16, outside="mvc", gradients=True, **QUIET)
    reference = sd.mean_value_coordinates(points[50:], cage, **QUIET).weights
    np.testing.assert_allclose(mvc.weights[50:].toarray(), reference, atol=1e-6)
    np.testing.assert_allclose(mvc.deform(posed), points @ A.T + t, atol=1e-5)
    np.testing.assert_allclose(mvc.jacobians(posed), np.broadcast_to(A, (53, 3, 3)), atol=1e-3)
    with pytest.raises(ValueError, match="outside must be one of"):
        sd.harmonic_coordinates(points, cage, outside="clamp", **QUIET)


# --- gradients, kept grid, bindings ---------------------------------------------------------

def test_gradients_match_finite_differences_of_the_field():
    cage = ico_cage(1)
    points = uniform_ball(100, 1.0, seed=6)
    coords = sd.harmonic_coordinates(points, cage, resolution=16, threshold=0, gradients=True,
                                     keep_grid=True, **QUIET)
    grid = coords.grid
    step = 1e-4
    for axis in range(3):
        offset = np.zeros(3)
        offset[axis] = step
        plus = grid.coordinates(points + offset, threshold=0).weights.toarray()
        minus = grid.coordinates(points - offset, threshold=0).weights.toarray()
        np.testing.assert_allclose(coords.gradients[axis].toarray(), (plus - minus) / (2 * step), atol=1e-3)
    # Jacobians of an affine pose are its matrix, with thresholded weights and corrected gradients
    A, t = random_affine(np.random.default_rng(7))
    thresholded = sd.harmonic_coordinates(points, cage, resolution=16, gradients=True, **QUIET)
    np.testing.assert_allclose(thresholded.jacobians(cage.vertices @ A.T + t),
                               np.broadcast_to(A, (100, 3, 3)), atol=1e-5)


def test_kept_grid_lookup_equals_bind():
    cage = ico_cage(1)
    points = uniform_ball(200, 1.0, seed=8)
    coords = sd.harmonic_coordinates(points, cage, resolution=16, keep_grid=True, gradients=True, **QUIET)
    again = coords.grid.coordinates(points, gradients=True)
    assert np.all(again.inside)
    np.testing.assert_allclose(again.weights.toarray(), coords.weights.toarray(), atol=5e-5)
    far = coords.grid.coordinates(np.array([[0, 0, 9.0]]))
    assert not far.inside[0] and far.weights.nnz == 0


def test_bind_save_load(tmp_path):
    cage = ico_cage(1)
    points = uniform_ball(300, 1.0, seed=9)
    binding = sd.bind(points, cage, method="harmonic", resolution=16, progress=False)
    path = tmp_path / "h.binding.npz"
    binding.save(path)
    loaded = sd.Binding.load(path, geometry=points)
    assert loaded.method == "harmonic" and sparse.issparse(loaded.coordinates.weights)
    assert loaded.coordinates.parameters["resolution"] == 16
    posed = cage.vertices * 1.5
    np.testing.assert_allclose(loaded.apply(posed), binding.apply(posed))
    np.testing.assert_allclose(binding.apply(posed), points * 1.5, atol=1e-5)


def test_bad_arguments():
    cage = ico_cage(1)
    with pytest.raises(ValueError, match="resolution"):
        sd.harmonic_coordinates(np.zeros((1, 3)), cage, resolution=2, **QUIET)
    with pytest.raises(ValueError, match="tolerance"):
        sd.harmonic_coordinates(np.zeros((1, 3)), cage, tolerance=0, **QUIET)


def test_interpolation_partition():
    cage = ico_cage(1)
    grid = Grid.around(cage, 8)
    points = uniform_ball(50, 1.0, seed=1)
    T, dT = interpolation_matrices(grid, points, gradients=True)
    np.testing.assert_allclose(np.asarray(T.sum(axis=1)).ravel(), 1)
    for d in dT:
        np.testing.assert_allclose(np.asarray(d.sum(axis=1)).ravel(), 0, atol=1e-12)


def test_correction_kernel_matches_its_twin(engine):
    """kernels/correction.cl (one work-item per row) against the NumPy twin, on a harmonic bind's raw
    rows: the same corrected weights and the same reproduction errors, to the solver's tolerance."""
    import spacedeform.coordinates.harmonic.coordinates as harmonic

    if not engine.has_float64:
        pytest.skip("the correction kernel is float64: the twin runs on devices without it")
    cage = ico_cage(2)
    points = inside_points(cage, 2000, np.random.default_rng(5))
    captured = {}
    original = harmonic.positive_correction

    def capture(w, indices, vertices, points, indptr, engine=None):
        captured.update(w=w, indices=indices, vertices=vertices, points=points, indptr=indptr)
        return original(w, indices, vertices, points, indptr, engine)

    harmonic.positive_correction = capture
    try:
        sd.harmonic_coordinates(points, cage, resolution=16, progress=False, device=engine)
    finally:
        harmonic.positive_correction = original
    arguments = tuple(captured[name] for name in ("w", "indices", "vertices", "points", "indptr"))
    twin, twin_error = harmonic._positive_correction(*arguments)
    kernel, kernel_error = harmonic.positive_correction(*arguments, engine)
    np.testing.assert_allclose(kernel, twin, atol=1e-9)
    assert np.all(kernel >= 0)
    rows = np.repeat(np.arange(len(points)), np.diff(captured["indptr"]))
    np.testing.assert_allclose(np.bincount(rows, weights=kernel), 1.0, atol=1e-12)
    converged = twin_error <= harmonic.CORRECTION_TOLERANCE
    assert converged.any() and np.all(kernel_error[converged] <= 1e-11)
    assert kernel_error.max() <= 10 * twin_error.max() + 1e-12
