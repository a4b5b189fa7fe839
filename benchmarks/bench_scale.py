"""Point clouds at scale: streamed files and a local Dask cluster against the in-memory path, same run.

    python benchmarks/bench_scale.py [--points 50000000] [--growth 1e6,1e7] [--formats las,laz] [--repeats R]
                                     [--chunk-points N] [--no-memory] [--no-cluster] [--json PATH]

A generated LAS 1.2 file (point format 3: intensity, returns, classification, GPS time, RGB) of
``--points`` points uniform in the unit ball, and its LAZ twin, deformed by MVC through a
300-vertex cage (the convex hull of 300 Fibonacci-sphere points of radius 1.3) to a twisted pose.
Each run is a fresh interpreter, so that its peak RSS (VmHWM, interpreter and OpenCL context
included) is its own:

- ``memory``: ``sd.write(out, sd.deform(sd.read(input), ...))``;
- ``stream``: ``sd.deform_file(input, out, ...)`` in one process (PoCL using both cores);
- ``cluster``: the same with a LocalCluster of 2 worker processes x 1 thread (PoCL limited to one
  thread each), the client's and every worker's peak RSS reported; cluster start-up timed apart;
- ``killed``: the cluster run again with one worker killed (SIGKILL) in its first task: the extra
  time and the parts deformed (each part logged once when done) show what the loss cost.

Every output's SHA-256 is compared with the in-memory one (they must be the same bytes). Growth:
the streamed LAS at each ``--growth`` size. Prints a table and writes the JSON.
"""
import argparse
import datetime
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import uuid

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import spacedeform as sd                                            # noqa: E402
from bench_mvc import machine_info, peak_rss_bytes, twisted, versions  # noqa: E402
from spacedeform.backend.engine import resolve_device               # noqa: E402
from spacedeform.deformation.streaming import ChunkDeformer         # noqa: E402

CAGE_VERTICES = 300
TARGETS = {"peak_rss_bytes": 1e9, "stream_over_memory_rate": 0.9, "cluster_over_stream_time": 1.15}
GENERATE_CHUNK = 2_000_000


def fibonacci_cage(n=CAGE_VERTICES, radius=1.3):
    """A convex ``n``-vertex cage: the hull of ``n`` Fibonacci-sphere points."""
    from scipy.spatial import ConvexHull

    k = np.arange(n) + 0.5
    z = 1 - 2 * k / n
    phi = np.pi * (1 + 5 ** 0.5) * k
    points = radius * np.column_stack([np.sqrt(1 - z * z) * np.cos(phi), np.sqrt(1 - z * z) * np.sin(phi), z])
    triangles = ConvexHull(points).simplices
    corners = points[triangles]
    inward = np.einsum("ij,ij->i", np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]),
                       corners.mean(axis=1)) < 0
    triangles[inward] = triangles[inward][:, ::-1]
    return sd.Cage(points, triangles)


def generate(path, n_points, seed=0):
    """Write a LAS / LAZ file of ``n_points`` uniform in the unit ball, chunk by chunk."""
    import laspy

    header = laspy.LasHeader(point_format=3, version="1.2")
    header.scales, header.offsets = [1e-7] * 3, [0.0] * 3
    rng = np.random.default_rng(seed)
    with laspy.open(path, mode="w", header=header) as writer:
        for start in range(0, n_points, GENERATE_CHUNK):
            m = min(GENERATE_CHUNK, n_points - start)
            direction = rng.normal(size=(m, 3))
            direction /= np.linalg.norm(direction, axis=1, keepdims=True)
            points = direction * rng.uniform(0, 1, size=(m, 1)) ** (1 / 3) * 0.98
            record = laspy.ScaleAwarePointRecord.zeros(m, header=header)
            record.x, record.y, record.z = points.T
            record.intensity = rng.integers(0, 65535, m)
            record.return_number, record.number_of_returns = np.ones(m, np.uint8), np.ones(m, np.uint8)
            record.classification = rng.integers(0, 10, m)
            record.gps_time = start + np.arange(m) * 1e-3
            record.red, record.green, record.blue = (rng.integers(0, 65535, m) for _ in range(3))
            writer.write_points(record)


class KillingDeformer(ChunkDeformer):
    """Kills its own worker in the first chunk it ever sees (a marker file), logs every chunk done."""

    def __init__(self, *args, marker, log, **kwargs):
        super().__init__(*args, **kwargs)
        self.marker, self.log = marker, log

    def __call__(self, cloud):
        try:
            os.close(os.open(self.marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
        except FileExistsError:
            pass
        else:
            os.kill(os.getpid(), signal.SIGKILL)
        result = super().__call__(cloud)
        open(os.path.join(self.log, uuid.uuid4().hex), "w").close()
        return result


def child(mode, source, target, chunk_points, workers):
    """One run in this fresh interpreter; prints its figures as JSON."""
    cage = fibonacci_cage()
    posed = twisted(cage.vertices)
    sd.deform(np.zeros((16, 3)), cage, posed, progress=False)       # the program built (or loaded) first
    figures = {"mode": mode}
    start = time.perf_counter()
    if mode == "memory":
        sd.write(target, sd.deform(sd.read(source), cage, posed, progress=False))
    elif mode == "stream":
        sd.deform_file(source, target, cage, posed, chunk_points=chunk_points, progress=False)
    else:
        from spacedeform.deformation.cluster import deform_on_cluster, local_cluster

        client = local_cluster(workers)
        client.run(lambda: sd.deform(np.zeros((16, 3)), fibonacci_cage(), posed, progress=False))
        figures["startup_seconds"] = time.perf_counter() - start
        start = time.perf_counter()
        if mode == "cluster":
            sd.deform_file(source, target, cage, posed, chunk_points=chunk_points, client=client, progress=False)
        else:
            scratch = tempfile.mkdtemp()
            deformer = KillingDeformer(cage, posed, marker=os.path.join(scratch, "killed"), log=scratch)
            report = deform_on_cluster(source, target, deformer, None, client=client, chunk_points=chunk_points,
                                       progress=False)
            figures["parts"] = report["parts"]
            figures["parts_deformed"] = len(os.listdir(scratch)) - 1
            figures["worker_killed"] = os.path.exists(os.path.join(scratch, "killed"))
            shutil.rmtree(scratch)
        figures["seconds"] = time.perf_counter() - start
        figures["worker_peak_rss_bytes"] = sorted(client.run(peak_rss_bytes).values())
        client.close()
    figures.setdefault("seconds", time.perf_counter() - start)
    figures["peak_rss_bytes"] = peak_rss_bytes()
    print(json.dumps(figures))


def run_child(mode, source, target, chunk_points, workers):
    command = [sys.executable, os.path.abspath(__file__), "--child", mode, source, target, str(chunk_points),
               str(workers)]
    done = subprocess.run(command, capture_output=True, text=True, check=False)
    if done.returncode:
        raise RuntimeError(f"{mode} run failed:\n{done.stderr[-3000:]}")
    figures = json.loads(done.stdout.strip().splitlines()[-1])
    with open(target, "rb") as handle:
        figures["sha256"] = hashlib.file_digest(handle, "sha256").hexdigest()
    figures["points_per_s"] = figures["n_points"] = None
    return figures


def bench(args):
    folder = tempfile.mkdtemp(prefix="bench_scale-", dir=args.scratch)
    rows = []
    try:
        sizes = sorted(set([args.points] + args.growth))
        for n in sizes:
            for fmt in args.formats if n == args.points else ["las"]:
                source = os.path.join(folder, f"in{n}.{fmt}")
                start = time.perf_counter()
                generate(source, n)
                print(f"generated {n} points as {fmt.upper()} in {time.perf_counter() - start:.1f} s "
                      f"({os.path.getsize(source) / 2**20:.0f} MiB)", flush=True)
                modes = ["stream"]
                if n == args.points:
                    modes = (["memory"] if args.memory else []) + ["stream"] + \
                            (["cluster", "killed"] if args.cluster else [])
                for repeat, mode in [(r, m) for r in range(args.repeats) for m in modes]:   # interleaved
                    target = os.path.join(folder, f"out{n}-{mode}.{fmt}")
                    figures = run_child(mode, source, target, args.chunk_points, args.workers)
                    figures.update(n_points=n, format=fmt, points_per_s=n / figures["seconds"],
                                   input_bytes=os.path.getsize(source), repeat=repeat)
                    rows.append(figures)
                    print(f"  {fmt} {mode:8s} {n:>11d} pts {figures['seconds']:8.1f} s {figures['points_per_s']:10.3g} "
                          f"pt/s  peak RSS {figures['peak_rss_bytes'] / 2**20:7.0f} MiB"
                          + (f"  workers {[round(b / 2**20) for b in figures['worker_peak_rss_bytes']]} MiB"
                             if "worker_peak_rss_bytes" in figures else ""), flush=True)
                    os.remove(target)
                os.remove(source)
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    return rows


def summary(rows, points):
    """The issue's four targets from the rows of the full size."""
    out = {}
    for fmt in {r["format"] for r in rows if r["n_points"] == points}:
        by = {}
        for r in rows:       # the best of the repeats of each mode
            if r["n_points"] == points and r["format"] == fmt and (r["mode"] not in by or
                                                                    r["seconds"] < by[r["mode"]]["seconds"]):
                by[r["mode"]] = r
        stream = by["stream"]
        entry = {"stream_peak_rss_bytes": stream["peak_rss_bytes"]}
        if "memory" in by:
            entry.update(memory_peak_rss_bytes=by["memory"]["peak_rss_bytes"],
                         stream_over_memory_rate=stream["points_per_s"] / by["memory"]["points_per_s"],
                         same_bytes=all(r["sha256"] == by["memory"]["sha256"] for r in by.values()))
        if "cluster" in by:
            entry.update(cluster_over_stream_time=by["cluster"]["seconds"] / stream["seconds"],
                         cluster_peak_rss_bytes=max([by["cluster"]["peak_rss_bytes"]]
                                                    + by["cluster"]["worker_peak_rss_bytes"]),
                         cluster_same_bytes_as_stream=by["cluster"]["sha256"] == stream["sha256"])
        if "killed" in by:
            killed = by["killed"]
            entry.update(killed_extra_seconds=killed["seconds"] - by["cluster"]["seconds"],
                         killed_parts=killed["parts"], killed_parts_deformed=killed["parts_deformed"],
                         killed_worker=killed["worker_killed"], killed_same_bytes=killed["sha256"] == stream["sha256"],
                         part_seconds_estimate=by["cluster"]["seconds"] / killed["parts"] * 2)
        out[fmt] = entry
    best = {}
    for r in rows:
        if r["mode"] == "stream" and r["format"] == "las":
            best[r["n_points"]] = min(best.get(r["n_points"], (np.inf, 0)), (r["seconds"], r["peak_rss_bytes"]))
    growth = sorted((n, s, m) for n, (s, m) in best.items())
    out["growth_stream_las"] = [{"points": n, "seconds": s, "peak_rss_bytes": m} for n, s, m in growth]
    return out


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=float, default=5e7)
    parser.add_argument("--growth", type=lambda t: [int(float(v)) for v in t.split(",") if v], default=[])
    parser.add_argument("--formats", type=lambda t: t.split(","), default=["las", "laz"])
    parser.add_argument("--chunk-points", type=int, default=1 << 20)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=1, help="runs of each mode at --points, interleaved; "
                                                                 "the best is compared")
    parser.add_argument("--no-memory", dest="memory", action="store_false")
    parser.add_argument("--no-cluster", dest="cluster", action="store_false")
    parser.add_argument("--scratch", default=None, help="folder for the generated files (default: the system's)")
    parser.add_argument("--json", default=None)
    parser.add_argument("--child", nargs=5, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        mode, source, target, chunk, workers = args.child
        return child(mode, source, target, int(chunk), int(workers))
    args.points = int(args.points)
    engine = resolve_device(None)
    rows = bench(args)
    result = {"benchmark": "bench_scale", "date": datetime.datetime.now(datetime.timezone.utc).isoformat(),
              "command": " ".join(sys.argv), "machine": machine_info(), "device": engine.device.name.strip(),
              "versions": versions(engine, False, packages=("laspy", "lazrs", "dask", "distributed")),
              "cage_vertices": CAGE_VERTICES, "chunk_points": args.chunk_points, "workers": args.workers,
              "rows": rows, "targets": TARGETS, "summary": summary(rows, args.points)}
    print(json.dumps(result["summary"], indent=1))
    path = args.json or os.path.join(os.path.dirname(os.path.abspath(__file__)), "results",
                                     f"bench_scale-{datetime.date.today().isoformat()}.json")
    with sd.io.atomic_output(path, "w") as out:
        json.dump(result, out, indent=1)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
