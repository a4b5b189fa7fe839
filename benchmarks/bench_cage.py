"""Automatic cages: sd.make_cage beside gpytoolbox's lazy_cage on the shared scans, LiDAR tile, point
cloud and volumes, at about 100 and 300 cage vertices.

    python benchmarks/bench_cage.py [--quick] [--json PATH]

Inputs (skipped without ../shared/data): the bunny and armadillo scans, the LiDAR tile
autzen_trim.laz, the bunny point cloud bunny.pcd, and the smoke.vdb and sphere.vdb volumes;
``--quick``: the bunny scan only. Every figure of the cages is measured here, independently of
make_cage's own check and notes. The enclosure and margin use libigl's winding numbers and
point-to-mesh distances over every input point, and self-intersecting triangle pairs are counted by
libigl's exact predicates. The volume ratio is the cage's volume over the shape's: the scan's
enclosed volume, the grid's active voxels or the inside of the level set's zero isosurface, or for
the point sets the fine alpha wrap that make_cage measures against (as its notes say). Only the
columns "wrap" (the alpha wrap's volume ratio before make_cage pulled it in) and "pull s" (the
seconds that took) are read from make_cage's notes. lazy_cage
(``grid_size=50``, ``num_faces`` = 2 V - 4) runs on the meshes only, since it needs faces. A table is
printed and JSON written to benchmarks/results/.
"""
import argparse
import datetime
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_mvc import machine_info, versions, write_json  # noqa: E402

import spacedeform as sd  # noqa: E402
from spacedeform.backend.engine import resolve_device  # noqa: E402
from spacedeform.datasets import shared_file  # noqa: E402
from spacedeform.mesh import make_cage as make_cage_module  # noqa: E402
from spacedeform.mesh.validation import signed_volume  # noqa: E402

INPUTS = (("bunny scan", "scans/bunny_watertight.obj"), ("armadillo scan", "scans/armadillo.obj"),
          ("LiDAR tile", "pointclouds/autzen_trim.laz"), ("bunny cloud", "pointclouds/bunny.pcd"),
          ("smoke volume", "vdb/smoke.vdb"), ("sphere level set", "vdb/sphere.vdb"))
SIZES = (100, 300)
TARGET_SECONDS = 10.0
TARGET_TIGHTER = 0.75


def inputs(quick):
    for name, relative in INPUTS[:1] if quick else INPUTS:
        try:
            path = shared_file(relative)
        except (KeyError, FileNotFoundError):
            print(f"{name}: skipped ({relative} not found)")
            continue
        geometry = sd.read(path, kind="mesh") if relative.endswith(".obj") else sd.read(path)
        yield name, relative, geometry


def measure(vertices, triangles, points, margin, shape_volume):
    """libigl's figures for a cage: inside fraction, fraction at least ``margin`` inside, smallest
    and largest distance, self-intersecting pairs, volume ratio."""
    import igl
    import igl.predicates
    vertices = np.ascontiguousarray(vertices, dtype=np.float64)
    triangles = np.ascontiguousarray(triangles, dtype=np.int64)
    winding = igl.winding_number(vertices, triangles, points)
    distance = np.sqrt(igl.point_mesh_squared_distance(points, vertices, triangles)[0])
    _, pairs, _ = igl.predicates.find_self_intersections(vertices, triangles)
    return {"cage_vertices": len(vertices), "inside": float(np.mean(winding > 0.5)),
            "inside_by_margin": float(np.mean((winding > 0.5) & (distance >= margin))),
            "smallest_distance": float(distance.min()), "largest_distance": float(distance.max()),
            "self_intersecting_pairs": len(pairs),
            "volume_ratio": abs(signed_volume(vertices, triangles, vertices.mean(axis=0))) / shape_volume}


def shape_volume_of(cage):
    """The shape's volume that make_cage measured its ratio against, from its notes."""
    line = next(note for note in cage.notes if "volume ratio" in note)
    return float(line.rsplit("volume ", 1)[1].rstrip(")")), line.split("(shape: ", 1)[1].split(",")[0]


def pulled_in_of(cage):
    """``(wrap's volume ratio, seconds)`` of the pulling in, from make_cage's notes (None, None when
    the wrap was kept)."""
    line = next((note for note in cage.notes if note.startswith("pulled in")), None)
    if line is None:
        return None, None
    return float(line.split("volume from ", 1)[1].split()[0]), float(line.split(", in ", 1)[1].split()[0])


def run_ours(geometry, points, size):
    start = time.perf_counter()
    cage = sd.make_cage(geometry, vertices=size)
    seconds = time.perf_counter() - start
    shape_volume, shape = shape_volume_of(cage)
    margin = make_cage_module.DEFAULT_MARGIN * float(np.linalg.norm(np.ptp(points, axis=0)))
    wrap_ratio, pull_in_seconds = pulled_in_of(cage)
    row = {"seconds": seconds, "margin": margin, "shape": shape, "shape_volume": shape_volume,
           "repairs": sum(note.startswith("repair") for note in cage.notes), "wrap_volume_ratio": wrap_ratio,
           "pull_in_seconds": pull_in_seconds, "notes": list(cage.notes)}
    row.update(measure(cage.vertices, cage.triangles, points, margin, shape_volume))
    return row


def run_lazy_cage(mesh, size, margin, shape_volume):
    try:
        from gpytoolbox.copyleft import lazy_cage
    except ImportError:
        return None
    start = time.perf_counter()
    vertices, triangles = lazy_cage(mesh.vertices, mesh.triangles, grid_size=50, num_faces=2 * size - 4)
    seconds = time.perf_counter() - start
    row = {"seconds": seconds}
    row.update(measure(vertices, triangles, mesh.vertices, margin, shape_volume))
    return row


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="the bunny scan only")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    engine = resolve_device(None)
    rows = []
    print(f"{'input':17} {'points':>9} {'asked':>5} {'V':>5} {'s':>6} {'inside':>7} {'margin':>7} {'self-x':>6} "
          f"{'ratio':>6} {'wrap':>5} {'pull s':>6} {'repairs':>7} | {'lazy V':>6} {'lazy s':>6} {'inside':>7} {'self-x':>6} {'ratio':>6} "
          f"{'ours ÷ lazy':>11}")
    for name, relative, geometry in inputs(args.quick):
        points = np.ascontiguousarray(make_cage_module._input_of(geometry)[0])
        for size in SIZES:
            ours = run_ours(geometry, points, size)
            theirs = (run_lazy_cage(geometry, size, ours["margin"], ours["shape_volume"])
                      if isinstance(geometry, sd.TriangleMesh) else None)
            row = {"input": name, "file": relative, "points": len(points), "asked_vertices": size, "ours": ours,
                   "lazy_cage": theirs,
                   "ratio_over_lazy_cage": theirs and ours["volume_ratio"] / theirs["volume_ratio"]}
            row["meets_target"] = bool(ours["inside"] == 1.0 and ours["self_intersecting_pairs"] == 0
                                       and ours["seconds"] < TARGET_SECONDS
                                       and (theirs is None or row["ratio_over_lazy_cage"] <= TARGET_TIGHTER))
            rows.append(row)
            lazy = (f"{theirs['cage_vertices']:6} {theirs['seconds']:6.2f} {theirs['inside']:7.2%} "
                    f"{theirs['self_intersecting_pairs']:6} {theirs['volume_ratio']:6.2f} "
                    f"{row['ratio_over_lazy_cage']:11.2f}") if theirs else f"{'–':>6} {'':6} {'':7} {'':6} {'':6} {'':11}"
            print(f"{name:17} {len(points):9,} {size:5} {ours['cage_vertices']:5} {ours['seconds']:6.2f} "
                  f"{ours['inside']:7.2%} {ours['inside_by_margin']:7.2%} {ours['self_intersecting_pairs']:6} "
                  f"{ours['volume_ratio']:6.2f} {ours['wrap_volume_ratio'] or float('nan'):5.2f} "
                  f"{ours['pull_in_seconds'] or float('nan'):6.2f} {ours['repairs']:7} | {lazy}", flush=True)
    result = {"benchmark": "bench_cage", "started": datetime.datetime.now().isoformat(timespec="seconds"),
              "machine": machine_info(), "device": engine.name, "versions": versions(engine, False, ("pymeshlab", "gpytoolbox", "libigl")),
              "default_margin_of_diagonal": make_cage_module.DEFAULT_MARGIN,
              "targets": {"seconds_per_input": TARGET_SECONDS, "ratio_over_lazy_cage_at_most": TARGET_TIGHTER},
              "rows": rows}
    path = args.json or os.path.join(os.path.dirname(os.path.abspath(__file__)), "results",
                                     f"bench_cage-{datetime.date.today().isoformat()}.json")
    write_json(result, path)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
