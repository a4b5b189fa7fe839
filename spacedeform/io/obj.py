"""Wavefront OBJ meshes.

Implementation notes: ``docs/guide/implementation.md``.
"""
import numpy as np

from ..geometry import TriangleMesh, fan_triangulate, vertex_normals
from ._text import face_array, floats, fmt, read_lines
from .atomic import atomic_output
from .errors import GeometryFileError

WRITES = (TriangleMesh,)
_KEPT = {"o", "g", "s", "usemtl", "mtllib"}


def _resolve(index, count):
    """0-based index of a 1-based or negative (relative) OBJ index; -2 when out of range."""
    if index > 0:
        return index - 1 if index <= count else -2
    if index < 0 and -index <= count:
        return count + index
    return -2


def read(path):
    v_rows, v_lines, vn_rows, vn_lines, vt_rows, vt_lines = [], [], [], [], [], []
    faces, face_lines, face_tex, face_nrm = [], [], [], []
    statements = []
    any_tex = any_nrm = False
    for number, raw in enumerate(read_lines(path), start=1):
        line = raw.strip()
        if not line or line[0] == "#":
            continue
        tokens = line.split()
        key = tokens[0]
        if key == "v":
            v_rows.append(tokens[1:])
            v_lines.append(number)
        elif key == "vn":
            vn_rows.append(tokens[1:4])
            vn_lines.append(number)
            if len(tokens) < 4:
                raise GeometryFileError(path, "vn needs 3 values", line=number)
        elif key == "vt":
            vt_rows.append(tokens[1:])
            vt_lines.append(number)
        elif key == "f":
            if len(tokens) < 4:
                raise GeometryFileError(path, f"face with {len(tokens) - 1} corners, need 3",
                                        line=number)
            nv, nt, nn = len(v_rows), len(vt_rows), len(vn_rows)
            vi, ti, ni = [], [], []
            try:
                for corner in tokens[1:]:
                    parts = corner.split("/")
                    if len(parts) > 3 or not parts[0]:
                        raise ValueError(corner)
                    a = int(parts[0])
                    vi.append(_resolve(a, nv))
                    t = int(parts[1]) if len(parts) > 1 and parts[1] else 0
                    m = int(parts[2]) if len(parts) > 2 and parts[2] else 0
                    ti.append(_resolve(t, nt) if t else -1)
                    ni.append(_resolve(m, nn) if m else -1)
            except ValueError:
                raise GeometryFileError(path, f"bad face corner {corner!r}",
                                        line=number) from None
            for idx, count, what in ((vi, nv, "vertex"), (ti, nt, "texture coordinate"),
                                     (ni, nn, "normal")):
                for j, i in enumerate(idx):
                    if i == -2 or i >= count:
                        raise GeometryFileError(
                            path, f"face corner {tokens[1 + j]!r} indexes a missing {what} "
                                  f"(only {count} defined so far)", line=number)
            any_tex |= ti[0] >= 0
            any_nrm |= ni[0] >= 0
            faces.append(vi)
            face_tex.append(ti)
            face_nrm.append(ni)
            face_lines.append(number)
        elif key in _KEPT:
            statements.append((len(faces), bool(v_rows), line))
    widths = {len(r) for r in v_rows}
    if len(widths) > 1:
        first = len(v_rows[0])
        bad = next(i for i, r in enumerate(v_rows) if len(r) != first)
        raise GeometryFileError(path, f"vertex has {len(v_rows[bad])} values, earlier ones "
                                      f"have {first}", line=v_lines[bad])
    if widths and min(widths) < 3:
        raise GeometryFileError(path, "vertex needs 3 coordinates", line=v_lines[0])
    values = floats(path, v_rows, v_lines, "vertex") if v_rows else np.zeros((0, 3))
    vertices = values[:, :3]
    attributes = {}
    if values.shape[1] == 6:
        attributes["color"] = values[:, 3:].copy()
    elif values.shape[1] > 3:
        attributes["v_extra"] = values[:, 3:].copy()
    n = vertices.shape[0]
    vn = floats(path, vn_rows, vn_lines, "normal") if vn_rows else np.zeros((0, 3))
    normals = None
    face_arg = face_array(faces)
    triangles, _, split = fan_triangulate(face_arg)
    if any_nrm:
        acc = np.zeros((n, 3))
        count = np.zeros(n)
        flat_v = np.concatenate([np.asarray(f) for f in faces]) if faces else np.zeros(0, int)
        flat_n = np.concatenate([np.asarray(f) for f in face_nrm]) if faces else flat_v
        ok = flat_n >= 0
        np.add.at(acc, flat_v[ok], vn[flat_n[ok]])
        np.add.at(count, flat_v[ok], 1)
        normals = np.zeros((n, 3))
        has = count > 0
        normals[has] = acc[has] / count[has, None]
        length = np.linalg.norm(normals, axis=1)
        fix = length > 0
        normals[fix] /= length[fix, None]
        missing = ~fix
        if missing.any():
            normals[missing] = vertex_normals(vertices, triangles)[missing]
    elif len(vn) == n and n > 0:
        normals = vn
    source = {"format": "obj", "statements": statements, "face_count": len(faces)}
    if any_tex and vt_rows:
        width = min(len(r) for r in vt_rows)
        source["texcoords"] = floats(path, [r[:width] for r in vt_rows], vt_lines,
                                     "texture coordinate")
        source["face_texcoords"] = [list(t) for t in face_tex]
    return TriangleMesh(vertices, triangles, normals=normals, vertex_attributes=attributes,
                        faces=face_arg, triangulated=split, source=source)


def write(path, mesh):
    src = mesh.source if isinstance(mesh.source, dict) and mesh.source.get("format") == "obj" \
        else {}
    faces = mesh.faces
    statements = src.get("statements", []) if src.get("face_count") == len(faces) else []
    tex = src.get("texcoords")
    face_tex = src.get("face_texcoords") if tex is not None and \
        src.get("face_count") == len(faces) else None
    extra = None
    for key in ("color", "v_extra"):
        value = mesh.vertex_attributes.get(key)
        if value is not None and value.dtype.kind in "fiu":
            extra = np.asarray(value, dtype=np.float64).reshape(len(mesh.vertices), -1)
            break
    with atomic_output(path, "w") as out:
        out.write("# written by spacedeform\n")
        for _, before_vertices, text in statements:
            if before_vertices is False:
                out.write(text + "\n")
        rows = np.hstack([mesh.vertices, extra]) if extra is not None else mesh.vertices
        out.write("".join("v " + " ".join(map(fmt, row)) + "\n" for row in rows.tolist()))
        if face_tex is not None:
            out.write("".join("vt " + " ".join(map(fmt, row)) + "\n" for row in tex.tolist()))
        if mesh.normals is not None:
            out.write("".join("vn " + " ".join(map(fmt, row)) + "\n"
                              for row in mesh.normals.tolist()))
        pending = [s for s in statements if s[1] is not False]
        p = 0
        has_n = mesh.normals is not None
        lines = []
        for i, face in enumerate(faces.tolist() if isinstance(faces, np.ndarray)
                                 else [f.tolist() for f in faces]):
            while p < len(pending) and pending[p][0] <= i:
                lines.append(pending[p][2])
                p += 1
            t = face_tex[i] if face_tex is not None else None
            corners = []
            for j, a in enumerate(face):
                c = str(a + 1)
                tj = t[j] if t is not None and j < len(t) else -1
                if tj >= 0:
                    c += "/" + str(tj + 1)
                if has_n:
                    c += ("/" if tj >= 0 else "//") + str(a + 1)
                corners.append(c)
            lines.append("f " + " ".join(corners))
        lines.extend(s[2] for s in pending[p:])
        out.write("\n".join(lines) + ("\n" if lines else ""))
