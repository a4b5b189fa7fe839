"""Open3D and pymeshlab objects in and out: users of those libraries hand their objects to
``sd.deform``, ``sd.bind``, ``Binding.apply``, ``sd.make_cage`` and ``sd.Cage`` and get the same type
back, with its other data kept.

Implementation notes: ``docs/guide/implementation.md``.
"""
import numpy as np

from .kinds import PointCloud, TriangleMesh

_KINDS = ("open3d.geometry.PointCloud", "open3d.geometry.TriangleMesh", "open3d.t.geometry.PointCloud",
          "pymeshlab.Mesh")


def foreign_kind(obj):
    """Which of the supported foreign types ``obj`` is (one of the module's list), else None."""
    module, name = type(obj).__module__ or "", type(obj).__name__
    if module.startswith("pymeshlab"):
        return "pymeshlab.Mesh" if name == "Mesh" else None
    if not module.startswith("open3d"):
        return None
    tensor = ".t." in module + "."           # open3d.cpu.pybind.t.geometry against open3d.cpu.pybind.geometry
    if name == "PointCloud":
        return "open3d.t.geometry.PointCloud" if tensor else "open3d.geometry.PointCloud"
    if name == "TriangleMesh" and not tensor:
        return "open3d.geometry.TriangleMesh"
    return None


def from_foreign(obj):
    """``(geometry, back)``: spacedeform's geometry for a foreign object, and the function that turns
    a deformed copy of that geometry into the foreign type again; ``(obj, None)`` for any other object."""
    kind = foreign_kind(obj)
    if kind is None:
        if (type(obj).__module__ or "").startswith(("open3d", "pymeshlab")):
            raise TypeError(f"{type(obj).__module__}.{type(obj).__name__} is not supported: pass one of "
                            f"{', '.join(_KINDS)}")
        return obj, None
    return _READERS[kind](obj)


def _legacy_point_cloud(cloud):
    import open3d

    attributes = {"colors": np.asarray(cloud.colors).copy()} if cloud.has_colors() else {}
    geometry = PointCloud(np.asarray(cloud.points), normals=np.asarray(cloud.normals) if cloud.has_normals() else None,
                          attributes=attributes)

    def back(moved):
        out = open3d.geometry.PointCloud(cloud)
        out.points = open3d.utility.Vector3dVector(moved.points)
        if moved.normals is not None:
            out.normals = open3d.utility.Vector3dVector(moved.normals)
        return out

    return geometry, back


def _legacy_mesh(mesh):
    import open3d

    attributes = {"colors": np.asarray(mesh.vertex_colors).copy()} if mesh.has_vertex_colors() else {}
    geometry = TriangleMesh(np.asarray(mesh.vertices), np.asarray(mesh.triangles),
                            normals=np.asarray(mesh.vertex_normals) if mesh.has_vertex_normals() else None,
                            vertex_attributes=attributes)

    def back(moved):
        out = open3d.geometry.TriangleMesh(mesh)
        out.vertices = open3d.utility.Vector3dVector(moved.vertices)
        if moved.normals is not None:
            out.vertex_normals = open3d.utility.Vector3dVector(moved.normals)
        if mesh.has_triangle_normals():
            out.compute_triangle_normals()
        return out

    return geometry, back


def _tensor_point_cloud(cloud):
    import open3d

    point = cloud.point
    names = [name for name in list(point) if name not in ("positions", "normals")]
    geometry = PointCloud(point.positions.numpy(), normals=point.normals.numpy() if "normals" in point else None,
                          attributes={name: point[name].numpy().copy() for name in names})

    def back(moved):
        out = cloud.clone()
        out.point.positions = open3d.core.Tensor(moved.points.astype(point.positions.numpy().dtype),
                                                 device=point.positions.device)
        if moved.normals is not None and "normals" in point:
            out.point.normals = open3d.core.Tensor(moved.normals.astype(point.normals.numpy().dtype),
                                                   device=point.normals.device)
        return out

    return geometry, back


def _pymeshlab_mesh(mesh):
    import pymeshlab

    vertices = mesh.vertex_matrix()
    optional = {"v_normals_matrix": mesh.vertex_normal_matrix()}
    if mesh.has_vertex_color():
        optional["v_color_matrix"] = mesh.vertex_color_matrix()
    if mesh.has_vertex_scalar():
        optional["v_scalar_array"] = mesh.vertex_scalar_array()
    if mesh.has_vertex_tex_coord():
        optional["v_tex_coords_matrix"] = mesh.vertex_tex_coord_matrix()
    attributes = {name: optional[key] for key, name in (("v_color_matrix", "colors"), ("v_scalar_array", "quality"))
                  if key in optional}
    normals = optional.pop("v_normals_matrix")
    normals = normals if len(normals) == len(vertices) and np.isfinite(normals).all() and np.any(normals) else None
    if mesh.face_number() == 0 or mesh.is_point_cloud():
        geometry = PointCloud(vertices, normals=normals, attributes=attributes)
    else:
        faces = mesh.face_matrix()
        if mesh.has_face_color():
            optional["f_color_matrix"] = mesh.face_color_matrix()
        if mesh.has_face_scalar():
            optional["f_scalar_array"] = mesh.face_scalar_array()
        if mesh.has_wedge_tex_coord():
            optional["w_tex_coords_matrix"] = mesh.wedge_tex_coord_matrix()
        optional["face_matrix"] = faces
        geometry = TriangleMesh(vertices, faces, normals=normals, vertex_attributes=attributes)

    def back(moved):
        kept = dict(optional)
        if moved.normals is not None:
            kept["v_normals_matrix"] = np.ascontiguousarray(moved.normals, dtype=np.float64)
        return pymeshlab.Mesh(vertex_matrix=np.ascontiguousarray(moved.points, dtype=np.float64), **kept)

    return geometry, back


_READERS = {"open3d.geometry.PointCloud": _legacy_point_cloud, "open3d.geometry.TriangleMesh": _legacy_mesh,
            "open3d.t.geometry.PointCloud": _tensor_point_cloud, "pymeshlab.Mesh": _pymeshlab_mesh}
