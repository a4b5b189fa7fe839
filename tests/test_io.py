"""Reading and writing geometry files: round trips, quirks, real files, errors, atomicity."""
import os

import numpy as np
import pytest
from conftest import shared_data

import spacedeform.io as sio
from spacedeform.geometry import GeometryError, PointCloud, PolygonSoup, TriangleMesh
from spacedeform.io import GeometryFileError, atomic_output
from spacedeform.io.lzf import lzf_decompress


def rng(seed=0):
    return np.random.default_rng(seed)


def attrs_equal(a, b):
    assert list(a) == list(b)
    for key in a:
        assert a[key].dtype == b[key].dtype, key
        assert a[key].shape == b[key].shape, key
        assert a[key].tobytes() == b[key].tobytes(), key


def cube_mesh(with_normals=False):
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0],
                  [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], dtype=float) + 0.1
    quads = np.array([[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [2, 3, 7, 6],
                      [1, 2, 6, 5], [0, 4, 7, 3]])
    return TriangleMesh(v, faces=quads, normals=(v - 0.6) if with_normals else None)


def lzf_compress(data):
    """Small greedy LZF compressor (tests only), producing literals and back-references."""
    out, lit, table, i, n = bytearray(), bytearray(), {}, 0, len(data)

    def flush():
        while lit:
            chunk = lit[:32]
            out.append(len(chunk) - 1)
            out.extend(chunk)
            del lit[:32]

    while i < n:
        if i + 2 < n:
            key = data[i:i + 3]
            ref = table.get(key)
            table[key] = i
            if ref is not None and i - ref - 1 < 8192:
                off, length, top = i - ref - 1, 3, min(264, n - i)
                while length < top and data[ref + length] == data[i + length]:
                    length += 1
                flush()
                code = length - 2
                if code < 7:
                    out.append((code << 5) | (off >> 8))
                else:
                    out.extend([(7 << 5) | (off >> 8), code - 7])
                out.append(off & 0xFF)
                i += length
                continue
        lit.append(data[i])
        i += 1
    flush()
    return bytes(out)


# ----------------------------------------------------------------------------- round trips

def sample_cloud(n=200, seed=0, normals=True):
    r = rng(seed)
    pts = r.normal(size=(n, 3)) * 10
    nrm = r.normal(size=(n, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    attributes = {
        "intensity": r.integers(0, 65535, n).astype(np.uint16),
        "label": r.integers(-100, 100, n).astype(np.int32),
        "confidence": r.random(n).astype(np.float32),
        "flag": r.integers(0, 2, n).astype(np.uint8),
    }
    return PointCloud(pts, normals=nrm if normals else None, attributes=attributes)


@pytest.mark.parametrize("text,byte_order", [(False, "<"), (False, ">"), (True, "=")])
def test_ply_point_cloud_round_trip(tmp_path, text, byte_order):
    cloud = sample_cloud()
    path = tmp_path / "a.PLY"
    sio.write(path, cloud)
    back = sio.read(path)
    assert isinstance(back, PointCloud)
    assert np.array_equal(back.points, cloud.points)
    assert np.array_equal(back.normals, cloud.normals)
    attrs_equal(back.attributes, cloud.attributes)
    # a file in another encoding keeps its encoding, types and comments when written back
    import plyfile
    ply = plyfile.PlyData.read(str(path))
    ply.text, ply.byte_order = text, byte_order
    ply.comments = ["made by a scanner", "second comment"]
    ply.write(str(tmp_path / "b.ply"))
    first = sio.read(tmp_path / "b.ply")
    sio.write(tmp_path / "c.ply", first)
    again = plyfile.PlyData.read(str(tmp_path / "c.ply"))
    assert again.text == text and again.comments == ["made by a scanner", "second comment"]
    assert [p.name for p in again["vertex"].properties] == \
        [p.name for p in ply["vertex"].properties]
    second = sio.read(tmp_path / "c.ply")
    assert np.array_equal(second.points, cloud.points)
    for key in cloud.attributes:
        assert np.array_equal(second.attributes[key], cloud.attributes[key])
        assert second.attributes[key].dtype.newbyteorder("=") == \
            cloud.attributes[key].dtype.newbyteorder("=")


def test_ply_float32_file_keeps_its_types(tmp_path):
    import plyfile
    r = rng(1)
    data = np.zeros(30, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("red", "u1"),
                               ("green", "u1"), ("blue", "u1"), ("scalar_t", "f8")])
    for name in ("x", "y", "z"):
        data[name] = r.normal(size=30)
    data["red"] = r.integers(0, 255, 30)
    data["scalar_t"] = r.random(30)
    plyfile.PlyData([plyfile.PlyElement.describe(data, "vertex")],
                    comments=["hello"]).write(str(tmp_path / "a.ply"))
    cloud = sio.read(tmp_path / "a.ply")
    assert list(cloud.attributes) == ["red", "green", "blue", "scalar_t"]
    sio.write(tmp_path / "b.ply", cloud)
    assert (tmp_path / "a.ply").read_bytes() == (tmp_path / "b.ply").read_bytes()


def test_ply_mesh_round_trip_with_polygons_and_face_properties(tmp_path):
    mesh = cube_mesh(with_normals=True)
    mesh = TriangleMesh(mesh.vertices, faces=[*mesh.faces[:5], [0, 4, 3]] +
                        [[4, 7, 3]], normals=mesh.normals,
                        vertex_attributes={"quality": np.arange(8, dtype=np.float32)},
                        face_attributes={"material": np.arange(7, dtype=np.uint8)})
    sio.write(tmp_path / "m.ply", mesh)
    back = sio.read(tmp_path / "m.ply")
    assert isinstance(back, TriangleMesh)
    assert np.array_equal(back.vertices, mesh.vertices)
    assert np.array_equal(back.triangles, mesh.triangles)
    assert [list(f) for f in back.faces] == [list(f) for f in mesh.faces]
    assert back.triangulated == 5
    attrs_equal(back.vertex_attributes, mesh.vertex_attributes)
    attrs_equal(back.face_attributes, mesh.face_attributes)
    soup = sio.read(tmp_path / "m.ply", kind="soup")
    assert isinstance(soup, PolygonSoup) and soup.corners.shape == (12, 3, 3)


def test_pcd_binary_round_trip(tmp_path):
    cloud = sample_cloud(seed=2)
    rgb = rng(3).integers(0, 2 ** 24, 200).astype(np.uint32).view(np.float32)
    cloud.attributes["rgb"] = rgb
    cloud.attributes["hist"] = rng(4).random((200, 4)).astype(np.float64)
    sio.write(tmp_path / "a.pcd", cloud)
    assert b"DATA binary" in (tmp_path / "a.pcd").read_bytes()[:400]
    back = sio.read(tmp_path / "a.pcd")
    assert np.array_equal(back.points, cloud.points)
    assert np.array_equal(back.normals.astype(np.float32), cloud.normals.astype(np.float32))
    attrs_equal(back.attributes, cloud.attributes)


def _pcd_table(n, seed=5):
    r = rng(seed)
    dtype = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgb", "<f4"),
                      ("label", "<u4"), ("_", "<u1", (3,)), ("_1", "<u1"),
                      ("normal_x", "<f4"), ("normal_y", "<f4"), ("normal_z", "<f4"),
                      ("sig", "<i2", (2,))])
    t = np.zeros(n, dtype)
    for name in ("x", "y", "z", "normal_x", "normal_y", "normal_z"):
        t[name] = r.normal(size=n)
    t["rgb"] = r.integers(0, 2 ** 32, n, dtype=np.uint64).astype(np.uint32).view(np.float32)
    t["rgb"][:3] = np.array([0x7FC00001, 0xFFFFFFFF, 0x00FF00FF], np.uint32).view(np.float32)
    t["label"] = np.repeat(np.arange(n // 10 + 1), 10)[:n]  # repetitive: LZF back-references
    t["sig"] = r.integers(-300, 300, (n, 2))
    return t


PCD_HEADER = ("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
              "FIELDS x y z rgb label _ _ normal_x normal_y normal_z sig\n"
              "SIZE 4 4 4 4 4 1 1 4 4 4 2\nTYPE F F F F U U U F F F I\n"
              "COUNT 1 1 1 1 1 3 1 1 1 1 2\nWIDTH {w}\nHEIGHT {h}\n"
              "VIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {mode}\n")


def _check_pcd_table(cloud, t):
    assert np.array_equal(cloud.points, np.column_stack([t["x"], t["y"], t["z"]]))
    assert cloud.attributes["rgb"].dtype == np.float32
    assert cloud.attributes["rgb"].tobytes() == t["rgb"].tobytes()  # packed bits intact
    assert cloud.attributes["label"].dtype == np.uint32
    assert np.array_equal(cloud.attributes["label"], t["label"])
    assert cloud.attributes["_"].shape == (len(t), 3)
    assert cloud.attributes["sig"].dtype == np.int16 and cloud.attributes["sig"].shape[1] == 2
    assert np.array_equal(cloud.attributes["sig"], t["sig"])
    assert np.array_equal(cloud.normals[:, 0], t["normal_x"].astype(np.float64))


def test_pcd_binary_compressed_and_ascii(tmp_path):
    n = 300
    t = _pcd_table(n)
    soa = b"".join(np.ascontiguousarray(t[name]).tobytes() for name in t.dtype.names)
    packed = lzf_compress(soa)
    assert len(packed) < len(soa)
    body = np.array([len(packed), len(soa)], "<u4").tobytes() + packed
    head = PCD_HEADER.format(w=30, h=10, n=n, mode="binary_compressed").encode()
    (tmp_path / "c.pcd").write_bytes(head + body)
    cloud = sio.read(tmp_path / "c.pcd")
    _check_pcd_table(cloud, t)
    # written back (binary): same fields, names, organisation
    sio.write(tmp_path / "d.pcd", cloud)
    text = (tmp_path / "d.pcd").read_bytes()[:600].decode("ascii", "replace")
    assert "FIELDS x y z rgb label _ _ normal_x normal_y normal_z sig" in text
    assert "WIDTH 30" in text and "HEIGHT 10" in text
    _check_pcd_table(sio.read(tmp_path / "d.pcd"), t)
    # and the uncompressed binary form of the same table
    (tmp_path / "e.pcd").write_bytes(
        PCD_HEADER.format(w=n, h=1, n=n, mode="binary").encode() + t.tobytes())
    _check_pcd_table(sio.read(tmp_path / "e.pcd"), t)
    # ascii (without the packed rgb, whose text form is not bit-exact)
    lines = [f"{a} {b} {c} {d}" for a, b, c, d in zip(t["x"].tolist(), t["y"].tolist(),
                                                        t["z"].tolist(), t["label"].tolist())]
    ascii_head = ("VERSION 0.7\nFIELDS x y z label\nSIZE 4 4 4 4\nTYPE F F F U\nCOUNT 1 1 1 1\n"
                  f"WIDTH {n}\nHEIGHT 1\nPOINTS {n}\nDATA ascii\n")
    (tmp_path / "f.pcd").write_text(ascii_head + "\n".join(lines) + "\n")
    f = sio.read(tmp_path / "f.pcd")
    assert np.array_equal(f.points.astype(np.float32),
                          np.column_stack([t["x"], t["y"], t["z"]]))
    assert np.array_equal(f.attributes["label"], t["label"])


def test_lzf_overlapping_back_reference():
    # literal "ab", then a back-reference of length 6 at distance 2 -> "abababab"
    data = bytes([1]) + b"ab" + bytes([(4 << 5) | 0, 1])
    assert lzf_decompress(data, 8) == b"abababab"
    with pytest.raises(ValueError):
        lzf_decompress(data[:-1], 8)
    with pytest.raises(ValueError):
        lzf_decompress(data, 9)
    blob = bytes(rng(6).integers(0, 4, 5000).astype(np.uint8)) * 3
    assert lzf_decompress(lzf_compress(blob), len(blob)) == blob


def test_xyz_round_trips(tmp_path):
    r = rng(7)
    pts = r.normal(size=(50, 3)) * 1e3
    cloud = PointCloud(pts, attributes={"extra": r.normal(size=(50, 2))})
    sio.write(tmp_path / "a.XYZ", cloud)
    back = sio.read(tmp_path / "a.XYZ")
    assert np.array_equal(back.points, pts) and back.normals is None
    attrs_equal(back.attributes, cloud.attributes)
    nrm = r.normal(size=(50, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    sio.write(tmp_path / "b.xyz", PointCloud(pts, normals=nrm))
    back = sio.read(tmp_path / "b.xyz")
    assert np.array_equal(back.normals, nrm) and back.attributes == {}
    # six columns that are not unit vectors: an attribute, not normals
    (tmp_path / "c.xyz").write_text("# comment\n1 2 3 255 0 0\r\n4,5,6,0,255,0\n\n")
    c = sio.read(tmp_path / "c.xyz")
    assert c.normals is None and c.attributes["extra"].tolist() == [[255, 0, 0], [0, 255, 0]]


def test_obj_round_trip_and_statements(tmp_path):
    r = rng(8)
    mesh = cube_mesh(with_normals=True)
    colored = TriangleMesh(mesh.vertices + r.normal(size=(8, 3)) * 1e-3, faces=mesh.faces,
                           normals=mesh.normals,
                           vertex_attributes={"color": r.random((8, 3))})
    sio.write(tmp_path / "a.obj", colored)
    back = sio.read(tmp_path / "a.obj")
    assert np.array_equal(back.vertices, colored.vertices)
    assert np.array_equal(back.faces, colored.faces) and back.triangulated == 6
    attrs_equal(back.vertex_attributes, colored.vertex_attributes)
    assert np.allclose(back.normals, colored.normals / np.linalg.norm(colored.normals, axis=1,
                                                                     keepdims=True))


OBJ_QUIRKS = (
    "# exported\r\n"
    "mtllib m.mtl\r\n"
    "o thing\r\n"
    "v 0 0 0   \r\n"
    "v 1 0 0\r\n"
    "v 1 1 0 \t\r\n"
    "v 0 1 0\r\n"
    "v 0 0 1\r\n"
    "vt 0 0\r\nvt 1 0\r\nvt 1 1\r\nvt 0 1\r\n"
    "vn 0 0 -1\r\nvn 0 0 1\r\n"
    "g side\r\n"
    "usemtl red\r\n"
    "s off\r\n"
    "f 1/1/1 4/4/1 3/3/1 2/2/1   \r\n"   # quad, a/t/n
    "f 1//2 2//2 5//2\r\n"               # a//n
    "f -4/-3 -3/-2 -1/-1\r\n"            # negative (relative) a/t: vertices 2 3 5
    "usemtl blue\r\n"
    "f 3 4 5 \r\n"                       # plain
    "f 1 2 3 4 5\r\n"                    # pentagon
)


def test_obj_quirks(tmp_path):
    path = tmp_path / "q.obj"
    path.write_bytes(OBJ_QUIRKS.encode())
    mesh = sio.read(path)
    assert mesh.vertices.shape == (5, 3)
    assert [list(f) for f in mesh.faces] == [[0, 3, 2, 1], [0, 1, 4], [1, 2, 4], [2, 3, 4],
                                             [0, 1, 2, 3, 4]]
    assert mesh.triangulated == 2
    assert mesh.triangles.tolist() == [[0, 3, 2], [0, 2, 1], [0, 1, 4], [1, 2, 4], [2, 3, 4],
                                       [0, 1, 2], [0, 2, 3], [0, 3, 4]]
    assert mesh.normals is not None and np.allclose(mesh.normals[3], [0, 0, -1])
    sio.write(tmp_path / "r.obj", mesh)
    text = (tmp_path / "r.obj").read_text()
    assert "mtllib m.mtl" in text and "usemtl blue" in text and "g side" in text
    assert text.index("usemtl red") < text.index("f 1/") < text.index("usemtl blue")
    again = sio.read(tmp_path / "r.obj")
    assert [list(f) for f in again.faces] == [list(f) for f in mesh.faces]
    assert np.array_equal(again.vertices, mesh.vertices)
    assert again.triangulated == 2
    assert np.array_equal(again.source["texcoords"], mesh.source["texcoords"])
    assert again.source["face_texcoords"] == mesh.source["face_texcoords"]


def test_off_variants(tmp_path):
    (tmp_path / "a.off").write_text(
        "COFF\n# comment\n4 2 0\n0 0 0 255 0 0 255\n1 0 0 0 255 0 255\n1 1 0 0 0 255 255\n"
        "0 1 0 9 9 9 255 # trailing comment\n3 0 1 2 0.5 0.5 0.5\n3 0 2 3 1 1 1\n")
    mesh = sio.read(tmp_path / "a.off")
    assert mesh.vertex_attributes["color"].shape == (4, 4)
    assert mesh.face_attributes["color"].tolist() == [[0.5, 0.5, 0.5], [1, 1, 1]]
    sio.write(tmp_path / "b.off", mesh)
    back = sio.read(tmp_path / "b.off")
    assert np.array_equal(back.vertices, mesh.vertices)
    attrs_equal(back.vertex_attributes, mesh.vertex_attributes)
    attrs_equal(back.face_attributes, mesh.face_attributes)
    (tmp_path / "n.off").write_text("NOFF 3 1 0\n0 0 0 0 0 1\n1 0 0 0 0 1\n0 1 0 0 0 1\n"
                                    "3 0 1 2\n")
    assert np.array_equal(sio.read(tmp_path / "n.off").normals[:, 2], [1, 1, 1])
    quads = cube_mesh(with_normals=True)
    sio.write(tmp_path / "c.off", quads)
    c = sio.read(tmp_path / "c.off")
    assert np.array_equal(c.faces, quads.faces) and c.triangulated == 6
    assert np.allclose(c.normals, quads.normals)


def test_stl_binary_round_trip_and_ascii(tmp_path):
    r = rng(9)
    corners = r.normal(size=(20, 3, 3)).astype(np.float32).astype(np.float64)
    corners[1] = corners[0]  # duplicated, non-manifold: fine
    soup = PolygonSoup(corners)
    sio.write(tmp_path / "a.stl", soup)
    assert (tmp_path / "a.stl").stat().st_size == 84 + 50 * 20
    back = sio.read(tmp_path / "a.stl")
    assert np.array_equal(back.corners, corners)
    from spacedeform.io.stl import RECORD
    stored = np.frombuffer((tmp_path / "a.stl").read_bytes(), RECORD, 20, 84)["normal"]
    assert np.allclose(stored, soup.face_normals, atol=1e-6)
    lines = ["solid demo"]
    for tri in corners[:3]:
        lines += ["  facet normal 0 0 0", "    outer loop"]
        lines += [f"      vertex {x!r} {y!r} {z!r}" for x, y, z in tri.tolist()]
        lines += ["    endloop", "  endfacet"]
    lines.append("endsolid demo")
    (tmp_path / "b.stl").write_text("\r\n".join(lines))
    assert np.array_equal(sio.read(tmp_path / "b.stl").corners, corners[:3])
    welded = sio.read(tmp_path / "a.stl", kind="mesh")
    assert isinstance(welded, TriangleMesh)
    assert np.array_equal(welded.vertices[welded.triangles], corners)
    sio.write(tmp_path / "m.stl", cube_mesh())
    assert sio.read(tmp_path / "m.stl").corners.shape == (12, 3, 3)


def test_las_fresh_cloud_round_trip(tmp_path):
    cloud = sample_cloud(seed=10)
    sio.write(tmp_path / "a.las", cloud)
    back = sio.read(tmp_path / "a.las")
    assert np.allclose(back.points, cloud.points, atol=1e-6)
    assert np.array_equal(back.attributes["intensity"], cloud.attributes["intensity"])
    for key in ("label", "confidence", "flag"):
        assert back.attributes[key].dtype == cloud.attributes[key].dtype
        assert np.array_equal(back.attributes[key], cloud.attributes[key])
    assert np.array_equal(back.attributes["normal_x"], cloud.normals[:, 0])


# ----------------------------------------------------------------------------- real files

@pytest.mark.parametrize("ext", ["las", "laz"])
def test_autzen_round_trip_bit_for_bit(tmp_path, ext):
    import laspy
    path = shared_data(f"pointclouds/autzen_trim.{ext}")
    cloud = sio.read(path)
    assert len(cloud) == 110000
    assert cloud.points[:, 0].min() == pytest.approx(636001.76, abs=0.01)
    assert cloud.points[:, 2].max() == pytest.approx(520.51, abs=0.01)
    assert {"intensity", "classification", "gps_time", "red", "return_number"} <= \
        set(cloud.attributes)
    out = tmp_path / f"out.{ext}"
    sio.write(out, cloud)
    a, b = laspy.read(str(path)), laspy.read(str(out))
    assert a.points.array.dtype == b.points.array.dtype
    assert a.points.array.tobytes() == b.points.array.tobytes()
    assert b.header.version == a.header.version
    assert b.header.point_format.id == a.header.point_format.id
    assert np.array_equal(b.header.scales, a.header.scales)
    assert np.array_equal(b.header.offsets, a.header.offsets)
    assert [v.record_id for v in b.header.vlrs] == [v.record_id for v in a.header.vlrs]
    assert [bytes(v.record_data_bytes()) for v in b.header.vlrs] == \
        [bytes(v.record_data_bytes()) for v in a.header.vlrs]
    again = sio.read(out)
    assert np.array_equal(again.points, cloud.points)
    attrs_equal(again.attributes, cloud.attributes)
    # moved points are re-quantised with the header's scales and offsets
    moved = cloud.moved(cloud.points + [0.25, -0.5, 1.0])
    sio.write(tmp_path / f"moved.{ext}", moved)
    m = sio.read(tmp_path / f"moved.{ext}")
    assert np.abs(m.points - moved.points).max() <= 0.5 * a.header.scales.max() + 1e-9
    attrs_equal(m.attributes, cloud.attributes)
    with pytest.raises(GeometryError, match="int32"):
        sio.write(tmp_path / f"far.{ext}", cloud.moved(cloud.points * 1e5))
    assert not (tmp_path / f"far.{ext}").exists()


def test_las_and_laz_agree():
    a = sio.read(shared_data("pointclouds/autzen_trim.las"))
    b = sio.read(shared_data("pointclouds/autzen_trim.laz"))
    assert np.array_equal(a.points, b.points)


def test_bunny_pcd():
    cloud = sio.read(shared_data("pointclouds/bunny.pcd"))
    assert cloud.points.shape == (397, 3)
    assert np.isfinite(cloud.points).all()


@pytest.mark.parametrize("name,nv,nf", [
    ("cages-mvc-horse/Horse_2_Cage.obj", 144, 284),
    ("cages-mvc-horse/Horse_2.obj", 2400, 4796),
    ("cages-gc-bar/bar_model_3d.obj", 386, 768),
    ("cages-gc-bar/bar_cage_3d.obj", 8, 12),
    ("cages-gc-bar/bar_cage_3d_deformed.obj", 8, 12),
    ("cages-tri-misc/bunny-cage-robust.obj", 252, 500),
    ("cages-tri-misc/hand_bones_bounding-proxy.obj", 342, 680),
    ("cages-tri-misc/hand_bones.obj", 5497, 11026),
    ("cages-tri-misc/bunny.obj", 8710, 17416),
    ("scans/bunny_watertight.obj", 34834, 69664),
])
def test_real_obj_counts(tmp_path, name, nv, nf):
    mesh = sio.read(shared_data(name))
    assert mesh.vertices.shape == (nv, 3)
    assert mesh.triangles.shape == (nf, 3)
    assert len(mesh.faces) == nf
    if nv < 1000:
        sio.write(tmp_path / "x.obj", mesh)
        back = sio.read(tmp_path / "x.obj")
        assert np.array_equal(back.vertices, mesh.vertices)
        assert np.array_equal(back.triangles, mesh.triangles)


def test_horse_cage_has_normals():
    mesh = sio.read(shared_data("cages-mvc-horse/Horse_2_Cage.obj"))
    assert mesh.normals is not None
    assert np.allclose(np.linalg.norm(mesh.normals, axis=1), 1.0)


# ----------------------------------------------------------------------------- bad files

def test_unknown_extension_lists_supported(tmp_path):
    (tmp_path / "a.foo").write_text("1 2 3\n")
    with pytest.raises(GeometryFileError, match=r"a\.foo.*\.ply.*\.stl"):
        sio.read(tmp_path / "a.foo")
    with pytest.raises(GeometryFileError, match="supported"):
        sio.write(tmp_path / "b.foo", sample_cloud())
    assert not (tmp_path / "b.foo").exists()
    with pytest.raises(TypeError, match="PointCloud"):
        sio.write(tmp_path / "b.pcd", cube_mesh())


def _truncate(path, keep):
    data = path.read_bytes()
    path.write_bytes(data[:keep])


def test_truncated_binary_files(tmp_path):
    sio.write(tmp_path / "a.ply", sample_cloud())
    sio.write(tmp_path / "a.pcd", sample_cloud())
    sio.write(tmp_path / "a.stl", PolygonSoup(rng().normal(size=(10, 3, 3))))
    sio.write(tmp_path / "a.las", sample_cloud())
    sio.write(tmp_path / "a.laz", sample_cloud())
    for name in ("a.ply", "a.pcd", "a.stl", "a.las", "a.laz"):
        path = tmp_path / name
        _truncate(path, path.stat().st_size - 30)
        with pytest.raises(GeometryFileError, match=name):
            sio.read(path)
    t = _pcd_table(50)
    soa = b"".join(np.ascontiguousarray(t[name]).tobytes() for name in t.dtype.names)
    packed = lzf_compress(soa)
    body = np.array([len(packed), len(soa)], "<u4").tobytes() + packed[:-10]
    (tmp_path / "c.pcd").write_bytes(
        PCD_HEADER.format(w=50, h=1, n=50, mode="binary_compressed").encode() + body)
    with pytest.raises(GeometryFileError, match="truncated"):
        sio.read(tmp_path / "c.pcd")
    (tmp_path / "e.stl").write_bytes(b"\0" * 40)
    with pytest.raises(GeometryFileError, match="truncated"):
        sio.read(tmp_path / "e.stl")


def test_text_format_errors_have_line_numbers(tmp_path):
    cases = {
        "a.obj": ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 4\n", r"line 4.*missing vertex"),
        "b.obj": ("v 0 0 0\nv 1 zero 0\n", r"line 2.*non-numeric.*zero"),
        "c.obj": ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 -4\n", r"line 4"),
        "d.obj": ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1/1 2/1 3/1\n", r"line 4.*texture"),
        "a.off": ("OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 5\n", r"line 6.*missing vertex"),
        "b.off": ("OFF\n4 1 0\n0 0 0\n1 0 0\n0 1 0\n", r"ends after 3 of 4 vertices"),
        "c.off": ("OFF\n3 1 0\n0 0 0\n1 x 0\n0 1 0\n3 0 1 2\n", r"line 4.*non-numeric"),
        "a.xyz": ("1 2 3\n4 5 6\n7 8\n", r"line 3.*2 columns"),
        "b.xyz": ("1 2 3\n4 five 6\n", r"line 2.*'five'"),
        "a.pcd": ("VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 3\n"
                  "HEIGHT 1\nPOINTS 3\nDATA ascii\n1 2 3\n4 5 6\n", r"2 data lines.*3 points"),
        "b.pcd": ("VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 2\n"
                  "HEIGHT 1\nPOINTS 2\nDATA ascii\n1 2 3\n4 q 6\n", r"line 11.*'q'"),
        "a.stl": ("solid x\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 1 0 0\n"
                  "endloop\nendfacet\nendsolid\n", r"line 7.*facet has 2 vertices"),
    }
    for name, (text, pattern) in cases.items():
        (tmp_path / name).write_text(text)
        with pytest.raises(GeometryFileError, match=pattern) as info:
            sio.read(tmp_path / name)
        assert name in str(info.value)


def test_ply_face_indexing_missing_vertex(tmp_path):
    (tmp_path / "a.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
        "property float z\nelement face 1\nproperty list uchar int vertex_indices\n"
        "end_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n")
    with pytest.raises(GeometryFileError, match="a.ply.*vertex 7"):
        sio.read(tmp_path / "a.ply")
    (tmp_path / "b.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
        "property float z\nend_header\n0 0 0\n1 0 0\n")
    with pytest.raises(GeometryFileError, match="b.ply"):
        sio.read(tmp_path / "b.ply")


def test_non_finite_points_in_a_file(tmp_path):
    (tmp_path / "a.xyz").write_text("1 2 3\nnan 0 0\n")
    with pytest.raises(GeometryFileError, match=r"a\.xyz.*non-finite.*indices 1"):
        sio.read(tmp_path / "a.xyz")


# ----------------------------------------------------------------------------- atomicity

def _leftovers(folder, keep):
    return sorted(p.name for p in folder.iterdir() if p.name not in keep)


def test_atomic_output_failure_leaves_nothing(tmp_path):
    target = tmp_path / "t.bin"
    with pytest.raises(RuntimeError):
        with atomic_output(target) as out:
            out.write(b"half")
            raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []
    target.write_bytes(b"original")
    os.chmod(target, 0o640)
    with pytest.raises(RuntimeError):
        with atomic_output(target, "w") as out:
            out.write("half")
            raise RuntimeError("boom")
    assert target.read_bytes() == b"original"
    assert _leftovers(tmp_path, {"t.bin"}) == []
    with atomic_output(target, "w") as out:
        out.write("new")
    assert target.read_text() == "new"
    assert (target.stat().st_mode & 0o777) == 0o640
    assert _leftovers(tmp_path, {"t.bin"}) == []


@pytest.mark.parametrize("ext", ["ply", "pcd", "xyz", "las", "laz", "obj", "off", "stl"])
def test_failed_write_keeps_existing_target(tmp_path, monkeypatch, ext):
    geometry = sample_cloud() if ext in ("ply", "pcd", "xyz", "las", "laz") else cube_mesh()
    target = tmp_path / f"t.{ext}"
    target.write_bytes(b"precious")
    import spacedeform.io.atomic as atomic_module

    real = atomic_module.atomic_output

    from contextlib import contextmanager

    @contextmanager
    def failing(path, mode="wb", **kwargs):
        with real(path, mode, **kwargs) as handle:
            class Exploding:
                def __init__(self, inner):
                    self.inner, self.count = inner, 0

                def write(self, data):  # writes half of the data, then fails
                    self.inner.write(data[: max(1, len(data) // 2)])
                    raise OSError("disk full")

                def __getattr__(self, name):
                    return getattr(self.inner, name)
            yield Exploding(handle)

    module = __import__(f"spacedeform.io.{'las' if ext == 'laz' else ext}",
                        fromlist=["atomic_output"])
    monkeypatch.setattr(module, "atomic_output", failing)
    with pytest.raises(OSError):
        sio.write(target, geometry)
    assert target.read_bytes() == b"precious"
    assert _leftovers(tmp_path, {target.name}) == []
    monkeypatch.undo()
    sio.write(target, geometry)
    assert _leftovers(tmp_path, {target.name}) == []
    assert target.read_bytes() != b"precious"


def test_reading_never_modifies_and_moved_is_writable(tmp_path):
    mesh = cube_mesh(with_normals=True)
    before = mesh.vertices.copy()
    sio.write(tmp_path / "a.obj", mesh)
    moved = sio.read(tmp_path / "a.obj").moved(before * 2)
    sio.write(tmp_path / "b.obj", moved)
    assert np.array_equal(sio.read(tmp_path / "b.obj").vertices, before * 2)
    assert np.array_equal(mesh.vertices, before)


@pytest.mark.parametrize("ext", ["ply", "pcd", "xyz", "las", "laz"])
def test_an_empty_cloud_with_attributes_writes_and_reads_back(tmp_path, ext):
    cloud = PointCloud(np.zeros((0, 3)), normals=np.zeros((0, 3)),
                       attributes={"distortion": np.zeros(0), "vel": np.zeros((0, 3)),
                                   "intensity": np.zeros(0, np.uint16)})
    sio.write(tmp_path / f"empty.{ext}", cloud)
    back = sio.read(tmp_path / f"empty.{ext}")
    assert back.points.shape == (0, 3)
    if ext != "xyz":     # an empty XYZ file has no header to name its columns
        assert "distortion" in back.attributes and "intensity" in back.attributes
