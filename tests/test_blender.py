"""The Blender add-on (spacedeform.blender): its NumPy-only weights reader and worker here, and the add-on
itself headless in Blender (bpy from PyPI, in the venv that `make test` builds: .venv/blender), each scene
run by that venv's Python in a subprocess and checked here against spacedeform's own results."""
import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

import spacedeform as sd
from spacedeform.blender import jobs, worker
from spacedeform.cli import main
from spacedeform.deformation import binding as binding_format
from spacedeform.cli.blender_addon import ADDON_PACKAGE, write_addon
from spacedeform.datasets import icosphere
from spacedeform.datasets.volumes import fog_sphere
from spacedeform.mesh.queries import inside_cage

ROOT = Path(__file__).resolve().parents[1]
BLENDER_PYTHON = Path(os.environ.get("SPACEDEFORM_BLENDER_PYTHON", ROOT / ".venv" / "blender" / "bin" / "python"))
needs_blender = pytest.mark.skipif(not BLENDER_PYTHON.is_file(),
                                   reason=f"no Blender venv at {BLENDER_PYTHON} (`make test` builds it)")


@pytest.fixture(scope="module")
def bound(tmp_path_factory, engine):
    """Bindings of an icosphere's points (MVC and harmonic) made by the worker, beside the cage."""
    folder = tmp_path_factory.mktemp("bindings")
    cage_vertices, cage_triangles = icosphere(1, 1.3)
    points, _ = icosphere(3, 1.0)
    request = folder / "request.npz"
    np.savez(request, points=points, cage_vertices=cage_vertices, cage_triangles=cage_triangles)
    running = jobs.Worker(sys.executable)
    paths = {"mvc": folder / "mvc.npz", "harmonic": folder / "harmonic.npz"}
    try:
        for method, path in paths.items():
            options = {"resolution": 16} if method == "harmonic" else {}
            reply = running.run("bind", request=str(request), output=str(path), method=method, options=options)
            assert reply["points"] == len(points)
        with pytest.raises(jobs.WorkerError, match="unknown method 'nope'"):
            running.run("bind", request=str(request), output=str(folder / "x.npz"), method="nope")
        assert not (folder / "x.npz").exists()
    finally:
        running.stop()
    return paths, sd.Cage(cage_vertices, cage_triangles), points


@pytest.mark.parametrize("method", ["mvc", "harmonic"])
def test_weights_reader_applies_the_binding_as_spacedeform_does(bound, method, engine):
    paths, cage, points = bound
    weights = jobs.read_weights(str(paths[method]))
    binding = sd.Binding.load(paths[method])
    assert isinstance(binding.coordinates.weights, np.ndarray) == (method == "mvc")     # harmonic's are sparse
    posed = cage.vertices @ np.diag([1.2, 0.9, 1.0]) + [0.1, -0.2, 0.3]
    np.testing.assert_allclose(jobs.deformed_positions(weights, posed), binding.coordinates.deform(posed),
                               atol=1e-6)
    np.testing.assert_allclose(binding.coordinates.deform(cage.vertices), points, atol=2e-4)


def test_weights_reader_refuses_damaged_and_unsupported_files(tmp_path, bound):
    paths, cage, points = bound
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(paths["mvc"].read_bytes()[:500])
    with pytest.raises(jobs.WeightsError, match="unreadable binding file"):
        jobs.read_weights(str(truncated))
    green = tmp_path / "green.npz"
    sd.bind(points, cage, method="green", device="numpy", progress=False).save(green)
    with pytest.raises(jobs.WeightsError, match="green binding"):
        jobs.read_weights(str(green))
    with np.load(paths["harmonic"], allow_pickle=False) as archive:
        arrays = {key: archive[key] for key in archive.files}
    arrays["weights.indices"] = arrays["weights.indices"] + 1000
    np.savez(tmp_path / "damaged.npz", **arrays)
    with pytest.raises(jobs.WeightsError, match="sparse weights are damaged"):
        jobs.read_weights(str(tmp_path / "damaged.npz"))


def test_worker_answers_bad_requests_with_errors():
    replies = []
    worker.serve(["not json\n", json.dumps({"job": "melt"}), json.dumps({"job": "bind", "method": "mvc"})],
                 replies.append)
    errors = [json.loads(reply) for reply in replies]
    assert [reply["ok"] for reply in errors] == [False, False, False]
    assert "not JSON" in errors[0]["error"] and "unknown job 'melt'" in errors[1]["error"]
    assert errors[2]["error"] == "the bind job needs request, output"


def test_worker_without_spacedeform_or_python_is_a_clear_error(tmp_path):
    with pytest.raises(jobs.WorkerError, match="cannot start the spacedeform worker"):
        jobs.Worker(str(tmp_path / "no-python")).run("bind")
    bare = jobs.Worker("/usr/bin/python3")                     # Debian's Python: no spacedeform
    with pytest.raises(jobs.WorkerError, match="stopped with exit status 1"):
        bare.run("bind", request="r.npz", output="b.npz", method="mvc")
    assert bare.process is None



#: Libraries that only some jobs need, imported where they are used: the worker's start (and the CLI's)
#: would pay 0.5 s for them (laspy 0.14, scipy.spatial 0.17, scipy.ndimage 0.11, csgraph 0.08, tqdm 0.03).
DEFERRED_IMPORTS = ("laspy", "scipy.spatial", "scipy.ndimage", "scipy.sparse.csgraph", "tqdm")


def test_worker_and_package_import_without_the_libraries_of_other_jobs():
    script = ("import sys, spacedeform, spacedeform.blender.worker, spacedeform.cli.main; "
              f"print([name for name in {DEFERRED_IMPORTS!r} if name in sys.modules])")
    loaded = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True).stdout
    assert loaded.strip() == "[]"

def test_worker_python_comes_from_the_environment_then_the_config(tmp_path, monkeypatch):
    config = tmp_path / "config.json"
    config.write_text(json.dumps({"python": sys.executable}))
    monkeypatch.setenv(jobs.ENVIRONMENT_VARIABLE, "/opt/other/python")
    assert jobs.worker_python(str(config)) == "/opt/other/python"
    monkeypatch.delenv(jobs.ENVIRONMENT_VARIABLE)
    assert jobs.worker_python(str(config)) == sys.executable
    config.write_text("{not json")
    with pytest.raises(jobs.WorkerError, match="not the add-on's configuration"):
        jobs.worker_python(str(config))


def test_addon_reads_the_binding_format_and_methods_spacedeform_writes():
    assert (jobs.BINDING_FORMAT, jobs.BINDING_VERSION) == (binding_format.FORMAT, binding_format.FORMAT_VERSION)
    assert sorted(jobs.PRODUCT_METHODS) == sorted(name for name, method in sd.METHODS.items()
                                                  if not method.face_weights)


def test_blender_addon_command_writes_an_installable_zip(tmp_path, capsys):
    out = tmp_path / "addon.zip"
    assert main(["blender-addon", str(out)]) == 0
    with zipfile.ZipFile(out) as archive:
        names = sorted(archive.namelist())
        config = json.loads(archive.read(f"{ADDON_PACKAGE}/config.json"))
    assert names == sorted(f"{ADDON_PACKAGE}/{name}" for name in ("__init__.py", "addon.py", "jobs.py", "config.json"))
    assert config == {"python": os.path.abspath(sys.executable)}
    assert main(["blender-addon", "--python", str(tmp_path / "none"), str(tmp_path / "other.zip")]) == 1
    assert "no such interpreter" in capsys.readouterr().err and not (tmp_path / "other.zip").exists()


PRELUDE = """
import json, os, sys
import bpy
import addon_utils, numpy as np
args = json.loads(sys.argv[1])
bpy.ops.preferences.addon_install(filepath=args["zip"])
addon_utils.enable("spacedeform_blender", default_set=True)
bpy.ops.object.select_all(action="SELECT")
bpy.ops.object.delete()
scene = bpy.context.scene

def world(obj, name="position"):
    obj = obj.evaluated_get(bpy.context.evaluated_depsgraph_get())
    data = obj.to_mesh() if obj.type == "MESH" else obj.data
    co = np.empty(3 * len(data.attributes[name].data), np.float32)
    data.attributes[name].data.foreach_get("vector", co)
    m = np.array(obj.matrix_world)
    out = co.reshape(-1, 3).astype(float) @ m[:3, :3].T + m[:3, 3]
    if obj.type == "MESH":
        obj.to_mesh_clear()
    return out

def triangles(obj):
    obj.data.calc_loop_triangles()
    t = np.empty(3 * len(obj.data.loop_triangles), np.int64)
    obj.data.loop_triangles.foreach_get("vertices", t)
    return t.reshape(-1, 3)

def activate(obj):
    for other in bpy.context.selected_objects:
        other.select_set(False)
    obj.select_set(True)
    bpy.context.view_layer.objects.active = obj
"""

ANIMATED_CAGE = PRELUDE + """
bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=3, radius=1.0, location=(0.1, 0.0, 0.0), rotation=(0.3, 0, 0))
ball = bpy.context.active_object; ball.name = "Ball"
bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=2, radius=0.7, location=(0.0, 0.2, 0.1))
bpy.ops.object.convert(target="POINTCLOUD")
cloud = bpy.context.active_object; cloud.name = "Cloud"
bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=1, radius=1.6)
cage = bpy.context.active_object; cage.name = "Cage"
basis = cage.shape_key_add(name="Basis"); bulge = cage.shape_key_add(name="Bulge")
for point in bulge.data:
    if point.co.z > 0.5:
        point.co.z += 0.4
bulge.value = 0.0; bulge.keyframe_insert("value", frame=1); bulge.value = 1.0; bulge.keyframe_insert("value", frame=8)
for frame, location, angle in ((1, (0, 0, 0), 0.0), (8, (0.3, -0.2, 0.1), 0.5)):
    cage.location, cage.rotation_euler = location, (0, 0, angle)
    cage.keyframe_insert("location", frame=frame); cage.keyframe_insert("rotation_euler", frame=frame)
twist = cage.modifiers.new("Twist", "SIMPLE_DEFORM"); twist.angle = 0.0
twist.keyframe_insert("angle", frame=1); twist.angle = 0.4; twist.keyframe_insert("angle", frame=8)
scene.frame_set(1)
out = {"rest": world(ball), "cage_rest": world(cage), "cage_triangles": triangles(cage), "cloud_rest": world(cloud)}
activate(cloud)
bpy.ops.object.spacedeform_bind(cage="Cage", method="mvc")
activate(ball)
try:
    bpy.ops.object.spacedeform_bind(cage="Nowhere")
except RuntimeError as error:
    info = {"missing_cage": str(error)}
bpy.ops.object.spacedeform_bind(cage="Cage", method="mvc")
info["binding_unsaved"] = ball.spacedeform.binding
for frame in range(1, 9):
    scene.frame_set(frame)
    if frame in (3, 8):
        out[f"posed{frame}"], out[f"moved{frame}"] = world(cage), world(ball)
        out[f"cloud{frame}"] = world(cloud)
bpy.ops.ed.undo_push(message="bound and played")
bpy.ops.object.spacedeform_unbind()
bpy.ops.ed.undo_push(message="unbound")       # (headless, operators push no undo step of their own)
info["unbound_binding"] = bpy.data.objects["Ball"].spacedeform.binding
bpy.ops.ed.undo()
scene, ball = bpy.context.scene, bpy.data.objects["Ball"]
info["undone_binding"] = ball.spacedeform.binding
scene.frame_set(3); scene.frame_set(8)
out["moved8_undo"] = world(ball)
blend = os.path.join(args["folder"], "scene.blend")
bpy.ops.wm.save_as_mainfile(filepath=blend)
bpy.ops.wm.open_mainfile(filepath=blend)
scene, ball = bpy.context.scene, bpy.data.objects["Ball"]
info["binding_saved"] = ball.spacedeform.binding
info["binding_saved_exists"] = os.path.isfile(bpy.path.abspath(ball.spacedeform.binding))
scene.frame_set(3)
out["moved3_reload"] = world(ball)
other = os.path.join(args["folder"], "elsewhere", "copy.blend")
os.makedirs(os.path.dirname(other))
bpy.ops.wm.save_as_mainfile(filepath=other)
bpy.ops.wm.open_mainfile(filepath=other)
scene, ball = bpy.context.scene, bpy.data.objects["Ball"]
info["binding_save_as"] = ball.spacedeform.binding
info["binding_save_as_file"] = bpy.path.abspath(ball.spacedeform.binding)
scene.frame_set(2); scene.frame_set(8)
out["moved8_save_as"] = world(ball)
activate(ball)
bpy.ops.object.spacedeform_unbind()
out["unbound"] = world(ball)
scene.frame_set(8)
out["unbound8"] = world(ball)
info["rest_attribute_left"] = "spacedeform_rest" in ball.data.attributes
np.savez(os.path.join(args["folder"], "out.npz"), **out)
print("RESULT " + json.dumps(info))
"""

VOLUME = PRELUDE + """
bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=1, radius=0.9)
cage = bpy.context.active_object; cage.name = "Cage"
for frame, location, scale in ((1, (0, 0, 0), 1.0), (3, (0.15, 0.0, -0.1), 1.2)):
    cage.location, cage.scale = location, (scale, 1.0, 1.0)
    cage.keyframe_insert("location", frame=frame); cage.keyframe_insert("scale", frame=frame)
scene.frame_start, scene.frame_end = 1, 3
volume = bpy.data.volumes.new("Fog"); volume.filepath = args["vdb"]
fog = bpy.data.objects.new("Fog", volume); scene.collection.objects.link(fog)
fog.location = (0.05, 0.0, 0.0)
bpy.ops.wm.save_as_mainfile(filepath=os.path.join(args["folder"], "smoke.blend"))   # the bake goes beside it
scene.frame_set(1)
out = {"cage_rest": world(cage), "cage_triangles": triangles(cage)}
scene.frame_set(3); out["posed3"] = world(cage); scene.frame_set(1)
activate(fog)
bpy.ops.object.spacedeform_bind(cage="Cage")
info = {"filepath": bpy.path.abspath(volume.filepath), "is_sequence": volume.is_sequence,
        "frame_start": volume.frame_start, "frame_duration": volume.frame_duration,
        "files": sorted(os.listdir(bpy.path.abspath(fog.spacedeform.binding)))}
info["folder"] = bpy.path.abspath(fog.spacedeform.binding)
bpy.ops.object.spacedeform_unbind()
info["restored"], info["restored_sequence"] = bpy.path.abspath(volume.filepath), volume.is_sequence
np.savez(os.path.join(args["folder"], "out.npz"), **out)
print("RESULT " + json.dumps(info))
"""

CAGE_AND_HANDLES = PRELUDE + """
bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=2, radius=1.0)
ball = bpy.context.active_object; ball.name = "Ball"
bpy.ops.object.spacedeform_make_cage(vertices=60)
cage = bpy.data.objects["Ball cage"]
out = {"ball": world(ball), "cage_rest": world(cage), "cage_triangles": triangles(cage)}
activate(ball)
bpy.ops.object.spacedeform_bind(cage="Ball cage")
handles = []
for z in (0.9, -0.9):
    bpy.ops.object.empty_add(location=(0, 0, z)); handles.append(bpy.context.active_object)
for handle in handles:
    handle.select_set(True)
bpy.ops.object.spacedeform_pose_by_handles(cage="Ball cage")
handles[0].location.z += 0.3
bpy.context.view_layer.update()
bpy.ops.object.spacedeform_pose_by_handles(cage="Ball cage")
out["handles"] = np.array([h["spacedeform_handle_rest"] for h in handles])
out["targets"] = np.array([h.matrix_world.translation for h in handles])
out["cage_posed"], out["ball_moved"] = world(cage), world(ball)
info = {"keys": [k.name for k in cage.data.shape_keys.key_blocks],
        "handlers": [h.__name__ for h in bpy.app.handlers.frame_change_post + bpy.app.handlers.save_pre],
        "operator_registered": hasattr(bpy.types, "OBJECT_OT_spacedeform_bind")}
addon_utils.disable("spacedeform_blender", default_set=True)
info["after_disable"] = [h.__name__ for h in bpy.app.handlers.frame_change_post + bpy.app.handlers.save_pre]
info["operator_left"] = hasattr(bpy.types, "OBJECT_OT_spacedeform_bind")
np.savez(os.path.join(args["folder"], "out.npz"), **out)
print("RESULT " + json.dumps(info))
"""


ARMATURE_CAGE = PRELUDE + """
bpy.ops.mesh.primitive_cylinder_add(vertices=12, radius=0.3, depth=1.8)
bar = bpy.context.active_object; bar.name = "Bar"
bpy.ops.object.modifier_add(type="SUBSURF")       # more points than the cage's rings
bpy.ops.object.modifier_apply(modifier=bar.modifiers[0].name)
bpy.ops.mesh.primitive_cylinder_add(vertices=8, radius=0.5, depth=2.4)
cage = bpy.context.active_object; cage.name = "Cage"
bpy.ops.object.mode_set(mode="EDIT"); bpy.ops.mesh.loopcut_slide(MESH_OT_loopcut={"number_cuts": 3, "edge_index": 1})
bpy.ops.mesh.quads_convert_to_tris(); bpy.ops.object.mode_set(mode="OBJECT")
armature = bpy.data.objects.new("Rig", bpy.data.armatures.new("Rig")); scene.collection.objects.link(armature)
activate(armature); bpy.ops.object.mode_set(mode="EDIT")
lower = armature.data.edit_bones.new("Lower"); lower.head, lower.tail = (0, 0, -1.2), (0, 0, 0)
upper = armature.data.edit_bones.new("Upper"); upper.head, upper.tail = (0, 0, 0), (0, 0, 1.2)
upper.parent = lower; upper.use_connect = True
bpy.ops.object.mode_set(mode="OBJECT")
groups = {name: cage.vertex_groups.new(name=name) for name in ("Lower", "Upper")}
for vertex in cage.data.vertices:          # a soft elbow: weights blend over the middle of the cage
    t = min(1.0, max(0.0, (vertex.co.z + 0.4) / 0.8))
    groups["Lower"].add([vertex.index], 1.0 - t, "REPLACE"); groups["Upper"].add([vertex.index], t, "REPLACE")
rig = cage.modifiers.new("Armature", "ARMATURE"); rig.object = armature
bone = armature.pose.bones["Upper"]; bone.rotation_mode = "XYZ"
bone.rotation_euler = (0, 0, 0); bone.keyframe_insert("rotation_euler", frame=1)
bone.rotation_euler = (0.7, 0, 0); bone.keyframe_insert("rotation_euler", frame=6)
scene.frame_set(1)
out = {"rest": world(bar), "cage_rest": world(cage), "cage_triangles": triangles(cage)}
activate(bar)
bpy.ops.object.spacedeform_bind(cage="Cage", method="mvc")
for frame in range(1, 7):
    scene.frame_set(frame)
    if frame in (4, 6):
        out[f"posed{frame}"], out[f"moved{frame}"] = world(cage), world(bar)
np.savez(os.path.join(args["folder"], "out.npz"), **out)
print("RESULT " + json.dumps({"bones": [b.name for b in armature.pose.bones]}))
"""


def run_in_blender(script, folder, **args):
    """Run ``script`` with the Blender venv's Python (the add-on installed from a fresh zip into a
    scratch user folder); returns its RESULT JSON and the arrays it saved."""
    write_addon(folder / "addon.zip")
    env = {k: v for k, v in os.environ.items() if k != jobs.ENVIRONMENT_VARIABLE}
    env["BLENDER_USER_RESOURCES"] = str(folder / "blender-user")
    done = subprocess.run([str(BLENDER_PYTHON), "-c", script,
                           json.dumps(dict(args, zip=str(folder / "addon.zip"), folder=str(folder)))],
                          capture_output=True, text=True, env=env, timeout=300)
    lines = [line for line in done.stdout.splitlines() if line.startswith("RESULT ")]
    assert done.returncode == 0 and lines, f"Blender script failed:\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}"
    with np.load(folder / "out.npz", allow_pickle=False) as arrays:
        return json.loads(lines[-1][len("RESULT "):]), {key: arrays[key] for key in arrays.files}


@needs_blender
def test_bound_mesh_and_cloud_follow_the_evaluated_cage_through_undo_save_and_reload(tmp_path, engine):
    info, out = run_in_blender(ANIMATED_CAGE, tmp_path)
    assert "no object named 'Nowhere'" in info["missing_cage"]
    cage = sd.Cage(out["cage_rest"], out["cage_triangles"])
    for frame in (3, 8):
        expected = sd.deform(out["rest"], cage, out[f"posed{frame}"], method="mvc", device=engine, progress=False)
        assert np.abs(expected - out["rest"]).max() > 0.1                  # the cage did move the ball
        np.testing.assert_allclose(out[f"moved{frame}"], expected, atol=2e-4)
        expected = sd.deform(out["cloud_rest"], cage, out[f"posed{frame}"], method="mvc", device=engine,
                             progress=False)
        np.testing.assert_allclose(out[f"cloud{frame}"], expected, atol=2e-4)
    assert info["unbound_binding"] == "" and info["undone_binding"] == info["binding_unsaved"]
    np.testing.assert_allclose(out["moved8_undo"], out["moved8"], atol=1e-6)
    assert info["binding_saved"].startswith("//scene_spacedeform/") and info["binding_saved_exists"]
    np.testing.assert_allclose(out["moved3_reload"], out["moved3"], atol=1e-6)
    assert info["binding_save_as"].startswith("//copy_spacedeform/")
    assert info["binding_save_as_file"].startswith(str(tmp_path / "elsewhere" / "copy_spacedeform"))
    assert os.path.isfile(info["binding_save_as_file"])
    np.testing.assert_allclose(out["moved8_save_as"], out["moved8"], atol=1e-6)
    np.testing.assert_allclose(out["unbound"], out["rest"], atol=1e-6)
    np.testing.assert_allclose(out["unbound8"], out["rest"], atol=1e-6)     # no longer follows the cage
    assert not info["rest_attribute_left"]


@needs_blender
def test_bound_mesh_follows_a_cage_posed_by_an_armature(tmp_path, engine):
    """A cage deformed by an Armature modifier (a two-bone chain keyframed to bend at the elbow)."""
    info, out = run_in_blender(ARMATURE_CAGE, tmp_path)
    assert info["bones"] == ["Lower", "Upper"]
    cage = sd.Cage(out["cage_rest"], out["cage_triangles"])
    for frame in (4, 6):
        assert np.abs(out[f"posed{frame}"] - out["cage_rest"]).max() > 0.3      # the bones did bend the cage
        expected = sd.deform(out["rest"], cage, out[f"posed{frame}"], method="mvc", device=engine, progress=False)
        np.testing.assert_allclose(out[f"moved{frame}"], expected, atol=2e-4)
    assert out["moved6"][:, 1].min() < out["rest"][:, 1].min() - 0.2            # the bar bent with it


@needs_blender
def test_volume_is_baked_into_a_vdb_sequence(tmp_path, engine):
    source = tmp_path / "fog.vdb"
    sd.write(source, sd.Volume([fog_sphere(radius=0.6, voxel_size=0.1)]))
    info, out = run_in_blender(VOLUME, tmp_path, vdb=str(source))
    assert info["files"] == ["fog_0001.vdb", "fog_0002.vdb", "fog_0003.vdb"]
    assert info["is_sequence"] and (info["frame_start"], info["frame_duration"]) == (1, 3)
    assert info["filepath"] == os.path.join(info["folder"], "fog_0001.vdb")
    assert os.path.dirname(info["folder"]) == str(tmp_path / "smoke_spacedeform")
    assert info["restored"] == str(source) and not info["restored_sequence"]
    offset = np.array([0.05, 0.0, 0.0])               # the volume object's location: the cage in its space
    cage = sd.Cage(out["cage_rest"] - offset, out["cage_triangles"])
    expected = sd.deform(sd.read(source), cage, out["posed3"] - offset, device=engine, progress=False).grids[0]
    baked = sd.read(os.path.join(info["folder"], "fog_0003.vdb")).grids[0]
    lo = np.array(expected.evalActiveVoxelBoundingBox()[0]) - 2
    dense = [np.zeros((24, 24, 24), np.float32) for _ in range(2)]
    expected.copyToArray(dense[0], ijk=tuple(int(v) for v in lo))
    baked.copyToArray(dense[1], ijk=tuple(int(v) for v in lo))
    assert dense[0].max() > 0.5
    np.testing.assert_allclose(dense[1], dense[0], atol=1e-5)


@needs_blender
def test_make_cage_pose_by_handles_then_disable(tmp_path, engine):
    info, out = run_in_blender(CAGE_AND_HANDLES, tmp_path)
    assert info["keys"] == ["Basis", "spacedeform pose"]
    assert info["handlers"] == ["on_frame", "on_save"] and info["after_disable"] == []
    assert info["operator_registered"] and not info["operator_left"]
    cage = sd.Cage(out["cage_rest"], out["cage_triangles"])
    assert 30 <= len(cage.vertices) <= 120 and inside_cage(out["ball"], cage).all()
    posed = sd.CagePoser(cage, out["handles"]).solve(out["targets"])
    np.testing.assert_allclose(out["cage_posed"], posed, atol=1e-4)
    expected = sd.deform(out["ball"], cage, posed, device=engine, progress=False)
    np.testing.assert_allclose(out["ball_moved"], expected, atol=2e-4)
    assert out["ball_moved"][:, 2].max() > out["ball"][:, 2].max() + 0.1
