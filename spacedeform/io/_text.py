"""Helpers shared by the text readers."""
import numpy as np

from .errors import GeometryFileError


def read_lines(path):
    """The file's lines (any of LF, CRLF, CR endings), decoded leniently."""
    with open(path, "rb") as handle:
        data = handle.read()
    return data.decode("utf-8", errors="surrogateescape").splitlines()


def floats(path, rows, line_numbers, what):
    """Convert a list of token lists (all the same length) to a float64 array; a bad token
    raises GeometryFileError with its line number."""
    try:
        return np.array(rows, dtype=np.float64)
    except ValueError:
        pass
    for tokens, number in zip(rows, line_numbers):
        for token in tokens:
            try:
                float(token)
            except ValueError:
                raise GeometryFileError(path, f"non-numeric {what} value {token!r}",
                                        line=number) from None
    raise GeometryFileError(path, f"malformed {what} data")


def fmt(value):
    """Shortest text that reads back as the same float64."""
    return repr(float(value))


def face_array(faces):
    """Faces read from a text file: an ``(m, k)`` int64 array when every face has k corners,
    else a list of int64 arrays (polygons of several sizes)."""
    if faces and len({len(f) for f in faces}) == 1:
        return np.array(faces, dtype=np.int64)
    if faces:
        return [np.array(f, dtype=np.int64) for f in faces]
    return np.zeros((0, 3), dtype=np.int64)
