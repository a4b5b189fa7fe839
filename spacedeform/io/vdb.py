"""OpenVDB files (``.vdb``) through Debian's ``pyopenvdb`` (OpenVDB 10).

Implementation notes: ``docs/guide/implementation.md``.
"""
import os
import shutil
import tempfile

from ..backend.memory import check_memory
from ..geometry.volume import Volume, import_openvdb
from .atomic import atomic_output
from .vdb_structure import NEWEST_VERSION, VolumeFileError, read_header, read_structure

__all__ = ["read", "write", "grid_descriptors", "VolumeFileError", "SUPPORTED_GRID_TYPES"]

#: Tree types spacedeform reads (a ``_HalfFloat`` suffix means 16-bit storage on disk).
SUPPORTED_GRID_TYPES = {"Tree_float_5_4_3": "float", "Tree_vec3s_5_4_3": "vec3s"}
#: OpenVDB reads every value when this is set, instead of mapping the file and reading them on access.
_NO_DELAYED_LOAD = "OPENVDB_DISABLE_DELAYED_LOAD"


def grid_descriptors(path):
    """``[(name, tree_type), ...]`` of a .vdb file, read from its header without OpenVDB.

    Raises :class:`VolumeFileError` for a file that is not a VDB file, one whose header is
    truncated or damaged, and one whose grids end past the end of the file.
    """
    name = os.fspath(path)
    with open(name, "rb") as handle:
        data = handle.read()
    return [(grid.name, grid.tree_type) for grid in read_header(data, name).grids]


def _refuse_unsupported(name, structure):
    for grid in structure.grids:
        if grid.base_type not in SUPPORTED_GRID_TYPES:
            value = grid.base_type.split("_")[1] if grid.base_type.count("_") >= 1 else grid.base_type
            raise VolumeFileError(name, f"grid {grid.name!r} has type {grid.tree_type} ({value} values); "
                                        f"spacedeform handles float and vec3s grids only")


def read(path):
    """A :class:`~spacedeform.geometry.Volume` of every grid in the .vdb file at ``path``."""
    name = os.fspath(path)
    vdb = import_openvdb()
    structure = read_structure(name, min(NEWEST_VERSION, int(vdb.FILE_FORMAT_VERSION)))
    _refuse_unsupported(name, structure)
    counts = ", ".join(f"{grid.name!r}: {grid.leaves} leaves" for grid in structure.grids)
    check_memory(structure.memory, f"reading {name} ({counts})",
                 "free memory or raise the memory limit (a file this size needs this much to read)")
    previous = os.environ.get(_NO_DELAYED_LOAD)
    os.environ[_NO_DELAYED_LOAD] = "1"
    try:
        grids, metadata = vdb.readAll(name)
    except Exception as error:   # noqa: B902 - whatever OpenVDB raises (RuntimeError, KeyError, MemoryError ...)
        raise VolumeFileError(name, f"OpenVDB could not read it ({type(error).__name__}: {error})") from None
    finally:
        if previous is None:
            del os.environ[_NO_DELAYED_LOAD]
        else:
            os.environ[_NO_DELAYED_LOAD] = previous
    for grid, walked in zip(grids, structure.grids):
        if grid.leafCount() != walked.leaves:
            raise VolumeFileError(name, f"grid {walked.name!r}: OpenVDB read {grid.leafCount()} leaves, the "
                                        f"file's structure has {walked.leaves}")
    return Volume(grids, metadata, source=name)


def write(path, volume):
    """Write ``volume`` (its grids and file metadata) to ``path`` atomically."""
    vdb = import_openvdb()
    target = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(target))
    with atomic_output(target) as handle:
        fd, scratch = tempfile.mkstemp(prefix="." + os.path.basename(target) + ".", suffix=".vdb",
                                       dir=folder)
        os.close(fd)
        try:
            vdb.write(scratch, list(volume.grids), dict(volume.metadata))
            with open(scratch, "rb") as written:
                shutil.copyfileobj(written, handle, 1 << 22)
        finally:
            os.unlink(scratch)


WRITES = (Volume,)
