"""Reading and writing geometry files.

Implementation notes: ``docs/guide/implementation.md``.
"""
import os

import numpy as np

from ..geometry import GeometryError, PointCloud, PolygonSoup, TriangleMesh
from .atomic import atomic_output
from .errors import GeometryFileError, irregular_file

__all__ = ["read", "write", "GeometryFileError", "atomic_output", "SUPPORTED_EXTENSIONS"]


def _formats():
    from . import las, obj, off, pcd, ply, stl, tets, usd, vdb, xyz
    return {
        ".usd": usd, ".usda": usd, ".usdc": usd,
        ".ply": ply, ".pcd": pcd, ".xyz": xyz, ".las": las, ".laz": las,
        ".obj": obj, ".off": off, ".stl": stl, ".vdb": vdb,
        ".mesh": tets, ".msh": tets, ".vtk": tets, ".node": tets, ".ele": tets,
    }


SUPPORTED_EXTENSIONS = (".ply", ".pcd", ".xyz", ".las", ".laz", ".obj", ".off", ".stl", ".vdb", ".mesh", ".msh",
                        ".vtk", ".node", ".ele", ".usd", ".usda", ".usdc")
_KINDS = (None, "cloud", "mesh", "soup")


def _module_for(path):
    ext = os.path.splitext(os.fspath(path))[1].lower()
    module = _formats().get(ext)
    if module is None:
        raise GeometryFileError(
            path, f"unknown extension {ext or '(none)'!r}; supported: "
                  + ", ".join(SUPPORTED_EXTENSIONS))
    return module


def _mesh_to_soup(mesh):
    return PolygonSoup(mesh.vertices[mesh.triangles])


def _soup_to_mesh(soup):
    flat = soup.points
    unique, inverse = np.unique(flat, axis=0, return_inverse=True)
    return TriangleMesh(unique, inverse.reshape(-1, 3), face_attributes=soup.face_attributes)


def read(path, *, kind=None, prim=None, time=None):
    """Read a geometry file.

    Parameters
    ----------
    path : str or os.PathLike
    kind : {None, "cloud", "mesh", "soup"}, optional
        Convert to this kind; ``None`` keeps the format's natural kind.
    prim : str, optional
        USD files: the path of the prim to read (needed when the stage holds several).
    time : float, optional
        USD files: the time code (default: the earliest time sample, else the default value).

    Returns
    -------
    PointCloud or TriangleMesh or PolygonSoup

    Raises
    ------
    GeometryFileError
        For an unknown extension, a path that is not a regular file (a directory, a FIFO) or
        a malformed file (the message names the file and what is wrong).
    FileNotFoundError
        For a missing file.
    """
    if kind not in _KINDS:
        raise ValueError(f"kind must be one of {_KINDS}, got {kind!r}")
    module = _module_for(path)
    usd_options = {"prim": prim, "time": time} if module.__name__.endswith(".usd") else {}
    if not usd_options and (prim is not None or time is not None):
        raise ValueError(f"{os.fspath(path)}: prim= and time= apply to USD files (.usd, .usda, .usdc) only")
    try:
        irregular = irregular_file(path)
    except FileNotFoundError:
        raise FileNotFoundError(f"{os.fspath(path)}: no such file") from None
    if irregular:
        raise GeometryFileError(path, f"is {irregular}, not a file")
    try:
        geometry = module.read(path, **usd_options)
    except GeometryError as exc:  # bad geometry inside a well-formed file
        raise GeometryFileError(path, str(exc)) from exc
    if kind is None:
        return geometry
    if kind == "soup":
        if isinstance(geometry, TriangleMesh):
            return _mesh_to_soup(geometry)
        if isinstance(geometry, PolygonSoup):
            return geometry
    elif kind == "mesh":
        if isinstance(geometry, PolygonSoup):
            return _soup_to_mesh(geometry)
        if isinstance(geometry, TriangleMesh):
            return geometry
    elif kind == "cloud":
        if isinstance(geometry, TriangleMesh):
            return PointCloud(geometry.vertices, normals=geometry.normals,
                              attributes=geometry.vertex_attributes)
        if isinstance(geometry, PolygonSoup):
            return PointCloud(geometry.points)
        return geometry
    raise GeometryFileError(path, f"holds a {type(geometry).__name__}, cannot read it as "
                                  f"kind={kind!r}")


def write(path, geometry):
    """Write ``geometry`` to ``path`` atomically, in the format named by the extension.

    Parameters
    ----------
    path : str or os.PathLike
    geometry : PointCloud or TriangleMesh or PolygonSoup

    Raises
    ------
    GeometryFileError
        For an unknown extension.
    TypeError
        When the format cannot hold this kind of geometry.
    """
    module = _module_for(path)
    if isinstance(geometry, PolygonSoup) and PolygonSoup not in module.WRITES \
            and TriangleMesh in module.WRITES:
        geometry = _soup_to_mesh_unwelded(geometry)
    elif isinstance(geometry, TriangleMesh) and TriangleMesh not in module.WRITES \
            and PolygonSoup in module.WRITES:
        geometry = _mesh_to_soup(geometry)
    if not isinstance(geometry, module.WRITES):
        raise TypeError(f"{os.path.splitext(os.fspath(path))[1]} files cannot hold a "
                        f"{type(geometry).__name__}; they take "
                        + ", ".join(k.__name__ for k in module.WRITES))
    module.write(path, geometry)


def _soup_to_mesh_unwelded(soup):
    m = soup.corners.shape[0]
    return TriangleMesh(soup.points, np.arange(3 * m, dtype=np.int64).reshape(m, 3),
                        face_attributes=soup.face_attributes)
