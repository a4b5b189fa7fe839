"""Object File Format (OFF) meshes: ``OFF``, ``COFF``, ``NOFF``, ``CNOFF`` (and ``ST`` texture
prefixes) headers, ``#`` comments, counts on the header line or the next one.

Implementation notes: ``docs/guide/implementation.md``.
"""
import numpy as np

from ..geometry import TriangleMesh, fan_triangulate
from ._text import face_array, fmt, read_lines
from .atomic import atomic_output
from .errors import GeometryFileError

WRITES = (TriangleMesh,)


def _content(lines):
    for number, raw in enumerate(lines, start=1):
        line = raw.split("#", 1)[0].strip()
        if line:
            yield number, line.split()


def read(path):
    text = read_lines(path)
    lines = _content(text)
    try:
        number, tokens = next(lines)
    except StopIteration:
        raise GeometryFileError(path, "empty file") from None
    head = tokens[0]
    if not head.endswith("OFF"):
        raise GeometryFileError(path, f"header must be OFF, COFF, NOFF, ...; got {head!r}",
                                line=number)
    prefix = head[:-3]
    has_tex, has_col, has_nrm = "ST" in prefix, "C" in prefix, "N" in prefix
    if any(c not in "STCN" for c in prefix.replace("ST", "")):
        raise GeometryFileError(path, f"unsupported OFF variant {head!r}", line=number)
    counts = tokens[1:]
    if not counts:
        try:
            number, counts = next(lines)
        except StopIteration:
            raise GeometryFileError(path, "missing vertex/face counts") from None
    try:
        nv, nf = int(counts[0]), int(counts[1])
    except (ValueError, IndexError):
        raise GeometryFileError(path, f"bad counts {' '.join(counts)!r}", line=number) from None
    if nv < 0 or nf < 0 or nv + nf > len(text):     # a line each: the allocations are bounded by the file
        raise GeometryFileError(path, f"header announces {nv} vertices and {nf} faces, the file has "
                                      f"{len(text)} lines", line=number)
    need = 3 + 3 * has_nrm + 2 * has_tex
    verts = np.empty((nv, 3))
    normals = np.empty((nv, 3)) if has_nrm else None
    colors = []
    for i in range(nv):
        try:
            number, tokens = next(lines)
        except StopIteration:
            raise GeometryFileError(path, f"file ends after {i} of {nv} vertices") from None
        if len(tokens) < need:
            raise GeometryFileError(path, f"vertex has {len(tokens)} values, need {need}",
                                    line=number)
        try:
            values = [float(t) for t in tokens]
        except ValueError:
            raise GeometryFileError(path, f"non-numeric vertex value in {' '.join(tokens)!r}",
                                    line=number) from None
        verts[i] = values[:3]
        if has_nrm:
            normals[i] = values[3:6]
        if has_col:
            colors.append(values[need:])
    faces, face_cols = [], []
    for i in range(nf):
        try:
            number, tokens = next(lines)
        except StopIteration:
            raise GeometryFileError(path, f"file ends after {i} of {nf} faces") from None
        try:
            k = int(tokens[0])
            idx = [int(t) for t in tokens[1:1 + k]]
            extra = [float(t) for t in tokens[1 + k:]]
        except ValueError:
            raise GeometryFileError(path, f"non-numeric face value in {' '.join(tokens)!r}",
                                    line=number) from None
        if k < 3 or len(idx) != k:
            raise GeometryFileError(path, f"face announces {k} corners but lists {len(idx)}",
                                    line=number)
        if min(idx) < 0 or max(idx) >= nv:
            raise GeometryFileError(path, f"face indexes a missing vertex (only {nv})",
                                    line=number)
        faces.append(idx)
        face_cols.append(extra)
    vattr, fattr = {}, {}
    if has_col and colors and len({len(c) for c in colors}) == 1 and colors[0]:
        vattr["color"] = np.array(colors, dtype=np.float64)
    if face_cols and len({len(c) for c in face_cols}) == 1 and face_cols[0]:
        fattr["color"] = np.array(face_cols, dtype=np.float64)
    face_arg = face_array(faces)
    triangles, _, split = fan_triangulate(face_arg)
    return TriangleMesh(verts, triangles, normals=normals, vertex_attributes=vattr,
                        face_attributes=fattr, faces=face_arg, triangulated=split,
                        source={"format": "off"})


def write(path, mesh):
    vcol = mesh.vertex_attributes.get("color")
    fcol = mesh.face_attributes.get("color")
    head = ("C" if vcol is not None else "") + ("N" if mesh.normals is not None else "") + "OFF"
    cols = [mesh.vertices]
    if mesh.normals is not None:
        cols.append(mesh.normals)
    if vcol is not None:
        cols.append(np.asarray(vcol, dtype=np.float64).reshape(len(mesh.vertices), -1))
    rows = np.hstack(cols)
    faces = mesh.faces.tolist() if isinstance(mesh.faces, np.ndarray) else \
        [f.tolist() for f in mesh.faces]
    fextra = np.asarray(fcol, dtype=np.float64).reshape(len(faces), -1).tolist() \
        if fcol is not None else None
    with atomic_output(path, "w") as out:
        out.write(f"{head}\n{len(rows)} {len(faces)} 0\n")
        out.write("".join(" ".join(map(fmt, r)) + "\n" for r in rows.tolist()))
        out.write("".join(
            f"{len(f)} " + " ".join(map(str, f))
            + ("".join(" " + fmt(c) for c in fextra[i]) if fextra is not None else "") + "\n"
            for i, f in enumerate(faces)))
