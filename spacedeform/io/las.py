"""ASPRS LAS and LAZ point clouds through ``laspy`` (LAZ with the ``lazrs`` backend).

Implementation notes: ``docs/guide/implementation.md``.
"""
import copy
import os
import struct

import numpy as np

from ..backend.memory import check_memory
from ..geometry import GeometryError, PointCloud
from .atomic import atomic_output
from .errors import GeometryFileError

WRITES = (PointCloud,)
_XYZ = ("X", "Y", "Z")


#: Bytes of a point record of each LAS point format (without extra bytes).
POINT_SIZES = (20, 28, 26, 34, 57, 63, 30, 36, 38, 59, 67)
#: Smallest public header by minor version (1.0 to 1.4), and a VLR header.
HEADER_SIZES = (227, 227, 227, 235, 375)
VLR_HEADER = 54


def check_header(path):
    """Check the public header block and the VLR headers of a LAS/LAZ file against its size before laspy
    reads it (laspy trusts the counts: a damaged VLR count loops for hours, a damaged point count
    allocates that much); returns the point count and record length."""
    with open(path, "rb") as handle:
        head = handle.read(375)
        size = os.fstat(handle.fileno()).st_size
        if len(head) < 227 or head[:4] != b"LASF":
            raise GeometryFileError(path, "not a LAS file (no LASF signature and 227-byte header)")
        major, minor = head[24], head[25]
        header_size, offset, vlrs = struct.unpack_from("<HII", head, 94)
        point_format, record = head[104] & 0x3F, struct.unpack_from("<H", head, 105)[0]
        count = struct.unpack_from("<I", head, 107)[0]
        if major != 1 or minor > 4:
            raise GeometryFileError(path, f"LAS version {major}.{minor} (spacedeform reads 1.0 to 1.4)")
        if not HEADER_SIZES[minor] <= header_size <= offset <= size:
            raise GeometryFileError(path, f"header of {header_size} bytes and points at byte {offset} do not fit "
                                          f"a LAS {major}.{minor} file of {size} bytes (truncated or damaged)")
        if minor == 4:
            count = max(count, struct.unpack_from("<Q", head, 247)[0])
        if point_format >= len(POINT_SIZES) or record < POINT_SIZES[point_format]:
            raise GeometryFileError(path, f"point format {point_format} with {record}-byte records")
        position = header_size
        for index in range(vlrs):
            handle.seek(position)
            vlr = handle.read(VLR_HEADER)
            if len(vlr) < VLR_HEADER or position + VLR_HEADER + struct.unpack_from("<H", vlr, 20)[0] > offset:
                raise GeometryFileError(path, f"VLR {index} of {vlrs} runs past the point data at byte {offset} "
                                              f"(a damaged VLR count or length)")
            position += VLR_HEADER + struct.unpack_from("<H", vlr, 20)[0]
    compressed = head[104] & 0x80 or os.fspath(path).lower().endswith(".laz")
    if not compressed and count * record > size - offset:
        raise GeometryFileError(path, f"{count} points of {record} bytes do not fit in the {size - offset} bytes "
                                      f"after the header (truncated or damaged)")
    return count, record


def read(path):
    import laspy  # imported with the first LAS file (0.14 s), not with spacedeform

    count, record = check_header(path)
    check_memory(count * (3 * record + 56), f"reading {os.fspath(path)} ({count} points)",
                 "free memory or raise the memory limit (or a damaged point count)")
    try:
        las = laspy.read(os.fspath(path))
    except Exception as exc:  # laspy / lazrs raise several kinds for corrupt or short files
        raise GeometryFileError(path, f"cannot read LAS/LAZ: {exc}") from None
    raw = las.points.array
    header = las.header
    n = len(raw)
    if header.point_count != n:
        raise GeometryFileError(path, f"header announces {header.point_count} points, "
                                      f"the file holds {n}")
    scales, offsets = header.scales, header.offsets
    with np.errstate(over="ignore", invalid="ignore"):      # non-finite results are refused below
        points = np.column_stack([raw[a].astype(np.float64) * scales[i] + offsets[i]
                                  for i, a in enumerate(_XYZ)])
    attributes = {}
    for name in las.point_format.dimension_names:
        if name in _XYZ:
            continue
        if name in raw.dtype.names:
            attributes[name] = raw[name].copy()
        else:
            attributes[name] = np.array(las.points[name])
    source = {"format": "las", "header": header, "raw": raw.copy()}
    return PointCloud(points, attributes=attributes, source=source)


def _quantise(points, scales, offsets):
    q = np.round((points - offsets) / scales)
    bad = ~((q >= np.iinfo(np.int32).min) & (q <= np.iinfo(np.int32).max)).all(axis=1)
    if bad.any():
        idx = np.flatnonzero(bad)
        raise GeometryError(
            f"{idx.size} points no longer fit the LAS int32 coordinate range with scales "
            f"{list(scales)} and offsets {list(offsets)} (indices "
            + ", ".join(map(str, idx[:10])) + ("..." if idx.size > 10 else "")
            + "); write to a new header with other offsets/scales")
    return q.astype(np.int32)


def _fresh_header(cloud):
    import laspy

    has_rgb = all(c in cloud.attributes for c in ("red", "green", "blue"))
    header = laspy.LasHeader(version="1.4", point_format=7 if has_rgb else 6)
    pts = cloud.points
    lo = np.floor(pts.min(axis=0)) if len(pts) else np.zeros(3)
    extent = (pts.max(axis=0) - lo) if len(pts) else np.ones(3)
    exponent = np.ceil(np.log10(np.maximum(extent, 1e-300) / 2.0e9))
    header.scales = 10.0 ** np.clip(exponent, -9, None)
    header.offsets = lo
    standard = set(header.point_format.dimension_names)
    extra = []
    columns = {}
    for name, value in cloud.attributes.items():
        value = np.asarray(value)
        if name in standard:
            continue
        flat = value.reshape(len(pts), int(np.prod(value.shape[1:])))
        names = [name] if value.ndim == 1 else [f"{name}_{j}" for j in range(flat.shape[1])]
        for j, sub in enumerate(names):
            columns[sub] = flat[:, j]
    if cloud.normals is not None:
        columns.update(zip(("normal_x", "normal_y", "normal_z"), cloud.normals.T))
    for name, value in columns.items():
        dt = np.dtype("u1") if value.dtype.kind == "b" else value.dtype
        if dt.kind not in "iuf":
            raise TypeError(f"LAS cannot store attribute {name!r} of dtype {value.dtype}")
        extra.append(laspy.ExtraBytesParams(name=name, type=dt))
    if extra:
        header.add_extra_dims(extra)
    return header, columns


def write(path, cloud):
    import laspy

    src = cloud.source if isinstance(cloud.source, dict) and cloud.source.get("format") == \
        "las" else None
    n = len(cloud)
    compress = os.fspath(path).lower().endswith(".laz")
    if src is not None and len(src["raw"]) == n:
        header = copy.deepcopy(src["header"])
        raw = src["raw"].copy()
        extra_columns = {}
    else:
        header, extra_columns = _fresh_header(cloud)
        raw = np.zeros(n, header.point_format.dtype())
    xyz = _quantise(cloud.points, np.asarray(header.scales), np.asarray(header.offsets))
    las = laspy.LasData(header)
    las.points = laspy.ScaleAwarePointRecord(raw, header.point_format, header.scales,
                                             header.offsets)
    array = las.points.array
    for name, value in cloud.attributes.items():
        if name in array.dtype.names:
            array[name] = value
        elif name in las.point_format.dimension_names:
            las.points[name] = value
    for name, value in extra_columns.items():
        array[name] = value
    for i, axis in enumerate(_XYZ):
        array[axis] = xyz[:, i]
    with atomic_output(path, "wb") as out:
        las.write(out, do_compress=compress)
