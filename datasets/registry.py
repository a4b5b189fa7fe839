"""Registry of the shared third-party test files, by SHA-256.

The files themselves are never shipped (several are non-commercial or unlicensed); they live
in a shared folder, ``$SPACEDEFORM_SHARED_DATA`` or else ``/work/shared/data``, described in
its ``SOURCES.md``. :func:`shared_file` finds one and checks its hash before handing it out.
"""
import hashlib
import os
from pathlib import Path, PurePosixPath

__all__ = ["SHARED_FILES", "SharedFileError", "shared_file", "shared_data_root", "sha256_of"]

DEFAULT_ROOT = "/work/shared/data"
ENVIRONMENT_VARIABLE = "SPACEDEFORM_SHARED_DATA"

#: relative path (POSIX) -> SHA-256 hex digest, from the shared folder's ``SHA256SUMS``
SHARED_FILES = {
    "cages-gc-bar/bar_cage_3d.obj": "dfa2a2ae7e18cbf168527783cd97bda3c0acb31e501a77cba722401b7f24664b",
    "cages-gc-bar/bar_cage_3d_deformed.obj": "ab9361d5ca04372ba1bf431d056d12025c69227c8c678e5386b7716ac4bbbf72",
    "cages-gc-bar/bar_cage_3d_more_deformed.obj": "9d678602cb439c045d620551426204be444efb91fa3384897e1d1972c8648715",
    "cages-gc-bar/bar_model_3d.obj": "b8fc7ef85b85e392cd381ba1525c72a3b15c829b2e6b003d9c2a59a9563536bc",
    "cages-mvc-horse/Horse_2.obj": "b6c933cd33cb511cac3153504753412b8ccc286c62187ba8f9909f2c3a5a831b",
    "cages-mvc-horse/Horse_2_Cage.obj": "2082ba2325b6f77d4dc35a4d4588029189adbc8339853bbb0d75e9c95ca9dd0c",
    "cages-tri-misc/bunny-cage-robust.obj": "64acb1f9efba88d02f7ca8e3ccb5f8b3dfb5ab8e0c0820718226c9924fdb9717",
    "cages-tri-misc/bunny.obj": "934abd2d8a9f98b306d2eaff064ac03f96eeeca74124dbf34093b27bd7130e05",
    "cages-tri-misc/hand_bones.obj": "bf1eb9b05290331d34274c1d1bff3ae28ba2eecfec2f37e50cc45dfe87f7c2ae",
    "cages-tri-misc/hand_bones_bounding-proxy.obj": "7f55f985e6fac73472baefce487c519b3debb68e38f2677b6f1e073f027102f7",
    "pointclouds/autzen_trim.las": "3d351885f3aa03d5ac92358037ba0b850ea4f56f644ffcc56d57cd5d830aaf75",
    "pointclouds/autzen_trim.laz": "75867b3e75cfc3c2e96da9f753c04c9fbaa6a59468dea13e2859f3109b38bd66",
    "pointclouds/bunny.pcd": "f5418a140de7a21adc8a46b83bca8ee05b0ebd5a5fe3ca8a0925bcb6535ed511",
    "scans/armadillo.obj": "fd25edd020bef63a5999073774ef4f0775d6ce96b7b17370e69019585f953508",
    "scans/bunny_watertight.obj": "6cf490920568a92737c837c5ccc2da57166b90c51376408e29bc0f78842b1e2f",
    "vdb/smoke.vdb": "09e5727dab14d1ef46532b9b731a8d2de4c1de333a97c443516fd8ae8ca8c03b",
    "vdb/smoke_double_dense.vdb": "cfc65c633b483471efb741b86d83f71fe343115d5d089ae6dd1fe6b149da38f6",
    "vdb/sphere.vdb": "27c266158458b52432795f6d8e72ac48524a65a8d2dc1721339ba287cdc2dba4",
    "vdb/zeno_vel_VDB_bound_v02.vdb": "35fcaf94bef18da14b04bd3468da39eba5d886652a084af0c02f4f8ca68fec34",
}

# (resolved path, size, mtime_ns) -> digest, so a file is hashed once per process
_VERIFIED = {}


class SharedFileError(ValueError):
    """A shared file exists but its content does not match the registered SHA-256."""


def shared_data_root(root=None):
    """The shared data folder: ``root``, else ``$SPACEDEFORM_SHARED_DATA``, else ``/work/shared/data``."""
    if root is not None:
        return Path(root)
    return Path(os.environ.get(ENVIRONMENT_VARIABLE) or DEFAULT_ROOT)


def sha256_of(path, *, chunk_size=1 << 20):
    """SHA-256 hex digest of the file at ``path``, read in chunks."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(chunk_size), b""):
            digest.update(block)
    return digest.hexdigest()


def _normalise(relative):
    text = str(relative).replace("\\", "/")
    while text.startswith("./"):
        text = text[2:]
    return str(PurePosixPath(text))


def shared_file(relative, root=None, *, registry=None):
    """Path of a registered shared file, after checking its SHA-256.

    Parameters
    ----------
    relative : str or os.PathLike
        Path inside the shared folder, e.g. ``"scans/armadillo.obj"``; must be a key of
        :data:`SHARED_FILES` (or of ``registry``).
    root : str or os.PathLike, optional
        The shared folder; defaults to ``$SPACEDEFORM_SHARED_DATA``, else ``/work/shared/data``.
    registry : dict, optional
        Relative path -> SHA-256 to use instead of :data:`SHARED_FILES`.

    Returns
    -------
    pathlib.Path

    Raises
    ------
    KeyError
        ``relative`` is not registered.
    FileNotFoundError
        The file is not in the shared folder.
    SharedFileError
        The file's content does not match its registered hash (a ``ValueError``).
    """
    registry = SHARED_FILES if registry is None else registry
    key = _normalise(relative)
    if key not in registry:
        raise KeyError(f"{relative!r} is not a registered shared file; known: {', '.join(sorted(registry))}")
    expected = registry[key].lower()
    base = shared_data_root(root)
    path = base / key
    if not path.is_file():
        raise FileNotFoundError(
            f"shared file {key!r} not found at {path} (set {ENVIRONMENT_VARIABLE} to the shared data folder)"
        )
    stat = path.stat()
    cache_key = (str(path.resolve()), stat.st_size, stat.st_mtime_ns)
    actual = _VERIFIED.get(cache_key)
    if actual is None:
        actual = sha256_of(path)
    if actual != expected:
        _VERIFIED.pop(cache_key, None)
        raise SharedFileError(
            f"shared file {path} has SHA-256 {actual}, expected {expected}: "
            "the file is corrupt or a different version; replace it with the registered one"
        )
    _VERIFIED[cache_key] = actual
    return path
