"""Device selection, float types, the shipped kernels and `spacedeform info`."""
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import spacedeform.backend.engine as engine
from spacedeform import Cage, DeviceError, mean_value_coordinates
from spacedeform.datasets import icosphere

ROOT = Path(__file__).resolve().parents[1]


def test_numpy_device_by_argument_and_environment(monkeypatch):
    assert engine.resolve_device("numpy") == engine.NUMPY
    monkeypatch.setenv(engine.ENVIRONMENT_VARIABLE, "numpy")
    assert engine.resolve_device(None) == engine.NUMPY
    monkeypatch.setenv(engine.ENVIRONMENT_VARIABLE, "cpu")
    assert engine.resolve_device("numpy") == engine.NUMPY, "the argument wins over the environment"


def test_opencl_device_by_type_index_and_name(monkeypatch):
    monkeypatch.delenv(engine.ENVIRONMENT_VARIABLE, raising=False)
    default = engine.resolve_device(None)
    assert isinstance(default, engine.Engine)
    platform, device, found = engine.opencl_devices()[0]
    assert engine.resolve_device(f"{platform}:{device}").device == found
    assert engine.resolve_device(found.name.strip()[:6].lower()).device.name == found.name
    assert engine.resolve_device(found) is engine.resolve_device(found), "one engine per device"


def test_unknown_device_names_the_devices():
    with pytest.raises(DeviceError, match="no OpenCL device matches 'no-such-device'; devices: 0:0"):
        engine.resolve_device("no-such-device")
    with pytest.raises(DeviceError, match="no OpenCL device '7:7'"):
        engine.resolve_device("7:7")


def test_float64_refused_on_a_device_without_it(monkeypatch):
    device = engine.resolve_device(None)
    monkeypatch.setattr(engine.Engine, "has_float64", property(lambda self: False))
    with pytest.raises(DeviceError, match="no float64 support; use dtype='float32' or device='numpy'"):
        mean_value_coordinates(np.zeros((3, 3)), Cage(*icosphere(1)), dtype="float64", device=device,
                               progress=False)


def test_chunks_respect_the_device_allocation_limit(monkeypatch):
    device = engine.resolve_device(None)
    assert device.chunk_points(1000, "float32") * 1000 <= engine.CHUNK_BYTES
    assert device.chunk_points(1000, "float32") % engine.LANES["float32"] == 0
    assert device.chunk_points(10**12, "float64") == engine.LANES["float64"]


def test_program_built_once_per_context():
    device = engine.resolve_device(None)
    first = device.program("mvc", "float32")
    assert device.program("mvc", "float32") is first
    assert device.program("mvc", "float64") is not first


def test_info_lists_devices_and_versions():
    lines = "\n".join(engine.device_report())
    assert "pyopencl" in lines and "float64: yes" in lines and "max allocation" in lines
    assert "PoCL" in lines or "platform 0" in lines


def test_installed_package_finds_its_kernels(tmp_path):
    """A non-editable install (wheel contents in a fresh folder) carries and loads the .cl files,
    with the shipped files they include (green.cl's atan2.cl) put in place of the include."""
    target = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation",
                    "--target", str(target), str(ROOT)], check=True, cwd=tmp_path)
    assert (target / "spacedeform" / "_kernels" / "mvc.cl").is_file()
    script = ("import spacedeform, spacedeform.backend.engine as e, spacedeform.datasets as d; "
              "assert spacedeform.__file__.startswith(%r), spacedeform.__file__; "
              "g = e.kernel_source('green'); "
              "print(len(e.kernel_source('mvc')) > 1000, '#include' not in g and 'solid_angle_atan2(realv y' in g, "
              "d.icosphere(1)[0].shape)" % str(target))
    result = subprocess.run([sys.executable, "-c", script], cwd=tmp_path, capture_output=True, text=True,
                            env={"PYTHONPATH": str(target), "PATH": "/usr/bin:/bin"})
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "True True (42, 3)"
