"""Bind / apply / one-shot deform, the binding file and its refusals."""
import zipfile

import numpy as np
import pytest

import spacedeform as sd
from spacedeform.deformation.binding import FORMAT_VERSION
from spacedeform.datasets import icosphere, posed_cage, scan_cage, synthetic_scan


@pytest.fixture(scope="module")
def cage():
    return sd.Cage(*scan_cage())


@pytest.fixture(scope="module")
def scan():
    return synthetic_scan(4000, seed=3)


def test_bind_apply_equals_one_shot_deform(cage, scan):
    posed = posed_cage(cage.vertices)
    binding = sd.bind(scan, cage)
    bound = binding.apply(posed)
    fused = sd.deform(scan, cage, posed)
    assert isinstance(bound, sd.PointCloud) and isinstance(fused, sd.PointCloud)
    # float32 kernels: the fused path (with gradients, for the normals) rounds differently
    np.testing.assert_allclose(bound.points, fused.points, atol=1e-5)
    assert set(bound.attributes) == set(scan.attributes)
    for name, values in scan.attributes.items():
        assert np.array_equal(bound.attributes[name], values), name
    assert not np.allclose(bound.points, scan.points), "the pose moves the scan"


def test_deform_is_chunked_and_matches_full_coordinates(cage, monkeypatch):
    import spacedeform.backend.engine as engine

    """``deform`` through MVC's positions kernel (no weights), in chunks of 256 points: each point the same
    as in one chunk, and the deformation of the full coordinates to float32 rounding."""
    points = synthetic_scan(3000, seed=4).points
    posed = posed_cage(cage.vertices)
    expected = sd.mean_value_coordinates(points, cage, progress=False).deform(posed)
    whole = sd.deform(points, cage, posed, progress=False)
    monkeypatch.setattr(engine, "CHUNK_BYTES", 256 * 28)
    chunked = sd.deform(points, cage, posed, progress=False)
    assert np.array_equal(chunked, whole)
    np.testing.assert_allclose(chunked, expected, atol=1e-5 * cage.scale)


def test_normals_follow_the_deformation(cage):
    """Re-estimated normals of a deformed cloud stay consistent with its rotated surface."""
    scan = synthetic_scan(20000, seed=5)
    angle = np.radians(100)
    rotation = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    moved = sd.deform(scan, cage, cage.vertices @ rotation.T, progress=False)
    agreement = np.einsum("ij,ij->i", moved.normals, scan.normals @ rotation.T)
    assert np.median(agreement) > 0.95 and np.mean(agreement > 0) > 0.97


def test_mesh_normals_recomputed_from_deformed_faces():
    vertices, triangles = icosphere(2, 0.5)
    normals = vertices / np.linalg.norm(vertices, axis=1)[:, None]
    mesh = sd.TriangleMesh(vertices, triangles, normals=normals)
    cage = sd.Cage(*icosphere(1, 1.3))
    stretch = np.diag([2.0, 1.0, 1.0])
    moved = sd.deform(mesh, cage, cage.vertices @ stretch.T, progress=False)
    np.testing.assert_allclose(moved.vertices, vertices @ stretch.T, atol=1e-5)
    analytic = (vertices @ np.linalg.inv(stretch))  # normals of an ellipsoid x^2/4 + y^2 + z^2 = r^2
    analytic /= np.linalg.norm(analytic, axis=1)[:, None]
    assert np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", moved.normals, analytic), -1, 1))).max() < 8


def test_polygon_soup_deforms_every_corner():
    corners = np.random.default_rng(6).uniform(-0.5, 0.5, size=(50, 3, 3))
    soup = sd.PolygonSoup(corners)
    cage = sd.Cage(*icosphere(1, 1.3))
    moved = sd.deform(soup, cage, cage.vertices + [1.0, 2.0, 3.0], progress=False)
    assert isinstance(moved, sd.PolygonSoup)
    np.testing.assert_allclose(moved.corners, corners + [1.0, 2.0, 3.0], atol=1e-5)


def test_binding_file_round_trip(tmp_path, cage, scan):
    binding = sd.bind(scan, cage, source="scan.ply")
    path = tmp_path / "scan.binding.npz"
    binding.save(path)
    loaded = sd.Binding.load(path, geometry=scan, cage=cage)
    assert loaded.method == "mvc" and loaded.coordinates.parameters == binding.coordinates.parameters
    assert set(loaded.coordinates.parameters) == {"dtype", "gradients", "reevaluated"}
    assert np.array_equal(loaded.coordinates.weights, binding.coordinates.weights)
    assert loaded.source.endswith("scan.ply")
    posed = posed_cage(cage.vertices)
    np.testing.assert_array_equal(loaded.apply(posed).points, binding.apply(posed).points)
    with zipfile.ZipFile(path) as archive:
        assert "weights.npy" in archive.namelist()


def test_binding_refuses_other_cage_and_geometry(tmp_path, cage, scan):
    path = tmp_path / "b.npz"
    sd.bind(scan, cage).save(path)
    other_cage = sd.Cage(cage.vertices * 1.01, cage.triangles)
    with pytest.raises(sd.BindingError, match="made for another rest cage"):
        sd.Binding.load(path, cage=other_cage)
    with pytest.raises(sd.BindingError, match="binding is for 4000 points, the geometry has 3999"):
        sd.Binding.load(path, geometry=scan.points[:-1])
    nudged = scan.points.copy()
    nudged[17, 0] += 1e-9
    with pytest.raises(sd.BindingError, match="points differ"):
        sd.Binding.load(path, geometry=nudged)
    loaded = sd.Binding.load(path)
    with pytest.raises(sd.BindingError, match="no geometry attached"):
        loaded.apply(cage.vertices)
    with pytest.raises(sd.CageError, match="posed cage has 89 vertices, the rest cage has 90"):
        loaded.attach(scan).apply(cage.vertices[:-1])


def test_truncated_and_foreign_binding_files(tmp_path, cage, scan):
    path = tmp_path / "b.npz"
    sd.bind(scan, cage).save(path)
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(sd.BindingError, match="truncated or not a binding"):
        sd.Binding.load(truncated)
    foreign = tmp_path / "foreign.npz"
    np.savez(foreign, weights=np.zeros(3))
    with pytest.raises(sd.BindingError, match="not a spacedeform binding"):
        sd.Binding.load(foreign)
    with pytest.raises(FileNotFoundError):
        sd.Binding.load(tmp_path / "missing.npz")


def test_binding_file_version_is_checked(tmp_path, cage, scan, monkeypatch):
    import spacedeform.deformation.binding as binding_module

    path = tmp_path / "future.npz"
    monkeypatch.setattr(binding_module, "FORMAT_VERSION", FORMAT_VERSION + 1)
    sd.bind(scan, cage).save(path)
    monkeypatch.setattr(binding_module, "FORMAT_VERSION", FORMAT_VERSION)
    with pytest.raises(sd.BindingError, match=f"version {FORMAT_VERSION + 1}"):
        sd.Binding.load(path)


def test_failed_save_leaves_no_file(tmp_path, cage, scan, monkeypatch):
    binding = sd.bind(scan, cage)
    path = tmp_path / "b.npz"

    def broken(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez", broken)
    with pytest.raises(OSError, match="disk full"):
        binding.save(path)
    assert list(tmp_path.iterdir()) == []


def test_unknown_method_and_inputs_untouched(cage, scan):
    with pytest.raises(ValueError, match="unknown method 'laplace'; available: .*mvc"):
        sd.bind(scan, cage, method="laplace")
    before = scan.points.copy()
    sd.deform(scan, cage, posed_cage(cage.vertices), progress=False)
    assert np.array_equal(scan.points, before)


def test_posed_cage_file_must_have_the_rest_triangles(tmp_path, cage):
    path = tmp_path / "posed.obj"
    sd.write(path, sd.TriangleMesh(cage.vertices, cage.triangles[:, ::-1]))
    with pytest.raises(sd.CageError, match=r"faces differ from the rest cage's: its face 0 \[\d+, \d+, \d+\] is not"):
        sd.deform(np.zeros((2, 3)), cage, path, progress=False)


def test_posed_cage_file_with_faces_reordered_and_rotated_is_the_same_cage(tmp_path):
    """Polygons compared before triangulation, as sets, each up to the rotation of its corners."""
    vertices = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], float)
    quads = [[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7]]
    rest_path, posed_path = tmp_path / "rest.obj", tmp_path / "posed.obj"
    sd.write(rest_path, sd.TriangleMesh(vertices, faces=quads))
    with pytest.warns(UserWarning, match="triangulated 6 quads"):
        cage = sd.Cage.load(rest_path)
    shuffled = [quads[i][k:] + quads[i][:k] for i, k in zip([5, 2, 0, 4, 1, 3], [1, 2, 3, 0, 1, 2])]
    sd.write(posed_path, sd.TriangleMesh(vertices * 2.0, faces=shuffled))
    moved = sd.deform(np.array([[0.5, 0.5, 0.5]]), cage, posed_path, progress=False)
    np.testing.assert_allclose(moved, [[1.0, 1.0, 1.0]], atol=1e-5)
    flipped = shuffled[:5] + [shuffled[5][::-1]]
    sd.write(posed_path, sd.TriangleMesh(vertices * 2.0, faces=flipped))
    with pytest.raises(sd.CageError, match=r"its face 5 \[2, 1, 5, 6\] is not a face of the rest cage"):
        sd.deform(np.array([[0.5, 0.5, 0.5]]), cage, posed_path, progress=False)
    sd.write(posed_path, sd.TriangleMesh(vertices[:7], faces=quads[:1]))
    with pytest.raises(sd.CageError, match="the posed cage has 7 vertices, the rest cage 8"):
        sd.deform(np.array([[0.5, 0.5, 0.5]]), cage, posed_path, progress=False)


def check_empty_cloud(method, device, cage, folder):
    """0 points: deform and bind give empty results (normals and attributes kept), every point-cloud
    format writes an empty file that reads back, and the empty binding saves and loads."""
    posed = posed_cage(cage.vertices)
    options = {"resolution": 16} if method == "harmonic" else {}
    normals = sd.METHODS[method].gradients
    cloud = sd.PointCloud(np.zeros((0, 3)), normals=np.zeros((0, 3)) if normals else None,
                          attributes={"intensity": np.zeros(0, np.float32)})
    deformed = sd.deform(cloud, cage, posed, method, device=device, progress=False, **options)
    assert deformed.points.shape == (0, 3) and deformed.attributes["intensity"].shape == (0,)
    assert (deformed.normals.shape == (0, 3)) if normals else deformed.normals is None
    if normals:
        distorted = sd.deform(cloud, cage, posed, method, device=device, progress=False, distortion=True, **options)
        assert distorted.attributes["distortion"].shape == (0,)
    assert sd.deform(np.zeros((0, 3)), cage, posed, method, device=device, progress=False, **options).shape == (0, 3)
    for name in ("empty.ply", "empty.las", "empty.laz", "empty.pcd"):
        sd.write(folder / name, deformed)
        assert sd.read(folder / name).points.shape == (0, 3), name
    binding = sd.bind(np.zeros((0, 3)), cage, method=method, device=device, progress=False, **options)
    assert binding.coordinates.weights.shape == (0, cage.n_vertices)
    binding.save(folder / "empty.binding.npz")
    loaded = sd.Binding.load(folder / "empty.binding.npz", geometry=np.zeros((0, 3)))
    assert loaded.apply(posed).shape == (0, 3)


@pytest.mark.parametrize("method", sorted(sd.METHODS))
def test_empty_cloud_on_the_numpy_twin(method, cage, tmp_path):
    check_empty_cloud(method, "numpy", cage, tmp_path)


@pytest.mark.parametrize("method", sorted(sd.METHODS))
def test_empty_cloud_on_the_device(method, cage, tmp_path, engine):
    check_empty_cloud(method, engine, cage, tmp_path)
