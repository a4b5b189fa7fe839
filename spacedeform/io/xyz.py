"""XYZ point clouds: whitespace (or comma) separated text, one point a line, ``#`` comments.

Implementation notes: ``docs/guide/implementation.md``.
"""
import numpy as np

from ..geometry import PointCloud
from ._text import floats, fmt, read_lines
from .atomic import atomic_output
from .errors import GeometryFileError

WRITES = (PointCloud,)


def read(path):
    rows, numbers = [], []
    for number, raw in enumerate(read_lines(path), start=1):
        line = raw.split("#", 1)[0].replace(",", " ").split()
        if line:
            rows.append(line)
            numbers.append(number)
    if not rows:
        return PointCloud(np.zeros((0, 3)), source={"format": "xyz"})
    width = len(rows[0])
    for tokens, number in zip(rows, numbers):
        if len(tokens) != width:
            raise GeometryFileError(path, f"{len(tokens)} columns, the first line has {width}",
                                    line=number)
    if width < 3:
        raise GeometryFileError(path, f"{width} columns, need at least x y z", line=numbers[0])
    values = floats(path, rows, numbers, "coordinate")
    normals, attributes = None, {}
    extra = values[:, 3:]
    if width == 6 and np.all(np.abs(np.linalg.norm(extra, axis=1) - 1.0) < 1e-3):
        normals = extra
    elif width > 3:
        attributes["extra"] = extra.copy()
    return PointCloud(values[:, :3], normals=normals, attributes=attributes,
                      source={"format": "xyz"})


def write(path, cloud):
    n = len(cloud)
    cols = [cloud.points]
    if cloud.normals is not None:
        cols.append(cloud.normals)
    for value in cloud.attributes.values():
        cols.append(np.asarray(value).reshape(n, int(np.prod(np.shape(value)[1:]))).astype(np.float64))
    rows = np.hstack(cols)
    with atomic_output(path, "w") as out:
        out.write("".join(" ".join(map(fmt, r)) + "\n" for r in rows.tolist()))
