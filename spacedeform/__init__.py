"""spacedeform: cage-based space deformation of meshes, polygon soups, point clouds and volumes,
with cage coordinates computed by OpenCL kernels (on CPUs through PoCL, and on GPUs)."""
from .backend.engine import DeviceError
from .backend.memory import ResourceError
from .coordinates import (METHODS, Coordinates, green_coordinates, harmonic_coordinates, mean_value_coordinates,
                          positive_mean_value_coordinates)
from .deformation.animation import read_poses
from .deformation.binding import Binding, BindingError, bind
from .editing.arap import ARAP
from .editing.laplacian import LaplacianEditor
from .deformation.one_pass import deform
from .deformation.streaming import deform_file
from .deformation.posing import CagePoser
from .geometry import GeometryError, PointCloud, PolygonSoup, TetMesh, TriangleMesh, Volume
from .io import GeometryFileError, read, write
from .mesh import Cage, CageError
from .mesh.make_cage import make_cage
from .mesh.tetrahedralize import tetrahedralize
from .version import __version__

__all__ = [
    "ARAP", "CagePoser", "LaplacianEditor", "Binding", "BindingError", "Cage", "CageError", "Coordinates", "DeviceError", "GeometryError",
    "GeometryFileError", "METHODS", "PointCloud", "PolygonSoup", "ResourceError", "TetMesh", "TriangleMesh", "Volume",
    "bind", "deform", "deform_file", "make_cage", "tetrahedralize",
    "green_coordinates", "harmonic_coordinates", "mean_value_coordinates", "positive_mean_value_coordinates",
    "read", "read_poses", "write", "__version__",
]
