"""Tests of spacedeform.datasets (procedural shapes, synthetic scan, cages, registry) and the demo."""
import importlib
import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest


def _datasets():
    """``spacedeform.datasets``; falls back to loading ``datasets/`` from the source tree when not installed."""
    try:
        return importlib.import_module("spacedeform.datasets")
    except ModuleNotFoundError:
        import spacedeform

        folder = Path(__file__).resolve().parents[1] / "datasets"
        spec = importlib.util.spec_from_file_location(
            "spacedeform.datasets", folder / "__init__.py", submodule_search_locations=[str(folder)])
        module = importlib.util.module_from_spec(spec)
        sys.modules["spacedeform.datasets"] = module
        spec.loader.exec_module(module)
        spacedeform.datasets = module
        return module


ds = _datasets()


def _closed_outward(vertices, triangles):
    t = np.asarray(triangles)
    directed = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])
    _, counts = np.unique(directed, axis=0, return_counts=True)
    assert counts.max() == 1, "a directed edge appears twice (inconsistent orientation)"
    _, counts = np.unique(np.sort(directed, axis=1), axis=0, return_counts=True)
    assert np.all(counts == 2), "an undirected edge is not shared by exactly two faces"
    v0, v1, v2 = (vertices[t[:, k]] for k in range(3))
    volume = np.einsum("ij,ij->i", v0, np.cross(v1, v2)).sum() / 6.0
    assert volume > 0
    return volume


def _winding_numbers(points, vertices, triangles):
    """Generalized winding number (Van Oosterom-Strackee solid angles / 4 pi)."""
    w = np.zeros(len(points))
    for tri in np.asarray(triangles):
        a, b, c = (vertices[i] - points for i in tri)
        la, lb, lc = (np.linalg.norm(x, axis=1) for x in (a, b, c))
        num = np.einsum("ij,ij->i", a, np.cross(b, c))
        den = (la * lb * lc + np.einsum("ij,ij->i", a, b) * lc + np.einsum("ij,ij->i", b, c) * la
               + np.einsum("ij,ij->i", c, a) * lb)
        w += 2 * np.arctan2(num, den)
    return w / (4 * np.pi)


# -- icosphere, uniform_ball ---------------------------------------------------------------------

@pytest.mark.parametrize("subdivisions, n_vertices", [(0, 12), (1, 42), (2, 162), (3, 642)])
def test_icosphere_counts_closed_outward(subdivisions, n_vertices):
    v, t = ds.icosphere(subdivisions, radius=1.3)
    assert v.shape == (n_vertices, 3) and v.dtype == np.float64
    assert t.shape == (20 * 4 ** subdivisions, 3) and t.dtype == np.int64
    assert np.allclose(np.linalg.norm(v, axis=1), 1.3)
    assert len(np.unique(t)) == n_vertices
    volume = _closed_outward(v, t)
    assert volume < 4 / 3 * np.pi * 1.3 ** 3
    # every face normal points outwards
    n = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
    assert np.all(np.einsum("ij,ij->i", n, v[t].mean(axis=1)) > 0)


def test_icosphere_rejects_bad_input():
    with pytest.raises(ValueError):
        ds.icosphere(-1)
    with pytest.raises(TypeError):
        ds.icosphere(1.5)
    with pytest.raises(ValueError):
        ds.icosphere(1, radius=0)


def test_uniform_ball_inside_and_uniform():
    p = ds.uniform_ball(20000, radius=1.3, seed=3)
    assert p.shape == (20000, 3) and p.dtype == np.float64
    r = np.linalg.norm(p, axis=1)
    assert r.max() <= 1.3
    # radial CDF of a uniform ball: (r / R)**3
    for q in (0.25, 0.5, 0.75, 0.9):
        assert abs(np.mean(r <= 1.3 * q) - q ** 3) < 0.015
    assert np.all(np.abs(p.mean(axis=0)) < 0.03)
    assert np.array_equal(p, ds.uniform_ball(20000, radius=1.3, seed=3))
    assert not np.array_equal(p, ds.uniform_ball(20000, radius=1.3, seed=4))
    assert ds.uniform_ball(0).shape == (0, 3)


# -- synthetic scan, cages -----------------------------------------------------------------------

@pytest.fixture(scope="module")
def scan():
    return ds.synthetic_scan(40_000, seed=7)


def test_synthetic_scan_shape_dtypes(scan):
    from spacedeform.geometry import PointCloud

    assert isinstance(scan, PointCloud)
    assert scan.points.shape == (40_000, 3) and scan.points.dtype == np.float64
    assert scan.normals.shape == (40_000, 3) and scan.normals.dtype == np.float64
    assert np.all(np.isfinite(scan.points)) and np.all(np.isfinite(scan.normals))
    assert np.allclose(np.linalg.norm(scan.normals, axis=1), 1.0)
    for name in ("red", "green", "blue"):
        assert scan.attributes[name].dtype == np.uint8 and scan.attributes[name].shape == (40_000,)
    rgb = np.stack([scan.attributes[k] for k in ("red", "green", "blue")], 1)
    assert len(np.unique(rgb, axis=0)) > 50  # a colour pattern, not one colour
    outlier = scan.attributes["outlier"]
    assert 0 < outlier.sum() < 0.01 * len(scan)
    # long along z, normals mostly outward from the axis
    extent = np.ptp(scan.points, axis=0)
    assert extent[2] > 3 * max(extent[0], extent[1])
    radial = scan.points.copy()
    radial[:, 2] -= np.clip(radial[:, 2], -ds.scan.HALF_LENGTH, ds.scan.HALF_LENGTH)
    assert np.mean(np.einsum("ij,ij->i", radial, scan.normals)[~outlier] > 0) > 0.999
    # scanner-like density: the side facing the scanner is denser
    facing = scan.normals[~outlier] @ ds.scan.SCANNER_DIRECTION
    assert np.sum(facing > 0.5) > 2 * np.sum(facing < -0.5)


def test_synthetic_scan_deterministic():
    a, b, c = ds.synthetic_scan(3000, seed=1), ds.synthetic_scan(3000, seed=1), ds.synthetic_scan(3000, seed=2)
    assert np.array_equal(a.points, b.points) and np.array_equal(a.normals, b.normals)
    assert np.array_equal(a.attributes["red"], b.attributes["red"])
    assert not np.array_equal(a.points, c.points)


def test_scan_cage_encloses_scan_and_validates(scan):
    from spacedeform.mesh.cage import Cage

    v, t = ds.scan_cage()
    assert v.dtype == np.float64 and t.dtype == np.int64 and len(v) <= 400
    _closed_outward(v, t)
    Cage(v, t)  # raises CageError on an open, non-manifold or inward cage
    w = _winding_numbers(scan.points[::4], v, t)
    assert np.all(w > 0.5)
    r = np.hypot(scan.points[:, 0], scan.points[:, 1])
    assert r.max() <= ds.SCAN_BOUNDS["radius"]
    assert np.abs(scan.points[:, 2]).max() <= ds.SCAN_BOUNDS["half_height"]
    # points outside are not enclosed
    assert np.all(_winding_numbers(np.array([[0.0, 0.0, 10.0], [3.0, 0.0, 0.0]]), v, t) < 0.5)


def test_posed_cage(scan):
    from spacedeform.mesh.cage import Cage

    v, t = ds.scan_cage()
    v_before = v.copy()
    posed = ds.posed_cage(v, bend=80, twist=60)
    assert np.array_equal(v, v_before)
    assert posed.shape == v.shape and np.all(np.isfinite(posed))
    assert np.abs(posed - v).max() > 0.5
    Cage(posed, t)  # still a valid cage
    # rigid pieces: each ring keeps its shape (bend and twist move rings rigidly near the axis)
    sides = 8
    ring0 = posed[:sides]
    assert np.allclose(np.linalg.norm(ring0 - ring0.mean(0), axis=1),
                       np.linalg.norm(v[:sides] - v[:sides].mean(0), axis=1), rtol=0.35)
    # smooth in the ring index: second differences of ring centres are small and even
    rings = len(v[:-2]) // sides
    centres = posed[: rings * sides].reshape(rings, sides, 3).mean(axis=1)
    second = np.linalg.norm(np.diff(centres, 2, axis=0), axis=1)
    assert second.max() < 1.5 * second.min() + 1e-9
    # the end directions differ by the bend angle
    d0, d1 = centres[1] - centres[0], centres[-1] - centres[-2]
    angle = np.degrees(np.arccos(d0 @ d1 / np.linalg.norm(d0) / np.linalg.norm(d1)))
    assert 60 < angle < 80
    assert np.allclose(ds.posed_cage(v, bend=0, twist=0), v)


# -- registry ------------------------------------------------------------------------------------

def test_registry_matches_sha256sums():
    from conftest import shared_data_dir

    root = shared_data_dir()
    if root is None:
        pytest.skip("no shared test data folder")
    sums = root / "SHA256SUMS"
    listed = {}
    for line in sums.read_text().splitlines():
        if line.strip():
            digest, name = line.split(None, 1)
            name = name.strip()
            listed[name[2:] if name.startswith("./") else name] = digest
    assert listed == ds.SHARED_FILES


def test_registry_verifies_real_file():
    from conftest import shared_data

    real = shared_data("cages-gc-bar/bar_cage_3d.obj")
    root = real.parents[1]
    assert ds.shared_file("cages-gc-bar/bar_cage_3d.obj", root=root) == root / "cages-gc-bar/bar_cage_3d.obj"
    assert ds.shared_file("./cages-gc-bar/bar_cage_3d.obj", root=root).is_file()


def test_registry_rejects_wrong_hash_and_missing(tmp_path, monkeypatch):
    (tmp_path / "scans").mkdir()
    (tmp_path / "scans" / "bunny_watertight.obj").write_text("v 0 0 0\n")
    with pytest.raises(ds.SharedFileError, match="SHA-256"):
        ds.shared_file("scans/bunny_watertight.obj", root=tmp_path)
    with pytest.raises(ValueError):
        ds.shared_file("scans/bunny_watertight.obj", root=tmp_path)
    with pytest.raises(FileNotFoundError):
        ds.shared_file("scans/armadillo.obj", root=tmp_path)
    with pytest.raises(KeyError):
        ds.shared_file("scans/not-registered.obj", root=tmp_path)
    # a right hash passes; the environment variable gives the default root
    good = tmp_path / "mine.txt"
    good.write_bytes(b"hello")
    registry = {"mine.txt": ds.sha256_of(good)}
    monkeypatch.setenv("SPACEDEFORM_SHARED_DATA", str(tmp_path))
    assert ds.shared_file("mine.txt", registry=registry) == tmp_path / "mine.txt"


# -- demo ----------------------------------------------------------------------------------------

def _png_ok(path):
    data = Path(path).read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000


def test_demo_picture_and_ply_with_stand_in(tmp_path):
    """The picture and the PLY outputs, with a stand-in deformation (the cage map applied to the points)."""
    from spacedeform.cli.demo import before_after_picture
    from spacedeform.geometry import TriangleMesh

    scan = ds.synthetic_scan(5000, seed=0)
    v, t = ds.scan_cage()
    posed = ds.posed_cage(v)
    moved = ds.posed_cage(np.concatenate([v, scan.points]))[len(v):]  # same z extent as the cage
    deformed = scan.moved(moved, normals=scan.normals)
    out = before_after_picture(tmp_path / "sub" / "before_after.png", scan, deformed, v, posed, t)
    _png_ok(out)
    try:
        from spacedeform.io import read, write
    except ImportError:
        pytest.skip("spacedeform.io not ready")
    write(tmp_path / "scan.ply", deformed)
    write(tmp_path / "cage.ply", TriangleMesh(posed, t))
    back = read(tmp_path / "scan.ply")
    assert np.allclose(back.points, deformed.points)
    assert np.array_equal(np.asarray(back.attributes["red"]), scan.attributes["red"])


@pytest.mark.slow
def test_run_demo(tmp_path):
    try:
        importlib.import_module("spacedeform.deformation.one_pass").deform
    except (ImportError, AttributeError):
        pytest.skip("spacedeform.deformation.one_pass.deform not ready")
    from spacedeform.cli.demo import run_demo

    result = run_demo(tmp_path / "out", n_points=5000, device="numpy", dtype="float64", progress=False)
    for name in ("scan_rest.ply", "scan_deformed.ply", "cage_rest.ply", "cage_posed.ply", "before_after.png",
                 "scan_handles.ply", "cage_handles.ply", "handles_before_after.png"):
        assert (tmp_path / "out" / name).is_file()
    _png_ok(tmp_path / "out" / "before_after.png")
    _png_ok(tmp_path / "out" / "handles_before_after.png")
    assert set(result["timings"]) >= {"generate", "deform", "write", "picture", "total"}
    assert result["paths"]["before_after"] == tmp_path / "out" / "before_after.png"
