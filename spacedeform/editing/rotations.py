"""The local step of ARAP: the rotation closest to each covariance ``S = sum_j w_j e'_j e_j^T``.

Implementation notes: ``docs/guide/implementation.md``.
"""
import numpy as np

from ..backend.engine import NUMPY, resolve_device
from ..backend.kernel_host import KernelHost

#: The most Newton steps of the kernel's eigenvalue (it stops at rounding: 1 for a scaled rotation,
#: about 5-10 for a random covariance).
NEWTON_STEPS = 50


def best_rotations(covariances):
    """``(n, 3, 3)`` rotations maximising ``trace(R^T S)`` for each covariance ``S`` ``(n, 3, 3)``
    (the NumPy float64 twin)."""
    u, _, vt = np.linalg.svd(covariances)
    d = np.sign(np.linalg.det(u @ vt))
    d[d == 0] = 1.0
    u[:, :, 2] *= d[:, None]          # the smallest singular value's column (numpy sorts them down)
    return u @ vt


class RotationKernel(KernelHost):
    """The local step on an OpenCL device: ``kernel(covariances)`` gives the rotations ``(n, 3, 3)``
    float64 (computed in the kernel's ``dtype``)."""

    def __init__(self, engine, dtype="float64"):
        import pyopencl as cl

        super().__init__(engine, dtype)
        self.kernel = cl.Kernel(engine.program("rotations", self.dtype, NEWTON_STEPS=NEWTON_STEPS), "best_rotations")
        self.chunk = engine.chunk_points(2 * 9 * np.dtype(self.real).itemsize, self.dtype)

    def __call__(self, covariances):
        import pyopencl as cl

        flat = np.ascontiguousarray(np.asarray(covariances).reshape(-1, 9), dtype=self.real)
        out = np.empty_like(flat)
        context, queue = self.engine.context, self.engine.queue
        # on a CPU device the kernel reads and writes the host arrays themselves (no copies)
        host = bool(self.engine.device.type & cl.device_type.CPU)
        for start in range(0, len(flat), self.chunk):
            part, into = flat[start:start + self.chunk], out[start:start + self.chunk]
            if host:
                source = cl.Buffer(context, cl.mem_flags.READ_ONLY | cl.mem_flags.USE_HOST_PTR, hostbuf=part)
                target = cl.Buffer(context, cl.mem_flags.WRITE_ONLY | cl.mem_flags.USE_HOST_PTR, hostbuf=into)
            else:
                source = cl.Buffer(context, cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR, hostbuf=part)
                target = cl.Buffer(context, cl.mem_flags.WRITE_ONLY, part.nbytes)
            self.kernel(queue, (len(part),), None, source, target, np.int32(len(part)))
            if host:
                mapped, _ = cl.enqueue_map_buffer(queue, target, cl.map_flags.READ, 0, into.shape, into.dtype)
                del mapped      # unmapping makes the kernel's writes visible in the host array
            else:
                cl.enqueue_copy(queue, into, target)
        queue.finish()
        return out.reshape(-1, 3, 3).astype(np.float64, copy=False)


def rotation_solver(device=None, dtype="float64"):
    """The local step for ``device`` (as the coordinates take it): :func:`best_rotations` for
    ``"numpy"``, else a :class:`RotationKernel` in ``dtype``."""
    engine = resolve_device(device)
    return best_rotations if engine == NUMPY else RotationKernel(engine, dtype)
