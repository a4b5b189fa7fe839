"""Positive mean value coordinates against MVC: bind time of 30,000 points inside the bunny cage.

    python benchmarks/bench_pmvc.py [--points N] [--resolutions 16 32 64] [--work-group] [--precision] [--json PATH]

The points are sampled uniformly inside ../shared/data/cages-tri-misc/bunny-cage-robust.obj
(500 triangles); PMVC (float32 kernel) at each resolution and MVC (float32 kernel) bind the same
points in the same run: PMVC best of --repeats (one at resolution 64 and above), MVC (tens of
milliseconds) five times before every PMVC bind, its best over the whole run in every ratio. ``--work-group`` also times the work-group kernel
variant (the GPU decomposition, one work-item per group on a CPU: the CPU default before the
per-work-item kernel) on the same points, interleaved with the default. ``--precision`` also
measures the linear-precision error |sum lambda_i c_i - p| (cage sizes) of PMVC (resolution 32,
float32 and float64), harmonic coordinates (the default 64 cells along the longest side) and
MVC on the same 2,000 interior points of each concave cage (bunny, horse, hand; about 25 s).
Prints tables and writes every figure as JSON to benchmarks/results/bench_pmvc-<date>.json.
"""
import argparse
import datetime
import json
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "tests"))
sys.path.insert(0, HERE)

import spacedeform as sd  # noqa: E402
from bench_mvc import machine_info, versions  # noqa: E402
from spacedeform.backend.engine import resolve_device  # noqa: E402
from spacedeform.mesh.queries import inside_cage  # noqa: E402

BUNNY = "cages-tri-misc/bunny-cage-robust.obj"
CONCAVE_CAGES = {"bunny": BUNNY, "horse": "cages-mvc-horse/Horse_2_Cage.obj",
                 "hand": "cages-tri-misc/hand_bones_bounding-proxy.obj"}
PRECISION_POINTS = 2000


def shared_path(relative):
    from conftest import shared_data_dir

    root = shared_data_dir()
    if root is None or not (root / relative).is_file():
        sys.exit(f"shared data {relative} not available")
    return root / relative


def sample_inside(cage, n, seed=0):
    rng = np.random.default_rng(seed)
    lo, hi = cage.vertices.min(axis=0), cage.vertices.max(axis=0)
    found = []
    while sum(len(f) for f in found) < n:
        candidates = rng.uniform(lo, hi, size=(4 * n, 3))
        found.append(candidates[inside_cage(candidates, cage)])
    return np.vstack(found)[:n]


MVC_REPEATS = 5


def best(function, repeats):
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        result = function()
        times.append(time.perf_counter() - start)
    return min(times), times, result


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=30000)
    parser.add_argument("--resolutions", type=int, nargs="+", default=[16, 32, 64])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--work-group", action="store_true",
                        help="also time the work-group kernel variant (kernel only, interleaved)")
    parser.add_argument("--precision", action="store_true",
                        help="also the linear-precision errors of PMVC, harmonic and MVC on the concave cages")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()

    engine = resolve_device(None)
    cage = sd.Cage.load(shared_path(BUNNY), orient=True)
    points = sample_inside(cage, args.points)
    n, F = len(points), len(cage.triangles)
    sd.mean_value_coordinates(points[:64], cage, progress=False)  # build the programs
    mvc_bind = lambda: sd.mean_value_coordinates(points, cage, progress=False)  # noqa: E731
    # MVC is short (tens of ms): timed MVC_REPEATS times before each PMVC bind, so that its best
    # time comes from the same conditions as every PMVC figure; ratios use the best of all.
    _, mvc_times, mvc = best(mvc_bind, MVC_REPEATS)
    rows = []
    for res in args.resolutions:
        sd.positive_mean_value_coordinates(points[:8], cage, resolution=res, progress=False)  # build
        times = []
        for _ in range(min(args.repeats, 1 if res >= 64 else args.repeats)):
            mvc_times += best(mvc_bind, MVC_REPEATS)[1]
            _, pmvc_time, pmvc = best(lambda: sd.positive_mean_value_coordinates(
                points, cage, resolution=res, progress=False), 1)
            times += pmvc_time
        seconds = min(times)
        weights = np.asarray(pmvc.weights, dtype=np.float64)
        variants = {}
        if args.work_group:
            from spacedeform.mesh.queries import normalized_cage_frame
            from spacedeform.coordinates.pmvc import PositiveMeanValueKernel

            local_points, local_vertices = normalized_cage_frame(cage, points)
            kernels = {v: PositiveMeanValueKernel(engine, local_vertices, cage.triangles, "float32", res,
                                                   "midpoint", variant=v) for v in ("items", "work-group")}
            for kernel in kernels.values():
                kernel.evaluate(local_points[:8])
            repeats = min(args.repeats, 1 if res >= 64 else args.repeats)
            for _ in range(repeats):  # interleaved
                for name, kernel in kernels.items():
                    start = time.perf_counter()
                    kernel.evaluate(local_points)
                    variants[name] = min(variants.get(name, np.inf), time.perf_counter() - start)
        linear = np.linalg.norm(weights @ cage.vertices - points, axis=1) / cage.scale
        pixels = 6 * res * res * n
        rows.append({
            "resolution": res, "seconds": seconds, "all_seconds": times,
            "points_per_second": n / seconds, "pixels_per_second": pixels / seconds,
            "triangles_rasterized_per_second": n * F / seconds,
            "min_weight": float(weights.min()), "max_row_sum_error": float(np.abs(weights.sum(axis=1) - 1).max()),
            "linear_precision_error_cage_sizes": {"median": float(np.median(linear)), "max": float(linear.max())},
            "max_abs_difference_to_mvc": float(np.abs(weights - mvc.weights).max()),
            "kernel_seconds_by_variant": variants,
        })
    mvc_time = min(mvc_times)
    for row in rows:
        row["ratio_to_mvc"] = row["seconds"] / mvc_time
    mvc_weights = np.asarray(mvc.weights, dtype=np.float64)
    result = {
        "benchmark": "bench_pmvc", "date": datetime.date.today().isoformat(),
        "machine": machine_info(), "device": engine.name, "versions": versions(engine, False),
        "cage": {"file": BUNNY, "vertices": len(cage.vertices), "triangles": F},
        "points": n, "mvc": {"seconds": mvc_time, "all_seconds": mvc_times,
                             "triangle_points_per_second": n * F / mvc_time,
                             "points_with_negative_weights": int((mvc_weights.min(axis=1) < 0).sum()),
                             "min_weight": float(mvc_weights.min())},
        "pmvc": rows,
    }
    print(f"{n} points inside the bunny cage ({F} triangles), device {engine.name}")
    print(f"MVC float32: {mvc_time:.3f} s ({n * F / mvc_time:.3g} tri*pt/s); "
          f"{result['mvc']['points_with_negative_weights']} points with negative weights (min {mvc_weights.min():.3f})")
    print("| resolution | PMVC bind (s) | / MVC | points/s | pixels/s | triangles rasterized/s | min weight | max |PMVC-MVC| |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['resolution']} | {r['seconds']:.2f} | {r['ratio_to_mvc']:.1f}x | {r['points_per_second']:.3g} | "
              f"{r['pixels_per_second']:.3g} | {r['triangles_rasterized_per_second']:.3g} | {r['min_weight']:.1g} | "
              f"{r['max_abs_difference_to_mvc']:.3f} |")
    for r in rows:
        if r["kernel_seconds_by_variant"]:
            print(f"res {r['resolution']} kernel only: " + ", ".join(
                f"{name} {seconds:.2f} s" for name, seconds in r["kernel_seconds_by_variant"].items()))
    if args.precision:
        result["linear_precision"] = linear_precision()
    path = args.json or os.path.join(HERE, "results", f"bench_pmvc-{result['date']}.json")
    os.makedirs(os.path.dirname(path), exist_ok=True)
    temporary = path + ".tmp"
    with open(temporary, "w") as handle:
        json.dump(result, handle, indent=2)
    os.replace(temporary, path)
    print(f"wrote {path}")


def linear_precision():
    """|sum lambda_i c_i - p| / cage size of each method on the same interior points of each
    concave cage (median and max), with the bind times; printed as a table."""
    binds = {
        "pmvc float32 (res 32)": lambda p, c: sd.positive_mean_value_coordinates(p, c, progress=False),
        "pmvc float64 (res 32)": lambda p, c: sd.positive_mean_value_coordinates(p, c, dtype="float64",
                                                                                progress=False),
        "harmonic (64 cells)": lambda p, c: sd.harmonic_coordinates(p, c, progress=False),
        "mvc float32": lambda p, c: sd.mean_value_coordinates(p, c, progress=False),
    }
    table = []
    print(f"linear precision |sum lambda_i c_i - p| (cage sizes), {PRECISION_POINTS} interior points per cage")
    print("| cage | vertices | method | median | max | min weight | bind (s) |")
    print("|---|---|---|---|---|---|---|")
    for name, relative in CONCAVE_CAGES.items():
        cage = sd.Cage.load(shared_path(relative), orient=True)
        points = sample_inside(cage, PRECISION_POINTS, seed=3)
        for method, bind in binds.items():
            start = time.perf_counter()
            coordinates = bind(points, cage)
            seconds = time.perf_counter() - start
            weights = coordinates.weights
            weights = (weights.toarray() if hasattr(weights, "toarray") else np.asarray(weights)).astype(np.float64)
            error = np.linalg.norm(weights @ cage.vertices - points, axis=1) / cage.scale
            row = {"cage": name, "vertices": len(cage.vertices), "method": method,
                   "median": float(np.median(error)), "max": float(error.max()),
                   "min_weight": float(weights.min()), "seconds": seconds}
            table.append(row)
            print(f"| {name} | {row['vertices']} | {method} | {row['median']:.1e} | {row['max']:.1e} | "
                  f"{row['min_weight']:.2g} | {seconds:.2f} |")
    return table


if __name__ == "__main__":
    main()
