"""Point-cloud files deformed across a Dask cluster (``dask.distributed``), with the same bytes as
one process.

Implementation notes: ``docs/guide/implementation.md``.
"""
import hashlib
import json
import os
import shutil

import numpy as np

from ..backend.progress import progress_bar
from ..geometry.volume import Volume, import_openvdb
from ..io import read, write
from ..io.atomic import atomic_output
from ..io.chunks import (RANGE_EXTENSIONS, LasChunks, LasWriter, chunk_writer, las_output_header, las_records,
                         open_chunks)
from ..mesh.cage import as_cage, posed_positions
from .volume import deform_volume
from .volume.cage_map import CageMap
from .volume.grid import BLOCK_COUNTS, GridDeformation, add_block_report
from .volume.report import GridReport

__all__ = ["VolumeBlockDeformer", "deform_on_cluster", "deform_volume_file", "deform_volume_on_cluster",
           "local_cluster"]

#: Task retries on errors other than a lost worker (which the scheduler handles itself).
RETRIES = 2
#: A large file is cut into at least this many parts per worker (fewer points per part than
#: ``chunk_points`` where needed), so that no worker idles long while the last parts finish.
PARTS_PER_WORKER = 4
#: Output leaves (8^3 voxels) per volume block at most: about 150 MB of the inverse map's and the sampling's
#: peak (VOXEL_BYTES per voxel); fewer where needed for PARTS_PER_WORKER blocks per worker.
BLOCK_LEAVES = 512
_DEFORMERS = {}


#: Dask settings of the local clusters started here, for CPU-bound tasks on the machine's own cores: no
#: statistical profiler (a stack sample every 10 ms), the system and memory monitors every 2 s and 1 s, and
#: the event loop's tick every 200 ms. Measured idle on 2 cores: workers, nannies and client (with its
#: scheduler) 1.54 CPU seconds per 10 s with Dask's defaults, 0.30 with these.
QUIET_DASK = {"distributed.worker.profile.enabled": False, "distributed.admin.system-monitor.interval": "2s",
              "distributed.worker.memory.monitor-interval": "1s", "distributed.admin.tick.interval": "200ms"}


def local_cluster(workers, *, threads_per_worker=1):
    """A ``distributed.Client`` of a new local cluster of ``workers`` processes on 127.0.0.1, each with
    ``threads_per_worker`` threads: task threads, and PoCL's and the BLAS's threads alike (so that
    ``workers * threads_per_worker`` cores are used, not that many times every core), with the settings
    of :data:`QUIET_DASK`."""
    import dask
    from distributed import Client, LocalCluster

    threads = str(int(threads_per_worker))
    env = {"POCL_MAX_PTHREAD_COUNT": threads, "OMP_NUM_THREADS": threads, "OPENBLAS_NUM_THREADS": threads}
    with dask.config.set(QUIET_DASK):
        cluster = LocalCluster(n_workers=int(workers), threads_per_worker=int(threads_per_worker), processes=True,
                               host="127.0.0.1", dashboard_address=None, env=env)
    return Client(cluster)


def _deformer(key, deformer):
    """This worker's deformer of one run: the first one it was sent (a harmonic one keeps its grid)."""
    key = (key, type(deformer))
    if key not in _DEFORMERS:
        _DEFORMERS.clear()
        _DEFORMERS[key] = deformer
    return _DEFORMERS[key]


def _part_arrays(result, deformer):
    """What a part keeps of a deformed chunk: its points, normals, and the Jacobian attributes."""
    arrays = {"points": result.points}
    if result.normals is not None:
        arrays["normals"] = result.normals
    for name in deformer.vectors + (("jacobian_det", "distortion") if deformer.distortion else ()):
        arrays["attribute_" + name] = result.attributes[name]
    return arrays


def deform_part(key, deformer, input, start, stop, part, las_output=False):
    """Task: deform points ``start:stop`` of ``input`` and write them to ``part`` (.npz) atomically; a LAS/LAZ
    input into a LAS/LAZ output (``las_output``) as its output point records, which the client only appends."""
    if _load_part(part, stop - start) is not None:      # done before its worker was lost
        return stop - start
    deformer = _deformer(key, deformer)
    with open_chunks(input) as reader:
        cloud = reader.read(start, stop)
        if las_output and isinstance(reader, LasChunks):
            arrays = {"las_records": las_records(deformer(cloud), las_output_header(reader)).array}
        else:
            arrays = _part_arrays(deformer(cloud), deformer)
            if isinstance(reader, LasChunks):       # the records too: the client then decodes no LAZ again
                arrays["records"] = cloud.source["raw"]
    with atomic_output(part, "wb") as out:
        np.savez(out, **arrays)
    return stop - start


def deform_tile(key, deformer, tile, output, chunk_points):
    """Task: stream one tile into its output file."""
    return _deformer(key, deformer).stream(tile, output, chunk_points, progress=False)


def _rebuilt(cloud, part):
    """The deformed chunk from its input ``cloud`` and its part (as the deformer returned it)."""
    result = cloud.moved(part["points"], normals=part.get("normals"))
    for name in part:
        if name.startswith("attribute_"):
            result.attributes[name[len("attribute_"):]] = part[name]
    return result


def _load_part(path, count):
    """The arrays of the part at ``path`` if it is complete for ``count`` points, else None."""
    try:
        with np.load(path, allow_pickle=False) as part:
            first = part["las_records" if "las_records" in part.files else "points"]
            if len(first) == count and first.shape[1:] in ((), (3,)):
                return {name: part[name] for name in part.files}
    except (OSError, ValueError, KeyError):
        pass
    return None


def _manifest(folder, record, resume, free=()):
    """Check (``resume``) or start the run record of ``folder``. Returns whether finished work is kept,
    and the record in effect: a resumed run takes the entries named in ``free`` from the earlier one."""
    path = os.path.join(folder, "spacedeform-run.json")
    if resume and os.path.isfile(path):
        with open(path) as handle:
            previous = json.load(handle)
        changed = sorted(k for k in record if k not in free and previous.get(k) != record[k])
        if changed:
            raise ValueError(f"{folder}: the run to resume had other settings ({', '.join(changed)} differ); "
                             f"run without resume to start again")
        return True, previous
    if os.path.isfile(path) and os.path.basename(folder).endswith(".parts"):
        shutil.rmtree(folder)        # the parts of an earlier run are not kept without resume
    os.makedirs(folder, exist_ok=True)
    with atomic_output(path, "w") as out:
        json.dump(record, out)
    return False, record


def deform_on_cluster(input, output, deformer, tiles, *, client, chunk_points, resume=False, progress=True):
    """Deform ``input`` (or the files ``tiles``, into the directory ``output``) with ``deformer`` (a
    :class:`~spacedeform.deformation.streaming.ChunkDeformer`), the tasks spread over ``client``
    (see the module); :func:`spacedeform.deform_file` with ``client=`` calls it."""
    from distributed import as_completed

    key = deformer.key()
    record = {"settings": key}
    if tiles is not None:
        skip, _ = _manifest(output, dict(record, tiles=[os.path.basename(t) for t in tiles]), resume)
        outputs = [os.path.join(output, os.path.basename(t)) for t in tiles]
        todo = [(t, o) for t, o in zip(tiles, outputs) if not (skip and os.path.isfile(o))]
        futures = [client.submit(deform_tile, key, deformer, t, o, chunk_points, pure=False, retries=RETRIES)
                   for t, o in todo]
        with progress_bar(len(futures), "cluster: tiles", progress) as bar:
            for future in as_completed(futures):
                future.result()
                bar.update(1)
        return {"points": None, "files": len(tiles), "parts": len(tiles), "skipped": len(tiles) - len(todo)}
    if os.path.splitext(os.fspath(input))[1].lower() not in RANGE_EXTENSIONS:
        future = client.submit(deform_tile, key, deformer, input, output, chunk_points, pure=False, retries=RETRIES)
        return {"points": future.result(), "files": 1, "parts": 1, "skipped": 0}
    with open_chunks(input) as reader:
        count = reader.count
    stat = os.stat(input)
    folder = os.fspath(output) + ".parts"
    workers = max(1, len(client.scheduler_info().get("workers", ())))
    record.update(input=os.path.abspath(input), size=stat.st_size, mtime=stat.st_mtime_ns,
                  part_points=min(chunk_points, max(1, -(-count // (PARTS_PER_WORKER * workers)))))
    skip, record = _manifest(folder, record, resume, free=("part_points",))
    size = record["part_points"]
    ranges = [(start, min(start + size, count)) for start in range(0, count, size)]
    parts = [os.path.join(folder, f"part-{start:012d}-{stop:012d}.npz") for start, stop in ranges]
    done = [skip and _load_part(p, r[1] - r[0]) is not None for r, p in zip(ranges, parts)]
    las_output = os.path.splitext(os.fspath(output))[1].lower() in (".las", ".laz")
    futures = {client.submit(deform_part, key, deformer, os.path.abspath(input), start, stop, part, las_output,
                             pure=False, retries=RETRIES): index
               for index, ((start, stop), part) in enumerate(zip(ranges, parts)) if not done[index]}
    skipped, written = sum(done), 0
    with open_chunks(input) as reader, chunk_writer(output, reader) as write, \
            progress_bar(count, "cluster: points", progress) as bar:
        for future in as_completed(list(futures)):    # parts written out in order as soon as they are ready
            future.result()
            future.release()         # its part is on disk: a worker lost later must not recompute it
            done[futures[future]] = True
            bar.update(ranges[futures[future]][1] - ranges[futures[future]][0])
            while written < len(ranges) and done[written]:
                _assemble(write, reader, ranges[written], parts[written])
                written += 1
        for index in range(written, len(ranges)):      # the parts kept from an earlier run, to the end
            _assemble(write, reader, ranges[index], parts[index])
    shutil.rmtree(folder, ignore_errors=True)
    return {"points": count, "files": 1, "parts": len(ranges), "skipped": skipped}


def _assemble(write, reader, points, part):
    """Write the deformed chunk of ``points`` (start, stop) from its part."""
    start, stop = points
    arrays = _load_part(part, stop - start)
    if arrays is None:
        raise RuntimeError(f"{part}: the part of points {start}:{stop} is missing or incomplete")
    if "las_records" in arrays and isinstance(write, LasWriter):
        write.write_records(arrays["las_records"])
        return
    cloud = reader.cloud_of(arrays.pop("records")) if "records" in arrays else reader.read(start, stop)
    write(_rebuilt(cloud, arrays))


class VolumeBlockDeformer:
    """Stages 2-4 of blocks of output leaves of the grids of the .vdb file ``input`` (the workers' share of
    :func:`deform_volume_on_cluster`): each worker opens the file itself and keeps, per grid, its
    :class:`~.volume.grid.GridDeformation` (the rest-side work) for the blocks that follow.

    Parameters
    ----------
    input : str or os.PathLike
        The .vdb file, at a path that every worker can read.
    cage, posed
        Rest cage and posed cage (Cage, path, or posed vertex positions ``(V, 3)``).
    method, tolerance, max_iterations, preserve_mass, dtype, device, **options
        As for :func:`spacedeform.deformation.volume.deform_volume`.
    """

    def __init__(self, input, cage, posed, method="mvc", *, tolerance=0.01, max_iterations=12, preserve_mass=False,
                 dtype="float32", device=None, **options):
        self.input = os.path.abspath(input)
        stat = os.stat(self.input)
        self.stamp = (stat.st_size, stat.st_mtime_ns)
        self.cage = as_cage(cage)
        self.posed = posed_positions(self.cage, posed)
        self.method, self.dtype, self.device, self.options = method, dtype, device, options
        self.tolerance, self.max_iterations, self.preserve_mass = tolerance, max_iterations, bool(preserve_mass)
        self._grids = {}

    def settings(self):
        """The keyword arguments of :func:`~spacedeform.deformation.volume.deform_volume` for these settings."""
        return dict(tolerance=self.tolerance, max_iterations=self.max_iterations, preserve_mass=self.preserve_mass,
                    dtype=self.dtype, device=self.device, **self.options)

    def key(self):
        """Hex SHA-256 of everything the blocks depend on: the input file (path, size, time), cage, pose,
        method and settings."""
        digest = hashlib.sha256(self.cage.hash().encode())
        digest.update(np.ascontiguousarray(self.posed, dtype="<f8").tobytes())
        digest.update(repr((self.input, self.stamp, self.method, self.tolerance, self.max_iterations,
                            self.preserve_mass, self.dtype, str(self.device), sorted(self.options.items()))).encode())
        return digest.hexdigest()

    def __call__(self, name, leaves):
        """Stages 2-4 of grid ``name`` at the output leaves ``leaves`` ``(m, 3)`` int64: ``ijk`` ``(n, 3)``
        int64, ``values`` ``(n,)`` or ``(n, 3)`` float64, and the block's counters (a dict for
        :func:`~.volume.grid.add_block_report`)."""
        if name not in self._grids:
            grid = import_openvdb().read(self.input, name)
            fmap = CageMap(self.cage, self.posed, self.method, dtype=self.dtype, device=self.device,
                           options=self.options)
            self._grids[name] = GridDeformation(grid, fmap, tolerance=self.tolerance,
                                                max_iterations=self.max_iterations, preserve_mass=self.preserve_mass)
        deformation = self._grids[name]
        report = GridReport(name, deformation.kind, deformation.grid.gridClass)
        ijk, values = deformation.block(leaves, report)
        counts = {field: getattr(report, field) for field in BLOCK_COUNTS}
        return ijk, values, dict(counts, max_residual=report.max_residual, timings=report.timings)


def deform_block(key, deformer, name, leaves, part):
    """Task: stages 2-4 of grid ``name`` at ``leaves`` with ``deformer`` (a :class:`VolumeBlockDeformer`),
    written to ``part`` (.npz: ``ijk``, ``values``, ``report`` as JSON) atomically."""
    if _load_block(part) is not None:      # done before its worker was lost
        return part
    ijk, values, counts = _deformer(key, deformer)(name, leaves)
    with atomic_output(part, "wb") as out:
        np.savez(out, ijk=ijk, values=values, report=np.array(json.dumps(counts)))
    return part


def _load_block(path):
    """The ``ijk``, ``values`` and counters of the volume block at ``path`` if it is complete, else None."""
    try:
        with np.load(path, allow_pickle=False) as part:
            ijk, values, counts = part["ijk"], part["values"], json.loads(str(part["report"]))
    except (OSError, ValueError, KeyError):
        return None
    if ijk.ndim != 2 or ijk.shape[1:] != (3,) or len(values) != len(ijk) or not isinstance(counts, dict):
        return None
    return ijk, values, counts


class _ClusterBlocks:
    """The ``blocks`` of :func:`~spacedeform.deformation.volume.deform_volume`: each grid's output leaves
    cut into blocks, computed on ``client`` (or kept from an earlier run when ``keep``), gathered in order."""

    def __init__(self, client, deformer, names, folder, keep, block_leaves, progress):
        self.client, self.deformer, self.key = client, deformer, deformer.key()
        self.names, self.folder, self.keep, self.progress = names, folder, keep, progress
        workers = max(1, len(client.scheduler_info().get("workers", ())))
        self.block_leaves, self.workers = block_leaves, workers
        self.parts = self.skipped = 0

    def __call__(self, deformation, out_leaves):
        """Submit the blocks of ``deformation``'s grid; returns the function that gathers them."""
        name, count = deformation.grid.name, len(out_leaves)
        if count == 0:
            result = deformation.block(out_leaves, deformation.report)
            return lambda: result
        size = self.block_leaves or max(1, min(BLOCK_LEAVES, -(-count // (PARTS_PER_WORKER * self.workers))))
        ranges = [(start, min(start + size, count)) for start in range(0, count, size)]
        index = self.names.index(name)
        parts = [os.path.join(self.folder, f"grid-{index:03d}-leaves-{start:09d}-{stop:09d}.npz")
                 for start, stop in ranges]
        kept = {i for i, part in enumerate(parts) if self.keep and _load_block(part) is not None}
        futures = [self.client.submit(deform_block, self.key, self.deformer, name, out_leaves[start:stop], part,
                                      pure=False, retries=RETRIES)
                   for i, ((start, stop), part) in enumerate(zip(ranges, parts)) if i not in kept]
        self.parts += len(parts)
        self.skipped += len(kept)
        return lambda: self._gather(deformation, parts, kept, futures)

    def _gather(self, deformation, parts, kept, futures):
        """The ``(ijk, values)`` of a grid's blocks ``parts`` (in order) once its ``futures`` are done."""
        from distributed import as_completed

        name = deformation.grid.name
        with progress_bar(len(parts), f"cluster: grid {name!r} blocks", self.progress) as bar:
            bar.update(len(kept))
            for future in as_completed(futures):
                future.result()
                future.release()         # its block is on disk: a worker lost later must not recompute it
                bar.update(1)
        ijk, values = [], []
        for part in parts:
            block = _load_block(part)
            if block is None:
                raise RuntimeError(f"{part}: the block of grid {name!r} is missing or incomplete")
            ijk.append(block[0])
            values.append(block[1])
            add_block_report(deformation.report, block[2])
        return np.concatenate(ijk), np.concatenate(values)


def deform_volume_on_cluster(output, deformer, *, client, grids=None, block_leaves=None, resume=False,
                             progress=True):
    """Deform the .vdb file of ``deformer`` (a :class:`VolumeBlockDeformer`) into ``output``, the blocks
    of each grid spread over ``client`` (see the module); :func:`deform_volume_file` calls it.

    Parameters
    ----------
    output : str or os.PathLike
        The deformed .vdb file (written atomically); its blocks go to ``output + ".parts"`` meanwhile.
    deformer : VolumeBlockDeformer
    client : distributed.Client
    grids : sequence of str, optional
        Names of the grids to deform (default: all); the others are copied unchanged.
    block_leaves : int, optional
        Output leaves per block (default: :data:`BLOCK_LEAVES` at most, fewer for PARTS_PER_WORKER blocks
        per worker). A resumed run keeps the blocks of the same size only.
    resume : bool
        Keep the blocks an interrupted run with the same settings finished.
    progress : bool

    Returns
    -------
    dict
        ``grids`` (the reports, :class:`~.volume.report.GridReport`), ``files`` (1), ``parts`` (blocks) and
        ``skipped`` (blocks kept from an earlier run).
    """
    if block_leaves is not None and not (isinstance(block_leaves, (int, np.integer)) and block_leaves > 0):
        raise ValueError(f"block_leaves must be a positive integer, not {block_leaves!r}")
    volume = _read_volume(deformer.input)
    folder = os.fspath(output) + ".parts"
    keep, _ = _manifest(folder, {"settings": deformer.key(), "grids": None if grids is None else list(grids)},
                        resume)
    blocks = _ClusterBlocks(client, deformer, volume.names, folder, keep,
                            None if block_leaves is None else int(block_leaves), progress)
    result = deform_volume(volume, deformer.cage, deformer.posed, deformer.method, grids=grids, progress=progress,
                           blocks=blocks, **deformer.settings())
    write(output, result)
    shutil.rmtree(folder, ignore_errors=True)
    return {"grids": result.report, "files": 1, "parts": blocks.parts, "skipped": blocks.skipped}


def _read_volume(path):
    """The :class:`~spacedeform.geometry.Volume` of the file at ``path``, or a ValueError naming it."""
    volume = read(path)
    if not isinstance(volume, Volume):
        raise ValueError(f"{path}: not a volume (.vdb file) but a {type(volume).__name__}")
    return volume


def deform_volume_file(input, output, cage, posed, method="mvc", *, client=None, resume=False, block_leaves=None,
                       grids=None, preserve_mass=False, tolerance=0.01, max_iterations=12, dtype="float32",
                       device=None, progress=True, **options):
    """Deform the .vdb file ``input`` into ``output``: in this process (``spacedeform.write(output,
    spacedeform.deform(spacedeform.read(input), ...))``) or, with ``client``, by blocks of output leaves
    across a Dask cluster (:func:`deform_volume_on_cluster`), with the same grids.

    Parameters
    ----------
    input, output : str or os.PathLike
        .vdb files; ``input`` at a path every worker can read.
    cage, posed
        Rest cage and posed cage (Cage, path, or posed vertex positions ``(V, 3)``).
    method : str
        A name of :data:`spacedeform.METHODS`.
    client : distributed.Client, optional
    resume, block_leaves
        With a client: as for :func:`deform_volume_on_cluster`.
    grids, preserve_mass, tolerance, max_iterations, dtype, device, progress, **options
        As for :func:`~spacedeform.deformation.volume.deform_volume`.

    Returns
    -------
    dict
        ``grids`` (the :class:`~.volume.report.GridReport` of each grid), ``files`` (1) and, with a client,
        ``parts`` and ``skipped``.
    """
    deformer = VolumeBlockDeformer(input, cage, posed, method, tolerance=tolerance, max_iterations=max_iterations,
                                   preserve_mass=preserve_mass, dtype=dtype, device=device, **options)
    if client is not None:
        return deform_volume_on_cluster(output, deformer, client=client, grids=grids, block_leaves=block_leaves,
                                        resume=resume, progress=progress)
    if resume or block_leaves is not None:
        raise ValueError("resume and block_leaves need a cluster (client=...): one process deforms each grid whole")
    volume = _read_volume(deformer.input)
    result = deform_volume(volume, deformer.cage, deformer.posed, method, grids=grids, progress=progress,
                           **deformer.settings())
    write(output, result)
    return {"grids": result.report, "files": 1}
