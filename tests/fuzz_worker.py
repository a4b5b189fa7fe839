"""The child process of ``tests/test_fuzz.py``: under an address-space limit, it reads each file it is
sent (one JSON request a line on stdin) and answers with what happened (one JSON line on stdout).

An answer is ``{"outcome": "refused" | "read" | "wrong", "type": ..., "message": ...}``: ``refused``
when the reader raised its documented error, ``read`` when it returned geometry whose values are all
finite (missing points aside, where the format has them), ``wrong`` otherwise (another exception, or
non-finite values). A crash or a hang shows as no answer at all.
"""
import importlib
import importlib.util
import json
import resource
import sys
import traceback

import numpy as np

import spacedeform as sd
from spacedeform.deformation.binding import Binding, BindingError
from spacedeform.io.handles import read_handles

#: reader name -> (function, the exceptions that are a clean refusal: the reader's documented error, and
#: ResourceError for a file that announces more than the memory budget holds)
READERS = {
    "geometry": (sd.read, (sd.GeometryFileError, sd.ResourceError)),
    "cage": (sd.Cage.load, (sd.GeometryFileError, sd.CageError, sd.ResourceError)),
    "binding": (Binding.load, (BindingError, sd.ResourceError)),
    "handles": (read_handles, (sd.GeometryFileError,)),
}
#: Dense voxel count up to which a volume's values are all checked.
DENSE_CHECK = 1 << 25


def address_space():
    """This process's mapped address space in bytes (``VmSize``)."""
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith("VmSize:"):
                return int(line.split()[1]) * 1024
    raise RuntimeError("no VmSize in /proc/self/status")


def _non_finite(name, values):
    values = np.asarray(values)
    if values.dtype.kind == "f" and not np.isfinite(values).all():
        return f"{name}: {int((~np.isfinite(values)).sum())} non-finite values"
    return None


def _grid_problem(grid):
    """Non-finite values of a grid: all of them in its active bounding box, densely, up to DENSE_CHECK voxels;
    beyond, its extremes."""
    lo, hi = grid.evalActiveVoxelBoundingBox()
    shape = tuple(int(b - a + 1) for a, b in zip(lo, hi)) + (() if isinstance(grid.background, float) else (3,))
    found = _non_finite(f"grid {grid.name!r} background", np.array(grid.background, dtype=np.float64))
    if min(shape) < 1 or np.prod(shape, dtype=float) > DENSE_CHECK:
        return found or _non_finite(f"grid {grid.name!r} extremes", np.array(grid.evalMinMax(), dtype=np.float64))
    dense = np.empty(shape, dtype=np.float32)
    grid.copyToArray(dense, ijk=lo)
    return found or _non_finite(f"grid {grid.name!r}", dense)


def problems(result):
    """What is wrong with a successful read: non-finite values (missing points of a point cloud aside)."""
    if isinstance(result, sd.Volume):
        found = [_grid_problem(grid) for grid in result.grids]
    elif isinstance(result, Binding):
        weights = result.coordinates.weights
        found = [_non_finite("weights", getattr(weights, "data", weights))]
    elif hasattr(result, "target"):          # handles
        point = result.point[result.vertex < 0]
        found = [_non_finite("targets", result.target), _non_finite("points", point)]
    elif isinstance(result, sd.Cage):
        found = [_non_finite("cage vertices", result.vertices)]
    else:
        present = ~getattr(result, "missing", np.zeros(len(result.points), dtype=bool))
        found = [_non_finite("points", result.points[present])]
        normals = getattr(result, "normals", None)
        if normals is not None:
            found.append(_non_finite("normals", normals[present]))
        if hasattr(result, "vertices"):
            found.append(_non_finite("vertices", result.vertices))
    return "; ".join(p for p in found if p)


def _raised_at(error):
    """``file:line function`` of the frame that raised ``error``."""
    frame = traceback.extract_tb(error.__traceback__)[-1]
    return f"{frame.filename}:{frame.lineno} {frame.name}"


def answer(request):
    function, refusals = READERS[request["reader"]]
    try:
        result = function(request["path"])
    except refusals as error:
        return {"outcome": "refused", "type": type(error).__name__, "message": str(error)[:300]}
    except BaseException as error:   # noqa: B902 - the point is to report any other exception
        return {"outcome": "wrong", "type": type(error).__name__, "message": str(error)[:300],
                "where": _raised_at(error)}
    try:
        problem = problems(result)
    except Exception as error:     # noqa: B902 - e.g. values that OpenVDB fails to decode only now
        problem = f"{type(error).__name__} while checking the values: {error}"
    if problem:
        return {"outcome": "wrong", "type": type(result).__name__, "message": problem}
    return {"outcome": "read", "type": type(result).__name__, "message": ""}


def main():
    allowance = int(sys.argv[1])
    if importlib.util.find_spec("pyopenvdb"):      # mapped before the limit is set, as the other readers are
        importlib.import_module("pyopenvdb")
    limit = address_space() + allowance
    resource.setrlimit(resource.RLIMIT_AS, (limit, resource.getrlimit(resource.RLIMIT_AS)[1]))
    print(json.dumps({"ready": limit}), flush=True)
    for line in sys.stdin:
        print(json.dumps(answer(json.loads(line))), flush=True)


if __name__ == "__main__":
    main()
