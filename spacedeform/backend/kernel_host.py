"""What the OpenCL coordinate kernels share on the host: :class:`KernelHost` (the base of each
method's kernel host: device, float type, read-only buffers, local-memory fit, float64
re-evaluation of flagged points), points as lane-padded structure-of-arrays, and outputs written
straight into host memory on CPU devices.

Implementation notes: ``docs/guide/implementation.md``.
"""
import threading

import numpy as np

from .engine import LANES


def lane_padded(count, lanes):
    """``count`` rounded up to a multiple of ``lanes``."""
    return -(-count // lanes) * lanes


def item_sizes(count, group=16):
    """Global and local sizes of a 1-D launch over ``count`` work-items in work-groups of ``group``
    (the kernel returns past ``count``). One local size for every count: PoCL builds a kernel's
    work-group function for each local size it is launched with, and the size it picks itself changes
    with the global size, which cost about 0.15 s a launch of each new size (cached on disk)."""
    return (lane_padded(int(count), group),), (group,)


def aligned_empty(shape, dtype, alignment=4096):
    """``np.empty`` whose data starts on an ``alignment``-byte boundary. NumPy's large arrays start
    16 bytes into a page, so each kernel row store (LANES values, one cache line) would straddle
    two cache lines, shared with the neighbouring work-item: aligned, the Green kernel is 10-15%
    faster and the MVC one 2-3%."""
    nbytes = int(np.prod(shape)) * np.dtype(dtype).itemsize
    raw = np.empty(nbytes + alignment, dtype=np.uint8)
    offset = (-raw.ctypes.data) % alignment
    return raw[offset:offset + nbytes].view(dtype).reshape(shape)


def points_soa(local_points, lanes, real, fill=0.5):
    """``(3, padded)`` array of x, y, z rows; padding lanes hold ``fill`` (a point off the cage)."""
    count = len(local_points)
    soa = np.full((3, lane_padded(count, lanes)), fill, dtype=real)
    soa[:, :count] = local_points.T
    return soa


class KernelOutput:
    """Where a kernel writes the coordinates of points ``column:column + padded`` into ``out``:
    rows ``0:rows`` of those columns (coordinate-major storage) or, with ``point_major``, those
    rows of ``out`` (point-major storage, each point's ``out.shape[1]`` values contiguous)."""

    def __init__(self, engine, point_major=False):
        import pyopencl as cl

        self.engine = engine
        self.point_major = point_major
        self.host_memory = bool(engine.device.type & cl.device_type.CPU)
        self._host = (None, None)

    def check(self, out, column, padded, lanes):
        points = out.shape[0 if self.point_major else 1]
        if column % lanes or column + padded > points or not out.flags.c_contiguous:
            raise ValueError("output storage must be C-contiguous with lane-aligned, padded points")

    def target(self, out, column, padded, rows):
        """``(buffer, stride, offset)`` for the kernel: the host array itself where possible."""
        import pyopencl as cl

        if self.host_memory and out.nbytes <= self.engine.device.max_mem_alloc_size:
            if self._host[0] is not out:
                flags = cl.mem_flags.READ_WRITE | cl.mem_flags.USE_HOST_PTR
                self._host = (out, cl.Buffer(self.engine.context, flags, hostbuf=out))
            return self._host[1], out.shape[1], column
        if self.point_major:
            buffer = cl.Buffer(self.engine.context, cl.mem_flags.READ_WRITE, padded * out.shape[1] * out.itemsize)
            return buffer, out.shape[1], 0
        buffer = cl.Buffer(self.engine.context, cl.mem_flags.READ_WRITE, rows * padded * out.itemsize)
        return buffer, padded, 0

    def finish(self, buffer, out, column, count, padded, rows):
        """Make the kernel's results visible in ``out`` (unmap, or copy back the rectangle)."""
        import pyopencl as cl

        queue = self.engine.queue
        if buffer is self._host[1]:
            mapped, _ = cl.enqueue_map_buffer(queue, buffer, cl.map_flags.READ, 0, out.shape, out.dtype)
            del mapped  # unmapping makes the kernel's writes visible in host memory
        elif self.point_major:
            cl.enqueue_copy(queue, out[column:column + count], buffer)
        else:
            itemsize = out.itemsize
            cl.enqueue_copy(queue, out, buffer, buffer_origin=(0, 0), host_origin=(column * itemsize, 0),
                            region=(count * itemsize, rows), buffer_pitches=(padded * itemsize,),
                            host_pitches=(out.strides[0],))
        queue.finish()


def touch_in_background(array):
    """Start and return a thread writing a zero into every 4 KiB page of ``array`` (a C-contiguous
    region about to be overwritten; ``join`` the thread before that): the first touch of fresh
    memory, the system zeroing each page, then runs beside the kernel computing the previous chunk
    rather than inside the next one (benchmarks/RESULTS.md, bench_green)."""
    flat = array.reshape(-1)
    thread = threading.Thread(target=flat.__setitem__, args=(slice(None, None, 4096 // flat.itemsize), 0),
                              daemon=True)
    thread.start()
    return thread


class KernelHost:
    """The part every OpenCL method's kernel host shares: one kernel bound to one cage on one device.

    Sets ``engine``, ``dtype`` (checked against the device), ``real`` (its NumPy scalar type),
    ``lanes`` (points per vector) and ``cpu`` (a CPU device). Subclasses build their buffers with
    :meth:`constant`, choose kernels with :meth:`fits_local`, and get flagged points re-evaluated
    in float64 by :meth:`reevaluate` once they implement three hooks: ``in_float64()`` (the same
    kernel in float64), ``float64_values(local_points)`` (run it on the points) and
    ``twin(local_points)`` (the NumPy float64 twin, in the same layout).
    """

    def __init__(self, engine, dtype):
        import pyopencl as cl

        self.engine = engine
        self.dtype = engine.check_dtype(dtype)
        self.real = np.dtype(self.dtype).type
        self.lanes = LANES[self.dtype]
        self.cpu = bool(engine.device.type & cl.device_type.CPU)
        self._float64 = None

    def constant(self, array, dtype=None, width=None):
        """A read-only device copy of ``array`` (in ``dtype`` when given), its last axis padded
        with zeros to ``width`` when given (``real4``/``int4`` records)."""
        import pyopencl as cl

        array = np.asarray(array, dtype=dtype)
        if width is not None:
            padded = np.zeros(array.shape[:-1] + (width,), dtype=dtype)
            padded[..., :array.shape[-1]] = array
            array = padded
        flags = cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR
        return cl.Buffer(self.engine.context, flags, hostbuf=np.ascontiguousarray(array, dtype=dtype))

    def fits_local(self, nbytes, limit=None):
        """Whether ``nbytes`` of local arrays fit the device's local memory (and ``limit``)."""
        available = self.engine.device.local_mem_size
        return nbytes <= (available if limit is None else min(available, limit))

    def reevaluate(self, local_points):
        """float64 values of points this kernel flagged: by the same kernel in float64 (built once)
        where this one is float32 and the device has float64, else by the NumPy twin."""
        if self.dtype == "float32" and self.engine.has_float64:
            if self._float64 is None:
                self._float64 = self.in_float64()
            return self._float64.float64_values(local_points)
        return self.twin(local_points)
