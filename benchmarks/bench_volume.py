"""Benchmark: deform ``smoke.vdb`` (1.05 M active voxels) through a 162-vertex cage, by inverse mapping.

For MVC, MVC with ``preserve_mass`` (``mvc+mass``: exact J at every voxel) and Green coordinates
(when ``"green"`` is in METHODS), best of ``--repeats``: total time and per stage (active
region, inverse map, sampling, level-set rebuild where it applies, write) and peak memory (VmHWM
restarted before each run). Reference, in the same run: one MVC bind (float32) of as many points
as the grid has active voxels, and of as many as the deformation evaluated. Target: the whole
deformation within 5x the first.

    .venv/bin/python benchmarks/bench_volume.py [--json PATH] [--methods mvc,green]

Writes ``benchmarks/results/bench_volume-<date>.json`` and prints a Markdown table.
"""
import argparse
import datetime
import json
import os
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_mvc import machine_info, peak_rss_bytes, reset_peak_rss, versions  # noqa: E402

import spacedeform as sd  # noqa: E402
from spacedeform.coordinates import METHODS  # noqa: E402
from spacedeform.datasets import volume_cage  # noqa: E402
from spacedeform.backend.engine import resolve_device  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
SMOKE = "vdb/smoke.vdb"


def smoke_path():
    for root in (os.environ.get("SPACEDEFORM_SHARED_DATA", ""), os.path.join(HERE, "..", "..", "shared", "data"),
                 "/work/shared/data"):
        if root and os.path.isfile(os.path.join(root, SMOKE)):
            return os.path.join(root, SMOKE)
    sys.exit(f"{SMOKE} not found (set SPACEDEFORM_SHARED_DATA)")


def posed_cage(vertices):
    """A bend-and-twist pose about the cage's centre: a turn about z growing with height (up to
    0.3 rad), a 10 % stretch along z, and a sideways bend."""
    centre = vertices.mean(axis=0)
    d = vertices - centre
    h = d[:, 2] / np.abs(d[:, 2]).max()
    angle = 0.3 * h
    x = np.cos(angle) * d[:, 0] - np.sin(angle) * d[:, 1]
    y = np.sin(angle) * d[:, 0] + np.cos(angle) * d[:, 1]
    z = 1.1 * d[:, 2]
    x = x + 0.08 * np.abs(d[:, 2]).max() * h ** 2
    return centre + np.stack([x, y, z], axis=1)


def bind_seconds(points, cage, repeats=2):
    best = np.inf
    for _ in range(repeats):
        start = time.perf_counter()
        sd.mean_value_coordinates(points, cage, progress=False)
        best = min(best, time.perf_counter() - start)
    return best


def gradient_chunks_seconds(points, cage, repeats=2):
    """MVC with gradients of the points, chunk by chunk (mean_value_weight_chunks, as the volume
    deformation uses them: weights and gradients applied to a posed cage, never all held)."""
    from spacedeform.coordinates.mvc import mean_value_weight_chunks

    offsets = (cage.vertices - cage.centre).astype(np.float32)
    best = np.inf
    for _ in range(repeats):
        start = time.perf_counter()
        for chunk in mean_value_weight_chunks(points, cage, progress=False, gradients=True):
            chunk.weights @ offsets
            for gradient in chunk.gradients:
                gradient @ offsets
        best = min(best, time.perf_counter() - start)
    return best


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", default=None)
    default = [m for m in ("mvc", "mvc+mass", "green") if m.split("+")[0] in METHODS]
    parser.add_argument("--methods", default=",".join(default),
                        help="methods; '+mass' runs with preserve_mass (exact J at every voxel)")
    parser.add_argument("--repeats", type=int, default=2, help="runs per method, interleaved with the "
                        "reference bind; best of each")
    args = parser.parse_args()
    engine = resolve_device(None)
    volume = sd.read(smoke_path())
    grid = volume["density"]
    vertices, triangles = volume_cage(grid, 2)
    cage = sd.Cage(vertices, triangles)
    posed = posed_cage(vertices)
    active = grid.activeVoxelCount()
    rng = np.random.default_rng(0)
    lo, hi = (np.array(grid.transform.indexToWorld(tuple(float(c) for c in corner)))
              for corner in grid.evalActiveVoxelBoundingBox())
    sd.mean_value_coordinates(rng.uniform(lo, hi, (64, 3)), cage, progress=False)  # build the program
    sd.mean_value_coordinates(rng.uniform(lo, hi, (64, 3)), cage, progress=False, gradients=True)
    reference = bind_seconds(rng.uniform(lo, hi, (active, 3)), cage)
    gradient_bind = gradient_chunks_seconds(rng.uniform(lo, hi, (active, 3)), cage)
    result = {"date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
              "machine": machine_info(), "device": engine.device.name.strip(),
              "versions": versions(engine, False), "input": {"file": SMOKE, "active_voxels": active,
                                                             "leaf_count": grid.leafCount()},
              "cage": {"vertices": len(vertices), "triangles": len(triangles)},
              "reference_bind_seconds": reference, "gradient_chunks_seconds": gradient_bind, "runs": []}
    import pyopenvdb
    result["versions"]["openvdb"] = ".".join(map(str, pyopenvdb.LIBRARY_VERSION))
    with tempfile.TemporaryDirectory() as folder:
        for method in args.methods.split(","):
            name, _, flag = method.partition("+")
            best = None
            for _ in range(args.repeats):
                reference = min(reference, bind_seconds(rng.uniform(lo, hi, (active, 3)), cage, repeats=1))
                reset_peak_rss()
                start = time.perf_counter()
                out = sd.deform(volume, cage, posed, method=name, progress=False, preserve_mass=flag == "mass")
                deform_seconds = time.perf_counter() - start
                t0 = time.perf_counter()
                sd.write(os.path.join(folder, f"smoke_{name}.vdb"), out)
                write_seconds = time.perf_counter() - t0
                peak = peak_rss_bytes()
                if best is None or deform_seconds + write_seconds < best[0] + best[1]:
                    best = (deform_seconds, write_seconds, peak, out.report[0])
            deform_seconds, write_seconds, peak, report = best
            stages = dict(report.timings, write=write_seconds)
            total = deform_seconds + write_seconds
            same_count = bind_seconds(rng.uniform(lo, hi, (report.evaluated, 3)), cage, repeats=1)
            run = {"method": method, "total_seconds": total, "deform_seconds": deform_seconds, "stages": stages,
                   "peak_rss_bytes": peak, "report": report.as_dict(),
                   "ratio_to_bind_of_active_count": total / reference,
                   "bind_of_evaluated_count_seconds": same_count,
                   "ratio_to_bind_of_evaluated_count": total / same_count}
            result["runs"].append(run)
            print(str(report), file=sys.stderr)
    result["reference_bind_seconds"] = reference
    for run in result["runs"]:
        run["ratio_to_bind_of_active_count"] = run["total_seconds"] / reference
    path = args.json or os.path.join(HERE, "results", f"bench_volume-{datetime.date.today()}.json")
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w") as handle:
        json.dump(result, handle, indent=2, default=str)
    print(f"reference: MVC bind of {active:,} points (float32, 162-vertex cage): {reference:.2f} s (best of "
          f"{2 + args.repeats * len(result['runs'])}); with gradients, chunked: {gradient_bind:.2f} s "
          f"({gradient_bind / reference:.1f}x)\n")
    print("| method | active region | inverse map | sampling | level-set rebuild | write | total | "
          "÷ bind (active count) | evaluated voxels | ÷ bind (evaluated count) | converged | peak RSS |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for run in result["runs"]:
        s = run["stages"]
        r = run["report"]
        print(f"| {run['method']} | {s['active region']:.2f} | {s['inverse map']:.2f} | {s['sampling']:.2f} | "
              f"{s.get('level-set rebuild', float('nan')):.2f} | {s['write']:.2f} | {run['total_seconds']:.2f} | "
              f"{run['ratio_to_bind_of_active_count']:.1f}× | {r['evaluated']:,} | "
              f"{run['ratio_to_bind_of_evaluated_count']:.1f}× | {r['converged']:,} | "
              f"{run['peak_rss_bytes'] / 2 ** 30:.2f} GiB |")
    print(f"\nJSON: {path}")


if __name__ == "__main__":
    main()
