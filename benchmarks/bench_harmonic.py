"""Harmonic coordinates bind: the Blender Mesh Deform case, and a direct SciPy solve of the same grid.

A 40,962-vertex icosphere mesh (radius 1, ``icosphere(6)``) in icosphere cages of radius 1.3 with
42 and 162 vertices, bound at 32^3, 64^3 and 128^3; each run in its own process so that its peak
memory (max RSS) is its own. In the same run, a direct sparse LU factorisation (SciPy's SuperLU,
what Blender does with Eigen's SparseLU) of the same 64^3 grid system, solved for all right-hand
sides. Prints a table and writes JSON to benchmarks/results/.

    .venv/bin/python benchmarks/bench_harmonic.py [--quick]
"""
import argparse
import json
import multiprocessing as mp
import os
import platform
import resource
import sys
import time
from datetime import date
from pathlib import Path

import numpy as np

CAGES = {42: 1, 162: 2}


def _peak_mb():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _bind(resolution, n_cage, queue):
    import spacedeform as sd
    from spacedeform.datasets import icosphere

    points = icosphere(6, 1.0)[0]
    cage = sd.Cage(*icosphere(CAGES[n_cage], 1.3))
    start = time.perf_counter()
    coords = sd.harmonic_coordinates(points, cage, resolution=resolution, progress=False)
    seconds = time.perf_counter() - start
    rng = np.random.default_rng(0)
    A, t = rng.normal(size=(3, 3)) + 2 * np.eye(3), rng.normal(size=3)
    posed = cage.vertices @ A.T + t
    size = np.linalg.norm(posed.max(axis=0) - posed.min(axis=0))
    error = float(np.abs(coords.deform(posed) - (points @ A.T + t)).max() / size)
    W = coords.weights
    p = coords.parameters
    queue.put({"resolution": resolution, "cage_vertices": n_cage, "points": len(points), "seconds": seconds,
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
    args = parser.parse_args()
    import pyopencl
    import scipy

    import spacedeform
    from spacedeform.backend.engine import resolve_device

    engine = resolve_device(None)
    runs = []
    for n_cage in (42, 162):
        for resolution in ((32, 64) if args.quick else (32, 64, 128)):
            result = _run(_bind, resolution, n_cage)
            runs.append(result)
            print(f"bind {resolution:4d}^3 cage {n_cage:4d}: {result['seconds']:8.2f} s, affine error "
                  f"{result['affine_error']:.1e}, peak {result['peak_mb']:7.0f} MB, {result['nnz']} weights "
                  f"({result['sparse_mb']:.1f} MB), {result['iterations']} iterations, residual "
                  f"{result['residual']:.1e}", flush=True)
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
        "binds": runs, "direct": direct,
    }
    out = Path(__file__).resolve().parent / "results" / f"bench_harmonic-{date.today().isoformat()}.json"
    out.parent.mkdir(exist_ok=True)
    tmp = out.with_suffix(".tmp")
    tmp.write_text(json.dumps(report, indent=2))
    os.replace(tmp, out)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
