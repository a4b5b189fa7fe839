"""Streamed deformation of point-cloud files (spacedeform.deformation.streaming, spacedeform.io.chunks):
every format's streamed output against the in-memory read, deform and write, byte for byte; a point's
result independent of its chunk for every method; the CLI's --stream; bad input refused cleanly."""
import filecmp
import os

import laspy
import numpy as np
import pytest

import spacedeform as sd
from spacedeform.cli.main import main
from spacedeform.datasets import posed_cage, synthetic_scan
from spacedeform.deformation.streaming import ChunkDeformer
from spacedeform.io.chunks import chunk_writer, open_chunks

from conftest import concave_cage, ico_cage, inside_points

N = 12_000
CHUNK = 2_777      # cuts the file anywhere: not a lane, engine or LAZ chunk multiple


@pytest.fixture(scope="module")
def scene():
    cage = concave_cage()
    return cage, posed_cage(cage.vertices)


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """The same synthetic scan as LAS 1.2 (extra bytes, a VLR), LAS 1.4 with an EVLR, LAZ, binary PLY
    (normals, colours), binary PCD, big-endian PLY and XYZ."""
    folder = tmp_path_factory.mktemp("stream")
    scan = synthetic_scan(N, seed=3)
    header = laspy.LasHeader(point_format=3, version="1.2")
    header.scales, header.offsets = [0.0005] * 3, [0.5, -0.25, 0.125]
    header.add_extra_dims([laspy.ExtraBytesParams("quality", "u2"), laspy.ExtraBytesParams("normal", "3f4")])
    header.vlrs.append(laspy.VLR("spacedeform", 7, "test record", b"payload" * 9))
    las = laspy.LasData(header)
    las.x, las.y, las.z = scan.points.T
    las.intensity = (scan.attributes["intensity"] * 60000).astype("u2")
    las.red, las.green, las.blue = (scan.attributes[c].astype("u2") * 257 for c in ("red", "green", "blue"))
    las.classification = np.arange(N) % 9
    las.return_number, las.number_of_returns = 1 + np.arange(N) % 3, np.full(N, 3)
    las.gps_time = np.arange(N) * 0.25
    las.quality = (np.arange(N) * 7) % 1000
    las.normal = scan.normals.astype("f4")
    las.write(str(folder / "scan.las"))
    las.write(str(folder / "scan.laz"))
    modern = laspy.LasData(laspy.LasHeader(point_format=6, version="1.4"))
    modern.header.scales, modern.header.offsets = [0.001] * 3, [0.0] * 3
    modern.x, modern.y, modern.z = scan.points.T
    modern.evlrs = laspy.vlrs.vlrlist.VLRList([laspy.VLR("spacedeform", 8, "an evlr", b"extended" * 4)])
    modern.write(str(folder / "modern.las"))
    sd.write(folder / "scan.ply", scan)
    sd.write(folder / "scan.pcd", scan)
    sd.write(folder / "scan.xyz", sd.PointCloud(scan.points, attributes={"intensity": scan.attributes["intensity"]}))
    import plyfile

    table = np.empty(N, [("x", ">f4"), ("y", ">f4"), ("z", ">f4"), ("q", ">u2")])
    table["x"], table["y"], table["z"], table["q"] = *scan.points.T, np.arange(N) % 100
    plyfile.PlyData([plyfile.PlyElement.describe(table, "vertex")], byte_order=">").write(str(folder / "big.ply"))
    return folder


def _in_memory(source, target, cage, posed, method="mvc", **options):
    sd.write(target, sd.deform(sd.read(source), cage, posed, method, progress=False, **options))


@pytest.mark.parametrize("name", ["scan.las", "scan.laz", "modern.las", "scan.ply", "big.ply", "scan.pcd", "scan.xyz"])
def test_streamed_file_is_the_in_memory_file(files, scene, tmp_path, name, engine):
    cage, posed = scene
    reference, streamed = tmp_path / ("reference_" + name), tmp_path / ("streamed_" + name)
    _in_memory(files / name, reference, cage, posed)
    report = sd.deform_file(files / name, streamed, cage, posed, chunk_points=CHUNK, progress=False)
    assert report["points"] == N
    assert filecmp.cmp(reference, streamed, shallow=False), f"{name}: streamed bytes differ from in-memory"


def test_las_keeps_every_dimension_vlr_and_updates_the_header(files, scene, tmp_path, engine):
    cage, posed = scene
    out = tmp_path / "out.laz"
    sd.deform_file(files / "scan.laz", out, cage, posed, chunk_points=CHUNK, progress=False)
    before, after = laspy.read(str(files / "scan.laz")), laspy.read(str(out))
    for name in before.point_format.dimension_names:
        if name not in ("X", "Y", "Z"):
            assert np.array_equal(np.asarray(before[name]), np.asarray(after[name])), name
    assert [v.record_id for v in after.header.vlrs if v.user_id == "spacedeform"] == [7]
    assert after.header.point_count == N
    moved = np.column_stack([after.x, after.y, after.z])
    assert np.allclose(after.header.mins, moved.min(axis=0)) and np.allclose(after.header.maxs, moved.max(axis=0))
    assert not np.allclose(before.header.maxs, after.header.maxs)      # the deformation did move the bounds


def test_format_conversions_keep_the_in_memory_bytes(files, scene, tmp_path, engine):
    """LAS in, PLY / PCD / LAZ out: the streamed writer of another format gives the in-memory bytes."""
    cage, posed = scene
    for target in ("as.ply", "as.pcd", "as.laz", "as.xyz"):
        _in_memory(files / "scan.las", tmp_path / ("ref_" + target), cage, posed)
        sd.deform_file(files / "scan.las", tmp_path / target, cage, posed, chunk_points=CHUNK, progress=False)
        assert filecmp.cmp(tmp_path / ("ref_" + target), tmp_path / target, shallow=False), target


@pytest.mark.parametrize("method, options", [("mvc", {}), ("green", {}), ("pmvc", {"outside": "mvc"}),
                                             ("mvc", {"distortion": True})])
def test_a_point_does_not_depend_on_its_chunk(method, options, engine):
    """Each method (the float64 re-evaluation of flagged points included: points near the cage and far
    away are in the cloud) gives every point the same position whatever chunk holds it."""
    rng = np.random.default_rng(5)
    cage = ico_cage(1)
    posed = cage.vertices * [1.2, 0.9, 1.0] + 0.03 * rng.normal(size=cage.vertices.shape)
    near = cage.vertices[cage.triangles].mean(axis=1) * (1 - 1e-5)
    points = np.vstack([inside_points(cage, 3000, rng), near, rng.uniform(-30, 30, size=(200, 3))])
    if method == "pmvc":
        points = points[np.linalg.norm(points, axis=1) < 1.0]
    distortion = options.pop("distortion", False)
    whole = sd.deform(sd.PointCloud(points), cage, posed, method, progress=False, distortion=distortion, **options)
    deformer = ChunkDeformer(cage, posed, method, distortion=distortion, **options)
    for size in (97, 1000):
        parts = [deformer(sd.PointCloud(points[s:s + size])) for s in range(0, len(points), size)]
        assert np.array_equal(np.vstack([p.points for p in parts]), whole.points), (method, size)
        if distortion:
            assert np.array_equal(np.concatenate([p.attributes["distortion"] for p in parts]),
                                  whole.attributes["distortion"])


def test_harmonic_grid_is_solved_once_and_chunk_independent(engine):
    rng = np.random.default_rng(6)
    cage = ico_cage(1)
    posed = cage.vertices * [1.1, 1.0, 0.9]
    points = inside_points(cage, 2000, rng, shrink=0.9)
    deformer = ChunkDeformer(cage, posed, "harmonic", resolution=16)
    whole = deformer(sd.PointCloud(points))
    grid = deformer._grid
    parts = np.vstack([deformer(sd.PointCloud(points[s:s + 333])).points for s in range(0, len(points), 333)])
    assert deformer._grid is grid                           # one solve for every chunk
    assert np.array_equal(parts, whole.points)
    in_memory = sd.deform(points, cage, posed, "harmonic", resolution=16, progress=False)
    assert np.array_equal(in_memory, whole.points)          # the look-up is the bind's own code


def _outside_points(cage, rng):
    """Points just outside the cage's faces (in its grid's boundary cells) and far away."""
    corners = cage.vertices[cage.triangles]
    normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    normals *= np.sign(cage.signed_volume()) / np.linalg.norm(normals, axis=1, keepdims=True)
    near = corners.mean(axis=1) + 2e-3 * cage.scale * normals
    return np.vstack([near, cage.vertices.mean(axis=0) + rng.uniform(-2, 2, size=(150, 3)) * cage.scale])


@pytest.fixture(scope="module")
def harmonic_files(tmp_path_factory, scene):
    """A scan inside the concave cage with points outside it, as LAS (an extra dimension) and as
    binary PLY (normals: the streamed Jacobians too)."""
    cage, _ = scene
    folder = tmp_path_factory.mktemp("harmonic")
    scan = synthetic_scan(4000, seed=9)
    outside = _outside_points(cage, np.random.default_rng(9))
    points = np.vstack([scan.points, outside])
    normals = np.vstack([scan.normals, np.tile([0.0, 0.0, 1.0], (len(outside), 1))])
    cloud = sd.PointCloud(points, normals=normals, attributes={"intensity": np.arange(len(points), dtype=np.float32)})
    sd.write(folder / "scan.ply", cloud)
    header = laspy.LasHeader(point_format=3, version="1.2")
    header.scales, header.offsets = [0.0005] * 3, [0.5, -0.25, 0.125]
    header.add_extra_dims([laspy.ExtraBytesParams("quality", "u2")])
    las = laspy.LasData(header)
    las.x, las.y, las.z = points.T
    las.quality = np.arange(len(points)) % 1000
    las.write(str(folder / "scan.las"))
    return folder


@pytest.mark.parametrize("outside", ["mvc", "fixed"])
@pytest.mark.parametrize("name", ["scan.las", "scan.ply"])
def test_streamed_harmonic_file_is_the_in_memory_file(harmonic_files, scene, tmp_path, name, outside, engine):
    """Harmonic coordinates streamed through the grid solved once: the in-memory file, byte for byte,
    at chunk sizes that cut anywhere, with points outside the cage (the same winding-number test)."""
    cage, posed = scene
    options = dict(resolution=16, outside=outside)
    reference = tmp_path / ("reference_" + name)
    _in_memory(harmonic_files / name, reference, cage, posed, "harmonic", **options)
    inside = sd.harmonic_coordinates(sd.read(harmonic_files / name).points, cage, progress=False, **options).inside
    assert 100 < (~inside).sum() < len(inside) - 3000       # the file has points on both sides
    for chunk in (613, 2777):
        streamed = tmp_path / f"{chunk}_{name}"
        report = sd.deform_file(harmonic_files / name, streamed, cage, posed, "harmonic", chunk_points=chunk,
                                progress=False, **options)
        assert report["points"] == len(inside)
        assert filecmp.cmp(reference, streamed, shallow=False), f"{name}, chunks of {chunk}: bytes differ"


def test_kept_grid_refuses_another_cage_or_solve(scene):
    cage, posed = scene
    grid = sd.harmonic_coordinates(np.zeros((0, 3)), cage, resolution=8, keep_grid=True, progress=False).grid
    point = cage.vertices.mean(axis=0, keepdims=True)
    with pytest.raises(ValueError, match="resolution=16 differs from the grid's resolution"):
        sd.harmonic_coordinates(point, cage, resolution=16, grid=grid, progress=False)
    with pytest.raises(ValueError, match="another cage"):
        sd.harmonic_coordinates(point, ico_cage(1), resolution=8, grid=grid, progress=False)
    with pytest.raises(TypeError, match="grid must be a HarmonicGrid"):
        sd.harmonic_coordinates(point, cage, resolution=8, grid=grid.values, progress=False)


def test_pcd_missing_points_pass_through_streaming(scene, tmp_path, engine):
    cage, posed = scene
    scan = synthetic_scan(3000, seed=4)
    points = scan.points.copy()
    points[::7] = np.nan
    sd.write(tmp_path / "holes.pcd", sd.PointCloud(points, allow_missing=True,
                                                    attributes={"intensity": scan.attributes["intensity"]}))
    _in_memory(tmp_path / "holes.pcd", tmp_path / "ref.pcd", cage, posed)
    sd.deform_file(tmp_path / "holes.pcd", tmp_path / "out.pcd", cage, posed, chunk_points=500, progress=False)
    assert filecmp.cmp(tmp_path / "ref.pcd", tmp_path / "out.pcd", shallow=False)


def test_e57_scans_with_poses_intensity_and_colour(scene, tmp_path, engine, monkeypatch):
    pye57 = pytest.importorskip("pye57")
    cage, posed = scene
    scan = synthetic_scan(4000, seed=8)
    rotation = np.array([np.cos(0.2), 0.0, 0.0, np.sin(0.2)])        # a quarter-radian turn about z
    e57 = pye57.E57(str(tmp_path / "in.e57"), mode="w")
    for index, rows in enumerate((slice(0, 2500), slice(2500, None))):
        pose = rotation if index else np.array([1.0, 0, 0, 0])
        shift = np.array([0.05 * index, 0, 0])
        world = scan.points[rows]
        matrix = pye57.e57.Quaternion(pose).rotation_matrix
        local = (world - shift) @ matrix
        e57.write_scan_raw({"cartesianX": local[:, 0], "cartesianY": local[:, 1], "cartesianZ": local[:, 2],
                            "intensity": scan.attributes["intensity"][rows].astype("f4"),
                            "colorRed": scan.attributes["red"][rows], "colorGreen": scan.attributes["green"][rows],
                            "colorBlue": scan.attributes["blue"][rows]},
                           name=f"scan {index}", rotation=pose, translation=shift)
    e57.close()
    with open_chunks(tmp_path / "in.e57") as reader:
        assert reader.count == 4000 and len(reader.scans) == 2
        whole = reader.read(0, reader.count)
    monkeypatch.setattr("spacedeform.io.chunks.E57_BLOCK", 700)        # scans read in several blocks
    with open_chunks(tmp_path / "in.e57") as reader:
        blocks = [reader.read(s, min(s + 999, 4000)) for s in range(0, 4000, 999)]
        assert np.array_equal(np.vstack([b.points for b in blocks]), whole.points)
        assert np.array_equal(reader.read(100, 200).points, whole.points[100:200])     # backwards: read again
    assert np.allclose(whole.points, scan.points, atol=1e-5)            # poses applied (pye57 stores float32)
    sd.deform_file(tmp_path / "in.e57", tmp_path / "out.e57", cage, posed, chunk_points=999, progress=False)
    sd.deform_file(tmp_path / "in.e57", tmp_path / "whole.e57", cage, posed, chunk_points=10 ** 6, progress=False)
    expected = sd.deform(whole, cage, posed, progress=False)
    with open_chunks(tmp_path / "out.e57") as reader, open_chunks(tmp_path / "whole.e57") as one:
        back, once = reader.read(0, reader.count), one.read(0, one.count)
    assert np.array_equal(back.points, once.points)                     # chunked = one chunk, bit for bit
    assert np.allclose(back.points, expected.points, atol=1e-5)
    for name in ("intensity", "red", "green", "blue", "scan"):
        assert np.array_equal(back.attributes[name], whole.attributes[name]), name
    sd.write(tmp_path / "cage.obj", sd.TriangleMesh(cage.vertices, cage.triangles))
    sd.write(tmp_path / "posed.obj", sd.TriangleMesh(posed, cage.triangles))
    assert main(["deform", "--cage", str(tmp_path / "cage.obj"), "--posed", str(tmp_path / "posed.obj"), "--quiet",
                 str(tmp_path / "in.e57"), str(tmp_path / "cli.e57")]) == 0          # E57 streams by itself
    with open_chunks(tmp_path / "cli.e57") as reader:
        assert np.array_equal(reader.read(0, reader.count).points, once.points)


def test_cli_stream_matches_cli_in_memory(files, tmp_path, engine):
    cage = concave_cage()
    sd.write(tmp_path / "cage.obj", sd.TriangleMesh(cage.vertices, cage.triangles))
    sd.write(tmp_path / "posed.obj", sd.TriangleMesh(posed_cage(cage.vertices), cage.triangles))
    common = ["deform", "--cage", str(tmp_path / "cage.obj"), "--posed", str(tmp_path / "posed.obj"), "--quiet"]
    assert main(common + [str(files / "scan.laz"), str(tmp_path / "memory.laz")]) == 0
    assert main(common + ["--stream", "--chunk-points", "3000", str(files / "scan.laz"), str(tmp_path / "s.laz")]) == 0
    assert filecmp.cmp(tmp_path / "memory.laz", tmp_path / "s.laz", shallow=False)
    os.makedirs(tmp_path / "tiles")
    for name in ("scan.las", "scan.pcd"):
        os.link(files / name, tmp_path / "tiles" / name)
    assert main(common + [str(tmp_path / "tiles"), str(tmp_path / "tiles_out")]) == 0     # tiles stream by themselves
    for name in ("scan.las", "scan.pcd"):
        _in_memory(files / name, tmp_path / ("ref_" + name), cage, posed_cage(cage.vertices))
        assert filecmp.cmp(tmp_path / ("ref_" + name), tmp_path / "tiles_out" / name, shallow=False)


def test_bad_inputs_are_refused_cleanly(files, scene, tmp_path, capsys):
    cage, posed = scene
    (tmp_path / "ascii.ply").write_text("ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
                                        "property float z\nend_header\n0 0 0\n")
    with pytest.raises(sd.GeometryFileError, match="ascii PLY"):
        sd.deform_file(tmp_path / "ascii.ply", tmp_path / "o.ply", cage, posed)
    truncated = tmp_path / "short.pcd"
    truncated.write_bytes((files / "scan.pcd").read_bytes()[:-100])
    with pytest.raises(sd.GeometryFileError, match="truncated"):
        sd.deform_file(truncated, tmp_path / "o.pcd", cage, posed)
    (tmp_path / "bad.xyz").write_text("0 0 0\n1 1 x\n")
    with pytest.raises(sd.GeometryFileError, match="line 2"):
        sd.deform_file(tmp_path / "bad.xyz", tmp_path / "o.xyz", cage, posed)
    with pytest.raises(sd.GeometryFileError, match="LAS/LAZ input"):
        sd.deform_file(files / "scan.ply", tmp_path / "o.las", cage, posed)
    with pytest.raises(ValueError, match="chunk_points"):
        sd.deform_file(files / "scan.las", tmp_path / "o.las", cage, posed, chunk_points=0)
    assert not [p for p in os.listdir(tmp_path) if p.startswith("o.") or p.startswith(".o.")]   # nothing half-written
    outside = np.array([[50.0, 0, 0]])
    sd.write(tmp_path / "far.pcd", sd.PointCloud(np.vstack([cage.vertices.mean(axis=0), outside])))
    with pytest.raises(ValueError, match="outside"):
        sd.deform_file(tmp_path / "far.pcd", tmp_path / "o.pcd", cage, posed, method="harmonic", resolution=8)
    assert not (tmp_path / "o.pcd").exists()
    code = main(["deform", "--cage", "nope.obj", "--posed", "nope.obj", "--stream", str(tmp_path / "x.las"),
                 str(tmp_path / "y.las")])
    assert code == 1 and "spacedeform: error:" in capsys.readouterr().err


@pytest.mark.parametrize("name", ["empty.xyz", "empty.pcd", "empty.ply"])
def test_empty_clouds_stream_as_in_memory(scene, tmp_path, name):
    cage, posed = scene
    sd.write(tmp_path / name, sd.PointCloud(np.zeros((0, 3))))
    _in_memory(tmp_path / name, tmp_path / ("ref_" + name), cage, posed)
    assert sd.deform_file(tmp_path / name, tmp_path / ("out_" + name), cage, posed)["points"] == 0
    assert filecmp.cmp(tmp_path / ("ref_" + name), tmp_path / ("out_" + name), shallow=False)


def test_a_chunk_larger_than_the_memory_budget_is_refused(files, scene, tmp_path, monkeypatch):
    cage, posed = scene
    monkeypatch.setenv("SPACEDEFORM_MEMORY_LIMIT", "64M")
    with pytest.raises(sd.ResourceError, match="chunk_points"):
        sd.deform_file(files / "scan.las", tmp_path / "o.las", cage, posed, chunk_points=10 ** 7)
    assert os.listdir(tmp_path) == []


def test_chunk_writer_refuses_a_short_output(files, tmp_path):
    with open_chunks(files / "scan.pcd") as reader:
        with pytest.raises(ValueError, match="points written"):
            with chunk_writer(tmp_path / "short.pcd", reader) as write:
                write(reader.read(0, 10))
    assert os.listdir(tmp_path) == []
