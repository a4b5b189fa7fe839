"""The cage queries (spacedeform.mesh.queries): the winding numbers' kernel against its NumPy twin,
the pruned closest-point search against every triangle."""
import numpy as np
import pytest

from conftest import concave_cage, ico_cage
from spacedeform.mesh.queries import (KERNEL_PAIRS, closest_cage_points, normalized_cage_frame, triangle_distances,
                                     winding_numbers, winding_numbers_numpy)


def test_winding_kernel_matches_its_twin(engine):
    """kernels/winding.cl (float64) against the NumPy twin on points inside, outside, far away and on
    the cage of a convex and a concave cage: the same values to rounding, the same inside test."""
    if not engine.has_float64:
        pytest.skip("the winding kernel is float64: the twin runs on devices without it")
    for cage in (ico_cage(2), concave_cage()):
        rng = np.random.default_rng(4)
        n = KERNEL_PAIRS // len(cage.triangles) + 1000            # enough pairs for the kernel
        points = cage.centre + cage.scale * rng.normal(size=(n, 3)) * rng.choice([0.3, 1.0, 100.0], (n, 1))
        points[:len(cage.vertices)] = cage.vertices
        local, vertices = normalized_cage_frame(cage, points)
        twin = winding_numbers_numpy(local, vertices[cage.triangles])
        kernel = winding_numbers(points, cage, device=engine)
        np.testing.assert_allclose(kernel, twin, atol=1e-12)
        assert np.isfinite(kernel).all() and (twin > 0.9).any() and (twin < 0.1).any()
        np.testing.assert_array_equal(kernel[len(cage.vertices):] > 0.5, twin[len(cage.vertices):] > 0.5)
    small = winding_numbers(np.zeros((3, 3)) + ico_cage(2).centre, ico_cage(2), device="numpy")
    np.testing.assert_allclose(small, 1.0, atol=1e-12)


def test_closest_cage_points_are_the_nearest_of_every_triangle():
    """closest_cage_points measures only candidate triangles: against triangle_distances over every
    triangle, on points inside, outside, far away, at the corners and the face centres (ties) of a
    convex and a concave cage: the same distance, the first triangle at it, and a returned point
    (from its barycentric coordinates) on that triangle at that distance."""
    for cage in (ico_cage(2), concave_cage()):
        rng = np.random.default_rng(5)
        corners = cage.vertices[cage.triangles]
        points = cage.centre + cage.scale * rng.normal(size=(3000, 3)) * rng.choice([0.3, 1.0, 100.0], (3000, 1))
        points = np.concatenate([points, cage.vertices, corners.mean(axis=1)])
        triangle, bary, distance = closest_cage_points(points, cage)
        every, _ = triangle_distances(points, corners)
        np.testing.assert_allclose(distance, every.min(axis=1), rtol=1e-12, atol=1e-15 * cage.scale)
        nearest = every <= every.min(axis=1, keepdims=True) * (1 + 1e-12) + 1e-15 * cage.scale
        assert nearest[np.arange(len(points)), triangle].all()
        # of triangles at exactly the least distance, the first (the same arithmetic per pair)
        np.testing.assert_array_equal(triangle, np.argmin(every, axis=1))
        on_cage = np.einsum("nk,nkj->nj", bary, corners[triangle])
        np.testing.assert_allclose(np.linalg.norm(on_cage - points, axis=1), distance, rtol=1e-9,
                                   atol=1e-12 * cage.scale)
        assert np.all(bary >= 0) and np.allclose(bary.sum(axis=1), 1.0)
