"""Atomic file output: a failed write never leaves a half file nor harms an existing target."""
import os
import tempfile
from contextlib import contextmanager

__all__ = ["atomic_output"]


def _default_mode():
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


@contextmanager
def atomic_output(path, mode="wb", *, encoding="utf-8", newline="\n"):
    """Open a temporary file next to ``path``; on success it replaces ``path`` atomically.

    The temporary file lives in the destination folder (so ``os.replace`` is a rename on one
    file system). On leaving the block it is flushed, ``fsync``-ed and renamed onto ``path``.
    If the block raises, the temporary file is deleted and the exception re-raised: no file is
    left behind and an existing ``path`` is untouched.

    Parameters
    ----------
    path : str or os.PathLike
    mode : {"wb", "w"}
        Binary or text output.
    encoding, newline : str
        For text mode only.

    Yields
    ------
    file
        The open temporary file.
    """
    if mode not in ("wb", "w"):
        raise ValueError(f"mode must be 'wb' or 'w', got {mode!r}")
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix="." + os.path.basename(path) + ".", suffix=".tmp",
                               dir=folder)
    try:
        try:
            target_mode = os.stat(path).st_mode & 0o7777
        except FileNotFoundError:
            target_mode = _default_mode()
        if mode == "wb":
            handle = os.fdopen(fd, "wb")
        else:
            handle = os.fdopen(fd, "w", encoding=encoding, newline=newline)
        with handle:
            yield handle
            handle.flush()
            os.fsync(handle.fileno())
        os.chmod(tmp, target_mode)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    try:  # make the rename durable; best effort (not every platform allows it)
        dir_fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(dir_fd)
    except OSError:
        pass
    finally:
        os.close(dir_fd)
