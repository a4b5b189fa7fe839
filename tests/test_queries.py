"""The cage queries' kernels against their NumPy twins (spacedeform.mesh.queries): winding numbers."""
import numpy as np
import pytest

from conftest import concave_cage, ico_cage
from spacedeform.mesh.queries import KERNEL_PAIRS, normalized_cage_frame, winding_numbers, winding_numbers_numpy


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
