"""Resources up front (spacedeform.backend.memory, spacedeform.coordinates.footprint): work that cannot fit
is refused before it allocates, with the estimate, the budget and what to change; the estimates follow the
measured peaks; Ctrl-C leaves one line and no output file."""
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

import spacedeform as sd
from spacedeform.backend.memory import ENVIRONMENT_VARIABLE, check_memory, memory_budget, parse_size
from spacedeform.cli import main
from spacedeform.datasets import icosphere

from conftest import ico_cage

CLI = [sys.executable, "-c", "import sys; from spacedeform.cli import main; sys.exit(main())"]


@pytest.fixture
def limit(monkeypatch):
    """Set the memory limit (SPACEDEFORM_MEMORY_LIMIT) for the test."""
    return lambda size: monkeypatch.setenv(ENVIRONMENT_VARIABLE, size)


def test_sizes_parse_with_binary_suffixes():
    assert parse_size("123") == 123
    assert parse_size("8G") == 8 << 30
    assert parse_size("1.5 GiB") == 3 << 29
    assert parse_size("512m") == 512 << 20
    for bad in ("", "lots", "12X", "-3G"):
        with pytest.raises(ValueError, match="not a memory size"):
            parse_size(bad)


def test_the_limit_lowers_the_budget_and_never_raises_it(limit):
    available, source = memory_budget()
    assert available > 0 and source == "the memory available"
    limit("100M")
    assert memory_budget() == (100 << 20, "the memory limit (SPACEDEFORM_MEMORY_LIMIT or --memory-limit)")
    limit(str(1 << 62))
    assert memory_budget()[1] == "the memory available"
    limit("plenty")
    with pytest.raises(ValueError, match=ENVIRONMENT_VARIABLE):
        memory_budget()


def test_check_memory_refuses_with_the_estimate_the_budget_and_advice(limit):
    limit("1G")
    check_memory(1 << 29, "a half", "nothing")
    with pytest.raises(sd.ResourceError) as caught:
        check_memory(3 << 30, "the operation", "use less")
    assert isinstance(caught.value, MemoryError)
    assert caught.value.needed == 3 << 30 and caught.value.available == 1 << 30
    assert str(caught.value) == ("the operation needs about 3 GiB of memory, the memory limit "
                                 "(SPACEDEFORM_MEMORY_LIMIT or --memory-limit) is 1 GiB: use less")


@pytest.mark.parametrize("resolution", [512, 2000])
def test_huge_harmonic_resolutions_are_refused_at_once(resolution, limit):
    limit("8G")
    cage = ico_cage()
    start = time.perf_counter()
    with pytest.raises(sd.ResourceError, match=rf"harmonic coordinates at resolution {resolution} .* needs about "
                                               r".*: use a lower resolution"):
        sd.harmonic_coordinates(np.zeros((10, 3)), cage, resolution=resolution, device="numpy", progress=False)
    assert time.perf_counter() - start < 2.0


def test_pmvc_twin_at_a_high_resolution_is_refused(limit):
    limit("256M")
    cage = ico_cage(3)
    with pytest.raises(sd.ResourceError, match="positive mean value coordinates .* resolution 128 .* lower resolution"):
        sd.positive_mean_value_coordinates(np.zeros((2, 3)), cage, resolution=128, device="numpy", progress=False)


def test_bind_refused_says_deform_which_fits(limit):
    cage = sd.Cage(*icosphere(2, 1.3))
    points = np.random.default_rng(0).uniform(-0.5, 0.5, size=(100_000, 3))
    limit("40M")                                # 100,000 x 162 float64 weights: 124 MiB
    with pytest.raises(sd.ResourceError, match=r"bind with mvc weights of 100000 points .* use deform"):
        sd.bind(points, cage, device="numpy", progress=False)
    moved = sd.deform(points[:5_000], cage, cage.vertices * 2.0, device="numpy", progress=False)
    np.testing.assert_allclose(moved, points[:5_000] * 2.0, atol=1e-9)   # chunk by chunk: within the limit


def test_dense_methods_in_deform_are_refused_with_advice(limit):
    cage = sd.Cage(*icosphere(2, 1.3))
    limit("10M")
    with pytest.raises(sd.ResourceError, match=r"deform with green weights .* use method 'mvc'"):
        sd.deform(np.zeros((100_000, 3)), cage, cage.vertices, method="green", device="numpy", progress=False)


def test_a_volume_mapped_to_a_huge_region_is_refused(limit):
    pytest.importorskip("pyopenvdb")
    from spacedeform.datasets import fog_sphere, volume_cage

    grid = fog_sphere(1.0, 0.1)
    vertices, triangles = volume_cage(grid, 1)
    limit("4G")
    with pytest.raises(sd.ResourceError, match=r"grid 'density': mapping its \d+ leaves to .* output leaves"):
        sd.deform(sd.Volume([grid]), sd.Cage(vertices, triangles), vertices * 60.0, device="numpy", progress=False)


def test_reading_a_vdb_file_checks_its_memory(tmp_path, limit):
    pytest.importorskip("pyopenvdb")
    from spacedeform.datasets import fog_sphere

    path = tmp_path / "fog.vdb"
    sd.write(path, sd.Volume([fog_sphere(1.0, 0.05)]))
    limit("100K")
    with pytest.raises(sd.ResourceError, match=r"reading .*fog.vdb \('density': \d+ leaves\) needs about"):
        sd.read(path)


def test_cli_memory_limit_refuses_in_one_line_and_writes_nothing(tmp_path, capsys):
    vertices, triangles = icosphere(2, 1.3)
    sd.write(tmp_path / "cage.obj", sd.TriangleMesh(vertices, triangles))
    sd.write(tmp_path / "points.ply", sd.PointCloud(np.random.default_rng(1).uniform(-0.5, 0.5, (50_000, 3))))
    status = main(["bind", "--cage", str(tmp_path / "cage.obj"), "--device", "numpy", "--quiet", "--memory-limit",
                   "10M", str(tmp_path / "points.ply"), str(tmp_path / "b.npz")])
    lines = capsys.readouterr().err.strip().splitlines()
    assert status == 1 and len(lines) == 1
    assert lines[0].startswith("spacedeform: error: bind with mvc weights of 50000 points") and "use deform" in lines[0]
    assert not (tmp_path / "b.npz").exists()
    assert ENVIRONMENT_VARIABLE not in os.environ           # the option lasts for the command only


def _peak(script):
    """Peak resident memory (bytes) of ``script``'s measured part, in a fresh process: the script prints the
    estimate; VmHWM is read before and after the part that follows ``# measured``."""
    setup, measured = script.split("# measured\n")
    code = ("def hwm():\n    return [int(l.split()[1]) * 1024 for l in open('/proc/self/status')\n"
            "            if l.startswith('VmHWM')][0]\n" + setup + "\nbase = hwm()\n" + measured
            + "\nprint(hwm() - base, estimate)\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600, check=True)
    peak, estimate = map(float, done.stdout.split()[-2:])
    return peak, estimate


@pytest.mark.slow
@pytest.mark.parametrize("case", ["harmonic grid", "harmonic weights", "pmvc twin"])
def test_estimates_follow_the_measured_peaks(case):
    """The estimate is within 0.75x to 2x of the measured peak (grid-, weight- and ray-dominated cases,
    on the NumPy twin: the same allocations on every machine)."""
    common = ("import numpy as np, spacedeform as sd\nfrom spacedeform.datasets import icosphere\n"
              "from spacedeform.coordinates.footprint import harmonic_bytes, pmvc_bytes\n"
              "from spacedeform.coordinates.harmonic.grid import Grid\n"
              "cage = sd.Cage(*icosphere(1, 1.3))\n"
              "points = np.random.default_rng(0).uniform(-0.45, 0.45, size=(N, 3))\n")
    if case == "pmvc twin":
        script = common.replace("N", "3") + (
            "sd.positive_mean_value_coordinates(points[:1], cage, resolution=8, device='numpy', progress=False)\n"
            "estimate = pmvc_bytes(3, cage, 96, 'float64', 'numpy')\n# measured\n"
            "sd.positive_mean_value_coordinates(points, cage, resolution=96, device='numpy', progress=False)")
    else:
        resolution, n = (40, 500) if case == "harmonic grid" else (16, 30_000)
        script = common.replace("N", str(n)) + (
            "sd.harmonic_coordinates(points[:5], cage, resolution=8, device='numpy', progress=False)\n"
            f"estimate = sum(harmonic_bytes(Grid.around(cage, {resolution}), {n}, cage, 'float64', 'numpy'))\n"
            f"# measured\nsd.harmonic_coordinates(points, cage, resolution={resolution}, device='numpy', "
            "progress=False)")
    peak, estimate = _peak(script)
    assert 0.75 * peak <= estimate <= 2.0 * peak, (peak, estimate)


def test_ctrl_c_exits_130_with_one_line_and_no_output(tmp_path):
    """SIGINT during a long deform (the NumPy twin: about a minute, on any machine): exit status 130, one line
    on stderr, no output (nor temporary) file."""
    vertices, triangles = icosphere(3, 1.3)
    sd.write(tmp_path / "rest.obj", sd.TriangleMesh(vertices, triangles))
    sd.write(tmp_path / "posed.obj", sd.TriangleMesh(vertices * [1.2, 1.0, 1.0], triangles))
    sd.write(tmp_path / "in.ply", sd.PointCloud(np.random.default_rng(2).uniform(-0.7, 0.7, (200_000, 3))))
    names = sorted(os.listdir(tmp_path))
    process = subprocess.Popen(CLI + ["deform", "--device", "numpy", "--cage", str(tmp_path / "rest.obj"),
                                      "--posed", str(tmp_path / "posed.obj"), "--quiet", str(tmp_path / "in.ply"),
                                      str(tmp_path / "out.ply")], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and process.poll() is None and _cpu_seconds(process.pid) < 3.0:   # computing
        time.sleep(0.05)
    assert process.poll() is None, "the deformation ended before it could be interrupted"
    process.send_signal(signal.SIGINT)
    _, err = process.communicate(timeout=120)
    assert process.returncode == 130
    assert err.decode().splitlines() == ["spacedeform: interrupted"]
    assert sorted(os.listdir(tmp_path)) == names


def _cpu_seconds(pid):
    """CPU time used so far by process ``pid`` (user and system), 0 once it is gone."""
    try:
        with open(f"/proc/{pid}/stat") as stat:
            fields = stat.read().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
