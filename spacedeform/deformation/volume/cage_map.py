"""The deformation ``f`` of a cage method, evaluated chunk by chunk, with its Jacobians."""
import numpy as np

from ...coordinates.base import product
from ...coordinates.registry import method_named
from ...mesh.cage import Cage, CageError

#: Points per call of the coordinate function (bounds the weight matrices held at once).
CHUNK = 1 << 16
GRADIENT_CHUNK = 1 << 14


class CageMap:
    """The deformation ``f`` of a cage method, evaluated chunk by chunk, with its Jacobians."""

    def __init__(self, cage, posed, method, *, dtype, device, options):
        self.method = method_named(method)
        self.function = self.method.coordinates
        self.cage, self.posed = cage, posed
        self.dtype, self.device = dtype, device
        self.has_gradients = self.method.gradients
        self.options = dict(self.method.check_options(options))
        if self.method.domain == "inside" and "outside" not in self.options:
            # inside-only methods: points outside the cage get background anyway; MVC keeps the
            # map defined there, so that the forward image and Newton's iterates can cross it
            self.options["outside"] = "mvc"
        self.options.pop("gradients", None)
        self.evaluations = 0
        self._chunked = self.method.weight_chunks is not None and not self.options
        self._offsets = np.asarray(posed, dtype=np.float64) - cage.centre
        self._storage = {}   # reusable storage (Green's): one for every chunk, per gradients flag

    def _coordinates(self, points, gradients):
        extra = {"gradients": True} if gradients else {}
        if self.method.reusable_storage is not None:
            # one storage for all the chunks: fresh memory for each would cost more than the
            # kernel's writes (Green, 1.5e6 points, 162 vertices: 1.22 s against 0.88 s kernel time)
            if gradients not in self._storage:
                self._storage[gradients] = self.method.reusable_storage(
                    GRADIENT_CHUNK if gradients else CHUNK, self.cage, dtype=self.dtype, device=self.device,
                    gradients=gradients)
            extra["out"] = self._storage[gradients]
        return self.function(points, self.cage, dtype=self.dtype, device=self.device, progress=False,
                             **self.options, **extra)

    def __call__(self, points, jacobians=False):
        """``f(points)`` ``(n, 3)``, and with ``jacobians`` also ``J (n, 3, 3)``."""
        points = np.ascontiguousarray(points, dtype=np.float64)
        n = len(points)
        moved = np.empty((n, 3))
        result = np.empty((n, 3, 3)) if jacobians else None
        self.evaluations += n
        if n == 0:
            return (moved, result) if jacobians else moved
        exact = jacobians and self.has_gradients
        if self._chunked:
            if exact or self.method.positions is None:
                self._mvc_chunks(points, moved, result if exact else None)
            else:       # no weights at all (MVC's positions kernel)
                moved[:] = self.method.positions(points, self.cage, self.posed, dtype=self.dtype,
                                                 device=self.device, progress=False)
            return (moved, result) if jacobians else moved
        step = GRADIENT_CHUNK if exact else CHUNK
        for start in range(0, n, step):
            rows = slice(start, min(start + step, n))
            coordinates = self._coordinates(points[rows], exact)
            moved[rows] = coordinates.deform(self.posed)
            if exact:
                result[rows] = coordinates.jacobians(self.posed)
        if jacobians and not exact:
            result[:] = self._finite_difference_jacobians(points)
        return (moved, result) if jacobians else moved

    def _mvc_chunks(self, points, moved, jacobians):
        """Through the method's weight chunks (MVC's): one kernel set-up for all the points,
        weights (and gradients) used chunk by chunk and never held all at once."""
        for chunk in self.method.weight_chunks(points, self.cage, dtype=self.dtype, device=self.device,
                                              progress=False, gradients=jacobians is not None):
            rows = slice(chunk.start, chunk.stop)
            moved[rows] = product(chunk.weights, self._offsets)   # in the weights' precision
            moved[rows] += self.cage.centre
            if jacobians is not None:
                for axis, gradient in enumerate(chunk.gradients):
                    jacobians[rows, :, axis] = product(gradient, self._offsets)

    def _finite_difference_jacobians(self, points):
        """Central differences, for methods without gradients (1e-4 cage sizes)."""
        h = 1e-4 * self.cage.scale
        columns = []
        for axis in range(3):
            e = np.zeros(3)
            e[axis] = h
            columns.append((self(points + e) - self(points - e)) / (2 * h))
        return np.stack(columns, axis=2)

    def posed_guess(self, targets):
        """First guess of f^-1: coordinates of the targets w.r.t. the posed cage, applied to the rest cage
        (the targets themselves where the posed cage is not a valid cage)."""
        try:
            posed_cage = Cage(self.posed, self.cage.triangles)
        except CageError:
            return np.array(targets, dtype=np.float64)
        guess = np.empty((len(targets), 3))
        for start in range(0, len(targets), CHUNK):
            rows = slice(start, min(start + CHUNK, len(targets)))
            coordinates = self.function(targets[rows], posed_cage, dtype=self.dtype, device=self.device,
                                        progress=False, **self.options)
            guess[rows] = coordinates.deform(self.cage.vertices)
        return guess
