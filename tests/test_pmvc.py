"""Positive mean value coordinates: positivity, convergence to MVC, the ray-casting twin, nasty points,
the outside policies and the deformation forms."""
import numpy as np
import pytest

from conftest import concave_cage, ico_cage, inside_points, shared_data
from spacedeform import (Binding, Cage, bind, harmonic_coordinates, mean_value_coordinates,
                         positive_mean_value_coordinates)
from spacedeform.coordinates.pmvc import (PositiveMeanValueKernel, pixel_moments, pixel_solid_angles,
                                          positive_mean_value_weights_numpy)
from spacedeform.mesh.queries import inside_cage, normalized_cage_frame, winding_numbers

BUNNY = "cages-tri-misc/bunny-cage-robust.obj"
CONCAVE_CAGES = {"bunny": BUNNY, "horse": "cages-mvc-horse/Horse_2_Cage.obj",
                 "hand": "cages-tri-misc/hand_bones_bounding-proxy.obj"}
#: float32 kernel against the float64 twin where both see the same triangle in every pixel
#: (measured: 6e-8 on the icosphere, 3e-7 in the concave procedural cage).
KERNEL_ATOL = 1e-5


def test_pixel_tables_are_exact():
    for res in (1, 3, 8):
        assert np.isclose(pixel_solid_angles(res).sum() * 6, 4 * np.pi)
        moment = pixel_moments(res).sum(axis=(0, 1))
        # integral of the unit direction over one face: (0, 0, pi/ (something)) by symmetry
        assert np.allclose(moment[:2], 0, atol=1e-12) and moment[2] > 0
    assert np.isclose(pixel_moments(1)[0, 0, 2], pixel_moments(8)[..., 2].sum())


def test_non_negative_and_partition_of_unity(cpu_engine):
    engine = cpu_engine
    for cage in (ico_cage(1, 1.0), concave_cage()):
        points = inside_points(cage, 40, np.random.default_rng(0), candidates=max(50, 8 * 40))
        coordinates = positive_mean_value_coordinates(points, cage, resolution=16, device=engine, progress=False)
        assert coordinates.inside.all()
        assert coordinates.weights.min() >= 0
        assert np.allclose(coordinates.weights.sum(axis=1), 1, atol=1e-5)


@pytest.mark.slow
def test_convex_cage_converges_to_mvc(cpu_engine):
    """Observed (midpoint rule, icosphere cage, 30 interior points), max |PMVC - MVC|:
    8: 8e-4, 16: 2.2e-4, 32: 5.7e-5, 64: 1.5e-5, i.e. second order (x 1/3.7 to 1/4 per doubling)."""
    engine, cage = cpu_engine, ico_cage(1, 1.0)
    points = inside_points(cage, 30, np.random.default_rng(3), candidates=max(50, 8 * 30))
    mvc = mean_value_coordinates(points, cage, dtype="float64", device="numpy", progress=False).weights
    errors = []
    for res in (8, 16, 32, 64):
        pmvc = positive_mean_value_coordinates(points, cage, resolution=res, device=engine, progress=False)
        errors.append(np.abs(pmvc.weights - mvc).max())
    ratios = np.array(errors[:-1]) / np.array(errors[1:])
    assert np.all(ratios > 3.0), errors
    assert errors[-1] < 3e-5, errors


@pytest.mark.parametrize("variant", ["items", "work-group"])
def test_kernel_against_ray_casting_twin(variant, cpu_engine):
    """Both decompositions (one work-item per point, the CPU default; one work-group per point,
    the GPU default, here with one work-item) against the twin."""
    engine = cpu_engine
    for cage, res in ((ico_cage(1, 1.0), 8), (concave_cage(), 8), (concave_cage(), 13), (concave_cage(), 32)):
        points = inside_points(cage, 6, np.random.default_rng(5), candidates=max(50, 8 * 6))
        local_points, local_vertices = normalized_cage_frame(cage, points)
        twin, twin_index = positive_mean_value_weights_numpy(local_points, local_vertices, cage.triangles,
                                                             resolution=res, return_index=True)
        kernel = PositiveMeanValueKernel(engine, local_vertices, cage.triangles, "float32", res, "midpoint",
                                          variant=variant)
        assert kernel.variant == variant
        weights, winding, index = kernel.evaluate(local_points, keep_index=True)
        assert (index == twin_index).mean() > 0.999
        assert np.all(index >= 0)  # every pixel sees the closed cage
        same = np.all(index == twin_index, axis=1)
        assert np.abs(weights[same] - twin[same]).max() < KERNEL_ATOL
        assert np.abs(weights - twin).max() < 1e-3
        assert np.allclose(winding, 1, atol=1e-4)


def test_default_variant_by_device_type(cpu_engine):
    engine, cage = cpu_engine, concave_cage()
    kernel = PositiveMeanValueKernel(engine, cage.vertices, cage.triangles, "float32", 8, "midpoint")
    assert kernel.variant == "items"  # a CPU device
    assert PositiveMeanValueKernel(engine, cage.vertices, cage.triangles, "float32", 8, "midpoint",
                                    group=4).variant == "work-group"
    with pytest.raises(ValueError, match="variant must be one of"):
        PositiveMeanValueKernel(engine, cage.vertices, cage.triangles, "float32", 8, "midpoint", variant="tiles")


@pytest.mark.parametrize("variant", ["work-group", "work-group-1", "global-scratch", "float64",
                                     "work-group-float64", "no-culling", "moment", "work-group-moment"])
def test_kernel_variants_agree(variant, cpu_engine):
    """Against the default CPU kernel (one work-item per point, back faces culled): the GPU
    decomposition (work-items over triangles, then pixels, with atomics), the same with one
    work-item per group, its global scratch fallback, float64 (both), no back-face culling and
    the exact pixel moments (both), all on the CPU device."""
    engine, cage = cpu_engine, concave_cage()
    points = inside_points(cage, 8, np.random.default_rng(7), candidates=max(50, 8 * 8))
    local_points, local_vertices = normalized_cage_frame(cage, points)
    base = PositiveMeanValueKernel(engine, local_vertices, cage.triangles, "float32", 16, "midpoint")
    assert base.variant == "items" and base.facing != 0
    reference, _, reference_index = base.evaluate(local_points, keep_index=True)
    options = {"work-group": dict(variant="work-group", group=8),
               "work-group-1": dict(variant="work-group", group=1),
               "global-scratch": dict(variant="work-group", local_map=False),
               "work-group-float64": dict(variant="work-group"),
               "work-group-moment": dict(variant="work-group"),
               "no-culling": dict(cull=False)}.get(variant, {})
    dtype = "float64" if variant.endswith("float64") else "float32"
    quadrature = "moment" if variant.endswith("moment") else "midpoint"
    kernel = PositiveMeanValueKernel(engine, local_vertices, cage.triangles, dtype, 16, quadrature, **options)
    weights, _, index = kernel.evaluate(local_points, keep_index=True)
    if quadrature == "moment":
        twin = positive_mean_value_weights_numpy(local_points, local_vertices, cage.triangles, resolution=16,
                                                 quadrature="moment")
        assert weights.min() >= 0 and np.abs(weights - twin).max() < 1e-4
        assert np.abs(weights - reference).max() < 0.02
    else:
        assert (index == reference_index).mean() > 0.999
        assert np.abs(weights - reference).max() < 1e-4


@pytest.mark.parametrize("resolution", [8, 32, pytest.param(40, marks=pytest.mark.slow)])
def test_portable_run_masks_match(resolution, cpu_engine):
    """The CPU kernel's run boundaries from an AVX-512 compare mask (where the compiler has it)
    and from the portable lane select and OR give the same visible triangles and weights."""
    engine, cage = cpu_engine, concave_cage()
    points = inside_points(cage, 40, np.random.default_rng(11), candidates=max(50, 8 * 40))
    local_points, local_vertices = normalized_cage_frame(cage, points)
    results = [PositiveMeanValueKernel(engine, local_vertices, cage.triangles, "float32", resolution, "midpoint",
                                        defines=defines).evaluate(local_points, keep_index=True)
               for defines in ({}, {"PORTABLE_MASKS": 1})]
    np.testing.assert_array_equal(results[0][0], results[1][0])
    np.testing.assert_array_equal(results[0][2], results[1][2])


@pytest.mark.parametrize("name", sorted(CONCAVE_CAGES))
def test_concave_real_cage(name, cpu_engine):
    """MVC goes negative inside the real concave cages, PMVC does not. The linear-precision error
    |sum lambda_i c_i - p| (cage sizes) stays at float32 rounding (measured max 4e-7): the visible
    surface is star-shaped about p, so the integral of (x - p) / |x - p| = omega over the sphere
    vanishes, in the continuous form and, by the cube map's antipodal symmetry, in the discrete
    one: float64 PMVC is exact to rounding, as harmonic coordinates (Shortley-Weller grid) are on
    the same points. The displacement form reproduces the rest cage and translations exactly (no
    rounding)."""
    engine = cpu_engine
    cage = Cage.load(shared_data(CONCAVE_CAGES[name]), orient=True)
    points = inside_points(cage, 150, np.random.default_rng(11), candidates=max(50, 8 * 150))
    mvc = mean_value_coordinates(points, cage, progress=False).weights
    assert mvc.min() < -1e-3
    pmvc = positive_mean_value_coordinates(points, cage, resolution=16, device=engine, progress=False,
                                           form="position")
    assert pmvc.weights.min() >= 0
    assert np.allclose(pmvc.weights.sum(axis=1), 1, atol=1e-5)
    error = np.linalg.norm(pmvc.deform(cage.vertices) - points, axis=1) / cage.scale
    # beside harmonic coordinates on the same points (the comparison), and PMVC in float64
    harmonic = harmonic_coordinates(points, cage, resolution=32, progress=False).weights
    harmonic_error = np.linalg.norm(harmonic @ cage.vertices - points, axis=1) / cage.scale
    exact = positive_mean_value_coordinates(points, cage, resolution=16, dtype="float64", device=engine,
                                            progress=False, form="position")
    exact_error = np.linalg.norm(exact.deform(cage.vertices) - points, axis=1) / cage.scale
    print(f"{name}: linear-precision error, cage sizes: PMVC float32 median {np.median(error):.2e}, "
          f"max {error.max():.2e}; float64 max {exact_error.max():.2e}; harmonic max {harmonic_error.max():.2e}")
    assert error.max() < 5e-6 and exact_error.max() < 1e-12 and harmonic_error.max() < 1e-6
    displacement = AnchoredDisplacement(pmvc)
    shift = np.array([3.0, -1.0, 0.5]) * cage.scale
    assert np.allclose(displacement.deform(cage.vertices), points, atol=1e-9 * cage.scale)
    assert np.allclose(displacement.deform(cage.vertices + shift), points + shift, atol=1e-5 * cage.scale)


def AnchoredDisplacement(coordinates):
    """The same weights in the displacement form."""
    from spacedeform.coordinates.outside import AnchoredCoordinates

    parameters = dict(coordinates.parameters, form="displacement")
    return AnchoredCoordinates(coordinates.weights, coordinates.cage, "pmvc", parameters,
                               rest_points=coordinates.rest_points, inside=coordinates.inside)


def _inward_normal(cage, faces):
    v, t = cage.vertices, cage.triangles[faces]
    normals = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    direction = -normals.sum(axis=0)
    return direction / np.linalg.norm(direction)


def test_points_near_face_edge_vertex(cpu_engine):
    engine, cage = cpu_engine, concave_cage()
    v, t = cage.vertices, cage.triangles
    for f in range(len(t)):  # the first face whose three cases all lie inside
        face = t[f]
        a, b, c = v[face]
        edge_faces = np.flatnonzero(np.isin(t, face[:2]).sum(axis=1) == 2)
        vertex_faces = np.flatnonzero(np.any(t == face[0], axis=1))
        cases = {"face": ((a + b + c) / 3, face, [f]), "edge": ((a + b) / 2, face[:2], edge_faces),
                 "vertex": (a, face[:1], vertex_faces)}
        points = {kind: [where + gap * cage.scale * _inward_normal(cage, faces) for gap in (1e-2, 1e-4)]
                  for kind, (where, _, faces) in cases.items()}
        if inside_cage(np.vstack(sum(points.values(), [])), cage).all():
            break
    for kind, (_, corners, _) in cases.items():
        for gap, point in zip((1e-2, 1e-4), points[kind]):
            coordinates = positive_mean_value_coordinates(point[None], cage, resolution=32, device=engine,
                                                          progress=False)
            weights = coordinates.weights[0]
            assert np.all(np.isfinite(weights)) and weights.min() >= 0
            assert np.isclose(weights.sum(), 1, atol=1e-5)
            share = weights[corners].sum()
            assert share > (0.9 if gap == 1e-4 else 0.5), (kind, gap, share)


def test_outside_policies(cpu_engine):
    engine, cage = cpu_engine, concave_cage()
    inside = inside_points(cage, 5, np.random.default_rng(0), candidates=max(50, 8 * 5))
    far = cage.centre + 3 * cage.scale
    points = np.vstack([inside, far[None]])
    with pytest.raises(ValueError, match=r"1 of 6 points lie outside the cage.*indices \[5\]"):
        positive_mean_value_coordinates(points, cage, resolution=8, device=engine, progress=False)
    fixed = positive_mean_value_coordinates(points, cage, resolution=8, device=engine, progress=False,
                                            outside="fixed", form="position")
    assert list(fixed.inside) == [True] * 5 + [False]
    assert np.all(fixed.weights[5] == 0)
    moved = fixed.deform(cage.vertices * 2.0)
    assert np.allclose(moved[5], far)
    with_mvc = positive_mean_value_coordinates(points, cage, resolution=8, device=engine, progress=False,
                                               outside="mvc")
    mvc = mean_value_coordinates(far[None], cage, progress=False).weights[0]
    assert np.allclose(with_mvc.weights[5], mvc, atol=1e-6)
    assert np.allclose(with_mvc.weights[:5], fixed.weights[:5])
    with pytest.raises(ValueError, match="outside must be one of"):
        positive_mean_value_coordinates(points, cage, outside="clamp", device=engine)


def test_bad_options():
    cage = ico_cage(1, 1.0)
    for resolution in (7, 129, 16.0, True):
        with pytest.raises(ValueError, match="resolution must be an integer from 8 to 128"):
            positive_mean_value_coordinates(np.zeros((1, 3)), cage, resolution=resolution)
    with pytest.raises(ValueError, match="form"):
        positive_mean_value_coordinates(np.zeros((1, 3)), cage, form="relative")
    with pytest.raises(ValueError, match="quadrature"):
        positive_mean_value_coordinates(np.zeros((1, 3)), cage, quadrature="gauss")


def test_numpy_device_matches_kernel(cpu_engine):
    engine, cage = cpu_engine, ico_cage(1, 1.0)
    points = inside_points(cage, 3, np.random.default_rng(2), candidates=max(50, 8 * 3))
    twin = positive_mean_value_coordinates(points, cage, resolution=8, device="numpy", progress=False)
    kernel = positive_mean_value_coordinates(points, cage, resolution=8, device=engine, progress=False)
    assert twin.parameters["dtype"] == "float64"
    assert np.abs(twin.weights - kernel.weights).max() < KERNEL_ATOL


def test_binding_round_trip_keeps_the_form(tmp_path, cpu_engine):
    engine, cage = cpu_engine, concave_cage()
    points = inside_points(cage, 20, np.random.default_rng(4), candidates=max(50, 8 * 20))
    binding = bind(points, cage, method="pmvc", device=engine, progress=False, resolution=8,
                   form="displacement")
    assert binding.coordinates.parameters["form"] == "displacement"
    assert np.allclose(binding.apply(cage.vertices), points, atol=1e-9 * cage.scale)
    path = tmp_path / "scan.binding.npz"
    binding.save(path)
    loaded = Binding.load(path, geometry=points)
    assert loaded.method == "pmvc" and loaded.coordinates.parameters["resolution"] == 8
    posed = cage.vertices + np.array([0.1, 0.2, -0.3])
    assert np.allclose(loaded.apply(posed), binding.apply(posed))
    assert np.allclose(loaded.apply(cage.vertices), points, atol=1e-9 * cage.scale)


def test_winding_numbers():
    cage = concave_cage()
    points = inside_points(cage, 10, np.random.default_rng(0), candidates=max(50, 8 * 10))
    assert np.allclose(winding_numbers(points, cage), 1)
    assert np.allclose(winding_numbers(cage.centre + 5 * cage.scale + points * 0, cage), 0, atol=1e-9)
