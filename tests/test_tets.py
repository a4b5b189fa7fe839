"""Tetrahedral meshes and volume ARAP: TetMesh, its files (meshio), the volume cotangent weights,
ARAP on tetrahedra (rigid motions, descent, libigl), and tetrahedralize (TetGen, fTetWild)."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import spacedeform as sd
from spacedeform.geometry import GeometryError
from spacedeform.mesh.operators import TET_EDGES, tet_edge_weights
from spacedeform.geometry.tets import signed_volumes


def kuhn_grid(n):
    """The unit cube as n^3 cubes of 6 Kuhn tetrahedra (dihedral angles 45, 60, 90 degrees: every
    cotangent weight is non-negative)."""
    index = np.arange((n + 1) ** 3).reshape((n + 1,) * 3)
    vertices = np.stack(np.meshgrid(*(np.linspace(0, 1, n + 1),) * 3, indexing="ij"), -1).reshape(-1, 3)
    tets = []
    for i, j, k in np.ndindex(n, n, n):
        c = [index[i + a, j + b, k + d] for a in (0, 1) for b in (0, 1) for d in (0, 1)]
        tets += [[c[0], c[1], c[3], c[7]], [c[0], c[3], c[2], c[7]], [c[0], c[2], c[6], c[7]],
                 [c[0], c[6], c[4], c[7]], [c[0], c[4], c[5], c[7]], [c[0], c[5], c[1], c[7]]]
    return vertices, np.array(tets)


def test_tet_mesh_orients_validates_and_bounds():
    vertices, tets = kuhn_grid(2)
    flipped = tets.copy()
    flipped[::2] = flipped[::2][:, [1, 0, 2, 3]]
    mesh = sd.TetMesh(vertices, flipped)
    assert mesh.volume() == pytest.approx(1.0)
    boundary = sd.Cage(mesh.vertices, mesh.boundary_triangles())      # closed, manifold, outward
    assert boundary.signed_volume() == pytest.approx(1.0)
    bad = tets.copy()
    bad[5] = [bad[5, 0], bad[5, 0], bad[5, 1], bad[5, 2]]
    with pytest.raises(GeometryError, match=r"degenerate tetrahedra .*\[5\]"):
        sd.TetMesh(vertices, bad)
    with pytest.raises(GeometryError, match="out of range"):
        sd.TetMesh(vertices, tets + 1000)


def test_volume_cotangent_weights_reproduce_the_stiffness_identity():
    """For a tetrahedron with acute dihedral angles (weights unclamped), sum_e w_e e e^T = V I."""
    vertices = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], float)   # regular
    vertices = vertices @ np.diag([1.0, 1.1, 0.95])
    tets = np.array([[0, 1, 2, 3]])
    mesh = sd.TetMesh(vertices, tets)
    w = tet_edge_weights(mesh.vertices, mesh.tets)
    assert np.all(w > 0)
    edges = mesh.vertices[mesh.tets[0, TET_EDGES[:, 0]]] - mesh.vertices[mesh.tets[0, TET_EDGES[:, 1]]]
    np.testing.assert_allclose(np.einsum("e,ei,ej->ij", w[0], edges, edges), mesh.volume() * np.eye(3), atol=1e-12)


@pytest.mark.parametrize("extension", [".mesh", ".msh", ".vtk", ".node"])
def test_tet_files_round_trip(tmp_path, extension):
    vertices, tets = kuhn_grid(2)
    mesh = sd.TetMesh(vertices, tets, vertex_attributes={"temperature": np.arange(len(vertices), dtype=float)})
    sd.write(tmp_path / f"cube{extension}", mesh)
    back = sd.read(tmp_path / f"cube{extension}")
    assert isinstance(back, sd.TetMesh)
    np.testing.assert_allclose(back.vertices, mesh.vertices, atol=1e-12)
    np.testing.assert_array_equal(np.sort(back.tets, axis=1), np.sort(mesh.tets, axis=1))
    if extension in (".msh", ".vtk"):
        np.testing.assert_array_equal(back.vertex_attributes["temperature"], np.arange(len(vertices)))
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        ["cube.node", "cube.ele"] if extension == ".node" else [f"cube{extension}"])


def test_bad_tet_files_are_refused(tmp_path):
    vertices, tets = kuhn_grid(1)
    sd.write(tmp_path / "cube.msh", sd.TetMesh(vertices, tets))
    data = (tmp_path / "cube.msh").read_bytes()
    (tmp_path / "cut.msh").write_bytes(data[: len(data) // 2])
    with pytest.raises(sd.GeometryFileError, match="cut.msh"):
        sd.read(tmp_path / "cut.msh")
    sd.write(tmp_path / "cube.node", sd.TetMesh(vertices, tets))
    (tmp_path / "cube.ele").unlink()
    with pytest.raises(sd.GeometryFileError, match="needs both files of the pair"):
        sd.read(tmp_path / "cube.node")


def test_volume_arap_rigid_motions_descent_and_surface_energies_refused():
    vertices, tets = kuhn_grid(3)
    mesh = sd.TetMesh(vertices, tets)
    handles = np.array([0, 63, 3, 48, 15])
    arap = sd.ARAP(mesh, handles, energy="elements")
    R = Rotation.from_rotvec([0.3, 0.2, 1.0]).as_matrix()
    np.testing.assert_allclose(arap.solve(vertices[handles] @ R.T + 2.0), vertices @ R.T + 2.0, atol=1e-12)
    np.testing.assert_allclose(arap.solve(vertices[handles]), vertices, atol=1e-12)
    targets = vertices[handles].copy()
    targets[1] += [0.3, 0.1, 0.0]
    arap.solve(targets, iterations=20)
    history = np.array(arap.energy_history)
    assert np.all(np.diff(history) <= 1e-12 * history[0]) and arap.factorizations == 1
    with pytest.raises(ValueError, match="a tetrahedral mesh takes energy='elements'"):
        sd.ARAP(mesh, handles, energy="spokes")


def test_volume_arap_agrees_with_libigl():
    igl = pytest.importorskip("igl")
    vertices, tets = kuhn_grid(3)
    mesh = sd.TetMesh(vertices, tets)
    handles = np.array([0, 63, 3, 48, 15])
    targets = vertices[handles].copy()
    targets[1] += [0.3, 0.1, 0.0]
    data = igl.ARAPData()
    data.energy = igl.ARAP_ENERGY_TYPE_ELEMENTS
    data.max_iter = 10
    igl.arap_precomputation(mesh.vertices, mesh.tets.astype(np.int64), 3, handles.astype(np.int32), data)
    theirs = igl.arap_solve(targets, data, mesh.vertices.copy())
    ours = sd.ARAP(mesh, handles, energy="elements").solve(targets, iterations=10, initial=mesh.vertices)
    np.testing.assert_allclose(ours, theirs, atol=1e-5)


def test_tetrahedralize_with_tetgen_keeps_the_surface():
    pytest.importorskip("tetgen")
    from spacedeform.datasets import icosphere

    vertices, triangles = icosphere(3, 1.0)
    mesh = sd.tetrahedralize((vertices, triangles), max_volume=0.002)
    assert isinstance(mesh, sd.TetMesh)
    np.testing.assert_array_equal(mesh.vertices[:len(vertices)], vertices)
    boundary = {tuple(sorted(face)) for face in mesh.boundary_triangles()}
    assert boundary == {tuple(sorted(face)) for face in triangles}
    assert mesh.volume() == pytest.approx(sd.Cage(vertices, triangles).signed_volume(), rel=1e-9)
    volumes = signed_volumes(mesh.vertices, mesh.tets)
    assert volumes.min() > 0 and np.mean(volumes <= 0.002) > 0.95 and volumes.max() < 2 * 0.002
    with pytest.raises(ValueError, match="max_volume must be a positive number"):
        sd.tetrahedralize((vertices, triangles), max_volume=-1)
    with pytest.raises(ValueError, match="method must be one of tetgen, ftetwild"):
        sd.tetrahedralize((vertices, triangles), method="delaunay")


def test_tetgen_refuses_a_self_intersecting_surface_without_leaving_files(tmp_path, monkeypatch):
    pytest.importorskip("tetgen")
    from spacedeform.datasets import icosphere

    vertices, triangles = icosphere(1, 1.0)
    crossing = np.vstack([vertices, vertices * 0.5 + [0.6, 0.0, 0.0]])
    monkeypatch.chdir(tmp_path)
    with pytest.raises(GeometryError, match="TetGen cannot fill this surface.*self-intersections"):
        sd.tetrahedralize((crossing, np.vstack([triangles, triangles + len(vertices)])))
    assert list(tmp_path.iterdir()) == []


def test_tetrahedralize_with_ftetwild_fills_a_closed_mesh(tmp_path, monkeypatch):
    pytest.importorskip("pytetwild")
    from spacedeform.datasets import icosphere

    vertices, triangles = icosphere(3, 1.0)
    monkeypatch.chdir(tmp_path)
    mesh = sd.tetrahedralize((vertices, triangles), max_volume=0.002, method="ftetwild")
    assert list(tmp_path.iterdir()) == []
    assert isinstance(mesh, sd.TetMesh)
    sphere = sd.Cage(vertices, triangles).signed_volume()
    assert mesh.volume() == pytest.approx(sphere, rel=0.02)
    assert np.mean(np.abs(mesh.volume() / len(mesh.tets))) < 0.002
    sd.Cage(mesh.vertices, mesh.boundary_triangles())    # a closed, manifold, outward boundary
