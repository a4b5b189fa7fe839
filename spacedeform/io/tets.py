"""Tetrahedral meshes through meshio: MEDIT ``.mesh``, Gmsh ``.msh``, legacy VTK ``.vtk`` and TetGen
``.node``/``.ele`` (reading either file of the pair reads both; writing writes both).

Implementation notes: ``docs/guide/implementation.md``.
"""
import os
import shutil
import subprocess
import sys
import tempfile

import numpy as np

from ..backend.memory import format_bytes, memory_budget
from ..geometry.tets import TetMesh
from .errors import GeometryFileError, irregular_file

WRITES = (TetMesh,)
#: Extension -> meshio's format name.
FORMATS = {".mesh": "medit", ".msh": "gmsh", ".vtk": "vtk", ".node": "tetgen", ".ele": "tetgen"}
#: The reading child's limits: address space beyond its imports, and seconds.
CHILD_MEMORY_BASE, CHILD_MEMORY_PER_BYTE = 256 << 20, 64
CHILD_SECONDS, CHILD_SECONDS_PER_MB = 20.0, 2.0
CHILD = os.path.join(os.path.dirname(os.path.abspath(__file__)), "_meshio_child.py")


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


def _has_content(path):
    """Whether a TetGen file has a line that is neither blank nor a comment (meshio loops forever without)."""
    with open(path, "rb") as handle:
        return any(line.strip() and not line.lstrip().startswith(b"#") for line in handle)


def _read_in_child(name, file_format, size):
    """The arrays meshio reads from ``name``, from a child process under memory and time limits."""
    budget, _ = memory_budget()
    allowance = min(CHILD_MEMORY_BASE + CHILD_MEMORY_PER_BYTE * size, budget)
    seconds = CHILD_SECONDS + CHILD_SECONDS_PER_MB * size / 1e6
    with tempfile.TemporaryDirectory(prefix="spacedeform-tets-") as scratch:
        output = os.path.join(scratch, "mesh.npz")
        try:
            done = subprocess.run([sys.executable, CHILD, name, file_format, output, str(allowance)],
                                  capture_output=True, text=True, timeout=seconds)
        except subprocess.TimeoutExpired:
            raise GeometryFileError(name, f"reading it as a {file_format} mesh took more than {seconds:.0f} s "
                                          f"(a damaged file?)") from None
        if done.returncode == 0:
            with np.load(output, allow_pickle=False) as archive:
                return {key: archive[key] for key in archive.files}
    if done.returncode == 2:
        raise GeometryFileError(name, f"cannot read it as a {file_format} mesh ({done.stderr.strip()})")
    if done.returncode == 3:
        raise GeometryFileError(name, f"reading it as a {file_format} mesh needs more than "
                                      f"{format_bytes(allowance)} of memory for a {format_bytes(size)} file "
                                      f"(a damaged file?)")
    raise GeometryFileError(name, f"meshio failed reading it as a {file_format} mesh (exit status "
                                  f"{done.returncode}: {done.stderr.strip()[-300:]})")


def read(path):
    """The :class:`~spacedeform.TetMesh` of the tetrahedra in the file at ``path``."""
    name = os.fspath(path)
    extension = os.path.splitext(name)[1].lower()
    files = [name]
    if extension in (".node", ".ele"):
        files = list(_pair(name))
        missing = [p for p in files if not os.path.exists(p)]
        if missing:
            raise GeometryFileError(name, f"a TetGen mesh needs both files of the pair; missing {missing}")
        name = files[0]
    for file in files:
        kind = irregular_file(file)
        if kind:
            raise GeometryFileError(file, f"is {kind}, not a file")
        if FORMATS[extension] == "tetgen" and not _has_content(file):
            raise GeometryFileError(file, "empty TetGen file (no line other than comments)")
    arrays = _read_in_child(name, FORMATS[extension], sum(os.path.getsize(f) for f in files))
    if not len(arrays["tets"]):
        raise GeometryFileError(name, f"holds no tetrahedra (cells: {arrays['cell_types'].tolist()})")
    attributes = {key.split("/", 1)[1]: value for key, value in arrays.items() if key.startswith("point_data/")}
    return TetMesh(arrays["points"], arrays["tets"], vertex_attributes=attributes, source=name)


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
