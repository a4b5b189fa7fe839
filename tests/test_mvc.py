"""Mean value coordinates: the analytic invariants, kernels against the float64 twin, nasty points."""
import numpy as np
import pytest

from conftest import concave_cage, ico_cage, inside_points, random_affine, shared_data, shared_data_dir
from spacedeform import Cage, mean_value_coordinates
from spacedeform.datasets import icosphere, posed_cage, uniform_ball
from spacedeform.coordinates.mvc import MeanValueKernel, mean_value_weights_numpy, weight_storage
from spacedeform.mesh.queries import normalized_cage_frame

REAL_CAGES = {
    "horse": "cages-mvc-horse/Horse_2_Cage.obj",
    "bunny": "cages-tri-misc/bunny-cage-robust.obj",
    "hand": "cages-tri-misc/hand_bones_bounding-proxy.obj",
    "bar": "cages-gc-bar/bar_cage_3d.obj",
}
# float32 kernel against the float64 twin, after the float64 re-evaluation of the points the
# kernel flags (its rounding estimate above 1e-5 of the total weight). Measured max differences:
# 1e-6 in convex cages, up to 2.2e-5 in the concave real cages and next to their faces.
FLOAT32_ATOL = 5e-5


def twin(points, cage):
    local_points, local_vertices = normalized_cage_frame(cage, points)
    return mean_value_weights_numpy(local_points, local_vertices, cage.triangles)


def check_invariants(coordinates, points, cage, rng, atol):
    weights = coordinates.weights
    assert np.all(np.isfinite(weights))
    np.testing.assert_allclose(weights.sum(axis=1), 1.0, atol=atol)
    np.testing.assert_allclose(coordinates.deform(cage.vertices), points, atol=atol * cage.scale)
    matrix, shift = random_affine(rng)
    np.testing.assert_allclose(coordinates.deform(cage.vertices @ matrix.T + shift),
                               points @ matrix.T + shift, atol=10 * atol * cage.scale)


@pytest.mark.parametrize("device,dtype,atol", [("numpy", "float64", 1e-10), (None, "float64", 1e-10),
                                               (None, "float32", FLOAT32_ATOL)])
@pytest.mark.parametrize("cage_name", ["ico42", pytest.param("ico642", marks=pytest.mark.slow), "concave"])
def test_invariants_on_random_points(device, dtype, atol, cage_name):
    rng = np.random.default_rng(1)
    cage = {"ico42": lambda: ico_cage(1), "ico642": lambda: ico_cage(3), "concave": concave_cage}[cage_name]()
    points = inside_points(cage, 300, rng)
    outside = cage.centre + rng.normal(size=(100, 3)) * 3 * cage.scale
    points = np.vstack([points, outside])
    coordinates = mean_value_coordinates(points, cage, dtype=dtype, device=device, progress=False)
    assert coordinates.weights.shape == (len(points), len(cage.vertices))
    check_invariants(coordinates, points, cage, rng, atol)


@pytest.mark.parametrize("name", sorted(REAL_CAGES))
def test_invariants_on_real_cages(name):
    cage = Cage.load(shared_data(REAL_CAGES[name]))
    rng = np.random.default_rng(2)
    points = inside_points(cage, 200, rng)
    expected = twin(points, cage)
    for dtype, atol in (("float64", 1e-9), ("float32", FLOAT32_ATOL)):
        coordinates = mean_value_coordinates(points, cage, dtype=dtype, progress=False)
        np.testing.assert_allclose(coordinates.weights, expected, atol=atol)
        check_invariants(coordinates, points, cage, rng, atol)
    assert np.any(expected < -1e-6) or name == "bar", "concave real cages give some negative weights"


@pytest.mark.parametrize("shared,host_memory", [(True, True), (False, True), (False, False)])
@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_both_kernels_match_the_twin(shared, host_memory, dtype, cpu_engine):
    """The shared-corner kernel (CPUs), the plain one (any device), and the device-buffer path
    with its rectangular read-back (GPUs), all on the CPU device (where the shared one fits)."""
    cage = concave_cage()
    rng = np.random.default_rng(3)
    points = np.vstack([inside_points(cage, 250, rng), rng.normal(size=(50, 3)) * 4])
    local_points, local_vertices = normalized_cage_frame(cage, points)
    kernel = MeanValueKernel(cpu_engine, local_vertices, cage.triangles, dtype, shared=shared)
    assert kernel.shared == shared
    kernel.output.host_memory = host_memory
    storage = weight_storage(len(points) + 40, len(cage.vertices), dtype)
    kernel.evaluate(local_points[:200], storage, 0)
    kernel.evaluate(local_points[200:], storage, 208)
    storage = np.concatenate([storage[:, :200], storage[:, 208:308]], axis=1)
    atol = FLOAT32_ATOL if dtype == "float32" else 1e-10
    np.testing.assert_allclose(storage[:, :len(points)].T, twin(points, cage), atol=atol)


def test_a_large_cage_on_a_cpu_takes_half_the_lanes(cpu_engine):
    """On a CPU, a cage whose shared corners and edges outgrow HALF_LANES_BYTES at 16 float32 lanes
    (the 642-vertex icosphere) runs its weight kernel with 8; a small one (162), and the gradient
    kernel, keep 16. Each matches the twin, and the large cage's deformation reproduces affine maps."""
    from spacedeform.coordinates.mvc import HALF_LANES_BYTES

    rng = np.random.default_rng(8)
    for subdivisions, gradients, lanes in ((3, False, 8), (2, False, 16), (3, True, 16)):
        cage = ico_cage(subdivisions)
        points = np.vstack([inside_points(cage, 300, rng), rng.normal(size=(40, 3)) * 4])
        local_points, local_vertices = normalized_cage_frame(cage, points)
        kernel = MeanValueKernel(cpu_engine, local_vertices, cage.triangles, "float32", gradients=gradients)
        assert kernel.lanes == lanes and (kernel.shared or gradients)
        assert (sum(kernel.local_bytes) * 16 // lanes > HALF_LANES_BYTES) == (lanes == 8 or gradients)
        storage = weight_storage(len(points), len(cage.vertices), "float32", gradients=gradients)
        kernel.evaluate(local_points, storage, 0)
        weights = storage[0] if gradients else storage
        np.testing.assert_allclose(weights[:, :len(points)].T, twin(points, cage), atol=FLOAT32_ATOL)
    coordinates = mean_value_coordinates(points[:300], ico_cage(3), device=cpu_engine, progress=False)
    A, t = random_affine(rng)
    np.testing.assert_allclose(coordinates.deform(ico_cage(3).vertices @ A.T + t), points[:300] @ A.T + t,
                               atol=1e-4 * ico_cage(3).scale)


def test_twin_agrees_with_the_papers_formula():
    """The reformulated weights equal Ju et al.'s original per-triangle formula (seed slides)."""
    cage = concave_cage()
    rng = np.random.default_rng(4)
    points = np.vstack([inside_points(cage, 5, rng), [[3.0, -2.0, 1.0]]])
    for point, weights in zip(points, twin(points, cage)):
        np.testing.assert_allclose(weights, papers_formula(point, cage.vertices, cage.triangles), atol=1e-12)


def papers_formula(eta, vertices, triangles):
    d = np.linalg.norm(vertices - eta, axis=1)
    u = (vertices - eta) / d[:, None]
    w = np.zeros(len(vertices))
    for tri in triangles:
        l = np.array([np.linalg.norm(u[tri[(i + 1) % 3]] - u[tri[(i + 2) % 3]]) for i in range(3)])
        theta = 2 * np.arcsin(l / 2)
        h = theta.sum() / 2
        c = np.array([2 * np.sin(h) * np.sin(h - theta[i]) / (np.sin(theta[(i + 1) % 3]) * np.sin(theta[(i + 2) % 3]))
                      - 1 for i in range(3)])
        sign = np.sign(np.dot(np.cross(u[tri[0]], u[tri[1]]), u[tri[2]]))
        s = sign * np.sqrt(np.maximum(0, 1 - c * c))
        if np.any(np.abs(s) < 1e-8):
            continue
        for i in range(3):
            w[tri[i]] += (theta[i] - c[(i + 1) % 3] * theta[(i + 2) % 3] - c[(i + 2) % 3] * theta[(i + 1) % 3]) / (
                2 * d[tri[i]] * np.sin(theta[(i + 1) % 3]) * s[(i + 2) % 3])
    return w / w.sum()


@pytest.mark.parametrize("device,dtype", [("numpy", "float64"), (None, "float32"), (None, "float64")])
def test_points_on_faces_edges_and_vertices_interpolate(device, dtype):
    cage = ico_cage(1)
    rng = np.random.default_rng(5)
    faces = cage.triangles[rng.choice(len(cage.triangles), 20)]
    bary = rng.dirichlet([1, 1, 1], size=20)
    on_faces = np.einsum("fk,fkd->fd", bary, cage.vertices[faces])
    edge_t = rng.uniform(0.1, 0.9, size=20)
    on_edges = (edge_t[:, None] * cage.vertices[faces[:, 0]] + (1 - edge_t[:, None]) * cage.vertices[faces[:, 1]])
    on_vertices = cage.vertices[:10]
    points = np.vstack([on_faces, on_edges, on_vertices])
    weights = mean_value_coordinates(points, cage, dtype=dtype, device=device, progress=False).weights
    assert np.all(np.isfinite(weights))
    expected = np.zeros_like(weights)
    for row, (face, b) in enumerate(zip(faces, bary)):
        expected[row, face] = b
    for row, (face, t) in enumerate(zip(faces, edge_t)):
        expected[20 + row, face[0]], expected[20 + row, face[1]] = t, 1 - t
    expected[40 + np.arange(10), np.arange(10)] = 1.0
    np.testing.assert_allclose(weights, expected, atol=1e-7)


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_points_just_off_the_surface(dtype):
    """1e-2 to 1e-9 cage sizes off a face, inside and outside: finite, partition of unity, precise."""
    cage = ico_cage(1)
    normals = cage.face_normals()
    centroids = cage.vertices[cage.triangles].mean(axis=1)
    offsets = np.array([1e-2, 1e-4, 1e-6, 1e-9, -1e-9, -1e-6, -1e-4, -1e-2]) * cage.scale
    points = (centroids[:5, None, :] + offsets[None, :, None] * normals[:5, None, :]).reshape(-1, 3)
    coordinates = mean_value_coordinates(points, cage, dtype=dtype, progress=False)
    assert np.all(np.isfinite(coordinates.weights))
    np.testing.assert_allclose(coordinates.weights, twin(points, cage), atol=1e-5)
    np.testing.assert_allclose(coordinates.deform(cage.vertices), points, atol=1e-6 * cage.scale)


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_far_away_points(dtype):
    cage = concave_cage()
    rng = np.random.default_rng(6)
    directions = rng.normal(size=(30, 3))
    directions /= np.linalg.norm(directions, axis=1)[:, None]
    points = cage.centre + directions * np.array([10.0, 1e3, 1e6])[:, None, None].repeat(10, 1).reshape(-1, 1) * cage.scale
    coordinates = mean_value_coordinates(points, cage, dtype=dtype, progress=False)
    weights = coordinates.weights
    assert np.all(np.isfinite(weights))
    # the weights grow like the distance: their sum is one to the rounding of the sum
    rounding = 8 * np.finfo(dtype).eps * np.abs(weights).sum(axis=1)
    assert np.all(np.abs(weights.sum(axis=1, dtype=np.float64) - 1.0) <= np.maximum(rounding, 1e-9))
    matrix, shift = random_affine(rng)
    moved = coordinates.deform(cage.vertices @ matrix.T + shift)
    expected = points @ matrix.T + shift
    np.testing.assert_allclose(moved, expected, rtol=1e-6, atol=1e-6 * np.abs(expected).max())


def test_georeferenced_coordinates_keep_float32_precision():
    """A cage around LiDAR-like coordinates (6e5, 8e5) loses nothing in the float32 kernel."""
    offset = np.array([636_000.0, 848_900.0, 400.0])
    vertices, triangles = icosphere(2, 50.0)
    cage = Cage(vertices + offset, triangles)
    points = uniform_ball(500, 40.0, seed=7) + offset
    coordinates = mean_value_coordinates(points, cage, dtype="float32", progress=False)
    np.testing.assert_allclose(coordinates.deform(cage.vertices), points, rtol=0, atol=1e-4)
    shifted = coordinates.deform(cage.vertices + [0.25, -0.5, 1.0])
    np.testing.assert_allclose(shifted - points, np.broadcast_to([0.25, -0.5, 1.0], points.shape), atol=1e-4)


def test_posed_cage_and_input_arrays_are_not_modified():
    cage = concave_cage()
    points = uniform_ball(50, 0.2, seed=8)
    copy = points.copy()
    coordinates = mean_value_coordinates(points, cage, progress=False)
    posed = posed_cage(cage.vertices)
    posed_copy = posed.copy()
    moved = coordinates.deform(posed)
    assert np.array_equal(points, copy) and np.array_equal(posed, posed_copy)
    assert moved.shape == points.shape and np.all(np.isfinite(moved))


def test_bad_points_are_refused():
    cage = ico_cage(1)
    with pytest.raises(ValueError, match="indices 3"):
        mean_value_coordinates(np.array([[0, 0, 0]] * 3 + [[np.nan, 0, 0]], float), cage, progress=False)
    with pytest.raises(ValueError, match=r"shape \(n, 3\)"):
        mean_value_coordinates(np.zeros((4, 2)), cage, progress=False)
    with pytest.raises(ValueError, match="float32 or float64"):
        mean_value_coordinates(np.zeros((4, 3)), cage, dtype="float16", progress=False)
    coordinates = mean_value_coordinates(np.zeros((4, 3)), cage, progress=False)
    with pytest.raises(ValueError, match="43 vertices, the rest cage has 42"):
        coordinates.deform(np.zeros((43, 3)))


def test_many_chunks_equal_one(monkeypatch):
    """Chunking (forced small) gives the same weights as one chunk."""
    import spacedeform.backend.engine as engine

    cage = ico_cage(2)
    points = uniform_ball(1000, 1.0, seed=9)
    whole = mean_value_coordinates(points, cage, progress=False).weights.copy()
    monkeypatch.setattr(engine, "CHUNK_BYTES", 100 * (len(cage.vertices) + 4) * 4)
    chunked = mean_value_coordinates(points, cage, progress=False).weights
    np.testing.assert_array_equal(whole, chunked)


@pytest.mark.parametrize("device,dtype,atol", [("numpy", "float64", 1e-9), (None, "float64", 1e-9),
                                               (None, "float32", 1e-5)])
def test_points_in_the_plane_of_a_face_outside_it(device, dtype, atol):
    """Rounding must not turn a face coplanar with the point into a contribution of any size."""
    cage = concave_cage()
    rng = np.random.default_rng(20)
    faces = rng.choice(len(cage.triangles), 30)
    corners = cage.vertices[cage.triangles[faces]]
    centroid = corners.mean(axis=1)
    edge = corners[:, 1] - corners[:, 0]
    points = centroid + rng.uniform(2.0, 6.0, size=(30, 1)) * edge  # in the face's plane, beyond it
    coordinates = mean_value_coordinates(points, cage, dtype=dtype, device=device, progress=False)
    np.testing.assert_allclose(coordinates.deform(cage.vertices), points, atol=atol * cage.scale)
    np.testing.assert_allclose(coordinates.weights.sum(axis=1), 1.0, atol=atol)


@pytest.mark.parametrize("shared", [True, False])
@pytest.mark.parametrize("dtype,atol", [("float32", FLOAT32_ATOL), ("float64", 1e-10)])
def test_positions_kernel_matches_the_weights_and_the_twin(shared, dtype, atol, cpu_engine):
    """The positions kernels (no weights stored) against the twin's weights times the posed cage, on
    points inside and outside a concave cage, on its vertices, edges and faces (flagged, re-evaluated)."""
    from spacedeform.coordinates.mvc import MeanValueTwin

    cage = concave_cage()
    rng = np.random.default_rng(7)
    corners = cage.vertices[cage.triangles[:20]]
    on_cage = np.vstack([cage.vertices[:10], corners.mean(axis=1), 0.5 * (corners[:, 0] + corners[:, 1])])
    points = np.vstack([inside_points(cage, 300, rng), rng.normal(size=(60, 3)) * 4, on_cage])
    posed = posed_cage(cage.vertices, bend=40.0, twist=30.0)
    local_points, local_vertices = normalized_cage_frame(cage, points)
    offsets = posed - cage.centre
    kernel = MeanValueKernel(cpu_engine, local_vertices, cage.triangles, dtype, shared=shared)
    assert kernel.shared == shared
    expected = twin(points, cage) @ offsets
    np.testing.assert_allclose(kernel.positions(local_points, offsets), expected, atol=atol * cage.scale)
    host = MeanValueTwin(local_vertices, cage.triangles, gradients=False, scale=cage.scale)
    np.testing.assert_allclose(host.positions(local_points, offsets), expected, atol=1e-12 * cage.scale)


@pytest.mark.parametrize("device,dtype,atol", [("numpy", "float64", 1e-10), (None, "float64", 1e-10),
                                               (None, "float32", FLOAT32_ATOL)])
def test_positions_reproduce_the_rest_cage_and_affine_maps(device, dtype, atol, engine):
    """``mean_value_positions``: the rest pose gives the points back, an affine pose their affine image
    (linear precision), on random points in and around a concave cage and on a real one."""
    from spacedeform.coordinates.mvc import mean_value_positions

    rng = np.random.default_rng(8)
    device = engine if device is None else device
    real = [Cage.load(shared_data(REAL_CAGES["horse"]))] if shared_data_dir() is not None else []
    for cage in [concave_cage()] + real:
        points = np.vstack([inside_points(cage, 400, rng), cage.centre + rng.normal(size=(80, 3)) * 2 * cage.scale])
        moved = mean_value_positions(points, cage, cage.vertices, dtype=dtype, device=device, progress=False)
        np.testing.assert_allclose(moved, points, atol=atol * cage.scale)
        matrix, shift = random_affine(rng)
        moved = mean_value_positions(points, cage, cage.vertices @ matrix.T + shift, dtype=dtype, device=device,
                                     progress=False)
        np.testing.assert_allclose(moved, points @ matrix.T + shift, atol=10 * atol * cage.scale)
        posed = posed_cage(cage.vertices, bend=30.0, twist=20.0)
        expected = mean_value_coordinates(points, cage, device="numpy", progress=False).deform(posed)
        np.testing.assert_allclose(mean_value_positions(points, cage, posed, dtype=dtype, device=device,
                                                        progress=False), expected, atol=atol * cage.scale)
