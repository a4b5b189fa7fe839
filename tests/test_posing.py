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


@pytest.mark.parametrize("energy", ["arap", "smooth_rotations", "volume_arap", "laplacian"])
def test_rigid_motions_of_the_handles_move_the_cage_rigidly(scene, energy):
    cage, scan, rows = scene
    for points in (scan.points[rows], cage.vertices[[0, 7, 20, 33]]):   # anywhere, and at cage vertices
        poser = sd.CagePoser(cage, points, energy=energy)
        np.testing.assert_allclose(poser.solve(points @ R.T + SHIFT), cage.vertices @ R.T + SHIFT, atol=1e-10)
        np.testing.assert_allclose(poser.solve(points), cage.vertices, atol=1e-10)


@pytest.mark.parametrize("energy", ["arap", "smooth_rotations", "volume_arap", "laplacian"])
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
    if energy != "laplacian":
        history = np.array(poser.energy_history)
        assert len(history) == 10 and np.all(np.diff(history) <= 1e-12 * history[0])
        poser.solve(targets * 1.01)
        assert poser.factorizations == 1


def test_volume_arap_solves_the_cage_with_its_interior(scene):
    pytest.importorskip("tetgen")
    cage, scan, rows = scene
    poser = sd.CagePoser(cage, scan.points[rows], energy="volume_arap")
    tets = poser.tets
    np.testing.assert_array_equal(tets.vertices[:len(cage.vertices)], cage.vertices)
    assert len(tets.vertices) > len(cage.vertices) or len(tets.tets) > len(cage.triangles) // 2
    assert tets.volume() == pytest.approx(cage.signed_volume(), rel=1e-9)
    assert poser.rigidity.n_rotations == len(tets.tets)
    assert sd.CagePoser(cage, scan.points[rows]).tets is None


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


# -- handle files and the commands ------------------------------------------------------------------

def test_handle_files_json_and_csv(tmp_path):
    from spacedeform.io.handles import read_handles

    (tmp_path / "h.json").write_text('{"handles": [{"vertex": 3, "target": [1, 2, 3]}, '
                                     '{"point": [0.5, 0, 0], "target": [0.5, 0, 1]}]}')
    handles = read_handles(tmp_path / "h.json")
    assert handles.vertex.tolist() == [3, -1] and not handles.all_vertices
    np.testing.assert_array_equal(handles.target, [[1, 2, 3], [0.5, 0, 1]])
    vertices = np.arange(15.0).reshape(5, 3)
    np.testing.assert_array_equal(handles.positions(vertices), [vertices[3], [0.5, 0, 0]])
    (tmp_path / "h.csv").write_text("x,y,z,tx,ty,tz\n0,0,0,1,1,1\n1,0,0,2,0,0\n")
    handles = read_handles(tmp_path / "h.csv")
    np.testing.assert_array_equal(handles.point, [[0, 0, 0], [1, 0, 0]])
    np.testing.assert_array_equal(handles.target, [[1, 1, 1], [2, 0, 0]])


@pytest.mark.parametrize("name, text, message", [
    ("empty.json", '{"handles": []}', "no handle in the file"),
    ("nan.json", '{"handles": [{"vertex": 1, "target": [0, NaN, 0]}]}', "handle row 1: target is not finite"),
    ("both.json", '{"handles": [{"vertex": 1, "point": [0, 0, 0], "target": [0, 0, 0]}]}', "handle row 1: expected"),
    ("extra.json", '{"handles": [{"vertex": 1, "target": [0, 0, 0], "weight": 2}]}', "unknown keys"),
    ("negative.json", '{"handles": [{"vertex": -1, "target": [0, 0, 0]}]}', "vertex must be a non-negative"),
    ("twice.csv", "vertex,tx,ty,tz\n2,0,0,0\n4,0,0,0\n2,1,1,1\n", "handle rows 1 and 3 give the same vertex 2"),
    ("header.csv", "v,x,y,z\n2,0,0,0\n", "CSV header must be"),
    ("short.csv", "vertex,tx,ty,tz\n2,0,0\n", "handle row 1: 3 values"),
    ("words.csv", "x,y,z,tx,ty,tz\n0,0,zero,1,1,1\n", "handle row 1: z is not a number"),
])
def test_bad_handle_files_are_refused_naming_the_row(tmp_path, name, text, message):
    from spacedeform.io.handles import read_handles

    (tmp_path / name).write_text(text)
    with pytest.raises(sd.GeometryFileError, match=message):
        read_handles(tmp_path / name)


def test_pose_deform_and_edit_commands(tmp_path, capsys):
    import json

    from spacedeform.cli import main
    from spacedeform.datasets import icosphere

    vertices, triangles = scan_cage()
    sd.write(tmp_path / "rest.obj", sd.TriangleMesh(vertices, triangles))
    scan = synthetic_scan(5000, seed=2)
    sd.write(tmp_path / "scan.ply", scan)
    points = scan.points[[10, 2000, 4000]]
    targets = points + [[0.0, 0.0, 0.3], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]
    (tmp_path / "h.json").write_text(json.dumps({"handles": [{"point": p.tolist(), "target": t.tolist()}
                                                             for p, t in zip(points, targets)]}))
    assert main(["pose", "--cage", str(tmp_path / "rest.obj"), "--handles", str(tmp_path / "h.json"), "--quiet",
                 str(tmp_path / "posed.obj")]) == 0
    posed = sd.read(tmp_path / "posed.obj", kind="mesh")
    np.testing.assert_array_equal(posed.triangles, triangles)
    assert main(["deform", "--cage", str(tmp_path / "rest.obj"), "--handles", str(tmp_path / "h.json"), "--quiet",
                 str(tmp_path / "scan.ply"), str(tmp_path / "out.ply")]) == 0
    moved = sd.read(tmp_path / "out.ply")
    assert np.abs(moved.points[[10, 2000, 4000]] - targets).max() < 0.03 * 0.3
    ball_vertices, ball_triangles = icosphere(2, 1.0)
    sd.write(tmp_path / "ball.obj", sd.TriangleMesh(ball_vertices, ball_triangles))
    (tmp_path / "e.csv").write_text("vertex,tx,ty,tz\n0,%r,%r,%r\n50,%r,%r,%r\n"
                                    % (*(ball_vertices[0] + [0, 0, 0.3]), *ball_vertices[50]))
    for energy in ("spokes_and_rims", "laplacian"):
        assert main(["edit", "--handles", str(tmp_path / "e.csv"), "--energy", energy, "--quiet",
                     str(tmp_path / "ball.obj"), str(tmp_path / "edited.obj")]) == 0
        edited = sd.read(tmp_path / "edited.obj", kind="mesh")
        assert np.abs(edited.vertices[0] - (ball_vertices[0] + [0, 0, 0.3])).max() < 0.01
    assert main(["edit", "--handles", str(tmp_path / "h.json"), str(tmp_path / "ball.obj"),
                 str(tmp_path / "no.obj")]) == 1
    assert "every handle must name a vertex" in capsys.readouterr().err
    assert not (tmp_path / "no.obj").exists()
