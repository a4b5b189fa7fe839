"""spacedeform: cage-based space deformation of meshes, polygon soups and point clouds, with
cage coordinates computed by OpenCL kernels (on CPUs through PoCL, and on GPUs)."""
__version__ = "0.1.0"

from .binding import Binding, BindingError, bind, deform
from .cage import Cage, CageError
from .coordinates import Coordinates
from .engine import DeviceError
from .geometry import GeometryError, PointCloud, PolygonSoup, TriangleMesh
from .io import GeometryFileError, read, write
from .green import green_coordinates
from .harmonic import harmonic_coordinates
from .mvc import mean_value_coordinates
from .volume import Volume
from .pmvc import positive_mean_value_coordinates

__all__ = [
    "Binding", "BindingError", "Cage", "CageError", "Coordinates", "DeviceError", "GeometryError",
    "GeometryFileError", "PointCloud", "PolygonSoup", "TriangleMesh", "Volume", "bind", "deform",
    "green_coordinates", "harmonic_coordinates", "mean_value_coordinates", "positive_mean_value_coordinates", "read", "write", "__version__",
]
