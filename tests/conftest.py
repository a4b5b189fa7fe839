"""Shared test helpers and fixtures: the third-party data (through the data registry, hash-checked,
skipped cleanly when absent), the cages and points several test files use, and the OpenCL device
the kernel tests run on (named in the report header and in the ids of the tests that take it)."""
import os
from pathlib import Path

import numpy as np
import pytest

from spacedeform import Cage
from spacedeform.backend.engine import DeviceError, opencl_devices, resolve_device
from spacedeform.datasets import SHARED_FILES, icosphere, scan_cage, shared_file
from spacedeform.mesh.queries import inside_cage

_CANDIDATES = [
    os.environ.get("SPACEDEFORM_SHARED_DATA", ""),
    str(Path(__file__).resolve().parents[2] / "shared" / "data"),
    "/work/shared/data",
]


def shared_data_dir():
    """The folder of real third-party test files, or None when this machine has none."""
    for candidate in _CANDIDATES:
        if candidate and Path(candidate, "SOURCES.md").is_file():
            return Path(candidate)
    return None


def shared_data(relative):
    """Path of the registered third-party file ``relative``, its SHA-256 checked by the data
    registry (a corrupt or other version fails the test); skips the test when it is absent."""
    root = shared_data_dir()
    if relative not in SHARED_FILES:
        raise KeyError(f"{relative!r} is not in spacedeform.datasets.SHARED_FILES")
    if root is None or not (root / relative).is_file():
        pytest.skip(f"shared test data {relative} not available")
    return shared_file(relative, root)


def ico_cage(subdivisions=1, radius=1.3):
    """An icosphere cage (42 vertices at one subdivision, 162 at two, 642 at three)."""
    return Cage(*icosphere(subdivisions, radius))


def concave_cage():
    """The synthetic scan's concave cage (spacedeform.datasets.scan_cage)."""
    return Cage(*scan_cage())


def box_cage(lo, hi):
    """A closed, outward axis-aligned box cage of 8 vertices and 12 triangles."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    v = np.array([[x, y, z] for z in (lo[2], hi[2]) for y in (lo[1], hi[1]) for x in (lo[0], hi[0])])
    quads = [(0, 2, 3, 1), (4, 5, 7, 6), (0, 1, 5, 4), (2, 6, 7, 3), (0, 4, 6, 2), (1, 3, 7, 5)]
    return Cage.oriented(v, [tri for a, b, c, d in quads for tri in ((a, b, c), (a, c, d))])


def inside_points(cage, n, rng, *, candidates=None, shrink=None):
    """``n`` random points inside ``cage``: ``candidates`` (default ``20 n``) uniform in its bounding
    box, shrunk by ``shrink`` about its centre when given, kept where the winding number says inside."""
    lo, hi = cage.vertices.min(axis=0), cage.vertices.max(axis=0)
    points = rng.uniform(lo, hi, size=(20 * n if candidates is None else candidates, 3))
    if shrink is not None:
        centre = 0.5 * (lo + hi)
        points = centre + shrink * (points - centre)
    return points[inside_cage(points, cage)][:n]


def random_affine(rng):
    """A random invertible linear map and translation."""
    return rng.normal(size=(3, 3)) + 2 * np.eye(3), rng.normal(size=3)


def _default_engine():
    try:
        return resolve_device(None)
    except DeviceError:
        return None


def _device_id(engine):
    return "no-opencl" if engine is None else engine.device.name.strip().replace(" ", "-")


@pytest.fixture(scope="session", params=[_default_engine()], ids=_device_id)
def engine(request):
    """The OpenCL engine the kernel tests run on: the default device ($SPACEDEFORM_DEVICE, else the
    first GPU, else the first device); its name is in the test's id."""
    if request.param is None or request.param == "numpy":
        pytest.skip("no OpenCL device")
    return request.param


def _cpu_engine():
    try:
        return resolve_device("cpu")
    except DeviceError:
        return None


@pytest.fixture(scope="session", params=[_cpu_engine()], ids=_device_id)
def cpu_engine(request):
    """An OpenCL CPU device (PoCL), for tests of what the kernels choose on CPUs; skips without one."""
    if request.param is None:
        pytest.skip("no OpenCL CPU device")
    return request.param


@pytest.fixture(scope="module")
def client():
    """A Dask client of a local cluster on 127.0.0.1: two worker processes of one thread each."""
    pytest.importorskip("distributed")
    from spacedeform.deformation.cluster import local_cluster

    client = local_cluster(2)
    yield client
    cluster = client.cluster
    client.close()
    cluster.close()


def pytest_report_header(config):
    engine = _default_engine()
    default = "none" if engine is None else ("numpy (the NumPy twin)" if engine == "numpy" else engine.name)
    listing = "; ".join(f"{p}:{d} {device.name.strip()}" for p, d, device in opencl_devices()) or "none"
    return [f"spacedeform default device: {default}", f"OpenCL devices: {listing}"]


def pytest_addoption(parser):
    parser.addoption("--fuzz-cases", type=int, default=16,
                     help="damaged variants of each file in tests/test_fuzz.py (default 16; a long run: 200)")
