"""OpenVDB volumes as geometry: the grids of a .vdb file and its metadata (float and vec3s grids)."""

import numpy as np

__all__ = ["Volume", "VolumeError", "affine_of", "grid_kind", "import_openvdb"]


def import_openvdb():
    """OpenVDB's Python module, or an ImportError that says how to install it."""
    try:
        import pyopenvdb
    except ImportError as error:  # pragma: no cover - depends on the machine
        raise ImportError("reading .vdb files needs OpenVDB's Python module: on Debian "
                          "'apt-get install python3-openvdb', in a venv made with "
                          f"--system-site-packages and numpy<2 ({error})") from None
    return pyopenvdb


class VolumeError(ValueError):
    """A volume or grid that cannot be deformed (unsupported grid type or transform, ...)."""


def grid_kind(grid):
    """``"float"`` or ``"vec3s"`` for the grid types spacedeform handles, else a VolumeError."""
    vdb = import_openvdb()
    if isinstance(grid, vdb.FloatGrid):
        return "float"
    if isinstance(grid, vdb.Vec3SGrid):
        return "vec3s"
    raise VolumeError(f"grid {getattr(grid, 'name', '?')!r} has type {type(grid).__name__}; spacedeform "
                      f"handles FloatGrid and Vec3SGrid only")


class Volume:
    """The grids of a .vdb file and the file's metadata.

    Attributes
    ----------
    grids : list of pyopenvdb.FloatGrid or pyopenvdb.Vec3SGrid
    metadata : dict
        File-level metadata (e.g. ``creator``).
    source : str or None
        The file it was read from.
    report : list of GridReport or None
        Set on the result of :func:`deform_volume`: what happened to each grid.
    """

    def __init__(self, grids, metadata=None, *, source=None):
        self.grids = list(grids)
        for grid in self.grids:
            grid_kind(grid)
        self.metadata = dict(metadata or {})
        self.source = source
        self.report = None

    @property
    def names(self):
        return [grid.name for grid in self.grids]

    def __getitem__(self, name):
        for grid in self.grids:
            if grid.name == name:
                return grid
        raise KeyError(f"no grid named {name!r}; the volume has {self.names}")

    def __len__(self):
        return len(self.grids)

    def __iter__(self):
        return iter(self.grids)

    def __repr__(self):
        parts = [f"{g.name!r}: {type(g).__name__} {g.gridClass}, {g.activeVoxelCount()} active"
                 for g in self.grids]
        return f"Volume({'; '.join(parts)})"


def affine_of(grid):
    """``(A, b)``: world = A @ index + b, for the grid's (linear) transform."""
    transform = grid.transform
    if not transform.isLinear:
        raise VolumeError(f"grid {grid.name!r} has a non-linear transform ({transform.typeName}); "
                          f"spacedeform handles linear (affine) transforms only")
    origin = np.array(transform.indexToWorld((0.0, 0.0, 0.0)), dtype=np.float64)
    columns = [np.array(transform.indexToWorld(tuple(e)), dtype=np.float64) - origin for e in np.eye(3)]
    matrix = np.stack(columns, axis=1)
    if not np.isfinite(matrix).all() or abs(np.linalg.det(matrix)) < 1e-300:
        raise VolumeError(f"grid {grid.name!r} has a singular transform")
    return matrix, origin
