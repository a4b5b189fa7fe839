"""The command line: every command, exit codes, one-line errors, no output file on failure."""
import numpy as np
import pytest

import spacedeform as sd
from conftest import box_cage, shared_data
from spacedeform.cli import build_parser, main
from spacedeform.datasets import posed_cage, scan_cage, synthetic_scan

COMMANDS = ["deform", "bind", "apply", "fit", "cage", "pose", "edit", "validate-cage", "info", "demo", "animate", "blender-addon"]


@pytest.fixture()
def files(tmp_path):
    vertices, triangles = scan_cage()
    sd.write(tmp_path / "rest.obj", sd.TriangleMesh(vertices, triangles))
    sd.write(tmp_path / "posed.obj", sd.TriangleMesh(posed_cage(vertices), triangles))
    sd.write(tmp_path / "scan.ply", synthetic_scan(3000, seed=1))
    return tmp_path


@pytest.mark.parametrize("command", COMMANDS)
def test_every_command_has_help(command, capsys):
    with pytest.raises(SystemExit) as exit_info:
        build_parser().parse_args([command, "--help"])
    assert exit_info.value.code == 0
    assert "usage: spacedeform " + command in capsys.readouterr().out


def test_deform_command(files, capsys):
    assert main(["deform", "--cage", str(files / "rest.obj"), "--posed", str(files / "posed.obj"),
                 "--precision", "float64", str(files / "scan.ply"), str(files / "out.ply")]) == 0
    assert "deformed 3000 points" in capsys.readouterr().err
    original, moved = sd.read(files / "scan.ply"), sd.read(files / "out.ply")
    cage = sd.Cage.load(files / "rest.obj")
    expected = sd.mean_value_coordinates(original.points, cage, dtype="float64",
                                         progress=False).deform(sd.read(files / "posed.obj").vertices)
    np.testing.assert_allclose(moved.points, expected, atol=1e-5)
    for name in original.attributes:
        assert np.array_equal(moved.attributes[name], original.attributes[name])


def test_bind_then_apply(files):
    assert main(["bind", "--cage", str(files / "rest.obj"), "--quiet", str(files / "scan.ply"),
                 str(files / "scan.npz")]) == 0
    assert main(["apply", "--quiet", str(files / "scan.npz"), str(files / "posed.obj"),
                 str(files / "applied.ply")]) == 0
    assert main(["deform", "--quiet", "--cage", str(files / "rest.obj"), "--posed", str(files / "posed.obj"),
                 str(files / "scan.ply"), str(files / "fused.ply")]) == 0
    np.testing.assert_allclose(sd.read(files / "applied.ply").points, sd.read(files / "fused.ply").points,
                               atol=1e-5)


def test_apply_refuses_changed_input(files, capsys):
    main(["bind", "--quiet", "--cage", str(files / "rest.obj"), str(files / "scan.ply"), str(files / "scan.npz")])
    sd.write(files / "scan.ply", synthetic_scan(3000, seed=2))
    assert main(["apply", str(files / "scan.npz"), str(files / "posed.obj"), str(files / "out.ply")]) == 1
    err = capsys.readouterr().err
    assert err.startswith("spacedeform: error:") and "points differ" in err and err.count("\n") == 1
    assert not (files / "out.ply").exists()


def test_errors_are_one_line_and_leave_no_output(files, capsys):
    open_cage = sd.TriangleMesh(*scan_cage())
    open_cage = sd.TriangleMesh(open_cage.vertices, open_cage.triangles[1:])
    sd.write(files / "open.obj", open_cage)
    status = main(["deform", "--cage", str(files / "open.obj"), "--posed", str(files / "posed.obj"),
                   str(files / "scan.ply"), str(files / "out.ply")])
    err = capsys.readouterr().err
    assert status == 1 and err.count("\n") == 1 and "boundary edge" in err
    assert not (files / "out.ply").exists()
    assert main(["deform", "--cage", str(files / "rest.obj"), "--posed", str(files / "posed.obj"),
                 str(files / "missing.ply"), str(files / "out.ply")]) == 1
    assert "no such file" in capsys.readouterr().err
    assert main(["deform", "--cage", str(files / "rest.obj"), "--posed", str(files / "posed.obj"),
                 "--device", "no-such-device", str(files / "scan.ply"), str(files / "out.ply")]) == 1
    assert "no OpenCL device matches" in capsys.readouterr().err
    assert not (files / "out.ply").exists()


def test_validate_cage_exit_codes(files, capsys):
    assert main(["validate-cage", str(files / "rest.obj")]) == 0
    good = capsys.readouterr().out
    assert "90" in good
    vertices, triangles = scan_cage()
    sd.write(files / "inward.obj", sd.TriangleMesh(vertices, triangles[:, ::-1]))
    assert main(["validate-cage", str(files / "inward.obj")]) == 1
    assert "oriented" in capsys.readouterr().out.lower()


def test_info(capsys):
    assert main(["info"]) == 0
    out = capsys.readouterr().out
    assert "spacedeform 0.1.0" in out and "numpy 1." in out and "float64:" in out


def test_demo_command(tmp_path):
    assert main(["demo", str(tmp_path / "demo"), "--points", "5000", "--quiet"]) == 0
    for name in ("scan_rest.ply", "scan_deformed.ply", "cage_rest.ply", "cage_posed.ply", "before_after.png",
                 "scan_handles.ply", "cage_handles.ply", "handles_before_after.png", "cage_auto.ply",
                 "scan_auto_cage.ply", "auto_cage_before_after.png"):
        assert (tmp_path / "demo" / name).stat().st_size > 0, name
    sd.Cage.load(tmp_path / "demo" / "cage_auto.ply")        # a valid cage
    assert (tmp_path / "demo" / "before_after.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("name", ["autzen_trim.las", "autzen_trim.laz"])
def test_real_lidar_tile_keeps_every_dimension(tmp_path, name):
    """A georeferenced LiDAR tile moved by a translated box cage: coordinates exact to the file's
    scale, every other dimension bit for bit."""
    import laspy

    path = shared_data(f"pointclouds/{name}")
    cloud = sd.read(path)
    cage = box_cage(cloud.points.min(axis=0) - 10, cloud.points.max(axis=0) + 10)
    cage_file, posed_file = tmp_path / "cage.off", tmp_path / "posed.off"
    sd.write(cage_file, sd.TriangleMesh(cage.vertices, cage.triangles))
    sd.write(posed_file, sd.TriangleMesh(cage.vertices + [1.5, -2.25, 0.75], cage.triangles))
    out = tmp_path / f"moved{path.suffix}"
    assert main(["deform", "--quiet", "--cage", str(cage_file), "--posed", str(posed_file), str(path), str(out)]) == 0
    before, after = laspy.read(path), laspy.read(out)
    scale = np.asarray(before.header.scales)
    np.testing.assert_allclose(np.column_stack([after.x, after.y, after.z]),
                               np.column_stack([before.x, before.y, before.z]) + [1.5, -2.25, 0.75],
                               atol=scale.max() * 0.51)
    for dimension in before.point_format.dimension_names:
        if dimension not in ("X", "Y", "Z"):
            assert np.array_equal(after[dimension], before[dimension]), dimension


def test_notes_print_as_one_line_each(tmp_path, capsys):
    vertices = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], float)
    quads = [[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7]]
    sd.write(tmp_path / "rest.obj", sd.TriangleMesh(vertices, faces=quads))
    sd.write(tmp_path / "posed.obj", sd.TriangleMesh(vertices * 1.1, faces=quads))
    sd.write(tmp_path / "points.ply", sd.PointCloud(np.full((5, 3), 0.5)))
    command = ["deform", "--cage", str(tmp_path / "rest.obj"), "--posed", str(tmp_path / "posed.obj"),
               str(tmp_path / "points.ply"), str(tmp_path / "out.ply")]
    assert main(command) == 0
    err = capsys.readouterr().err
    assert f"spacedeform: note: {tmp_path / 'rest.obj'}: triangulated 6 quads into 12 triangles" in err
    assert "Warning" not in err and ".py:" not in err
    assert main(command + ["--quiet"]) == 0
    assert capsys.readouterr().err == ""
