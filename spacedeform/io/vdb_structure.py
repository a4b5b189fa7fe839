"""The structure of an OpenVDB file, walked without OpenVDB, so that a damaged file is refused before
OpenVDB reads it (OpenVDB trusts every count and size it reads: a damaged one makes it allocate that
much, read past a buffer or crash).

Implementation notes: ``docs/guide/implementation.md``.
"""
import ctypes
import ctypes.util
import os
import re
import struct
import zlib
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from .errors import GeometryFileError

__all__ = ["VolumeFileError", "FileStructure", "GridStructure", "read_header", "read_structure",
           "OLDEST_VERSION", "NEWEST_VERSION"]

#: OpenVDB's magic number, the first 8 bytes of a .vdb file (little-endian int64).
MAGIC = 0x56444220
#: File format versions walked: OPENVDB_FILE_VERSION_NODE_MASK_COMPRESSION (222) to OpenVDB 10's (224).
OLDEST_VERSION, NEWEST_VERSION = 222, 224
COMPRESS_ZIP, COMPRESS_ACTIVE_MASK, COMPRESS_BLOSC = 0x1, 0x2, 0x4
#: Value types of the trees walked: components per value.
COMPONENTS = {"Tree_float_5_4_3": 1, "Tree_vec3s_5_4_3": 3}
HALF_SUFFIX = "_HalfFloat"
#: Payload bytes of each map type (Maps.h ``read``); NonlinearFrustumMap: a bounding box, taper,
#: depth, then a second (linear) map with its type name.
MAP_SIZES = {"AffineMap": 128, "UnitaryMap": 128, "ScaleMap": 120, "UniformScaleMap": 120, "TranslationMap": 24,
             "ScaleTranslateMap": 144, "UniformScaleTranslateMap": 144}
FRUSTUM = "NonlinearFrustumMap"
#: Metadata types whose value has a fixed size (OpenVDB reads that many bytes whatever the record says).
METADATA_SIZES = {"bool": 1, "int32": 4, "int64": 8, "float": 4, "double": 8, "vec2i": 8, "vec2s": 8,
                  "vec2d": 16, "vec3i": 12, "vec3s": 12, "vec3d": 24, "vec4i": 16, "vec4s": 16, "vec4d": 32,
                  "mat4s": 64, "mat4d": 128}
DELAYED_LOAD = "__delayedload"
_UUID = re.compile(rb"^[0-9a-fA-F]{8}-[0-9a-fA-F]{4}-[0-9a-fA-F]{4}-[0-9a-fA-F]{4}-[0-9a-fA-F]{12}$")
#: Node sizes: values per node (and mask bytes: a bit per value) of the 32^3 and 16^3 internal nodes and
#: of the 8^3 leaves, and the span of a root child in voxels.
INTERNAL5, INTERNAL4, LEAF = 32 ** 3, 16 ** 3, 8 ** 3
ROOT_SPAN = 4096
#: Per-entry metadata bytes of readCompressedValues, by its flag: inactive values and selection mask.
_INACTIVE_VALUES = {2: 1, 4: 1, 5: 2}
_SELECTION_MASK = (3, 4, 5)
#: Value blocks checked finite at once.
FINITE_BATCH = 1024


class VolumeFileError(GeometryFileError):
    """A .vdb file that is truncated, damaged, not a VDB file, or holds a grid spacedeform cannot handle."""


@dataclass
class GridStructure:
    """What the walk found in one grid: its descriptor, and its node counts (the parent's for an instance)."""

    name: str
    tree_type: str
    parent: str
    grid_pos: int
    block_pos: int
    end_pos: int
    tiles: int = 0
    internal5: int = 0
    internal4: int = 0
    leaves: int = 0
    delayed_load_count: int = 0

    @property
    def half(self):
        return self.tree_type.endswith(HALF_SUFFIX)

    @property
    def base_type(self):
        return self.tree_type[:-len(HALF_SUFFIX)] if self.half else self.tree_type

    @property
    def memory(self):
        """Bytes OpenVDB allocates to hold the grid: node tables of 8-byte (float) or 16-byte (vec3s)
        unions, masks, leaf buffers; the largest temporary value array of a read (measured with
        ``memUsage``: 306 KB per 32^3 + 16^3 + 8^3 chain of float nodes, 605 KB for vec3s); nothing
        for an instance (it shares its parent's tree)."""
        if self.parent:
            return 0
        value = 4 * COMPONENTS.get(self.base_type, 3)
        union = 8 if value <= 4 else 16
        return (self.internal5 * (INTERNAL5 * union + 8300) + self.internal4 * (INTERNAL4 * union + 1100)
                + self.leaves * (LEAF * value + 140) + self.tiles * 96 + self.delayed_load_count * 9
                + INTERNAL5 * value)


@dataclass
class FileStructure:
    """A .vdb file's format version and grids."""

    version: int
    grids: list = field(default_factory=list)

    @property
    def memory(self):
        return sum(grid.memory for grid in self.grids)


class _Cursor:
    """Reads from ``data`` (bytes or mmap) at ``pos``, never past ``end``; ``region`` names what ends there."""

    def __init__(self, data, path, pos, end, region):
        self.data, self.path, self.pos, self.end, self.region = data, path, pos, end, region
        self.where = ""

    def fail(self, message):
        return VolumeFileError(self.path, f"{self.where}{message}")

    def take(self, count, what):
        if count < 0 or self.pos + count > self.end:
            raise self.fail(f"{what} ({count} bytes at byte {self.pos}) runs past {self.region} at byte "
                            f"{self.end}: a truncated or damaged file")
        start = self.pos
        self.pos += count
        return memoryview(self.data)[start:self.pos]

    def unpack(self, fmt, what):
        return struct.unpack("<" + fmt, self.take(struct.calcsize("<" + fmt), what))

    def string(self, what):
        (length,) = self.unpack("I", f"length of {what}")
        return bytes(self.take(length, what)).decode("utf-8", errors="replace")


def _ones(mask):
    """Bits set in a mask (bytes)."""
    return bin(int.from_bytes(mask, "little")).count("1")


@lru_cache(maxsize=1)
def _libblosc():
    """The blosc library OpenVDB decodes with, or None where it cannot be loaded."""
    try:
        library = ctypes.CDLL(ctypes.util.find_library("blosc") or "libblosc.so.1")
    except OSError:
        return None
    library.blosc_cbuffer_validate.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.POINTER(ctypes.c_size_t)]
    library.blosc_cbuffer_validate.restype = ctypes.c_int
    library.blosc_decompress_ctx.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int]
    library.blosc_decompress_ctx.restype = ctypes.c_int
    return library


def _metadata(cursor, what):
    """A MetaMap (count, then name, type, size, value): ``[(name, type, value bytes)]``, sizes checked."""
    (count,) = cursor.unpack("I", f"{what} count")
    if count * 12 > cursor.end - cursor.pos:
        raise cursor.fail(f"{what} count {count} does not fit in the {cursor.end - cursor.pos} bytes left")
    entries = []
    for _ in range(count):
        name = cursor.string(f"{what} name")
        kind = cursor.string(f"type of {what} {name!r}")
        (size,) = cursor.unpack("I", f"size of {what} {name!r}")
        if kind in METADATA_SIZES and size != METADATA_SIZES[kind]:
            raise cursor.fail(f"{what} {name!r} of type {kind} has {size} bytes, not {METADATA_SIZES[kind]}")
        entries.append((name, kind, bytes(cursor.take(size, f"value of {what} {name!r}"))))
    return entries


def _blosc_header(cursor, chunk, expected, what, padded=False):
    """Checks a blosc block's header: its size, and that it decodes to ``expected`` bytes (or, with
    ``padded``, to the BLOSC_PAD_BYTES (128) that OpenVDB's StreamCompression pads 49 to 127 bytes to)."""
    if len(chunk) < 16:
        raise cursor.fail(f"{what}: a blosc block of {len(chunk)} bytes (its header alone takes 16)")
    nbytes, blocksize, cbytes = struct.unpack_from("<III", chunk, 4)
    if padded and 48 < expected < 128:
        expected = 128
    if cbytes != len(chunk) or nbytes != expected or (nbytes and not 0 < blocksize <= nbytes):
        raise cursor.fail(f"{what}: a blosc block of {len(chunk)} bytes whose header says {cbytes} bytes "
                          f"decoding to {nbytes} in blocks of {blocksize}, where {expected} are expected")


def _blosc(cursor, chunk, nbytes, what, padded=False):
    """The bytes a blosc block decodes to (header checked, then decoded by libblosc; empty when
    libblosc cannot be loaded: the sizes are checked, the values only by OpenVDB)."""
    _blosc_header(cursor, chunk, nbytes, what, padded)
    library = _libblosc()
    if library is None:
        return b""
    source = bytes(chunk)
    decoded = ctypes.c_size_t(0)
    if library.blosc_cbuffer_validate(source, len(source), ctypes.byref(decoded)) != 0:
        raise cursor.fail(f"{what}: a corrupt blosc block")
    raw = np.empty(decoded.value, dtype=np.uint8)
    if decoded.value and library.blosc_decompress_ctx(source, raw.ctypes.data, decoded.value, 1) != decoded.value:
        raise cursor.fail(f"{what}: a corrupt blosc block (it does not decode to {decoded.value} bytes)")
    return raw


def _delayed_load(cursor, value, what):
    """Checks OpenVDB's delayed-load record (DelayedLoadMetadata::readValue: a count, then a mask of one
    byte and, unless its size is 0xFFFFFFFF, compressed sizes of eight bytes per entry, each raw or
    blosc); returns its count."""
    if len(value) == 0:
        return 0
    inner = _Cursor(value, cursor.path, 0, len(value), f"the end of {what}")
    inner.where = cursor.where
    (count,) = inner.unpack("I", f"{what} count")
    for itemsize, part in ((1, "mask"), (8, "compressed sizes")):
        (size,) = inner.unpack("I", f"{what} {part} size")
        if itemsize == 8 and size == 0xFFFFFFFF:
            break
        if size > 0:
            _blosc(inner, inner.take(size, f"{what} {part}"), count * itemsize, f"{what} {part}", padded=True)
        else:
            inner.take(count * itemsize, f"{what} {part}")
    return count


def _transform(cursor, nested=False):
    kind = cursor.string("transform type")
    if kind == FRUSTUM and not nested:
        values = np.frombuffer(cursor.take(64, "frustum bounds, taper and depth"), "<f8")
        _transform(cursor, nested=True)
    elif kind in MAP_SIZES:
        values = np.frombuffer(cursor.take(MAP_SIZES[kind], f"{kind} values"), "<f8")
    else:
        raise cursor.fail(f"unknown transform type {kind!r}")
    if not np.isfinite(values).all():
        raise cursor.fail(f"the transform ({kind}) has non-finite values")


class _Grid:
    """The walk of one grid's stream (compression, metadata, transform, topology, buffers)."""

    def __init__(self, cursor, structure):
        self.cursor, self.grid = cursor, structure
        components = COMPONENTS[structure.base_type]
        self.full = 4 * components                        # bytes of a value in tiles, backgrounds
        self.stored = (2 if structure.half else 4) * components
        self.dtype = "<f2" if structure.half else "<f4"
        self.leaf_masks = []
        self.pending = []          # value blocks not yet checked finite: (values, what, where)

    def fail(self, message):
        return self.cursor.fail(message)

    def value(self, what):
        raw = self.cursor.take(self.full, what)
        values = np.frombuffer(raw, "<f4")
        if not np.isfinite(values).all():
            raise self.fail(f"a non-finite {what}")

    def walk(self):
        cursor = self.cursor
        (self.compression,) = cursor.unpack("I", "compression flags")
        if self.compression & ~(COMPRESS_ZIP | COMPRESS_ACTIVE_MASK | COMPRESS_BLOSC):
            raise self.fail(f"unknown compression flags {self.compression:#x}")
        for name, kind, value in _metadata(cursor, "grid metadata"):
            if kind == DELAYED_LOAD:
                self.grid.delayed_load_count = _delayed_load(cursor, value, f"metadata {name!r}")
        _transform(cursor)
        if self.grid.parent:
            if cursor.pos != self.grid.end_pos:
                raise self.fail(f"the instance's stream ends at byte {cursor.pos}, its descriptor says "
                                f"{self.grid.end_pos}")
            return
        cursor.end, cursor.region = self.grid.block_pos, "the grid's data block (where its topology ends)"
        self.topology()
        self.check_finite()
        if cursor.pos != self.grid.block_pos:
            raise self.fail(f"the topology ends at byte {cursor.pos}, the descriptor says {self.grid.block_pos}")
        cursor.end, cursor.region = self.grid.end_pos, "the end of the grid"
        self.buffers()
        self.check_finite()
        if cursor.pos != self.grid.end_pos:
            raise self.fail(f"the value buffers end at byte {cursor.pos}, the descriptor says {self.grid.end_pos}")
        if self.grid.delayed_load_count > self.grid.leaves:
            raise self.fail(f"a delayed-load record of {self.grid.delayed_load_count} entries for "
                            f"{self.grid.leaves} leaves")

    def values(self, count, value_mask, what):
        """One value block (io::readCompressedValues) of ``count`` values under ``value_mask``."""
        cursor = self.cursor
        (flag,) = cursor.take(1, f"{what} compression flag")
        if flag > 6:
            raise self.fail(f"{what}: unknown value compression flag {flag}")
        for _ in range(_INACTIVE_VALUES.get(flag, 0)):
            self.value(f"inactive value of {what}")
        if flag in _SELECTION_MASK:
            cursor.take(len(value_mask), f"selection mask of {what}")
        if self.compression & COMPRESS_ACTIVE_MASK and flag != 6:
            count = _ones(value_mask)
        if self.grid.half and count == 0:
            return
        nbytes = count * self.stored
        if self.compression & (COMPRESS_BLOSC | COMPRESS_ZIP):
            raw = self.chunk(nbytes, what)
        else:
            raw = cursor.take(nbytes, f"values of {what}")
        self.pending.append((np.frombuffer(raw, self.dtype), what, self.cursor.where))
        if len(self.pending) >= FINITE_BATCH:
            self.check_finite()

    def check_finite(self):
        """Check the value blocks read since the last check (in one pass), naming the first bad one."""
        if self.pending and not np.isfinite(np.concatenate([values for values, _, _ in self.pending])).all():
            values, what, where = next(item for item in self.pending if not np.isfinite(item[0]).all())
            raise VolumeFileError(self.cursor.path, f"{where}{int((~np.isfinite(values)).sum())} non-finite "
                                                    f"values (NaN or infinite) in {what}")
        self.pending = []

    def chunk(self, nbytes, what):
        """A zlib or blosc block (unzipFromStream, bloscFromStream): its decoded bytes."""
        cursor = self.cursor
        codec = "blosc" if self.compression & COMPRESS_BLOSC else "zlib"
        (size,) = cursor.unpack("q", f"size of the {codec} block of {what}")
        if size <= 0:
            if -size != nbytes:
                raise self.fail(f"{what}: a raw block of {-size} bytes where {nbytes} are expected")
            return cursor.take(nbytes, f"values of {what}")
        chunk = cursor.take(size, f"{codec} block of {what}")
        if codec == "zlib":
            inflate = zlib.decompressobj()
            try:
                raw = inflate.decompress(chunk, nbytes + 1)
            except zlib.error as error:
                raise self.fail(f"{what}: corrupt zlib block ({error})") from None
            if len(raw) != nbytes or not inflate.eof:
                raise self.fail(f"{what}: a zlib block decoding to {len(raw)} bytes or more where {nbytes} "
                                f"are expected")
            return raw
        return _blosc(cursor, chunk, nbytes, what)

    def topology(self):
        """Tree::readTopology, RootNode::readTopology and the nodes under it."""
        cursor = self.cursor
        (buffers,) = cursor.unpack("i", "buffer count")
        if buffers != 1:
            raise self.fail(f"a tree with {buffers} buffers (OpenVDB writes 1)")
        self.value("background value")
        tiles, children = cursor.unpack("II", "root tile and child counts")
        room = cursor.end - cursor.pos
        need = tiles * (13 + self.full) + children * (12 + 2 * INTERNAL5 // 8 + 1)
        if need > room:
            raise self.fail(f"{tiles} root tiles and {children} root children need at least {need} bytes, the "
                            f"topology has {room} left")
        self.grid.tiles = tiles
        keys = []
        for index in range(tiles):
            keys.append(self.origin(f"root tile {index}"))
            self.value(f"value of root tile {index}")
            (active,) = cursor.take(1, f"state of root tile {index}")
            if active > 1:
                raise self.fail(f"root tile {index}: active flag {active}")
        self.sorted_keys(keys, "root tiles")
        child_keys = []
        for index in range(children):
            child_keys.append(self.origin(f"root child {index}"))
            cursor.where = f"grid {self.grid.name!r}, root child {index}: "
            self.internal(INTERNAL5, f"32^3 node at {child_keys[-1]}")
        cursor.where = f"grid {self.grid.name!r}: "
        self.sorted_keys(child_keys, "root children")
        if set(keys) & set(child_keys):
            raise self.fail("a root tile and a root child at the same origin")

    def origin(self, what):
        key = self.cursor.unpack("iii", f"origin of {what}")
        if any(c % ROOT_SPAN for c in key):
            raise self.fail(f"{what} at {key}, not a multiple of {ROOT_SPAN}")
        return key

    def sorted_keys(self, keys, what):
        if any(a >= b for a, b in zip(keys, keys[1:])):
            raise self.fail(f"{what} are not in increasing order of their origins (OpenVDB writes them so)")

    def internal(self, size, what):
        """InternalNode::readTopology: child mask, value mask, values, then the children."""
        cursor = self.cursor
        mask_bytes = size // 8
        child_mask = cursor.take(mask_bytes, f"child mask of the {what}")
        value_mask = cursor.take(mask_bytes, f"value mask of the {what}")
        if int.from_bytes(child_mask, "little") & int.from_bytes(value_mask, "little"):
            raise self.fail(f"the {what} has slots that are both a child and an active value")
        self.values(size, value_mask, f"the {what}")
        children = _ones(child_mask)
        if size == INTERNAL5:
            self.grid.internal5 += 1
            for index in range(children):
                self.internal(INTERNAL4, f"16^3 node {index} of the {what}")
        else:
            self.grid.internal4 += 1
            masks = cursor.take(children * LEAF // 8, f"leaf masks of the {what}")
            self.leaf_masks += [masks[k:k + LEAF // 8] for k in range(0, len(masks), LEAF // 8)]

    def buffers(self):
        """The leaves' value buffers (LeafNode::readBuffers), in the order of the topology."""
        cursor = self.cursor
        cursor.where = f"grid {self.grid.name!r}, buffers: "
        self.grid.leaves = len(self.leaf_masks)
        for index, mask in enumerate(self.leaf_masks):
            if cursor.take(LEAF // 8, f"value mask of leaf {index}") != mask:
                raise self.fail(f"leaf {index}'s value mask differs from the topology's")
            self.values(LEAF, mask, f"leaf {index}")
        cursor.where = f"grid {self.grid.name!r}: "


def read_header(data, path, newest=NEWEST_VERSION):
    """The :class:`FileStructure` of the header and grid descriptors of ``data`` (grid counts left zero)."""
    size = len(data)
    cursor = _Cursor(data, path, 0, size, "the end of the file")
    if size < 8 or struct.unpack_from("<q", data, 0)[0] != MAGIC:
        raise VolumeFileError(path, "not an OpenVDB file (no VDB magic number at its start)")
    cursor.pos = 8
    (version,) = cursor.unpack("I", "file version")
    cursor.unpack("II", "library version")
    if version < OLDEST_VERSION:
        raise VolumeFileError(path, f"OpenVDB file format version {version} is too old (OpenVDB 2 or older): "
                                    f"spacedeform reads versions {OLDEST_VERSION} to {newest}; save it again "
                                    f"with a newer OpenVDB")
    if version > newest:
        raise VolumeFileError(path, f"OpenVDB file format version {version} is newer than the installed "
                                    f"OpenVDB reads ({newest}), or a damaged header")
    (has_offsets,) = cursor.unpack("B", "grid offsets flag")
    if has_offsets != 1:
        raise VolumeFileError(path, "a VDB file without grid offsets (a streamed file) is not supported"
                              if has_offsets == 0 else f"corrupt header: grid offsets flag {has_offsets}")
    uuid = bytes(cursor.take(36, "UUID"))
    if not _UUID.match(uuid):
        raise VolumeFileError(path, f"corrupt header: the file UUID {uuid!r} is not a UUID")
    structure = FileStructure(version)
    _metadata(cursor, "file metadata")
    (count,) = cursor.unpack("i", "grid count")
    if count < 0 or count * 36 > size - cursor.pos:
        raise VolumeFileError(path, f"corrupt header: {count} grids in the {size - cursor.pos} bytes left")
    names = set()
    for index in range(count):
        unique = cursor.string(f"name of grid {index}")
        name = unique.split("\x1e")[0]
        cursor.where = f"grid {name!r}: "
        tree_type = cursor.string("type")
        parent = cursor.string("instance parent")
        grid_pos, block_pos, end_pos = cursor.unpack("qqq", "offsets")
        if grid_pos != cursor.pos or not (parent or grid_pos <= block_pos <= end_pos) or end_pos > size \
                or end_pos < grid_pos:
            raise cursor.fail(f"offsets {grid_pos}, {block_pos}, {end_pos} do not fit a grid starting at byte "
                              f"{cursor.pos} in a file of {size} bytes (truncated or damaged)")
        if parent and parent.split("\x1e")[0] not in names:
            raise cursor.fail(f"an instance of {parent!r}, which no grid before it is")
        names.add(name)
        structure.grids.append(GridStructure(name, tree_type, parent.split("\x1e")[0], grid_pos, block_pos, end_pos))
        cursor.pos = end_pos
        cursor.where = ""
    return structure


def read_structure(path, newest=NEWEST_VERSION):
    """The :class:`FileStructure` of the .vdb file at ``path``, every grid walked (module docstring).

    Grids of a type other than float and vec3s are left unwalked (callers refuse them by type).
    Raises :class:`VolumeFileError` naming the grid and what is wrong.
    """
    name = os.fspath(path)
    with open(name, "rb") as handle:
        data = handle.read()
    if not data:
        raise VolumeFileError(name, "empty file")
    structure = read_header(data, name, newest)
    walked = {}
    for grid in structure.grids:
        if grid.base_type not in COMPONENTS:
            continue
        cursor = _Cursor(data, name, grid.grid_pos, grid.end_pos, "the end of the grid")
        cursor.where = f"grid {grid.name!r}: "
        _Grid(cursor, grid).walk()
        walked[grid.name] = grid
        if grid.parent:
            source = walked.get(grid.parent)
            if source is None or source.base_type != grid.base_type:
                raise VolumeFileError(name, f"grid {grid.name!r}: an instance of {grid.parent!r}, which has "
                                            f"another type")
            grid.leaves = source.leaves
    return structure
