"""The error raised for unreadable or malformed geometry files."""

__all__ = ["GeometryFileError"]


class GeometryFileError(ValueError):
    """A geometry file is malformed: the message names the file and what is wrong (with the
    line number for text formats)."""

    def __init__(self, path, message, line=None):
        self.path = str(path)
        self.line = line
        where = f"{self.path}, line {line}" if line is not None else self.path
        super().__init__(f"{where}: {message}")
