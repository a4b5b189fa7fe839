"""Tetrahedral meshes through meshio: MEDIT ``.mesh``, Gmsh ``.msh``, legacy VTK ``.vtk`` and TetGen
``.node``/``.ele`` (reading either file of the pair reads both; writing writes both).

Only the tetrahedra of a file are kept (its other cells, e.g. boundary triangles, are dropped);
point data arrays with one value per vertex become ``vertex_attributes`` (not the formats' own
reference numbers, ``medit:ref`` and the like). Writes are atomic: into
a temporary folder beside the target, then renamed.
"""
import os
import shutil
import tempfile

import numpy as np

from ..geometry.tets import TetMesh
from .errors import GeometryFileError

WRITES = (TetMesh,)
#: Extension -> meshio's format name.
FORMATS = {".mesh": "medit", ".msh": "gmsh", ".vtk": "vtk", ".node": "tetgen", ".ele": "tetgen"}


def _meshio():
    try:
        import meshio
    except ImportError as error:  # pragma: no cover - meshio is a dependency
        raise ImportError(f"tetrahedral mesh files need meshio ({error})") from None
    return meshio


def _pair(path):
    """The ``.node`` and ``.ele`` paths of a TetGen pair."""
    stem = os.path.splitext(os.fspath(path))[0]
    return stem + ".node", stem + ".ele"


def read(path):
    """The :class:`~spacedeform.TetMesh` of the tetrahedra in the file at ``path``."""
    name = os.fspath(path)
    extension = os.path.splitext(name)[1].lower()
    if extension in (".node", ".ele"):
        missing = [p for p in _pair(name) if not os.path.isfile(p)]
        if missing:
            raise GeometryFileError(name, f"a TetGen mesh needs both files of the pair; missing {missing}")
        name = _pair(name)[0]
    meshio = _meshio()
    try:
        mesh = meshio.read(name, file_format=FORMATS[extension])
    except Exception as error:   # meshio raises many kinds for truncated or foreign files
        raise GeometryFileError(name, f"cannot read it as a {FORMATS[extension]} mesh ({type(error).__name__}: "
                                      f"{error})") from None
    tets = [block.data for block in mesh.cells if block.type == "tetra"]
    if not tets:
        raise GeometryFileError(name, f"holds no tetrahedra (cells: {sorted({b.type for b in mesh.cells})})")
    attributes = {key: np.asarray(value) for key, value in mesh.point_data.items()   # (not meshio's own
                  if len(value) == len(mesh.points) and ":" not in key}                 # "medit:ref", ...)
    return TetMesh(mesh.points, np.concatenate(tets), vertex_attributes=attributes, source=name)


def write(path, tetmesh):
    """Write ``tetmesh`` to ``path`` atomically (both files of a TetGen pair)."""
    meshio = _meshio()
    target = os.fspath(path)
    extension = os.path.splitext(target)[1].lower()
    folder = os.path.dirname(os.path.abspath(target))
    mesh = meshio.Mesh(tetmesh.vertices, [("tetra", tetmesh.tets)],
                       point_data={k: v for k, v in tetmesh.vertex_attributes.items()})
    scratch = tempfile.mkdtemp(prefix="." + os.path.basename(target) + ".", dir=folder)
    try:
        written = os.path.join(scratch, "mesh" + extension)
        meshio.write(written, mesh, file_format=FORMATS[extension])
        outputs = ([(os.path.join(scratch, "mesh" + e), p) for e, p in zip((".node", ".ele"), _pair(target))]
                   if FORMATS[extension] == "tetgen" else [(written, target)])
        for source, destination in outputs:
            os.replace(source, destination)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
