"""Stanford PLY files (ascii, binary little and big endian) through ``plyfile``.

Implementation notes: ``docs/guide/implementation.md``.
"""
import io

import numpy as np
import plyfile

from ..geometry import PointCloud, TriangleMesh, fan_triangulate
from .atomic import atomic_output
from .errors import GeometryFileError

WRITES = (PointCloud, TriangleMesh)
_XYZ = ("x", "y", "z")
_NXYZ = ("nx", "ny", "nz")
_PLY_TYPES = {"i1", "u1", "i2", "u2", "i4", "u4", "f4", "f8"}


def _describe(prop):
    if isinstance(prop, plyfile.PlyListProperty):
        return prop.name, np.dtype(prop.val_dtype).str, np.dtype(prop.len_dtype).str
    return prop.name, np.dtype(prop.val_dtype).str, None


#: Bytes of each PLY scalar type.
_SIZES = {"char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2, "int16": 2, "uint16": 2,
          "int": 4, "uint": 4, "int32": 4, "uint32": 4, "float": 4, "float32": 4, "double": 8, "float64": 8}


def check_counts(path, data):
    """Refuse element counts that the file cannot hold before plyfile allocates them: in an ascii file a
    line per row, in a binary one at least the row's fixed-size properties and list lengths."""
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        return          # plyfile says what is wrong
    body = data[data.find(b"\n", end) + 1:]
    text, counts, rows = True, [], {}
    for line in data[:end].decode("ascii", errors="replace").splitlines():
        words = line.split()
        if words[:1] == ["format"]:
            text = words[1:2] == ["ascii"]
        elif words[:1] == ["element"] and len(words) == 3 and words[2].lstrip("-").isdigit():
            counts.append((words[1], int(words[2])))
            rows[words[1]] = 0
        elif words[:1] == ["property"] and counts and len(words) >= 3:
            rows[counts[-1][0]] += _SIZES.get(words[2] if words[1] == "list" else words[1], 1)
    for name, count in counts:
        need = count if text else count * rows[name]
        have = body.count(b"\n") + 1 if text else len(body)
        if count < 0 or need > have:
            raise GeometryFileError(path, f"element {name!r} announces {count} rows, which the "
                                          f"{len(body)} bytes after the header cannot hold")


def read(path):
    try:
        with open(path, "rb") as handle:
            data = handle.read()
    except OSError as exc:
        raise GeometryFileError(path, f"cannot read it ({exc})") from None
    check_counts(path, data)
    try:
        ply = plyfile.PlyData.read(io.BytesIO(data))
    except Exception as exc:  # plyfile raises several kinds for malformed or truncated data
        raise GeometryFileError(path, f"cannot parse PLY: {exc}") from None
    names = [el.name for el in ply.elements]
    if "vertex" not in names:
        raise GeometryFileError(path, "no vertex element")
    vertex = ply["vertex"]
    data = vertex.data
    props = [p.name for p in vertex.properties]
    for axis in _XYZ:
        if axis not in props:
            raise GeometryFileError(path, f"vertex element has no {axis!r} property")
    points = np.column_stack([np.asarray(data[a], dtype=np.float64) for a in _XYZ])
    normals = None
    if all(a in props for a in _NXYZ):
        normals = np.column_stack([np.asarray(data[a], dtype=np.float64) for a in _NXYZ])
    attributes = {p: data[p].copy() for p in props
                  if p not in _XYZ and not (normals is not None and p in _NXYZ)}
    source = {
        "format": "ply", "text": ply.text, "byte_order": ply.byte_order,
        "comments": list(ply.comments), "obj_info": list(ply.obj_info),
        "vertex_properties": [_describe(p) for p in vertex.properties],
        "vertex_comments": list(vertex.comments),
        "order": names,
    }
    others = {}
    for el in ply.elements:
        if el.name not in ("vertex", "face"):
            others[el.name] = (el.data.copy(), [_describe(p) for p in el.properties],
                               list(el.comments))
    source["other_elements"] = others
    if "face" not in names:
        return PointCloud(points, normals=normals, attributes=attributes, source=source)
    face = ply["face"]
    fprops = [p.name for p in face.properties]
    key = next((k for k in ("vertex_indices", "vertex_index") if k in fprops), None)
    if key is None:
        raise GeometryFileError(path, "face element has no vertex_indices property")
    raw = face.data[key]
    n = points.shape[0]
    faces = [np.asarray(f, dtype=np.int64) for f in raw]
    sizes = {f.size for f in faces}
    if len(sizes) == 1:
        faces = np.stack(faces)
    elif not faces:
        faces = np.zeros((0, 3), dtype=np.int64)
    flat = np.concatenate([np.ravel(f) for f in faces]) if len(faces) else np.zeros(0, int)
    if flat.size and (flat.min() < 0 or flat.max() >= n):
        bad = int(np.flatnonzero((flat < 0) | (flat >= n))[0])
        raise GeometryFileError(path, f"face element indexes vertex {flat[bad]}, but there "
                                      f"are only {n} vertices")
    if any(s < 3 for s in sizes):
        raise GeometryFileError(path, "a face has fewer than 3 corners")
    triangles, _, split = fan_triangulate(faces)
    fattr = {p: face.data[p].copy() for p in fprops if p != key}
    source["face_key"] = key
    source["face_properties"] = [_describe(p) for p in face.properties]
    source["face_comments"] = list(face.comments)
    return TriangleMesh(points, triangles, normals=normals, vertex_attributes=attributes,
                        face_attributes=fattr, faces=faces, triangulated=split, source=source)


def _columns(n, points, normals, attributes):
    cols = dict(zip(_XYZ, points.T))
    if normals is not None:
        cols.update(zip(_NXYZ, normals.T))
    cols.update(_attribute_columns(n, attributes))
    return cols


def _attribute_columns(n, attributes):
    cols = {}
    for name, value in attributes.items():
        value = np.asarray(value)
        if value.ndim > 1:
            flat = value.reshape(n, int(np.prod(value.shape[1:])))
            for j in range(flat.shape[1]):
                cols[f"{name}_{j}"] = flat[:, j]
        else:
            cols[name] = value
    return cols


def _table(cols, described, default_float):
    """Structured array in the described order (then any new columns); list types returned."""
    known = {name: (dt, ln) for name, dt, ln in described}
    order = [name for name, _, _ in described if name in cols]
    order += [name for name in cols if name not in known]
    fields, val_types, len_types = [], {}, {}
    for name in order:
        value = cols[name]
        if name in known and known[name][1] is not None:  # list property
            fields.append((name, object))
            val_types[name] = np.dtype(known[name][0]).str[1:]
            len_types[name] = np.dtype(known[name][1]).str[1:]
            continue
        if value.dtype == object:
            fields.append((name, object))
            val_types[name] = "i4"
            len_types[name] = "u1"
            continue
        if name in known and (name in _XYZ or name in _NXYZ):
            dt = np.dtype(known[name][0])
        elif name in _XYZ or name in _NXYZ:
            dt = np.dtype(default_float)
        else:
            dt = value.dtype
            if dt.kind == "b":
                dt = np.dtype("u1")
            if dt.str[1:] not in _PLY_TYPES:
                raise TypeError(f"PLY cannot store property {name!r} of dtype {value.dtype}")
        fields.append((name, dt))
    n = len(next(iter(cols.values()))) if cols else 0
    table = np.empty(n, dtype=fields)
    for name in order:
        table[name] = cols[name]
    return table, val_types, len_types


def write(path, geometry):
    src = geometry.source if isinstance(geometry.source, dict) and \
        geometry.source.get("format") == "ply" else {}
    is_mesh = isinstance(geometry, TriangleMesh)
    attributes = geometry.vertex_attributes if is_mesh else geometry.attributes
    n = geometry.points.shape[0]
    cols = _columns(n, geometry.points, geometry.normals, attributes)
    table, vt, lt = _table(cols, src.get("vertex_properties", []), "f8")
    elements = {"vertex": plyfile.PlyElement.describe(
        table, "vertex", val_types=vt, len_types=lt, comments=src.get("vertex_comments", []))}
    if is_mesh:
        faces = geometry.faces
        key = src.get("face_key", "vertex_indices")
        face_list = np.empty(len(faces), dtype=object)
        for i, f in enumerate(faces):
            face_list[i] = np.asarray(f, dtype=np.int32)
        fcols = {key: face_list}
        fcols.update(_attribute_columns(len(faces), geometry.face_attributes))
        fdesc = src.get("face_properties") or [(key, "<i4", "|u1")]
        ftable, fvt, flt = _table(fcols, fdesc, "f8")
        elements["face"] = plyfile.PlyElement.describe(
            ftable, "face", val_types=fvt, len_types=flt, comments=src.get("face_comments", []))
    for name, (data, desc, comments) in src.get("other_elements", {}).items():
        vt2 = {p: np.dtype(v).str[1:] for p, v, ln in desc if ln is not None}
        lt2 = {p: np.dtype(ln).str[1:] for p, v, ln in desc if ln is not None}
        elements[name] = plyfile.PlyElement.describe(data, name, val_types=vt2, len_types=lt2,
                                                     comments=comments)
    order = [name for name in src.get("order", []) if name in elements]
    order += [name for name in elements if name not in order]
    ply = plyfile.PlyData([elements[name] for name in order], text=src.get("text", False),
                          byte_order=src.get("byte_order", "<"),
                          comments=src.get("comments", []), obj_info=src.get("obj_info", []))
    with atomic_output(path, "wb") as out:
        ply.write(out)
