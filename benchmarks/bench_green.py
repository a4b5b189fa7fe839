"""Green coordinates bind beside MVC, with and without gradients, on the MVC benchmark's cases.

100,000 points in the unit ball, icosphere cages of radius 1.3 with 42, 162 and 642 vertices,
float32 on the default OpenCL device. All binds of one cage are timed in turn (best of the
repeats, more for the small cages), so that they share the machine's conditions. Targets
(issue 3): Green float32 at least 0.8x MVC's triangle-point throughput; with gradients, at most
3x the cost of the bind without.

Memory. This VM hands freed memory back to its host (virtio-balloon free page reporting), and
the first touch of such memory costs about 3 s per GiB against 0.18 s for memory the guest
still holds. So, unless ``--fresh``, each timed bind is preceded by touching and freeing 1.25x
its output's size: its storage then comes from pages the guest holds, and the time includes
what any Linux machine pays for fresh pages (faults, zeroing), not the host's reporting.

    python benchmarks/bench_green.py [--quick] [--fresh] [--json PATH]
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
from spacedeform.datasets import icosphere, uniform_ball  # noqa: E402
from spacedeform.backend.engine import resolve_device  # noqa: E402

SUBDIVISIONS = (1, 2, 3)
TARGETS = {"green_over_mvc": 0.8, "green_gradients_over_green": 3.0}


def best_times_primed(binds, repeats, fresh, min_seconds=2.0, max_repeats=20):
    """Best wall time of each ``(bind, output bytes)``, and the rounds run: all in turn, ``repeats``
    rounds and more (up to ``max_repeats``) until they took ``min_seconds`` (a bind of 25 ms is as
    exposed to this shared machine's noise as one of a second: best of 3 is not enough for it).
    Unless ``fresh``, each run is preceded (untimed) by touching and freeing 1.25x its output's size."""
    best = [float("inf")] * len(binds)
    rounds, started = 0, time.perf_counter()
    while rounds < repeats or (rounds < max_repeats and time.perf_counter() - started < min_seconds):
        rounds += 1
        for index, (bind, output_bytes) in enumerate(binds):
            if not fresh:
                scratch = np.ones(int(1.25 * output_bytes) // 8 + 1)
                del scratch
            start = time.perf_counter()
            bind()
            best[index] = min(best[index], time.perf_counter() - start)
    return best, rounds


def bench_cage(subdivisions, points, repeats, fresh):
    cage = sd.Cage(*icosphere(subdivisions, 1.3))
    V, F, n = len(cage.vertices), len(cage.triangles), len(points)
    binds = {  # name: (bind, bytes of its float32 output)
        "mvc": (lambda: sd.mean_value_coordinates(points, cage, progress=False), 4 * V * n),
        "mvc_gradients": (lambda: sd.mean_value_coordinates(points, cage, gradients=True, progress=False),
                          16 * V * n),
        "green": (lambda: sd.green_coordinates(points, cage, progress=False), 4 * (V + F) * n),
        "green_gradients": (lambda: sd.green_coordinates(points, cage, gradients=True, progress=False),
                            16 * (V + F) * n),
    }
    for function in (sd.mean_value_coordinates, sd.green_coordinates):  # build the programs first
        for gradients in (False, True):
            function(points[:64], cage, gradients=gradients, progress=False)
    best, rounds = best_times_primed(list(binds.values()), repeats, fresh)
    seconds = dict(zip(binds, best))
    evaluations = len(points) * len(cage.triangles)
    row = {"cage_vertices": len(cage.vertices), "cage_triangles": len(cage.triangles), "points": len(points),
           "rounds": rounds, "seconds": seconds,
           "triangle_points_per_s": {k: evaluations / v for k, v in seconds.items()}}
    row["green_over_mvc"] = seconds["mvc"] / seconds["green"]
    row["green_gradients_over_green"] = seconds["green_gradients"] / seconds["green"]
    row["mvc_gradients_over_mvc"] = seconds["mvc_gradients"] / seconds["mvc"]
    return row


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="10,000 points, 2 repeats")
    parser.add_argument("--fresh", action="store_true", help="no memory priming before the binds (docstring)")
    parser.add_argument("--json", default=None, help="output (default benchmarks/results/bench_green-<date>.json)")
    arguments = parser.parse_args()
    n, repeats = (10_000, 2) if arguments.quick else (100_000, 3)
    engine = resolve_device(None)
    points = uniform_ball(n, 1.0, seed=0)
    started = datetime.datetime.now().astimezone()
    result = {"benchmark": "bench_green", "command": " ".join(["python"] + sys.argv),
              "started": started.isoformat(timespec="seconds"), "machine": machine_info(),
              "device": engine.name, "versions": versions(engine, False), "points": n, "repeats": repeats,
              "memory": "fresh" if arguments.fresh else "primed",
              "rows": [bench_cage(k, points, repeats, arguments.fresh) for k in SUBDIVISIONS]}
    result["targets"] = {
        name: {"target": target, "worst": (min if name == "green_over_mvc" else max)(r[name] for r in result["rows"])}
        for name, target in TARGETS.items()}
    for name, entry in result["targets"].items():
        entry["met"] = entry["worst"] >= entry["target"] if name == "green_over_mvc" else entry["worst"] <= entry["target"]
    print(f"{'V':>5} {'MVC tri.pt/s':>13} {'Green':>10} {'Green/MVC':>10} {'Green grad/Green':>17} "
          f"{'MVC grad/MVC':>13}")
    for r in result["rows"]:
        rate = r["triangle_points_per_s"]
        print(f"{r['cage_vertices']:>5} {rate['mvc']:>13.3g} {rate['green']:>10.3g} {r['green_over_mvc']:>10.2f} "
              f"{r['green_gradients_over_green']:>17.2f} {r['mvc_gradients_over_mvc']:>13.2f}")
    for name, entry in result["targets"].items():
        print(f"target {name}: worst {entry['worst']:.2f} against {entry['target']} -> "
              f"{'met' if entry['met'] else 'NOT met'}")
    path = arguments.json or os.path.join(os.path.dirname(os.path.abspath(__file__)), "results",
                                          f"bench_green-{started.date().isoformat()}.json")
    write_json(result, path)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
