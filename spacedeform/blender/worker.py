"""The add-on's worker: ``python -m spacedeform.blender.worker``, run with the Python that has
spacedeform (not Blender's), does the costly jobs outside Blender's thread with the OpenCL engine.

Implementation notes: ``docs/guide/implementation.md``.
"""
import json
import os
import sys
import time
import traceback
import warnings

import numpy as np

from ..deformation.binding import bind as bind_geometry
from ..deformation.one_pass import deform
from ..deformation.posing import CagePoser
from ..geometry import PointCloud, TriangleMesh
from ..io import read, write
from ..io.atomic import atomic_output
from ..mesh.cage import Cage
from ..mesh.make_cage import make_cage

#: Request fields that every job of that name needs.
FIELDS = {"bind": ("request", "output", "method"), "volume": ("request", "input", "pattern", "method"),
          "cage": ("request", "output"), "pose": ("request", "output", "method", "energy")}
_FAILURES = (ValueError, TypeError, OSError, RuntimeError, MemoryError, KeyError, ImportError)


def _arrays(path):
    with np.load(path, allow_pickle=False) as archive:
        return {key: archive[key] for key in archive.files}


def _cage(arrays):
    return Cage.oriented(arrays["cage_vertices"], arrays["cage_triangles"])


def _save(path, **arrays):
    with atomic_output(path) as handle:
        np.savez(handle, **arrays)


def bind(request):
    """The ``bind`` job: points bound to the rest cage, the binding saved; returns the bound point count."""
    arrays = _arrays(request["request"])
    binding = bind_geometry(arrays["points"], _cage(arrays), method=request["method"], progress=False,
                            **request.get("options", {}))
    binding.save(request["output"])
    return {"points": len(binding)}


def volume(request):
    """The ``volume`` job: one deformed VDB per pose, the rest-side work done once (``rest_work`` of
    :func:`~spacedeform.deformation.volume.deform_volume`); returns the files written."""
    arrays = _arrays(request["request"])
    cage, source = _cage(arrays), read(request["input"])
    files, rest_work = [], {}
    for frame, posed in zip(arrays["frames"].tolist(), arrays["poses"]):
        files.append(request["pattern"] % frame)
        write(files[-1], deform(source, cage, posed, request["method"], progress=False, rest_work=rest_work,
                                **request.get("options", {})))
    return {"files": files}


def cage(request):
    """The ``cage`` job: a cage enclosing the points (a mesh's when triangles are given)."""
    arrays = _arrays(request["request"])
    geometry = (TriangleMesh(arrays["points"], arrays["triangles"]) if "triangles" in arrays
                else PointCloud(arrays["points"]))
    made = make_cage(geometry, vertices=int(request.get("vertices", 200)), margin=request.get("margin"))
    _save(request["output"], vertices=made.vertices, triangles=made.triangles)
    return {"vertices": len(made.vertices), "notes": [str(note) for note in made.notes]}


def pose(request):
    """The ``pose`` job: the cage posed by handle points moved to their targets."""
    arrays = _arrays(request["request"])
    poser = CagePoser(_cage(arrays), arrays["handles"], method=request["method"], energy=request["energy"])
    _save(request["output"], vertices=poser.solve(arrays["targets"]))
    return {}


JOBS = {"bind": bind, "volume": volume, "cage": cage, "pose": pose}


def answer(request):
    """The reply to one request (a dict): the job's result with ``ok`` and ``seconds``, or the error."""
    start = time.perf_counter()
    try:
        name = request.get("job") if isinstance(request, dict) else None
        if name not in JOBS:
            raise ValueError(f"unknown job {name!r} (jobs: {', '.join(JOBS)})")
        missing = [field for field in FIELDS[name] if field not in request]
        if missing:
            raise ValueError(f"the {name} job needs {', '.join(missing)}")
        result = JOBS[name](request)
    except _FAILURES as error:
        traceback.print_exc(file=sys.stderr)
        return {"ok": False, "error": " ".join(str(error).split()) or type(error).__name__}
    return dict(result, ok=True, seconds=time.perf_counter() - start)


def warm_up():
    """Build the engine's context and MVC program before the first request (a four-point bind)."""
    tetrahedron = np.array([[1.0, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]])
    bind_geometry(np.zeros((4, 3)), Cage.oriented(tetrahedron, [[0, 1, 2], [0, 3, 1], [0, 2, 3], [1, 3, 2]]),
                  progress=False)


def serve(lines, reply):
    """Answer each JSON request of ``lines`` through ``reply(text)``."""
    for line in lines:
        if not line.strip():
            continue
        try:
            request = json.loads(line)
        except ValueError as error:
            response = {"ok": False, "error": f"request is not JSON: {error}"}
        else:
            response = answer(request)
        reply(json.dumps(response))


def main():
    replies = os.fdopen(os.dup(sys.stdout.fileno()), "w", buffering=1)
    os.dup2(sys.stderr.fileno(), sys.stdout.fileno())      # what libraries print must not reach the replies
    warnings.filterwarnings("ignore", message="Non-empty compiler output")   # pyopencl's build log
    warm_up()
    serve(sys.stdin, lambda text: print(text, file=replies, flush=True))


if __name__ == "__main__":
    main()
