"""Tests of spacedeform.mesh.cage: validation of closed triangle cages, orientation, hashing, loading."""
import re
import warnings

import numpy as np
import pytest

import spacedeform as sd
from conftest import shared_data
from spacedeform.mesh.cage import Cage, CageError, validate_cage_file


# --- shapes --------------------------------------------------------------------------------------------
def tetrahedron():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=float)
    t = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    return v, t


CUBE_QUADS = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]


def cube():
    """Unit cube [0,1]^3, vertex index = 4x + 2y + z, 12 outward triangles (2 per quad, quad order)."""
    v = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], dtype=float)
    t = []
    for a, b, c, d in CUBE_QUADS:
        t += [(a, b, c), (a, c, d)]
    return v, np.array(t)


def icosphere(levels=2):
    p = (1 + 5 ** 0.5) / 2
    v = [(-1, p, 0), (1, p, 0), (-1, -p, 0), (1, -p, 0), (0, -1, p), (0, 1, p), (0, -1, -p), (0, 1, -p),
         (p, 0, -1), (p, 0, 1), (-p, 0, -1), (-p, 0, 1)]
    t = [(0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9), (5, 11, 4), (11, 10, 2),
         (10, 7, 6), (7, 1, 8), (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8), (3, 8, 9), (4, 9, 5),
         (2, 4, 11), (6, 2, 10), (8, 6, 7), (9, 8, 1)]
    v = [np.array(x, float) / np.linalg.norm(x) for x in v]
    for _ in range(levels):
        mid = {}

        def m(a, b):
            k = (min(a, b), max(a, b))
            if k not in mid:
                x = v[a] + v[b]
                v.append(x / np.linalg.norm(x))
                mid[k] = len(v) - 1
            return mid[k]

        nt = []
        for a, b, c in t:
            ab, bc, ca = m(a, b), m(b, c), m(c, a)
            nt += [(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)]
        t = nt
    return np.array(v), np.array(t)


def raises(v, t, *patterns):
    with pytest.raises(CageError) as info:
        Cage(v, t)
    msg = str(info.value)
    for pattern in patterns:
        assert re.search(pattern, msg), f"{pattern!r} not in {msg!r}"
    return info.value


# --- valid cages ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("shape, nv, nf", [(tetrahedron, 4, 4), (cube, 8, 12), (icosphere, 162, 320)])
def test_valid_cages(shape, nv, nf):
    v, t = shape()
    cage = Cage(v, t)
    assert cage.vertices.shape == (nv, 3) and cage.vertices.dtype == np.float64
    assert cage.triangles.shape == (nf, 3) and cage.triangles.dtype == np.int64
    assert cage.unreferenced_vertices.size == 0
    assert cage.notes == []
    assert cage.signed_volume() > 0
    assert np.allclose(np.linalg.norm(cage.face_normals(), axis=1), 1)
    assert cage.face_areas().shape == (nf,) and (cage.face_areas() > 0).all()
    text = cage.report()
    assert f"{nv} vertices" in text and f"{nf} triangles" in text
    assert "closed: yes" in text and "Euler characteristic (V - E + F): 2" in text and "genus: 0" in text


def test_cube_geometry():
    cage = Cage(*cube())
    assert np.allclose(cage.centre, 0.5)
    assert cage.scale == pytest.approx(np.sqrt(3) / 2)
    assert cage.signed_volume() == pytest.approx(1.0)
    assert cage.face_areas().sum() == pytest.approx(6.0)
    # outward normals: the face centre minus the cube centre points the same way
    centres = cage.vertices[cage.triangles].mean(axis=1) - 0.5
    assert (np.einsum("ij,ij->i", cage.face_normals(), centres) > 0).all()
    for word in ("bbox", "signed volume: 1", "centre", "scale"):
        assert word in cage.report()


def test_read_only_copies_and_inputs_not_modified():
    v, t = cube()
    v0, t0 = v.copy(), t.copy()
    cage = Cage(v, t)
    assert not cage.vertices.flags.writeable and not cage.triangles.flags.writeable
    with pytest.raises(ValueError):
        cage.vertices[0, 0] = 5
    v[0, 0] = 7
    t[0, 0] = 3
    assert cage.vertices[0, 0] == 0 and cage.triangles[0, 0] == t0[0, 0]
    # oriented() on an inward cage does not flip the caller's array
    v, t = cube()
    t_in = t[:, ::-1].copy()
    t_in0 = t_in.copy()
    Cage.oriented(v, t_in)
    assert np.array_equal(t_in, t_in0) and np.array_equal(v, v0)


def test_accepts_lists_and_int32():
    v, t = tetrahedron()
    cage = Cage(v.tolist(), t.astype(np.int32).tolist())
    assert cage.triangles.dtype == np.int64
    Cage(v.astype(np.float32), t.astype(np.uint16))


def test_unreferenced_vertices_allowed_and_reported():
    v, t = cube()
    v = np.vstack([v, [[5, 5, 5], [6, 6, 6]]])
    cage = Cage(v, t)
    assert cage.unreferenced_vertices.tolist() == [8, 9]
    assert any("2 unreferenced vertices: [8, 9]" in n for n in cage.notes)
    assert "unreferenced" in cage.report()
    assert np.allclose(cage.centre, 0.5)  # the bounding box is the cage's, not the stray points'


# --- failures ------------------------------------------------------------------------------------------
def test_boundary_edges():
    v, t = cube()
    err = raises(v, t[:-1], "not closed", "3 boundary edges", r"\(1, 3\)", r"\(1, 7\)", r"\(3, 7\)")
    assert len(err.problems) == 1


def test_one_flipped_face_is_inconsistent_and_named():
    v, t = cube()
    t[5] = t[5, [0, 2, 1]]
    err = raises(v, t, "inconsistent orientation", r"flipping triangle 5 would fix it")
    assert "inward" not in str(err)
    with pytest.raises(CageError, match="inconsistent orientation"):
        Cage.oriented(v, t)  # only a wholly inward cage is fixed


def test_all_flipped_is_inward_and_oriented_fixes_it():
    v, t = cube()
    raises(v, t[:, ::-1], "inward orientation", "negative", r"Cage\.oriented", "orient=True")
    cage = Cage.oriented(v, t[:, ::-1])
    assert cage.signed_volume() == pytest.approx(1.0)
    assert any("flipped all 12 triangles" in n for n in cage.notes)
    assert Cage.oriented(v, t).notes == []  # an outward cage is left alone
    assert np.array_equal(Cage.oriented(v, t).triangles, t)


def test_two_tetrahedra_sharing_a_vertex():
    v, t = tetrahedron()
    v2 = np.vstack([v, v[1:] * -1])  # second tet mirrored through vertex 0: vertices 0, 4, 5, 6
    t2 = np.array([[0, 4, 5], [0, 6, 4], [0, 5, 6], [4, 6, 5]])
    assert Cage(v2[[0, 4, 5, 6]], np.searchsorted([0, 4, 5, 6], t2)).signed_volume() > 0
    err = raises(v2, np.vstack([t, t2]), "1 non-manifold vertex", r"0 \(2 fans\)")
    assert len(err.problems) == 1


def test_three_faces_on_one_edge():
    v, t = tetrahedron()
    v = np.vstack([v, [[0.5, 0.5, -1]]])
    t = np.vstack([t, [[0, 1, 4]]])  # a fin hanging on edge (0, 1)
    raises(v, t, "non-manifold edge", r"\(0, 1\) in 3 triangles")


def test_nan_vertex():
    v, t = cube()
    v[3, 1] = np.nan
    v[6, 2] = np.inf
    err = raises(v, t, "2 vertices with non-finite coordinates: 3, 6")
    assert len(err.problems) == 1


def test_too_few_vertices():
    raises(np.eye(3), [[0, 1, 2], [0, 2, 1]], "too few vertices: 3")


def test_duplicate_face_either_orientation():
    v, t = cube()
    err = raises(v, np.vstack([t, t[4]]), "1 duplicate triangle", r"12 \(= 4\)")
    assert len(err.problems) == 1
    raises(v, np.vstack([t, t[4, ::-1]]), "1 duplicate triangle", r"12 \(= 4\)")


def test_zero_area_face():
    v, t = tetrahedron()
    v = np.vstack([v, (v[1] + v[2]) / 2])  # vertex 4 on the middle of edge (1, 2)
    # face (0, 2, 1) split at 4, and the hole closed by the flat triangle (2, 1, 4)
    t = np.vstack([t[1:], [[0, 2, 4], [0, 4, 1], [2, 1, 4]]])
    err = raises(v, t, r"1 degenerate triangle \(area <= 1e-12 x scale\^2.*\): 5$")
    assert len(err.problems) == 1


def test_zero_area_face_named():
    v, t = cube()
    v = v.copy()
    v[7] = v[3] + 1e-13 * (v[6] - v[3])  # vertex 7 almost onto vertex 3: triangles (2, 3, 7), (1, 7, 3) flat
    err = raises(v, t, r"2 degenerate triangles \(area <=.*\): 6, 11$")
    assert "repeated" not in str(err)


def test_repeated_index():
    v, t = cube()
    t = np.vstack([t, [[0, 0, 1]]])
    raises(v, t, r"1 degenerate triangle \(repeated vertex index\): 12")


def test_index_out_of_range():
    v, t = cube()
    t[2, 1] = 8
    t[9, 0] = -1
    raises(v, t, r"2 triangles with vertex indices out of range \[0, 8\): 2, 9")


def test_float_triangles():
    v, t = cube()
    raises(v, t.astype(float), "triangles must be integer", "float64")


@pytest.mark.parametrize("v, t, pattern", [
    (np.zeros((8, 2)), np.zeros((4, 3), int), r"vertices must have shape \(V, 3\), got \(8, 2\)"),
    (np.zeros((8, 3)), np.zeros((4, 4), int), r"triangles must have shape \(F, 3\), got \(4, 4\)"),
    ([["a", "b", "c"]] * 4, np.zeros((4, 3), int), "vertices must be"),
    (np.zeros((8, 3)), np.zeros((4, 3), bool), "triangles must be integer"),
    (np.zeros((8, 3), complex), np.zeros((4, 3), int), "vertices must be"),
])
def test_shapes_and_dtypes(v, t, pattern):
    raises(v, t, pattern)


def test_long_lists_are_cut():
    v, t = icosphere(1)
    err = raises(v, t[:-30], "boundary edges", r"\.\.\. \(\d+ more\)")
    assert str(err).count("(") < 20


def test_all_problems_listed_most_basic_first():
    v, t = cube()
    v[2] = np.nan
    t = np.vstack([t[:-1], t[0]])  # a hole and a duplicate
    err = raises(v, t, "3 problems")
    assert [p.split(" ")[1] for p in err.problems[:2]] == ["vertex", "duplicate"]
    assert err.problems[2].startswith("not closed")


def test_flip_suggestion_names_the_flipped_faces():
    v, t = icosphere(1)
    rng = np.random.default_rng(3)
    bad = np.sort(rng.choice(len(t), 5, replace=False))
    t2 = t.copy()
    t2[bad] = t2[bad][:, [0, 2, 1]]
    err = raises(v, t2, "inconsistent orientation")
    m = re.search(r"flipping these 5 triangles ([\d, ]+) would fix it", str(err))
    assert m and [int(x) for x in m.group(1).split(", ")] == bad.tolist()


def test_error_is_value_error():
    assert issubclass(CageError, ValueError)


# --- posed vertices ------------------------------------------------------------------------------------
def test_posed_vertices():
    v, t = cube()
    rest = Cage(v, t)
    moved = v * 2 + 1
    out = rest.posed_vertices(moved)
    assert out.dtype == np.float64 and np.array_equal(out, moved)
    out[0] = 99  # a new array
    assert rest.posed_vertices(Cage(moved, t))[0, 0] == 1
    assert rest.posed_vertices(moved.tolist()).shape == (8, 3)


def test_posed_vertices_refusals():
    v, t = cube()
    rest = Cage(v, t)
    with pytest.raises(CageError, match="posed cage has 9 vertices, the rest cage has 8"):
        rest.posed_vertices(np.vstack([v, [[2, 2, 2]]]))
    with pytest.raises(CageError, match="posed cage has 9 vertices, the rest cage has 8"):
        rest.posed_vertices(Cage(np.vstack([v, [[2, 2, 2]]]), t))
    with pytest.raises(CageError, match=r"shape \(8, 3\)"):
        rest.posed_vertices(v[:, :2])
    bad = v.copy()
    bad[[2, 5], 0] = np.nan
    with pytest.raises(CageError, match="non-finite coordinates: 2, 5"):
        rest.posed_vertices(bad)
    other = t.copy()
    other[[0, 1]] = [[0, 1, 2], [1, 3, 2]]  # same quad split the other way
    with pytest.raises(CageError, match="different triangles.*0, 1"):
        rest.posed_vertices(Cage(v, other))


# --- hash ----------------------------------------------------------------------------------------------
def test_hash_stable_and_sensitive():
    v, t = cube()
    h = Cage(v, t).hash()
    assert re.fullmatch(r"[0-9a-f]{64}", h)
    assert Cage(v.tolist(), t.astype(np.int32)).hash() == h
    assert Cage(v.astype(">f8"), t.astype(">i8")).hash() == h  # byte order does not matter
    import hashlib
    assert h == hashlib.sha256(v.astype("<f8").tobytes() + t.astype("<i8").tobytes()).hexdigest()
    w = v.copy()
    w[3, 2] += 1e-9
    assert Cage(w, t).hash() != h
    assert Cage(v, np.roll(t, 1, axis=1)).hash() != h  # a different (but equivalent) face encoding


# --- files ---------------------------------------------------------------------------------------------
CUBE_OBJ_V = "".join(f"v {x} {y} {z}\n" for x in (0, 1) for y in (0, 1) for z in (0, 1))


def write(tmp_path, name, text, newline="\n"):
    path = tmp_path / name
    path.write_bytes(text.replace("\n", newline).encode())
    return path


def test_load_quads_warns_and_notes(tmp_path):
    faces = "".join("f " + " ".join(str(i + 1) for i in q) + "\n" for q in CUBE_QUADS)
    path = write(tmp_path, "cube.obj", CUBE_OBJ_V + faces)
    with pytest.warns(UserWarning, match="triangulated 6 quads into 12 triangles"):
        cage = Cage.load(path)
    assert cage.triangles.shape == (12, 3)
    assert cage.signed_volume() == pytest.approx(1.0)
    assert any("triangulated 6 quads into 12 triangles" in n for n in cage.notes)
    ok, text = validate_cage_file(path)
    assert ok and "triangulated 6 quads into 12 triangles" in text


def test_load_pentagon_and_triangles_mixed(tmp_path):
    # a pentagonal prism: two pentagons (split into 3 triangles each) and five quads written as triangles
    ang = np.arange(5) * 2 * np.pi / 5
    v = np.array([[np.cos(a), np.sin(a), z] for z in (0, 1) for a in ang])
    text = "".join(f"v {x!r} {y!r} {z!r}\n" for x, y, z in v)
    text += "f 5 4 3 2 1\nf 6 7 8 9 10\n"
    for i in range(5):
        j = (i + 1) % 5
        text += f"f {i + 1} {j + 1} {j + 6}\nf {i + 1} {j + 6} {i + 6}\n"
    with pytest.warns(UserWarning):
        cage = Cage.load(write(tmp_path, "prism.obj", text))
    assert cage.triangles.shape == (16, 3) and cage.signed_volume() > 0
    assert any("triangulated 2 faces with more than 3 corners into 6 triangles" in n for n in cage.notes)


@pytest.mark.parametrize("style", ["{a}//{a}", "{a}/{a}/{a}", "{a}/{a}"])
def test_load_obj_index_styles_crlf_trailing_spaces(tmp_path, style):
    v, t = cube()
    normals = "".join("vn 0 0 1\n" for _ in range(8)) + "".join("vt 0 0\n" for _ in range(8))
    faces = "".join("f " + " ".join(style.format(a=i + 1) for i in tri) + "  \n" for tri in t)
    path = write(tmp_path, "cube.obj", "# cube\r\n" + CUBE_OBJ_V + normals + faces, newline="\r\n")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # nothing to triangulate, nothing to warn about
        cage = Cage.load(path)
    assert np.array_equal(cage.triangles, t) and np.array_equal(cage.vertices, v)
    assert cage.notes == []


def test_load_off(tmp_path):
    v, t = cube()
    off = "OFF\n8 12 0\n" + "".join(f"{x} {y} {z}\n" for x, y, z in v) + "".join(
        f"3 {a} {b} {c}\n" for a, b, c in t)
    assert np.array_equal(Cage.load(write(tmp_path, "c.off", off)).triangles, t)


def test_load_ply(tmp_path):
    v, t = cube()
    ply = ("ply\nformat ascii 1.0\nelement vertex 8\nproperty float x\nproperty float y\nproperty float z\n"
           "element face 12\nproperty list uchar int vertex_indices\nend_header\n"
           + "".join(f"{x} {y} {z}\n" for x, y, z in v) + "".join(f"3 {a} {b} {c}\n" for a, b, c in t))
    assert Cage.load(write(tmp_path, "c.ply", ply)).hash() == Cage(v, t).hash()


def test_load_orient(tmp_path):
    v, t = cube()
    faces = "".join(f"f {a + 1} {c + 1} {b + 1}\n" for a, b, c in t)
    path = write(tmp_path, "inward.obj", CUBE_OBJ_V + faces)
    with pytest.raises(CageError, match=r"inward\.obj.*inward orientation.*orient=True"):
        Cage.load(path)
    cage = Cage.load(path, orient=True)
    assert cage.signed_volume() == pytest.approx(1.0)
    assert any("flipped" in n for n in cage.notes)


def test_validate_cage_file_lists_every_problem(tmp_path):
    v, t = cube()
    t = np.vstack([t[:-1], t[:1], [[0, 1, 8]]])  # a hole, a duplicate and a fin on edge (0, 1)
    faces = "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in t)
    path = write(tmp_path, "bad.obj", CUBE_OBJ_V + "v 0.5 -1 0\n" + faces)
    ok, text = validate_cage_file(path)
    assert not ok
    assert "problems (4)" in text
    for word in ("duplicate triangle", "not closed", "(1, 8)", "non-manifold edge", "(0, 1) in 3 triangles",
                 "inconsistent orientation"):  # the fin runs along (0, 1) the same way as triangle 0
        assert word in text


def test_validate_cage_file_unreadable(tmp_path):
    ok, text = validate_cage_file(tmp_path / "missing.obj")
    assert not ok and "missing.obj" in text


# --- real third-party cages ----------------------------------------------------------------------------
@pytest.mark.parametrize("relative, nv, nf", [
    ("cages-gc-bar/bar_cage_3d.obj", 8, 12),
    ("cages-gc-bar/bar_cage_3d_deformed.obj", 8, 12),
    ("cages-mvc-horse/Horse_2_Cage.obj", 144, 284),
    ("cages-tri-misc/bunny-cage-robust.obj", 252, 500),
    ("cages-tri-misc/hand_bones_bounding-proxy.obj", 342, 680),
])
def test_real_cages(relative, nv, nf):
    path = shared_data(relative)
    ok, text = validate_cage_file(path)
    assert ok, text
    cage = Cage.load(path)
    assert (cage.vertices.shape, cage.triangles.shape) == ((nv, 3), (nf, 3))
    assert cage.signed_volume() > 0
    assert "genus: 0" in cage.report()


def test_real_posed_bar_cage():
    rest = Cage.load(shared_data("cages-gc-bar/bar_cage_3d.obj"))
    posed = Cage.load(shared_data("cages-gc-bar/bar_cage_3d_more_deformed.obj"))
    moved = rest.posed_vertices(posed)
    assert moved.shape == (8, 3) and np.abs(moved - rest.vertices).max() > 1
    assert posed.hash() != rest.hash()


def grid_surface(n, m, twist):
    """Quads of an n x m grid glued into a torus (twist=False) or a Klein bottle (twist=True)."""
    def idx(i, j):
        if i == n:
            i, j = 0, ((m - j) % m if twist else j)
        return i * m + j % m
    t = []
    for i in range(n):
        for j in range(m):
            a, b, c, d = idx(i, j), idx(i + 1, j), idx(i + 1, j + 1), idx(i, j + 1)
            t += [(a, b, c), (a, c, d)]
    return np.array(t)


def test_torus_genus_one():
    n, m = 12, 8
    u, w = np.meshgrid(np.arange(n) * 2 * np.pi / n, np.arange(m) * 2 * np.pi / m, indexing="ij")
    v = np.stack([(2 + 0.5 * np.cos(w)) * np.cos(u), (2 + 0.5 * np.cos(w)) * np.sin(u), 0.5 * np.sin(w)],
                 axis=-1).reshape(-1, 3)
    cage = Cage.oriented(v, grid_surface(n, m, twist=False))
    assert cage.signed_volume() > 0
    assert "Euler characteristic (V - E + F): 0; genus: 1" in cage.report()


def test_klein_bottle_is_non_orientable():
    v = np.random.default_rng(0).normal(size=(6 * 6, 3))
    err = raises(v, grid_surface(6, 6, twist=True), "inconsistent orientation", "non-orientable")
    assert len(err.problems) == 1
    with pytest.raises(CageError, match="non-orientable"):
        Cage.oriented(v, grid_surface(6, 6, twist=True))


def test_self_intersecting_cages_are_reported_and_each_method_says_what_it_does():
    """A valid (closed, manifold, outward) cage whose top vertex is pushed through its bottom: the
    cage and validate-cage note the intersecting pairs; MVC still reproduces every point (its linear
    precision needs no inside test); Green's exterior rule, harmonic's grid and PMVC's inside test
    are misled where the fold flips the winding number, and they warn."""
    from spacedeform.datasets import icosphere
    from spacedeform.mesh.cage import CageWarning
    from spacedeform.mesh.queries import winding_numbers

    vertices, triangles = icosphere(1, 1.0)
    vertices = vertices.copy()
    vertices[np.argmax(vertices[:, 2])] = [0.0, 0.0, -1.6]
    cage = sd.Cage(vertices, triangles)
    assert len(cage.self_intersections) > 0
    assert any("self-intersecting triangle pairs" in note for note in cage.notes)
    assert not len(sd.Cage(*icosphere(1, 1.0)).self_intersections)
    points = np.array([[0.5, 0.0, 0.0], [0.0, 0.0, 0.5], [0.0, 0.0, -1.3]])
    np.testing.assert_allclose(winding_numbers(points, cage), [1.0, 0.0, -1.0], atol=1e-9)
    with warnings.catch_warnings():
        warnings.simplefilter("error", CageWarning)
        moved = sd.deform(points, cage, cage.vertices, method="mvc", dtype="float64", progress=False)
    np.testing.assert_allclose(moved, points, atol=1e-12)
    with pytest.warns(CageWarning, match="Green coordinates .*misleads"):
        green = sd.deform(points, cage, cage.vertices, method="green", dtype="float64", progress=False)
    np.testing.assert_allclose(green[:2], points[:2], atol=1e-12)
    assert np.abs(green[2] - points[2]).max() > 0.1          # the fold's exterior rule is wrong there
    for method in ("harmonic", "pmvc"):
        with pytest.warns(CageWarning, match="misleads"), \
                pytest.raises(ValueError, match=r"2 of 3 points lie outside the cage.*indices \[1, 2\]"):
            sd.deform(points, cage, cage.vertices, method=method, resolution=8, progress=False)


def test_validate_cage_notes_the_self_intersections_of_a_shared_cage():
    """One of the shared bunny cages intersects itself: still a valid cage, with the pairs noted."""
    path = shared_data("cages-tri-misc/bunny-cage-robust.obj")
    ok, text = validate_cage_file(path)
    assert ok and "valid: yes" in text
    assert "self-intersecting triangle pairs: [(279, 280)" in text
