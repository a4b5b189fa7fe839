"""Harmonic coordinates bind: the Blender Mesh Deform case, and a direct SciPy solve of the same grid.

A 40,962-vertex icosphere mesh (radius 1, ``icosphere(6)``) in icosphere cages of radius 1.3 with
42 and 162 vertices, bound at 32^3, 64^3 and 128^3; each run in its own process so that its peak
memory (max RSS) is its own. In the same run, a direct sparse LU factorisation (SciPy's SuperLU,
what Blender does with Eigen's SparseLU) of the same 64^3 grid system, solved for all right-hand
sides. In the same run, Blender's Mesh Deform (precision 5, its default) binds the same mesh in the
same two cages, in the Blender venv that ``make test`` builds (.venv/blender; skipped, with a note,
where it is missing): issue 15's target is the 64^3 bind in the 162-vertex cage faster than it.
Prints a table and writes JSON to benchmarks/results/.

    .venv/bin/python benchmarks/bench_harmonic.py [--quick] [--repeats 2]
"""
import argparse
import json
import multiprocessing as mp
import os
import platform
import resource
import subprocess
import sys
import time
from datetime import date
from pathlib import Path

import numpy as np

CAGES = {42: 1, 162: 2}
BLENDER_PYTHON = os.environ.get("SPACEDEFORM_BLENDER_PYTHON",
                                str(Path(__file__).resolve().parents[1] / ".venv" / "blender" / "bin" / "python"))
#: Mesh Deform's bind in Blender: Blender counts an icosphere's subdivisions from 1 (12 vertices), so
#: its subdivisions 7 are our icosphere(6); the bind happens at the next evaluation, which is timed with it.
MESH_DEFORM = r"""
import json, sys, time
import bpy
args = json.loads(sys.argv[1])
bpy.ops.object.select_all(action="SELECT"); bpy.ops.object.delete()
bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=args["cage_subdivisions"], radius=1.3)
cage = bpy.context.active_object
bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=7, radius=1.0)
mesh = bpy.context.active_object
modifier = mesh.modifiers.new("MeshDeform", "MESH_DEFORM")
modifier.object, modifier.precision = cage, 5
times = []
for _ in range(args["repeats"]):
    if modifier.is_bound:
        bpy.ops.object.meshdeform_bind(modifier="MeshDeform")      # (the same operator unbinds)
    start = time.perf_counter()
    bpy.ops.object.meshdeform_bind(modifier="MeshDeform")
    mesh.evaluated_get(bpy.context.evaluated_depsgraph_get()).data
    times.append(time.perf_counter() - start)
    assert modifier.is_bound
print("RESULT " + json.dumps({"bpy": bpy.app.version_string, "vertices": len(mesh.data.vertices),
                              "cage_vertices": len(cage.data.vertices), "seconds": min(times), "all_seconds": times}))
"""


def _peak_mb():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _bind(resolution, n_cage, repeats, queue):
    """The bind in a fresh process (its first: the OpenCL programs loaded, pyopencl's launchers
    generated), then the best of ``repeats`` more in the same process, as Mesh Deform's best of 3."""
    import spacedeform as sd
    from spacedeform.datasets import icosphere

    points = icosphere(6, 1.0)[0]
    cage = sd.Cage(*icosphere(CAGES[n_cage], 1.3))
    times = []
    for _ in range(1 + repeats):
        start = time.perf_counter()
        coords = sd.harmonic_coordinates(points, cage, resolution=resolution, progress=False)
        times.append(time.perf_counter() - start)
    seconds, best = times[0], min(times[1:], default=times[0])
    rng = np.random.default_rng(0)
    A, t = rng.normal(size=(3, 3)) + 2 * np.eye(3), rng.normal(size=3)
    posed = cage.vertices @ A.T + t
    size = np.linalg.norm(posed.max(axis=0) - posed.min(axis=0))
    error = float(np.abs(coords.deform(posed) - (points @ A.T + t)).max() / size)
    W = coords.weights
    p = coords.parameters
    queue.put({"resolution": resolution, "cage_vertices": n_cage, "points": len(points), "seconds": seconds,
               "best_seconds": best, "all_seconds": times, "stage_seconds": p["stage_seconds"],
               "affine_error": error, "peak_mb": _peak_mb(), "nnz": int(W.nnz),
               "sparse_mb": (W.data.nbytes + W.indices.nbytes + W.indptr.nbytes) / 2**20,
               "iterations": p["iterations"], "batch_iterations": p["batch_iterations"],
               "residual": p["residual"], "unknown_nodes": p["unknown_nodes"], "fixed_nodes": p["fixed_nodes"],
               "cells": p["grid"]["cells"]})


def _direct(resolution, n_cage, queue):
    import spacedeform as sd
    from scipy.sparse.linalg import splu
    from spacedeform.datasets import icosphere
    from spacedeform.coordinates.harmonic.boundary import boundary_scheme
    from spacedeform.coordinates.harmonic.grid import Grid, classify_cells
    from spacedeform.coordinates.harmonic.laplace import UNKNOWN, laplace_system

    cage = sd.Cage(*icosphere(CAGES[n_cage], 1.3))
    grid = Grid.around(cage, resolution)
    scheme = boundary_scheme(grid, cage, classify_cells(grid, cage))
    A, index = laplace_system(scheme.labels == UNKNOWN, scheme.diag, scheme.links)
    B = scheme.rhs[index].toarray()
    start = time.perf_counter()
    lu = splu(A.tocsc())
    factor = time.perf_counter() - start
    X = lu.solve(B)
    seconds = time.perf_counter() - start
    queue.put({"resolution": resolution, "cage_vertices": n_cage, "unknowns": A.shape[0],
               "factor_seconds": factor, "seconds": seconds, "peak_mb": _peak_mb(),
               "lu_nnz": int(lu.L.nnz + lu.U.nnz), "solution_finite": bool(np.isfinite(X).all())})


def _mesh_deform(n_cage, repeats=3):
    """Mesh Deform's bind (precision 5) of the 40,962-vertex icosphere in the ``n_cage``-vertex cage, best
    of ``repeats``, or None where Blender's venv is missing."""
    if not os.path.isfile(BLENDER_PYTHON):
        return None
    arguments = json.dumps({"cage_subdivisions": CAGES[n_cage] + 1, "repeats": repeats})
    done = subprocess.run([BLENDER_PYTHON, "-c", MESH_DEFORM, arguments], capture_output=True, text=True)
    lines = [line for line in done.stdout.splitlines() if line.startswith("RESULT ")]
    if done.returncode or not lines:
        sys.exit(f"the Blender run failed:\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}")
    result = json.loads(lines[-1][len("RESULT "):])
    assert result["vertices"] == 40962 and result["cage_vertices"] == n_cage, result
    return result


def _run(target, *args):
    queue = mp.get_context("spawn").Queue()
    process = mp.get_context("spawn").Process(target=target, args=args + (queue,))
    process.start()
    result = queue.get()
    process.join()
    return result


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="32^3 and 64^3 only, no direct solve")
    parser.add_argument("--repeats", type=int, default=2, help="binds after the first in each process")
    args = parser.parse_args()
    import pyopencl
    import scipy

    import spacedeform
    from spacedeform.backend.engine import resolve_device

    engine = resolve_device(None)
    runs = []
    for n_cage in (42, 162):
        for resolution in ((32, 64) if args.quick else (32, 64, 128)):
            result = _run(_bind, resolution, n_cage, args.repeats)
            runs.append(result)
            print(f"bind {resolution:4d}^3 cage {n_cage:4d}: {result['seconds']:8.2f} s first, "
                  f"{result['best_seconds']:7.2f} s best of {args.repeats} more, affine error "
                  f"{result['affine_error']:.1e}, peak {result['peak_mb']:7.0f} MB, {result['nnz']} weights "
                  f"({result['sparse_mb']:.1f} MB), {result['iterations']} iterations, residual "
                  f"{result['residual']:.1e}", flush=True)
    mesh_deform = {n_cage: _mesh_deform(n_cage) for n_cage in CAGES}
    if mesh_deform[162] is None:
        print(f"no Blender venv at {BLENDER_PYTHON}: Mesh Deform not timed (`make blender-venv` builds it)")
    for n_cage, figures in mesh_deform.items():
        if figures is None:
            continue
        ours = next(r for r in runs if r["resolution"] == 64 and r["cage_vertices"] == n_cage)
        figures["bind_64_over_mesh_deform"] = ours["seconds"] / figures["seconds"]
        figures["best_bind_64_over_mesh_deform"] = ours["best_seconds"] / figures["seconds"]
        print(f"Mesh Deform (Blender {figures['bpy']}, precision 5) cage {n_cage:4d}: {figures['seconds']:.2f} s "
              f"(best of {len(figures['all_seconds'])}); our 64^3 bind takes {figures['bind_64_over_mesh_deform']:.2f}x "
              f"its time first in a process, {figures['best_bind_64_over_mesh_deform']:.2f}x at best", flush=True)
    if mesh_deform[162] is not None:
        figures = mesh_deform[162]
        print(f"target (issue 15): 64^3 in the 162-vertex cage faster than Mesh Deform: best of each "
              f"{'met' if figures['best_bind_64_over_mesh_deform'] < 1 else 'NOT met'}, our first bind in a process "
              f"{'met' if figures['bind_64_over_mesh_deform'] < 1 else 'NOT met'}")
    large = next((r for r in runs if r["resolution"] == 128 and r["cage_vertices"] == 162), None)
    if large is not None:
        print(f"target (issue 15): 128^3 in the 162-vertex cage under 20 s: first bind in a process "
              f"{'met' if large['seconds'] < 20 else 'NOT met'} ({large['seconds']:.1f} s), best "
              f"{'met' if large['best_seconds'] < 20 else 'NOT met'} ({large['best_seconds']:.1f} s)")
    direct = None if args.quick else _run(_direct, 64, 162)
    if direct:
        print(f"direct SuperLU 64^3 cage 162: {direct['seconds']:.2f} s (factor {direct['factor_seconds']:.2f} s), "
              f"peak {direct['peak_mb']:.0f} MB, {direct['unknowns']} unknowns", flush=True)
        ours = next(r for r in runs if r["resolution"] == 64 and r["cage_vertices"] == 162)
        print(f"speed-up at 64^3 / 162: {direct['seconds'] / ours['seconds']:.1f}x (bind includes grid, "
              f"boundary scheme and interpolation; the direct figure is the factorisation and solves only)")
    report = {
        "benchmark": "bench_harmonic", "date": date.today().isoformat(),
        "machine": {"platform": platform.platform(), "processor": platform.processor(),
                    "cpus": os.cpu_count(), "python": sys.version.split()[0]},
        "device": engine.name if engine != "numpy" else "numpy",
        "versions": {"spacedeform": spacedeform.__version__, "numpy": np.__version__,
                     "scipy": scipy.__version__, "pyopencl": pyopencl.VERSION_TEXT},
        "binds": runs, "direct": direct, "mesh_deform": {str(n): figures for n, figures in mesh_deform.items()},
    }
    out = Path(__file__).resolve().parent / "results" / f"bench_harmonic-{date.today().isoformat()}.json"
    out.parent.mkdir(exist_ok=True)
    tmp = out.with_suffix(".tmp")
    tmp.write_text(json.dumps(report, indent=2))
    os.replace(tmp, out)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
