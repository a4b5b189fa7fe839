"""Host-side helpers shared by the OpenCL coordinate kernels: points as lane-padded
structure-of-arrays, and outputs written straight into host memory on CPU devices.

A kernel stores its results row-major by coordinate, ``out[row, column]`` with one column per
point. On a CPU device the kernel writes into the caller's array itself (a buffer over its host
memory, made once per array); elsewhere into a device buffer that is read back by a
rectangular copy into the requested columns.
"""
import numpy as np


def lane_padded(count, lanes):
    """``count`` rounded up to a multiple of ``lanes``."""
    return -(-count // lanes) * lanes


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
    """Where a kernel writes rows ``0:rows`` of columns ``column:column + padded`` of ``out``."""

    def __init__(self, engine):
        import pyopencl as cl

        self.engine = engine
        self.host_memory = bool(engine.device.type & cl.device_type.CPU)
        self._host = (None, None)

    def check(self, out, column, padded, lanes):
        if column % lanes or column + padded > out.shape[1] or not out.flags.c_contiguous:
            raise ValueError("output storage must be C-contiguous with lane-aligned, padded columns")

    def target(self, out, column, padded, rows):
        """``(buffer, stride, offset)`` for the kernel: the host array itself where possible."""
        import pyopencl as cl

        if self.host_memory and out.nbytes <= self.engine.device.max_mem_alloc_size:
            if self._host[0] is not out:
                flags = cl.mem_flags.READ_WRITE | cl.mem_flags.USE_HOST_PTR
                self._host = (out, cl.Buffer(self.engine.context, flags, hostbuf=out))
            return self._host[1], out.shape[1], column
        buffer = cl.Buffer(self.engine.context, cl.mem_flags.READ_WRITE, rows * padded * out.itemsize)
        return buffer, padded, 0

    def finish(self, buffer, out, column, count, padded, rows):
        """Make the kernel's results visible in ``out`` (unmap, or copy back the rectangle)."""
        import pyopencl as cl

        queue = self.engine.queue
        if buffer is self._host[1]:
            mapped, _ = cl.enqueue_map_buffer(queue, buffer, cl.map_flags.READ, 0, out.shape, out.dtype)
            del mapped  # unmapping makes the kernel's writes visible in host memory
        else:
            itemsize = out.itemsize
            cl.enqueue_copy(queue, out, buffer, buffer_origin=(0, 0), host_origin=(column * itemsize, 0),
                            region=(count * itemsize, rows), buffer_pitches=(padded * itemsize,),
                            host_pitches=(out.strides[0],))
        queue.finish()
