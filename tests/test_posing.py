"""Posing a cage by handles anywhere (sd.CagePoser): rigid motions reproduced exactly, the rest cage
for no motion, energy descent, one factorisation, handles pulled to their targets, composition
with bindings and volumes, bad input."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import spacedeform as sd
from spacedeform.datasets import scan_cage, synthetic_scan

R = Rotation.from_rotvec([0.3, 0.5, -0.2]).as_matrix()
SHIFT = np.array([1.0, 2.0, -0.5])


@pytest.fixture(scope="module")
def scene():
    cage = sd.Cage(*scan_cage())
    scan = synthetic_scan(20_000, seed=1)
    rows = np.random.default_rng(0).choice(len(scan.points), 5, replace=False)
    return cage, scan, rows


@pytest.mark.parametrize("energy", ["arap", "laplacian"])
def test_rigid_motions_of_the_handles_move_the_cage_rigidly(scene, energy):
    cage, scan, rows = scene
    for points in (scan.points[rows], cage.vertices[[0, 7, 20, 33]]):   # anywhere, and at cage vertices
        poser = sd.CagePoser(cage, points, energy=energy)
        np.testing.assert_allclose(poser.solve(points @ R.T + SHIFT), cage.vertices @ R.T + SHIFT, atol=1e-10)
        np.testing.assert_allclose(poser.solve(points), cage.vertices, atol=1e-10)


@pytest.mark.parametrize("energy", ["arap", "laplacian"])
def test_handles_pull_the_cage_and_the_scan_follows(scene, energy):
    cage, scan, rows = scene
    points = scan.points[rows]
    targets = points.copy()
    targets[0] += [0.0, 0.0, 0.3 * cage.scale]
    poser = sd.CagePoser(cage, points, energy=energy)
    posed = poser.solve(targets)
    moved = sd.bind(scan, cage, progress=False).apply(posed)
    assert np.abs(moved.points[rows] - targets).max() < 0.03 * 0.3 * cage.scale
    assert np.abs(posed - cage.vertices).max() < 3 * 0.3 * cage.scale
    if energy == "arap":
        history = np.array(poser.energy_history)
        assert len(history) == 10 and np.all(np.diff(history) <= 1e-12 * history[0])
        poser.solve(targets * 1.01)
        assert poser.factorizations == 1


def test_a_posed_cage_deforms_a_volume():
    pytest.importorskip("pyopenvdb")
    from spacedeform.datasets import fog_sphere, volume_cage

    grid = fog_sphere(voxel_size=0.08)
    volume = sd.Volume([grid])
    cage = sd.Cage(*volume_cage(grid))
    handles = np.array([[0.0, 0.0, 0.9], [0.0, 0.0, -0.9], [0.9, 0.0, 0.0]])
    targets = handles + [[0.2, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]
    posed = sd.CagePoser(cage, handles).solve(targets)
    moved = sd.deform(volume, cage, posed, progress=False)
    report = moved.report[0]
    assert report.converged > 0 and report.not_converged == 0


def test_bad_input_is_refused(scene):
    cage, scan, rows = scene
    points = scan.points[rows]
    with pytest.raises(ValueError, match="method 'green' has face weights"):
        sd.CagePoser(cage, points, method="green")
    with pytest.raises(ValueError, match="at least three handles not on one line"):
        sd.CagePoser(cage, points[:2], energy="laplacian")
    with pytest.raises(ValueError, match="energy must be one of"):
        sd.CagePoser(cage, points, energy="elastic")
    with pytest.raises(ValueError, match="points lie outside the cage"):
        sd.CagePoser(cage, np.vstack([points, [100.0, 0.0, 0.0]]), method="pmvc", device="numpy", resolution=8)
    poser = sd.CagePoser(cage, points)
    with pytest.raises(ValueError, match=r"targets must have shape \(5, 3\)"):
        poser.solve(points[:3])
    with pytest.raises(ValueError, match="iterations must be a positive integer"):
        poser.solve(points, iterations=0)
