"""The Blender add-on against Blender's Mesh Deform (precision 5), same scene, same run: bind time and
time per frame.

    python benchmarks/bench_blender.py [--subdivisions 7] [--frames 50] [--repeats 3] [--json PATH]

Scene: an icosphere mesh (Blender's 7 subdivisions: 40,962 vertices) inside a 42-vertex icosphere cage whose
vertices move by a keyframed shape key (a rotation, a stretch and a shift; Mesh Deform follows a
cage's vertices, not its object transform). The add-on (installed from the zip that
``spacedeform blender-addon`` writes) binds a copy with MVC and with harmonic coordinates (resolution 32);
Mesh Deform binds another copy at precision 5. Bind: the operator's wall time; the add-on's first
bind of the session ("cold": its worker still starting, imports and OpenCL context) apart from the
others (best of --repeats). Per frame: ``scene.frame_set`` and the evaluated mesh, the median of --frames
frames, with only one of the three meshes in the scene (the cage's animation alone timed too); the three are
timed in turn, --repeats rounds, the best round of each kept. Run in the Blender venv
that ``make test`` builds (.venv/blender); a table is printed and JSON written to benchmarks/results/.
"""
import argparse
import datetime
import json
import os
import subprocess
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_mvc import machine_info, versions, write_json  # noqa: E402

from spacedeform.backend.engine import resolve_device  # noqa: E402
from spacedeform.cli.blender_addon import write_addon  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BLENDER_PYTHON = os.environ.get("SPACEDEFORM_BLENDER_PYTHON", os.path.join(ROOT, ".venv", "blender", "bin", "python"))

SCENE = r"""
import json, sys, time
import bpy
import addon_utils, numpy as np
args = json.loads(sys.argv[1])
start = time.perf_counter()
bpy.ops.preferences.addon_install(filepath=args["zip"])
addon_utils.enable("spacedeform_blender", default_set=True)
registered = time.perf_counter() - start
bpy.ops.object.select_all(action="SELECT"); bpy.ops.object.delete()
scene = bpy.context.scene

def activate(obj):
    for other in bpy.context.selected_objects:
        other.select_set(False)
    obj.select_set(True)
    bpy.context.view_layer.objects.active = obj

def best(function, repeats):
    times = []
    for _ in range(repeats):
        t = time.perf_counter(); function(); times.append(time.perf_counter() - t)
    return min(times)

def positions(obj):
    data = obj.evaluated_get(bpy.context.evaluated_depsgraph_get()).data
    co = np.empty(3 * len(data.vertices), np.float32)
    data.attributes["position"].data.foreach_get("vector", co)
    return co.reshape(-1, 3)

def per_frame(obj):        # the median frame: load spikes of other processes left out
    scene.frame_set(1); positions(obj)
    times = []
    for frame in range(2, args["frames"] + 2):
        t = time.perf_counter()
        scene.frame_set(frame)
        positions(obj)
        times.append(time.perf_counter() - t)
    return float(np.median(times))

bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=2, radius=1.3)
cage = bpy.context.active_object; cage.name = "Cage"; cage.display_type = "WIRE"
end = args["frames"] + 1
# the cage moves by a shape key (Mesh Deform follows the cage's vertices, not its object transform)
cage.shape_key_add(name="Basis"); key = cage.shape_key_add(name="Pose")
c, s_ = np.cos(0.6), np.sin(0.6)
turn = np.array([[c, -s_, 0], [s_, c, 0], [0, 0, 1]]) @ np.diag([1.25, 1.0, 1.0])
for point in key.data:
    point.co = turn @ np.array(point.co) + np.array([0.2, -0.1, 0.1])
key.value = 0.0; key.keyframe_insert("value", frame=1); key.value = 1.0; key.keyframe_insert("value", frame=end)
scene.frame_start, scene.frame_end = 1, end
meshes = {}
for name in ("mvc", "harmonic", "meshdeform"):
    bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=args["subdivisions"], radius=1.0)
    meshes[name] = bpy.context.active_object; meshes[name].name = name
vertices = len(meshes["mvc"].data.vertices)
scene.frame_set(1)
result = {"bpy": bpy.app.version_string, "vertices": vertices, "cage_vertices": len(cage.data.vertices),
          "register_s": registered, "frames": args["frames"]}

def bind(name, **options):
    activate(meshes[name])
    bpy.ops.object.spacedeform_bind(cage="Cage", **options)

t = time.perf_counter(); bind("mvc"); result["mvc_bind_cold_s"] = time.perf_counter() - t
result["mvc_bind_s"] = best(lambda: bind("mvc"), args["repeats"])
result["harmonic_bind_s"] = best(lambda: bind("harmonic", method="harmonic", resolution=32), args["repeats"])
modifier = meshes["meshdeform"].modifiers.new("MeshDeform", "MESH_DEFORM")
modifier.object, modifier.precision = cage, 5

def meshdeform_bind():
    activate(meshes["meshdeform"])
    if modifier.is_bound:
        bpy.ops.object.meshdeform_bind(modifier="MeshDeform")      # (the same operator unbinds)
    bpy.ops.object.meshdeform_bind(modifier="MeshDeform")
    positions(meshes["meshdeform"])
    assert modifier.is_bound

result["meshdeform_bind_s"] = best(meshdeform_bind, args["repeats"])
rest = positions(meshes["meshdeform"])
scene.frame_set(end)
ours, theirs = positions(meshes["mvc"]), positions(meshes["meshdeform"])
result["mvc_vs_meshdeform_max_distance"] = float(np.abs(ours - theirs).max())
result["mvc_vs_meshdeform_mean_distance"] = float(np.linalg.norm(ours - theirs, axis=1).mean())
result["largest_displacement"] = float(np.linalg.norm(theirs - rest, axis=1).max())

home = bpy.context.collection      # where the primitives were added

def only(name):      # only name's mesh in the scene; the others, bindings and modifier intact, out of it
    scene.frame_set(1)
    for other, obj in meshes.items():
        obj.use_fake_user = True
        if (other == name) != (obj.name in home.objects):
            (home.objects.link if other == name else home.objects.unlink)(obj)

only(None); result["cage_only_frame_s"] = per_frame(cage)
for name in meshes:                  # rounds interleaved, the best of each kept
    result[f"{name}_frame_s"] = float("inf")
for _ in range(args["repeats"]):
    for name in meshes:
        only(name)
        result[f"{name}_frame_s"] = min(result[f"{name}_frame_s"], per_frame(meshes[name]))
print("RESULT " + json.dumps(result))
"""


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--subdivisions", type=int, default=7,
                        help="of the icosphere mesh, as Blender counts them (7: 40,962 vertices)")
    parser.add_argument("--frames", type=int, default=50)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    if not os.path.isfile(BLENDER_PYTHON):
        sys.exit(f"no Blender venv at {BLENDER_PYTHON}: run `make blender-venv` (or set SPACEDEFORM_BLENDER_PYTHON)")
    engine = resolve_device(None)
    with tempfile.TemporaryDirectory() as folder:
        write_addon(os.path.join(folder, "addon.zip"))
        env = dict(os.environ, BLENDER_USER_RESOURCES=os.path.join(folder, "user"))
        done = subprocess.run([BLENDER_PYTHON, "-c", SCENE, json.dumps(dict(vars(args), zip=os.path.join(folder, "addon.zip")))],
                              capture_output=True, text=True, env=env)
    lines = [line for line in done.stdout.splitlines() if line.startswith("RESULT ")]
    if done.returncode or not lines:
        sys.exit(f"the Blender run failed:\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}")
    figures = json.loads(lines[-1][len("RESULT "):])
    figures["meshdeform_bind_over_mvc"] = figures["meshdeform_bind_s"] / figures["mvc_bind_s"]
    figures["meshdeform_bind_over_mvc_cold"] = figures["meshdeform_bind_s"] / figures["mvc_bind_cold_s"]
    figures["meshdeform_bind_over_harmonic"] = figures["meshdeform_bind_s"] / figures["harmonic_bind_s"]
    figures["meshdeform_frame_over_mvc"] = figures["meshdeform_frame_s"] / figures["mvc_frame_s"]
    figures["meshdeform_frame_over_harmonic"] = figures["meshdeform_frame_s"] / figures["harmonic_frame_s"]
    print(f"Blender {figures['bpy']}, device {engine.name}; {figures['vertices']:,}-vertex mesh, "
          f"{figures['cage_vertices']}-vertex cage, {args.frames} frames, best of {args.repeats}")
    print(f"{'deformer':28} {'bind s':>8} {'MD ÷':>7} {'frame ms':>9} {'MD ÷':>7}")
    rows = (("spacedeform mvc (cold)", figures["mvc_bind_cold_s"], figures["meshdeform_bind_over_mvc_cold"], None, None),
            ("spacedeform mvc", figures["mvc_bind_s"], figures["meshdeform_bind_over_mvc"], figures["mvc_frame_s"],
             figures["meshdeform_frame_over_mvc"]),
            ("spacedeform harmonic 32", figures["harmonic_bind_s"], figures["meshdeform_bind_over_harmonic"],
             figures["harmonic_frame_s"], figures["meshdeform_frame_over_harmonic"]),
            ("Mesh Deform precision 5", figures["meshdeform_bind_s"], 1.0, figures["meshdeform_frame_s"], 1.0),
            ("cage animation alone", None, None, figures["cage_only_frame_s"], None))
    for name, bind_s, bind_ratio, frame_s, frame_ratio in rows:
        cells = [f"{bind_s:8.3f}" if bind_s else f"{'':8}", f"{bind_ratio:7.1f}" if bind_ratio else f"{'':7}",
                 f"{frame_s * 1e3:9.2f}" if frame_s else f"{'':9}", f"{frame_ratio:7.2f}" if frame_ratio else f"{'':7}"]
        print(f"{name:28} " + " ".join(cells))
    print(f"MVC against Mesh Deform at the last frame: {figures['mvc_vs_meshdeform_max_distance']:.4f} at most, "
          f"{figures['mvc_vs_meshdeform_mean_distance']:.4f} on average, the largest displacement being "
          f"{figures['largest_displacement']:.3f} (radius 1; different coordinates)")
    bind_met = figures["meshdeform_bind_over_mvc"] >= 10
    frame_met = figures["meshdeform_frame_over_mvc"] >= 1
    print(f"targets: bind >= 10x faster than Mesh Deform: {'met' if bind_met else 'NOT met'} "
          f"({figures['meshdeform_bind_over_mvc']:.1f}x warm, {figures['meshdeform_bind_over_mvc_cold']:.1f}x cold); "
          f"per frame no worse: {'met' if frame_met else 'NOT met'} ({figures['meshdeform_frame_over_mvc']:.2f}x)")
    result = {"benchmark": "bench_blender", "started": datetime.datetime.now().isoformat(timespec="seconds"),
              "machine": machine_info(), "device": engine.name,
              "versions": dict(versions(engine, False), bpy=figures["bpy"]), "arguments": vars(args),
              "figures": figures, "targets": {"bind_10x": bind_met, "frame_no_worse": frame_met}}
    path = args.json or os.path.join(ROOT, "benchmarks", "results", f"bench_blender-{datetime.date.today().isoformat()}.json")
    write_json(result, path)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
