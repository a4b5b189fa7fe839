"""The OpenCL engine: device choice, one context and its programs per device, float types, chunking.

Implementation notes: ``docs/guide/implementation.md``.
"""
import os
import re
from functools import lru_cache
from importlib import resources

import numpy as np

from ..tolerances import KERNEL_TOLERANCES

NUMPY = "numpy"
ENVIRONMENT_VARIABLE = "SPACEDEFORM_DEVICE"
DTYPES = {"float32": np.float32, "float64": np.float64}
#: Points per vector lane group in a work-item, by float type.
LANES = {"float32": 16, "float64": 8}
#: Upper bound on one chunk's device buffers, whatever the device allows.
CHUNK_BYTES = 256 * 2**20


class DeviceError(RuntimeError):
    """No usable OpenCL device, or a device that cannot do what was asked."""


def _opencl():
    try:
        import pyopencl
    except ImportError as error:  # pragma: no cover - pyopencl is a dependency
        raise DeviceError(f"pyopencl is not installed ({error}); use device='numpy'") from error
    return pyopencl


def opencl_devices():
    """Every OpenCL device as ``(platform_index, device_index, device)``; empty when none."""
    cl = _opencl()
    try:
        platforms = cl.get_platforms()
    except cl.Error:
        return []
    found = []
    for p, platform in enumerate(platforms):
        try:
            devices = platform.get_devices()
        except cl.Error:
            continue
        found.extend((p, d, device) for d, device in enumerate(devices))
    return found


def canonical_dtype(dtype):
    """``"float32"`` or ``"float64"`` for any spelling of those two types."""
    try:
        name = np.dtype(dtype).name
    except TypeError:
        name = None
    if name not in DTYPES:
        raise ValueError(f"dtype must be float32 or float64, not {dtype!r}")
    return name


def _select_opencl_device(spec):
    cl = _opencl()
    if isinstance(spec, cl.Device):
        return spec
    devices = opencl_devices()
    if not devices:
        raise DeviceError(
            "no OpenCL device found (install pocl-opencl-icd for the CPU, or a GPU driver); "
            "use device='numpy' for the NumPy implementation")
    listing = "; ".join(f"{p}:{d} {dev.name.strip()}" for p, d, dev in devices)
    if spec is None:
        gpus = [dev for _, _, dev in devices if dev.type & cl.device_type.GPU]
        return gpus[0] if gpus else devices[0][2]
    text = str(spec).strip().lower()
    if text in ("cpu", "gpu"):
        wanted = cl.device_type.CPU if text == "cpu" else cl.device_type.GPU
        for _, _, dev in devices:
            if dev.type & wanted:
                return dev
        raise DeviceError(f"no OpenCL {text.upper()} device; devices: {listing}")
    if ":" in text and text.replace(":", "", 1).isdigit():
        p, d = (int(x) for x in text.split(":"))
        for pp, dd, dev in devices:
            if (pp, dd) == (p, d):
                return dev
        raise DeviceError(f"no OpenCL device {spec!r}; devices: {listing}")
    for _, _, dev in devices:
        if text in dev.name.lower() or text in dev.platform.name.lower():
            return dev
    raise DeviceError(f"no OpenCL device matches {spec!r}; devices: {listing}")


def resolve_device(device=None):
    """The engine for ``device`` (argument, then $SPACEDEFORM_DEVICE, then the default).

    Returns the string ``"numpy"`` for the NumPy twin, else an :class:`Engine`.
    """
    spec = device if device is not None else (os.environ.get(ENVIRONMENT_VARIABLE) or None)
    if isinstance(spec, Engine):
        return spec
    if isinstance(spec, str) and spec.strip().lower() == NUMPY:
        return NUMPY
    return _engine_for(_select_opencl_device(spec))


def resolve_precision(device, dtype):
    """``(engine, dtype)``: the engine of ``device`` (as :func:`resolve_device`) and the float type
    it computes in: ``"float64"`` on the NumPy twin, else ``dtype`` checked against the device."""
    engine = resolve_device(device)
    return engine, ("float64" if engine == NUMPY else engine.check_dtype(dtype))


def storage_lanes(engine, dtype):
    """Points per vector of the storage a kernel writes: 1 for the NumPy twin, else ``LANES``."""
    return 1 if engine == NUMPY else LANES[canonical_dtype(dtype)]


@lru_cache(maxsize=None)
def _engine_for(device):
    return Engine(device)


class Engine:
    """One OpenCL device with its context, queue and built programs."""

    def __init__(self, device):
        cl = _opencl()
        self.device = device
        self.context = cl.Context([device])
        self.queue = cl.CommandQueue(self.context)
        self._programs = {}

    def __repr__(self):
        return f"Engine({self.name!r})"

    @property
    def name(self):
        return f"{self.device.name.strip()} ({self.device.platform.name.strip()})"

    @property
    def has_float64(self):
        return bool(self.device.double_fp_config)

    def check_dtype(self, dtype):
        """Canonical dtype name, refusing float64 on a device without double precision."""
        name = canonical_dtype(dtype)
        if name == "float64" and not self.has_float64:
            raise DeviceError(
                f"device {self.name} has no float64 support; use dtype='float32' or device='numpy'")
        return name

    def program(self, kernel_file, dtype, lanes=None, **defines):
        """The built program of ``kernels/<kernel_file>.cl`` for ``dtype`` (built once), with the
        common build options: REAL, LANES (``lanes``, default :data:`LANES` of ``dtype``) and the
        re-evaluation thresholds of :data:`spacedeform.tolerances.KERNEL_TOLERANCES` (one value
        each, for every kernel)."""
        dtype = self.check_dtype(dtype)
        lanes = LANES[dtype] if lanes is None else int(lanes)
        key = (kernel_file, dtype, lanes, tuple(sorted(defines.items())))
        if key not in self._programs:
            cl = _opencl()
            source = kernel_source(kernel_file)
            options = [f"-DREAL={'float' if dtype == 'float32' else 'double'}", f"-DLANES={lanes}"]
            options += [f"-D{name}={value}" for name, value in KERNEL_TOLERANCES[dtype].items()]
            options += [f"-D{name}={value}" for name, value in sorted(defines.items())]
            if dtype == "float64":
                source = "#pragma OPENCL EXTENSION cl_khr_fp64 : enable\n" + source
            self._programs[key] = cl.Program(self.context, source).build(options=options)
        return self._programs[key]

    def chunk_points(self, bytes_per_point, dtype):
        """Points per chunk: buffers within the device's max allocation and CHUNK_BYTES, a lane multiple."""
        lanes = LANES[canonical_dtype(dtype)]
        limit = min(int(self.device.max_mem_alloc_size), CHUNK_BYTES)
        return max(lanes, (limit // max(1, bytes_per_point)) // lanes * lanes)


INCLUDE = re.compile(r'^#include "([A-Za-z0-9_]+)\.cl"$', re.MULTILINE)


@lru_cache(maxsize=None)
def kernel_source(kernel_file):
    """Text of a shipped kernel file, its ``#include "name.cl"`` lines of other shipped files
    replaced by their text (works from an installed wheel as from the source tree)."""
    text = resources.files("spacedeform._kernels").joinpath(f"{kernel_file}.cl").read_text()
    return INCLUDE.sub(lambda match: kernel_source(match.group(1)), text)


def device_report():
    """Lines describing every OpenCL platform and device, for ``spacedeform info``."""
    lines = []
    try:
        cl = _opencl()
    except DeviceError as error:
        return [str(error)]
    lines.append(f"pyopencl {cl.VERSION_TEXT}")
    devices = opencl_devices()
    if not devices:
        lines.append("no OpenCL platform or device found")
    platform_seen = set()
    for p, d, dev in devices:
        if p not in platform_seen:
            platform_seen.add(p)
            plat = dev.platform
            lines.append(f"platform {p}: {plat.name} | {plat.version} | vendor {plat.vendor}")
        lines.append(f"  device {p}:{d}: {dev.name.strip()}")
        lines.append(f"    type {cl.device_type.to_string(dev.type)}, {dev.max_compute_units} compute units, "
                     f"driver {dev.driver_version}, {dev.version}")
        lines.append(f"    float64: {'yes' if dev.double_fp_config else 'no'}, "
                     f"global memory {dev.global_mem_size / 2**30:.1f} GiB, "
                     f"max allocation {dev.max_mem_alloc_size / 2**30:.1f} GiB, "
                     f"local memory {dev.local_mem_size / 2**10:.0f} KiB")
    default = os.environ.get(ENVIRONMENT_VARIABLE)
    lines.append(f"{ENVIRONMENT_VARIABLE}={default}" if default else
                 f"{ENVIRONMENT_VARIABLE} not set: the default is the first GPU, else the first device")
    return lines
