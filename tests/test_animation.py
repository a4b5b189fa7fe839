"""Cage animations (spacedeform.deformation.animation): poses from frame patterns, globs and USD time samples,
Binding.apply_sequence, the `spacedeform animate` command (patterns, USD, --frames, --resume) and volumes
deformed frame by frame with their rest-side work reused."""
import os

import numpy as np
import pytest

import spacedeform as sd
from conftest import ico_cage
from spacedeform.cli import main
from spacedeform.datasets import icosphere, synthetic_scan
from spacedeform.deformation.animation import FramePattern, animate, parse_frames, pose_files


def poses_of(cage, count=3):
    """``count`` poses: a growing twist about z and a stretch, frames 1..count."""
    out = []
    for frame in range(1, count + 1):
        a = 0.15 * frame
        rotation = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
        out.append((frame, cage.vertices @ rotation.T * [1.0, 1.0, 1.0 + 0.05 * frame]))
    return out


@pytest.fixture()
def scene(tmp_path):
    """A rest cage (42 vertices), three posed cage files cage_0001.obj..cage_0003.obj, a scan inside."""
    cage = ico_cage(1, 1.3)
    sd.write(tmp_path / "rest.obj", sd.TriangleMesh(cage.vertices, cage.triangles))
    poses = poses_of(cage)
    for frame, vertices in poses:
        sd.write(tmp_path / f"cage_{frame:04d}.obj", sd.TriangleMesh(vertices, cage.triangles))
    scan = synthetic_scan(1500, seed=3)
    scan = sd.PointCloud(scan.points * [0.25, 0.25, 0.2], normals=scan.normals, attributes=scan.attributes)
    sd.write(tmp_path / "scan.ply", scan)
    return tmp_path, cage, poses, scan


def test_frame_patterns_and_selection(tmp_path):
    pattern = FramePattern(tmp_path / "out_####.ply")
    assert pattern.path(7) == str(tmp_path / "out_0007.ply")
    assert FramePattern(tmp_path / "out_%03d.vdb").path(12) == str(tmp_path / "out_012.vdb")
    for name in ("out_0003.ply", "out_0010.ply", "out_3.ply", "other_0001.ply"):
        (tmp_path / name).write_text("")
    assert pattern.existing() == {3: str(tmp_path / "out_0003.ply"), 10: str(tmp_path / "out_0010.ply")}
    with pytest.raises(ValueError, match="one frame number field"):
        FramePattern(tmp_path / "out_##_%04d.ply")
    selected = parse_frames("2, 10-12")
    assert [t for t in range(15) if selected(t)] == [2, 10, 11, 12]
    for bad in ("5-2", "a-b", ""):
        with pytest.raises(ValueError, match="--frames"):
            parse_frames(bad)
    assert [frame for frame, _ in pose_files(str(tmp_path / "out_00*.ply"))] == [3, 10]   # glob: last number
    (tmp_path / "out_0003b.ply").write_text("")
    (tmp_path / "x3.ply").write_text("")
    with pytest.raises(ValueError, match="both have frame number 3"):
        pose_files(str(tmp_path / "*3*.ply"))
    with pytest.raises(ValueError, match="no file matches"):
        pose_files(str(tmp_path / "none_####.obj"))


def test_read_poses_pattern_glob_and_usd(scene):
    folder, cage, poses, _ = scene
    for source in ("cage_####.obj", "cage_%04d.obj", "cage_*.obj"):
        read = list(sd.read_poses(str(folder / source)))
        assert [t for t, _ in read] == [1, 2, 3]
        for (_, got), (_, expected) in zip(read, poses):
            np.testing.assert_allclose(got, expected, atol=1e-6)
    pytest.importorskip("pxr")
    from spacedeform.io.usd import AnimationWriter

    with AnimationWriter(folder / "rig.usda") as writer:
        for frame, vertices in poses:
            writer.add(sd.TriangleMesh(vertices, cage.triangles), frame * 2.0)
    read = list(sd.read_poses(folder / "rig.usda", prim="/Geometry"))
    assert [t for t, _ in read] == [2.0, 4.0, 6.0]
    np.testing.assert_allclose(read[2][1], poses[2][1], atol=1e-6)
    with pytest.raises(ValueError, match="prim= applies to USD pose files only"):
        list(sd.read_poses(str(folder / "cage_####.obj"), prim="/cage"))


def test_apply_sequence_equals_apply_per_frame(scene, engine):
    _, cage, poses, scan = scene
    missing = scan.points.copy()
    missing[[5, 50]] = np.nan
    # a cloud with normals and no gradients re-estimates its normals every frame (a new object each time)
    sphere = sd.TriangleMesh(*icosphere(2, 0.3))
    for geometry, options, reused in ((scan, {}, False), (scan, {"gradients": True}, True),
                                      (sd.PointCloud(missing, allow_missing=True), {}, True), (scan.points, {}, True),
                                      (sphere, {}, True), (sd.PolygonSoup(sphere.vertices[sphere.triangles]), {}, True)):
        binding = sd.bind(geometry, cage, device=engine, progress=False, **options)
        extra = {"distortion": True} if options else {}
        previous = None
        for (_, vertices), frame in zip(poses, binding.apply_sequence(poses, **extra)):
            expected = binding.apply(vertices, **extra)
            got = getattr(frame, "points", frame)
            np.testing.assert_allclose(got, getattr(expected, "points", expected), atol=1e-5, equal_nan=True)
            if options:
                np.testing.assert_allclose(frame.normals, expected.normals, atol=1e-5)
                np.testing.assert_allclose(frame.attributes["distortion"], expected.attributes["distortion"],
                                           rtol=1e-4)
            if previous is not None:
                assert (frame is previous) == reused     # the storage of the first frame, reused
            previous = frame
    green = sd.bind(scan.points, cage, "green", device=engine, progress=False)   # face terms: apply per frame
    for (_, vertices), frame in zip(poses, green.apply_sequence([v for _, v in poses])):
        np.testing.assert_allclose(frame, green.apply(vertices), atol=1e-12)


def test_animate_by_pattern_frames_and_resume(scene, engine, capsys):
    folder, cage, poses, scan = scene
    device = engine.device.name.strip()
    args = ["animate", "--cage", str(folder / "rest.obj"), "--poses", str(folder / "cage_####.obj"),
            "--device", device, str(folder / "scan.ply"), str(folder / "out_####.ply")]
    assert main(args[:1] + ["--frames", "2-3"] + args[1:]) == 0
    err = capsys.readouterr().err
    assert "frame 2: " in err and "frame 3: " in err and "frame 1:" not in err
    assert sorted(p.name for p in folder.glob("out_*")) == ["out_0002.ply", "out_0003.ply"]
    stamp = os.stat(folder / "out_0002.ply").st_mtime_ns
    assert main(args[:1] + ["--resume"] + args[1:]) == 0
    err = capsys.readouterr().err
    assert "out_0002.ply (already written, skipped)" in err and "1 frames written, 2 skipped" in err
    assert os.stat(folder / "out_0002.ply").st_mtime_ns == stamp
    for frame, vertices in poses:
        expected = sd.deform(scan, cage, vertices, device=engine, progress=False)
        got = sd.read(folder / f"out_{frame:04d}.ply")
        np.testing.assert_allclose(got.points, expected.points, atol=1e-5)
        for name in scan.attributes:
            np.testing.assert_array_equal(got.attributes[name], scan.attributes[name])


def test_animate_to_usd_and_resume(scene, engine):
    pytest.importorskip("pxr")
    from pxr import Usd, UsdGeom

    folder, cage, poses, scan = scene
    records = list(animate(str(folder / "scan.ply"), str(folder / "anim.usdc"), str(folder / "cage_*.obj"),
                           cage=str(folder / "rest.obj"), frames="1-2", device=engine, progress=False))
    assert [r.time for r in records] == [1, 2]
    records = list(animate(str(folder / "scan.ply"), str(folder / "anim.usdc"), str(folder / "cage_*.obj"),
                           cage=str(folder / "rest.obj"), resume=True, device=engine, progress=False))
    assert [r.skipped for r in records] == [True, True, False]
    stage = Usd.Stage.Open(str(folder / "anim.usdc"))
    points = UsdGeom.Points(stage.GetPrimAtPath("/Geometry"))
    assert points.GetPointsAttr().GetTimeSamples() == [1.0, 2.0, 3.0]
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (1.0, 3.0)
    for frame, vertices in poses:
        expected = sd.deform(scan, cage, vertices, device=engine, progress=False)
        got = sd.read(folder / "anim.usdc", time=frame)
        np.testing.assert_allclose(got.points, expected.points, atol=1e-5)
        np.testing.assert_array_equal(got.attributes["red"], scan.attributes["red"])


def test_animate_refuses_bad_poses_and_writes_nothing(scene, capsys):
    folder, cage, poses, _ = scene
    other = ico_cage(2, 1.3)
    sd.write(folder / "cage_0004.obj", sd.TriangleMesh(other.vertices, other.triangles))
    assert main(["animate", "--quiet", "--cage", str(folder / "rest.obj"), "--poses", str(folder / "cage_####.obj"),
                 str(folder / "scan.ply"), str(folder / "out_####.ply")]) == 1
    err = capsys.readouterr().err
    assert err.startswith("spacedeform: error:") and "the pose at time 4: posed cage has 162 vertices, the rest cage " \
                                                      "has 42" in err
    assert not list(folder.glob("out_*"))
    assert main(["animate", "--quiet", "--cage", str(folder / "rest.obj"), "--poses", str(folder / "cage_####.obj"),
                 "--frames", "9-10", str(folder / "scan.ply"), str(folder / "out.ply")]) == 1
    assert "the output is a frame pattern (out_####.ply) or a USD file" in capsys.readouterr().err
    pytest.importorskip("pxr")
    (folder / "rig.usdc").write_bytes(b"PXR-USDC" + bytes(40))
    assert main(["animate", "--quiet", "--cage", str(folder / "rest.obj"), "--poses", str(folder / "rig.usdc"),
                 str(folder / "scan.ply"), str(folder / "out.usda")]) == 1
    assert "rig.usdc: USD cannot open it" in capsys.readouterr().err
    assert not (folder / "out.usda").exists()


def test_animate_with_a_binding(scene, engine):
    folder, cage, poses, scan = scene
    binding = sd.bind(scan, cage, device=engine, progress=False, gradients=True)
    binding.save(folder / "scan.npz")
    records = list(animate(str(folder / "scan.ply"), str(folder / "b_####.ply"), str(folder / "cage_####.obj"),
                           binding=str(folder / "scan.npz")))
    assert [r.path for r in records] == [str(folder / f"b_{f:04d}.ply") for f in (1, 2, 3)]
    for frame, vertices in poses:
        expected = binding.apply(vertices)
        got = sd.read(folder / f"b_{frame:04d}.ply")
        np.testing.assert_allclose(got.points, expected.points, atol=1e-5)
        np.testing.assert_allclose(got.normals, expected.normals, atol=1e-5)


@pytest.fixture()
def smoke_scene(tmp_path):
    pytest.importorskip("pyopenvdb")
    from spacedeform.datasets import fog_sphere, volume_cage

    grid = fog_sphere(0.6, 0.1)
    vertices, triangles = volume_cage(grid, 1)
    cage = sd.Cage(vertices, triangles)
    poses = [(frame, cage.centre + (vertices - cage.centre) * [1.0 + 0.08 * frame, 1.0, 1.0 - 0.05 * frame])
             for frame in (1, 2, 3)]
    for frame, posed in poses:
        sd.write(tmp_path / f"cage_{frame:04d}.obj", sd.TriangleMesh(posed, triangles))
    sd.write(tmp_path / "rest.obj", sd.TriangleMesh(vertices, triangles))
    return tmp_path, grid, cage, poses


def assert_same_grid(a, b):
    lo, hi = (np.minimum(x, y) for x, y in zip(a.evalActiveVoxelBoundingBox(), b.evalActiveVoxelBoundingBox()))
    lo = np.minimum(lo, hi)
    hi = np.maximum(a.evalActiveVoxelBoundingBox()[1], b.evalActiveVoxelBoundingBox()[1])
    shape = tuple(int(v) for v in np.asarray(hi) - np.asarray(lo) + 1)
    dense = [np.zeros(shape, dtype=np.float32) for _ in range(2)]
    a.copyToArray(dense[0], ijk=tuple(int(v) for v in lo))
    b.copyToArray(dense[1], ijk=tuple(int(v) for v in lo))
    assert a.activeVoxelCount() == b.activeVoxelCount() > 0
    np.testing.assert_array_equal(dense[0], dense[1])


def test_volume_frames_equal_one_pose_deformations(smoke_scene, engine):
    folder, grid, cage, poses = smoke_scene
    sd.write(folder / "fog.vdb", sd.Volume([grid]))
    records = list(animate(str(folder / "fog.vdb"), str(folder / "fog_####.vdb"), str(folder / "cage_####.obj"),
                           cage=str(folder / "rest.obj"), device=engine, progress=False))
    assert [r.time for r in records] == [1, 2, 3] and all(r.report[0].converged for r in records)
    volume = sd.read(folder / "fog.vdb")
    for frame, posed in poses:
        expected = sd.deform(volume, cage, posed, device=engine, progress=False)["density"]
        assert_same_grid(sd.read(folder / f"fog_{frame:04d}.vdb")["density"], expected)


def test_volume_frames_into_usd(smoke_scene, engine):
    """A volume animated into a USD file: its .vdb frames beside it, named by the time-sampled filePath of a
    UsdVolVolume's field that other tools (and read_poses' pairing) read back; resume keeps the frames done."""
    pytest.importorskip("pxr")
    from pxr import Usd, UsdVol

    folder, grid, cage, poses = smoke_scene
    sd.write(folder / "fog.vdb", sd.Volume([grid]))
    records = list(animate(str(folder / "fog.vdb"), str(folder / "fog.usda"), str(folder / "cage_####.obj"),
                           cage=str(folder / "rest.obj"), frames="1-2", device=engine, progress=False))
    assert [r.path for r in records] == [str(folder / "fog_0001.vdb"), str(folder / "fog_0002.vdb")]
    stage = Usd.Stage.Open(str(folder / "fog.usda"))
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (1, 2)
    volume = UsdVol.Volume(stage.GetPrimAtPath("/Geometry"))
    assert list(volume.GetFieldPaths()) == ["density"] and len(volume.GetExtentAttr().GetTimeSamples()) == 2
    again = list(animate(str(folder / "fog.vdb"), str(folder / "fog.usda"), str(folder / "cage_####.obj"),
                         cage=str(folder / "rest.obj"), resume=True, device=engine, progress=False))
    assert [r.skipped for r in again] == [True, True, False]
    source = sd.read(folder / "fog.vdb")
    for frame, posed in poses:
        expected = sd.deform(source, cage, posed, device=engine, progress=False)["density"]
        assert_same_grid(sd.read(folder / "fog.usda", time=frame)["density"], expected)
    other = folder / "frames" / "smoke_%03d.vdb"
    list(animate(str(folder / "fog.usda"), str(folder / "again.usdc"), str(folder / "cage_####.obj"),
                 cage=str(folder / "rest.obj"), frames="3", volume_files=str(other), device=engine, progress=False))
    assert (folder / "frames" / "smoke_003.vdb").is_file()    # a sequence in, its frames paired with the poses
    with pytest.raises(ValueError, match="volume_files applies to a volume written to a USD output only"):
        list(animate(str(folder / "fog.vdb"), str(folder / "o_####.vdb"), str(folder / "cage_####.obj"),
                     cage=cage, volume_files=str(other)))


def test_vdb_sequence_pairs_frames_with_poses(smoke_scene, engine):
    from spacedeform.datasets import fog_sphere

    folder, _, cage, poses = smoke_scene
    for frame in (1, 2, 3):
        sd.write(folder / f"smoke_{frame:04d}.vdb", sd.Volume([fog_sphere(0.4 + 0.1 * frame, 0.1, seed=frame)]))
    assert main(["animate", "--quiet", "--cage", str(folder / "rest.obj"), "--poses", str(folder / "cage_####.obj"),
                 "--frames", "2-3", "--device", engine.device.name.strip(), str(folder / "smoke_####.vdb"),
                 str(folder / "out_####.vdb")]) == 0
    assert sorted(p.name for p in folder.glob("out_*")) == ["out_0002.vdb", "out_0003.vdb"]
    for frame, posed in poses[1:]:
        expected = sd.deform(sd.read(folder / f"smoke_{frame:04d}.vdb"), cage, posed, device=engine, progress=False)
        assert_same_grid(sd.read(folder / f"out_{frame:04d}.vdb")["density"], expected["density"])
    (folder / "smoke_0002.vdb").unlink()
    with pytest.raises(ValueError, match=r"the volume sequence has no frame for poses \[2\]"):
        list(animate(str(folder / "smoke_####.vdb"), str(folder / "o_####.vdb"), str(folder / "cage_####.obj"),
                     cage=cage))


def test_usd_scene_in_and_out(scene, engine):
    pytest.importorskip("pxr")
    from pxr import Usd, UsdGeom

    from spacedeform.io.usd import AnimationWriter, write as write_usd

    folder, cage, poses, scan = scene
    metadata = {"upAxis": "Y", "metersPerUnit": 0.5, "timeCodesPerSecond": 30.0, "startTimeCode": 0.0,
                "endTimeCode": 10.0}
    with AnimationWriter(folder / "rig.usda", metadata=metadata) as writer:
        writer.add(sd.TriangleMesh(cage.vertices, cage.triangles), 0.0)
        for frame, vertices in poses:
            writer.add(sd.TriangleMesh(vertices, cage.triangles), frame + 0.5 * (frame == 3))
    write_usd(folder / "scan.usdc", sd.PointCloud(scan.points, normals=scan.normals,
                                                  attributes={"intensity": scan.attributes["intensity"]}),
              metadata={"upAxis": "Z", "metersPerUnit": 1.0})     # units and up axis: the input's
    records = list(animate(str(folder / "scan.usdc"), str(folder / "out.usda"), str(folder / "rig.usda"),
                           cage=str(folder / "rig.usda"), prim="/Geometry", frames="1-4", device=engine,
                           progress=False))
    assert [r.time for r in records] == [1.0, 2.0, 3.5]
    stage = Usd.Stage.Open(str(folder / "out.usda"))
    assert (UsdGeom.GetStageUpAxis(stage), UsdGeom.GetStageMetersPerUnit(stage)) == ("Z", 1.0)
    assert (stage.GetTimeCodesPerSecond(), stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (30, 0, 10)
    rest = sd.Cage.load(folder / "rig.usda", time=0)
    for frame, vertices in poses:
        time = frame + 0.5 * (frame == 3)
        expected = sd.deform(sd.read(folder / "scan.usdc"), rest, sd.Cage.load(folder / "rig.usda", time=time).vertices,
                             device=engine, progress=False)
        got = sd.read(folder / "out.usda", time=time)
        np.testing.assert_allclose(got.points, expected.points, atol=1e-5)
        np.testing.assert_array_equal(got.attributes["intensity"], scan.attributes["intensity"])
    with pytest.raises(ValueError, match="time code 3.5 is not a whole frame"):
        list(animate(str(folder / "scan.usdc"), str(folder / "o_####.ply"), str(folder / "rig.usda"),
                     cage=str(folder / "rig.usda"), device=engine, progress=False))


def test_inside_test_box_states_kept_across_calls():
    pytest.importorskip("pyopenvdb")
    from spacedeform.datasets import fog_sphere, volume_cage
    from spacedeform.deformation.volume.inside import inside_rest_cage
    from spacedeform.deformation.volume.transform import IndexTransform
    from spacedeform.mesh.queries import inside_cage

    grid = fog_sphere(0.6, 0.1)
    cage = sd.Cage(*volume_cage(grid, 1))
    transform = IndexTransform(grid)
    rng = np.random.default_rng(5)
    boxes = {}
    for call in range(3):     # overlapping point sets: later calls find most boxes classified
        points = rng.uniform(-14, 14, (8_000, 3)) + call
        inside, tested = inside_rest_cage(points, cage, transform.to_world, transform.to_index, boxes)
        np.testing.assert_array_equal(inside, inside_cage(transform.to_world(points), cage))
        assert tested == inside_rest_cage(points, cage, transform.to_world, transform.to_index)[1]   # as without
    assert set(boxes) == {32, 8, 4} and all(len(keys) == len(states) for keys, states in boxes.values())
