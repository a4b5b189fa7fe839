"""Point-cloud files read and written chunk by chunk, so that memory is bounded by the chunk.

Implementation notes: ``docs/guide/implementation.md``.
"""
import copy
import os
import re
import shutil
import tempfile

import numpy as np
import plyfile

from ..geometry import GeometryError, PointCloud
from ._text import floats
from .atomic import atomic_output
from .errors import GeometryFileError, irregular_file
from .las import _XYZ, _quantise, check_header

__all__ = ["STREAMED_EXTENSIONS", "RANGE_EXTENSIONS", "open_chunks", "chunk_writer"]

#: Inputs that stream; of those, the ones a cluster splits into point ranges read directly.
STREAMED_EXTENSIONS = (".las", ".laz", ".ply", ".pcd", ".xyz", ".e57")
RANGE_EXTENSIONS = (".las", ".laz", ".ply", ".pcd")
#: Bytes read per block by the line-by-line XYZ reader.
XYZ_BLOCK = 1 << 24


def _extension(path):
    return os.path.splitext(os.fspath(path))[1].lower()


def _scratch_dir():
    """A private scratch folder, in memory (/dev/shm) where the system has one."""
    base = "/dev/shm" if os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK) else None
    return tempfile.mkdtemp(prefix="spacedeform-chunks-", dir=base)


def open_chunks(path):
    """A chunk reader of the point-cloud file ``path`` (by its extension, case-insensitive).

    Returns
    -------
    reader
        ``reader.count`` (int, the points), ``reader.read(start, stop)`` (a PointCloud of points
        ``start:stop``), ``reader.chunks(size)`` (yields ``(start, cloud)`` in order) and
        ``reader.close()``; usable as a context manager.

    Raises
    ------
    GeometryFileError
        For an extension that does not stream, a damaged file, or a variant that has no fixed
        rows (ascii PLY and PCD, compressed PCD, PLY list properties or other elements).
    """
    ext = _extension(path)
    readers = {".las": LasChunks, ".laz": LasChunks, ".ply": PlyChunks, ".pcd": PcdChunks, ".xyz": XyzChunks,
               ".e57": E57Chunks}
    if ext not in readers:
        raise GeometryFileError(path, f"does not stream ({ext or 'no extension'}); streamed formats: "
                                      + ", ".join(STREAMED_EXTENSIONS))
    irregular = irregular_file(path)        # a missing file: FileNotFoundError naming it
    if irregular:
        raise GeometryFileError(path, f"is {irregular}, not a file")
    return readers[ext](os.fspath(path))


class _Chunks:
    """What every chunk reader shares: iteration in order, the context manager, range checks."""

    count = 0

    def chunks(self, size):
        """Yield ``(start, cloud)`` for the points in chunks of ``size``."""
        if size < 1:
            raise ValueError(f"chunk_points must be a positive integer, not {size!r}")
        for start in range(0, self.count, size):
            yield start, self.read(start, min(start + size, self.count))

    def _check_range(self, start, stop):
        if not 0 <= start <= stop <= self.count:
            raise ValueError(f"point range {start}:{stop} is not within the {self.count} points of {self.path}")

    def close(self):
        """Release the file (and any scratch folder)."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class LasChunks(_Chunks):
    """LAS / LAZ points in ranges through laspy (a LAZ file seeks by its chunk table)."""

    def __init__(self, path):
        import laspy  # imported with the first LAS file (0.14 s), not with spacedeform

        self.path = path
        check_header(path)
        try:
            self._reader = laspy.open(path)
        except Exception as exc:     # laspy / lazrs raise several kinds for damaged files
            raise GeometryFileError(path, f"cannot read LAS/LAZ: {exc}") from None
        self.header = self._reader.header
        self.count = int(self.header.point_count)
        self._position = 0

    def read(self, start, stop):
        self._check_range(start, stop)
        try:
            if start != self._position:
                self._reader.seek(start)
            points = self._reader.read_points(stop - start)
        except Exception as exc:
            raise GeometryFileError(self.path, f"cannot read points {start}:{stop}: {exc}") from None
        if len(points) != stop - start:
            raise GeometryFileError(self.path, f"header announces {self.count} points, the file ends at "
                                               f"{start + len(points)}")
        self._position = stop
        return las_cloud(points, self.header)

    def cloud_of(self, records):
        """The PointCloud of raw point records of this file (a structured array, as read)."""
        import laspy

        return las_cloud(laspy.ScaleAwarePointRecord(records, self.header.point_format, self.header.scales,
                                                     self.header.offsets), self.header)

    def close(self):
        self._reader.close()


def las_cloud(record, header):
    """The PointCloud of a laspy point record, as :func:`spacedeform.io.las.read` builds it."""
    raw = record.array
    scales, offsets = header.scales, header.offsets
    with np.errstate(over="ignore", invalid="ignore"):
        points = np.column_stack([raw[a].astype(np.float64) * scales[i] + offsets[i] for i, a in enumerate(_XYZ)])
    attributes = {name: raw[name].copy() if name in raw.dtype.names else np.array(record[name])
                  for name in record.point_format.dimension_names if name not in _XYZ}
    return PointCloud(points, attributes=attributes, source={"format": "las", "header": header, "raw": raw.copy()})


class _ScratchChunks(_Chunks):
    """A binary format whose rows are fixed: a chunk is its header (counts patched) and its rows
    copied to a scratch file, decoded by the format's own reader."""

    def __init__(self, path):
        self.path = path
        self._scratch = _scratch_dir()

    def _decode(self, head, rows, count):
        from . import read

        scratch = os.path.join(self._scratch, "chunk" + _extension(self.path))
        with open(scratch, "wb") as handle:
            handle.write(self.patched_header(head, count))
            handle.write(rows)
        try:
            return read(scratch)
        except GeometryFileError as exc:
            raise GeometryFileError(self.path, str(exc).split(": ", 1)[-1]) from None

    def close(self):
        shutil.rmtree(self._scratch, ignore_errors=True)


class PlyChunks(_ScratchChunks):
    """Binary PLY point clouds: the vertex rows through plyfile's memory map."""

    def __init__(self, path):
        super().__init__(path)
        try:
            ply = plyfile.PlyData.read(path, mmap="r")
        except Exception as exc:
            self.close()
            raise GeometryFileError(path, f"cannot parse PLY: {exc}") from None
        others = [element.name for element in ply.elements if element.name != "vertex"]
        problem = ("is ascii PLY" if ply.text else
                   f"has elements other than vertex ({', '.join(others)})" if others else
                   "has no vertex element" if "vertex" not in [e.name for e in ply.elements] else
                   "has vertex list properties" if any(isinstance(p, plyfile.PlyListProperty)
                                                       for p in ply["vertex"].properties) else None)
        if problem:
            self.close()
            raise GeometryFileError(path, f"{problem}: only binary PLY point clouds of fixed rows stream "
                                          f"(read it in memory: spacedeform deform without --stream)")
        self._rows = ply["vertex"].data
        self.count = len(self._rows)
        with open(path, "rb") as handle:
            head = handle.read(len(ply.header) + (1 << 16))
        self._head = head[:head.index(b"\n", head.index(b"end_header")) + 1]

    def read(self, start, stop):
        self._check_range(start, stop)
        return self._decode(self._head, self._rows[start:stop].tobytes(), stop - start)

    @staticmethod
    def patched_header(head, count):
        return ply_header(head, count)


def ply_header(head, count):
    """A PLY header (bytes) with its vertex count set to ``count``."""
    return re.sub(rb"(?m)^element vertex \d+", b"element vertex %d" % count, head, count=1)


class PcdChunks(_ScratchChunks):
    """Binary PCD point clouds: the rows through a NumPy memory map at the header's end."""

    def __init__(self, path):
        from .pcd import _dtype, _parse_header

        super().__init__(path)
        with open(path, "rb") as handle:
            head = handle.read(1 << 16)
        header, offset, _ = _parse_header(path, head)
        mode = (header.get("DATA", ([""], 0))[0] or [""])[0].lower()
        if mode != "binary":
            self.close()
            raise GeometryFileError(path, f"DATA {mode or '?'}: only DATA binary PCD streams "
                                          f"(read it in memory: spacedeform deform without --stream)")
        try:
            values = {key: header[key][0] for key in ("FIELDS", "SIZE", "TYPE")}
            counts = [int(c) for c in header.get("COUNT", (["1"] * len(values["FIELDS"]), 0))[0]]
            dtype = np.dtype([(f"f{i}", _dtype(path, t.upper(), int(s)), (c,)) if c > 1 else
                              (f"f{i}", _dtype(path, t.upper(), int(s)))
                              for i, (t, s, c) in enumerate(zip(values["TYPE"], values["SIZE"], counts))])
            points = int(header["POINTS"][0][0]) if "POINTS" in header else \
                int(header["WIDTH"][0][0]) * int(header.get("HEIGHT", (["1"], 0))[0][0])
        except (KeyError, ValueError, IndexError):
            self.close()
            raise GeometryFileError(path, "header FIELDS / SIZE / TYPE / COUNT / POINTS do not describe the rows "
                                          "(read it in memory for the details)") from None
        size = os.path.getsize(path)
        if size - offset < points * dtype.itemsize:
            self.close()
            raise GeometryFileError(path, f"binary payload has {size - offset} bytes, {points} points need "
                                          f"{points * dtype.itemsize} (truncated)")
        self.count = points
        self.width = int(header.get("WIDTH", ([points], 0))[0][0])
        self.height = int(header.get("HEIGHT", (["1"], 0))[0][0])
        self._head = head[:offset]
        self._rows = np.memmap(path, np.dtype((np.void, dtype.itemsize)), "r", offset, (points,))

    def read(self, start, stop):
        self._check_range(start, stop)
        cloud = self._decode(self._head, self._rows[start:stop].tobytes(), stop - start)
        cloud.source.update(width=self.width, height=self.height)    # the whole file's organisation
        return cloud

    @staticmethod
    def patched_header(head, count, width=None, height=1):
        return pcd_header(head, count, count if width is None else width, height)


def pcd_header(head, count, width, height):
    """A PCD header (bytes) with its WIDTH, HEIGHT and POINTS set."""
    for key, value in ((b"WIDTH", width), (b"HEIGHT", height), (b"POINTS", count)):
        head = re.sub(rb"(?m)^" + key + rb" .*$", key + b" %d" % value, head, count=1)
    return head


class XyzChunks(_Chunks):
    """XYZ text read line by line; a first pass counts the points and decides, as
    :mod:`spacedeform.io.xyz` does for the whole file, whether columns 4-6 are normals."""

    def __init__(self, path):
        self.path = path
        self.count, self.width, unit = 0, None, True
        for number, tokens in self._rows():
            if self.width is None:
                self.width = len(tokens)
                if self.width < 3:
                    raise GeometryFileError(path, f"{self.width} columns, need at least x y z", line=number)
            elif len(tokens) != self.width:
                raise GeometryFileError(path, f"{len(tokens)} columns, the first line has {self.width}", line=number)
            if unit and self.width == 6:
                unit = abs(np.linalg.norm(floats(path, [tokens[3:]], [number], "coordinate")) - 1.0) < 1e-3
            self.count += 1
        self.normals = self.width == 6 and unit
        self._iterator, self._position = None, 0

    def _rows(self):
        """``(line number, tokens)`` of the non-empty lines (LF, CRLF and CR endings)."""
        number, carry = 0, b""
        with open(self.path, "rb") as handle:
            while True:
                block = handle.read(XYZ_BLOCK)
                data = carry + block
                if block:
                    cut = max(data.rfind(b"\n"), data.rfind(b"\r"))
                    if cut == len(data) - 1 and data.endswith(b"\r"):     # a CRLF may straddle two blocks
                        cut = max(data.rfind(b"\n", 0, cut), data.rfind(b"\r", 0, cut))
                    data, carry = data[:cut + 1], data[cut + 1:]
                for line in data.decode("utf-8", errors="surrogateescape").splitlines():
                    number += 1
                    tokens = line.split("#", 1)[0].replace(",", " ").split()
                    if tokens:
                        yield number, tokens
                if not block:
                    return

    def read(self, start, stop):
        self._check_range(start, stop)
        if self.count == 0:
            return PointCloud(np.zeros((0, 3)), source={"format": "xyz"})
        if self._iterator is None or start != self._position:
            self._iterator, self._position = self._rows(), 0
            for _ in range(start):
                next(self._iterator)
        rows = [next(self._iterator) for _ in range(stop - start)]
        self._position = stop
        values = floats(self.path, [t for _, t in rows], [n for n, _ in rows], "coordinate").reshape(-1, self.width)
        extra = values[:, 3:]
        return PointCloud(values[:, :3], normals=extra if self.normals else None,
                          attributes={"extra": extra.copy()} if self.width > 3 and not self.normals else {},
                          source={"format": "xyz"})


#: Points per block of the E57 reader.
E57_BLOCK = 1 << 18
#: E57 point fields kept, and the attribute names they become.
E57_FIELDS = {"intensity": "intensity", "colorRed": "red", "colorGreen": "green", "colorBlue": "blue"}


class E57Chunks(_Chunks):
    """E57 scans through pye57 (libE57): the points of every scan in turn, in world coordinates
    (each scan's pose, a rotation quaternion and a translation, applied), with their intensity
    and colour (attributes ``intensity``, ``red``, ``green``, ``blue``) and the index of their scan
    (``scan``, uint32), so that a chunk may span scans. Points are read sequentially, in blocks of
    :data:`E57_BLOCK` (libE57's compressed-vector reader); reading backwards starts again."""

    def __init__(self, path):
        import pye57

        self.path = path
        try:
            self._file = pye57.E57(path)
            self.scans = []
            for index in range(self._file.scan_count):
                header = self._file.get_header(index)
                self.scans.append((header, int(header.point_count)))
        except Exception as exc:      # libE57 raises its own kinds
            raise GeometryFileError(path, f"cannot read E57: {exc}") from None
        self.count = sum(count for _, count in self.scans)
        self._blocks, self._pending, self._position = None, None, 0

    def _all_blocks(self):
        """Yield ``(scan, world points, kept fields)`` blocks of every scan in order."""
        for index, (header, count) in enumerate(self.scans):
            fields = [name for name in ("cartesianX", "cartesianY", "cartesianZ") + tuple(E57_FIELDS)
                      if name in header.point_fields]
            if not {"cartesianX", "cartesianY", "cartesianZ"} <= set(fields):
                raise GeometryFileError(self.path, f"scan {index} has no cartesian coordinates")
            if count == 0:
                continue
            data, buffers = self._file.make_buffers(fields, min(E57_BLOCK, count))
            reader = header.points.reader(buffers)
            rotation = np.asarray(header.rotation_matrix, np.float64)
            translation = np.asarray(header.translation, np.float64)
            try:
                while True:
                    n = reader.read()
                    if n == 0:
                        break
                    local = [np.asarray(data[a][:n], np.float64) for a in ("cartesianX", "cartesianY", "cartesianZ")]
                    points = np.column_stack([local[0] * r[0] + local[1] * r[1] + local[2] * r[2] + t
                                              for r, t in zip(rotation, translation)])
                    yield index, points, {E57_FIELDS[f]: data[f][:n].copy() for f in E57_FIELDS if f in fields}
            finally:
                reader.close()

    def _take(self, count):
        """The next ``count`` points as ``(scan, points, kept)`` pieces."""
        pieces = []
        while count > 0:
            index, points, kept = self._pending if self._pending is not None else next(self._blocks)
            self._pending = None
            if len(points) > count:
                self._pending = (index, points[count:], {k: v[count:] for k, v in kept.items()})
                points, kept = points[:count], {k: v[:count] for k, v in kept.items()}
            pieces.append((index, points, kept))
            count -= len(points)
        return pieces

    def read(self, start, stop):
        self._check_range(start, stop)
        if self._blocks is None or start != self._position:
            self._blocks, self._pending = self._all_blocks(), None
            self._take(start)
        parts = self._take(stop - start)
        self._position = stop
        if not parts:
            return PointCloud(np.zeros((0, 3)), source={"format": "e57"})
        names = set.intersection(*(set(kept) for _, _, kept in parts))
        attributes = {name: np.concatenate([kept[name] for _, _, kept in parts]) for name in sorted(names)}
        attributes["scan"] = np.concatenate([np.full(len(p), i, np.uint32) for i, p, _ in parts])
        return PointCloud(np.vstack([p for _, p, _ in parts]), attributes=attributes,
                          source={"format": "e57", "path": self.path})

    def close(self):
        self._file.close()


def chunk_writer(path, reader):
    """A writer of the deformed chunks of ``reader`` (from :func:`open_chunks`) into ``path``.

    Use as ``with chunk_writer(path, reader) as write: write(cloud)`` for the chunks in order; on
    a clean exit the file is complete and replaces ``path`` atomically, on an error nothing is left.
    LAS/LAZ output needs LAS/LAZ input (its header), E57 output E57 input; other outputs take any.
    """
    ext = _extension(path)
    if ext in (".las", ".laz"):
        if not isinstance(reader, LasChunks):
            raise GeometryFileError(path, "streamed LAS/LAZ output needs a LAS/LAZ input (its header, scales and "
                                          "offsets); write this cloud in memory instead")
        return LasWriter(path, reader)
    if ext == ".e57":
        if not isinstance(reader, E57Chunks):
            raise GeometryFileError(path, "streamed E57 output needs an E57 input (its scans and poses)")
        return E57Writer(path, reader)
    if ext in (".ply", ".pcd", ".xyz"):
        return ScratchWriter(path, reader)
    raise GeometryFileError(path, f"streamed output does not write {ext or 'files without extension'}; "
                                  f"it writes .las .laz .ply .pcd .xyz .e57")


class _Writer:
    """A context manager around the atomic output; subclasses define ``__call__``."""

    def __init__(self, path, reader):
        self.path, self.reader, self.written = os.fspath(path), reader, 0
        self._context = atomic_output(self.path, "wb")

    def __enter__(self):
        self.out = self._context.__enter__()
        return self

    def __exit__(self, kind, value, trace):
        try:
            if kind is None:
                if self.written != self.reader.count:
                    raise ValueError(f"{self.path}: {self.written} points written of {self.reader.count}")
                self.finish()
        except BaseException as error:
            self._context.__exit__(type(error), error, error.__traceback__)
            raise
        return self._context.__exit__(kind, value, trace)

    def finish(self):
        """Complete the file (header counts, trailing records)."""


class LasWriter(_Writer):
    """Appends LAS/LAZ records through laspy's ``LasWriter`` with the input's header; laspy grows the
    header's bounds and counts with each chunk and rewrites it at the end, as for a whole file."""

    def __enter__(self):
        import laspy

        super().__enter__()
        self.header = las_output_header(self.reader)
        self._las = laspy.LasWriter(self.out, self.header, do_compress=_extension(self.path) == ".laz",
                                    closefd=False)
        return self

    def __call__(self, cloud):
        self.write_records(las_records(cloud, self.header).array)

    def write_records(self, records):
        """Append output point records (a structured array of :func:`las_records`, in this header's format)."""
        import laspy

        self._las.write_points(laspy.ScaleAwarePointRecord(records, self.header.point_format, self.header.scales,
                                                           self.header.offsets))
        if self.written == 0:
            self._first = copy.deepcopy(self._las.header.vlrs.get("ExtraBytesVlr"))
        self.written += len(records)

    def finish(self):
        # laspy grows an extra-bytes field's min / max with ``points[..., 0]`` per write: for a
        # one-element field that is the first point of the write, so a whole-file write records
        # the file's first point; keep the first chunk's values there (the others are min / max)
        extra = self._las.header.vlrs.get("ExtraBytesVlr")
        for ours, first in zip(extra[0].extra_bytes_structs if extra else (),
                               self._first[0].extra_bytes_structs if self.written and extra else ()):
            if ours.num_elements() == 1:
                ours._min, ours._max = first._min, first._max
        if self.header.version.minor >= 4 and self.header.evlrs is not None:
            self._las.write_evlrs(self.header.evlrs)
        self._las.close()


def las_output_header(reader):
    """The header that LAS/LAZ output of ``reader``'s points (a :class:`LasChunks`) is written with: the input's,
    as spacedeform.io.las.write hands it to laspy (LasData syncs it to the point format)."""
    import laspy

    return laspy.LasData(copy.deepcopy(reader.header)).header


def las_records(cloud, header):
    """The output point records (a laspy ``ScaleAwarePointRecord`` in ``header``'s format) of a deformed LAS
    chunk ``cloud``: the records it was read with (``cloud.source['raw']``), its attributes set, its points
    quantised by the header's scales and offsets."""
    import laspy

    source = cloud.source if isinstance(cloud.source, dict) else {}
    raw = source.get("raw")
    if raw is None or len(raw) != len(cloud):
        raise GeometryError("a streamed LAS chunk must keep the records it was read with (cloud.source['raw'])")
    record = laspy.ScaleAwarePointRecord(raw.copy(), header.point_format, header.scales, header.offsets)
    array = record.array
    for name, value in cloud.attributes.items():
        if name in array.dtype.names:
            array[name] = value
        elif name in record.point_format.dimension_names:
            record[name] = value
    xyz = _quantise(cloud.points, np.asarray(header.scales), np.asarray(header.offsets))
    for i, axis in enumerate(_XYZ):
        array[axis] = xyz[:, i]
    return record


class ScratchWriter(_Writer):
    """PLY, PCD and XYZ output: each chunk written by the format's own writer to a scratch file,
    its rows appended here; the header of the first, with the whole file's counts, goes first."""

    def __init__(self, path, reader):
        super().__init__(path, reader)
        self.ext = _extension(path)
        self._scratch = _scratch_dir()

    def __call__(self, cloud):
        from . import write

        if self.written == 0 and len(cloud) == 0:
            return
        scratch = os.path.join(self._scratch, "chunk" + self.ext)
        write(scratch, cloud)
        with open(scratch, "rb") as handle:
            data = handle.read()
        end = self._header_end(data)
        if self.written == 0:
            self.out.write(self._whole_header(data[:end], cloud))
        self.out.write(data[end:])
        self.written += len(cloud)

    def _header_end(self, data):
        if self.ext == ".ply":
            return data.index(b"end_header") + len(b"end_header\n")
        if self.ext == ".pcd":
            return re.search(rb"(?m)^DATA [^\n]*\n", data).end()
        return 0

    def _whole_header(self, head, cloud):
        n = self.reader.count
        if self.ext == ".ply":
            return ply_header(head, n)
        if self.ext == ".pcd":         # as spacedeform.io.pcd.write: the source's organisation if it fits
            source = cloud.source if isinstance(cloud.source, dict) and cloud.source.get("format") == "pcd" else {}
            width, height = source.get("width", n), source.get("height", 1)
            return pcd_header(head, n, *((width, height) if width * height == n else (n, 1)))
        return head

    def finish(self):
        if self.written == 0:          # an empty cloud: the format's own empty file
            from . import write

            scratch = os.path.join(self._scratch, "chunk" + self.ext)
            write(scratch, self.reader.read(0, 0))
            with open(scratch, "rb") as handle:
                self.out.write(handle.read())

    def __exit__(self, kind, value, trace):
        try:
            return super().__exit__(kind, value, trace)
        finally:
            shutil.rmtree(self._scratch, ignore_errors=True)


class E57Writer(_Writer):
    """E57 output: one scan per input scan (its name and pose), points in the scan's own frame (the
    pose undone). Each scan's rows go to scratch files on disk, beside the output, as their chunks
    arrive; once its last chunk is in, they are memory-mapped and written through pye57 (which copies
    them to libE57 in blocks of 5 million points), so the process's own memory stays bounded by the
    chunk and those blocks whatever the scan's size. The E57 file itself is written beside the output,
    then copied into the atomic output."""

    def __enter__(self):
        import pye57

        super().__enter__()
        self._scratch = tempfile.mkdtemp(prefix=".spacedeform-e57-", dir=os.path.dirname(os.path.abspath(self.path)))
        self._scratch_file = os.path.join(self._scratch, "out.e57")
        self._e57 = pye57.E57(self._scratch_file, mode="w")
        self._scan, self._rows, self._dtypes = 0, 0, {}
        return self

    def __call__(self, cloud):
        self.written += len(cloud)
        scans = np.asarray(cloud.attributes["scan"])
        for index in np.unique(scans):          # the chunks come in scan order
            while self._scan < index:
                self._write_scan()
            self._append(cloud, scans == index)

    def _append(self, cloud, rows):
        """The rows ``rows`` of ``cloud`` (of the current scan) appended to the scan's scratch files."""
        header, _ = self.reader.scans[self._scan]
        rotation = np.asarray(header.rotation_matrix, np.float64)
        offset = cloud.points[rows] - np.asarray(header.translation, np.float64)
        data = {axis: offset[:, 0] * rotation[0, k] + offset[:, 1] * rotation[1, k] + offset[:, 2] * rotation[2, k]
                for k, axis in enumerate(("cartesianX", "cartesianY", "cartesianZ"))}
        for field, name in E57_FIELDS.items():
            if name in cloud.attributes:
                data[field] = np.asarray(cloud.attributes[name])[rows]
        for field, values in data.items():
            self._dtypes.setdefault(field, values.dtype)
            with open(os.path.join(self._scratch, field), "ab") as handle:
                handle.write(np.ascontiguousarray(values, dtype=self._dtypes[field]).tobytes())
        self._rows += int(rows.sum())

    def _write_scan(self):
        header, _ = self.reader.scans[self._scan]
        data = {}
        for field, dtype in self._dtypes.items():
            path = os.path.join(self._scratch, field)
            data[field] = (np.memmap(path, dtype=dtype, mode="r", shape=(self._rows,)) if self._rows
                           else np.zeros(0, dtype=dtype))
        if not data:
            data = {axis: np.zeros(0) for axis in ("cartesianX", "cartesianY", "cartesianZ")}
        self._e57.write_scan_raw(data, name=header["name"].value(), rotation=header.rotation,
                                 translation=header.translation)
        del data
        for field in self._dtypes:
            os.remove(os.path.join(self._scratch, field))
        self._dtypes, self._rows = {}, 0
        self._scan += 1

    def finish(self):
        while self._scan < len(self.reader.scans):
            self._write_scan()
        self._e57.close()
        with open(self._scratch_file, "rb") as handle:
            shutil.copyfileobj(handle, self.out, 1 << 24)

    def __exit__(self, kind, value, trace):
        try:
            return super().__exit__(kind, value, trace)
        finally:
            shutil.rmtree(self._scratch, ignore_errors=True)
