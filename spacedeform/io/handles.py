"""Handle files: where handles are and where they go, for ``spacedeform pose``, ``deform --handles``
and ``edit``.

Implementation notes: ``docs/guide/implementation.md``.
"""
import csv
import json
import os
from dataclasses import dataclass

import numpy as np

from .errors import GeometryFileError, irregular_file

CSV_HEADERS = (("vertex", "tx", "ty", "tz"), ("x", "y", "z", "tx", "ty", "tz"))


@dataclass(frozen=True)
class Handles:
    """Handles read from a file: ``vertex`` ``(k,)`` int64 (-1 for a point handle), ``point``
    ``(k, 3)`` (NaN for a vertex handle), ``target`` ``(k, 3)``; ``source`` the file."""

    vertex: np.ndarray
    point: np.ndarray
    target: np.ndarray
    source: str

    def __len__(self):
        return len(self.target)

    @property
    def all_vertices(self):
        return bool(np.all(self.vertex >= 0))

    def positions(self, vertices):
        """Where each handle is ``(k, 3)``: its point, or the position of its vertex in ``vertices``
        (refusing indices out of range, naming the rows)."""
        vertices = np.asarray(vertices, dtype=np.float64)
        out = np.flatnonzero(self.vertex >= len(vertices))
        if out.size:
            raise GeometryFileError(self.source, f"handle rows {(out + 1).tolist()[:10]} name vertices "
                                                 f"{self.vertex[out].tolist()[:10]}, the mesh has {len(vertices)}")
        positions = self.point.copy()
        rows = self.vertex >= 0
        positions[rows] = vertices[self.vertex[rows]]
        return positions


def _number(source, row, value, what):
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise GeometryFileError(source, f"handle row {row}: {what} is not a number ({value!r})") from None
    if not np.isfinite(number):
        raise GeometryFileError(source, f"handle row {row}: {what} is not finite ({value!r})")
    return number


def _vector(source, row, value, what):
    if not isinstance(value, (list, tuple)) or len(value) != 3:
        raise GeometryFileError(source, f"handle row {row}: {what} must be three numbers, got {value!r}")
    return [_number(source, row, v, what) for v in value]


def _vertex(source, row, value):
    whole = (isinstance(value, int) and not isinstance(value, bool) and value >= 0) or (
        isinstance(value, str) and value.strip().isdigit())
    if not whole or int(value) >= 1 << 62:
        raise GeometryFileError(source, f"handle row {row}: vertex must be a non-negative integer (below 2^62), "
                                        f"got {value!r}")
    return int(value)


def _rows_from_json(source, text):
    try:
        data = json.loads(text)
    except (ValueError, RecursionError) as error:     # malformed, numbers too long, nested too deep
        raise GeometryFileError(source, f"not valid JSON ({type(error).__name__}: {error})") from None
    if not isinstance(data, dict) or not isinstance(data.get("handles"), list):
        raise GeometryFileError(source, 'expected an object {"handles": [...]}')
    rows = []
    for row, entry in enumerate(data["handles"], start=1):
        if not isinstance(entry, dict) or "target" not in entry or (("vertex" in entry) == ("point" in entry)):
            raise GeometryFileError(source, f"handle row {row}: expected {{\"vertex\": i, \"target\": [x, y, z]}} "
                                            f"or {{\"point\": [x, y, z], \"target\": [x, y, z]}}, got {entry!r}")
        unknown = set(entry) - {"vertex", "point", "target"}
        if unknown:
            raise GeometryFileError(source, f"handle row {row}: unknown keys {sorted(unknown)}")
        target = _vector(source, row, entry["target"], "target")
        if "vertex" in entry:
            rows.append((_vertex(source, row, entry["vertex"]), None, target))
        else:
            rows.append((-1, _vector(source, row, entry["point"], "point"), target))
    return rows


def _rows_from_csv(source, text):
    lines = [line for line in csv.reader(text.splitlines()) if line and any(cell.strip() for cell in line)]
    if not lines:
        raise GeometryFileError(source, "empty handle file")
    header = tuple(cell.strip().lower() for cell in lines[0])
    if header not in CSV_HEADERS:
        raise GeometryFileError(source, f"CSV header must be {' or '.join(','.join(h) for h in CSV_HEADERS)}, "
                                        f"got {','.join(header)}")
    rows = []
    for row, cells in enumerate(lines[1:], start=1):
        if len(cells) != len(header):
            raise GeometryFileError(source, f"handle row {row}: {len(cells)} values, the header has {len(header)}")
        target = [_number(source, row, cells[k], name) for k, name in enumerate(header) if name.startswith("t")]
        if header[0] == "vertex":
            rows.append((_vertex(source, row, cells[0].strip()), None, target))
        else:
            rows.append((-1, [_number(source, row, cells[k], header[k]) for k in range(3)], target))
    return rows


def read_handles(path):
    """The :class:`Handles` of a JSON (``.json``) or CSV file."""
    source = os.fspath(path)
    kind = irregular_file(source)
    if kind:
        raise GeometryFileError(source, f"is {kind}, not a handle file")
    try:
        with open(source, encoding="utf-8") as handle:
            text = handle.read()
    except UnicodeDecodeError:
        raise GeometryFileError(source, "not a text file") from None
    is_json = source.lower().endswith(".json") or text.lstrip().startswith("{")
    rows = _rows_from_json(source, text) if is_json else _rows_from_csv(source, text)
    if not rows:
        raise GeometryFileError(source, "no handle in the file")
    seen = {}
    for row, (vertex, point, _) in enumerate(rows, start=1):
        key = ("vertex", vertex) if vertex >= 0 else ("point", tuple(point))
        if key in seen:
            raise GeometryFileError(source, f"handle rows {seen[key]} and {row} give the same {key[0]} "
                                            f"{key[1] if vertex >= 0 else list(key[1])}")
        seen[key] = row
    vertex = np.array([r[0] for r in rows], dtype=np.int64)
    point = np.array([r[1] if r[1] is not None else [np.nan] * 3 for r in rows], dtype=np.float64)
    target = np.array([r[2] for r in rows], dtype=np.float64)
    return Handles(vertex, point, target, source)
