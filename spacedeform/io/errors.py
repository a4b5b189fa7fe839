"""The error raised for unreadable or malformed geometry files, and the check that a path is a file."""
import os
import stat

__all__ = ["GeometryFileError", "irregular_file"]


class GeometryFileError(ValueError):
    """A geometry file is malformed: the message names the file and what is wrong (with the
    line number for text formats)."""

    def __init__(self, path, message, line=None):
        self.path = str(path)
        self.line = line
        where = f"{self.path}, line {line}" if line is not None else self.path
        super().__init__(f"{where}: {message}")


def irregular_file(path):
    """What ``path`` is when it exists but is not a regular file (``"a directory"``, ``"a FIFO (named
    pipe)"``, ...), else None; a missing path raises FileNotFoundError. Readers ask this before they
    open a file: opening a FIFO would block until something writes to it."""
    mode = os.stat(path).st_mode
    if stat.S_ISREG(mode):
        return None
    for test, kind in ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO (named pipe)"),
                       (stat.S_ISSOCK, "a socket"), (stat.S_ISCHR, "a character device"),
                       (stat.S_ISBLK, "a block device")):
        if test(mode):
            return kind
    return "not a regular file"
