"""Organized point clouds with missing returns (NaN points, as PCL writes a depth sensor's frame): read
with WIDTH x HEIGHT kept, passed through deform, bind/apply and fit unchanged and never evaluated;
NaN elsewhere (a cage, a posed cage, an unorganized array, infinities) stays an error."""
import numpy as np
import pytest

import spacedeform as sd
from spacedeform.datasets import scan_cage, synthetic_scan
from spacedeform.io.pcd import write as write_pcd


@pytest.fixture(scope="module")
def organized(tmp_path_factory):
    """A 40 x 30 organized PCD, a third of its rows missing, with an intensity and normals."""
    scan = synthetic_scan(1200, seed=3)
    points = scan.points.copy()
    rows = np.arange(1200).reshape(30, 40)
    missing = rows[::3].reshape(-1)
    points[missing] = np.nan
    normals = np.tile([0.0, 0.0, 1.0], (1200, 1))
    normals[missing] = np.nan
    cloud = sd.PointCloud(points, normals=normals, attributes={"intensity": np.arange(1200, dtype=np.float32)},
                          source={"format": "pcd", "width": 40, "height": 30}, allow_missing=True)
    path = tmp_path_factory.mktemp("pcd") / "frame.pcd"
    write_pcd(path, cloud)
    return path, missing


def test_an_organized_cloud_reads_with_its_missing_points(organized):
    path, missing = organized
    cloud = sd.read(path)
    assert cloud.missing.sum() == len(missing) and np.all(cloud.missing[missing])
    assert cloud.source["width"] == 40 and cloud.source["height"] == 30
    assert "missing=400" in repr(cloud)


def test_missing_points_pass_through_every_deformation(organized, tmp_path):
    path, missing = organized
    cloud = sd.read(path)
    cage = sd.Cage(*scan_cage())
    posed = cage.vertices * 1.2
    present = ~cloud.missing
    expected = sd.deform(cloud.points[present], cage, posed, progress=False)
    for moved in (sd.deform(cloud, cage, posed, progress=False, distortion=True, method="green", gradients=True),
                  sd.deform(cloud, cage, posed, progress=False)):
        assert np.isnan(moved.points[missing]).all() and np.isfinite(moved.points[present]).all()
        np.testing.assert_array_equal(moved.attributes["intensity"], cloud.attributes["intensity"])
        assert np.isnan(moved.normals[missing]).all() and np.isfinite(moved.normals[present]).all()
    np.testing.assert_allclose(moved.points[present], expected, atol=1e-5)
    green = sd.deform(cloud, cage, posed, progress=False, distortion=True, method="green", gradients=True)
    assert np.isnan(green.attributes["jacobian_det"][missing]).all()
    assert np.isfinite(green.attributes["jacobian_det"][present]).all()
    binding = sd.bind(cloud, cage, progress=False)
    assert len(binding) == present.sum()
    applied = binding.apply(posed)
    np.testing.assert_allclose(applied.points[present], expected, atol=1e-5)
    assert np.isnan(applied.points[missing]).all()
    np.testing.assert_allclose(binding.fit(applied.points[present], smoothness=0), posed, atol=1e-3 * cage.scale)
    binding.save(tmp_path / "b.npz")
    sd.Binding.load(tmp_path / "b.npz", geometry=cloud)      # the same cloud, missing points and all
    sd.write(tmp_path / "out.pcd", moved)
    again = sd.read(tmp_path / "out.pcd")
    assert again.source["width"] == 40 and again.source["height"] == 30 and again.missing.sum() == len(missing)


def test_the_deform_command_reports_missing_points(organized, tmp_path, capsys):
    from spacedeform.cli import main

    path, missing = organized
    cage = sd.Cage(*scan_cage())
    sd.write(tmp_path / "rest.obj", sd.TriangleMesh(cage.vertices, cage.triangles))
    sd.write(tmp_path / "posed.obj", sd.TriangleMesh(cage.vertices * 1.1, cage.triangles))
    assert main(["deform", "--cage", str(tmp_path / "rest.obj"), "--posed", str(tmp_path / "posed.obj"),
                 str(path), str(tmp_path / "out.pcd")]) == 0
    assert f"{len(missing)} missing points (NaN) passed through unchanged" in capsys.readouterr().err


def test_nan_is_still_an_error_where_it_means_nothing():
    cage = sd.Cage(*scan_cage())
    points = np.array([[0.0, 0.0, 0.0], [np.nan, 0.0, 0.0]])
    with pytest.raises(sd.GeometryError, match=r"1 of 2 rows have non-finite coordinates \(indices 1\)"):
        sd.PointCloud(points)
    with pytest.raises(sd.GeometryError, match=r"indices 1"):
        sd.PointCloud([[0.0, 0.0, 0.0], [np.inf, 0.0, 0.0]], allow_missing=True)
    with pytest.raises(ValueError, match="non-finite"):
        sd.deform(points, cage, cage.vertices, progress=False)
    posed = cage.vertices.copy()
    posed[4] = np.nan
    with pytest.raises(ValueError, match="non-finite|not finite"):
        sd.deform(synthetic_scan(10, seed=1), cage, posed, progress=False)
