"""Peak memory of the coordinate methods, estimated from their parameters before they allocate, and
checked against the memory budget (:func:`spacedeform.backend.memory.check_memory`): a computation that
cannot fit is refused at once with the estimate and what to change, instead of failing after it has
allocated (or running for minutes first).

Implementation notes: ``docs/guide/implementation.md``.
"""
from ..backend.engine import LANES, NUMPY, resolve_precision
from ..backend.memory import ResourceError, check_memory, format_bytes, shares_host_memory

__all__ = ["check_dense_weights", "check_harmonic_memory", "check_pmvc_memory", "dense_weights_bytes",
           "harmonic_bytes", "pmvc_bytes"]

#: Harmonic coordinates, per grid node: the boundary scheme kept during the solve (first crossing per
#: direction, 48 bytes; diagonal, links, labels), the solver's copies of the operator and the
#: classification's and the scheme's temporaries (measured: 770 bytes a node in all at 96^3, float32).
HARMONIC_NODE_BYTES = 160
#: Per vector lane and node: the solution read back (1: every node when the grid is kept, else only
#: the interpolation's; the right-hand sides go as sparse entries), and the device's six CG vectors
#: plus three per coarse level (6 + 3/7).
HARMONIC_HOST_VECTORS, HARMONIC_DEVICE_VECTORS = 1, 6 + 3 / 7
#: The NumPy twin, per node: its six float64 coupling arrays and its stencil temporaries (eight vectors;
#: measured in all: 706 bytes a node at resolution 40 with 8 lanes, against an estimate of 1,345).
HARMONIC_TWIN_NODE_BYTES, HARMONIC_TWIN_VECTORS = 50, 8
#: Per weight (point x cage vertex) and matrix (the weights, each gradient): the raw interpolated values
#: (dense, 8 bytes) and the boundary values' product added to them (CSR, 12), rounded up; then the row
#: correction's arrays on the kept entries, and those of the gradients' correction.
HARMONIC_WEIGHT_BYTES, CORRECTION_WEIGHT_BYTES, GRADIENT_CORRECTION_BYTES = 24, 170, 30
#: PMVC's NumPy twin, per pixel ray and cage triangle: three edge functions, the depth, the coverage
#: mask and two temporaries.
PMVC_TWIN_RAY_BYTES = 49
#: PMVC per point besides its weights: its copies (normalized, rest points), winding number, masks.
PMVC_POINT_BYTES = 200


def dense_weights_bytes(n_points, cage, method, dtype, device, gradients=False):
    """Bytes of the dense weights of ``method`` (a :class:`~spacedeform.coordinates.method.Method`) for
    ``n_points`` points: ``n x (V [+ F])`` values, four times that with gradients."""
    engine, dtype = resolve_precision(device, dtype)
    columns = len(cage.vertices) + (len(cage.triangles) if method.face_weights else 0)
    itemsize = 8 if engine == NUMPY or dtype == "float64" else 4
    return int(n_points) * columns * itemsize * (4 if gradients else 1)


def check_dense_weights(n_points, cage, method, *, dtype, device, gradients, operation):
    """Refuse ``operation`` (``"bind"`` or ``"deform"``) of a dense-weight method whose weights cannot fit."""
    if method.storage == "sparse":          # harmonic coordinates check their own peak
        return
    needed = dense_weights_bytes(n_points, cage, method, dtype, device, gradients)
    advice = []
    if operation == "bind" and method.weight_chunks is not None:
        advice.append("use deform (one pass, chunk by chunk: bounded memory) instead of bind")
    elif method.weight_chunks is None:
        advice.append("use method 'mvc', which deform evaluates chunk by chunk")
    advice.append(f"{operation} fewer points at a time")
    if gradients:
        advice.append("leave out the gradients (4x the weights)")
    check_memory(needed, f"{operation} with {method.name} weights of {n_points} points x "
                         f"{len(cage.vertices)} cage vertices{' with gradients' if gradients else ''}",
                 "; or ".join(advice))


def harmonic_bytes(grid, n_points, cage, dtype, engine, *, gradients=False, keep_grid=False):
    """``(host bytes, device bytes)`` of :func:`~spacedeform.coordinates.harmonic.harmonic_coordinates`
    on ``grid`` (a harmonic Grid); device bytes are host bytes too on CPU devices and the NumPy twin."""
    from .harmonic.laplace import last_batch_lanes

    nodes = grid.n_nodes
    twin = engine == NUMPY
    vector = LANES["float64"] * 8 if twin else LANES[dtype] * (8 if dtype == "float64" else 4)
    lanes = LANES["float64"] if twin else LANES[dtype]
    last = last_batch_lanes(len(cage.vertices), lanes)
    solvers = 1 + (last / lanes if last < lanes else 0)       # a narrower solver for the last batch
    host = nodes * (HARMONIC_NODE_BYTES + HARMONIC_HOST_VECTORS * vector)
    device = nodes * (HARMONIC_DEVICE_VECTORS * vector * solvers + vector // LANES[dtype] + 2)   # + diag, mask, links
    if twin:
        host += nodes * (HARMONIC_TWIN_NODE_BYTES + HARMONIC_TWIN_VECTORS * vector)
    weights = int(n_points) * len(cage.vertices)
    host += weights * (HARMONIC_WEIGHT_BYTES * (4 if gradients else 1) + CORRECTION_WEIGHT_BYTES
                       + (GRADIENT_CORRECTION_BYTES if gradients else 0))
    if keep_grid:         # the solved values at the nodes inside the cage (CSR)
        box = float(grid.spacing) ** 3 * float(grid.cells.prod())
        host += int(nodes * min(1.0, abs(cage.signed_volume()) / box) * len(cage.vertices) * 12)
    return host, device


def check_harmonic_memory(grid, resolution, n_points, cage, dtype, engine, gradients=False, keep_grid=False):
    """Refuse harmonic coordinates at ``resolution`` (on ``grid``) whose peak memory cannot fit (host
    memory, and a GPU's own)."""
    host, device = harmonic_bytes(grid, n_points, cage, dtype, engine, gradients=gradients, keep_grid=keep_grid)
    what = (f"harmonic coordinates at resolution {resolution} ({grid.n_nodes:.3g} grid nodes, "
            f"{n_points} points, {len(cage.vertices)} cage vertices)")
    weights, _ = harmonic_bytes(grid, 0, cage, dtype, engine, gradients=gradients)
    weights = host - weights
    advice = ["a lower resolution (memory grows with its cube)", "fewer points at a time"]
    if weights > host + device - weights:
        advice.reverse()
    advice = "use " + "; or ".join(advice + (["no keep_grid"] if keep_grid else []))
    if shares_host_memory(engine):
        check_memory(host + device, what, advice)
        return
    check_memory(host, what, advice)
    available = int(engine.device.global_mem_size)
    if device > available:
        raise ResourceError(what + " on the device", device, available, f"the global memory of {engine.name}",
                            advice)


def pmvc_bytes(n_points, cage, resolution, dtype, engine):
    """Bytes of :func:`~spacedeform.coordinates.pmvc.positive_mean_value_coordinates`: the dense weights,
    the kernel's scratch (per work-item cube maps and triangle records) or, for the NumPy twin, its
    per-point ray casting (rays x triangles)."""
    vertices, triangles = len(cage.vertices), len(cage.triangles)
    rays = 6 * resolution * resolution
    if engine == NUMPY:
        return int(n_points) * (vertices * 8 + PMVC_POINT_BYTES) + rays * triangles * PMVC_TWIN_RAY_BYTES
    itemsize = 8 if dtype == "float64" else 4
    lanes = LANES[dtype]
    items = max(1, int(engine.device.max_compute_units)) * 16
    stride = -(-resolution // lanes) * lanes
    padded = -(-max(triangles, 1) // lanes) * lanes
    scratch = items * ((6 * resolution * stride + 2 * lanes) * (itemsize + 4) + padded * (17 * itemsize + 28))
    return int(n_points) * (vertices * itemsize + PMVC_POINT_BYTES) + scratch


def check_pmvc_memory(n_points, cage, resolution, dtype, engine):
    """Refuse positive mean value coordinates whose peak memory cannot fit."""
    needed = pmvc_bytes(n_points, cage, resolution, dtype, engine)
    check_memory(needed, f"positive mean value coordinates of {n_points} points x {len(cage.vertices)} cage "
                         f"vertices at resolution {resolution}",
                 "use fewer points at a time" + (" or a lower resolution (the twin casts 6 resolution^2 rays "
                                                 f"per point: {format_bytes(needed)})" if engine == NUMPY else ""))
