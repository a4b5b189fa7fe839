"""Mean value coordinates: bind, apply and one-shot deform, against NumPy and VTK in the same run.

    python benchmarks/bench_mvc.py [--quick] [--skip-vtk] [--json PATH]

Bind: MVC weights of points in the unit ball inside icosphere cages (radius 1.3) of 42, 162 and
642 vertices, with OpenCL float32 and float64, the NumPy float64 twin and VTK's vtkDeformPointSet;
rates are triangle·point evaluations per second (n_points × n_triangles / seconds), so a subset
timed for a slow implementation compares with the full run of a fast one. Every implementation is
checked for linear precision: an affine cage motion must move the points by the same affine map.
Apply: ``Coordinates.deform`` against a plain ``weights @ posed`` on the same weights.
One-shot: ``spacedeform.deform`` of many points in a fresh subprocess, reporting its peak RSS.
Prints a table and writes every figure, with the machine and versions, to a JSON file.
"""
import argparse
import datetime
import hashlib
import json
import os
import platform
import subprocess
import sys
import time

import numpy as np
import psutil

import spacedeform as sd
from spacedeform.datasets import icosphere, uniform_ball
from spacedeform.backend.engine import resolve_device

CAGE_RADIUS = 1.3
SUBDIVISIONS = (1, 2, 3)  # 42, 162, 642 cage vertices
SIZES = {
    "full": {"bind": 100_000, "bind_numpy": 5_000, "bind_vtk": 100_000, "apply": 1_000_000,
             "oneshot": 5_000_000},
    "quick": {"bind": 10_000, "bind_numpy": 500, "bind_vtk": 2_000, "apply": 100_000,
              "oneshot": 500_000},
}
TARGETS = {
    "bind_float32_rate": 2e8, "bind_float32_over_vtk": 20.0, "bind_float64_over_vtk": 5.0,
    "apply_over_numpy_matmul": 1.5, "oneshot_peak_rss_bytes": 2e9,
}
#: Timed runs repeat (best time kept) at least MIN_REPEATS times and until MIN_TIMED_S have been
#: spent, at most MAX_REPEATS times; a run longer than LONG_RUN_S runs once.
MIN_REPEATS, MAX_REPEATS = 3, 10
MIN_TIMED_S, LONG_RUN_S = 1.0, 5.0
AFFINE = (np.array([[1.1, 0.2, 0.0], [-0.1, 0.9, 0.15], [0.05, 0.0, 1.2]]), np.array([0.3, -0.2, 0.5]))


def best_time(function):
    """Best wall time of ``function()`` over its repeats (see MIN_REPEATS) and its last result."""
    times = []
    while len(times) < MAX_REPEATS:
        start = time.perf_counter()
        result = function()
        times.append(time.perf_counter() - start)
        if times[0] > LONG_RUN_S or (len(times) >= MIN_REPEATS and sum(times) >= MIN_TIMED_S):
            break
    return min(times), result


def best_times_interleaved(functions, repeats=5):
    """Best wall time of each function, run in turn ``repeats`` times, so that they share conditions."""
    best = [float("inf")] * len(functions)
    for _ in range(repeats):
        for index, function in enumerate(functions):
            start = time.perf_counter()
            function()
            best[index] = min(best[index], time.perf_counter() - start)
    return best


def affine(points):
    matrix, offset = AFFINE
    return points @ matrix.T + offset


def twisted(vertices, turns=0.25):
    """A non-affine pose: each vertex turned about z by an angle growing with its height."""
    angle = 2 * np.pi * turns * vertices[:, 2] / np.abs(vertices[:, 2]).max()
    cos, sin = np.cos(angle), np.sin(angle)
    x, y, z = vertices.T
    return np.stack([cos * x - sin * y, sin * x + cos * y, z], axis=1)


# --- machine and versions -------------------------------------------------------------------

def cpu_model():
    with open("/proc/cpuinfo") as cpuinfo:
        for line in cpuinfo:
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor()


def machine_info():
    return {"cpu": cpu_model(), "logical_cores": psutil.cpu_count(logical=True),
            "physical_cores": psutil.cpu_count(logical=False), "ram_bytes": psutil.virtual_memory().total,
            "platform": platform.platform(), "hostname": platform.node(),
            "load_average_at_start": os.getloadavg()}


def source_digests():
    """SHA-256 of each of spacedeform's Python and OpenCL sources, naming the exact code timed."""
    import spacedeform._kernels
    digests = {}
    for package in (sd, spacedeform._kernels):
        root = os.path.dirname(package.__file__)
        for folder, subfolders, names in sorted(os.walk(root)):
            subfolders[:] = sorted(name for name in subfolders if name != "__pycache__")
            for name in sorted(names):
                if name.endswith((".py", ".cl")):
                    path = os.path.join(folder, name)
                    with open(path, "rb") as source:
                        key = f"{package.__name__}/{os.path.relpath(path, root)}"
                        digests[key] = hashlib.sha256(source.read()).hexdigest()
    return digests


def versions(engine, with_vtk, packages=()):
    """The versions of everything a run depends on; ``packages``: further installed distributions
    (those not installed are left out)."""
    from importlib import metadata

    import pyopencl
    found = {"spacedeform": sd.__version__, "numpy": np.__version__, "pyopencl": pyopencl.VERSION_TEXT,
             "opencl_platform": engine.device.platform.version.strip(),
             "opencl_driver": engine.device.driver_version, "python": platform.python_version(),
             "spacedeform_sources_sha256": source_digests()}
    if with_vtk:
        import vtk
        found["vtk"] = vtk.vtkVersion.GetVTKVersion()
    for package in packages:
        try:
            found[package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            pass
    return found


# --- bind -----------------------------------------------------------------------------------

def spacedeform_bind(points, cage, **options):
    """Time the MVC bind of ``points``; max error of the bound points under an affine cage motion."""
    seconds, coordinates = best_time(
        lambda: sd.mean_value_coordinates(points, cage, progress=False, **options))
    error = np.abs(coordinates.deform(affine(cage.vertices)) - affine(points)).max()
    return seconds, float(error)


def vtk_polydata(points, triangles=None):
    import vtk
    from vtk.util.numpy_support import numpy_to_vtk, numpy_to_vtkIdTypeArray
    data = vtk.vtkPolyData()
    vtk_points = vtk.vtkPoints()
    vtk_points.SetData(numpy_to_vtk(np.ascontiguousarray(points, dtype=np.float64), deep=True))
    data.SetPoints(vtk_points)
    if triangles is not None:
        offsets = np.arange(0, 3 * len(triangles) + 1, 3, dtype=np.int64)
        cells = vtk.vtkCellArray()
        cells.SetData(numpy_to_vtkIdTypeArray(offsets, deep=True),
                      numpy_to_vtkIdTypeArray(np.ascontiguousarray(triangles, dtype=np.int64).ravel(),
                                              deep=True))
        data.SetPolys(cells)
    return data


def vtk_bind(points, cage):
    """Time vtkDeformPointSet's bind: the Update that computes the weights (InitializeWeights on).

    The filter computes the weights of every input point against the control mesh on that Update
    (and then interpolates the rest control mesh, a cost of V multiply-adds per point); a later
    Update after the control mesh moves only interpolates, which gives the affine check.
    """
    import vtk
    from vtk.util.numpy_support import numpy_to_vtk, vtk_to_numpy
    control = vtk_polydata(cage.vertices, cage.triangles)
    deformer = vtk.vtkDeformPointSet()
    deformer.SetInputData(vtk_polydata(points))
    deformer.SetControlMeshData(control)

    def bind():
        deformer.InitializeWeightsOn()
        deformer.Update()

    seconds, _ = best_time(bind)
    control.GetPoints().SetData(numpy_to_vtk(affine(cage.vertices), deep=True))
    control.Modified()
    deformer.Update()
    moved = vtk_to_numpy(deformer.GetOutput().GetPoints().GetData())
    return seconds, float(np.abs(moved - affine(points)).max())


def bind_implementations(with_vtk):
    """(name, points key in SIZES, bind function) for every implementation timed."""
    found = [("opencl-float32", "bind", lambda p, c: spacedeform_bind(p, c, dtype="float32")),
             ("opencl-float64", "bind", lambda p, c: spacedeform_bind(p, c, dtype="float64")),
             ("numpy-float64", "bind_numpy", lambda p, c: spacedeform_bind(p, c, device="numpy"))]
    if with_vtk:
        found.append(("vtk", "bind_vtk", vtk_bind))
    return found


def warm_up(cage):
    """Build the OpenCL programs for this cage's two float types before anything is timed."""
    few = uniform_ball(64, radius=1.0, seed=1)
    for dtype in ("float32", "float64"):
        sd.mean_value_coordinates(few, cage, dtype=dtype, progress=False)


def bench_bind(sizes, with_vtk):
    rows = []
    points = uniform_ball(sizes["bind"], radius=1.0, seed=0)
    for subdivisions in SUBDIVISIONS:
        cage = sd.Cage(*icosphere(subdivisions, radius=CAGE_RADIUS))
        warm_up(cage)
        for name, size_key, bind in bind_implementations(with_vtk):
            subset = points[:sizes[size_key]]
            seconds, error = bind(subset, cage)
            rows.append({"cage_vertices": len(cage.vertices), "cage_triangles": len(cage.triangles),
                         "implementation": name, "points": len(subset),
                         "subset": len(subset) < len(points), "seconds": seconds,
                         "tri_points_per_s": len(subset) * len(cage.triangles) / seconds,
                         "affine_max_error": error})
    add_ratios(rows)
    return rows


def add_ratios(rows):
    """Rate ratios to VTK and to the NumPy twin on the same cage (None where it was not run)."""
    for row in rows:
        same_cage = {r["implementation"]: r["tri_points_per_s"] for r in rows
                     if r["cage_vertices"] == row["cage_vertices"]}
        for reference in ("vtk", "numpy-float64"):
            rate = same_cage.get(reference)
            row[f"over_{reference}"] = row["tri_points_per_s"] / rate if rate else None


# --- apply ----------------------------------------------------------------------------------

def bench_apply(n_points):
    """``Coordinates.deform`` against ``weights @ posed`` (posed in the weights' dtype), same weights,
    timed in turn (best of 5 each)."""
    cage = sd.Cage(*icosphere(SUBDIVISIONS[-1], radius=CAGE_RADIUS))
    warm_up(cage)
    points = uniform_ball(n_points, radius=1.0, seed=0)
    start = time.perf_counter()
    coordinates = sd.mean_value_coordinates(points, cage, dtype="float32", progress=False)
    bind_seconds = time.perf_counter() - start
    del points
    posed = twisted(cage.vertices)
    posed_cast = posed.astype(coordinates.weights.dtype)
    deform_seconds, matmul_seconds = best_times_interleaved(
        [lambda: coordinates.deform(posed), lambda: coordinates.weights @ posed_cast])
    difference = np.abs(coordinates.deform(posed) - coordinates.weights @ posed_cast).max()
    return {"cage_vertices": len(cage.vertices), "points": n_points,
            "weights_dtype": str(coordinates.weights.dtype), "weights_bytes": coordinates.weights.nbytes,
            "bind_seconds": bind_seconds,
            "bind_tri_points_per_s": n_points * len(cage.triangles) / bind_seconds,
            "deform": "coordinates.deform(posed)", "matmul": "coordinates.weights @ posed.astype(weights.dtype)",
            "deform_seconds": deform_seconds, "matmul_seconds": matmul_seconds,
            "deform_over_matmul": deform_seconds / matmul_seconds,
            "max_difference": float(difference)}


# --- one-shot deform, in a child process ----------------------------------------------------

def peak_rss_bytes():
    """Peak resident memory (VmHWM) of this process image.

    Not ``getrusage``'s ``ru_maxrss``: Linux carries that over from the forking parent through
    ``exec``, so a child of this (large) benchmark process would report the parent's peak.
    """
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
    raise RuntimeError("no VmHWM in /proc/self/status")


def reset_peak_rss():
    """Restart the peak count (VmHWM) from the current RSS (Linux 4.0 and later)."""
    with open("/proc/self/clear_refs", "w") as clear_refs:
        clear_refs.write("5")


def oneshot_child(n_points):
    """Run in a fresh interpreter: one ``sd.deform`` of ``n_points``; prints its figures as JSON.

    ``peak_rss_bytes`` is the whole process's peak (interpreter, OpenCL context, program build,
    the points and the result included); ``deform_peak_rss_bytes`` the peak during the deform alone
    (from the RSS it started at, so including the points).
    """
    cage = sd.Cage(*icosphere(SUBDIVISIONS[-1], radius=CAGE_RADIUS))
    posed = twisted(cage.vertices)
    start = time.perf_counter()
    sd.deform(uniform_ball(64, radius=1.0, seed=1), cage, posed, method="mvc", dtype="float32",
              progress=False)  # builds (or loads from the caches) the program
    warmup_seconds = time.perf_counter() - start
    rss_after_warmup = peak_rss_bytes()
    points = uniform_ball(n_points, radius=1.0, seed=0)
    rss_before = peak_rss_bytes()
    reset_peak_rss()
    start = time.perf_counter()
    moved = sd.deform(points, cage, posed, method="mvc", dtype="float32", progress=False)
    seconds = time.perf_counter() - start
    rss_deform = peak_rss_bytes()
    print(json.dumps({"cage_vertices": len(cage.vertices), "points": n_points, "seconds": seconds,
                      "points_per_s": n_points / seconds,
                      "tri_points_per_s": n_points * len(cage.triangles) / seconds,
                      "peak_rss_bytes": max(rss_before, rss_deform), "warmup_seconds": warmup_seconds,
                      "peak_rss_after_warmup_bytes": rss_after_warmup,
                      "peak_rss_before_deform_bytes": rss_before, "deform_peak_rss_bytes": rss_deform,
                      "points_and_result_bytes": points.nbytes + moved.nbytes}))


def bench_oneshot(n_points):
    child = subprocess.run([sys.executable, os.path.abspath(__file__), "--oneshot-child", str(n_points)],
                           check=True, capture_output=True, text=True)
    return json.loads(child.stdout.strip().splitlines()[-1])


# --- report ---------------------------------------------------------------------------------

def targets_report(bind_rows, apply, oneshot):
    """Each target with its measured figure (the worst over the cages for bind) and whether it is met."""
    def worst(implementation, key):
        values = [r[key] for r in bind_rows if r["implementation"] == implementation]
        return None if None in values else min(values)

    measured = {
        "bind_float32_rate": worst("opencl-float32", "tri_points_per_s"),
        "bind_float32_over_vtk": worst("opencl-float32", "over_vtk"),
        "bind_float64_over_vtk": worst("opencl-float64", "over_vtk"),
        "apply_over_numpy_matmul": apply["deform_over_matmul"],
        "oneshot_peak_rss_bytes": oneshot["peak_rss_bytes"],
    }
    at_most = {"apply_over_numpy_matmul", "oneshot_peak_rss_bytes"}
    report = {}
    for name, target in TARGETS.items():
        value = measured[name]
        met = None if value is None else (value <= target if name in at_most else value >= target)
        report[name] = {"target": target, "measured": value, "met": met,
                        "sense": "at most" if name in at_most else "at least"}
    return report


def ratio(value):
    return "-" if value is None else f"{value:.1f}x"


def print_report(result):
    print(f"machine: {result['machine']['cpu']}, {result['machine']['logical_cores']} cores, "
          f"{result['machine']['ram_bytes'] / 2**30:.1f} GiB; device: {result['device']}")
    print(f"{'cage V':>6} {'tris':>5}  {'implementation':<15} {'points':>8} {'seconds':>8} "
          f"{'tri·pt/s':>9} {'/VTK':>6} {'/numpy':>7} {'affine err':>10}  note")
    for row in result["bind"]:
        line = (f"{row['cage_vertices']:>6} {row['cage_triangles']:>5}  {row['implementation']:<15} "
              f"{row['points']:>8} {row['seconds']:>8.3f} {row['tri_points_per_s']:>9.3g} "
              f"{ratio(row['over_vtk']):>6} {ratio(row['over_numpy-float64']):>7} "
              f"{row['affine_max_error']:>10.1e}  {'subset of the points' if row['subset'] else ''}")
        print(line.rstrip())
    apply = result["apply"]
    print(f"\napply, {apply['points']} points x {apply['cage_vertices']} cage vertices "
          f"({apply['weights_dtype']} weights, {apply['weights_bytes'] / 2**30:.2f} GiB): "
          f"Coordinates.deform {apply['deform_seconds']:.3f} s, weights @ posed {apply['matmul_seconds']:.3f} s, "
          f"ratio {apply['deform_over_matmul']:.2f}; bind of those points {apply['bind_seconds']:.1f} s "
          f"({apply['bind_tri_points_per_s']:.3g} tri·pt/s)")
    oneshot = result["oneshot"]
    print(f"one-shot sd.deform, {oneshot['points']} points x {oneshot['cage_vertices']} cage vertices: "
          f"{oneshot['seconds']:.1f} s, {oneshot['points_per_s']:.3g} points/s "
          f"({oneshot['tri_points_per_s']:.3g} tri·pt/s), peak RSS {oneshot['peak_rss_bytes'] / 2**20:.0f} MiB "
          f"(after the {oneshot['warmup_seconds']:.1f} s warm-up {oneshot['peak_rss_after_warmup_bytes'] / 2**20:.0f} MiB, "
          f"before the deform {oneshot['peak_rss_before_deform_bytes'] / 2**20:.0f} MiB, "
          f"during the deform {oneshot['deform_peak_rss_bytes'] / 2**20:.0f} MiB; "
          f"points + result arrays {oneshot['points_and_result_bytes'] / 2**20:.0f} MiB)")
    if result["sources_changed_during_run"]:
        print(f"WARNING: sources changed during the run: {', '.join(result['sources_changed_during_run'])}")
    print(f"load average at start {result['machine']['load_average_at_start'][0]:.2f}, "
          f"at end {result['load_average_at_end'][0]:.2f}")
    print("\ntargets:")
    for name, entry in result["targets"].items():
        state = {True: "met", False: "NOT met", None: "not measured"}[entry["met"]]
        measured = "-" if entry["measured"] is None else f"{entry['measured']:.4g}"
        print(f"  {name}: {entry['sense']} {entry['target']:.3g}, measured {measured}: {state}")


def write_json(result, path):
    """Write atomically: a temporary file beside ``path``, then a rename."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    temporary = f"{path}.tmp"
    with open(temporary, "w") as stream:
        json.dump(result, stream, indent=2)
    os.replace(temporary, path)


def default_json_path():
    stamp = datetime.date.today().isoformat()
    return os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", f"bench_mvc-{stamp}.json")


def parse_arguments():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="smaller sizes, for a smoke run")
    parser.add_argument("--skip-vtk", action="store_true", help="do not time VTK's vtkDeformPointSet")
    parser.add_argument("--json", default=None, help="output file (default benchmarks/results/bench_mvc-<date>.json)")
    parser.add_argument("--oneshot-child", type=int, default=None, help=argparse.SUPPRESS)
    return parser.parse_args()


def main():
    arguments = parse_arguments()
    if arguments.oneshot_child is not None:
        oneshot_child(arguments.oneshot_child)
        return
    sizes = SIZES["quick" if arguments.quick else "full"]
    engine = resolve_device(None)
    with_vtk = not arguments.skip_vtk
    started = datetime.datetime.now().astimezone()
    result = {"benchmark": "bench_mvc", "command": " ".join([os.path.basename(sys.executable)] + sys.argv),
              "started": started.isoformat(timespec="seconds"), "mode": "quick" if arguments.quick else "full",
              "sizes": sizes, "machine": machine_info(), "device": engine.name,
              "versions": versions(engine, with_vtk), "cage_radius": CAGE_RADIUS, "points_radius": 1.0}
    result["bind"] = bench_bind(sizes, with_vtk)
    result["apply"] = bench_apply(sizes["apply"])
    result["oneshot"] = bench_oneshot(sizes["oneshot"])
    result["targets"] = targets_report(result["bind"], result["apply"], result["oneshot"])
    result["elapsed_s"] = (datetime.datetime.now().astimezone() - started).total_seconds()
    result["load_average_at_end"] = os.getloadavg()
    before, after = result["versions"]["spacedeform_sources_sha256"], source_digests()
    result["sources_changed_during_run"] = sorted(name for name in before.keys() | after.keys()
                                                  if before.get(name) != after.get(name))
    print_report(result)
    path = arguments.json or default_json_path()
    write_json(result, path)
    print(f"\nwrote {path}")


if __name__ == "__main__":
    main()
