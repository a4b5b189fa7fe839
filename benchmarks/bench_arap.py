"""ARAP per new pose: spacedeform against libigl, CGAL (when its headers are installed: Debian's
libcgal-dev) and Open3D (when installed), same meshes, same handles, 10 iterations, the
factorisation timed apart; volume ARAP on a tetrahedralised bunny; CagePoser on cages of 162 and
642 vertices.

    python benchmarks/bench_arap.py [--quick] [--volume-bunny] [--json PATH]

Meshes: the 40,962- and 163,842-vertex icospheres, and the shared bunny and armadillo (skipped
without ../shared/data); volume ARAP on a tetrahedralised icosphere (``--volume-bunny``: the bunny). Five handles (seeded); the first moves by a quarter of the bounding-box
diagonal, the others stay. Each figure is the best of --repeats. "bounded" is the largest
displacement over the largest handle displacement (a diverging energy gives thousands). CGAL's
Surface_mesh_deformation (ORIGINAL_ARAP, SPOKES_AND_RIMS, SRE_ARAP beside spokes,
spokes_and_rims and smooth_rotations) runs in benchmarks/cgal_arap.cpp, built once into build/
with g++. A table is printed and JSON written to benchmarks/results/.
"""
import argparse
import datetime
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_mvc import machine_info, versions, write_json  # noqa: E402

import spacedeform as sd  # noqa: E402
from spacedeform.backend.engine import resolve_device  # noqa: E402
from spacedeform.datasets import icosphere, shared_file  # noqa: E402

ENERGIES = ("spokes", "spokes_and_rims", "elements", "smooth_rotations")
LIBIGL = {"spokes": "ARAP_ENERGY_TYPE_SPOKES", "spokes_and_rims": "ARAP_ENERGY_TYPE_SPOKES_AND_RIMS",
          "elements": "ARAP_ENERGY_TYPE_ELEMENTS"}
CGAL = {"spokes": "original", "spokes_and_rims": "rims", "smooth_rotations": "sre"}
ITERATIONS = 10
HERE = os.path.dirname(os.path.abspath(__file__))
CGAL_SOURCE = os.path.join(HERE, "cgal_arap.cpp")
CGAL_BINARY = os.path.join(HERE, os.pardir, "build", "cgal_arap")


def best_of(repeats, function):
    times, result = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        result = function()
        times.append(time.perf_counter() - start)
    return min(times), result


def pose(vertices, seed=0):
    rng = np.random.default_rng(seed)
    handles = rng.choice(len(vertices), 5, replace=False)
    size = float(np.linalg.norm(vertices.max(axis=0) - vertices.min(axis=0)))
    targets = vertices[handles].copy()
    targets[0] += 0.25 * size * np.array([0.0, 0.0, 1.0])
    return handles, targets, 0.25 * size


def meshes(quick):
    found = {"icosphere 40,962": icosphere(6, 1.0)}
    if not quick:
        found["icosphere 163,842"] = icosphere(7, 1.0)
    for name, relative in (("bunny", "scans/bunny_watertight.obj"), ("armadillo", "scans/armadillo.obj")):
        try:
            mesh = sd.read(shared_file(relative), kind="mesh")
        except (KeyError, FileNotFoundError):
            continue
        found[name] = (mesh.vertices, mesh.triangles)
    return found


def time_spacedeform(cells, vertices, handles, targets, energy, repeats, mesh=None):
    start = time.perf_counter()
    arap = sd.ARAP(mesh if mesh is not None else (vertices, cells), handles, energy=energy)
    setup = time.perf_counter() - start
    arap.solve(targets, iterations=1)        # warm-up: kernels built
    seconds, moved = best_of(repeats, lambda: arap.solve(targets, iterations=ITERATIONS))
    history = np.array(arap.energy_history)
    return {"setup_s": setup, "pose_s": seconds, "moved": moved,
            "energy_decreasing": bool(np.all(np.diff(history) <= 1e-10 * history[0]))}


def time_libigl(cells, vertices, handles, targets, energy, repeats):
    try:
        import igl
    except ImportError:
        return None
    data = igl.ARAPData()
    data.energy = getattr(igl, LIBIGL[energy])
    data.max_iter = ITERATIONS
    start = time.perf_counter()
    igl.arap_precomputation(vertices, cells.astype(np.int64), 3, handles.astype(np.int32), data)
    setup = time.perf_counter() - start
    seconds, moved = best_of(repeats, lambda: igl.arap_solve(targets, data, vertices.copy()))
    return {"setup_s": setup, "pose_s": seconds, "moved": moved}


def cgal_binary():
    """The built benchmarks/cgal_arap.cpp (rebuilt when its source is newer), or None with the reason
    printed (no g++, no CGAL or Eigen headers)."""
    if os.path.exists(CGAL_BINARY) and os.path.getmtime(CGAL_BINARY) >= os.path.getmtime(CGAL_SOURCE):
        return CGAL_BINARY
    compiler = shutil.which("g++")
    if compiler is None or not os.path.exists("/usr/include/CGAL/Surface_mesh_deformation.h"):
        print("CGAL: skipped (needs g++ and Debian's libcgal-dev and libeigen3-dev)")
        return None
    os.makedirs(os.path.dirname(CGAL_BINARY), exist_ok=True)
    print("CGAL: building build/cgal_arap (about 30 s)", flush=True)
    built = subprocess.run([compiler, "-O3", "-march=native", "-DNDEBUG", "-DCGAL_EIGEN3_ENABLED", "-I/usr/include/eigen3", "-o",
                            CGAL_BINARY, CGAL_SOURCE], capture_output=True, text=True)
    if built.returncode != 0:
        print(f"CGAL: skipped (the build failed: {built.stderr.strip()[-500:]})")
        return None
    return CGAL_BINARY


def cgal_version(binary):
    """``{"cgal": "5.5.1"}`` from the headers the helper was built with (empty without it)."""
    if binary is None:
        return {}
    with open("/usr/include/CGAL/version.h") as header:
        found = re.search(r"#define CGAL_VERSION (\S+)", header.read())
    return {"cgal": found.group(1) if found else "unknown"}


def time_cgal(binary, cells, vertices, handles, targets, energy, repeats):
    """CGAL's deformation of the same pose: ``{"setup_s", "pose_s", "moved"}``, or None where CGAL
    has no such energy or was not built."""
    if binary is None or energy not in CGAL:
        return None
    with tempfile.TemporaryDirectory() as folder:
        source, result = os.path.join(folder, "pose.txt"), os.path.join(folder, "moved.txt")
        with open(source, "w") as handle:
            handle.write(f"{len(vertices)} {len(cells)} {len(handles)}\n")
            np.savetxt(handle, vertices, fmt="%.17g")
            np.savetxt(handle, cells, fmt="%d")
            np.savetxt(handle, np.column_stack([handles, targets]), fmt=["%d", "%.17g", "%.17g", "%.17g"])
        ran = subprocess.run([binary, CGAL[energy], str(ITERATIONS), str(repeats), source, result],
                             capture_output=True, text=True)
        if ran.returncode != 0:
            print(f"CGAL {energy}: failed ({ran.stderr.strip()})")
            return None
        figures = json.loads(ran.stdout)
        return {"setup_s": figures["preprocess_s"], "pose_s": figures["pose_s"], "moved": np.loadtxt(result)}


def time_open3d(vertices, triangles, handles, targets, repeats):
    try:
        import open3d as o3d
    except ImportError:
        return None
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices), o3d.utility.Vector3iVector(triangles))
    ids = o3d.utility.IntVector(handles.tolist())
    positions = o3d.utility.Vector3dVector(targets)
    seconds, moved = best_of(repeats, lambda: mesh.deform_as_rigid_as_possible(ids, positions,
                                                                               max_iter=ITERATIONS))
    return {"setup_s": None, "pose_s": seconds, "moved": np.asarray(moved.vertices)}


def bounded(moved, vertices, move):
    return float(np.abs(moved - vertices).max() / move)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="the 40,962-vertex icosphere and the scans only")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", default=None)
    parser.add_argument("--volume-bunny", action="store_true",
                        help="volume ARAP on the tetrahedralised shared bunny (fTetWild: minutes)")
    args = parser.parse_args()
    engine = resolve_device(None)
    cgal = cgal_binary()
    rows = []
    print(f"device {engine.name}; {ITERATIONS} iterations, 5 handles, best of {args.repeats}")
    print(f"{'mesh':18} {'energy':17} {'V':>8} {'setup s':>8} {'pose s':>8} {'libigl s':>9} {'÷ libigl':>9} "
          f"{'CGAL s':>8} {'÷ CGAL':>7} {'open3d s':>9} {'bounded':>8} {'libigl bnd':>10} {'CGAL bnd':>9} "
          f"{'descent':>8}")
    for name, (vertices, triangles) in meshes(args.quick).items():
        handles, targets, move = pose(vertices)
        for energy in ENERGIES:
            ours = time_spacedeform(triangles, vertices, handles, targets, energy, args.repeats)
            theirs = time_libigl(triangles, vertices, handles, targets, energy, args.repeats) \
                if energy in LIBIGL else None
            other = time_cgal(cgal, triangles, vertices, handles, targets, energy, args.repeats)
            o3d = time_open3d(vertices, triangles, handles, targets, args.repeats) if energy == "spokes" else None
            row = {"mesh": name, "energy": energy, "vertices": len(vertices), "setup_s": ours["setup_s"],
                   "pose_s": ours["pose_s"], "bounded": bounded(ours["moved"], vertices, move),
                   "energy_decreasing": ours["energy_decreasing"],
                   "libigl_setup_s": theirs and theirs["setup_s"], "libigl_pose_s": theirs and theirs["pose_s"],
                   "libigl_bounded": theirs and bounded(theirs["moved"], vertices, move),
                   "cgal_setup_s": other and other["setup_s"], "cgal_pose_s": other and other["pose_s"],
                   "cgal_bounded": other and bounded(other["moved"], vertices, move),
                   "open3d_pose_s": o3d and o3d["pose_s"]}
            row["libigl_over_ours"] = row["libigl_pose_s"] / row["pose_s"] if theirs else None
            row["cgal_over_ours"] = row["cgal_pose_s"] / row["pose_s"] if other else None
            rows.append(row)
            nan = float("nan")
            print(f"{name:18} {energy:17} {len(vertices):8,} {row['setup_s']:8.2f} {row['pose_s']:8.3f} "
                  f"{row['libigl_pose_s'] or nan:9.3f} {row['libigl_over_ours'] or nan:9.2f} "
                  f"{row['cgal_pose_s'] or nan:8.3f} {row['cgal_over_ours'] or nan:7.2f} "
                  f"{row['open3d_pose_s'] or nan:9.3f} {row['bounded']:8.2f} {row['libigl_bounded'] or nan:10.2f} "
                  f"{row['cgal_bounded'] or nan:9.2f} {str(row['energy_decreasing']):>8}", flush=True)
    # volume ARAP on a tetrahedralised icosphere (fTetWild on the 34,834-vertex bunny ran more than
    # 8 minutes here: --volume-bunny asks for it)
    volume = None
    if args.volume_bunny:
        source, source_name = sd.read(shared_file("scans/bunny_watertight.obj"), kind="mesh"), "bunny"
    else:
        source, source_name = sd.TriangleMesh(*icosphere(5, 1.0)), "icosphere 10,242"
    try:
        start = time.perf_counter()
        tets = sd.tetrahedralize(source)
        tetrahedralize_s = time.perf_counter() - start
    except ImportError as error:
        print(f"volume ARAP: skipped ({error})")
    else:
        handles, targets, move = pose(tets.vertices)
        ours = time_spacedeform(tets.tets, tets.vertices, handles, targets, "elements", args.repeats, mesh=tets)
        theirs = time_libigl(tets.tets, tets.vertices, handles, targets, "elements", args.repeats)
        volume = {"mesh": source_name, "vertices": len(tets.vertices), "tets": len(tets.tets),
                  "tetrahedralize_s": tetrahedralize_s, "setup_s": ours["setup_s"], "pose_s": ours["pose_s"],
                  "bounded": bounded(ours["moved"], tets.vertices, move), "energy_decreasing": ours["energy_decreasing"],
                  "libigl_setup_s": theirs and theirs["setup_s"], "libigl_pose_s": theirs and theirs["pose_s"],
                  "libigl_bounded": theirs and bounded(theirs["moved"], tets.vertices, move)}
        volume["libigl_over_ours"] = volume["libigl_pose_s"] / volume["pose_s"] if theirs else None
        print(f"volume ARAP, {source_name} tetrahedralised ({len(tets.vertices):,} vertices, {len(tets.tets):,} tets, "
              f"{tetrahedralize_s:.1f} s): setup {volume['setup_s']:.2f} s, pose {volume['pose_s']:.3f} s; libigl "
              f"{volume['libigl_pose_s'] or float('nan'):.3f} s (÷ ours {volume['libigl_over_ours'] or float('nan'):.2f});"
              f" bounded {volume['bounded']:.2f} (libigl {volume['libigl_bounded'] or float('nan'):.2f})")
    posers = []
    for subdivisions in (2, 3):
        cage = sd.Cage(*icosphere(subdivisions, 1.3))
        rng = np.random.default_rng(1)
        handles = rng.normal(size=(5, 3))
        handles *= 0.8 / np.linalg.norm(handles, axis=1, keepdims=True)
        targets = handles.copy()
        targets[0] += [0.0, 0.0, 0.3]
        start = time.perf_counter()
        poser = sd.CagePoser(cage, handles)
        setup = time.perf_counter() - start
        poser.solve(targets)
        seconds, _ = best_of(max(args.repeats, 10), lambda: poser.solve(targets))
        posers.append({"cage_vertices": len(cage.vertices), "setup_s": setup, "pose_s": seconds})
        print(f"CagePoser, {len(cage.vertices)}-vertex cage: setup {setup * 1e3:.1f} ms, new pose {seconds * 1e3:.1f} ms")
    result = {"benchmark": "bench_arap", "started": datetime.datetime.now().isoformat(timespec="seconds"),
              "machine": machine_info(), "device": engine.name, "versions": {**versions(engine, False, ("libigl", "open3d", "pytetwild")),
                                                                  **cgal_version(cgal)},
              "iterations": ITERATIONS, "repeats": args.repeats, "surface": rows, "volume": volume,
              "cage_poser": posers}
    path = args.json or os.path.join(os.path.dirname(os.path.abspath(__file__)), "results",
                                     f"bench_arap-{datetime.date.today().isoformat()}.json")
    write_json(result, path)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
