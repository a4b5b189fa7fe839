"""What a cage deforms: point clouds, triangle meshes, polygon soups (``kinds``), OpenVDB volumes
(``volume``), and their normals (``normals``); tetrahedral meshes (``tets``) for volume ARAP."""
from .kinds import GeometryError, PointCloud, PolygonSoup, TriangleMesh, check_finite, fan_triangulate
from .normals import face_normals, transported_normals, vertex_normals
from .tets import TetMesh
from .volume import Volume, VolumeError

__all__ = ["GeometryError", "PointCloud", "PolygonSoup", "TetMesh", "TriangleMesh", "Volume", "VolumeError", "check_finite",
           "face_normals", "fan_triangulate", "transported_normals", "vertex_normals"]
