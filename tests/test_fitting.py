"""Fitted poses (Binding.fit, spacedeform fit): a known pose recovered exactly without smoothness for
every method linear in the cage, from all the points or some; noisy targets give a smoother cage
with smoothness; one rigid motion; the displacement form and fixed outside points; bad input; the
command."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import spacedeform as sd
from spacedeform.datasets import scan_cage, synthetic_scan
from spacedeform.mesh.operators import laplacian

R = Rotation.from_rotvec([0.2, 0.5, -0.1]).as_matrix()


@pytest.fixture(scope="module")
def scene():
    cage = sd.Cage(*scan_cage())
    scan = synthetic_scan(6000, seed=4)
    rng = np.random.default_rng(5)
    z = (cage.vertices[:, 2] - cage.vertices[:, 2].min()) / np.ptp(cage.vertices[:, 2])
    posed = cage.vertices + 0.05 * cage.scale * rng.normal(size=cage.vertices.shape) * z[:, None]
    return cage, scan, posed


@pytest.mark.parametrize("method, options", [("mvc", {}), ("harmonic", {"resolution": 16}),
                                             ("pmvc", {"resolution": 8})])
def test_a_known_pose_is_recovered_without_smoothness(scene, method, options):
    cage, scan, posed = scene
    binding = sd.bind(scan, cage, method, dtype="float64", progress=False, **options)
    moved = binding.apply(posed).points
    np.testing.assert_allclose(binding.fit(moved, smoothness=0), posed, atol=1e-6 * cage.scale)
    some = np.random.default_rng(6).choice(len(moved), 500, replace=False)
    np.testing.assert_allclose(binding.fit(moved[some], indices=some, smoothness=0), posed, atol=1e-6 * cage.scale)


def test_smoothness_gives_a_smoother_cage_from_noisy_targets(scene):
    cage, scan, posed = scene
    binding = sd.bind(scan, cage, dtype="float64", progress=False)
    rng = np.random.default_rng(7)
    noisy = binding.apply(posed).points + 0.01 * cage.scale * rng.normal(size=(len(scan.points), 3))
    L = laplacian(cage.vertices, cage.triangles)
    roughness = {s: np.linalg.norm(L @ (binding.fit(noisy, smoothness=s) - cage.vertices)) for s in (0, 1e-3, 1e-1)}
    assert roughness[1e-1] < roughness[1e-3] < roughness[0]
    error = {s: np.abs(binding.fit(noisy, smoothness=s) - posed).max() for s in (0, 1e-3)}
    assert error[1e-3] < error[0]


def test_rigid_fit_and_fixed_and_displacement_forms(scene, tmp_path):
    cage, scan, _ = scene
    motion = cage.vertices @ R.T + [0.5, -1.0, 2.0]
    binding = sd.bind(scan, cage, dtype="float64", progress=False)
    noisy = binding.apply(motion).points + 0.01 * cage.scale * np.random.default_rng(8).normal(size=(len(scan), 3))
    rigid = binding.fit(noisy, rigid=True)
    np.testing.assert_allclose(rigid - rigid.mean(axis=0), (motion - motion.mean(axis=0)), atol=0.01 * cage.scale)
    np.testing.assert_allclose(binding.fit(binding.apply(motion).points, rigid=True), motion, atol=1e-9 * cage.scale)
    # points outside left fixed do not pull; the displacement form keeps its rest points
    outside = np.vstack([scan.points, cage.vertices.max(axis=0) + cage.scale])
    for method, options in (("harmonic", {"resolution": 16}), ("pmvc", {"form": "displacement", "resolution": 8})):
        fixed = sd.bind(outside, cage, method, dtype="float64", progress=False, outside="fixed",
                        **options)
        moved = fixed.apply(motion)
        np.testing.assert_array_equal(moved[-1], outside[-1])
        np.testing.assert_allclose(fixed.fit(moved, smoothness=0), motion, atol=1e-6 * cage.scale)
        fixed.save(tmp_path / "fixed.npz")
        loaded = sd.Binding.load(tmp_path / "fixed.npz")
        with pytest.raises(sd.BindingError, match="attach its geometry before fitting"):
            loaded.fit(moved)


def test_bad_fits_are_refused(scene):
    cage, scan, posed = scene
    binding = sd.bind(scan, cage, dtype="float64", progress=False)
    moved = binding.apply(posed).points
    with pytest.raises(ValueError, match=r"targets must have shape \(6000, 3\)"):
        binding.fit(moved[:10])
    with pytest.raises(ValueError, match=r"targets \[3\] are not finite"):
        binding.fit(np.where(np.arange(len(moved))[:, None] == 3, np.nan, moved))
    with pytest.raises(ValueError, match="indices repeat points"):
        binding.fit(moved[[1, 1]], indices=[1, 1])
    with pytest.raises(ValueError, match=r"indices \[6000\] \(rows \[1\]\) are not bound points"):
        binding.fit(moved[[1, 2]], indices=[1, 6000])
    with pytest.raises(ValueError, match="smoothness must be a non-negative number"):
        binding.fit(moved, smoothness=-1)
    with pytest.raises(ValueError, match="do not determine every cage vertex"):
        binding.fit(moved[:1], indices=[0], smoothness=0)
    green = sd.bind(scan, cage, "green", dtype="float64", progress=False)
    with pytest.raises(ValueError, match="green coordinates have face weights"):
        green.fit(moved)


def test_fit_command(tmp_path, capsys):
    from spacedeform.cli import main

    cage, scan, posed = scene_files(tmp_path)
    assert main(["bind", "--cage", str(tmp_path / "rest.obj"), "--precision", "float64", "--quiet",
                 str(tmp_path / "scan.ply"), str(tmp_path / "b.npz")]) == 0
    moved = sd.bind(scan, cage, dtype="float64", progress=False).apply(posed)
    sd.write(tmp_path / "targets.ply", moved)
    assert main(["fit", "--smoothness", "0", str(tmp_path / "b.npz"), str(tmp_path / "targets.ply"),
                 str(tmp_path / "posed.obj")]) == 0
    assert "distance to the targets" in capsys.readouterr().err
    np.testing.assert_allclose(sd.read(tmp_path / "posed.obj", kind="mesh").vertices, posed, atol=1e-5 * cage.scale)
    some = np.arange(0, len(scan), 7)
    sd.write(tmp_path / "some.ply", sd.PointCloud(moved.points[some], attributes={"index": some.astype(np.int32)}))
    assert main(["fit", "--smoothness", "0", "--quiet", str(tmp_path / "b.npz"), str(tmp_path / "some.ply"),
                 str(tmp_path / "posed2.obj")]) == 0
    np.testing.assert_allclose(sd.read(tmp_path / "posed2.obj", kind="mesh").vertices, posed, atol=1e-5 * cage.scale)
    sd.write(tmp_path / "short.ply", sd.PointCloud(moved.points[:10]))
    assert main(["fit", str(tmp_path / "b.npz"), str(tmp_path / "short.ply"), str(tmp_path / "posed3.obj")]) == 1
    assert "give every bound point in order, or an 'index' attribute" in capsys.readouterr().err
    assert not (tmp_path / "posed3.obj").exists()


def scene_files(tmp_path):
    cage = sd.Cage(*scan_cage())
    scan = synthetic_scan(3000, seed=9)
    sd.write(tmp_path / "rest.obj", sd.TriangleMesh(cage.vertices, cage.triangles))
    sd.write(tmp_path / "scan.ply", scan)
    return cage, sd.read(tmp_path / "scan.ply"), cage.vertices @ R.T * 1.1
