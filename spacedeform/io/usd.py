"""USD stages (``.usd``, ``.usda``, ``.usdc``) through Pixar's ``usd-core`` (the ``pxr`` modules).

Implementation notes: ``docs/guide/implementation.md``.
"""
import os
import shutil
import tempfile

import numpy as np

from ..geometry import GeometryError, PointCloud, TriangleMesh, Volume, face_normals, vertex_normals
from ..geometry.volume import import_openvdb
from .atomic import atomic_output
from .errors import GeometryFileError
from .vdb import read as read_vdb, write as write_vdb

__all__ = ["AnimationWriter", "USD_EXTENSIONS", "UsdSource", "VolumeAnimationWriter", "animated_points", "import_pxr",
           "prim_of", "read", "stage_metadata", "volume_files", "write"]

USD_EXTENSIONS = (".usd", ".usda", ".usdc")
#: The prim path of geometry that did not come from a USD stage.
DEFAULT_PRIM = "/Geometry"
#: numpy dtype of each numeric VtArray element type (``ValueTypeName.cppTypeName``).
_ELEMENT_DTYPES = {
    "float": np.float32, "double": np.float64, "GfHalf": np.float16, "int": np.int32, "int64_t": np.int64,
    "unsigned int": np.uint32, "uint64_t": np.uint64, "unsigned char": np.uint8, "bool": np.bool_,
    "GfVec2f": np.float32, "GfVec3f": np.float32, "GfVec4f": np.float32, "GfVec2d": np.float64,
    "GfVec3d": np.float64, "GfVec4d": np.float64, "GfVec2h": np.float16, "GfVec3h": np.float16,
    "GfVec4h": np.float16, "GfVec2i": np.int32, "GfVec3i": np.int32, "GfVec4i": np.int32,
}
#: The USD array type of an attribute's numpy dtype kind and width: (dtype, columns) -> type name.
_WRITE_TYPES = {
    ("f4", 1): "FloatArray", ("f4", 2): "Float2Array", ("f4", 3): "Float3Array", ("f4", 4): "Float4Array",
    ("f8", 1): "DoubleArray", ("f8", 2): "Double2Array", ("f8", 3): "Double3Array", ("f8", 4): "Double4Array",
    ("f2", 1): "HalfArray", ("f2", 3): "Half3Array", ("i4", 1): "IntArray", ("i4", 2): "Int2Array",
    ("i4", 3): "Int3Array", ("i8", 1): "Int64Array", ("u4", 1): "UIntArray", ("u8", 1): "UInt64Array",
    ("u1", 1): "UCharArray", ("b1", 1): "BoolArray",
}
#: Narrower integer types USD has no arrays of, widened on write.
_WIDENED = {"i1": "i4", "i2": "i4", "u2": "u4"}
#: Attribute names with a USD role: colours and opacities are displayed as such.
_ROLES = {"displayColor": "Color3fArray"}


def import_pxr():
    """``(Usd, UsdGeom, UsdVol, Sdf, Tf)`` from usd-core, or an ImportError that says how to install it."""
    try:
        from pxr import Sdf, Tf, Usd, UsdGeom, UsdVol
    except ImportError as error:  # pragma: no cover - depends on the machine
        raise ImportError(f"USD files need Pixar's usd-core: pip install -c constraints.txt usd-core ({error})") \
            from None
    return Usd, UsdGeom, UsdVol, Sdf, Tf


class UsdSource:
    """What a geometry read from a USD stage keeps for writing it back: the file, the prim's path and
    kind, and whether its faces were reversed (a left-handed mesh). Plain values only (geometries
    deep-copy their source on every move)."""

    def __init__(self, path, prim, kind, left_handed=False):
        self.path, self.prim, self.kind, self.left_handed = os.path.abspath(path), str(prim), kind, left_handed

    def __repr__(self):
        return f"UsdSource({self.path!r}, prim={self.prim!r}, kind={self.kind!r})"


def open_stage(path):
    """The stage of the USD file ``path`` as it is on disk now (layers that USD holds open from before are
    reloaded where their files changed); a GeometryFileError for a file USD cannot open (truncated, not USD,
    a broken layer)."""
    Usd, _, _, Sdf, Tf = import_pxr()
    name = os.fspath(path)
    if not os.path.exists(name):
        raise FileNotFoundError(f"{name}: no such file")
    try:
        held = Sdf.Layer.Find(name) is not None
        stage = Usd.Stage.Open(name, Usd.Stage.LoadAll)
        if stage is not None and held:
            stage.Reload()
    except Tf.ErrorException as error:
        raise GeometryFileError(name, f"USD cannot open it: {_usd_message(error)}") from None
    if stage is None:
        raise GeometryFileError(name, "USD cannot open it")
    return stage


def _usd_message(error):
    """The last line of USD's error text, without the C++ source location."""
    lines = [line.strip() for line in str(error).splitlines() if line.strip()]
    text = lines[-1] if lines else type(error).__name__
    return text.split(" : ", 1)[-1].strip("'")


def _kind(prim):
    _, UsdGeom, UsdVol, _, _ = import_pxr()
    for schema, kind in ((UsdGeom.Mesh, "mesh"), (UsdGeom.Points, "points"), (UsdVol.Volume, "volume")):
        if prim.IsA(schema):
            return kind
    return None


def geometry_prim(stage, name, prim=None, kinds=("mesh", "points", "volume")):
    """The prim at path ``prim``, or the stage's only prim of ``kinds``; GeometryFileError naming the
    candidates when there is none or more than one, or when ``prim`` is missing or of another kind."""
    wanted = " or ".join(kinds)
    if prim is not None:
        found = stage.GetPrimAtPath(str(prim)) if str(prim).startswith("/") else None
        if found is None or not found.IsValid():
            raise GeometryFileError(name, f"has no prim at {prim!r} (prim paths start with '/')")
        if _kind(found) not in kinds:
            raise GeometryFileError(name, f"prim {prim!r} is a {found.GetTypeName() or 'typeless prim'}, not a "
                                          f"{wanted} prim")
        return found
    candidates = [p for p in stage.Traverse() if _kind(p) in kinds]
    if not candidates:
        raise GeometryFileError(name, f"holds no {wanted} prim")
    if len(candidates) > 1:
        paths = ", ".join(str(p.GetPath()) for p in candidates[:8])
        more = ", ..." if len(candidates) > 8 else ""
        raise GeometryFileError(name, f"holds {len(candidates)} {wanted} prims ({paths}{more}): name one with prim=")
    return candidates[0]


def prim_of(path, *, prim=None):
    """``(prim path, kind)`` of the prim :func:`read` would read (kind: ``"mesh"``, ``"points"`` or ``"volume"``)."""
    name = os.fspath(path)
    stage = open_stage(name)      # held: a prim expires with its stage
    found = geometry_prim(stage, name, prim)
    return str(found.GetPath()), _kind(found)


def _time_code(time):
    Usd = import_pxr()[0]
    return Usd.TimeCode.EarliestTime() if time is None else Usd.TimeCode(float(time))


def _world(prim, code):
    """``(A, t)``, the prim's local-to-world transform at ``code`` (world = local @ A + t), or None for the
    identity."""
    _, UsdGeom, _, _, _ = import_pxr()
    matrix = np.array(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(code), dtype=np.float64)
    if np.array_equal(matrix, np.eye(4)):
        return None
    return matrix[:3, :3], matrix[3, :3]


def _array(name, what, value, columns, count=None):
    """A numeric VtArray as a float64 ``(n, columns)`` array, refusing other shapes and non-finite values."""
    array = np.asarray(value, dtype=np.float64) if value is not None else np.zeros((0, columns))
    if array.ndim != 2 or array.shape[1] != columns or (count is not None and len(array) != count):
        raise GeometryFileError(name, f"{what} has shape {array.shape}, expected ({count or 'n'}, {columns})")
    bad = np.flatnonzero(~np.isfinite(array).all(axis=1))
    if bad.size:
        raise GeometryFileError(name, f"{what}: {bad.size} rows are not finite (first: {bad[0]})")
    return array


def _points(name, prim, code):
    """World-space points ``(n, 3)`` of a point-based prim at ``code``."""
    _, UsdGeom, _, _, _ = import_pxr()
    points = _array(name, f"{prim.GetPath()}.points", UsdGeom.PointBased(prim).GetPointsAttr().Get(code), 3)
    world = _world(prim, code)
    return points if world is None else points @ world[0] + world[1]


def _normals(name, prim, code, count):
    """World-space unit normals ``(n, 3)`` (the ``normals`` primvar or attribute, vertex or varying
    interpolation), or None."""
    _, UsdGeom, _, _, _ = import_pxr()
    primvar = UsdGeom.PrimvarsAPI(prim).GetPrimvar("normals")
    if primvar and primvar.HasAuthoredValue():
        value, interpolation = primvar.ComputeFlattened(code), primvar.GetInterpolation()
    else:
        attribute = UsdGeom.PointBased(prim).GetNormalsAttr()
        if not attribute.HasAuthoredValue():
            return None
        value, interpolation = attribute.Get(code), UsdGeom.PointBased(prim).GetNormalsInterpolation()
    if interpolation not in ("vertex", "varying"):
        return None   # face-varying or uniform normals stay in the prim; the writer recomputes them
    normals = _array(name, f"{prim.GetPath()}.normals", value, 3, count)
    world = _world(prim, code)
    if world is not None:
        normals = normals @ np.linalg.inv(world[0]).T
        length = np.linalg.norm(normals, axis=1, keepdims=True)
        normals = np.where(length > 0, normals / np.where(length > 0, length, 1.0), normals)
    return normals


def _primvars(prim, code, counts):
    """``{interpolation: {name: ndarray}}`` of the prim's numeric primvars whose interpolation is in
    ``counts`` (and whose length is its count), normals left out."""
    _, UsdGeom, _, _, _ = import_pxr()
    found = {interpolation: {} for interpolation in counts}
    for primvar in UsdGeom.PrimvarsAPI(prim).GetPrimvarsWithValues():
        name, interpolation = primvar.GetPrimvarName(), primvar.GetInterpolation()
        element = primvar.GetTypeName().cppTypeName[len("VtArray<"):-1]
        if name == "normals" or interpolation not in counts or element not in _ELEMENT_DTYPES:
            continue
        value = np.asarray(primvar.ComputeFlattened(code), dtype=_ELEMENT_DTYPES[element])
        if len(value) == counts[interpolation]:
            found[interpolation][str(name)] = value
    return found


def read(path, *, prim=None, time=None):
    """The geometry of a USD file: its only mesh, points or volume prim, or the one at ``prim``.

    Parameters
    ----------
    path : str or os.PathLike
    prim : str, optional
        Path of the prim (``"/World/cage"``); needed when the stage holds several.
    time : float, optional
        Time code of the values (default: the earliest time sample, else the default value).

    Returns
    -------
    TriangleMesh, PointCloud or Volume
    """
    name = os.fspath(path)
    stage = open_stage(name)
    found = geometry_prim(stage, name, prim)
    kind = _kind(found)
    if kind == "volume":
        return _read_volume(name, found, _time_code(time))
    code = _time_code(time)
    _, UsdGeom, _, _, _ = import_pxr()
    points = _points(name, found, code)
    normals = _normals(name, found, code, len(points))
    if kind == "points":
        schema = UsdGeom.Points(found)
        attributes = _primvars(found, code, {"vertex": len(points), "varying": len(points)})
        attributes = dict(attributes["vertex"], **attributes["varying"])
        for attribute, label in ((schema.GetWidthsAttr(), "widths"), (schema.GetIdsAttr(), "ids")):
            value = attribute.Get(code) if attribute.HasAuthoredValue() else None
            if value is not None and len(value) == len(points):
                attributes[label] = np.asarray(value, dtype=np.float32 if label == "widths" else np.int64)
        return PointCloud(points, normals=normals, attributes=attributes,
                          source=UsdSource(name, found.GetPath(), kind))
    mesh = UsdGeom.Mesh(found)
    counts = np.asarray(mesh.GetFaceVertexCountsAttr().Get(code) or [], dtype=np.int64)
    indices = np.asarray(mesh.GetFaceVertexIndicesAttr().Get(code) or [], dtype=np.int64)
    if counts.sum() != len(indices) or (counts.size and counts.min() < 3):
        raise GeometryFileError(name, f"mesh {found.GetPath()}: {len(indices)} face-vertex indices for face "
                                      f"counts summing to {int(counts.sum())} (each at least 3)")
    left = mesh.GetOrientationAttr().Get(code) == "leftHanded"
    if counts.size and (counts == counts[0]).all():     # one polygon size: one array
        faces = indices.reshape(-1, counts[0])[:, ::-1 if left else 1]
    else:
        faces = [face[::-1] if left else face for face in np.split(indices, np.cumsum(counts)[:-1])]
    primvars = _primvars(found, code, {"vertex": len(points), "varying": len(points), "uniform": len(counts)})
    try:
        return TriangleMesh(points, faces=faces, normals=normals,
                            vertex_attributes=dict(primvars["vertex"], **primvars["varying"]),
                            face_attributes=primvars["uniform"], source=UsdSource(name, found.GetPath(), kind, left))
    except GeometryError as error:
        raise GeometryFileError(name, f"mesh {found.GetPath()}: {error}") from None


def _asset_file(name, attribute, code):
    """The file an ``asset`` attribute names at ``code``, resolved (relative to its layer), or None."""
    asset = attribute.Get(code)
    if asset is None or not asset.path:
        return None
    if asset.resolvedPath:
        return asset.resolvedPath
    return os.path.join(os.path.dirname(os.path.abspath(name)), asset.path)


def volume_files(path, *, prim=None):
    """``[(time, {file: [grid names] or None})]``: the OpenVDB files a volume prim's fields name, at each
    time sample of their ``filePath`` (one entry at the default time when none is sampled)."""
    name = os.fspath(path)
    stage = open_stage(name)
    found = geometry_prim(stage, name, prim, kinds=("volume",))
    fields = _volume_fields(name, found)
    times = sorted({t for field in fields for t in field.GetFilePathAttr().GetTimeSamples()})
    Usd = import_pxr()[0]
    codes = [(t, Usd.TimeCode(t)) for t in times] or [(None, Usd.TimeCode.Default())]
    return [(t, _files_at(name, fields, code)) for t, code in codes]


def _volume_fields(name, prim):
    _, _, UsdVol, _, _ = import_pxr()
    stage = prim.GetStage()
    fields = []
    for field_name, target in sorted(UsdVol.Volume(prim).GetFieldPaths().items()):
        field = stage.GetPrimAtPath(target)
        if not (field and field.IsA(UsdVol.OpenVDBAsset)):
            raise GeometryFileError(name, f"volume {prim.GetPath()}: field {field_name!r} -> {target} is not an "
                                          f"OpenVDBAsset prim")
        fields.append(UsdVol.OpenVDBAsset(field))
    if not fields:
        raise GeometryFileError(name, f"volume {prim.GetPath()} has no fields")
    return fields


def _files_at(name, fields, code):
    files = {}
    for field in fields:
        file = _asset_file(name, field.GetFilePathAttr(), code)
        if file is None:
            raise GeometryFileError(name, f"field {field.GetPath()} names no file at time {code}")
        grid = field.GetFieldNameAttr().Get(code)
        names = files.setdefault(file, [])
        if names is not None:
            files[file] = None if not grid else names + [str(grid)]
    return files


def _read_volume(name, prim, code):
    grids, metadata, first = [], {}, None
    for file, names in _files_at(name, _volume_fields(name, prim), code).items():
        volume = read_vdb(file)
        first = first or file
        metadata = metadata or volume.metadata
        if names is not None and set(names) - set(volume.names):
            raise GeometryFileError(name, f"{file} has no grids {sorted(set(names) - set(volume.names))} "
                                          f"(it has {volume.names})")
        grids += [grid for grid in volume.grids if names is None or grid.name in names]
    return Volume(grids, metadata, source=first)


def animated_points(path, *, prim=None):
    """``(times, points_at)`` of a mesh or points prim: its time codes (those of its points and of the
    transforms above it; one, the stage's start time code, when nothing is sampled) and a function of a
    time giving the world-space points ``(n, 3)`` float64."""
    name = os.fspath(path)
    stage = open_stage(name)
    found = geometry_prim(stage, name, prim, kinds=("mesh", "points"))
    _, UsdGeom, _, _, _ = import_pxr()
    times = set(UsdGeom.PointBased(found).GetPointsAttr().GetTimeSamples())
    ancestor = found
    while ancestor and ancestor.GetPath() != ancestor.GetPath().absoluteRootPath:
        if ancestor.IsA(UsdGeom.Xformable):
            times.update(UsdGeom.Xformable(ancestor).GetTimeSamples())
        ancestor = ancestor.GetParent()
    times = sorted(times) or [stage.GetStartTimeCode()]
    Usd = import_pxr()[0]
    path = found.GetPath()
    return times, lambda time, stage=stage: _points(name, stage.GetPrimAtPath(path), Usd.TimeCode(float(time)))


def stage_metadata(path):
    """The stage metadata that a written stage keeps: ``upAxis``, ``metersPerUnit``, ``timeCodesPerSecond``,
    ``framesPerSecond`` and, when authored, ``startTimeCode`` and ``endTimeCode``."""
    _, UsdGeom, _, _, _ = import_pxr()
    stage = open_stage(path)
    found = {"upAxis": str(UsdGeom.GetStageUpAxis(stage)), "metersPerUnit": UsdGeom.GetStageMetersPerUnit(stage),
             "timeCodesPerSecond": stage.GetTimeCodesPerSecond(), "framesPerSecond": stage.GetFramesPerSecond()}
    if stage.HasAuthoredTimeCodeRange():
        found.update(startTimeCode=stage.GetStartTimeCode(), endTimeCode=stage.GetEndTimeCode())
    return found


def _value_type(Sdf, name, value):
    """The Sdf value type of attribute ``name``'s values ``(n, ...)``; TypeError when USD has none or the name
    is not a USD identifier."""
    if not Sdf.Path.IsValidNamespacedIdentifier(name):
        raise TypeError(f"attribute {name!r} is not a valid USD primvar name (letters, digits, '_', ':')")
    array = np.asarray(value)
    columns = 1 if array.ndim == 1 else int(np.prod(array.shape[1:]))
    code = _WIDENED.get(array.dtype.str[1:], array.dtype.str[1:])
    key = _ROLES.get(name) if columns == 3 and array.dtype.kind == "f" else None
    key = key or _WRITE_TYPES.get((code, columns))
    if key is None:
        raise TypeError(f"attribute {name!r} ({array.dtype}, shape {array.shape}) has no USD array type")
    return getattr(Sdf.ValueTypeNames, key)


def _vt(type_name, value):
    """``value`` as the VtArray of ``type_name`` (cast to its element type)."""
    element = type_name.cppTypeName[len("VtArray<"):-1]
    array = np.ascontiguousarray(value, dtype=_ELEMENT_DTYPES[element])
    return type_name.type.pythonClass.FromNumpy(array)


class _StageWriter:
    """What the USD writers share: the output path (a USD extension, checked), and use as a context
    manager that writes (:meth:`close`) only when its block did not raise."""

    def __init__(self, path):
        import_pxr()
        self.path = os.fspath(path)
        if os.path.splitext(self.path)[1].lower() not in USD_EXTENSIONS:
            raise GeometryFileError(self.path, f"a USD file is named {', '.join(USD_EXTENSIONS)}")

    def __enter__(self):
        return self

    def __exit__(self, kind, error, trace):
        if kind is None:
            self.close()


class AnimationWriter(_StageWriter):
    """One prim written frame by frame (time samples) into a USD file, atomically when closed.

    Parameters
    ----------
    path : str or os.PathLike
        ``.usd`` (binary crate), ``.usdc`` or ``.usda``.
    metadata : dict, optional
        Stage metadata (:func:`stage_metadata`) to keep; default: that of the first geometry's source
        stage, when it came from USD. ``startTimeCode``/``endTimeCode`` default to the frames' range.

    Use as a context manager, or call :meth:`close`; a block that raises writes nothing.
    """

    def __init__(self, path, *, metadata=None):
        super().__init__(path)
        Usd = import_pxr()[0]
        self.metadata = None if metadata is None else dict(metadata)
        self.stage = Usd.Stage.CreateInMemory()
        self.prim = None
        self.times = []
        self._first = {}
        self._varying = set()

    def add(self, geometry, time=None):
        """Write ``geometry`` (PointCloud or TriangleMesh) at ``time`` (a time code; None: the default time)."""
        if not isinstance(geometry, (PointCloud, TriangleMesh)):
            raise TypeError(f"USD files take a PointCloud or a TriangleMesh here, not a {type(geometry).__name__}")
        Usd, UsdGeom, _, Sdf, _ = import_pxr()
        if self.prim is None:
            self._define(geometry)
        elif len(geometry.points) != self._count or type(geometry) is not self._type:
            raise GeometryError(f"frame at time {time}: a {type(geometry).__name__} of {len(geometry.points)} "
                                f"points, the first frame was a {self._type.__name__} of {self._count}")
        code = Usd.TimeCode.Default() if time is None else Usd.TimeCode(float(time))
        self.times.append(time)
        schema = UsdGeom.PointBased(self.prim)
        points = np.asarray(geometry.points, dtype=np.float64)
        present = ~np.asarray(getattr(geometry, "missing", np.zeros(len(points), bool)))
        schema.GetPointsAttr().Set(_vt(Sdf.ValueTypeNames.Point3fArray, points), code)
        lo, hi = (points[present].min(axis=0), points[present].max(axis=0)) if present.any() else (np.zeros(3),) * 2
        schema.GetExtentAttr().Set(_vt(Sdf.ValueTypeNames.Float3Array, np.stack([lo, hi])), code)
        self._write_normals(geometry, code)
        for name, value in self._attributes(geometry).items():
            self._write_attribute(name, value, code)

    def _define(self, geometry):
        Usd, UsdGeom, _, Sdf, _ = import_pxr()
        source = geometry.source if isinstance(geometry.source, UsdSource) else None
        kind = "points" if isinstance(geometry, PointCloud) else "mesh"
        path = Sdf.Path(source.prim if source is not None and source.kind == kind else DEFAULT_PRIM)
        layer = self.stage.GetRootLayer()
        for ancestor in path.GetPrefixes()[:-1]:
            spec = Sdf.CreatePrimInLayer(layer, ancestor)
            spec.specifier, spec.typeName = Sdf.SpecifierDef, "Xform"
        if source is not None and source.kind == kind:
            flat = open_stage(source.path).Flatten()
            Sdf.CopySpec(flat, path, layer, path)
            spec = layer.GetPrimAtPath(path)
            for name in [p.name for p in spec.properties if p.name.startswith("xformOp")]:
                spec.RemoveProperty(spec.properties[name])
            if self.metadata is None:
                self.metadata = stage_metadata(source.path)
        else:
            (UsdGeom.Points if kind == "points" else UsdGeom.Mesh).Define(self.stage, path)
        self.prim = self.stage.GetPrimAtPath(path)
        self.stage.SetDefaultPrim(self.stage.GetPrimAtPath(path.GetPrefixes()[0]))
        self._count, self._type = len(geometry.points), type(geometry)
        self._left = source is not None and source.kind == kind and source.left_handed
        schema = UsdGeom.PointBased(self.prim)
        for attribute in (schema.GetPointsAttr(), schema.GetExtentAttr(), schema.GetNormalsAttr()):
            attribute.Clear()
        if kind == "mesh":
            mesh = UsdGeom.Mesh(self.prim)
            mesh.GetFaceVertexCountsAttr().Set(_vt(Sdf.ValueTypeNames.IntArray, [len(f) for f in geometry.faces]))
            mesh.GetFaceVertexIndicesAttr().Set(_vt(Sdf.ValueTypeNames.IntArray, self._corners(geometry)))

    def _corners(self, geometry):
        """The face-vertex indices of a mesh, in the source prim's orientation."""
        faces = geometry.faces
        if isinstance(faces, np.ndarray):
            return faces[:, ::-1 if self._left else 1].ravel()
        return np.concatenate([np.asarray(f)[::-1 if self._left else 1] for f in faces]) if faces else np.zeros(0)

    def _attributes(self, geometry):
        if isinstance(geometry, PointCloud):
            return dict(geometry.attributes)
        return dict({name: ("vertex", value) for name, value in geometry.vertex_attributes.items()},
                    **{name: ("uniform", value) for name, value in geometry.face_attributes.items()})

    def _write_normals(self, geometry, code):
        """Normals as the geometry carries them (point clouds: transformed exactly or re-estimated; meshes:
        recomputed from the deformed faces), in the interpolation the source prim had."""
        _, UsdGeom, _, Sdf, _ = import_pxr()
        primvars = UsdGeom.PrimvarsAPI(self.prim)
        primvar = primvars.GetPrimvar("normals")
        interpolation = primvar.GetInterpolation() if primvar else "vertex"
        normals = geometry.normals
        if isinstance(geometry, TriangleMesh) and (normals is not None or (primvar and primvar.HasAuthoredValue())):
            if interpolation == "uniform":
                normals = face_normals(geometry.vertices[geometry.triangles])
                owner = np.repeat(np.arange(len(geometry.faces)), [len(f) - 2 for f in geometry.faces])
                normals = normals[np.unique(owner, return_index=True)[1]]
            else:
                normals = vertex_normals(geometry.vertices, geometry.triangles) if normals is None else normals
                if interpolation == "faceVarying":
                    normals = normals[self._corners(geometry)]
        if normals is None:
            return
        if not primvar:
            primvar = primvars.CreatePrimvar("normals", Sdf.ValueTypeNames.Normal3fArray, interpolation)
        if primvar.IsIndexed():
            primvar.BlockIndices()
        primvar.Set(_vt(Sdf.ValueTypeNames.Normal3fArray, np.nan_to_num(normals)), code)

    def _write_attribute(self, name, value, code):
        """Attribute ``name`` as a primvar (``widths`` and ``ids`` of points as their own attributes),
        written at the default time while it equals the first frame's, then as time samples."""
        _, UsdGeom, _, Sdf, _ = import_pxr()
        interpolation, value = value if isinstance(value, tuple) else ("vertex", value)
        primvar = None
        if self._type is PointCloud and name in ("widths", "ids"):
            schema = UsdGeom.Points(self.prim)
            attribute = schema.GetWidthsAttr() if name == "widths" else schema.GetIdsAttr()
        else:
            primvar = UsdGeom.PrimvarsAPI(self.prim).GetPrimvar(name)
            if not primvar:
                primvar = UsdGeom.PrimvarsAPI(self.prim).CreatePrimvar(name, _value_type(Sdf, name, value),
                                                                       interpolation)
            elif not primvar.HasAuthoredInterpolation():     # a schema's primvar (displayColor): constant
                primvar.SetInterpolation(interpolation)
            attribute = primvar.GetAttr()
        type_name, setter = attribute.GetTypeName(), attribute.Set
        if type_name.cppTypeName[len("VtArray<"):-1] not in _ELEMENT_DTYPES:
            raise TypeError(f"primvar {name!r} has type {type_name}, not a numeric array type")
        value = np.asarray(value)
        if name not in self._first:     # the first frame
            self._first[name] = (value.copy(), code)
            attribute.Clear()
            if primvar is not None and primvar.IsIndexed():
                primvar.BlockIndices()     # the values are written flattened
            setter(_vt(type_name, value))
            return
        first, first_code = self._first[name]
        if name not in self._varying:
            if np.array_equal(first, value, equal_nan=value.dtype.kind == "f"):
                return
            self._varying.add(name)
            setter(_vt(type_name, first), first_code)
        setter(_vt(type_name, value), code)

    def close(self):
        """Set the stage metadata and write the file atomically."""
        if self.prim is None:
            raise GeometryError(f"{self.path}: no frame was added")
        _save_stage(self.stage, self.path, self.metadata, self.times)


def _save_stage(stage, path, metadata, times):
    """Set ``stage``'s metadata (``metadata``: :func:`stage_metadata`'s keys; up axis, units and the frames'
    range ``times`` by default) and write it to ``path`` atomically."""
    _, UsdGeom, _, _, _ = import_pxr()
    metadata = dict(metadata or {})
    UsdGeom.SetStageUpAxis(stage, metadata.get("upAxis", "Y"))
    UsdGeom.SetStageMetersPerUnit(stage, metadata.get("metersPerUnit", 0.01))
    for key in ("timeCodesPerSecond", "framesPerSecond"):
        if key in metadata:
            getattr(stage, f"Set{key[0].upper()}{key[1:]}")(metadata[key])
    times = [t for t in times if t is not None]
    if times or "startTimeCode" in metadata:
        stage.SetStartTimeCode(metadata.get("startTimeCode", min(times, default=0.0)))
        stage.SetEndTimeCode(metadata.get("endTimeCode", max(times, default=0.0)))
    layer = stage.GetRootLayer()
    folder = os.path.dirname(os.path.abspath(path))
    with atomic_output(path) as handle:
        fd, scratch = tempfile.mkstemp(prefix="." + os.path.basename(path) + ".", suffix=os.path.splitext(path)[1],
                                       dir=folder)
        os.close(fd)
        try:
            if not layer.Export(scratch):
                raise OSError(f"{path}: USD could not write the stage")
            with open(scratch, "rb") as written:
                shutil.copyfileobj(written, handle, 1 << 22)
        finally:
            os.unlink(scratch)


#: UsdVol's ``fieldClass`` of each OpenVDB grid class, and ``vectorDataRoleHint`` of each vector type.
_FIELD_CLASSES = {"fog volume": "fogVolume", "level set": "levelSet", "staggered": "staggered"}
_VECTOR_ROLES = {"covariant": "Normal", "covariant normalize": "Normal", "contravariant relative": "Vector",
                 "contravariant absolute": "Point"}


class VolumeAnimationWriter(_StageWriter):
    """A ``UsdVolVolume`` prim written frame by frame: one ``OpenVDBAsset`` field per grid, whose
    ``filePath`` names a .vdb file per time sample (relative to the USD file), as Houdini and Blender
    write VDB sequences; written atomically when closed. The .vdb files are written by the caller.

    Parameters
    ----------
    path : str or os.PathLike
        ``.usd`` (binary crate), ``.usdc`` or ``.usda``.
    metadata : dict, optional
        Stage metadata (:func:`stage_metadata`) to keep.
    prim : str, optional
        The volume prim's path (default ``/Geometry``).

    Use as a context manager, or call :meth:`close`; a block that raises writes nothing.
    """

    def __init__(self, path, *, metadata=None, prim=None):
        super().__init__(path)
        self.metadata, self.prim = metadata, prim or DEFAULT_PRIM
        self.frames = {}      # time -> (file, [(grid name, class, value type, vector type)], world box)

    def add(self, file, time=None):
        """Name the .vdb ``file`` (already written) at ``time`` (a time code; None: the default time); its
        grids' names, classes, types and bounding box are read from its metadata."""
        vdb = import_openvdb()
        try:
            grids = vdb.readAllGridMetadata(os.fspath(file))
        except Exception as error:  # noqa: B902 - whatever OpenVDB raises
            raise GeometryFileError(os.fspath(file), f"OpenVDB could not read its grids ({error})") from None
        fields, corners = [], []
        for grid in grids:
            meta = dict(grid.metadata)
            fields.append((grid.name, grid.gridClass, meta.get("value_type", "float"), meta.get("vector_type")))
            if "file_bbox_min" in meta and meta.get("file_voxel_count", 1):
                lo, hi = np.array(meta["file_bbox_min"]) - 0.5, np.array(meta["file_bbox_max"]) + 0.5
                corners += [grid.transform.indexToWorld(tuple(float(v) for v in np.where(c, hi, lo)))
                            for c in np.ndindex(2, 2, 2)]
        box = (np.min(corners, axis=0), np.max(corners, axis=0)) if corners else (np.zeros(3), np.zeros(3))
        self.frames[time] = (os.path.abspath(file), fields, box)

    def close(self):
        """Define the prim and its fields, set the stage metadata and write the file atomically."""
        if not self.frames:
            raise GeometryError(f"{self.path}: no frame was added")
        Usd, _, UsdVol, Sdf, Tf = import_pxr()
        stage = Usd.Stage.CreateInMemory()
        path = Sdf.Path(self.prim)
        for ancestor in path.GetPrefixes()[:-1]:
            stage.DefinePrim(ancestor, "Xform")
        volume = UsdVol.Volume.Define(stage, path)
        stage.SetDefaultPrim(stage.GetPrimAtPath(path.GetPrefixes()[0]))
        folder = os.path.dirname(os.path.abspath(self.path))
        fields = {}
        for time in sorted(self.frames, key=lambda t: -np.inf if t is None else t):
            file, grids, box = self.frames[time]
            code = Usd.TimeCode.Default() if time is None else Usd.TimeCode(float(time))
            asset = Sdf.AssetPath("./" + os.path.relpath(file, folder).replace(os.sep, "/"))
            volume.CreateExtentAttr().Set(_vt(Sdf.ValueTypeNames.Float3Array, np.stack(box)), code)
            for name, grid_class, value_type, vector_type in grids:
                if name not in fields:
                    identifier = Tf.MakeValidIdentifier(name or "grid")
                    field = UsdVol.OpenVDBAsset.Define(stage, path.AppendChild(identifier))
                    field.CreateFieldNameAttr().Set(name)
                    field.CreateFieldDataTypeAttr().Set("float3" if value_type == "vec3s" else "float")
                    field.CreateFieldClassAttr().Set(_FIELD_CLASSES.get(grid_class, "unknown"))
                    if value_type == "vec3s":
                        field.CreateVectorDataRoleHintAttr().Set(_VECTOR_ROLES.get(vector_type, "None"))
                    volume.CreateFieldRelationship(identifier, field.GetPath())
                    fields[name] = field
                fields[name].GetFilePathAttr().Set(asset, code)
        _save_stage(stage, self.path, self.metadata, list(self.frames))


def write(path, geometry, *, metadata=None):
    """Write ``geometry`` (PointCloud or TriangleMesh) to a USD file atomically, one prim at the default time;
    a Volume's grids go to a .vdb file of the same name beside it, which a volume prim names."""
    if isinstance(geometry, Volume):
        file = os.path.splitext(os.fspath(path))[0] + ".vdb"
        write_vdb(file, geometry)
        with VolumeAnimationWriter(path, metadata=metadata) as writer:
            writer.add(file)
        return
    with AnimationWriter(path, metadata=metadata) as writer:
        writer.add(geometry)


WRITES = (PointCloud, TriangleMesh, Volume)
