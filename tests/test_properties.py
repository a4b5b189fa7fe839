"""Property tests (Hypothesis): random valid cages (star-shaped and concave from random radii on an
icosphere, convex hulls of random points, bent and twisted prisms; 4 to 500 vertices) and random points
inside them, against each method's promises; random invalid cages against CageError; bindings against
their files.

The default profile runs a few examples per property (``make test``); ``SPACEDEFORM_HYPOTHESIS=long``
runs the long profile (500 examples each). The kernel tests take the ``engine`` fixture (their id names
the device); ``device="numpy"`` is the NumPy twin.
"""
import os
import tempfile

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from scipy.spatial import ConvexHull

import spacedeform as sd
from spacedeform.datasets import icosphere, posed_cage, scan_cage

from conftest import inside_points

settings.register_profile("default", max_examples=6, deadline=None, database=None, print_blob=True,
                          suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
settings.register_profile("long", max_examples=500, deadline=None, database=None, print_blob=True,
                          suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
settings.load_profile(os.environ.get("SPACEDEFORM_HYPOTHESIS", "default"))

#: Tolerances: the float64 twin, and the float32 kernels. Green's float32 phi reaches 1.6e-5 of the twin's
#: (and its reproduction 1.2e-5 cage sizes) on bent prisms of about 100 vertices, beyond the 1e-6 (5e-6)
#: measured on icospheres and the scan cage: both kernels get MVC's float32 tolerance.
TWIN_ATOL, MVC_FLOAT32_ATOL, GREEN_FLOAT32_ATOL = 1e-9, 5e-5, 5e-5
#: Harmonic coordinates (corrected rows) and PMVC (float32 kernel) reproduction, in cage sizes.
HARMONIC_ATOL, PMVC_ATOL = 1e-6, 1e-5
seeds = st.integers(0, 2 ** 32 - 1)


@st.composite
def star_cages(draw):
    """An icosphere (12, 42 or 162 vertices) with random radii: star-shaped, concave when they vary."""
    vertices, triangles = icosphere(draw(st.integers(0, 2)), 1.0)
    rng = np.random.default_rng(draw(seeds))
    radii = 1.0 + draw(st.floats(0.0, 0.5)) * rng.uniform(-1.0, 1.0, len(vertices))
    return sd.Cage(vertices * radii[:, None], triangles)


@st.composite
def hull_cages(draw):
    """The convex hull of 4 to 500 random points near the unit sphere."""
    count = draw(st.integers(4, 500))
    rng = np.random.default_rng(draw(seeds))
    points = rng.normal(size=(count, 3))
    points *= rng.uniform(0.9, 1.1, (count, 1)) / np.linalg.norm(points, axis=1, keepdims=True)
    try:
        return sd.Cage.oriented(points, ConvexHull(points).simplices)
    except sd.CageError:          # a sliver facet of the hull
        assume(False)


@st.composite
def bent_prisms(draw):
    """A prism of 3 to 40 rings of 3 to 12 sides, bent (up to 120 degrees) and twisted: concave."""
    vertices, triangles = scan_cage(rings=draw(st.integers(3, 40)), sides=draw(st.integers(3, 12)))
    bent = posed_cage(vertices, bend=draw(st.floats(0.0, 120.0)), twist=draw(st.floats(0.0, 90.0)))
    cage = sd.Cage(bent, triangles)
    assume(not len(cage.self_intersections))
    return cage


cages = st.one_of(star_cages(), hull_cages(), bent_prisms())


def points_in(cage, seed, count=40):
    """Up to ``count`` random points inside ``cage`` (at least one)."""
    points = inside_points(cage, count, np.random.default_rng(seed), candidates=40 * count)
    assume(len(points) > 0)
    return points


def affine(seed):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(3, 3)) + 2 * np.eye(3), rng.normal(size=3)


def similarity(seed):
    rng = np.random.default_rng(seed)
    rotation, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return rng.uniform(0.5, 2.0) * rotation, rng.normal(size=3)


def check_barycentric(coordinates, points, cage, posed, expected, atol):
    """No NaN, partition of unity, the rest cage reproduces the points, ``posed`` moves them to ``expected``."""
    weights = np.asarray(coordinates.weights.todense() if hasattr(coordinates.weights, "todense")
                         else coordinates.weights)
    assert np.isfinite(weights).all()
    np.testing.assert_allclose(weights.sum(axis=1), 1.0, atol=atol)
    np.testing.assert_allclose(coordinates.deform(cage.vertices), points, atol=atol * cage.scale)
    scale = np.abs(expected - expected.mean(axis=0)).max() + cage.scale
    np.testing.assert_allclose(coordinates.deform(posed), expected, atol=10 * atol * scale)
    return weights


@given(cage=cages, seed=seeds)
def test_mvc_twin_promises(cage, seed):
    points = points_in(cage, seed)
    matrix, shift = affine(seed)
    coordinates = sd.mean_value_coordinates(points, cage, device="numpy", progress=False)
    check_barycentric(coordinates, points, cage, cage.vertices @ matrix.T + shift, points @ matrix.T + shift,
                      TWIN_ATOL)


@given(cage=cages, seed=seeds)
def test_mvc_kernel_promises_and_twin(engine, cage, seed):
    points = points_in(cage, seed)
    matrix, shift = affine(seed)
    coordinates = sd.mean_value_coordinates(points, cage, device=engine, dtype="float32", progress=False)
    weights = check_barycentric(coordinates, points, cage, cage.vertices @ matrix.T + shift,
                                points @ matrix.T + shift, MVC_FLOAT32_ATOL)
    twin = sd.mean_value_coordinates(points, cage, device="numpy", progress=False).weights
    np.testing.assert_allclose(weights, twin, atol=MVC_FLOAT32_ATOL)


def _green_checks(coordinates, points, cage, seed, atol):
    rotation, shift = similarity(seed)
    posed = cage.vertices @ rotation.T + shift
    assert np.isfinite(coordinates.weights).all() and np.isfinite(coordinates.face_weights).all()
    np.testing.assert_allclose(coordinates.weights.sum(axis=1), 1.0, atol=atol)
    np.testing.assert_allclose(coordinates.deform(cage.vertices), points, atol=atol * cage.scale)
    expected = points @ rotation.T + shift
    np.testing.assert_allclose(coordinates.deform(posed), expected, atol=10 * atol * (cage.scale + np.abs(shift).max()))


@given(cage=cages, seed=seeds)
def test_green_twin_reproduces_similarities(cage, seed):
    points = points_in(cage, seed)
    _green_checks(sd.green_coordinates(points, cage, device="numpy", progress=False), points, cage, seed, TWIN_ATOL)


@given(cage=cages, seed=seeds)
def test_green_kernel_reproduces_similarities_and_matches_the_twin(engine, cage, seed):
    points = points_in(cage, seed)
    coordinates = sd.green_coordinates(points, cage, device=engine, dtype="float32", progress=False)
    _green_checks(coordinates, points, cage, seed, GREEN_FLOAT32_ATOL)
    twin = sd.green_coordinates(points, cage, device="numpy", progress=False)
    np.testing.assert_allclose(coordinates.weights, twin.weights, atol=GREEN_FLOAT32_ATOL)
    np.testing.assert_allclose(coordinates.face_weights, twin.face_weights, atol=GREEN_FLOAT32_ATOL * cage.scale)


def _harmonic_checks(coordinates, points, cage, seed):
    matrix, shift = affine(seed)
    weights = check_barycentric(coordinates, points, cage, cage.vertices @ matrix.T + shift,
                                points @ matrix.T + shift, HARMONIC_ATOL)
    assert weights.min() >= 0
    assert coordinates.parameters["reproduction_deviation"] <= HARMONIC_ATOL
    return weights


@given(cage=cages, seed=seeds, resolution=st.sampled_from((8, 12)))
def test_harmonic_promises_kernel_and_twin(engine, cage, seed, resolution):
    points = points_in(cage, seed, count=20)
    kernel = sd.harmonic_coordinates(points, cage, resolution=resolution, device=engine, dtype="float32",
                                     progress=False)
    twin = sd.harmonic_coordinates(points, cage, resolution=resolution, device="numpy", progress=False)
    weights = _harmonic_checks(kernel, points, cage, seed)
    np.testing.assert_allclose(weights, _harmonic_checks(twin, points, cage, seed), atol=1e-4)


@given(cage=cages, seed=seeds, resolution=st.sampled_from((8, 12)))
def test_pmvc_promises_kernel_and_twin(engine, cage, seed, resolution):
    points = points_in(cage, seed, count=8)
    matrix, shift = affine(seed)
    posed, expected = cage.vertices @ matrix.T + shift, points @ matrix.T + shift
    kernel = sd.positive_mean_value_coordinates(points, cage, resolution=resolution, device=engine, progress=False)
    weights = check_barycentric(kernel, points, cage, posed, expected, PMVC_ATOL)
    assert weights.min() >= 0
    twin = sd.positive_mean_value_coordinates(points, cage, resolution=resolution, device="numpy", progress=False)
    assert check_barycentric(twin, points, cage, posed, expected, TWIN_ATOL).min() >= 0
    # pixels whose nearest triangle changes with rounding move weight between neighbours (tests/test_pmvc.py)
    assert np.abs(weights - twin.weights).max() < 1e-3


# ---- invalid cages ---------------------------------------------------------------------------------

DAMAGES = ("removed face", "flipped face", "duplicated face", "degenerate triangle", "NaN vertex")


def damaged(cage, damage, index):
    """``cage``'s arrays with ``damage`` done to triangle (or vertex) ``index``, and what the error must name."""
    vertices, triangles = cage.vertices.copy(), cage.triangles.copy()
    if damage == "removed face":
        a, b, c = triangles[index]
        named = [f"({min(p, q)}, {max(p, q)})" for p, q in ((a, b), (b, c), (c, a))]
        return vertices, np.delete(triangles, index, axis=0), named
    if damage == "flipped face":
        triangles[index] = triangles[index][::-1]
        return vertices, triangles, [f"flipping triangle {index} would fix it"]
    if damage == "duplicated face":
        return vertices, np.vstack([triangles, triangles[index]]), [f"{len(triangles)} (= {index})"]
    if damage == "degenerate triangle":
        triangles[index, 2] = triangles[index, 0]
        return vertices, triangles, [f"(repeated vertex index): {index}"]
    vertex = index % len(vertices)
    vertices[vertex, index % 3] = np.nan
    return vertices, triangles, [f"non-finite coordinates: {vertex}"]


@given(cage=cages, damage=st.sampled_from(DAMAGES), pick=st.integers(0, 10 ** 6))
def test_invalid_cages_are_refused_naming_an_element(cage, damage, pick):
    vertices, triangles, named = damaged(cage, damage, pick % len(cage.triangles))
    with pytest.raises(sd.CageError) as caught:
        sd.Cage(vertices, triangles)
    message = str(caught.value)
    assert all(text in message for text in named), (damage, named, message)


# ---- bindings ---------------------------------------------------------------------------------------

@given(cage=cages, seed=seeds, method=st.sampled_from(["mvc", "green"]), gradients=st.booleans())
def test_bindings_round_trip(cage, seed, method, gradients):
    points = points_in(cage, seed, count=20)
    binding = sd.bind(points, cage, method=method, device="numpy", progress=False, gradients=gradients)
    matrix, shift = affine(seed)
    posed = cage.vertices @ matrix.T + shift
    with tempfile.TemporaryDirectory() as folder:
        path = os.path.join(folder, "binding.npz")
        binding.save(path)
        loaded = sd.Binding.load(path, geometry=points, cage=cage)
    assert loaded.method == method and loaded.coordinates.parameters == binding.coordinates.parameters
    np.testing.assert_array_equal(np.asarray(loaded.coordinates.weights), np.asarray(binding.coordinates.weights))
    assert (loaded.coordinates.gradients is not None) == gradients
    np.testing.assert_array_equal(loaded.apply(posed), binding.apply(posed))
