"""The add-on inside Blender: per-object settings, the operators, the frame-change and save handlers.

Implementation notes: ``docs/guide/implementation.md``.
"""
import atexit
import os
import shutil
import sys
import tempfile
import uuid

import bpy
import numpy as np

from .jobs import WorkerError, deformed_positions, read_weights, stop_workers, worker

REST = "spacedeform_rest"
POSE_KEY = "spacedeform pose"
HANDLE_REST = "spacedeform_handle_rest"
CONFIG = os.path.join(os.path.dirname(__file__), "config.json")
METHOD_ITEMS = [("mvc", "Mean value", "Mean value coordinates (Ju, Schaefer, Warren 2005)"),
                ("harmonic", "Harmonic", "Harmonic coordinates (Joshi et al. 2007)"),
                ("pmvc", "Positive mean value", "Positive mean value coordinates (Lipman et al. 2007)")]
ENERGY_ITEMS = [(name, name.replace("_", " ").capitalize(), "") for name in
                ("arap", "smooth_rotations", "volume_arap", "laplacian")]

_weights = {}       # absolute path -> (mtime_ns, weights, storage of the deformed positions)
_reported = set()   # (object, message) printed once by the frame handler
_session = {}       # "folder": this session's temporary folder for unsaved files


# Blender's properties (class annotations; made here so that no annotation holds a string literal)
CAGE_OBJECT = bpy.props.PointerProperty(type=bpy.types.Object, name="Cage")
BINDING_FILE = bpy.props.StringProperty(name="Binding", subtype="FILE_PATH",
                                        description="The binding file (a volume: its cached sequence's folder)")
METHOD_NAME = bpy.props.StringProperty(name="Method")
REST_VOLUME = bpy.props.StringProperty(name="Rest volume", subtype="FILE_PATH")
CAGE_NAME = bpy.props.StringProperty(name="Cage", description="Name of the cage object (a closed mesh)")
METHOD = bpy.props.EnumProperty(name="Method", items=METHOD_ITEMS, default="mvc")
RESOLUTION = bpy.props.IntProperty(name="Resolution", default=0, min=0,
                                   description="harmonic: grid cells along the cage's longest side; pmvc: "
                                               "cube-map pixels per side (0: the method's default)")
VERTICES = bpy.props.IntProperty(name="Vertices", default=200, min=4, description="About how many vertices")
MARGIN = bpy.props.FloatProperty(name="Margin", default=0.0, min=0.0,
                                 description="Smallest distance to the cage (0: 0.25 % of the diagonal)")
ENERGY = bpy.props.EnumProperty(name="Energy", items=ENERGY_ITEMS, default="arap")


class SpacedeformSettings(bpy.types.PropertyGroup):
    cage: CAGE_OBJECT
    binding: BINDING_FILE
    method: METHOD_NAME
    rest_filepath: REST_VOLUME


def _world(matrix, points):
    matrix = np.array(matrix, dtype=np.float64)
    return points @ matrix[:3, :3].T + matrix[:3, 3]


def _local(matrix, points):
    return _world(matrix.inverted(), points)


def _attribute(data, name):
    values = np.empty(3 * len(data.attributes[name].data), dtype=np.float32)
    data.attributes[name].data.foreach_get("vector", values)
    return values.reshape(-1, 3).astype(np.float64)


def _set_positions(data, positions):
    data.attributes["position"].data.foreach_set("vector", np.ascontiguousarray(positions, np.float32).ravel())
    data.update() if hasattr(data, "update") else data.update_tag()


def cage_shape(cage, depsgraph):
    """The cage object's evaluated vertices ``(V, 3)`` in world space and its triangles ``(m, 3)``."""
    evaluated = cage.evaluated_get(depsgraph)
    mesh = evaluated.to_mesh()
    try:
        vertices = np.empty(3 * len(mesh.vertices), dtype=np.float32)
        mesh.vertices.foreach_get("co", vertices)
        triangles = np.empty(3 * len(mesh.loop_triangles), dtype=np.int64)
        mesh.loop_triangles.foreach_get("vertices", triangles)
    finally:
        evaluated.to_mesh_clear()
    return _world(evaluated.matrix_world, vertices.reshape(-1, 3).astype(np.float64)), triangles.reshape(-1, 3)


def _folder():
    """Where this file's bindings go: beside the saved ``.blend``, else the session's temporary folder."""
    if bpy.data.filepath:
        folder = os.path.splitext(bpy.data.filepath)[0] + "_spacedeform"
    else:
        if "folder" not in _session:
            _session["folder"] = tempfile.mkdtemp(prefix="spacedeform-blender-")
        folder = _session["folder"]
    os.makedirs(folder, exist_ok=True)
    return folder


@atexit.register
def _remove_session_folder():
    """The temporary folder of unsaved files' bindings goes with the session (saving copied what the
    saved files need beside them)."""
    if "folder" in _session:
        shutil.rmtree(_session.pop("folder"), ignore_errors=True)


def _stored(path):
    """``path`` as stored in a setting: relative to the ``.blend`` (``//...``) when it is saved."""
    return bpy.path.relpath(path) if bpy.data.filepath else path


def _request(folder, **arrays):
    path = os.path.join(folder, f".request-{uuid.uuid4().hex}.npz")
    np.savez(path, **arrays)
    return path


def _run(job, folder, arrays, **fields):
    """Run ``job`` in the worker with ``arrays`` as its request file (removed afterwards)."""
    request = _request(folder, **arrays)
    try:
        return worker(CONFIG).run(job, request=request, **fields)
    finally:
        os.remove(request)


def _cage_object(name, obj):
    cage = bpy.data.objects.get(name)
    if cage is None:
        raise ValueError(f"no object named {name!r} to use as the cage")
    if cage.type != "MESH":
        raise ValueError(f"the cage {name!r} is a {cage.type.lower()} object, not a mesh")
    if cage == obj:
        raise ValueError(f"{name!r} cannot be its own cage")
    return cage


def weights_of(obj):
    """The bound object's weights (:func:`read_weights`, read again when the file changes) and the
    storage its deformed positions are written to."""
    path = bpy.path.abspath(obj.spacedeform.binding)
    try:
        stamp = os.stat(path).st_mtime_ns
    except OSError:
        raise ValueError(f"its binding file {path} is missing (bind it again)")
    if _weights.get(path, (None,))[0] != stamp:
        weights = read_weights(path)
        _weights[path] = (stamp, weights, np.empty((len(weights), 3), dtype=weights.dtype))
    return _weights[path][1:]


def deform_object(obj, depsgraph):
    """Move ``obj``'s points by its cage's evaluated pose (``weights @ posed``)."""
    weights, storage = weights_of(obj)
    rows, columns = weights.shape
    posed, _ = cage_shape(obj.spacedeform.cage, depsgraph)
    if len(posed) != columns:
        raise ValueError(f"its cage {obj.spacedeform.cage.name!r} has {len(posed)} vertices now and {columns} when bound")
    count = len(obj.data.attributes["position"].data)
    if count != rows:
        raise ValueError(f"it has {count} points now and {rows} when bound (unbind and bind it again)")
    inverse = np.array(obj.evaluated_get(depsgraph).matrix_world.inverted(), dtype=np.float64)
    # into the object's space: W (P A^T) + b = A (W P) + b, so only the cage's vertices are transformed
    moved = deformed_positions(weights, posed @ inverse[:3, :3].T, out=storage)
    moved += inverse[:3, 3].astype(moved.dtype)
    _set_positions(obj.data, moved)


def bound_objects(scene):
    """The scene's objects whose points follow a cage."""
    return [obj for obj in scene.objects
            if obj.type in ("MESH", "POINTCLOUD") and obj.spacedeform.cage and obj.spacedeform.binding]


@bpy.app.handlers.persistent
def on_frame(scene, depsgraph=None):
    """``frame_change_post``: every bound object follows its cage; a failing one is reported once."""
    depsgraph = depsgraph or bpy.context.evaluated_depsgraph_get()
    for obj in bound_objects(scene):
        try:
            deform_object(obj, depsgraph)
        except (WorkerError, ValueError) as error:
            if (obj.name, str(error)) not in _reported:
                _reported.add((obj.name, str(error)))
                print(f"spacedeform: {obj.name}: {error}", file=sys.stderr)


@bpy.app.handlers.persistent
def on_save(filepath, *_):
    """``save_pre``: bindings (and volume caches) not yet beside the ``.blend`` being written (an unsaved
    file's, or the old location's on *Save As*) are copied there and stored relative to it."""
    if not isinstance(filepath, str):
        return
    folder = os.path.splitext(filepath)[0] + "_spacedeform"
    for obj in bpy.data.objects:
        if not obj.spacedeform.binding:
            continue
        path = os.path.normpath(bpy.path.abspath(obj.spacedeform.binding))
        target = os.path.join(folder, os.path.basename(path))
        if os.path.dirname(path) != os.path.normpath(folder):
            if not os.path.exists(path):
                continue                                   # (reported by the frame handler)
            os.makedirs(folder, exist_ok=True)
            (shutil.copytree(path, target, dirs_exist_ok=True) if os.path.isdir(path) else shutil.copy2(path, target))
        stored = "//" + os.path.relpath(target, os.path.dirname(filepath))
        obj.spacedeform.binding = stored
        if obj.type == "VOLUME":
            obj.data.filepath = stored + "/" + os.path.basename(obj.data.filepath)


def _rest_points(obj):
    data = obj.data
    if REST not in data.attributes:
        if getattr(data, "shape_keys", None) is not None:
            raise ValueError(f"{obj.name!r} has shape keys, which would override the deformed positions")
        data.attributes.new(REST, "FLOAT_VECTOR", "POINT")
        rest = _attribute(data, "position")
        data.attributes[REST].data.foreach_set("vector", rest.astype(np.float32).ravel())
    return _attribute(data, REST)


def _options(method, resolution):
    return {"resolution": int(resolution)} if resolution and method != "mvc" else {}


def bind_points(context, obj, cage, method, resolution):
    """Bind a mesh's or point cloud's points to the cage (module docstring)."""
    depsgraph = context.evaluated_depsgraph_get()
    vertices, triangles = cage_shape(cage, depsgraph)
    points = _world(obj.matrix_world, _rest_points(obj))
    folder = _folder()
    path = os.path.join(folder, f"{bpy.path.clean_name(obj.name)}-{uuid.uuid4().hex[:8]}.npz")
    reply = _run("bind", folder, {"points": points, "cage_vertices": vertices, "cage_triangles": triangles},
                 output=path, method=method, options=_options(method, resolution))
    settings = obj.spacedeform
    settings.cage, settings.binding, settings.method = cage, _stored(path), method
    deform_object(obj, depsgraph)
    return reply


def bake_volume(context, obj, cage, method, resolution):
    """Deform the volume object's VDB for every frame of the scene into a cached sequence (the cage's
    poses taken in the volume's own space) and point the object at it."""
    scene, volume = context.scene, obj.data
    source = bpy.path.abspath(obj.spacedeform.rest_filepath or volume.filepath)
    if not os.path.isfile(source):
        raise ValueError(f"the volume {obj.name!r} has no .vdb file on disk ({source or 'none'})")
    if volume.is_sequence and not obj.spacedeform.rest_filepath:
        raise ValueError(f"the volume {obj.name!r} is already a sequence: spacedeform bakes a single .vdb")
    current = scene.frame_current
    rest, triangles = cage_shape(cage, context.evaluated_depsgraph_get())
    rest = _local(obj.matrix_world, rest)   # the cage in the volume's space (its .vdb's), by each frame's transform
    frames = list(range(scene.frame_start, scene.frame_end + 1))
    poses = []
    for frame in frames:
        scene.frame_set(frame)
        poses.append(_local(obj.matrix_world, cage_shape(cage, context.evaluated_depsgraph_get())[0]))
    scene.frame_set(current)
    folder = os.path.join(_folder(), f"{bpy.path.clean_name(obj.name)}-{uuid.uuid4().hex[:8]}")
    os.makedirs(folder)
    stem = os.path.splitext(os.path.basename(source))[0]
    reply = _run("volume", folder, {"cage_vertices": rest, "cage_triangles": triangles,
                                    "poses": np.array(poses), "frames": np.array(frames)},
                 input=source, pattern=os.path.join(folder, stem + "_%04d.vdb"), method=method,
                 options=_options(method, resolution))
    settings = obj.spacedeform
    settings.rest_filepath = settings.rest_filepath or volume.filepath
    settings.cage, settings.binding, settings.method = cage, _stored(folder), method
    volume.filepath = _stored(reply["files"][0])
    volume.is_sequence, volume.frame_start, volume.frame_duration = True, frames[0], len(frames)
    volume.sequence_mode = "CLIP"
    return reply


def unbind(obj):
    """Restore ``obj``'s rest shape (or a volume's original file) and forget its binding."""
    settings = obj.spacedeform
    if obj.type == "VOLUME":
        if settings.rest_filepath:
            obj.data.is_sequence, obj.data.filepath = False, settings.rest_filepath
    elif REST in obj.data.attributes:
        _set_positions(obj.data, _attribute(obj.data, REST))
        obj.data.attributes.remove(obj.data.attributes[REST])
    settings.cage, settings.binding, settings.method, settings.rest_filepath = None, "", "", ""


class _Operator:
    bl_options = {"REGISTER", "UNDO"}
    #: The types of active object the operator works on (None: any, or none).
    kinds = None

    @classmethod
    def poll(cls, context):
        return cls.kinds is None or (context.active_object is not None and context.active_object.type in cls.kinds)

    def invoke_job(self, work):
        try:
            message = work()
        except (WorkerError, ValueError, OSError) as error:
            self.report({"ERROR"}, str(error))
            return {"CANCELLED"}
        self.report({"INFO"}, message)
        return {"FINISHED"}


class OBJECT_OT_spacedeform_bind(_Operator, bpy.types.Operator):
    """Bind the active mesh, point cloud or volume to a cage object (spacedeform's coordinates)"""
    bl_idname = "object.spacedeform_bind"
    bl_label = "Bind to cage (spacedeform)"

    kinds = ("MESH", "POINTCLOUD", "VOLUME")
    cage: CAGE_NAME
    method: METHOD
    resolution: RESOLUTION

    def execute(self, context):
        obj = context.active_object

        def work():
            cage = _cage_object(self.cage, obj)
            if obj.type == "VOLUME":
                reply = bake_volume(context, obj, cage, self.method, self.resolution)
                return f"baked {len(reply['files'])} frames of {obj.name} in {reply['seconds']:.2f} s"
            reply = bind_points(context, obj, cage, self.method, self.resolution)
            return f"bound {reply['points']} points of {obj.name} to {cage.name} in {reply['seconds']:.2f} s"
        return self.invoke_job(work)


class OBJECT_OT_spacedeform_unbind(_Operator, bpy.types.Operator):
    """Restore the active object's rest shape and remove its spacedeform binding"""
    bl_idname = "object.spacedeform_unbind"
    bl_label = "Unbind (spacedeform)"

    @classmethod
    def poll(cls, context):
        return context.active_object is not None and bool(context.active_object.spacedeform.binding)

    def execute(self, context):
        unbind(context.active_object)
        return {"FINISHED"}


class OBJECT_OT_spacedeform_make_cage(_Operator, bpy.types.Operator):
    """Add a cage object enclosing the active mesh or point cloud (spacedeform.make_cage)"""
    bl_idname = "object.spacedeform_make_cage"
    bl_label = "Make cage (spacedeform)"

    kinds = ("MESH", "POINTCLOUD")
    vertices: VERTICES
    margin: MARGIN

    def execute(self, context):
        obj = context.active_object

        def work():
            points = _world(obj.matrix_world, _attribute(obj.data, REST if REST in obj.data.attributes
                                                         else "position"))
            arrays = {"points": points}
            if obj.type == "MESH":
                obj.data.calc_loop_triangles()
                triangles = np.empty(3 * len(obj.data.loop_triangles), dtype=np.int64)
                obj.data.loop_triangles.foreach_get("vertices", triangles)
                arrays["triangles"] = triangles.reshape(-1, 3)
            folder = _folder()
            output = os.path.join(folder, f".cage-{uuid.uuid4().hex}.npz")
            reply = _run("cage", folder, arrays, output=output, vertices=self.vertices,
                         margin=self.margin or None)
            with np.load(output, allow_pickle=False) as made:
                vertices, triangles = made["vertices"], made["triangles"]
            os.remove(output)
            mesh = bpy.data.meshes.new(f"{obj.name} cage")
            mesh.from_pydata(vertices.tolist(), [], triangles.tolist())
            cage = bpy.data.objects.new(f"{obj.name} cage", mesh)
            cage.display_type = "WIRE"
            context.collection.objects.link(cage)
            return f"made the {reply['vertices']}-vertex cage {cage.name!r} in {reply['seconds']:.2f} s"
        return self.invoke_job(work)


class OBJECT_OT_spacedeform_pose_by_handles(_Operator, bpy.types.Operator):
    """Pose a cage by the selected empties: each empty's first position is its rest, where it is now its
    target (spacedeform.CagePoser); the pose goes into the cage's 'spacedeform pose' shape key"""
    bl_idname = "object.spacedeform_pose_by_handles"
    bl_label = "Pose by handles (spacedeform)"

    cage: CAGE_NAME
    energy: ENERGY
    method: METHOD

    def execute(self, context):
        def work():
            cage = _cage_object(self.cage, None)
            handles = [obj for obj in context.selected_objects if obj.type == "EMPTY"]
            if not handles:
                raise ValueError("select the empties that are the handles")
            for handle in handles:
                if HANDLE_REST not in handle:
                    handle[HANDLE_REST] = list(handle.matrix_world.translation)
            rest = np.array([handle[HANDLE_REST] for handle in handles], dtype=np.float64)
            targets = np.array([handle.matrix_world.translation for handle in handles], dtype=np.float64)
            keys = cage.data.shape_keys
            basis = keys.reference_key if keys is not None else cage.shape_key_add(name="Basis")
            vertices = np.empty(3 * len(basis.data), dtype=np.float32)
            basis.data.foreach_get("co", vertices)
            cage.data.calc_loop_triangles()
            triangles = np.empty(3 * len(cage.data.loop_triangles), dtype=np.int64)
            cage.data.loop_triangles.foreach_get("vertices", triangles)
            folder = _folder()
            output = os.path.join(folder, f".pose-{uuid.uuid4().hex}.npz")
            world = _world(cage.matrix_world, vertices.reshape(-1, 3).astype(np.float64))
            reply = _run("pose", folder, {"cage_vertices": world, "cage_triangles": triangles.reshape(-1, 3),
                                          "handles": rest, "targets": targets},
                         output=output, method=self.method, energy=self.energy)
            with np.load(output, allow_pickle=False) as posed:
                local = _local(cage.matrix_world, posed["vertices"])
            os.remove(output)
            key = cage.data.shape_keys.key_blocks.get(POSE_KEY) or cage.shape_key_add(name=POSE_KEY, from_mix=False)
            key.data.foreach_set("co", local.astype(np.float32).ravel())
            key.value = 1.0
            cage.data.update()
            on_frame(context.scene, context.evaluated_depsgraph_get())
            return f"posed {cage.name} by {len(handles)} handles in {reply['seconds']:.2f} s"
        return self.invoke_job(work)


class VIEW3D_MT_spacedeform(bpy.types.Menu):
    bl_label = "spacedeform"
    bl_idname = "VIEW3D_MT_spacedeform"

    def draw(self, context):
        for operator in OPERATORS:
            self.layout.operator(operator.bl_idname)


def _menu(self, context):
    self.layout.menu(VIEW3D_MT_spacedeform.bl_idname)


OPERATORS = (OBJECT_OT_spacedeform_bind, OBJECT_OT_spacedeform_unbind, OBJECT_OT_spacedeform_make_cage,
             OBJECT_OT_spacedeform_pose_by_handles)
CLASSES = (SpacedeformSettings,) + OPERATORS + (VIEW3D_MT_spacedeform,)
HANDLERS = ((bpy.app.handlers.frame_change_post, on_frame), (bpy.app.handlers.save_pre, on_save))


def register():
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.Object.spacedeform = bpy.props.PointerProperty(type=SpacedeformSettings)
    bpy.types.VIEW3D_MT_object.append(_menu)
    for handlers, handler in HANDLERS:
        if handler not in handlers:
            handlers.append(handler)
    try:
        worker(CONFIG).start()    # warm before the first bind; a missing Python is reported then
    except WorkerError:
        pass


def unregister():
    for handlers, handler in HANDLERS:
        if handler in handlers:
            handlers.remove(handler)
    bpy.types.VIEW3D_MT_object.remove(_menu)
    del bpy.types.Object.spacedeform
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
    stop_workers()
    _weights.clear()
