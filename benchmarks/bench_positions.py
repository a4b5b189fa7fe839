"""Benchmark: MVC's positions kernel (the deformed points, no weights) beside weights then product.

    .venv/bin/python benchmarks/bench_positions.py [--points 200000,1000000] [--repeats 3] [--json PATH]

Points uniform in the unit ball (radius 0.98), three icosphere cages of radius 1.3 (42, 162 and 642
vertices) and, where the shared data is present, the bunny's concave cage with points sampled in it;
a non-affine pose (``bench_mvc.twisted``). Per case, interleaved best of ``--repeats``:

- ``weights``: ``mean_value_coordinates(points, cage).deform(posed)``, what ``sd.deform`` ran before:
  the weights written by the kernel, then their product with the posed cage;
- ``positions``: ``mean_value_positions(points, cage, posed)``, what ``sd.deform`` runs now.

Both in float32 on the default device, with the largest difference of each to the float64 NumPy
twin on the first 2,000 points. Prints a Markdown table and writes JSON (machine, device, versions,
every figure) to ``benchmarks/results/bench_positions-<date>.json``.
"""
import argparse
import datetime
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_mvc import best_times_interleaved, machine_info, twisted, versions, write_json  # noqa: E402

import spacedeform as sd  # noqa: E402
from spacedeform.backend.engine import resolve_device  # noqa: E402
from spacedeform.coordinates.mvc import mean_value_positions  # noqa: E402
from spacedeform.datasets import icosphere, shared_file, uniform_ball  # noqa: E402
from spacedeform.mesh.queries import inside_cage  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
BUNNY_CAGE = "cages-tri-misc/bunny-cage-robust.obj"
CHECKED = 2000


def cases(sizes):
    """``(name, cage, points)`` for every cage and size."""
    for subdivisions in (1, 2, 3):
        cage = sd.Cage(*icosphere(subdivisions, radius=1.3))
        for n in sizes:
            yield f"icosphere {len(cage.vertices)}", cage, uniform_ball(n, radius=0.98, seed=0)
    try:
        cage = sd.Cage.load(shared_file(BUNNY_CAGE))
    except (FileNotFoundError, OSError):     # no shared data on this machine
        return
    rng = np.random.default_rng(0)
    lo, hi = cage.vertices.min(axis=0), cage.vertices.max(axis=0)
    candidates = rng.uniform(lo, hi, size=(4 * max(sizes), 3))
    inside = candidates[inside_cage(candidates, cage)]
    for n in sizes:
        yield "bunny (shared, concave)", cage, inside[:n]


def run(sizes, repeats):
    rows = []
    for name, cage, points in cases(sizes):
        posed = twisted(cage.vertices)
        reference = sd.mean_value_coordinates(points[:CHECKED], cage, device="numpy", progress=False).deform(posed)
        weights = lambda: sd.mean_value_coordinates(points, cage, progress=False).deform(posed)  # noqa: E731
        positions = lambda: mean_value_positions(points, cage, posed, progress=False)          # noqa: E731
        t_weights, t_positions = best_times_interleaved([weights, positions], repeats=repeats)
        moved_weights, moved_positions = weights(), positions()
        row = {"case": name, "cage_vertices": len(cage.vertices), "points": len(points),
               "weights_seconds": t_weights, "positions_seconds": t_positions, "speedup": t_weights / t_positions,
               "weights_error": float(np.abs(moved_weights[:CHECKED] - reference).max() / cage.scale),
               "positions_error": float(np.abs(moved_positions[:CHECKED] - reference).max() / cage.scale)}
        rows.append(row)
        print(f"| {name} | {len(cage.vertices)} | {len(points):,} | {t_weights:.3f} | {t_positions:.3f} | "
              f"**{row['speedup']:.2f}** | {row['weights_error']:.1e} | {row['positions_error']:.1e} |", flush=True)
    return rows


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=lambda text: [int(float(v)) for v in text.split(",")],
                        default=[200_000, 1_000_000])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    engine = resolve_device(None)
    print(f"device: {engine.device.name.strip()}; load average {os.getloadavg()}")
    print("| cage | V | points | weights then product (s) | positions kernel (s) | speed-up | "
          "weights error / size | positions error / size |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    rows = run(args.points, args.repeats)
    result = {"benchmark": "bench_positions", "date": datetime.datetime.now(datetime.timezone.utc).isoformat(),
              "command": " ".join(sys.argv), "machine": machine_info(), "device": engine.device.name.strip(),
              "versions": versions(engine, with_vtk=False), "rows": rows}
    path = args.json or os.path.join(HERE, "results", f"bench_positions-{datetime.date.today()}.json")
    write_json(result, path)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
