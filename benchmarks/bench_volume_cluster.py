"""A VDB volume deformed by blocks of output leaves on a local Dask cluster against one process, same run.

    python benchmarks/bench_volume_cluster.py [--voxel 0.02] [--workers 2] [--json PATH]

A generated volume (a fog sphere, a level set and a vec3s swirl, ``--voxel`` voxel size) is deformed
by MVC through its 162-vertex cage bent non-affinely: in one process (``deform_volume_file`` without a
client, PoCL on both cores), then on a LocalCluster of ``--workers`` processes x 1 thread. The two
outputs must hold the same active voxels and values (compared grid by grid). Prints a table and writes
the JSON (machine, device, versions, every figure, each run's stage timings).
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
import spacedeform as sd                                                         # noqa: E402
from bench_mvc import machine_info, versions                                     # noqa: E402
from spacedeform.backend.engine import resolve_device                            # noqa: E402
from spacedeform.datasets import fog_sphere, level_set_sphere, swirl_velocity, volume_cage  # noqa: E402
from spacedeform.deformation.cluster import deform_volume_file, local_cluster   # noqa: E402


def active_values(volume, name):
    return sorted((tuple(item["min"]), tuple(item["max"]), item["value"]) for item in volume[name].citerOnValues())


def build_programs(cage, posed):
    """The MVC program built (outside the timings)."""
    return sd.deform(np.zeros((16, 3)), cage, posed, progress=False).shape


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--voxel", type=float, default=0.02)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    engine = resolve_device(None)
    fog = fog_sphere(1.0, args.voxel)
    volume = sd.Volume([fog, level_set_sphere(0.7, args.voxel), swirl_velocity(1.0, args.voxel)], {"creator": "bench"})
    vertices, triangles = volume_cage(fog, 2)
    cage = sd.Cage(vertices, triangles)
    centred = vertices - cage.centre
    posed = cage.centre + centred * [1.15, 1.0, 0.9] + 0.12 * np.sin(2.0 * centred[:, [1, 2, 0]])
    with tempfile.TemporaryDirectory() as folder:
        source = os.path.join(folder, "in.vdb")
        sd.write(source, volume)
        build_programs(cage, posed)
        start = time.perf_counter()
        single = deform_volume_file(source, os.path.join(folder, "one.vdb"), cage, posed, progress=False)
        single_seconds = time.perf_counter() - start
        client = local_cluster(args.workers)
        try:
            client.run(build_programs, cage, posed)
            start = time.perf_counter()
            spread = deform_volume_file(source, os.path.join(folder, "cluster.vdb"), cage, posed, client=client,
                                        progress=False)
            cluster_seconds = time.perf_counter() - start
        finally:
            cluster = client.cluster
            client.close()
            cluster.close()
        one, two = sd.read(os.path.join(folder, "one.vdb")), sd.read(os.path.join(folder, "cluster.vdb"))
        identical = all(active_values(one, name) == active_values(two, name) for name in one.names)
    figures = {"voxel": args.voxel, "input_active": {grid.name: grid.activeVoxelCount() for grid in volume.grids},
               "cage_vertices": len(vertices), "blocks": spread["parts"], "single_s": single_seconds,
               "cluster_s": cluster_seconds, "cluster_over_single": cluster_seconds / single_seconds,
               "identical": identical, "single_stages": [grid.timings for grid in single["grids"]],
               "cluster_stages_summed_over_workers": [grid.timings for grid in spread["grids"]]}
    result = {"benchmark": "bench_volume_cluster", "date": datetime.datetime.now(datetime.timezone.utc).isoformat(),
              "command": " ".join(sys.argv), "machine": machine_info(), "device": engine.device.name.strip(),
              "versions": versions(engine, False, packages=("dask", "distributed")), "workers": args.workers,
              "figures": figures}
    print(f"device: {result['device']}\n")
    print("| voxel | active voxels (per grid) | blocks | one process s | cluster s | cluster ÷ one | identical |")
    print("|---:|---|---:|---:|---:|---:|---|")
    print(f"| {args.voxel:g} | {' / '.join(f'{n:,}' for n in figures['input_active'].values())} | {spread['parts']} "
          f"| {single_seconds:.2f} | {cluster_seconds:.2f} | {figures['cluster_over_single']:.2f} | {identical} |")
    path = args.json or os.path.join(os.path.dirname(os.path.abspath(__file__)), "results",
                                     f"bench_volume_cluster-{datetime.date.today().isoformat()}.json")
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with sd.io.atomic.atomic_output(path, "w") as out:
        json.dump(result, out, indent=1, default=float)
    print(f"\nJSON: {path}")
    if not identical:
        raise SystemExit("the cluster's output differs from the single process's")


if __name__ == "__main__":
    main()
