"""Point-cloud files deformed chunk by chunk: memory bounded by the chunk, not the file.

Implementation notes: ``docs/guide/implementation.md``.
"""
import glob
import hashlib
import os
import time

import numpy as np

from ..coordinates.harmonic.coordinates import harmonic_coordinates
from ..coordinates.registry import method_named
from ..io.chunks import open_chunks, chunk_writer, STREAMED_EXTENSIONS
from ..mesh.cage import as_cage, posed_positions
from ..backend.memory import check_memory
from ..backend.progress import progress_bar
from .cluster import deform_on_cluster, deform_volume_file
from .one_pass import deform

__all__ = ["deform_file", "ChunkDeformer", "DEFAULT_CHUNK_POINTS", "tile_paths"]

#: Points per chunk by default: a chunk's arrays (records, points, result) take about 100 MB; the
#: engine's weight buffers stay within its own CHUNK_BYTES whatever the chunk.
DEFAULT_CHUNK_POINTS = 1 << 20
#: Bytes a chunk takes per point at most (its records read, kept and written; points; result;
#: attributes): chunk sizes are checked against the memory budget with it.
CHUNK_BYTES_PER_POINT = 320


class ChunkDeformer:
    """Deforms point-cloud chunks from ``cage`` to ``posed`` the same way whatever the chunk.

    Parameters
    ----------
    cage : Cage or path
    posed : Cage, (V, 3) array_like or path
    method : str
        A name of :data:`spacedeform.METHODS`.
    dtype, device, vectors, distortion, **options
        As for :func:`spacedeform.deform`.

    Calling it with a :class:`PointCloud` returns the deformed cloud.
    """

    def __init__(self, cage, posed, method="mvc", *, dtype="float32", device=None, vectors=(), distortion=False,
                 **options):
        self.spec = method_named(method)
        self.spec.check_options(options)
        self.cage = as_cage(cage)
        self.posed = posed_positions(self.cage, posed)
        self.method, self.dtype, self.device = method, dtype, device
        self.vectors, self.distortion, self.options = tuple(vectors), bool(distortion), dict(options)
        self._grid = None

    def key(self):
        """Hex SHA-256 of everything the result depends on: cage, pose, method, precision, device, options."""
        digest = hashlib.sha256(self.cage.hash().encode())
        digest.update(np.ascontiguousarray(self.posed, dtype="<f8").tobytes())
        digest.update(repr((self.method, self.dtype, str(self.device), self.vectors, self.distortion,
                            sorted(self.options.items()))).encode())
        return digest.hexdigest()

    def __call__(self, cloud):
        if cloud.normals is not None and not self.spec.gradients:
            raise ValueError(f"method {self.method!r} has no gradients: it re-estimates a cloud's normals from "
                             f"neighbourhoods, which a chunk cuts; stream with a method that has gradients")
        options = dict(self.options, grid=self._solved_grid()) if self.method == "harmonic" else self.options
        return deform(cloud, self.cage, self.posed, self.method, dtype=self.dtype, device=self.device,
                      progress=False, vectors=self.vectors, distortion=self.distortion, **options)

    def stream(self, input, output, chunk_points, progress=True):
        """Deform the file ``input`` into ``output`` chunk by chunk in this process; returns the point count."""
        with open_chunks(input) as reader, chunk_writer(output, reader) as write, \
                progress_bar(reader.count, f"deforming {os.path.basename(os.fspath(input))}", progress) as bar:
            for _, cloud in reader.chunks(chunk_points):
                write(self(cloud))
                bar.update(len(cloud))
            return reader.count

    def _solved_grid(self):
        """The harmonic grid, solved at the first call (``keep_grid``)."""
        if self._grid is None:
            options = {k: v for k, v in self.options.items() if k not in ("outside", "keep_grid")}
            self._grid = harmonic_coordinates(np.zeros((0, 3)), self.cage, dtype=self.dtype, device=self.device,
                                              progress=False, keep_grid=True, **options).grid
        return self._grid


def tile_paths(pattern):
    """The tiles of a directory (its streamed files, sorted) or of a glob pattern, else None."""
    pattern = os.fspath(pattern)
    if os.path.isdir(pattern):
        paths = [os.path.join(pattern, name) for name in sorted(os.listdir(pattern))]
    elif glob.has_magic(pattern):
        paths = sorted(glob.glob(pattern))
    else:
        return None
    tiles = [p for p in paths if os.path.isfile(p) and os.path.splitext(p)[1].lower() in STREAMED_EXTENSIONS]
    if not tiles:
        raise ValueError(f"{pattern}: no point-cloud tiles ({', '.join(STREAMED_EXTENSIONS)}) to deform")
    return tiles


def deform_file(input, output, cage, posed, method="mvc", *, chunk_points=None, client=None, resume=False,
                dtype="float32", device=None, progress=True, vectors=(), distortion=False, **options):
    """Deform a point-cloud file (or a directory / glob of tiles) into ``output``, chunk by chunk.

    Parameters
    ----------
    input : str or os.PathLike
        A LAS, LAZ, binary PLY, binary PCD, XYZ or E57 file; or a directory or glob pattern of
        such tiles (then ``output`` is a directory, one file per tile, same names); or a .vdb volume,
        deformed by blocks of output leaves (:func:`~spacedeform.deformation.cluster.deform_volume_file`:
        ``options`` takes its ``grids=``, ``preserve_mass=``, ``block_leaves=``, ...).
    output : str or os.PathLike
        The deformed file: the same bytes as ``spacedeform.write(output, spacedeform.deform(
        spacedeform.read(input), ...))``.
    cage, posed
        Rest cage and posed cage (Cage, path, or posed vertex positions ``(V, 3)``).
    method : str
        A name of :data:`spacedeform.METHODS`.
    chunk_points : int, optional
        Points per chunk (default :data:`DEFAULT_CHUNK_POINTS`): bounds the memory.
    client : distributed.Client, optional
        Spread the work over this Dask cluster (:mod:`spacedeform.deformation.cluster`).
    resume : bool
        With a client: keep the parts (or tiles) a previous, interrupted run finished.
    dtype, device, progress, vectors, distortion, **options
        As for :func:`spacedeform.deform`.

    Returns
    -------
    dict
        ``points`` (int), ``files`` (int, outputs written), ``seconds`` (float) and, with a
        client, ``parts`` and ``skipped`` (parts kept from an earlier run).
    """
    if os.path.splitext(os.fspath(input))[1].lower() == ".vdb":    # volumes: by blocks of output leaves
        if chunk_points is not None or vectors or distortion:
            raise ValueError("chunk_points, vectors and distortion are for point clouds, not a .vdb volume")
        return deform_volume_file(input, output, cage, posed, method, client=client, resume=resume, dtype=dtype,
                                  device=device, progress=progress, **options)
    chunk_points = DEFAULT_CHUNK_POINTS if chunk_points is None else chunk_points
    if not (isinstance(chunk_points, (int, np.integer)) and chunk_points > 0):
        raise ValueError(f"chunk_points must be a positive integer, not {chunk_points!r}")
    check_memory(int(chunk_points) * CHUNK_BYTES_PER_POINT, f"streaming chunks of {chunk_points} points",
                 "use a smaller chunk_points (--chunk-points)")
    start = time.perf_counter()
    settings = dict(method=method, dtype=dtype, device=device, vectors=tuple(vectors), distortion=bool(distortion),
                    **options)
    deformer = ChunkDeformer(cage, posed, **settings)
    tiles = tile_paths(input)
    if client is not None:
        report = deform_on_cluster(input, output, deformer, tiles, client=client, chunk_points=int(chunk_points),
                                   resume=resume, progress=progress)
    elif resume:
        raise ValueError("resume needs a cluster (client=...): a single process writes the output in one pass")
    elif tiles is None:
        report = {"points": deformer.stream(input, output, int(chunk_points), progress), "files": 1}
    else:
        os.makedirs(output, exist_ok=True)
        report = {"points": sum(deformer.stream(tile, os.path.join(output, os.path.basename(tile)), int(chunk_points),
                                                progress) for tile in tiles), "files": len(tiles)}
    report["seconds"] = time.perf_counter() - start
    return report
