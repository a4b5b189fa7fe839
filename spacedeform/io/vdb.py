"""OpenVDB files (``.vdb``) through Debian's ``pyopenvdb`` (OpenVDB 10).

``read(path)`` returns a :class:`~spacedeform.geometry.Volume` holding every grid of the file and
the file's metadata; ``write(path, volume)`` writes one back atomically (a temporary file in the
destination folder, renamed when complete). Float and vec3s grids only (what the Python module
handles): the file's grid descriptors are read first, by a small parser of the header, so that a
grid of any other type (double, int, bool, points, ...) is refused with its name and type, and a
truncated file (a grid that ends past the end of the file) or a file that is not a VDB file is
refused before OpenVDB reads anything.
"""
import os
import shutil
import struct
import tempfile

from ..geometry.volume import Volume, import_openvdb
from .atomic import atomic_output
from .errors import GeometryFileError

__all__ = ["read", "write", "grid_descriptors", "VolumeFileError", "SUPPORTED_GRID_TYPES"]

#: OpenVDB's magic number, the first 8 bytes of a .vdb file (little-endian int64).
MAGIC = 0x56444220
#: Tree types spacedeform reads (a ``_HalfFloat`` suffix means 16-bit storage on disk).
SUPPORTED_GRID_TYPES = {"Tree_float_5_4_3": "float", "Tree_vec3s_5_4_3": "vec3s"}
#: The oldest file format version this header parser reads (OpenVDB's
#: OPENVDB_FILE_VERSION_BOOST_UUID: a 36-character UUID; grid instancing parents since 216).
_OLDEST_VERSION = 218


class VolumeFileError(GeometryFileError):
    """A .vdb file that is truncated, not a VDB file, or holds a grid spacedeform cannot handle."""


class _Reader:
    def __init__(self, handle, path, size):
        self.handle, self.path, self.size = handle, path, size

    def take(self, count, what):
        data = self.handle.read(count)
        if len(data) != count:
            raise VolumeFileError(self.path, f"truncated file: it ends inside the header ({what})")
        return data

    def unpack(self, fmt, what):
        return struct.unpack("<" + fmt, self.take(struct.calcsize("<" + fmt), what))

    def string(self, what):
        (length,) = self.unpack("I", what)
        if length > self.size:
            raise VolumeFileError(self.path, f"corrupt header: {what} of {length} bytes")
        return self.take(length, what).decode("utf-8", errors="replace")


def grid_descriptors(path):
    """``[(name, tree_type), ...]`` of a .vdb file, read from its header without OpenVDB.

    Raises :class:`VolumeFileError` for a file that is not a VDB file, one whose header is
    truncated, and one whose grids end past the end of the file.
    """
    name = os.fspath(path)
    size = os.path.getsize(name)
    with open(name, "rb") as handle:
        reader = _Reader(handle, name, size)
        head = handle.read(8)
        if len(head) < 8 or struct.unpack("<q", head)[0] != MAGIC:
            raise VolumeFileError(name, "not an OpenVDB file (no VDB magic number at its start)")
        (version,) = reader.unpack("I", "file version")
        reader.unpack("II", "library version")
        if version < _OLDEST_VERSION:
            raise VolumeFileError(name, f"OpenVDB file format version {version} is too old to check; "
                                        f"spacedeform reads version {_OLDEST_VERSION} and later")
        (has_offsets,) = reader.unpack("B", "grid offsets flag")
        reader.take(36, "UUID")
        (n_meta,) = reader.unpack("i", "metadata count")
        for _ in range(max(n_meta, 0)):
            reader.string("metadata name")
            reader.string("metadata type")
            (length,) = reader.unpack("I", "metadata size")
            reader.take(length, "metadata value")
        if not has_offsets:
            raise VolumeFileError(name, "a VDB file without grid offsets (an old or streamed file) "
                                        "is not supported")
        (n_grids,) = reader.unpack("i", "grid count")
        grids = []
        for index in range(n_grids):
            grid_name = reader.string(f"name of grid {index}").split("\x1e")[0]
            tree_type = reader.string(f"type of grid {grid_name!r}")
            reader.string(f"instance parent of grid {grid_name!r}")
            _, _, end = reader.unpack("qqq", f"offsets of grid {grid_name!r}")
            if end > size:
                raise VolumeFileError(name, f"truncated file: grid {grid_name!r} ends at byte {end}, the "
                                            f"file has {size} bytes")
            grids.append((grid_name, tree_type))
            handle.seek(end)
    return grids


def read(path):
    """A :class:`~spacedeform.geometry.Volume` of every grid in the .vdb file at ``path``."""
    name = os.fspath(path)
    descriptors = grid_descriptors(name)
    for grid_name, tree_type in descriptors:
        base = tree_type.replace("_HalfFloat", "")
        if base not in SUPPORTED_GRID_TYPES:
            value = base.split("_")[1] if base.count("_") >= 1 else base
            raise VolumeFileError(name, f"grid {grid_name!r} has type {tree_type} ({value} values); "
                                        f"spacedeform handles float and vec3s grids only")
    vdb = import_openvdb()
    try:
        grids, metadata = vdb.readAll(name)
    except (TypeError, KeyError, IndexError, OSError, RuntimeError, ValueError) as error:
        raise VolumeFileError(name, f"OpenVDB could not read it (truncated or corrupt?): {error}") from None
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
