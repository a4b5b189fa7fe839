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
