"""Geometry kinds: construction, moved() copies, normals re-estimation."""
import numpy as np
import pytest

from spacedeform.geometry import (GeometryError, PointCloud, PolygonSoup, TriangleMesh,
                                  check_finite, fan_triangulate, transported_normals,
                                  vertex_normals)


def rotation(axis, degrees):
    axis = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    a = np.radians(degrees)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * k @ k


def sphere(n, seed=0):
    rng = np.random.default_rng(seed)
    p = rng.normal(size=(n, 3))
    return p / np.linalg.norm(p, axis=1, keepdims=True)


def angles_deg(a, b):
    cos = np.sum(a * b, axis=1) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1)
    return np.degrees(np.arccos(np.clip(cos, -1, 1)))


def test_check_finite_reports_count_and_indices():
    pts = np.zeros((10, 3))
    pts[3, 1] = np.nan
    pts[7, 0] = np.inf
    with pytest.raises(GeometryError, match=r"2 of 10.*3, 7"):
        check_finite(pts, "points")
    assert check_finite(np.ones((2, 3))) is not None
    with pytest.raises(ValueError):  # GeometryError is a ValueError
        PointCloud(pts)


def test_bad_shapes_and_indices():
    with pytest.raises(GeometryError, match="points"):
        PointCloud(np.zeros((4, 2)))
    with pytest.raises(GeometryError, match="attributes"):
        PointCloud(np.zeros((4, 3)), attributes={"a": np.zeros(3)})
    with pytest.raises(GeometryError, match="outside"):
        TriangleMesh(np.zeros((3, 3)), [[0, 1, 3]])
    with pytest.raises(GeometryError, match="corners"):
        PolygonSoup(np.zeros((2, 3)))


def test_point_cloud_moved_copies_and_keeps_attributes():
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(100, 3))
    attrs = {"intensity": rng.integers(0, 1000, 100).astype(np.uint16),
             "rgb": rng.integers(0, 255, (100, 3)).astype(np.uint8)}
    cloud = PointCloud(pts, attributes=attrs, source={"format": "x", "list": [1]})
    before = pts.copy()
    new = pts + 1.0
    new_before = new.copy()
    moved = cloud.moved(new)
    assert np.array_equal(pts, before) and np.array_equal(new, new_before)
    assert np.array_equal(cloud.points, before)
    assert np.array_equal(moved.points, new)
    assert moved.points is not new
    for key, value in attrs.items():
        assert moved.attributes[key].dtype == value.dtype
        assert np.array_equal(moved.attributes[key], value)
        assert moved.attributes[key] is not cloud.attributes[key]
    assert moved.normals is None
    moved.source["list"].append(2)
    assert cloud.source["list"] == [1]
    with pytest.raises(GeometryError):
        cloud.moved(new[:10])


def test_point_cloud_moved_uses_given_normals():
    pts = sphere(200)
    cloud = PointCloud(pts, normals=pts)
    given = -pts
    moved = cloud.moved(pts * 2, normals=given)
    assert np.array_equal(moved.normals, given)
    assert np.array_equal(cloud.normals, pts)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_normals_follow_a_120_degree_rotation(sign):
    pts = sphere(10000, seed=2)
    normals = sign * pts  # outward, or consistently inward: orientation must be kept
    cloud = PointCloud(pts, normals=normals)
    rot = rotation([1.0, 2.0, -0.5], 120.0)
    moved = cloud.moved(pts @ rot.T + [3.0, -1.0, 2.0])
    expected = normals @ rot.T
    assert np.all(angles_deg(moved.normals, expected) < 3.0)
    assert np.allclose(np.linalg.norm(moved.normals, axis=1), 1.0)
    assert np.array_equal(cloud.normals, normals)


def test_normals_under_non_rigid_stretch():
    pts = sphere(20000, seed=3)
    cloud = PointCloud(pts, normals=pts)
    scale = np.array([1.5, 1.0, 0.8])
    rot = rotation([0, 0, 1], 120.0)
    new = (pts * scale) @ rot.T
    moved = cloud.moved(new)
    # analytic normal of the ellipsoid x^2/a^2 + ...: gradient (x/a^2, ...), then rotated
    expected = (pts / scale) @ rot.T
    assert np.percentile(angles_deg(moved.normals, expected), 99) < 5.0
    assert np.all(np.sum(moved.normals * expected, axis=1) > 0)


def test_transported_normals_small_and_chunked():
    pts = sphere(500, seed=4)
    rot = rotation([1, 0, 0], 120.0)
    a = transported_normals(pts, pts @ rot.T, pts, chunk_size=37)
    b = transported_normals(pts, pts @ rot.T, pts)
    assert np.allclose(a, b)
    tiny = transported_normals(pts[:2], pts[:2] @ rot.T, pts[:2])
    assert tiny.shape == (2, 3) and np.allclose(np.linalg.norm(tiny, axis=1), 1.0)


def test_fan_triangulation_of_mixed_polygons():
    faces = [np.array([0, 1, 2, 3]), np.array([1, 2, 4]), np.array([0, 1, 2, 3, 4])]
    tri, owner, split = fan_triangulate(faces)
    assert split == 2
    assert tri.tolist() == [[0, 1, 2], [0, 2, 3], [1, 2, 4], [0, 1, 2], [0, 2, 3], [0, 3, 4]]
    assert owner.tolist() == [0, 0, 1, 2, 2, 2]
    mesh = TriangleMesh(np.random.default_rng(0).normal(size=(5, 3)), faces=faces)
    assert mesh.triangulated == 2 and mesh.triangles.shape == (6, 3)
    assert isinstance(mesh.faces, list) and mesh.faces[0].tolist() == [0, 1, 2, 3]


def test_mesh_moved_recomputes_area_weighted_normals():
    # a unit cube, quads, outward
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0],
                  [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], dtype=float)
    quads = np.array([[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [2, 3, 7, 6],
                      [1, 2, 6, 5], [0, 4, 7, 3]])
    mesh = TriangleMesh(v, faces=quads, normals=v - 0.5,
                        vertex_attributes={"w": np.arange(8)},
                        face_attributes={"id": np.arange(6, dtype=np.int16)})
    assert mesh.triangulated == 6
    rot = rotation([1, 1, 1], 120.0)
    v_before = v.copy()
    moved = mesh.moved(v @ rot.T)
    assert np.array_equal(v, v_before) and np.array_equal(mesh.vertices, v_before)
    expected = vertex_normals(v, mesh.triangles) @ rot.T
    assert np.allclose(moved.normals, expected)
    assert np.all(np.sum(moved.normals * ((v - 0.5) @ rot.T), axis=1) > 0)
    assert np.array_equal(moved.faces, quads) and moved.triangulated == 6
    assert moved.face_attributes["id"].dtype == np.int16
    assert np.array_equal(moved.triangles, mesh.triangles)
    plain = TriangleMesh(v, faces=quads).moved(v * 2)
    assert plain.normals is None


def test_polygon_soup_points_and_moved():
    rng = np.random.default_rng(5)
    corners = rng.normal(size=(7, 3, 3))
    corners[1, 0] = corners[0, 2]  # duplicated corners are fine
    soup = PolygonSoup(corners, face_attributes={"a": np.arange(7, dtype=np.uint16)})
    assert soup.points.shape == (21, 3)
    assert np.array_equal(soup.points.reshape(-1, 3, 3), corners)
    before = corners.copy()
    moved = soup.moved(soup.points * 2)
    assert np.array_equal(corners, before)
    assert np.allclose(moved.corners, corners * 2)
    assert moved.face_attributes["a"].dtype == np.uint16
    n = moved.face_normals
    assert np.allclose(np.linalg.norm(n, axis=1), 1)
