"""spacedeform's Blender add-on: bind meshes, point clouds and volumes to a cage object, and have them
follow the cage's evaluated pose every frame (like Mesh Deform, with the bind done by spacedeform's
OpenCL engine in a worker process).

Implementation notes: ``docs/guide/implementation.md``.
"""

bl_info = {
    "name": "spacedeform",
    "author": "spacedeform",
    "version": (0, 1, 0),
    "blender": (4, 2, 0),
    "location": "View3D > Object > spacedeform",
    "description": "Cage deformation of meshes, point clouds and VDB volumes with spacedeform's coordinates",
    "category": "Animation",
}


def register():
    """Register the add-on's properties, operators, menu and frame-change handler (Blender calls it)."""
    from . import addon
    addon.register()


def unregister():
    """Undo :func:`register` and stop the worker process."""
    from . import addon
    addon.unregister()
