"""Point Cloud Library PCD files (v0.7 and older): ``DATA ascii``, ``binary`` and
``binary_compressed`` (LZF).

Implementation notes: ``docs/guide/implementation.md``.
"""
import numpy as np

from ..geometry import PointCloud
from .atomic import atomic_output
from .errors import GeometryFileError
from .lzf import lzf_decompress

WRITES = (PointCloud,)
_NORMALS = ("normal_x", "normal_y", "normal_z")
_KEYS = ("VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT",
         "POINTS", "DATA")


def _dtype(path, type_, size):
    kind = {"F": "f", "I": "i", "U": "u"}.get(type_)
    if kind is None or size not in (1, 2, 4, 8) or (kind == "f" and size not in (4, 8)):
        raise GeometryFileError(path, f"unsupported field type {type_}{size}")
    return np.dtype(f"<{kind}{size}")


def _parse_header(path, data):
    header, pos, number = {}, 0, 0
    while True:
        end = data.find(b"\n", pos)
        if end < 0:
            raise GeometryFileError(path, "header ends before the DATA line (truncated)")
        number += 1
        line = data[pos:end].decode("ascii", errors="replace").split("#", 1)[0].strip()
        pos = end + 1
        if not line:
            continue
        key, *values = line.split()
        key = key.upper()
        if key not in _KEYS:
            raise GeometryFileError(path, f"unknown header entry {key!r}", line=number)
        header[key] = (values, number)
        if key == "DATA":
            return header, pos, number


def read(path):
    with open(path, "rb") as handle:
        data = handle.read()
    header, pos, data_line = _parse_header(path, data)
    for key in ("FIELDS", "SIZE", "TYPE"):
        if key not in header:
            raise GeometryFileError(path, f"header has no {key} line")
    names = header["FIELDS"][0]
    k = len(names)

    def ints(key, default):
        values, number = header.get(key, (default, None))
        try:
            out = [int(v) for v in values]
        except ValueError:
            raise GeometryFileError(path, f"non-integer {key} values {values}",
                                    line=number) from None
        return out, number

    sizes, sline = ints("SIZE", None)
    counts, cline = ints("COUNT", ["1"] * k)
    types, tline = header["TYPE"]
    if not (len(sizes) == len(types) == len(counts) == k):
        raise GeometryFileError(path, f"FIELDS has {k} entries but SIZE/TYPE/COUNT have "
                                      f"{len(sizes)}/{len(types)}/{len(counts)}", line=sline)
    width = ints("WIDTH", ["0"])[0][0]
    height = ints("HEIGHT", ["1"])[0][0]
    if "POINTS" in header:
        n = ints("POINTS", None)[0][0]
    else:
        n = width * height
    if width * height != n:
        raise GeometryFileError(path, f"WIDTH*HEIGHT = {width * height} but POINTS = {n}",
                                line=header.get("POINTS", (0, None))[1])
    keys, seen = [], {}
    for name in names:
        seen[name] = seen.get(name, -1) + 1
        keys.append(name if seen[name] == 0 else f"{name}_{seen[name]}")
    fields = [(key, _dtype(path, t.upper(), s), c)
              for key, t, s, c in zip(keys, types, sizes, counts)]
    dtype = np.dtype([(key, dt, (c,)) if c > 1 else (key, dt) for key, dt, c in fields])
    mode = header["DATA"][0][0].lower() if header["DATA"][0] else ""
    if mode == "ascii":
        table = _read_ascii(path, data[pos:], data_line, n, fields)
    elif mode == "binary":
        need = n * dtype.itemsize
        if len(data) - pos < need:
            raise GeometryFileError(path, f"binary payload has {len(data) - pos} bytes, "
                                          f"{n} points need {need} (truncated)")
        table = np.frombuffer(data, dtype, n, pos).copy()
    elif mode == "binary_compressed":
        if len(data) - pos < 8:
            raise GeometryFileError(path, "compressed payload truncated (no size words)")
        csize, usize = (int(v) for v in np.frombuffer(data, "<u4", 2, pos))
        if len(data) - pos - 8 < csize:
            raise GeometryFileError(path, f"compressed payload has {len(data) - pos - 8} "
                                          f"bytes, header says {csize} (truncated)")
        if usize != n * dtype.itemsize:
            raise GeometryFileError(path, f"compressed payload decodes to {usize} bytes, "
                                          f"{n} points need {n * dtype.itemsize}")
        try:
            raw = lzf_decompress(data[pos + 8:pos + 8 + csize], usize)
        except ValueError as exc:
            raise GeometryFileError(path, f"corrupt binary_compressed payload: {exc}") from None
        table = np.empty(n, dtype)
        offset = 0
        for key, dt, c in fields:  # fields are stored one after the other (structure of arrays)
            block = n * dt.itemsize * c
            table[key] = np.frombuffer(raw, dt, n * c, offset).reshape(table[key].shape)
            offset += block
    else:
        raise GeometryFileError(path, f"unsupported DATA {mode!r}", line=data_line)
    return _cloud(path, table, fields, names, header, width, height)


def _read_ascii(path, text, data_line, n, fields):
    lines = text.decode("ascii", errors="replace").splitlines()
    total = sum(c for _, _, c in fields)
    rows, numbers = [], []
    for i, line in enumerate(lines):
        tokens = line.split()
        if not tokens:
            continue
        if len(tokens) != total:
            raise GeometryFileError(path, f"{len(tokens)} values, the fields need {total}",
                                    line=data_line + 1 + i)
        rows.append(tokens)
        numbers.append(data_line + 1 + i)
    if len(rows) != n:
        raise GeometryFileError(path, f"{len(rows)} data lines, the header announces {n} "
                                      "points")
    dtype = np.dtype([(key, dt, (c,)) if c > 1 else (key, dt) for key, dt, c in fields])
    table = np.empty(n, dtype)
    column = 0
    cols = np.array(rows, dtype=object).reshape(n, total) if n else np.zeros((0, total), object)
    for key, dt, c in fields:
        block = cols[:, column:column + c]
        try:
            if dt.kind == "f":
                values = block.astype(np.float64).astype(dt)
            else:
                values = block.astype(np.int64).astype(dt)
        except (ValueError, OverflowError):
            for r in range(n):
                for token in block[r]:
                    try:
                        float(token) if dt.kind == "f" else int(token)
                    except ValueError:
                        raise GeometryFileError(path, f"bad {key} value {token!r}",
                                                line=numbers[r]) from None
            raise GeometryFileError(path, f"bad {key} values")
        table[key] = values.reshape(table[key].shape)
        column += c
    return table


def _cloud(path, table, fields, names, header, width, height):
    keys = [key for key, _, _ in fields]
    for axis in "xyz":
        if axis not in keys:
            raise GeometryFileError(path, f"no {axis} field")
    points = np.column_stack([table[a].astype(np.float64) for a in "xyz"])
    normals = None
    if all(k in keys for k in _NORMALS):
        normals = np.column_stack([table[a].astype(np.float64) for a in _NORMALS])
    attributes = {key: table[key].copy() for key in keys
                  if key not in "xyz" and not (normals is not None and key in _NORMALS)}
    source = {
        "format": "pcd",
        "fields": [(key, dt.str, c) for key, dt, c in fields],
        "names": dict(zip(keys, names)),
        "version": header.get("VERSION", (["0.7"], None))[0],
        "viewpoint": header.get("VIEWPOINT", (["0", "0", "0", "1", "0", "0", "0"], None))[0],
        "width": width, "height": height,
    }
    return PointCloud(points, normals=normals, attributes=attributes, source=source, allow_missing=True)


def _field_of(name, array):
    dt = np.dtype(array.dtype).newbyteorder("<")
    if dt.kind == "b":
        dt = np.dtype("u1")
    if dt.kind not in "iuf":
        raise TypeError(f"PCD cannot store attribute {name!r} of dtype {array.dtype}")
    count = int(np.prod(array.shape[1:])) if array.ndim > 1 else 1
    return name, dt.str, count


def write(path, cloud):
    n = len(cloud)
    src = cloud.source if isinstance(cloud.source, dict) and cloud.source.get("format") == \
        "pcd" else {}
    columns = {"x": cloud.points[:, 0], "y": cloud.points[:, 1], "z": cloud.points[:, 2]}
    if cloud.normals is not None:
        columns.update(zip(_NORMALS, cloud.normals.T))
    columns.update(cloud.attributes)
    old = {key: (dt, c) for key, dt, c in src.get("fields", [])}
    order = [key for key, _, _ in src.get("fields", []) if key in columns]
    order += [key for key in columns if key not in order]
    fields = []
    for key in order:
        value = np.asarray(columns[key])
        _, dt, c = _field_of(key, value)
        if key in old and (key in "xyz" or key in _NORMALS):
            dt = old[key][0]  # coordinates keep the file's type
        elif key in "xyz" or key in _NORMALS:
            dt = "<f8" if key in "xyz" else "<f4"
        fields.append((key, dt, c))
    dtype = np.dtype([(k, dt, (c,)) if c > 1 else (k, dt) for k, dt, c in fields])
    table = np.empty(n, dtype)
    for key, _, _ in fields:
        table[key] = np.asarray(columns[key]).reshape(table[key].shape)
    originals = src.get("names", {})
    names = [originals.get(k, k) for k, _, _ in fields]
    width, height = src.get("width", n), src.get("height", 1)
    if width * height != n:
        width, height = n, 1
    kinds = {"f": "F", "i": "I", "u": "U"}
    head = [
        "# .PCD v0.7 - Point Cloud Data file format (written by spacedeform)",
        "VERSION 0.7",
        "FIELDS " + " ".join(names),
        "SIZE " + " ".join(str(np.dtype(dt).itemsize) for _, dt, _ in fields),
        "TYPE " + " ".join(kinds[np.dtype(dt).kind] for _, dt, _ in fields),
        "COUNT " + " ".join(str(c) for _, _, c in fields),
        f"WIDTH {width}",
        f"HEIGHT {height}",
        "VIEWPOINT " + " ".join(src.get("viewpoint", ["0", "0", "0", "1", "0", "0", "0"])),
        f"POINTS {n}",
        "DATA binary",
    ]
    with atomic_output(path, "wb") as out:
        out.write(("\n".join(head) + "\n").encode("ascii"))
        out.write(table.tobytes())
