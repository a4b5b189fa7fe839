"""Exact Jacobians: MVC gradients against finite differences; normals, vectors, distortion."""
import numpy as np
import pytest

import spacedeform as sd
from conftest import concave_cage, inside_points
from spacedeform.coordinates import GradientsMissing
from spacedeform.coordinates.mvc import MeanValueKernel, mean_value_weights_numpy, weight_storage
from spacedeform.datasets import icosphere, posed_cage
from spacedeform.mesh.queries import normalized_cage_frame


@pytest.fixture(scope="module")
def cage():
    return concave_cage()


def finite_difference_jacobians(points, cage, posed, step=1e-6):
    """Central differences of the float64 twin's deformation, one axis at a time."""
    def deformed(p):
        return sd.mean_value_coordinates(p, cage, device="numpy", progress=False).deform(posed)
    h = step * cage.scale
    return np.stack([(deformed(points + h * e) - deformed(points - h * e)) / (2 * h) for e in np.eye(3)], axis=2)


@pytest.mark.parametrize("device,dtype,tolerance", [("numpy", "float64", 1e-6), (None, "float64", 1e-6),
                                                    (None, "float32", 5e-4)])
def test_mvc_jacobians_match_finite_differences(cage, device, dtype, tolerance):
    rng = np.random.default_rng(11)
    points = np.vstack([inside_points(cage, 40, rng), cage.centre + rng.normal(size=(10, 3)) * 2 * cage.scale])
    posed = posed_cage(cage.vertices)
    coordinates = sd.mean_value_coordinates(points, cage, dtype=dtype, device=device, gradients=True,
                                            progress=False)
    expected = finite_difference_jacobians(points, cage, posed)
    np.testing.assert_allclose(coordinates.jacobians(posed), expected, atol=tolerance * np.abs(expected).max())


def test_weight_gradients_of_the_twin_match_finite_differences(cage):
    rng = np.random.default_rng(12)
    local_points, local_vertices = normalized_cage_frame(cage, inside_points(cage, 30, rng))
    _, gradients = mean_value_weights_numpy(local_points, local_vertices, cage.triangles, gradients=True)
    h = 1e-6
    for axis, e in enumerate(np.eye(3)):
        fd = (mean_value_weights_numpy(local_points + h * e, local_vertices, cage.triangles)
              - mean_value_weights_numpy(local_points - h * e, local_vertices, cage.triangles)) / (2 * h)
        np.testing.assert_allclose(gradients[axis], fd, atol=1e-7)


def test_affine_cage_motion_has_the_affine_jacobian(cage):
    rng = np.random.default_rng(13)
    matrix = rng.normal(size=(3, 3)) + 2 * np.eye(3)
    points = np.vstack([inside_points(cage, 50, rng), cage.centre + rng.normal(size=(20, 3)) * 3 * cage.scale])
    for dtype, atol in (("float64", 1e-9), ("float32", 1e-3)):
        coordinates = sd.mean_value_coordinates(points, cage, dtype=dtype, gradients=True, progress=False)
        jacobians = coordinates.jacobians(cage.vertices @ matrix.T + [1.0, 2.0, 3.0])
        np.testing.assert_allclose(jacobians, np.broadcast_to(matrix, jacobians.shape), atol=atol * np.abs(matrix).max())


def test_gradients_finite_on_the_cage():
    cage = sd.Cage(*icosphere(1, 1.3))
    on_cage = np.vstack([cage.vertices[:3], cage.vertices[cage.triangles[:3]].mean(axis=1)])
    for device in ("numpy", None):
        coordinates = sd.mean_value_coordinates(on_cage, cage, device=device, dtype="float64", gradients=True,
                                                progress=False)
        jacobians = coordinates.jacobians(cage.vertices * 2.0)
        assert np.all(np.isfinite(jacobians))
        np.testing.assert_allclose(jacobians, np.broadcast_to(2 * np.eye(3), jacobians.shape), atol=1e-5)


def test_sphere_normals_follow_an_affine_cage_exactly():
    """A unit-sphere cloud with its normals, deformed by a stretched and sheared cage: normals are
    those of the ellipsoid, A^-T n (normalised)."""
    rng = np.random.default_rng(14)
    normals = rng.normal(size=(2000, 3))
    normals /= np.linalg.norm(normals, axis=1)[:, None]
    cloud = sd.PointCloud(normals * 0.8, normals=normals)
    cage = sd.Cage(*icosphere(2, 1.3))
    matrix = np.array([[2.0, 0.3, 0.0], [0.0, 1.0, 0.5], [0.1, 0.0, 0.6]])
    moved = sd.deform(cloud, cage, cage.vertices @ matrix.T, progress=False)
    analytic = normals @ np.linalg.inv(matrix)
    analytic /= np.linalg.norm(analytic, axis=1)[:, None]
    angle = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", moved.normals, analytic), -1, 1)))
    assert angle.max() < 0.05


def test_vectors_rotate_and_distortion_measures():
    cage = sd.Cage(*icosphere(1, 1.3))
    rng = np.random.default_rng(15)
    points = rng.uniform(-0.5, 0.5, size=(200, 3))
    velocity = rng.normal(size=(200, 3))
    cloud = sd.PointCloud(points, attributes={"velocity": velocity, "intensity": np.arange(200, dtype=np.uint16)})
    angle = np.radians(70)
    rotation = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    moved = sd.deform(cloud, cage, 1.5 * cage.vertices @ rotation.T, vectors=["velocity"], distortion=True,
                      progress=False)
    np.testing.assert_allclose(moved.attributes["velocity"], 1.5 * velocity @ rotation.T, atol=1e-3)
    np.testing.assert_allclose(moved.attributes["jacobian_det"], 1.5 ** 3, rtol=1e-3)
    np.testing.assert_allclose(moved.attributes["distortion"], 1.0, atol=1e-3)
    assert np.array_equal(moved.attributes["intensity"], cloud.attributes["intensity"])
    stretched = sd.deform(cloud, cage, cage.vertices * [3.0, 1.0, 1.0], distortion=True, progress=False)
    np.testing.assert_allclose(stretched.attributes["distortion"], 3.0, rtol=1e-3)


def test_binding_without_gradients_says_how_to_get_them(tmp_path, cage):
    points = inside_points(cage, 20, np.random.default_rng(16))
    binding = sd.bind(points, cage)
    with pytest.raises(GradientsMissing, match="gradients=True"):
        binding.coordinates.jacobians(cage.vertices)
    cloud = sd.PointCloud(points, attributes={"velocity": np.ones((20, 3))})
    with pytest.raises(GradientsMissing, match="--gradients"):
        sd.bind(cloud, cage).apply(cage.vertices, vectors=["velocity"])
    with pytest.raises(ValueError, match="no vector attribute 'speed'"):
        sd.deform(cloud, cage, cage.vertices, vectors=["speed"])


def test_binding_file_keeps_gradients(tmp_path, cage):
    points = inside_points(cage, 20, np.random.default_rng(17))
    binding = sd.bind(points, cage, gradients=True)
    binding.save(tmp_path / "g.npz")
    loaded = sd.Binding.load(tmp_path / "g.npz", geometry=points)
    posed = posed_cage(cage.vertices)
    for stored, original in zip(loaded.coordinates.gradients, binding.coordinates.gradients):
        assert np.array_equal(stored, original)
    np.testing.assert_allclose(loaded.coordinates.jacobians(posed), binding.coordinates.jacobians(posed), atol=1e-5)


def test_cli_distortion_attribute(tmp_path, cage):
    rng = np.random.default_rng(18)
    points = inside_points(cage, 300, rng)
    sd.write(tmp_path / "in.ply", sd.PointCloud(points))
    sd.write(tmp_path / "rest.obj", sd.TriangleMesh(cage.vertices, cage.triangles))
    sd.write(tmp_path / "posed.obj", sd.TriangleMesh(posed_cage(cage.vertices), cage.triangles))
    from spacedeform.cli import main
    assert main(["deform", "--quiet", "--distortion", "--cage", str(tmp_path / "rest.obj"), "--posed",
                 str(tmp_path / "posed.obj"), str(tmp_path / "in.ply"), str(tmp_path / "out.ply")]) == 0
    out = sd.read(tmp_path / "out.ply")
    assert out.attributes["distortion"].shape == (300,) and np.all(out.attributes["distortion"] >= 1.0 - 1e-6)
    assert np.all(np.isfinite(out.attributes["jacobian_det"]))


@pytest.mark.parametrize("shared,host_memory,local_sums", [(True, True, True), (True, False, True),
                                                           (False, True, True), (False, False, True),
                                                           (True, True, False), (False, False, False)])
def test_gradient_kernel_storage_paths(cage, shared, host_memory, local_sums, cpu_engine):
    """The gradient kernels, shared-corner (CPUs) and plain (any device), writing into host memory
    (CPUs) or into a device buffer read back (GPUs), their sums in local memory (CPUs) or in the
    output (GPUs), all on the CPU device (where the shared one fits)."""
    points = inside_points(cage, 50, np.random.default_rng(19))
    local_points, local_vertices = normalized_cage_frame(cage, points)
    kernel = MeanValueKernel(cpu_engine, local_vertices, cage.triangles, "float64", gradients=True,
                             shared=shared, local_sums=local_sums)
    assert kernel.shared == shared
    kernel.output.host_memory = host_memory
    storage = weight_storage(len(points) + 16, len(cage.vertices), "float64", gradients=True)
    kernel.evaluate(local_points, storage, 16)
    weights, gradients = mean_value_weights_numpy(local_points, local_vertices, cage.triangles, gradients=True)
    np.testing.assert_allclose(storage[0, :, 16:16 + len(points)].T, weights, atol=1e-12)
    np.testing.assert_allclose(storage[1:, :, 16:16 + len(points)].transpose(0, 2, 1), gradients, atol=1e-9)


def test_point_vectors_per_work_item_do_not_change_the_gradients(cage, cpu_engine):
    """The shared gradient kernel evaluates several vectors of points per work-item (their sums in
    local memory) and stores their rows side by side: with a short last work-item, every count
    gives the bits of one vector per work-item (on the CPU device, where the shared kernel runs)."""
    points = inside_points(cage, 16 * 7 + 5, np.random.default_rng(29))
    local_points, local_vertices = normalized_cage_frame(cage, points)
    results = []
    for vectors in (1, 2, 3):
        kernel = MeanValueKernel(cpu_engine, local_vertices, cage.triangles, "float32", gradients=True,
                                 scale=cage.scale, point_vectors=vectors)
        assert kernel.shared and kernel.point_vectors == vectors
        storage = weight_storage(len(points), len(cage.vertices), "float32", gradients=True)
        kernel.evaluate(local_points, storage, 0)
        results.append(storage[..., :len(points)])
    for result in results[1:]:
        np.testing.assert_array_equal(result, results[0])
