"""STL triangle soups, ascii and binary (read) and binary (write).

Implementation notes: ``docs/guide/implementation.md``.
"""
import numpy as np

from ..geometry import PolygonSoup, face_normals
from ._text import read_lines
from .atomic import atomic_output
from .errors import GeometryFileError

WRITES = (PolygonSoup,)
#: One triangle of a binary STL file.
RECORD = np.dtype([("normal", "<f4", (3,)), ("corners", "<f4", (3, 3)), ("attribute", "<u2")])


def read(path):
    with open(path, "rb") as handle:
        data = handle.read()
    if len(data) >= 84:
        count = int(np.frombuffer(data, "<u4", 1, 80)[0])
        if 84 + 50 * count == len(data):
            return _read_binary(path, data, count)
    if data.lstrip()[:5].lower() == b"solid":
        return _read_ascii(path)
    if len(data) < 84:
        raise GeometryFileError(path, f"binary STL truncated: {len(data)} bytes, the header "
                                      "alone takes 84")
    count = int(np.frombuffer(data, "<u4", 1, 80)[0])
    raise GeometryFileError(path, f"binary STL announces {count} triangles "
                                  f"({84 + 50 * count} bytes) but the file has {len(data)} "
                                  "bytes (truncated or not an STL)")


def _read_binary(path, data, count):
    records = np.frombuffer(data, RECORD, count, 84)
    return PolygonSoup(records["corners"].astype(np.float64),
                       face_attributes={"attribute": records["attribute"].copy()},
                       source={"format": "stl", "header": data[:80]})


def _read_ascii(path):
    rows, numbers, facets = [], [], 0
    for number, raw in enumerate(read_lines(path), start=1):
        tokens = raw.split()
        if not tokens:
            continue
        key = tokens[0].lower()
        if key == "vertex":
            if len(tokens) != 4:
                raise GeometryFileError(path, "vertex needs 3 values", line=number)
            try:
                rows.append([float(t) for t in tokens[1:]])
            except ValueError:
                raise GeometryFileError(path, f"non-numeric vertex value in {raw.strip()!r}",
                                        line=number) from None
            numbers.append(number)
        elif key == "endfacet":
            facets += 1
            if len(rows) != 3 * facets:
                raise GeometryFileError(path, f"facet has {len(rows) - 3 * facets + 3} "
                                              "vertices, need 3", line=number)
    if len(rows) != 3 * facets:
        raise GeometryFileError(path, "file ends inside a facet (truncated)")
    corners = np.array(rows, dtype=np.float64).reshape(-1, 3, 3)
    return PolygonSoup(corners, source={"format": "stl"})


def write(path, soup):
    m = soup.corners.shape[0]
    records = np.zeros(m, RECORD)
    corners32 = soup.corners.astype(np.float32)
    records["corners"] = corners32
    records["normal"] = face_normals(corners32.astype(np.float64)).astype(np.float32)
    attr = soup.face_attributes.get("attribute")
    if attr is not None and attr.dtype.kind in "iu" and attr.shape == (m,):
        records["attribute"] = attr
    src = soup.source if isinstance(soup.source, dict) else {}
    header = src.get("header") or b"binary STL written by spacedeform"
    header = header[:80].ljust(80, b" ")
    if header[:5].lower() == b"solid":  # a binary header must not look like ascii STL
        header = (b"binary" + header[5:])[:80]
    with atomic_output(path, "wb") as out:
        out.write(header)
        out.write(np.uint32(m).tobytes())
        out.write(records.tobytes())
