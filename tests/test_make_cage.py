"""Automatic cages (sd.make_cage, spacedeform cage): valid cages about the asked vertex count that
enclose every input point with the margin, checked here with libigl's winding numbers, distances and
self-intersection test, independently of the implementation; genus kept; volumes; repairs; bad input;
the command; the shared bunny scan bound with every method."""
import sys

import numpy as np
import pytest

import spacedeform as sd
from conftest import shared_data
from spacedeform.cli import build_parser, main
from spacedeform.datasets import fog_sphere, icosphere, level_set_sphere, uniform_ball
from spacedeform.mesh import cage as cage_module
from spacedeform.mesh import make_cage as make_cage_module

igl = pytest.importorskip("igl")
igl_predicates = pytest.importorskip("igl.predicates")
pytest.importorskip("pymeshlab")


def assert_encloses(cage, points, margin):
    """Every point has a winding number of 1 and lies at least ``margin`` from the cage, which
    has no self-intersecting triangle pair (libigl's exact predicates)."""
    vertices, triangles = np.asarray(cage.vertices), np.asarray(cage.triangles)
    points = np.ascontiguousarray(points, dtype=np.float64)
    winding = igl.winding_number(vertices, triangles, points)
    assert np.all(winding > 0.5), f"{int((winding <= 0.5).sum())} of {len(points)} points outside"
    distance = np.sqrt(igl.point_mesh_squared_distance(points, vertices, triangles)[0])
    assert distance.min() >= margin, (distance.min(), margin)
    found, pairs, _ = igl_predicates.find_self_intersections(vertices, triangles)
    assert not found and len(pairs) == 0


def diagonal(points):
    return float(np.linalg.norm(np.ptp(points, axis=0)))


def default_margin(points):
    return make_cage_module.DEFAULT_MARGIN * diagonal(points)


def note(cage, text):
    """The note of ``cage`` that contains ``text``."""
    found = [line for line in cage.notes if text in line]
    assert found, (text, cage.notes)
    return found[0]


def torus(major=1.0, minor=0.35, around=48, across=24):
    u, v = np.meshgrid(np.arange(around) * 2 * np.pi / around, np.arange(across) * 2 * np.pi / across, indexing="ij")
    points = np.stack([(major + minor * np.cos(v)) * np.cos(u), (major + minor * np.cos(v)) * np.sin(u),
                       minor * np.sin(v)], axis=-1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(around), np.arange(across), indexing="ij")
    a, b = i * across + j, (i + 1) % around * across + j
    c, d = (i + 1) % around * across + (j + 1) % across, i * across + (j + 1) % across
    triangles = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    return sd.TriangleMesh(points, triangles)


def sphere_mesh():
    return sd.TriangleMesh(*icosphere(3))


def sphere_soup():
    mesh = sphere_mesh()
    return sd.PolygonSoup(mesh.vertices[mesh.triangles])


def ellipsoid_points(n=3000, seed=2):
    return uniform_ball(n, seed=seed) * (1.0, 0.6, 0.3) + (10.0, -4.0, 2.0)


GEOMETRIES = {
    "mesh": sphere_mesh,
    "soup": sphere_soup,
    "cloud": lambda: sd.PointCloud(uniform_ball(2000, seed=1)),
    "array": ellipsoid_points,
}


def points_of(geometry):
    return geometry if isinstance(geometry, np.ndarray) else geometry.points


@pytest.mark.parametrize("kind", sorted(GEOMETRIES))
@pytest.mark.parametrize("vertices", [60, 150])
def test_a_valid_enclosing_cage_of_about_the_asked_size(kind, vertices):
    geometry = GEOMETRIES[kind]()
    cage = sd.make_cage(geometry, vertices=vertices)
    assert isinstance(cage, sd.Cage)
    assert abs(cage.n_vertices - vertices) <= 0.25 * vertices
    points = points_of(geometry)
    assert_encloses(cage, points, default_margin(points))
    assert f"{cage.n_vertices} vertices" in cage.notes[0] and f"asked for {vertices} vertices" in cage.notes[0]
    assert float(note(cage, "volume ratio").split("ratio ")[1].split()[0]) > 1.0
    largest = float(note(cage, "point-to-cage distance").split(" to ")[1].split()[0])
    assert largest == pytest.approx(np.sqrt(igl.point_mesh_squared_distance(
        points, np.asarray(cage.vertices), np.asarray(cage.triangles))[0]).max(), rel=1e-3)


def test_open3d_and_pymeshlab_objects_are_enclosed():
    import pymeshlab

    mesh = sphere_mesh()
    cage = sd.make_cage(pymeshlab.Mesh(mesh.vertices, mesh.triangles.astype(np.int32)), vertices=60)
    assert "of the mesh" in cage.notes[0]
    assert_encloses(cage, mesh.vertices, default_margin(mesh.vertices))
    open3d = pytest.importorskip("open3d")
    points = ellipsoid_points(500)
    cage = sd.make_cage(open3d.geometry.PointCloud(open3d.utility.Vector3dVector(points)), vertices=60)
    assert "of the point cloud" in cage.notes[0]
    assert_encloses(cage, points, default_margin(points))


def test_the_shape_volume_is_the_closed_mesh_or_a_fine_wrap():
    cage = sd.make_cage(sphere_mesh(), vertices=80)
    assert "the input mesh's enclosed volume" in note(cage, "volume ratio")
    cloud = sd.make_cage(sd.PointCloud(sphere_mesh().vertices), vertices=80)
    assert "an alpha wrap of the input" in note(cloud, "volume ratio")


def test_a_given_margin_is_kept_and_the_input_is_not_modified():
    points = ellipsoid_points()
    before = points.copy()
    cage = sd.make_cage(points, vertices=80, margin=0.05)
    assert_encloses(cage, points, 0.05)
    np.testing.assert_array_equal(points, before)
    assert "margin 0.05" in cage.notes[0]
    assert_encloses(sd.make_cage(points, vertices=80, margin=0.0), points, 0.0)


def test_a_torus_gets_a_cage_of_genus_one():
    mesh = torus()
    cage = sd.make_cage(mesh, vertices=150)
    edges = len(cage.triangles) * 3 // 2
    assert cage.n_vertices - edges + cage.n_triangles == 0
    assert_encloses(cage, mesh.vertices, default_margin(mesh.vertices))
    assert not np.any(igl.winding_number(np.asarray(cage.vertices), np.asarray(cage.triangles),
                                         np.zeros((1, 3))) > 0.5), "the hole is filled"


def active_world_points(grid, negative_only=False):
    """World positions of a grid's active voxels, tiles expanded (the test's own reading)."""
    points = []
    for item in grid.iterOnValues():
        if negative_only and item["value"] >= 0:
            continue
        lo, hi = item["min"], item["max"]
        for i in range(lo[0], hi[0] + 1):
            for j in range(lo[1], hi[1] + 1):
                for k in range(lo[2], hi[2] + 1):
                    points.append(grid.transform.indexToWorld((i, j, k)))
    return np.array(points)


def test_a_volume_fog_with_a_tile_and_a_level_set():
    vdb = pytest.importorskip("pyopenvdb")
    fog = fog_sphere(radius=0.8, voxel_size=0.1)
    tiled = vdb.FloatGrid(0.0)
    tiled.fill((16, 0, 0), (23, 7, 7), 1.0, True)     # one tile of 8^3 voxels
    tiled.fill((10, 3, 3), (10, 3, 3), 1.0, True)
    tiled.transform = vdb.createLinearTransform(voxelSize=0.1)
    tiled.name = "tiled"
    volume = sd.Volume([fog, tiled])
    points = np.concatenate([active_world_points(fog), active_world_points(tiled)])
    assert len(points) == fog.activeVoxelCount() + 513
    cage = sd.make_cage(volume, vertices=80)
    assert_encloses(cage, points, default_margin(points))
    assert f"encloses all {len(points)} points" in note(cage, "encloses all")
    assert "active voxels" in note(cage, "volume ratio")

    surface = level_set_sphere(radius=1.0, voxel_size=0.1)
    interior = active_world_points(surface, negative_only=True)
    cage = sd.make_cage(sd.Volume([surface]), vertices=80)
    assert_encloses(cage, np.concatenate([interior, [[0.0, 0.0, 0.0], [0.5, 0.0, 0.0]]]),
                    default_margin(interior))
    assert float(note(cage, "volume ratio").split("ratio ")[1].split()[0]) == pytest.approx(
        cage.signed_volume() / (4 / 3 * np.pi), rel=0.02)


def test_points_the_wrap_misses_are_guarded_and_wrapped_again(monkeypatch):
    # without the guards that give the margin, the alpha wrap of the mesh alone comes closer than it
    monkeypatch.setattr(make_cage_module._Guards, "cover",
                        lambda self, points, margin: ((np.zeros((0, 3)), np.zeros((0, 3), np.int64)), 0.0, []))
    mesh = sphere_mesh()
    cage = sd.make_cage(mesh, vertices=60, margin=0.06)
    assert any(line.startswith("repair 1: ") and "wrapped again with a guard" in line for line in cage.notes)
    assert_encloses(cage, mesh.vertices, 0.06)


def test_a_self_intersecting_wrap_is_refused(monkeypatch):
    monkeypatch.setattr(cage_module, "self_intersecting_pairs", lambda vertices, triangles: np.array([[0, 5], [1, 7]]))
    with pytest.raises(sd.GeometryError, match="the alpha wrap has 2 self-intersecting triangle pairs"):
        sd.make_cage(sphere_mesh(), vertices=60)


def pulled_in_from_to(cage):
    """The cage/shape volume ratios before and after make_cage pulled the wrap in, from its note."""
    line = note(cage, "pulled in by")
    before, after = line.split("volume from ")[1].split(" times")[0].split(" to ")
    return float(before), float(after)


def test_the_wrap_is_pulled_in_keeping_the_margin_and_the_vertex_count(monkeypatch):
    points = ellipsoid_points()
    cage = sd.make_cage(points, vertices=120)
    before, after = pulled_in_from_to(cage)
    assert after < 0.95 * before
    assert_encloses(cage, points, default_margin(points))
    monkeypatch.setattr(make_cage_module, "SHRINK_SECONDS", 0.0)
    wrap = sd.make_cage(points, vertices=120)
    assert "not pulled in: no time left" in wrap.notes
    assert_encloses(wrap, points, default_margin(points))
    assert cage.n_vertices == wrap.n_vertices
    assert cage.signed_volume() < 0.95 * wrap.signed_volume()
    assert before == pytest.approx(float(note(wrap, "cage/shape volume ratio").split("ratio ")[1].split()[0]), rel=0.01)


def test_a_pulled_in_cage_cut_short_by_its_time_still_encloses(monkeypatch):
    monkeypatch.setattr(make_cage_module, "SHRINK_SECONDS", 0.02)
    mesh = sphere_mesh()
    cage = sd.make_cage(mesh, vertices=80)
    assert "pulled in by" in " ".join(cage.notes)
    assert_encloses(cage, mesh.vertices, default_margin(mesh.vertices))


def test_a_pulled_in_cage_that_fails_the_check_gives_way_to_the_wrap(monkeypatch):
    def halved(vertices, triangles, points, lower, keep, *, seconds):
        return 0.5 * (vertices - vertices.mean(axis=0)) + vertices.mean(axis=0), triangles, 3, 0

    monkeypatch.setattr(make_cage_module, "shrink_cage", halved)
    points = ellipsoid_points(500)
    cage = sd.make_cage(points, vertices=60)
    assert any(line.startswith("not pulled in: the cage after 3 steps") and line.endswith("failed the check")
               for line in cage.notes), cage.notes
    assert_encloses(cage, points, default_margin(points))


def test_shrink_cage_keeps_every_point_inside_with_the_distance():
    """A loose icosphere about a sparse ellipsoid of points: the flow and the flips bring it much
    closer, and the points stay inside (the flips may not sweep over a point), at least ``keep``
    from the cage, which stays closed, manifold, of genus 0 and free of self-intersections."""
    from spacedeform.mesh.cage_shrink import shrink_cage

    points = uniform_ball(60, seed=0) * (1.0, 0.6, 0.3)
    vertices, triangles = icosphere(2)
    vertices = 1.5 * vertices
    lower = np.sqrt(igl.point_mesh_squared_distance(points, vertices, triangles)[0])
    moved, flipped, steps, flips = shrink_cage(vertices, triangles, points, lower, 0.02, seconds=30.0)
    assert steps > 10 and flips > 0
    cage = sd.Cage(moved, flipped)
    assert cage.n_vertices == len(vertices) and cage.n_triangles == len(triangles)
    assert cage.n_vertices - len(flipped) * 3 // 2 + cage.n_triangles == 2
    assert_encloses(cage, points, 0.02)
    assert cage.signed_volume() < 0.1 * sd.Cage(vertices, triangles).signed_volume()


@pytest.mark.parametrize("geometry, keywords, error, message", [
    (np.zeros((0, 3)), {}, sd.GeometryError, "has no points"),
    (np.array([[0, 0, 0], [1, 0, 0], [0, np.nan, 0], [0, 0, 1.0]]), {}, sd.GeometryError, "non-finite"),
    (np.eye(3), {}, sd.GeometryError, "3 points; a cage needs at least 4"),
    (np.ones((5, 3)), {}, sd.GeometryError, "all coincide"),
    (np.ones((5, 2)), {}, sd.GeometryError, r"shape \(n, 3\)"),
    ("points", {}, TypeError, "geometry must be"),
    (ellipsoid_points(50), {"vertices": 3}, ValueError, "vertices must be an integer of at least 4"),
    (ellipsoid_points(50), {"vertices": 100.5}, ValueError, "vertices must be an integer"),
    (ellipsoid_points(50), {"margin": -0.1}, ValueError, "margin must be a finite distance"),
    (ellipsoid_points(50), {"margin": np.inf}, ValueError, "margin must be a finite distance"),
    (ellipsoid_points(50), {"method": "hull"}, ValueError, "method must be one of wrap"),
])
def test_bad_input_is_refused_naming_what_is_wrong(geometry, keywords, error, message):
    with pytest.raises(error, match=message):
        sd.make_cage(geometry, **keywords)


def test_a_volume_without_active_voxels_is_refused():
    vdb = pytest.importorskip("pyopenvdb")
    empty = vdb.FloatGrid(0.0)
    empty.name = "empty"
    with pytest.raises(sd.GeometryError, match=r"volume \(empty\) has no active voxels"):
        sd.make_cage(sd.Volume([empty]))


def test_without_pymeshlab_the_error_says_how_to_install_it(monkeypatch, tmp_path, capsys):
    monkeypatch.setitem(sys.modules, "pymeshlab", None)
    with pytest.raises(ImportError, match="pip install pymeshlab"):
        sd.make_cage(ellipsoid_points(50))
    sd.write(tmp_path / "points.ply", sd.PointCloud(ellipsoid_points(50)))
    assert main(["cage", str(tmp_path / "points.ply"), str(tmp_path / "cage.obj")]) == 1
    assert "spacedeform: error: make_cage needs pymeshlab: pip install pymeshlab" in capsys.readouterr().err
    assert not (tmp_path / "cage.obj").exists()


def test_the_cage_command(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        build_parser().parse_args(["cage", "--help"])
    assert exit_info.value.code == 0 and "usage: spacedeform cage" in capsys.readouterr().out
    cloud = sd.PointCloud(ellipsoid_points())
    sd.write(tmp_path / "points.ply", cloud)
    assert main(["cage", "--vertices", "80", "--margin", "0.04", str(tmp_path / "points.ply"),
                 str(tmp_path / "cage.obj")]) == 0
    err = capsys.readouterr().err
    for text in ("spacedeform: note: alpha wrap", "volume ratio", "point-to-cage distance", "wrote the"):
        assert text in err
    cage = sd.Cage.load(tmp_path / "cage.obj")
    assert abs(cage.n_vertices - 80) <= 20
    assert_encloses(cage, cloud.points, 0.04)
    assert main(["cage", "--quiet", "--vertices", "2", str(tmp_path / "points.ply"), str(tmp_path / "no.obj")]) == 1
    assert "vertices must be an integer of at least 4" in capsys.readouterr().err
    assert not (tmp_path / "no.obj").exists()


@pytest.mark.slow
def test_the_shared_bunny_scan_binds_with_every_method(engine):
    mesh = sd.read(shared_data("scans/bunny_watertight.obj"), kind="mesh")
    cage = sd.make_cage(mesh, vertices=150)
    assert abs(cage.n_vertices - 150) <= 0.25 * 150
    assert_encloses(cage, mesh.vertices, default_margin(mesh.vertices))
    sample = mesh.vertices[np.random.default_rng(0).choice(len(mesh.vertices), 300, replace=False)]
    options = {"harmonic": {"resolution": 16}, "pmvc": {"resolution": 8}}
    for name in sorted(sd.METHODS):
        binding = sd.bind(sd.PointCloud(sample), cage, name, device=engine, progress=False, **options.get(name, {}))
        moved = binding.apply(cage.vertices).points
        assert np.isfinite(moved).all(), name
        np.testing.assert_allclose(moved, sample, atol=0.02 * cage.scale, err_msg=name)


@pytest.mark.slow
@pytest.mark.parametrize("relative", ["scans/armadillo.obj", "pointclouds/autzen_trim.laz", "pointclouds/bunny.pcd",
                                      "vdb/smoke.vdb", "vdb/sphere.vdb"])
def test_every_shared_input_gets_a_valid_enclosing_cage(relative, tmp_path, engine):
    """The issue's inputs beside the bunny: each cage passes validate-cage, encloses every input point
    with the margin (checked here by winding numbers and distances) and binds (MVC, on the device)."""
    from spacedeform.mesh.cage import validate_cage_file
    from spacedeform.mesh.make_cage import _input_of

    geometry = sd.read(shared_data(relative))
    cage = sd.make_cage(geometry, vertices=100)
    sd.write(tmp_path / "cage.obj", sd.TriangleMesh(cage.vertices, cage.triangles))
    ok, text = validate_cage_file(tmp_path / "cage.obj")
    assert ok, text
    assert "self-intersecting" not in text
    points = _input_of(geometry)[0]
    assert_encloses(cage, points, default_margin(points))
    sample = points[np.random.default_rng(1).choice(len(points), min(500, len(points)), replace=False)]
    np.testing.assert_allclose(sd.bind(sample, cage, device=engine, progress=False).apply(cage.vertices), sample,
                               atol=1e-4 * cage.scale)
