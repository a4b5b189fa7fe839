"""USD in and out (spacedeform.io.usd): meshes, cages, point clouds with primvars, volumes through their
OpenVDB assets, time samples and stage metadata, and the refusal of broken files."""
import numpy as np
import pytest

pxr = pytest.importorskip("pxr")
from pxr import Sdf, Usd, UsdGeom, UsdVol, Vt  # noqa: E402

import spacedeform as sd  # noqa: E402
from spacedeform.datasets import icosphere  # noqa: E402
from spacedeform.io.usd import AnimationWriter, animated_points, stage_metadata, volume_files  # noqa: E402


def mixed_mesh():
    """A cube of 4 quads and 4 triangles (the two end faces split), with per-vertex and per-face attributes."""
    v = np.array([[x, y, z] for z in (0, 1) for y in (0, 1) for x in (0, 1)], dtype=np.float64)
    faces = [np.array(f) for f in ([0, 4, 6, 2], [1, 3, 7, 5], [0, 1, 5, 4], [2, 6, 7, 3],
                                   [0, 2, 3], [0, 3, 1], [4, 5, 7], [4, 7, 6])]
    return sd.TriangleMesh(v, faces=faces, normals=v - 0.5,
                           vertex_attributes={"temperature": np.linspace(0, 1, 8).astype(np.float32),
                                              "label": np.arange(8, dtype=np.uint8),
                                              "displayColor": np.tile([[1.0, 0.5, 0.25]], (8, 1)).astype(np.float32)},
                           face_attributes={"part": np.arange(8, dtype=np.int32)})


def cloud(n=50, seed=0):
    rng = np.random.default_rng(seed)
    normals = rng.normal(size=(n, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return sd.PointCloud(rng.uniform(-1, 1, (n, 3)), normals=normals, attributes={
        "displayColor": rng.uniform(0, 1, (n, 3)).astype(np.float32), "widths": np.full(n, 0.02, np.float32),
        "ids": np.arange(n, dtype=np.int64) * 7, "intensity": rng.uniform(0, 1, n), "class": rng.integers(0, 9, n,
                                                                                                        dtype=np.int32)})


@pytest.mark.parametrize("extension", [".usda", ".usdc", ".usd"])
def test_mesh_round_trip(tmp_path, extension):
    mesh = mixed_mesh()
    path = tmp_path / f"mesh{extension}"
    sd.write(path, mesh)
    stage = Usd.Stage.Open(str(path))          # Usd itself re-opens it
    prim = stage.GetPrimAtPath("/Geometry")
    assert prim.IsA(UsdGeom.Mesh) and stage.GetDefaultPrim() == prim
    assert list(UsdGeom.Mesh(prim).GetFaceVertexCountsAttr().Get()) == [4, 4, 4, 4, 3, 3, 3, 3]
    primvars = UsdGeom.PrimvarsAPI(prim)
    assert primvars.GetPrimvar("part").GetInterpolation() == "uniform"
    assert primvars.GetPrimvar("temperature").GetInterpolation() == "vertex"
    assert primvars.GetPrimvar("displayColor").GetTypeName() == Sdf.ValueTypeNames.Color3fArray
    back = sd.read(path)
    np.testing.assert_allclose(back.vertices, mesh.vertices, atol=1e-7)
    assert [list(f) for f in back.faces] == [list(f) for f in mesh.faces]
    for name, value in mesh.vertex_attributes.items():
        assert back.vertex_attributes[name].dtype == value.dtype and np.array_equal(back.vertex_attributes[name], value)
    assert np.array_equal(back.face_attributes["part"], mesh.face_attributes["part"])
    np.testing.assert_allclose(back.normals, mesh.normals, atol=1e-6)


@pytest.mark.parametrize("extension", [".usda", ".usdc"])
def test_points_round_trip_with_primvars(tmp_path, extension):
    original = cloud()
    path = tmp_path / f"points{extension}"
    sd.write(path, original)
    stage = Usd.Stage.Open(str(path))
    prim = stage.GetPrimAtPath("/Geometry")
    points = UsdGeom.Points(prim)
    assert prim.IsA(UsdGeom.Points)
    assert np.array_equal(np.asarray(points.GetIdsAttr().Get()), original.attributes["ids"])
    assert np.array_equal(np.asarray(points.GetWidthsAttr().Get()), original.attributes["widths"])
    back = sd.read(path)
    np.testing.assert_allclose(back.points, original.points, atol=1e-7)
    np.testing.assert_allclose(back.normals, original.normals, atol=1e-7)
    assert sorted(back.attributes) == sorted(original.attributes)
    for name, value in original.attributes.items():
        assert back.attributes[name].dtype == value.dtype, name
        np.testing.assert_array_equal(back.attributes[name], value)


def authored_stage(path):
    """A stage as a DCC writes one: Z up, metres, 30 time codes per second, frames 1-3, a transform above the
    points, an indexed constant primvar, a token primvar and a relationship."""
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, "Z")
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.SetTimeCodesPerSecond(30)
    stage.SetStartTimeCode(1)
    stage.SetEndTimeCode(3)
    world = UsdGeom.Xform.Define(stage, "/World")
    world.AddTranslateOp().Set((10.0, 0.0, 0.0))
    points = UsdGeom.Points.Define(stage, "/World/scan")
    points.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(np.eye(3, dtype=np.float32)))
    primvars = UsdGeom.PrimvarsAPI(points)
    primvars.CreatePrimvar("opacity", Sdf.ValueTypeNames.FloatArray, "vertex").Set(Vt.FloatArray([0.1, 0.2, 0.3]))
    primvars.CreatePrimvar("tag", Sdf.ValueTypeNames.TokenArray, "constant").Set(Vt.TokenArray(["scan"]))
    indexed = primvars.CreatePrimvar("tint", Sdf.ValueTypeNames.Color3fArray, "vertex")
    indexed.Set(Vt.Vec3fArray([(1, 0, 0), (0, 1, 0)]))
    indexed.SetIndices(Vt.IntArray([0, 1, 1]))
    points.GetPrim().CreateRelationship("material:binding").SetTargets(["/World/looks"])
    stage.GetRootLayer().Save()
    return stage


def test_source_prim_and_stage_metadata_kept(tmp_path):
    authored_stage(tmp_path / "scan.usda")
    scan = sd.read(tmp_path / "scan.usda")
    np.testing.assert_allclose(scan.points, np.eye(3) + [10, 0, 0])      # world space
    np.testing.assert_array_equal(scan.attributes["tint"], [[1, 0, 0], [0, 1, 0], [0, 1, 0]])
    moved = scan.moved(scan.points + [0, 0, 1])
    sd.write(tmp_path / "moved.usdc", moved)
    stage = Usd.Stage.Open(str(tmp_path / "moved.usdc"))
    assert (UsdGeom.GetStageUpAxis(stage), UsdGeom.GetStageMetersPerUnit(stage)) == ("Z", 1.0)
    assert (stage.GetTimeCodesPerSecond(), stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (30, 1, 3)
    prim = stage.GetPrimAtPath("/World/scan")
    world = UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(Usd.TimeCode.Default())
    points = np.asarray(UsdGeom.Points(prim).GetPointsAttr().Get()) @ np.array(world)[:3, :3] + np.array(world)[3, :3]
    np.testing.assert_allclose(points, moved.points, atol=1e-5)
    primvars = UsdGeom.PrimvarsAPI(prim)
    assert list(primvars.GetPrimvar("tag").Get()) == ["scan"]                  # a primvar spacedeform does not read
    assert list(prim.GetRelationship("material:binding").GetTargets()) == [Sdf.Path("/World/looks")]
    np.testing.assert_allclose(primvars.GetPrimvar("opacity").Get(), [0.1, 0.2, 0.3])
    np.testing.assert_array_equal(primvars.GetPrimvar("tint").ComputeFlattened(), scan.attributes["tint"])
    assert stage_metadata(tmp_path / "moved.usdc")["metersPerUnit"] == 1.0


def test_time_samples_written_and_read(tmp_path):
    base = cloud(20)
    path = tmp_path / "anim.usda"
    with AnimationWriter(path, metadata={"timeCodesPerSecond": 25.0}) as writer:
        for frame in (1, 2, 3):
            attributes = dict(base.attributes, speed=np.full(20, float(frame)))
            writer.add(sd.PointCloud(base.points + frame, normals=base.normals, attributes=attributes), frame)
    stage = Usd.Stage.Open(str(path))
    prim = stage.GetPrimAtPath("/Geometry")
    assert UsdGeom.Points(prim).GetPointsAttr().GetTimeSamples() == [1.0, 2.0, 3.0]
    primvars = UsdGeom.PrimvarsAPI(prim)
    assert primvars.GetPrimvar("speed").GetAttr().GetTimeSamples() == [1.0, 2.0, 3.0]     # varies: sampled
    assert primvars.GetPrimvar("intensity").GetAttr().GetTimeSamples() == []             # constant: default only
    assert (stage.GetTimeCodesPerSecond(), stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (25, 1, 3)
    frame = sd.read(path, time=2)
    np.testing.assert_allclose(frame.points, base.points + 2, atol=1e-6)
    np.testing.assert_array_equal(frame.attributes["speed"], np.full(20, 2.0))
    times, points_at = animated_points(path)
    assert times == [1.0, 2.0, 3.0]
    np.testing.assert_allclose(points_at(3), base.points + 3, atol=1e-6)


def test_cage_from_usd_at_a_time(tmp_path):
    vertices, triangles = icosphere(1, 1.3)
    path = tmp_path / "rig.usda"
    with AnimationWriter(path) as writer:
        writer.add(sd.TriangleMesh(vertices, triangles), 0)
        writer.add(sd.TriangleMesh(vertices * 1.5, triangles), 10)
    cage = sd.Cage.load(path, time=10)
    np.testing.assert_allclose(cage.vertices, vertices * 1.5, atol=1e-6)
    assert np.array_equal(cage.triangles, triangles)
    rest = sd.Cage.load(path, prim="/Geometry")       # earliest sample
    np.testing.assert_allclose(rest.vertices, vertices, atol=1e-6)


def test_left_handed_mesh_faces_reversed_and_restored(tmp_path):
    vertices, triangles = icosphere(0, 1.0)
    stage = Usd.Stage.CreateNew(str(tmp_path / "left.usda"))
    mesh = UsdGeom.Mesh.Define(stage, "/cage")
    mesh.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(vertices.astype(np.float32)))
    mesh.GetFaceVertexCountsAttr().Set(Vt.IntArray([3] * len(triangles)))
    mesh.GetFaceVertexIndicesAttr().Set(Vt.IntArray([int(i) for i in triangles[:, ::-1].ravel()]))
    mesh.GetOrientationAttr().Set("leftHanded")
    stage.GetRootLayer().Save()
    cage = sd.Cage.load(tmp_path / "left.usda")          # valid, outward: the reversed faces
    assert np.array_equal(cage.triangles, triangles) and cage.signed_volume() > 0
    sd.write(tmp_path / "again.usda", sd.read(tmp_path / "left.usda"))
    stage = Usd.Stage.Open(str(tmp_path / "again.usda"))
    again = UsdGeom.Mesh(stage.GetPrimAtPath("/cage"))
    assert again.GetOrientationAttr().Get() == "leftHanded"
    assert list(again.GetFaceVertexIndicesAttr().Get()) == [int(i) for i in triangles[:, ::-1].ravel()]


def test_volume_through_openvdb_assets(tmp_path):
    pytest.importorskip("pyopenvdb")
    from spacedeform.datasets import fog_sphere

    for frame, radius in ((1, 0.5), (2, 0.7)):
        sd.write(tmp_path / f"fog_{frame}.vdb", sd.Volume([fog_sphere(radius, 0.1)]))
    stage = Usd.Stage.CreateNew(str(tmp_path / "smoke.usda"))
    volume = UsdVol.Volume.Define(stage, "/smoke")
    field = UsdVol.OpenVDBAsset.Define(stage, "/smoke/density")
    field.GetFieldNameAttr().Set("density")
    for frame in (1, 2):
        field.GetFilePathAttr().Set(Sdf.AssetPath(f"fog_{frame}.vdb"), frame)
    volume.CreateFieldRelationship("density", field.GetPath())
    stage.GetRootLayer().Save()
    read = sd.read(tmp_path / "smoke.usda", time=2)
    expected = sd.read(tmp_path / "fog_2.vdb")["density"]
    assert isinstance(read, sd.Volume) and read.names == ["density"]
    assert read["density"].activeVoxelCount() == expected.activeVoxelCount()
    entries = volume_files(tmp_path / "smoke.usda")
    assert [time for time, _ in entries] == [1.0, 2.0]
    assert [list(files) for _, files in entries] == [[str(tmp_path / "fog_1.vdb")], [str(tmp_path / "fog_2.vdb")]]
    sd.write(tmp_path / "out.usda", read)         # the grids into out.vdb beside it, which a volume prim names
    again = sd.read(tmp_path / "out.usda")
    assert again.source == str(tmp_path / "out.vdb") and again.names == ["density"]
    assert again["density"].activeVoxelCount() == expected.activeVoxelCount()
    written = Usd.Stage.Open(str(tmp_path / "out.usda"))
    field = UsdVol.OpenVDBAsset(written.GetPrimAtPath("/Geometry/density"))
    assert (field.GetFieldClassAttr().Get(), field.GetFieldDataTypeAttr().Get()) == ("fogVolume", "float")
    assert field.GetFilePathAttr().Get().path == "./out.vdb"


def test_broken_and_ambiguous_files_refused(tmp_path):
    sd.write(tmp_path / "good.usdc", cloud())
    data = (tmp_path / "good.usdc").read_bytes()
    (tmp_path / "truncated.usdc").write_bytes(data[:len(data) // 2])
    with pytest.raises(sd.GeometryFileError, match="truncated.usdc: USD cannot open it"):
        sd.read(tmp_path / "truncated.usdc")
    (tmp_path / "wrong.usda").write_text("#usda 1.0\ndef Mesh \"m\" { int[] faceVertexCounts = [3, \n")
    with pytest.raises(sd.GeometryFileError, match="wrong.usda: USD cannot open it"):
        sd.read(tmp_path / "wrong.usda")
    stage = Usd.Stage.CreateNew(str(tmp_path / "two.usda"))
    for name in ("a", "b"):
        UsdGeom.Points.Define(stage, f"/{name}").GetPointsAttr().Set(Vt.Vec3fArray([(0, 0, 0)]))
    UsdGeom.Xform.Define(stage, "/x")
    stage.GetRootLayer().Save()
    with pytest.raises(sd.GeometryFileError, match=r"2 mesh or points or volume prims \(/a, /b\): name one with prim="):
        sd.read(tmp_path / "two.usda")
    assert len(sd.read(tmp_path / "two.usda", prim="/b")) == 1
    with pytest.raises(sd.GeometryFileError, match="has no prim at '/c'"):
        sd.read(tmp_path / "two.usda", prim="/c")
    with pytest.raises(sd.GeometryFileError, match="prim '/x' is a Xform"):
        sd.read(tmp_path / "two.usda", prim="/x")
    sd.write(tmp_path / "cloud.ply", sd.PointCloud(np.zeros((3, 3))))
    with pytest.raises(ValueError, match="prim= and time= apply to USD files"):
        sd.read(tmp_path / "cloud.ply", prim="/a")
    stage = Usd.Stage.CreateNew(str(tmp_path / "bad_faces.usda"))
    mesh = UsdGeom.Mesh.Define(stage, "/m")
    mesh.GetPointsAttr().Set(Vt.Vec3fArray([(0, 0, 0), (1, 0, 0), (0, 1, 0)]))
    mesh.GetFaceVertexCountsAttr().Set(Vt.IntArray([3, 3]))
    mesh.GetFaceVertexIndicesAttr().Set(Vt.IntArray([0, 1, 2]))
    stage.GetRootLayer().Save()
    with pytest.raises(sd.GeometryFileError, match="3 face-vertex indices for face counts summing to 6"):
        sd.read(tmp_path / "bad_faces.usda")
    with pytest.raises(TypeError, match="'scalar-x' is not a valid USD primvar name"):
        sd.write(tmp_path / "bad_name.usda", sd.PointCloud(np.zeros((2, 3)), attributes={"scalar-x": np.zeros(2)}))
    assert not (tmp_path / "bad_name.usda").exists()
    with pytest.raises(FileNotFoundError, match="missing.usd: no such file"):
        list(sd.read_poses(tmp_path / "missing.usd"))
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []   # no scratch left behind
