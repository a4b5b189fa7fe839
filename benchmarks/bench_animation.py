"""Benchmark: cage animations, frame by frame, on the demo scan and on the smoke volume.

Point cloud: the demo's synthetic scan (300,000 points with normals and colours) and its 90-vertex cage,
100 poses (cage_0001.obj .. cage_0100.obj: the demo's bend and twist growing from 1 % to 100 %), through
``spacedeform.deformation.animation.animate`` (what ``spacedeform animate`` runs: pose file read,
``Binding.apply_sequence``, PLY write per frame). Two bindings: MVC with gradients (the scan's normals
carried exactly by J) and plain MVC of the scan without normals. Reference, in the same run, frame by frame
over the same poses: the bare products of the binding's matrices with the pose (weights, and gradients
where the binding has them, each ``offsets.T @ matrix.T``) plus the PLY write of the result. Target: per
frame, ours at least 0.8x the reference's speed (reference seconds / ours >= 0.8).

Volume: ``smoke.vdb`` (1.05 M active voxels) through its 162-vertex cage, ``--volume-frames`` poses (the
twist and bend of bench_volume growing frame by frame), written as fog_####.vdb; the rest-side work
(occupied leaves, content masks, inside test) is done at the first frame and reused. Reference in the same
run: the same frames deformed without reuse (``sd.deform`` of one pose). Target: a frame after the first at
most 0.6x the first.

    .venv/bin/python benchmarks/bench_animation.py [--frames 100] [--volume-frames 10] [--json PATH]

Writes ``benchmarks/results/bench_animation-<date>.json`` and prints Markdown tables.
"""
import argparse
import datetime
import json
import os
import statistics
import sys
import tempfile
import time


sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_mvc import machine_info, versions  # noqa: E402
from bench_volume import posed_cage as volume_pose, smoke_path  # noqa: E402

import spacedeform as sd  # noqa: E402
from spacedeform.backend.engine import resolve_device  # noqa: E402
from spacedeform.datasets import posed_cage, scan_cage, synthetic_scan, volume_cage  # noqa: E402
from spacedeform.deformation.animation import animate  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
TARGETS = {"cloud_speed_over_bare_products_and_write": 0.8, "volume_later_over_first": 0.6}


def write_poses(folder, vertices, triangles, frames):
    """cage_0001.obj .. : the demo pose's bend and twist scaled by frame / frames."""
    for frame in range(1, frames + 1):
        t = frame / frames
        sd.write(os.path.join(folder, f"cage_{frame:04d}.obj"),
                 sd.TriangleMesh(posed_cage(vertices, bend=90.0 * t, twist=60.0 * t), triangles))


def bare_frames(binding, geometry, folder, frames):
    """Seconds per frame of the bare products of the binding's matrices with each pose, plus the write."""
    c = binding.coordinates
    matrices = [c.weights] + list(c.gradients or ())
    seconds = []
    for frame in range(1, frames + 1):
        posed = sd.read(os.path.join(folder, f"cage_{frame:04d}.obj"), kind="mesh").vertices
        start = time.perf_counter()
        offsets = (posed - c.cage.centre).astype(c.weights.dtype)
        products = [(offsets.T @ matrix.T).T for matrix in matrices]
        points = products[0] + c.cage.centre
        sd.write(os.path.join(folder, "bare.ply"), geometry.moved(points, normals=geometry.normals)
                 if getattr(geometry, "normals", None) is not None else geometry.moved(points))
        seconds.append(time.perf_counter() - start)
    return seconds


def cloud_case(name, scan, cage_path, folder, frames, engine, **options):
    """``animate`` over the poses (twice, interleaved with the reference), per-frame seconds of each."""
    scan_path = os.path.join(folder, f"{name}.ply")
    sd.write(scan_path, scan)
    runs = []
    for _ in range(2):
        start = time.perf_counter()
        records = animate(scan_path, os.path.join(folder, f"{name}_####.ply"),
                          os.path.join(folder, "cage_####.obj"), cage=cage_path, device=engine, progress=False,
                          **options)
        first = next(records)
        first_seconds = time.perf_counter() - start         # bind + first frame
        ours = [first.seconds] + [record.seconds for record in records]
        binding = sd.bind(scan, cage_path, device=engine, progress=False, **options)
        bare = bare_frames(binding, scan, folder, frames)
        runs.append({"first_frame_with_bind_seconds": first_seconds, "frame_seconds": ours,
                     "bare_frame_seconds": bare})
    ours = min(statistics.median(run["frame_seconds"][1:]) for run in runs)
    bare = min(statistics.median(run["bare_frame_seconds"]) for run in runs)
    return {"case": name, "options": options, "points": len(scan.points), "frames": frames, "runs": runs,
            "median_frame_seconds": ours, "median_bare_frame_seconds": bare,
            "first_frame_with_bind_seconds": min(run["first_frame_with_bind_seconds"] for run in runs),
            "speed_over_bare": bare / ours}


def volume_case(folder, frames, engine):
    """The smoke volume over ``frames`` poses with the rest-side work reused, then two frames without."""
    volume = sd.read(smoke_path())
    grid = volume["density"]
    vertices, triangles = volume_cage(grid, 2)
    cage = sd.Cage(vertices, triangles)
    sd.write(os.path.join(folder, "smoke_rest.obj"), sd.TriangleMesh(vertices, triangles))
    motion = volume_pose(vertices) - vertices
    for frame in range(1, frames + 1):
        posed = vertices + motion * frame / frames
        sd.write(os.path.join(folder, f"smoke_cage_{frame:04d}.obj"), sd.TriangleMesh(posed, triangles))
    # the MVC programs built before the first frame, so that it counts the deformation only
    sd.mean_value_coordinates(0.5 * (vertices[:8] + cage.centre), cage, device=engine, progress=False, gradients=True)
    records = list(animate(smoke_path(), os.path.join(folder, "fog_####.vdb"),
                           os.path.join(folder, "smoke_cage_####.obj"), cage=cage, device=engine, progress=False))
    seconds = [record.seconds for record in records]
    without = []
    for frame in (2, frames):
        posed = sd.read(os.path.join(folder, f"smoke_cage_{frame:04d}.obj"), kind="mesh").vertices
        start = time.perf_counter()
        sd.write(os.path.join(folder, "fog_once.vdb"), sd.deform(volume, cage, posed, device=engine, progress=False))
        without.append(time.perf_counter() - start)
    later = statistics.median(seconds[1:])
    return {"input": "vdb/smoke.vdb", "active_voxels": grid.activeVoxelCount(), "cage_vertices": len(vertices),
            "frames": frames, "frame_seconds": seconds, "first_frame_seconds": seconds[0],
            "median_later_frame_seconds": later, "later_over_first": later / seconds[0],
            "one_pose_deform_seconds": without,
            "stages_first": records[0].report[0].timings, "stages_last": records[-1].report[0].timings}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=100, help="point-cloud frames (default: 100; 0: none)")
    parser.add_argument("--volume-frames", type=int, default=10, help="volume frames (default: 10; 0: none)")
    parser.add_argument("--points", type=int, default=300_000)
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    engine = resolve_device(None)
    result = {"date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
              "machine": machine_info(), "device": engine.device.name.strip(),
              "versions": versions(engine, False, packages=("usd-core", "plyfile")), "targets": TARGETS}
    scan = synthetic_scan(args.points)
    vertices, triangles = scan_cage()
    with tempfile.TemporaryDirectory() as folder:
        cage_path = os.path.join(folder, "rest.obj")
        sd.write(cage_path, sd.TriangleMesh(vertices, triangles))
        write_poses(folder, vertices, triangles, args.frames)
        plain = sd.PointCloud(scan.points, attributes=scan.attributes)
        result["cloud"] = [cloud_case("scan_normals_gradients", scan, cage_path, folder, args.frames, engine,
                                      gradients=True),
                           cloud_case("scan_points_colours", plain, cage_path, folder, args.frames, engine)
                           ] if args.frames else []
        if args.volume_frames:
            result["volume"] = volume_case(folder, args.volume_frames, engine)
    path = args.json or os.path.join(HERE, "results", f"bench_animation-{datetime.date.today()}.json")
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w") as handle:
        json.dump(result, handle, indent=2, default=str)
    print(f"device: {result['device']}\n")
    print("| point cloud (demo scan) | points | frames | bind + first frame s | frame s (median) | bare products + "
          "write s | reference ÷ ours (target ≥ 0.8) |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for case in result["cloud"]:
        print(f"| {case['case']} | {case['points']:,} | {case['frames']} | {case['first_frame_with_bind_seconds']:.2f} | "
              f"{case['median_frame_seconds']:.3f} | {case['median_bare_frame_seconds']:.3f} | "
              f"**{case['speed_over_bare']:.2f}** |")
    if "volume" in result:
        v = result["volume"]
        print("\n| volume | frames | first frame s | later frame s (median) | later ÷ first (target ≤ 0.6) | "
              "one-pose deform s (no reuse) |")
        print("|---|---:|---:|---:|---:|---:|")
        print(f"| smoke.vdb, {v['active_voxels']:,} active, {v['cage_vertices']}-vertex cage | {v['frames']} | "
              f"{v['first_frame_seconds']:.2f} | {v['median_later_frame_seconds']:.2f} | "
              f"**{v['later_over_first']:.2f}** | {' / '.join(f'{s:.2f}' for s in v['one_pose_deform_seconds'])} |")
    print(f"\nJSON: {path}")


if __name__ == "__main__":
    main()
