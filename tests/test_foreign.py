"""Open3D and pymeshlab objects in and out (spacedeform.geometry.foreign): sd.deform, sd.bind,
Binding.apply and sd.Cage take them and give the same type back, with colours, normals (transformed as
for spacedeform's own kinds) and the rest of their data kept; unsupported types are refused by name."""
import numpy as np
import pytest

import spacedeform as sd
from spacedeform.datasets import scan_cage, synthetic_scan

o3d = pytest.importorskip("open3d")


@pytest.fixture(scope="module")
def scene():
    cage = sd.Cage(*scan_cage())
    scan = synthetic_scan(2000, seed=11)
    posed = cage.vertices * [1.2, 1.0, 0.9] + [0.1, 0.0, 0.0]
    expected = sd.deform(scan.points, cage, posed, dtype="float64", progress=False)
    return cage, scan, posed, expected


def _cage_mesh(cage, vertices=None):
    mesh = o3d.geometry.TriangleMesh()
    mesh.vertices = o3d.utility.Vector3dVector(np.array(cage.vertices if vertices is None else vertices))
    mesh.triangles = o3d.utility.Vector3iVector(cage.triangles.astype(np.int32))
    return mesh


def test_open3d_point_cloud(scene):
    cage, scan, posed, expected = scene
    cloud = o3d.geometry.PointCloud()
    cloud.points = o3d.utility.Vector3dVector(scan.points)
    cloud.colors = o3d.utility.Vector3dVector(np.random.default_rng(1).uniform(size=(len(scan.points), 3)))
    cloud.normals = o3d.utility.Vector3dVector(np.tile([0.0, 0.0, 1.0], (len(scan.points), 1)))
    # the cage and the pose as Open3D meshes too
    moved = sd.deform(cloud, _cage_mesh(cage), _cage_mesh(cage, posed), dtype="float64", progress=False,
                      method="green", gradients=True)
    assert isinstance(moved, o3d.geometry.PointCloud)
    green = sd.deform(sd.PointCloud(scan.points, normals=np.asarray(cloud.normals)), cage, posed, dtype="float64",
                      progress=False, method="green", gradients=True)
    np.testing.assert_allclose(np.asarray(moved.points), green.points, atol=1e-12)
    np.testing.assert_allclose(np.asarray(moved.normals), green.normals, atol=1e-12)
    np.testing.assert_array_equal(np.asarray(moved.colors), np.asarray(cloud.colors))
    binding = sd.bind(cloud, cage, dtype="float64", progress=False)
    applied = binding.apply(posed)
    assert isinstance(applied, o3d.geometry.PointCloud)
    np.testing.assert_allclose(np.asarray(applied.points), expected, atol=1e-12)


def test_open3d_triangle_mesh_and_cage(scene):
    cage, _, posed, _ = scene
    sphere = o3d.geometry.TriangleMesh.create_sphere(radius=0.3, resolution=10)
    sphere.compute_vertex_normals()
    sphere.compute_triangle_normals()
    sphere.vertex_colors = o3d.utility.Vector3dVector(np.full((len(sphere.vertices), 3), 0.25))
    sphere.translate(cage.centre)
    moved = sd.deform(sphere, cage, posed, dtype="float64", progress=False)
    assert isinstance(moved, o3d.geometry.TriangleMesh)
    np.testing.assert_array_equal(np.asarray(moved.triangles), np.asarray(sphere.triangles))
    np.testing.assert_array_equal(np.asarray(moved.vertex_colors), np.asarray(sphere.vertex_colors))
    reference = sd.deform(np.asarray(sphere.vertices), cage, posed, dtype="float64", progress=False)
    np.testing.assert_allclose(np.asarray(moved.vertices), reference, atol=1e-12)
    assert moved.has_triangle_normals() and not np.allclose(np.asarray(moved.vertex_normals),
                                                            np.asarray(sphere.vertex_normals))
    np.testing.assert_array_equal(sd.Cage(_cage_mesh(cage)).triangles, cage.triangles)


def test_open3d_tensor_point_cloud_keeps_every_attribute(scene):
    cage, scan, posed, expected = scene
    cloud = o3d.t.geometry.PointCloud(o3d.core.Tensor(scan.points.astype(np.float32)))
    cloud.point.intensity = o3d.core.Tensor(np.arange(len(scan.points), dtype=np.float32)[:, None])
    cloud.point.normals = o3d.core.Tensor(np.tile(np.float32([0.0, 1.0, 0.0]), (len(scan.points), 1)))
    moved = sd.deform(cloud, cage, posed, progress=False)
    assert isinstance(moved, o3d.t.geometry.PointCloud)
    assert moved.point.positions.dtype == o3d.core.float32
    np.testing.assert_allclose(moved.point.positions.numpy(), expected, atol=1e-4)
    np.testing.assert_array_equal(moved.point.intensity.numpy(), cloud.point.intensity.numpy())
    assert not np.allclose(moved.point.normals.numpy(), cloud.point.normals.numpy())


def test_pymeshlab_mesh_and_point_set(scene):
    pymeshlab = pytest.importorskip("pymeshlab")
    cage, scan, posed, expected = scene
    colours = np.random.default_rng(2).uniform(size=(len(scan.points), 4))
    points = pymeshlab.Mesh(vertex_matrix=scan.points, v_color_matrix=colours)
    moved = sd.deform(points, cage, posed, dtype="float64", progress=False)
    assert isinstance(moved, pymeshlab.Mesh) and moved.face_number() == 0
    np.testing.assert_allclose(moved.vertex_matrix(), expected, atol=1e-12)
    np.testing.assert_array_equal(moved.vertex_color_matrix(), points.vertex_color_matrix())   # 8-bit colours
    box = pymeshlab.Mesh(vertex_matrix=cage.vertices, face_matrix=cage.triangles.astype(np.int32))
    np.testing.assert_array_equal(sd.Cage(box).triangles, cage.triangles)
    mesh = pymeshlab.Mesh(vertex_matrix=scan.points[:3], face_matrix=np.array([[0, 1, 2]], dtype=np.int32),
                          f_scalar_array=np.array([7.0]))
    deformed = sd.bind(mesh, cage, dtype="float64", progress=False).apply(posed)
    assert isinstance(deformed, pymeshlab.Mesh)
    np.testing.assert_allclose(deformed.vertex_matrix(), expected[:3], atol=1e-12)
    np.testing.assert_array_equal(deformed.face_scalar_array(), [7.0])


def test_unsupported_objects_are_refused_by_name(scene):
    cage, _, posed, _ = scene
    with pytest.raises(TypeError, match=r"open3d\..*TriangleMesh is not supported: pass one of"):
        sd.deform(o3d.t.geometry.TriangleMesh(), cage, posed, progress=False)
    with pytest.raises(TypeError, match="a cage is built from vertices and triangles or a triangle mesh"):
        sd.Cage(o3d.geometry.PointCloud())
