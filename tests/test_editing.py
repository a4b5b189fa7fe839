"""Handle-driven surface deformation: ARAP (three energies) and Laplacian editing. Invariants (rigid
motions, rest shape, energy descent, one factorisation), agreement with libigl, bad input, real scans."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import spacedeform as sd
from conftest import shared_data
from spacedeform.datasets import icosphere
from spacedeform.editing.arap import ENERGIES
from spacedeform.editing.rotations import best_rotations
from spacedeform.geometry import GeometryError
from spacedeform.mesh.operators import laplacian

HANDLES = [0, 5, 100, 130, 160]


@pytest.fixture(scope="module")
def sphere():
    return icosphere(2, 1.0)


def grid_patch(n=12):
    """An open square patch of 2 n^2 triangles in the z = 0 plane."""
    x, y = np.meshgrid(np.linspace(0, 1, n + 1), np.linspace(0, 1, n + 1))
    vertices = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)
    index = np.arange(x.size).reshape(n + 1, n + 1)
    a, b, c, d = index[:-1, :-1].ravel(), index[:-1, 1:].ravel(), index[1:, 1:].ravel(), index[1:, :-1].ravel()
    return vertices, np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])


def bent_targets(vertices, handles):
    targets = vertices[handles].copy()
    targets[0] += [0.0, 0.0, 0.4]
    targets[2] += [0.2, 0.0, 0.0]
    return targets


def test_best_rotations_are_rotations_closest_to_the_covariance():
    rng = np.random.default_rng(0)
    covariance = rng.normal(size=(200, 3, 3))
    R = best_rotations(covariance)
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    # no random rotation gets closer: trace(R^T S) is maximal
    best = np.einsum("nij,nij->n", R, covariance)
    for _ in range(20):
        other = Rotation.random(200, random_state=rng).as_matrix()
        assert np.all(np.einsum("nij,nij->n", other, covariance) <= best + 1e-12)


def test_laplacian_is_symmetric_positive_semidefinite_and_kills_constants(sphere):
    v, t = sphere
    for weights in ("cotangent", "uniform"):
        L = laplacian(v, t, weights)
        assert abs(L - L.T).max() < 1e-12
        np.testing.assert_allclose(L @ np.ones(len(v)), 0.0, atol=1e-12)
        assert np.linalg.eigvalsh(L.toarray()).min() > -1e-10


@pytest.mark.parametrize("energy", ENERGIES)
@pytest.mark.parametrize("angle", [30.0, 170.0])
def test_arap_reproduces_rigid_motions(sphere, energy, angle):
    v, t = sphere
    axis = np.array([1.0, 2.0, 0.5]) / np.linalg.norm([1.0, 2.0, 0.5])
    R = Rotation.from_rotvec(np.radians(angle) * axis).as_matrix()
    shift = np.array([0.3, -1.0, 2.0])
    arap = sd.ARAP((v, t), HANDLES, energy=energy)
    moved = arap.solve(v[HANDLES] @ R.T + shift)
    np.testing.assert_allclose(moved, v @ R.T + shift, atol=1e-10)


@pytest.mark.parametrize("energy", ["spokes", "spokes_and_rims"])
def test_arap_iterations_converge_to_a_rigid_motion_from_the_rest_shape(sphere, energy):
    v, t = sphere
    R = Rotation.from_rotvec(np.radians(30) * np.array([0.0, 0.6, 0.8])).as_matrix()
    arap = sd.ARAP((v, t), HANDLES, energy=energy)
    moved = arap.solve(v[HANDLES] @ R.T, iterations=300, initial=v)
    np.testing.assert_allclose(moved, v @ R.T, atol=1e-8)


@pytest.mark.parametrize("weights", ["cotangent", "uniform"])
@pytest.mark.parametrize("energy", ENERGIES)
def test_zero_motion_gives_the_rest_shape_and_energy_never_increases(sphere, energy, weights):
    v, t = sphere
    arap = sd.ARAP((v, t), HANDLES, energy=energy, weights=weights)
    np.testing.assert_allclose(arap.solve(v[HANDLES]), v, atol=1e-12)
    arap.solve(bent_targets(v, HANDLES), iterations=30)
    history = np.array(arap.energy_history)
    assert len(history) == 30 and history[0] > 0
    assert np.all(np.diff(history) <= 1e-12 * history[0])


def test_a_new_pose_reuses_the_factorisation(sphere):
    v, t = sphere
    arap = sd.ARAP((v, t), HANDLES)
    for scale in (0.1, 0.2, 0.3):
        arap.solve(v[HANDLES] + scale)
    assert arap.factorizations == 1
    editor = sd.LaplacianEditor((v, t), HANDLES)
    editor.solve(v[HANDLES])
    editor.solve(v[HANDLES] + 1)
    assert editor.factorizations == 1
    editor.solve(v[HANDLES], handle_weight=3.0)
    assert editor.factorizations == 2


def test_tolerance_stops_early(sphere):
    v, t = sphere
    arap = sd.ARAP((v, t), HANDLES)
    arap.solve(bent_targets(v, HANDLES), iterations=500, tolerance=1e-3)
    history = arap.energy_history
    assert len(history) < 500
    assert history[-2] - history[-1] <= 1e-3 * history[-2]


@pytest.mark.parametrize("energy", ["spokes", "spokes_and_rims", "elements"])
def test_arap_agrees_with_libigl(sphere, energy):
    """libigl's arap_precomputation / arap_solve, same weights, start and iterations (its rotations
    are fitted in single precision: agreement to 1e-4 of a 0.4 displacement)."""
    igl = pytest.importorskip("igl")
    v, t = sphere
    handles = np.array(HANDLES)
    targets = bent_targets(v, handles)
    data = igl.ARAPData()
    data.energy = {"spokes": igl.ARAP_ENERGY_TYPE_SPOKES, "spokes_and_rims": igl.ARAP_ENERGY_TYPE_SPOKES_AND_RIMS,
                   "elements": igl.ARAP_ENERGY_TYPE_ELEMENTS}[energy]
    data.max_iter = 10
    igl.arap_precomputation(v, t.astype(np.int64), 3, handles.astype(np.int32), data)
    theirs = igl.arap_solve(targets, data, v.copy())
    ours = sd.ARAP((v, t), handles, energy=energy).solve(targets, iterations=10, initial=v)
    assert np.abs(theirs - v).max() > 0.1
    np.testing.assert_allclose(ours, theirs, atol=4e-4)


def test_smooth_rotations_are_smoother_than_arap_on_the_same_pose():
    v, t = icosphere(3, 1.0)
    handles = [0, 5, 100, 300, 600]
    targets = v[handles].copy()
    targets[0] += [0.0, 0.0, 0.5]
    targets[2] += [0.3, 0.0, 0.0]
    plain = sd.ARAP((v, t), handles, energy="spokes")
    smooth = sd.ARAP((v, t), handles, energy="smooth_rotations")
    rough_plain = smooth.rigidity.roughness(plain.rigidity.rotations(plain.solve(targets, iterations=20)))
    smooth.solve(targets, iterations=20)
    rough_smooth = smooth.rigidity.roughness(smooth.rigidity.previous)
    assert rough_smooth < 0.5 * rough_plain
    with pytest.raises(ValueError, match="smoothness applies to energy='smooth_rotations' only"):
        sd.ARAP((v, t), handles, smoothness=0.1)
    stiffer = sd.ARAP((v, t), handles, energy="smooth_rotations", smoothness=0.2)
    stiffer.solve(targets, iterations=20)
    assert stiffer.rigidity.roughness(stiffer.rigidity.previous) / 0.2 < rough_smooth / 0.02


def test_open_mesh_and_several_components():
    v, t = grid_patch()
    corners = [0, 12, 156, 168]
    targets = v[corners].copy()
    targets[3] += [0.0, 0.0, 0.5]
    moved = sd.ARAP((v, t), corners).solve(targets, iterations=20)
    np.testing.assert_allclose(moved[corners], targets, atol=1e-12)
    assert np.isfinite(moved).all() and np.abs(moved).max() < 3
    both = (np.vstack([v, v + [2.0, 0.0, 0.0]]), np.vstack([t, t + len(v)]))
    moved = sd.ARAP(both, corners + [c + len(v) for c in corners]).solve(np.vstack([targets, targets + [2, 0, 0]]),
                                                                         initial=both[0])
    np.testing.assert_allclose(moved[:len(v)] + [2.0, 0.0, 0.0], moved[len(v):], atol=1e-10)   # independent
    with pytest.raises(ValueError, match="parts of the mesh hold no handle"):
        sd.ARAP(both, corners)


def test_bad_input_is_refused_by_name(sphere):
    v, t = sphere
    with pytest.raises(GeometryError, match=r"degenerate triangles .*\[3\]"):
        bad = t.copy()
        bad[3] = [bad[3, 0], bad[3, 0], bad[3, 1]]
        sd.ARAP((v, bad), HANDLES)
    with pytest.raises(ValueError, match=r"handles \[9999\] \(rows \[1\]\) are not vertices"):
        sd.ARAP((v, t), [0, 9999])
    with pytest.raises(ValueError, match=r"handles repeat vertices \[5\]"):
        sd.LaplacianEditor((v, t), [5, 1, 5])
    with pytest.raises(ValueError, match="non-empty sequence"):
        sd.ARAP((v, t), [])
    arap = sd.ARAP((v, t), HANDLES)
    with pytest.raises(ValueError, match=r"targets must have shape \(5, 3\)"):
        arap.solve(v[:4])
    nan = v[HANDLES].copy()
    nan[2, 1] = np.nan
    with pytest.raises(ValueError, match=r"targets of handles \[2\] are not finite"):
        arap.solve(nan)
    with pytest.raises(ValueError, match="energy must be one of"):
        sd.ARAP((v, t), HANDLES, energy="stiff")


@pytest.mark.parametrize("rotations", ["none", "implicit"])
def test_laplacian_editing_rest_shape_and_translations(sphere, rotations):
    v, t = sphere
    editor = sd.LaplacianEditor((v, t), HANDLES, rotations=rotations)
    np.testing.assert_allclose(editor.solve(v[HANDLES]), v, atol=1e-12)
    np.testing.assert_allclose(editor.solve(v[HANDLES] + [1.0, -2.0, 0.5]), v + [1.0, -2.0, 0.5], atol=1e-11)


def _anisotropy(rest, moved, triangles):
    """Mean ratio of the singular values of each triangle's deformation gradient (1: no shear)."""
    edges = np.stack([rest[triangles[:, 1]] - rest[triangles[:, 0]], rest[triangles[:, 2]] - rest[triangles[:, 0]]], 2)
    moved_edges = np.stack([moved[triangles[:, 1]] - moved[triangles[:, 0]],
                            moved[triangles[:, 2]] - moved[triangles[:, 0]]], 2)
    s = np.linalg.svd(moved_edges @ np.linalg.pinv(edges), compute_uv=False)
    return float((s[:, 0] / s[:, 1]).mean())


def test_implicit_rotations_shear_the_detail_less():
    v, t = icosphere(3, 1.0)
    top, bottom = np.flatnonzero(v[:, 2] > 0.8), np.flatnonzero(v[:, 2] < -0.8)
    handles = np.concatenate([top, bottom])
    R = Rotation.from_rotvec([0.0, 0.5, 0.0]).as_matrix()
    targets = v[handles].copy()
    targets[:len(top)] = (v[top] - [0, 0, 0.9]) @ R.T + [0, 0, 0.9]
    plain = sd.LaplacianEditor((v, t), handles).solve(targets)
    implicit = sd.LaplacianEditor((v, t), handles, rotations="implicit").solve(targets)
    assert _anisotropy(v, implicit, t) - 1 < 0.9 * (_anisotropy(v, plain, t) - 1)


@pytest.mark.slow
@pytest.mark.parametrize("energy", ENERGIES)
def test_real_scan_stays_bounded_and_energy_decreases(energy):
    """The shared bunny: 2 % of its edges have negative cotangent weights (libigl's spokes energy
    diverges on it); the clamped weights keep every energy bounded and decreasing."""
    mesh = sd.read(shared_data("scans/bunny_watertight.obj"), kind="mesh")
    v, t = mesh.vertices, mesh.triangles
    corners = v[t]
    obtuse = [np.einsum("fi,fi->f", corners[:, (k + 1) % 3] - corners[:, k], corners[:, (k + 2) % 3] - corners[:, k]) < 0
              for k in range(3)]
    assert np.mean(obtuse) > 0.01    # negative cotangents at more than 1 % of the corners (4.7 %)
    rng = np.random.default_rng(5)
    handles = rng.choice(len(v), 5, replace=False)
    size = np.linalg.norm(v.max(axis=0) - v.min(axis=0))
    targets = v[handles].copy()
    targets[0] += 0.15 * size * np.array([0.0, 1.0, 0.0])
    arap = sd.ARAP(mesh, handles, energy=energy)
    moved = arap.solve(targets, iterations=10)
    history = np.array(arap.energy_history)
    assert np.all(np.diff(history) <= 1e-10 * history[0])
    assert np.abs(moved - v).max() < 2 * 0.15 * size


@pytest.mark.parametrize("dtype, atol, per_condition", [("float64", 1e-12, 1e-13), ("float32", 2e-6, 4e-6)])
def test_rotation_kernel_matches_the_svd_twin(engine, dtype, atol, per_condition):
    """kernels/rotations.cl (Horn's quaternions, QCP) against the SVD with the det fix, on near-rotations
    (ARAP's usual case) to ``atol``, and on random covariances, reflections included, to
    ``per_condition`` times the problem's condition ``|S| / gap`` (the gap between Horn's two largest
    eigenvalues, ``2 (s2 + det(S) s3)``: where it closes, the best rotation is ill-determined)."""
    from spacedeform.editing.rotations import RotationKernel

    if dtype == "float64" and not engine.has_float64:
        pytest.skip("device without float64")
    rng = np.random.default_rng(3)
    covariances = rng.normal(size=(4000, 3, 3))
    near = Rotation.random(2000, random_state=4).as_matrix() * rng.uniform(0.5, 2.0, (2000, 1, 1))
    covariances[:2000] = near + 1e-3 * rng.normal(size=(2000, 3, 3))
    covariances[2000:2100] *= -1.0                                    # negative determinants
    R = RotationKernel(engine, dtype)(covariances)
    twin = best_rotations(covariances)
    error = np.abs(R - twin).max(axis=(1, 2))
    assert error[:2000].max() < atol
    singular = np.linalg.svd(covariances, compute_uv=False)
    gap = 2.0 * (singular[:, 1] + np.sign(np.linalg.det(covariances)) * singular[:, 2])
    condition = np.linalg.norm(covariances, axis=(1, 2)) / gap
    assert np.max(error / condition) < per_condition
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12 if dtype == "float64" else 1e-5)
    zero = RotationKernel(engine, dtype)(np.zeros((3, 3, 3)))
    np.testing.assert_array_equal(zero, np.broadcast_to(np.eye(3), (3, 3, 3)))


def test_arap_on_the_numpy_twin_matches_the_kernel(sphere, engine):
    v, t = sphere
    targets = bent_targets(v, HANDLES)
    kernel = sd.ARAP((v, t), HANDLES, device=engine).solve(targets)
    twin = sd.ARAP((v, t), HANDLES, device="numpy").solve(targets)
    np.testing.assert_allclose(kernel, twin, atol=1e-12)


def _tet_block():
    """A jittered 3 x 3 x 3 block of Kuhn tetrahedra (some volume cotangents negative, clamped)."""
    from test_tets import kuhn_grid

    vertices, tets = kuhn_grid(3)
    return vertices + np.random.default_rng(8).uniform(-0.05, 0.05, vertices.shape), tets


@pytest.mark.parametrize("energy", ["spokes", "spokes_and_rims", "elements", "volume"])
def test_local_global_kernel_matches_its_numpy_twin(sphere, engine, energy):
    """kernels/rotations.cl's arap_local_step + arap_rhs (covariances, rotations and right-hand side
    on the device) against RigidityEnergy.step's sparse products with the SVD, at bent positions."""
    from spacedeform.editing.arap import RigidityEnergy
    from spacedeform.editing.rotations import RotationKernel

    if not engine.has_float64:
        pytest.skip("device without float64")
    v, cells = _tet_block() if energy == "volume" else sphere
    energy = "elements" if energy == "volume" else energy
    positions = v + 0.1 * np.sin(3.0 * v[:, [1, 2, 0]])
    on_device = RigidityEnergy(v, cells, energy=energy, local_step=RotationKernel(engine))
    twin = RigidityEnergy(v, cells, energy=energy)
    assert on_device.kernel is not None and twin.kernel is None
    rhs, stretch, roughness = on_device.step(positions)
    twin_rhs, twin_stretch, twin_roughness = twin.step(positions)
    scale = np.abs(twin_rhs).max()
    np.testing.assert_allclose(rhs, twin_rhs, rtol=0, atol=1e-13 * scale)
    assert stretch == pytest.approx(twin_stretch, rel=1e-13) and roughness == twin_roughness == 0.0
    only, stretch_only, _ = on_device.step(positions, rotate=False)
    assert only is None and stretch_only == pytest.approx(stretch, rel=1e-13)
    # the stretch is p^T L p, and p . rhs the sum of trace(R^T S) over the rotations
    assert stretch == pytest.approx(float(np.sum(positions * (twin.matrix @ positions))), rel=1e-13)
    turned = np.einsum("rij,rij->", twin.rotations(positions), twin.covariances(positions).transpose(0, 2, 1))
    assert float(np.sum(positions * rhs)) == pytest.approx(turned, rel=1e-12)


@pytest.mark.parametrize("smoothness", [None, 0.5])
def test_smooth_rotation_kernel_matches_its_numpy_twin(sphere, engine, smoothness):
    """kernels/rotations.cl's arap_smooth_local_step (one colour class after another, the rotations
    kept on the device), arap_roughness and arap_rhs against RigidityEnergy.step's colour loop of
    sparse products with the SVD: rotations, right-hand side, stretch and roughness, over two sweeps
    from a rotated start, then a stretch-only pass that leaves the rotations alone."""
    from spacedeform.editing.arap import RigidityEnergy
    from spacedeform.editing.rotations import RotationKernel

    if not engine.has_float64:
        pytest.skip("device without float64")
    v, t = sphere
    on_device = RigidityEnergy(v, t, energy="smooth_rotations", smoothness=smoothness,
                               local_step=RotationKernel(engine))
    twin = RigidityEnergy(v, t, energy="smooth_rotations", smoothness=smoothness)
    assert on_device.kernel is not None and twin.kernel is None and len(twin.colours) > 2
    start = Rotation.from_rotvec([0.3, -0.2, 0.9]).as_matrix()
    on_device.start(start)
    twin.start(start)
    np.testing.assert_array_equal(on_device.previous, twin.previous)
    for sweep in range(2):
        positions = v @ start.T + (0.1 + 0.05 * sweep) * np.sin(3.0 * v[:, [1, 2, 0]])
        rhs, stretch, roughness = on_device.step(positions)
        twin_rhs, twin_stretch, twin_roughness = twin.step(positions)
        np.testing.assert_allclose(on_device.previous, twin.previous, rtol=0, atol=1e-12)
        np.testing.assert_allclose(rhs, twin_rhs, rtol=0, atol=1e-12 * np.abs(twin_rhs).max())
        assert stretch == pytest.approx(twin_stretch, rel=1e-13)
        assert roughness > 0 and roughness == pytest.approx(twin_roughness, rel=1e-10)
        assert roughness == pytest.approx(twin.roughness(on_device.previous), rel=1e-10)
    rotations = on_device.previous
    only, stretch_only, rough_only = on_device.step(positions, rotate=False)
    assert only is None and stretch_only == pytest.approx(twin_stretch, rel=1e-13) and rough_only == 0.0
    np.testing.assert_array_equal(on_device.previous, rotations)


def test_smooth_rotations_on_the_device_match_the_numpy_twin(sphere, engine):
    """A whole smooth-rotation ARAP solve on the device against device="numpy": the same positions and
    energy history to rounding, the energy never increasing, and a second pose starting afresh."""
    if not engine.has_float64:
        pytest.skip("device without float64")
    v, t = sphere
    kernel = sd.ARAP((v, t), HANDLES, energy="smooth_rotations", device=engine)
    twin = sd.ARAP((v, t), HANDLES, energy="smooth_rotations", device="numpy")
    assert kernel.rigidity.kernel is not None and twin.rigidity.kernel is None
    other = v[HANDLES] + [[0.0, 0.0, 0.0], [0.3, -0.2, 0.1], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]
    for targets in (bent_targets(v, HANDLES), other):
        moved, twin_moved = kernel.solve(targets, iterations=15), twin.solve(targets, iterations=15)
        np.testing.assert_allclose(moved, twin_moved, rtol=0, atol=1e-11)
        np.testing.assert_allclose(kernel.energy_history, twin.energy_history, rtol=1e-10)
        history = np.array(kernel.energy_history)
        assert np.all(np.diff(history) <= 1e-12 * history[0])


def test_energy_history_is_the_arap_energy(sphere, engine):
    """The history's energy (from the fused step's stretch and p . rhs) is
    sum w ||(p_a - p_b) - R (rest_a - rest_b)||^2 evaluated term by term, for one iteration from a
    bent start whose rotations are known."""
    from spacedeform.mesh.operators import cell_edges, half_edge_weights

    v, t = sphere
    start = v + 0.1 * np.sin(3.0 * v[:, [1, 2, 0]])
    arap = sd.ARAP((v, t), HANDLES, energy="elements", device=engine)
    moved = arap.solve(start[HANDLES], iterations=1, initial=start)
    rotations = arap.rigidity.rotations(start)                    # (F, 3, 3) of the one local step
    edges, w = cell_edges(t), half_edge_weights(v, t, "cotangent")   # (F, 3, 2), (F, 3)
    current = moved[edges[..., 0]] - moved[edges[..., 1]]
    rest = np.einsum("fij,fkj->fki", rotations, v[edges[..., 0]] - v[edges[..., 1]])
    direct = float(np.sum(np.clip(w, 0, None) * np.sum((current - rest) ** 2, axis=-1)))
    assert arap.rigidity.kernel is not None
    assert arap.energy_history == [pytest.approx(direct, rel=1e-10)]


def test_rotation_kernel_takes_counts_off_the_lanes(engine):
    """The kernel takes LANES rotations a work-item: counts that are not a multiple leave the rest alone."""
    from spacedeform.editing.rotations import RotationKernel

    if not engine.has_float64:
        pytest.skip("device without float64")
    kernel = RotationKernel(engine)
    covariances = np.random.default_rng(2).normal(size=(kernel.lanes + 3, 3, 3))
    for count in (1, kernel.lanes - 1, kernel.lanes + 3):
        np.testing.assert_allclose(kernel(covariances[:count]), best_rotations(covariances[:count]), atol=1e-9)
