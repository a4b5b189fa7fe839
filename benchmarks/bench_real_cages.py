"""Coordinates on the shared real cages, beside the icosphere case of the same run (issue 15).

    python benchmarks/bench_real_cages.py [--quick] [--json PATH]

For each shared scan with its cage (bunny, horse, hand, bar), points are sampled on the scan's
surface and near it (offsets along the normals of 1 % of the cage's size, seeded), and those inside
the cage kept. Figures, each a best of repeats, in one process:

- MVC float32 bind rate (triangle·points per second) of 200,000 points, and its ratio to the
  icosphere case (200,000 points in the unit ball inside a 162-vertex icosphere cage of radius 1.3)
  and a 30,000-point bind's rate over the 200,000-point one, the three called in turn, best of 5
  rounds;
- the fraction of points the float32 kernel re-evaluated in float64, and why, as far as the host
  can tell: near the cage (within the kernel's NEAR_TOLERANCE of it, 1e-3 cage sizes), far away
  (beyond FAR_TOLERANCE, 50 sizes), or the kernel's rounding estimate (the others);
- Green float32 with 2 % of the points just outside the cage (pushed out of it along the scan's
  normals), over MVC on the same points (the two called in turn, best of 5 rounds);
- positive MVC at resolution 32 over MVC (200,000 points; ``--quick``: 30,000).

Prints a table and writes every figure, the machine and the versions to a JSON file.
"""
import argparse
import datetime
import os
import sys
import warnings

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_arap import best_of  # noqa: E402
from bench_mvc import best_times_interleaved, machine_info, versions, write_json  # noqa: E402

import spacedeform as sd  # noqa: E402
from spacedeform.backend.engine import resolve_device  # noqa: E402
from spacedeform.datasets import icosphere, shared_file, uniform_ball  # noqa: E402
from spacedeform.mesh.queries import candidate_triangles, inside_cage, pair_distances  # noqa: E402
from spacedeform.tolerances import KERNEL_TOLERANCES  # noqa: E402

CASES = {"bunny": ("cages-tri-misc/bunny.obj", "cages-tri-misc/bunny-cage-robust.obj"),
         "horse": ("cages-mvc-horse/Horse_2.obj", "cages-mvc-horse/Horse_2_Cage.obj"),
         "hand": ("cages-tri-misc/hand_bones.obj", "cages-tri-misc/hand_bones_bounding-proxy.obj"),
         "bar": ("cages-gc-bar/bar_model_3d.obj", "cages-gc-bar/bar_cage_3d.obj")}
NEAR = 0.01          # offsets along the normals, in cage sizes
OUTSIDE = 0.02       # Green's case: this fraction of the points just outside the cage


def surface_samples(mesh, count, rng):
    """``count`` points uniformly on the mesh's surface and their face normals."""
    corners = mesh.vertices[mesh.triangles]
    cross = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    area = np.linalg.norm(cross, axis=1)
    face = rng.choice(len(area), count, p=area / area.sum())
    u, v = rng.random(count), rng.random(count)
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    c = corners[face]
    points = c[:, 0] + u[:, None] * (c[:, 1] - c[:, 0]) + v[:, None] * (c[:, 2] - c[:, 0])
    return points, cross[face] / np.maximum(area[face], 1e-300)[:, None]


def case_points(mesh, cage, count, rng):
    """``count`` points inside the cage, on the scan and near it; and ``count * OUTSIDE`` just outside."""
    inside, outside = [], []
    while sum(map(len, inside)) < count or sum(map(len, outside)) < count * OUTSIDE:
        points, normals = surface_samples(mesh, count, rng)
        points = points + normals * (NEAR * cage.scale * rng.normal(size=(count, 1)))
        is_inside = inside_cage(points, cage)
        inside.append(points[is_inside])
        pushed = points + normals * (NEAR * cage.scale)
        outside.append(pushed[~inside_cage(pushed, cage)])
    return np.concatenate(inside)[:count], np.concatenate(outside)[:int(count * OUTSIDE)]


def reevaluation_reasons(points, cage):
    """How many points are near the cage (within NEAR_TOLERANCE cage sizes) and far from it."""
    tolerances = KERNEL_TOLERANCES["float32"]
    corners = cage.vertices[cage.triangles]
    pairs = candidate_triangles(points, corners)
    distance, _ = pair_distances(points, corners, pairs)
    nearest = np.full(len(points), np.inf)
    np.minimum.at(nearest, pairs[0], distance)
    near = int(np.sum(nearest < tolerances["NEAR_TOLERANCE"] * cage.scale))
    far = int(np.sum(np.linalg.norm(points - cage.centre, axis=1) > tolerances["FAR_TOLERANCE"] * cage.scale))
    return near, far


def mvc_rate(points, cage, repeats):
    seconds, coordinates = best_of(repeats, lambda: sd.mean_value_coordinates(points, cage, progress=False))
    return seconds, len(points) * len(cage.triangles) / seconds, coordinates.parameters["reevaluated"]


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="30,000 points, 2 repeats")
    parser.add_argument("--json", default=None, help="output (default benchmarks/results/bench_real_cages-<date>.json)")
    args = parser.parse_args()
    count, repeats = (30_000, 2) if args.quick else (200_000, 3)
    engine = resolve_device(None)
    warnings.simplefilter("ignore", sd.mesh.cage.CageWarning)      # the bunny cage intersects itself
    ico = sd.Cage(*icosphere(2, 1.3))
    ball = uniform_ball(count, seed=1)
    sd.mean_value_coordinates(ball[:1000], ico, progress=False)
    ico_seconds, ico_rate, ico_flagged = mvc_rate(ball, ico, repeats)
    print(f"device {engine.name}; icosphere 162: {ico_rate:.3g} tri·pts/s ({ico_flagged / count:.2%} in float64)")
    header = (f"{'case':7} {'F':>5} {'mvc s':>7} {'rate':>9} {'÷ ico':>6} {'30k ÷':>6} {'float64':>8} "
              f"{'near':>7} {'far':>5} {'round':>7} {'green÷':>7} {'pmvc÷':>6}")
    print(header)
    rows = []
    rng = np.random.default_rng(7)
    for name, (scan_path, cage_path) in CASES.items():
        try:
            mesh = sd.read(shared_file(scan_path), kind="mesh")
            cage = sd.Cage.load(shared_file(cage_path))
        except (KeyError, FileNotFoundError) as error:
            print(f"{name}: skipped ({error})")
            continue
        inside, outside = case_points(mesh, cage, count, rng)
        small = inside[:30_000] if count > 30_000 else inside[:5_000]
        flagged = sd.mean_value_coordinates(inside, cage, progress=False).parameters["reevaluated"]
        # the case, the icosphere and the small bind called in turn: their ratios compare one machine state
        seconds, case_ico_seconds, small_seconds = best_times_interleaved(
            [lambda p=p, c=c: sd.mean_value_coordinates(p, c, progress=False)
             for p, c in ((inside, cage), (ball, ico), (small, cage))], max(repeats, 5))
        rate = len(inside) * len(cage.triangles) / seconds
        case_ico_rate = len(ball) * len(ico.triangles) / case_ico_seconds
        small_rate = len(small) * len(cage.triangles) / small_seconds
        near, far = reevaluation_reasons(inside, cage)
        mixed = np.concatenate([inside[len(outside):], outside])
        mvc_mixed, green_mixed = best_times_interleaved(
            [lambda: sd.mean_value_coordinates(mixed, cage, progress=False),
             lambda: sd.green_coordinates(mixed, cage, progress=False)], max(repeats, 5))
        pmvc_points = inside[:30_000] if args.quick else inside
        pmvc_seconds, _ = best_of(1, lambda: sd.positive_mean_value_coordinates(pmvc_points, cage, resolution=32,
                                                                                progress=False))
        mvc_pmvc_points, _ = best_of(repeats, lambda: sd.mean_value_coordinates(pmvc_points, cage, progress=False))
        row = {"case": name, "points": len(inside), "triangles": len(cage.triangles), "mvc_s": seconds,
               "mvc_rate": rate, "icosphere_rate": case_ico_rate, "rate_over_icosphere": rate / case_ico_rate,
               "small_points": len(small),
               "small_over_large_rate": small_rate / rate, "reevaluated_fraction": flagged / len(inside),
               "near_fraction": near / len(inside), "far_fraction": far / len(inside),
               "rounding_fraction": max(flagged - near - far, 0) / len(inside),
               "outside_fraction": len(outside) / len(mixed), "green_outside_s": green_mixed,
               "mvc_same_points_s": mvc_mixed, "green_over_mvc": green_mixed / mvc_mixed,
               "pmvc_points": len(pmvc_points), "pmvc_s": pmvc_seconds, "pmvc_over_mvc": pmvc_seconds / mvc_pmvc_points}
        rows.append(row)
        print(f"{name:7} {row['triangles']:5} {seconds:7.3f} {rate:9.3g} {row['rate_over_icosphere']:6.2f} "
              f"{row['small_over_large_rate']:6.2f} {row['reevaluated_fraction']:8.2%} {row['near_fraction']:7.2%} "
              f"{row['far_fraction']:5.1%} {row['rounding_fraction']:7.2%} {row['green_over_mvc']:7.2f} "
              f"{row['pmvc_over_mvc']:6.2f}", flush=True)
    result = {"benchmark": "bench_real_cages", "started": datetime.datetime.now().isoformat(timespec="seconds"),
              "machine": machine_info(), "device": engine.name, "versions": versions(engine, False),
              "points": count, "repeats": repeats,
              "icosphere": {"points": count, "triangles": len(ico.triangles), "mvc_s": ico_seconds,
                            "mvc_rate": ico_rate, "reevaluated_fraction": ico_flagged / count},
              "cases": rows}
    path = args.json or os.path.join(os.path.dirname(os.path.abspath(__file__)), "results",
                                     f"bench_real_cages-{datetime.date.today().isoformat()}.json")
    write_json(result, path)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
