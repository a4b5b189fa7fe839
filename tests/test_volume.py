"""OpenVDB volumes deformed through a cage by inverse mapping (spacedeform.deformation.volume, spacedeform.io.vdb)."""
import os
import shutil
import subprocess

import numpy as np
import pytest

pyopenvdb = pytest.importorskip("pyopenvdb")

import spacedeform as sd  # noqa: E402
from spacedeform.coordinates import METHODS  # noqa: E402
from spacedeform.cli import main  # noqa: E402
from spacedeform.datasets import fog_sphere, level_set_sphere, swirl_velocity, volume_cage  # noqa: E402
from spacedeform.io.vdb import VolumeFileError  # noqa: E402
from spacedeform.deformation.volume import OutsideCageWarning  # noqa: E402
from spacedeform.geometry import Volume  # noqa: E402

from conftest import shared_data  # noqa: E402

VOXEL = 0.1


def dense(grid, lo=-16, size=32):
    shape = (size,) * 3 + ((3,) if isinstance(grid, pyopenvdb.Vec3SGrid) else ())
    array = np.zeros(shape, dtype=np.float32)
    grid.copyToArray(array, ijk=(lo, lo, lo))
    return array


def cage_for(grid, subdivisions=1):
    vertices, triangles = volume_cage(grid, subdivisions)
    return sd.Cage(vertices, triangles), vertices


def deform(grid, posed_of, **kwargs):
    cage, vertices = cage_for(grid)
    return sd.deform(Volume([grid]), cage, posed_of(vertices), progress=False, **kwargs)


def rotation(axis, angle):
    c, s = np.cos(angle), np.sin(angle)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


@pytest.fixture(scope="module")
def fog():
    return fog_sphere(1.0, VOXEL)


@pytest.mark.parametrize("method", [pytest.param(m, marks=pytest.mark.slow) if m == "harmonic" else m
                                    for m in sorted(METHODS)])
def test_identity_cage_keeps_values(fog, method):
    out = deform(fog, lambda v: v, method=method)
    report = out.report[0]
    assert report.not_converged == 0 and report.outside_cage == 0
    np.testing.assert_allclose(dense(out.grids[0]), dense(fog), atol=1e-6)
    assert out.grids[0].name == "density" and out.grids[0].gridClass == "fog volume"
    assert out.grids[0]["generator"] == "spacedeform.datasets.fog_sphere"


def test_whole_voxel_translation_shifts_exactly(fog):
    out = deform(fog, lambda v: v + np.array([2, -1, 3]) * VOXEL)
    a, b = dense(fog), dense(out.grids[0])
    np.testing.assert_allclose(b[5:29, 2:26, 6:30], a[3:27, 3:27, 3:27], atol=1e-6)
    assert a[3:27, 3:27, 3:27].sum() == pytest.approx(a.sum())  # the slice holds the whole sphere
    assert out.grids[0].activeVoxelCount() == fog.activeVoxelCount()


def test_fractional_translation_is_trilinear(fog):
    shift = np.array([0.3, -0.55, 0.125])
    out = deform(fog, lambda v: v + shift * VOXEL)
    a, b = dense(fog), dense(out.grids[0])
    # output voxel y samples the input at y - shift (index space): trilinear from the array
    ijk = np.stack(np.meshgrid(*(np.arange(2, 30),) * 3, indexing="ij"), -1).reshape(-1, 3)
    x = ijk - shift
    base = np.floor(x).astype(int)
    f = x - base
    expected = np.zeros(len(x))
    for corner in np.ndindex(2, 2, 2):
        c = np.array(corner)
        w = np.prod(np.where(c == 1, f, 1 - f), axis=1)
        expected += w * a[tuple((base + c).T)]
    np.testing.assert_allclose(b[tuple(ijk.T)], expected, atol=2e-5)


def zero_crossing(grid):
    points, triangles, quads = grid.convertToPolygons(isovalue=0.0, adaptivity=0.0)
    return points


def check_level_set(grid, half_width=3.0):
    assert grid.gridClass == "level set"
    assert grid.background == pytest.approx(half_width * VOXEL, rel=1e-6)
    lo, hi = grid.evalMinMax()
    assert -grid.background - 1e-6 <= lo and hi <= grid.background + 1e-6
    accessor = grid.getConstAccessor()
    assert accessor.getValue((0, 0, 0)) < 0  # interior sign-filled


def test_level_set_sphere_under_rotation_stays_a_sphere():
    grid = level_set_sphere(1.0, VOXEL)
    out = deform(grid, lambda v: v @ rotation(2, 0.4).T @ rotation(0, 0.3).T)
    rebuilt = out.grids[0]
    check_level_set(rebuilt)
    radius = np.linalg.norm(zero_crossing(rebuilt), axis=1)
    assert np.abs(radius - 1.0).max() < 0.5 * VOXEL
    assert rebuilt.name == "surface"


def test_level_set_under_non_uniform_motion_matches_the_deformed_surface():
    from scipy.spatial import cKDTree

    grid = level_set_sphere(1.0, VOXEL)
    cage, vertices = cage_for(grid)
    posed = vertices * np.array([1.3, 0.9, 1.0]) + 0.25 * vertices[:, [0]] * vertices[:, [2]] * [0, 0, 1]
    out = sd.deform(Volume([grid]), cage, posed, progress=False)
    check_level_set(out.grids[0])
    # the analytic sphere, densely sampled and mapped forward by the same cage deformation
    rng = np.random.default_rng(1)
    directions = rng.normal(size=(40_000, 3))
    sphere = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    surface = sd.deform(sphere, cage, posed, progress=False)
    distance, _ = cKDTree(surface).query(zero_crossing(out.grids[0]))
    assert distance.max() < VOXEL


def test_preserve_mass_under_scaling(fog):
    scale = 1.3
    plain = deform(fog, lambda v: v * scale)
    kept = deform(fog, lambda v: v * scale, preserve_mass=True)
    mass = lambda g: dense(g, -24, 48).astype(np.float64).sum()  # noqa: E731 (same voxel volume)
    assert mass(kept.grids[0]) == pytest.approx(mass(fog), rel=0.01)
    assert mass(plain.grids[0]) == pytest.approx(mass(fog) * scale ** 3, rel=0.02)


def test_vector_grid_is_rotated():
    grid = swirl_velocity(1.0, VOXEL)
    R = rotation(0, 0.6)
    out = deform(grid, lambda v: v @ R.T)
    b = dense(out.grids[0])
    ijk = np.stack(np.meshgrid(*(np.arange(8, 24),) * 3, indexing="ij"), -1).reshape(-1, 3)
    y = (ijk - 16) * VOXEL
    x = y @ R  # R^T y
    r2 = np.sum(x ** 2, axis=1)
    swirl = np.stack([-x[:, 1], x[:, 0], np.full(len(x), 0.2)], 1) * np.clip(1 - r2, 0, None)[:, None]
    inside = r2 < 0.7
    np.testing.assert_allclose(b[tuple(ijk[inside].T)], (swirl @ R.T)[inside], atol=0.02)
    assert out.grids[0].vectorType == "contravariant relative"


def test_cage_not_enclosing_the_active_region_warns_and_clears(fog):
    cage_vertices, triangles = volume_cage(fog, 1, padding=0.4)
    cage = sd.Cage(cage_vertices, triangles)
    with pytest.warns(OutsideCageWarning, match=r"\d+ active voxels lie outside the rest cage"):
        out = sd.deform(Volume([fog]), cage, cage_vertices, progress=False)
    report = out.report[0]
    assert report.active_outside_cage > 0 and report.outside_cage > 0
    assert out.grids[0].activeVoxelCount() < fog.activeVoxelCount()
    assert str(report).count("outside the rest cage") == 2


def test_read_write_round_trip(tmp_path, fog):
    volume = Volume([fog, level_set_sphere(0.5, VOXEL), swirl_velocity(0.5, VOXEL)], {"creator": "test"})
    path = tmp_path / "v.vdb"
    sd.write(path, volume)
    back = sd.read(path)
    assert back.names == ["density", "surface", "vel"]
    assert back.metadata["creator"] == "test"
    np.testing.assert_array_equal(dense(back["density"]), dense(fog))
    assert [f for f in os.listdir(tmp_path)] == ["v.vdb"]


def test_double_grid_is_refused_with_name_and_type(tmp_path):
    path = shared_data("vdb/smoke_double_dense.vdb")
    with pytest.raises(VolumeFileError, match=r"grid 'density' has type Tree_double_5_4_3"):
        sd.read(path)
    out = tmp_path / "out.vdb"
    assert main(["deform", "--cage", str(tmp_path / "c.obj"), "--posed", str(tmp_path / "c.obj"),
                 "--quiet", str(path), str(out)]) == 1
    assert not out.exists()


def test_truncated_and_foreign_files_are_refused(tmp_path):
    data = shared_data("vdb/smoke.vdb").read_bytes()
    for name, content in (("cut.vdb", data[:len(data) // 2]), ("head.vdb", data[:40]), ("text.vdb", b"hello\n")):
        path = tmp_path / name
        path.write_bytes(content)
        with pytest.raises(VolumeFileError, match="truncated|not an OpenVDB file"):
            sd.read(path)


def _vdb_print(path):
    tool = shutil.which("vdb_print")
    if tool is None:
        pytest.skip("vdb_print (libopenvdb-tools) not installed")
    return subprocess.run([tool, "-l", str(path)], capture_output=True, text=True, check=True).stdout


@pytest.mark.slow
@pytest.mark.parametrize("name, grid, kind", [
    ("vdb/sphere.vdb", "ls_sphere", "float"),
    ("vdb/zeno_vel_VDB_bound_v02.vdb", "vel", "vec3s"),
    ("vdb/smoke.vdb", "density", "float"),
])
def test_real_files_deform_write_read_back(tmp_path, name, grid, kind):
    volume = sd.read(shared_data(name))
    source = volume[grid]
    vertices, triangles = volume_cage(source, 1)
    cage = sd.Cage(vertices, triangles)
    centre = vertices.mean(axis=0)
    posed = centre + (vertices - centre) @ (rotation(2, 0.2) * 1.1).T
    out = sd.deform(volume, cage, posed, progress=False)
    report = out.report[0]
    assert report.not_converged == 0 and report.output_active > 0.5 * report.input_active
    path = tmp_path / "out.vdb"
    sd.write(path, out)
    back = sd.read(path)
    assert back.names == [grid] and back.metadata == volume.metadata
    assert back[grid].gridClass == source.gridClass
    assert back[grid].transform.voxelSize() == pytest.approx(source.transform.voxelSize())
    assert back[grid].activeVoxelCount() == out[grid].activeVoxelCount()
    listing = _vdb_print(path)
    assert grid in listing and kind in listing


def test_cli_deforms_selected_grids_with_preserve_mass(tmp_path, fog, capsys):
    volume = Volume([fog, swirl_velocity(1.0, VOXEL)], {"creator": "test"})
    source, out = tmp_path / "in.vdb", tmp_path / "out.vdb"
    sd.write(source, volume)
    vertices, triangles = volume_cage(fog, 1)
    for name, v in (("rest.obj", vertices), ("posed.obj", vertices * 1.2)):
        sd.write(tmp_path / name, sd.TriangleMesh(v, triangles))
    assert main(["deform", "--cage", str(tmp_path / "rest.obj"), "--posed", str(tmp_path / "posed.obj"),
                 "--grids", "density", "--preserve-mass", str(source), str(out)]) == 0
    assert "grid 'density'" in capsys.readouterr().err
    back = sd.read(out)
    assert dense(back["density"], -24, 48).sum() == pytest.approx(dense(fog, -24, 48).sum(), rel=0.01)
    np.testing.assert_array_equal(dense(back["vel"]), dense(volume["vel"]))  # not selected: unchanged


def test_only_voxels_near_content_are_evaluated(fog):
    out = deform(fog, lambda v: v * np.array([1.1, 0.95, 1.0]))
    report = out.report[0]
    # voxels whose first guess is more than two voxels from content are not evaluated: a shell of
    # two voxels around a sphere of radius 10 voxels, far fewer than the whole output leaves
    assert report.evaluated < 2 * report.output_active
    assert report.evaluated < 0.5 * report.output_leaves * 8 ** 3
    assert report.not_converged == 0 and report.content_blocks > 0


def test_support_test_matches_brute_force(fog):
    from spacedeform.deformation.volume.region import SUPPORT_MARGIN, Content, occupied_leaves

    content = Content(fog, "float", occupied_leaves(fog), 0.0)
    a = dense(fog, -20, 40) != 0
    rng = np.random.default_rng(3)
    points = rng.uniform(-19.5, 18.5, (20_000, 3))
    voxel = np.floor(points + 0.5).astype(int)
    r = SUPPORT_MARGIN
    expected = np.array([a[tuple(slice(max(c + 20 - r, 0), c + 20 + r + 1) for c in v)].any() for v in voxel])
    np.testing.assert_array_equal(content.supports(points), expected)


def test_hierarchical_inside_test_matches_winding_numbers(fog):
    from spacedeform.mesh.queries import inside_cage
    from spacedeform.deformation.volume.inside import inside_rest_cage
    from spacedeform.deformation.volume.transform import affine_of

    cage, _ = cage_for(fog)
    A, b = affine_of(fog)
    to_world = lambda i: i @ A.T + b  # noqa: E731
    to_index = lambda w: (w - b) @ np.linalg.inv(A).T  # noqa: E731
    rng = np.random.default_rng(4)
    points = rng.uniform(-22, 22, (30_000, 3))  # inside, outside and across the cage surface
    inside, tested = inside_rest_cage(points, cage, to_world, to_index)
    expected = inside_cage(to_world(points), cage)
    np.testing.assert_array_equal(inside, expected)
    assert expected.any() and not expected.all() and tested < len(points) // 2


def test_preserve_mass_uses_exact_jacobians_at_every_voxel(fog):
    cage, vertices = cage_for(fog)
    posed = vertices * np.array([1.3, 0.9, 1.0]) + 0.25 * vertices[:, [0]] * vertices[:, [2]] * [0, 0, 1]
    kept = sd.deform(Volume([fog]), cage, posed, preserve_mass=True, progress=False)
    plain = sd.deform(Volume([fog]), cage, posed, progress=False)
    report = kept.report[0]
    assert report.exact_jacobians == report.converged > 0
    assert plain.report[0].exact_jacobians == 0
    mass = lambda g: dense(g, -24, 48).astype(np.float64).sum()  # noqa: E731
    assert mass(kept.grids[0]) == pytest.approx(mass(fog), rel=0.01)
    # each voxel divided by det J at its own x: compare with the exact Jacobians there
    a, b = dense(plain.grids[0], -24, 48), dense(kept.grids[0], -24, 48)
    ijk = np.argwhere((a > 1e-3) & (b > 0))[::97] - 24
    y = ijk * VOXEL
    rest = sd.deform(y, sd.Cage(posed, cage.triangles), vertices, progress=False)  # near f^-1(y)
    x = rest.copy()
    for _ in range(5):  # Newton on f(x) = y with exact Jacobians
        coords = sd.mean_value_coordinates(x, cage, progress=False, gradients=True, dtype="float64")
        J = coords.jacobians(posed)
        x -= np.linalg.solve(J, (coords.deform(posed) - y)[:, :, None])[:, :, 0]
    coords = sd.mean_value_coordinates(x, cage, progress=False, gradients=True, dtype="float64")
    det = np.linalg.det(coords.jacobians(posed))
    np.testing.assert_allclose(b[tuple((ijk + 24).T)] * det, a[tuple((ijk + 24).T)], rtol=2e-3, atol=1e-6)


def _inverse_maps(grid, posed_of, tolerance):
    """The inverse map of one grid with and without the lattice interpolation (a float32 CageMap on
    the default device), and the map."""
    from spacedeform.deformation.volume import grid as stages
    from spacedeform.deformation.volume.cage_map import CageMap

    cage, vertices = cage_for(grid)
    fmap = CageMap(cage, posed_of(vertices), "mvc", dtype="float32", device=None, options={})
    deformation = stages.GridDeformation(grid, fmap, tolerance=tolerance)
    leaves = deformation.region()
    results = {}
    for interpolate in (True, False):
        report, start = stages.GridReport(grid.name, "float", "fog"), fmap.evaluations
        results[interpolate] = stages.inverse_map(leaves, deformation.rest.content, fmap, deformation.transform,
                                                  tolerance, 12, stages.CHORD_STEPS, report,
                                                  interpolate=interpolate) + (report,)
        report.evaluations = fmap.evaluations - start
    return results, fmap, deformation.transform


@pytest.mark.parametrize("curvature, interpolated", [(0.0, "all"), (0.008, "some"), (0.3, "none")])
def test_interpolated_voxels_are_within_tolerance(fog, curvature, interpolated):
    """Voxels that keep x interpolated from the lattice (their cell's edge and centre residuals bound the
    cell's) are within the tolerance when checked one by one, as the voxels that Newton solves: under an
    affine pose every cell is interpolated, under a strong bend none, in between some; the result is that
    of the inverse map without interpolation, within the tolerance."""
    tolerance = 0.01
    bend = lambda v: v * [1.2, 0.9, 1.0] + curvature * v[:, [0]] ** 2 * [0, 0, 1] + 0.2 * v[:, [1]] * [1, 0, 0]  # noqa: E731
    results, fmap, transform = _inverse_maps(fog, bend, tolerance)
    (ijk, x, _, ok, report), (ijk0, x0, _, ok0, report0) = results[True], results[False]
    np.testing.assert_array_equal(ijk, ijk0)
    assert ok.all() and ok0.all() and report0.interpolated == 0
    assert {"all": report.interpolated == len(ijk), "some": 0 < report.interpolated < len(ijk),
            "none": report.interpolated == 0}[interpolated], (report.interpolated, len(ijk))
    residual = np.linalg.norm(transform.to_index(fmap(x)) - ijk, axis=1)
    assert residual.max() < tolerance
    assert report.max_residual >= residual.max() * (1 - 1e-9)   # the reported bound is no lower than the truth
    if interpolated != "none":
        assert report.evaluations < report0.evaluations
    np.testing.assert_array_less(np.linalg.norm(transform.to_index(x) - transform.to_index(x0), axis=1),
                                 2 * tolerance)


def test_interpolation_bounds_of_a_quadratic_map_are_its_error():
    """For an inverse map quadratic along one axis, the cell's bound is the interpolation's error at the
    midpoints of its edges along that axis (known in closed form), on cells where the curvature differs."""
    from spacedeform.deformation.volume.grid import interpolation_bounds
    from spacedeform.deformation.volume.keys import CORNERS, LATTICE
    from spacedeform.deformation.volume.transform import IndexTransform

    class Quadratic:   # f^-1(y) = y + c (y_x^2, 0, 0) in index space, f its exact inverse
        c = 0.01

        def __call__(self, x):
            u = x[:, 0]
            y = x.copy()
            y[:, 0] = (-1 + np.sqrt(1 + 4 * self.c * u)) / (2 * self.c)
            return y

    grid = pyopenvdb.FloatGrid()
    transform = IndexTransform(grid)
    cells = np.array([[0, 0, 0], [4, 8, 0], [40, 0, 4]])
    nodes = (cells[:, None, :] + LATTICE * CORNERS[None]).reshape(-1, 3).astype(np.float64)
    node_x = nodes + Quadratic.c * nodes[:, [0]] ** 2 * [1, 0, 0]
    bounds = interpolation_bounds(cells, np.arange(len(nodes)).reshape(-1, 8), node_x, Quadratic(), transform)
    # the error of interpolating c y^2 over a cell of width 4 is c * 4 = 0.04 in x at the midpoint; in y
    # (f' = 1 / (1 + 2 c y)) it is that over 1 + 2 c y_mid
    expected = Quadratic.c * LATTICE ** 2 / 4 / (1 + 2 * Quadratic.c * (cells[:, 0] + LATTICE / 2))
    np.testing.assert_allclose(bounds, expected, rtol=0.05)
