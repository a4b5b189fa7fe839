"""Green coordinates: similarity reproduction inside and outside, kernels against the float64 twin,
the exterior extension's continuity, points on the cage, real cages, gradients, bind/deform."""
import numpy as np
import pytest

from conftest import concave_cage, ico_cage, shared_data
from spacedeform import Cage, bind, deform, green_coordinates
from spacedeform.deformation.binding import Binding
from spacedeform.io import read

# float32 kernel against the float64 twin after the float64 re-evaluation of flagged points.
# Measured: phi within 9e-7, psi within 4.2e-7 cage sizes, reproduction within 5e-6 cage sizes
# (icospheres of 42 to 642 vertices and the concave scan cage, inside and outside points).
FLOAT32_PHI_ATOL = 5e-6
FLOAT32_POSITION_ATOL = 2e-5
FLOAT64_ATOL = 1e-11
DEVICES = [("numpy", "float64", FLOAT64_ATOL), (None, "float64", FLOAT64_ATOL),
           (None, "float32", FLOAT32_POSITION_ATOL)]


def random_points(cage, rng, n_box=300, n_far=60):
    lo, hi = cage.vertices.min(axis=0), cage.vertices.max(axis=0)
    margin = 0.3 * (hi - lo)
    box = rng.uniform(lo - margin, hi + margin, size=(n_box, 3))
    far = cage.centre + rng.normal(size=(n_far, 3)) * 3 * cage.scale
    return np.vstack([box, far])


def random_similarity(rng):
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    return rng.uniform(0.5, 2.0) * q, rng.normal(size=3) * 3


def twin(points, cage, gradients=False):
    return green_coordinates(points, cage, device="numpy", progress=False, gradients=gradients)


def check_reproduction(coordinates, points, cage, rng, atol):
    assert np.all(np.isfinite(coordinates.weights)) and np.all(np.isfinite(coordinates.face_weights))
    np.testing.assert_allclose(coordinates.weights.sum(axis=1), 1.0, atol=atol)
    np.testing.assert_allclose(coordinates.deform(cage.vertices), points, atol=atol * cage.scale)
    for _ in range(2):
        matrix, shift = random_similarity(rng)
        np.testing.assert_allclose(coordinates.deform(cage.vertices @ matrix.T + shift),
                                   points @ matrix.T + shift, atol=5 * atol * cage.scale)


@pytest.mark.parametrize("device,dtype,atol", DEVICES)
@pytest.mark.parametrize("cage_name", ["ico42", "ico162", "concave"])
def test_similarities_are_reproduced_inside_and_outside(device, dtype, atol, cage_name):
    rng = np.random.default_rng(3)
    cage = {"ico42": lambda: ico_cage(1), "ico162": lambda: ico_cage(2), "concave": concave_cage}[cage_name]()
    points = random_points(cage, rng)
    coordinates = green_coordinates(points, cage, dtype=dtype, device=device, progress=False)
    assert coordinates.method == "green"
    assert coordinates.weights.shape == (len(points), len(cage.vertices))
    assert coordinates.face_weights.shape == (len(points), len(cage.triangles))
    assert coordinates.inside.any() and not coordinates.inside.all()
    check_reproduction(coordinates, points, cage, rng, atol)


def test_interior_phi_sums_to_one_and_outside_interior_part_to_zero():
    rng = np.random.default_rng(4)
    cage = concave_cage()
    points = random_points(cage, rng)
    from spacedeform.coordinates.green import interior_numpy, triangle_constants
    from spacedeform.mesh.queries import normalized_cage_frame
    local, vertices = normalized_cage_frame(cage, points)
    phi, psi, _, _, winding, _ = interior_numpy(local, triangle_constants(vertices, cage.triangles), False)
    inside = twin(points, cage).inside
    np.testing.assert_allclose(phi.sum(axis=1), np.where(inside, 1.0, 0.0), atol=1e-11)
    np.testing.assert_allclose(winding, np.where(inside, 1.0, 0.0), atol=1e-11)
    # Green's identity: outside, the interior formula reproduces zero
    normals = np.cross(vertices[cage.triangles[:, 1]] - vertices[cage.triangles[:, 0]],
                       vertices[cage.triangles[:, 2]] - vertices[cage.triangles[:, 0]])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    moved = phi @ vertices + psi @ normals
    np.testing.assert_allclose(moved[~inside], 0.0, atol=1e-10)
    np.testing.assert_allclose(moved[inside], local[inside], atol=1e-10)


def test_twin_agrees_with_the_reference_code():
    """The slides' C++ reference (per triangle: solid angle, volume, C[v], Pt, J[v]) at interior points."""
    rng = np.random.default_rng(5)
    cage = ico_cage(1)
    v, tris = cage.vertices, cage.triangles
    points = rng.normal(size=(5, 3)) * 0.3
    coordinates = twin(points, cage)
    for p, eta in enumerate(points):
        phi, psi = np.zeros(len(v)), np.zeros(len(tris))
        for t, tri in enumerate(tris):
            c = v[tri]
            normal = np.cross(c[1] - c[0], c[2] - c[0])
            area = np.linalg.norm(normal) / 2
            normal /= 2 * area
            e = c - eta
            en = np.linalg.norm(e, axis=1)
            u = e / en[:, None]
            omega = 2 * np.arctan2(u[0] @ np.cross(u[1], u[2]),
                                   1 + u[0] @ u[1] + u[0] @ u[2] + u[1] @ u[2]) / (4 * np.pi)
            volume = np.cross(e[0], e[1]) @ e[2] / 6
            d = [c[(k + 1) % 3] - c[(k + 2) % 3] for k in range(3)]
            R = [en[(k + 1) % 3] + en[(k + 2) % 3] for k in range(3)]
            C = [np.log((R[k] + np.linalg.norm(d[k])) / (R[k] - np.linalg.norm(d[k]))) / (4 * np.pi * np.linalg.norm(d[k]))
                 for k in range(3)]
            Pt = -omega * normal + sum(np.cross(normal, C[k] * d[k]) for k in range(3))
            J = [np.cross(e[(k + 2) % 3], e[(k + 1) % 3]) for k in range(3)]
            psi[t] = -3 * omega * volume / area - sum(C[k] * J[k] @ normal for k in range(3))
            for k in range(3):
                phi[tri[k]] += Pt @ J[k] / (2 * area)
        np.testing.assert_allclose(coordinates.weights[p], phi, atol=1e-13)
        np.testing.assert_allclose(coordinates.face_weights[p], psi, atol=1e-13)


@pytest.mark.parametrize("dtype,atol", [("float64", 1e-12), ("float32", FLOAT32_PHI_ATOL)])
@pytest.mark.parametrize("shared", [True, False])
def test_kernels_match_the_twin(dtype, atol, shared, layout, monkeypatch):
    from spacedeform.coordinates import green

    rng = np.random.default_rng(6)
    cage = concave_cage()
    points = random_points(cage, rng)
    original = green.GreenKernel.__init__

    def forced(self, *args, **kwargs):
        kwargs["shared"] = shared
        original(self, *args, **kwargs)

    monkeypatch.setattr(green.GreenKernel, "__init__", forced)
    reference = twin(points, cage, gradients=True)
    coordinates = green_coordinates(points, cage, dtype=dtype, device="cpu", progress=False, gradients=True)
    np.testing.assert_array_equal(coordinates.inside, reference.inside)
    np.testing.assert_allclose(coordinates.weights, reference.weights, atol=atol)
    np.testing.assert_allclose(coordinates.face_weights, reference.face_weights, atol=atol * cage.scale)
    for mine, theirs in zip(coordinates.gradients + coordinates.face_gradients,
                            reference.gradients + reference.face_gradients):
        scale = np.abs(theirs).max()
        np.testing.assert_allclose(mine, theirs, atol=10 * atol * scale)


def test_psi_scales_with_the_cage_and_phi_does_not():
    rng = np.random.default_rng(7)
    cage = ico_cage(1)
    points = random_points(cage, rng, 100, 20)
    big = Cage(cage.vertices * 1000.0 + [5e5, -3e5, 1e5], cage.triangles)
    small = twin(points, cage)
    large = twin(points * 1000.0 + [5e5, -3e5, 1e5], big)
    np.testing.assert_allclose(large.weights, small.weights, atol=1e-9)
    np.testing.assert_allclose(large.face_weights, 1000.0 * small.face_weights, atol=1e-6)
    f32 = green_coordinates(points * 1000.0 + [5e5, -3e5, 1e5], big, dtype="float32", progress=False)
    np.testing.assert_allclose(f32.deform(big.vertices), points * 1000.0 + [5e5, -3e5, 1e5],
                               atol=FLOAT32_POSITION_ATOL * big.scale)


def random_pose(cage, rng, amount=0.15):
    return cage.vertices + rng.normal(size=cage.vertices.shape) * amount * cage.scale


def test_exterior_extension_is_continuous_across_each_face():
    rng = np.random.default_rng(8)
    cage = concave_cage()
    posed = random_pose(cage, rng)
    faces = rng.choice(len(cage.triangles), 40, replace=False)
    corners = cage.vertices[cage.triangles[faces]]
    normal = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    centroids = corners.mean(axis=1)
    step = 1e-7 * cage.scale
    inner, outer = centroids - step * normal, centroids + step * normal
    a, b = twin(inner, cage), twin(outer, cage)
    assert a.inside.all() and not b.inside.any()
    np.testing.assert_allclose(a.weights, b.weights, atol=1e-5)
    np.testing.assert_allclose(a.face_weights, b.face_weights, atol=1e-5 * cage.scale)
    np.testing.assert_allclose(a.deform(posed), b.deform(posed), atol=1e-5 * cage.scale)
    on = twin(centroids, cage)    # on the face itself: the common limit
    np.testing.assert_allclose(on.deform(posed), a.deform(posed), atol=1e-5 * cage.scale)


@pytest.mark.parametrize("device,dtype,atol", DEVICES)
def test_points_on_faces_edges_and_vertices(device, dtype, atol):
    rng = np.random.default_rng(9)
    cage = concave_cage()
    v, t = cage.vertices, cage.triangles
    bary = rng.dirichlet([1, 1, 1], size=len(t))
    on_faces = np.einsum("fk,fkd->fd", bary, v[t])
    on_edges = 0.5 * (v[t[:, 0]] + v[t[:, 1]])
    points = np.vstack([on_faces, on_edges, v])
    coordinates = green_coordinates(points, cage, dtype=dtype, device=device, progress=False)
    check_reproduction(coordinates, points, cage, rng, atol)
    # on an edge or a corner, the point moves with a face: piecewise linearly
    edge_rows = slice(len(t), None)
    posed = random_pose(cage, rng)
    np.testing.assert_allclose(coordinates.deform(posed)[len(t) + len(t):], posed, atol=atol * cage.scale)
    np.testing.assert_allclose(coordinates.deform(posed)[edge_rows][:len(t)],
                               0.5 * (posed[t[:, 0]] + posed[t[:, 1]]), atol=atol * cage.scale)


@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_far_away_points(dtype):
    rng = np.random.default_rng(10)
    cage = ico_cage(1)
    directions = rng.normal(size=(30, 3))
    points = directions / np.linalg.norm(directions, axis=1, keepdims=True) * np.logspace(1, 6, 30)[:, None]
    coordinates = green_coordinates(points, cage, dtype=dtype, progress=False)
    assert not coordinates.inside.any()
    assert np.all(np.isfinite(coordinates.weights)) and np.all(np.isfinite(coordinates.face_weights))
    matrix, shift = random_similarity(rng)
    expected = points @ matrix.T + shift
    moved = coordinates.deform(cage.vertices @ matrix.T + shift)
    # float32 storage: relative precision of the distance (phi and psi grow like the distance)
    tolerance = 1e-8 if dtype == "float64" else 1e-5
    distance = np.linalg.norm(points, axis=1, keepdims=True)
    assert np.all(np.abs(moved - expected) <= tolerance * distance * 3 + tolerance * cage.scale)


def jacobian_by_differences(points, cage, posed, step=1e-6):
    columns = []
    for axis in range(3):
        offset = np.zeros(3)
        offset[axis] = step * cage.scale
        plus = twin(points + offset, cage).deform(posed)
        minus = twin(points - offset, cage).deform(posed)
        columns.append((plus - minus) / (2 * step * cage.scale))
    return np.stack(columns, axis=2)


@pytest.mark.parametrize("device,dtype,rtol", [("numpy", "float64", 1e-6), (None, "float64", 1e-6),
                                               (None, "float32", 2e-4)])
def test_gradients_match_central_differences(device, dtype, rtol, layout):
    rng = np.random.default_rng(11)
    cage = ico_cage(1)
    posed = random_pose(cage, rng)
    corners = cage.vertices[cage.triangles[:12]]
    normal = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    exterior = corners.mean(axis=1) + 0.3 * normal      # well inside one face's exterior region
    interior = rng.normal(size=(20, 3)) * 0.35
    points = np.vstack([interior, exterior])
    coordinates = green_coordinates(points, cage, dtype=dtype, device=device, progress=False, gradients=True)
    assert coordinates.inside[:20].all() and not coordinates.inside[20:].any()
    jacobians = coordinates.jacobians(posed)
    expected = jacobian_by_differences(points, cage, posed)
    np.testing.assert_allclose(jacobians, expected, atol=rtol * np.abs(expected).max())
    # the rest cage and similarities: the identity and the similarity's matrix
    np.testing.assert_allclose(coordinates.jacobians(cage.vertices), np.broadcast_to(np.eye(3), jacobians.shape),
                               atol=rtol)
    matrix, shift = random_similarity(rng)
    np.testing.assert_allclose(coordinates.jacobians(cage.vertices @ matrix.T + shift),
                               np.broadcast_to(matrix, jacobians.shape), atol=3 * rtol * np.abs(matrix).max())


def _check_real(cage, points, rng, posed_cages=()):
    for dtype, atol in (("float32", 3 * FLOAT32_POSITION_ATOL),):
        coordinates = green_coordinates(points, cage, dtype=dtype, progress=False)
        assert coordinates.inside.any()
        check_reproduction(coordinates, points, cage, rng, atol)
        lo, hi = cage.vertices.min(axis=0), cage.vertices.max(axis=0)
        for posed in posed_cages:
            moved = coordinates.deform(posed)
            assert np.all(np.isfinite(moved))
            plo, phi_ = posed.min(axis=0), posed.max(axis=0)
            slack = 0.5 * np.linalg.norm(hi - lo)
            assert np.all(moved >= plo - slack) and np.all(moved <= phi_ + slack)
    reference = twin(points[:200], cage)
    np.testing.assert_allclose(coordinates.weights[:200], reference.weights, atol=FLOAT32_PHI_ATOL)


def test_bar_with_its_deformed_cages():
    rng = np.random.default_rng(12)
    cage = Cage.load(shared_data("cages-gc-bar/bar_cage_3d.obj"))
    model = read(shared_data("cages-gc-bar/bar_model_3d.obj"), kind="mesh")
    points = model.vertices[rng.choice(len(model.vertices), min(1500, len(model.vertices)), replace=False)]
    posed = [read(shared_data(f"cages-gc-bar/{name}.obj"), kind="mesh").vertices
             for name in ("bar_cage_3d_deformed", "bar_cage_3d_more_deformed")]
    _check_real(cage, points, rng, posed)


@pytest.mark.parametrize("relative", ["cages-mvc-horse/Horse_2_Cage.obj", "cages-tri-misc/bunny-cage-robust.obj"])
def test_real_cages(relative):
    rng = np.random.default_rng(13)
    cage = Cage.load(shared_data(relative), orient=True)
    points = random_points(cage, rng, 600, 30)
    _check_real(cage, points, rng)


def test_bind_deform_and_binding_file(tmp_path, layout):
    rng = np.random.default_rng(14)
    cage = ico_cage(1)
    points = random_points(cage, rng, 200, 20)
    posed = random_pose(cage, rng, 0.05)
    binding = bind(points, cage, method="green", dtype="float64", progress=False, gradients=True)
    direct = green_coordinates(points, cage, dtype="float64", progress=False, gradients=True)
    np.testing.assert_allclose(binding.apply(posed), direct.deform(posed), atol=1e-12)
    np.testing.assert_allclose(deform(points, cage, posed, method="green", dtype="float64", progress=False),
                               direct.deform(posed), atol=1e-12)
    path = tmp_path / "green.binding.npz"
    binding.save(path)
    loaded = Binding.load(path, geometry=points, cage=cage)
    assert loaded.method == "green"
    np.testing.assert_array_equal(loaded.coordinates.face_weights, direct.face_weights)
    np.testing.assert_array_equal(loaded.coordinates.inside, direct.inside)
    np.testing.assert_allclose(loaded.apply(posed), direct.deform(posed), atol=1e-12)
    np.testing.assert_allclose(loaded.coordinates.jacobians(posed), direct.jacobians(posed), atol=1e-12)


def test_inputs_are_not_modified_and_bad_points_refused():
    cage = ico_cage(1)
    points = np.array([[0.1, 0.2, 0.3], [3.0, 0.0, 0.0]])
    before = points.copy(), cage.vertices.copy()
    green_coordinates(points, cage, progress=False)
    np.testing.assert_array_equal(points, before[0])
    np.testing.assert_array_equal(cage.vertices, before[1])
    with pytest.raises(ValueError):
        green_coordinates(np.array([[np.nan, 0, 0]]), cage, progress=False)
    with pytest.raises(ValueError):
        green_coordinates(np.zeros((3, 2)), cage, progress=False)


@pytest.fixture(params=["coordinate-major", "point-major"])
def layout(request, monkeypatch):
    """Both storage layouts on small cages: point-major beyond POINT_MAJOR_ROWS coordinates per point."""
    from spacedeform.coordinates import green

    monkeypatch.setattr(green, "POINT_MAJOR_ROWS", 10 ** 9 if request.param == "coordinate-major" else 0)
    return request.param


@pytest.mark.parametrize("gradients", [False, True])
def test_kernels_write_the_same_storage(gradients, layout, cpu_engine):
    """The shared kernel writes coordinate-major rows or transposes them in registers into
    point-major storage; the other kernel's rows go through rows_to_points for the latter. Into
    host memory or through a device buffer, at an offset, with a short last vector, with clang's
    shuffles or OpenCL's shuffle2, they agree (the shared variants bit for bit) and write no
    other point."""
    from spacedeform.coordinates import green
    from spacedeform.backend.kernel_host import lane_padded
    from spacedeform.mesh.queries import normalized_cage_frame

    cage = ico_cage(2)
    points = np.random.default_rng(31).normal(size=(16 * 7 + 5, 3))
    points *= 0.9 / np.linalg.norm(points, axis=1, keepdims=True)
    local_points, local_vertices = normalized_cage_frame(cage, points)
    start, end = 16, 16 + lane_padded(len(points), 16)
    variants = {"shared": ({}, True), "portable shuffles": ({"defines": {"PORTABLE_SHUFFLES": 1}}, True),
                "shared, device buffer": ({}, False), "rows": ({"shared": False}, True),
                "rows, device buffer": ({"shared": False}, False)}
    results = {}
    for name, (options, host_memory) in variants.items():
        kernel = green.GreenKernel(cpu_engine, local_vertices, cage.triangles, "float32",
                                   gradients=gradients, scale=cage.scale, **options)
        assert kernel.shared == name.startswith(("shared", "portable"))
        assert kernel.point_major == (layout == "point-major")
        kernel.output.host_memory = host_memory
        out = green.green_storage(len(points) + 40, cage, gradients=gradients)
        out[:] = np.nan
        winding = kernel.evaluate(local_points, out, start)[1]
        everything = slice(0, kernel.rows)
        assert np.isnan(green.coordinates_of(out, kernel.point_major, everything, slice(0, start))).all()
        assert np.isnan(green.coordinates_of(out, kernel.point_major, everything, slice(end, None))).all()
        results[name] = winding, green.coordinates_of(out, kernel.point_major, everything,
                                                      slice(start, start + len(points)))
        assert np.isfinite(results[name][1]).all()
    winding, values = results["shared"]
    for name in ("portable shuffles", "shared, device buffer"):
        np.testing.assert_array_equal(results[name][1], values)
        np.testing.assert_array_equal(results[name][0], winding)
    for name in ("rows", "rows, device buffer"):
        np.testing.assert_allclose(results[name][1], values, rtol=0, atol=1e-6 * np.abs(values).max())
        np.testing.assert_allclose(results[name][0], winding, rtol=0, atol=1e-6)


def test_642_vertex_cage_with_gradients_is_point_major_and_matches_the_twin(engine):
    """At the benchmark's largest cage with gradients (7,688 coordinates per point) the storage is
    point-major, the shared kernel is chosen on a CPU exactly when its local arrays fit (they do
    with 1 MiB or more of local memory, not with this Haswell-class PoCL's 512 KiB), and the
    coordinates match the twin."""
    from spacedeform.coordinates import green
    from spacedeform.mesh.queries import normalized_cage_frame

    cage = ico_cage(3)
    points = np.random.default_rng(41).normal(size=(37, 3))
    points *= 0.9 / np.linalg.norm(points, axis=1, keepdims=True)
    kernel = green.GreenKernel(engine, normalized_cage_frame(cage, points)[1], cage.triangles,
                                "float32", gradients=True, scale=cage.scale)
    import pyopencl as cl

    device = kernel.engine.device
    fits = sum(kernel.local_bytes) <= device.local_mem_size
    assert kernel.point_major and kernel.shared == (fits and bool(device.type & cl.device_type.CPU))
    assert green.green_storage(len(points), cage, gradients=True).shape == (48, 7696)
    coordinates = green_coordinates(points, cage, progress=False, gradients=True)
    reference = twin(points, cage, gradients=True)
    np.testing.assert_allclose(coordinates.weights, reference.weights, atol=FLOAT32_PHI_ATOL)
    np.testing.assert_allclose(coordinates.face_weights, reference.face_weights, atol=FLOAT32_PHI_ATOL * cage.scale)
    for mine, theirs in zip(coordinates.gradients + coordinates.face_gradients,
                            reference.gradients + reference.face_gradients):
        np.testing.assert_allclose(mine, theirs, atol=10 * FLOAT32_PHI_ATOL * np.abs(theirs).max())


def test_kernel_output_alignment_does_not_matter(layout, engine):
    """The shared kernel streams whole-line stores into 64-byte aligned storage and falls back to
    plain stores elsewhere (NumPy's large arrays start 16 bytes into a page): same values."""
    from spacedeform.coordinates import green
    from spacedeform.backend import kernel_host
    from spacedeform.mesh.queries import normalized_cage_frame

    cage = ico_cage(2)
    points = np.random.default_rng(9).normal(size=(1000, 3))
    points *= 0.9 / np.linalg.norm(points, axis=1, keepdims=True)  # inside (inradius above 1)
    local_points, local_vertices = normalized_cage_frame(cage, points)
    for gradients in (False, True):
        kernel = green.GreenKernel(engine, local_vertices, cage.triangles, "float32",
                                   gradients=gradients, scale=cage.scale)
        shape = green.storage_shape(kernel.rows, len(points), kernel.lanes)
        aligned = kernel_host.aligned_empty(shape, kernel.real)
        raw = np.empty(aligned.size + 16, dtype=kernel.real)
        unaligned = raw[1:1 + aligned.size].reshape(shape)   # 4 bytes past a 16-byte boundary
        assert aligned.ctypes.data % 64 == 0 and unaligned.ctypes.data % 64 != 0
        results = [kernel.evaluate(local_points, out, 0) for out in (aligned, unaligned)]
        np.testing.assert_array_equal(aligned, unaligned)
        np.testing.assert_array_equal(results[0][1], results[1][1])
        np.testing.assert_allclose(results[0][1], 1.0, atol=1e-5)   # winding numbers inside


@pytest.mark.parametrize("device,gradients", [(None, False), (None, True), ("numpy", True)])
def test_out_storage_is_reused_and_checked(device, gradients, layout):
    """``out=`` from green_storage: chunks written into one storage give the coordinates of fresh
    storage; storage of the wrong shape or dtype is refused with what it must be."""
    from spacedeform.coordinates.green import green_storage

    cage = ico_cage()
    rng = np.random.default_rng(23)
    points = random_points(cage, rng, n_box=40, n_far=8)
    storage = green_storage(len(points) + 5, cage, device=device, gradients=gradients)
    storage[:] = np.nan                       # leftovers of an earlier chunk must not show
    for chunk in (points[:20], points[20:]):
        fresh = green_coordinates(chunk, cage, device=device, gradients=gradients, progress=False)
        reused = green_coordinates(chunk, cage, device=device, gradients=gradients, progress=False, out=storage)
        assert np.shares_memory(reused.weights, storage)
        np.testing.assert_array_equal(reused.weights, fresh.weights)
        np.testing.assert_array_equal(reused.face_weights, fresh.face_weights)
        if gradients:
            for mine, theirs in zip(reused.gradients + reused.face_gradients,
                                    fresh.gradients + fresh.face_gradients):
                np.testing.assert_array_equal(mine, theirs)
    with pytest.raises(ValueError, match="green_storage"):
        green_coordinates(points, cage, device=device, gradients=gradients, progress=False,
                          out=storage[:4, :4].copy())
    with pytest.raises(ValueError, match="green_storage"):
        green_coordinates(points[:4], cage, device=device, gradients=not gradients, progress=False, out=storage)
