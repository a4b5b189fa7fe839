"""``spacedeform deform`` streamed and on a Dask cluster (point clouds, and .vdb volumes by blocks): its options
and when it streams."""
import os
import sys
import time

from ..backend.memory import format_bytes, memory_budget
from ..deformation.cluster import deform_volume_file
from ..deformation.streaming import DEFAULT_CHUNK_POINTS, deform_file, tile_paths
from ..io.chunks import STREAMED_EXTENSIONS

#: A file streams by itself when it is larger than this share (1/8) of the memory budget (an in-memory
#: deform holds the file's records about six times over: read, points, weights, result, write).
STREAM_SHARE = 1 / 8


def add_stream_options(parser):
    """The streaming and cluster options of ``deform``."""
    group = parser.add_argument_group("streaming and clusters (point clouds; .vdb volumes by blocks of output "
                                      "leaves with --scheduler / --workers)")
    group.add_argument("--stream", action="store_true",
                       help="read and write the point cloud chunk by chunk (memory bounded by the chunk); "
                            "automatic for inputs larger than 1/8 of the memory budget, for E57, "
                            "and for a directory or glob of tiles")
    group.add_argument("--chunk-points", type=_positive, default=None, metavar="N",
                       help=f"points per chunk (and per cluster part) (default {DEFAULT_CHUNK_POINTS})")
    group.add_argument("--scheduler", default=None, metavar="ADDRESS",
                       help="spread the work over this Dask scheduler (e.g. tcp://10.0.0.5:8786)")
    group.add_argument("--workers", type=_positive, default=None, metavar="N",
                       help="start a local Dask cluster of N worker processes (1 thread each) for the run")
    group.add_argument("--resume", action="store_true",
                       help="with --scheduler or --workers: keep the parts a previous interrupted run finished")


def _positive(text):
    value = int(text)
    if value < 1:
        raise ValueError(f"expected a positive integer, got {text}")
    return value


def wants_stream(args):
    """Whether ``deform`` streams: asked for, a cluster named, tiles given, or a large input."""
    if args.stream or args.scheduler or args.workers or args.resume or args.chunk_points:
        return True
    if tile_paths(args.input) is not None:
        return True
    ext = os.path.splitext(args.input)[1].lower()
    if ext not in STREAMED_EXTENSIONS or not os.path.isfile(args.input):
        return False
    return ext == ".e57" or os.path.getsize(args.input) > STREAM_SHARE * memory_budget()[0]   # E57: streamed only


def run_streamed(args, cage, posed, options, say):
    """Deform ``args.input`` chunk by chunk, or a .vdb volume block by block (on the cluster when asked), and
    report it with ``say``."""
    if args.scheduler and args.workers:
        raise ValueError("give --scheduler (an existing cluster) or --workers (a local one), not both")
    if args.resume and not (args.scheduler or args.workers):
        raise ValueError("--resume needs --scheduler or --workers")
    volume = os.path.splitext(args.input)[1].lower() == ".vdb"
    if volume and (args.vectors or args.distortion or args.chunk_points):
        raise ValueError("--vectors, --distortion and --chunk-points apply to point clouds only, not to .vdb input")
    if not volume and (args.grids is not None or args.preserve_mass):
        raise ValueError("--grids and --preserve-mass apply to volumes (.vdb input) only")
    start, client = time.perf_counter(), None
    progress = not args.quiet and sys.stderr.isatty()
    try:
        if args.scheduler or args.workers:
            client = _client(args)
            say(f"cluster: {len(client.scheduler_info()['workers'])} workers at {client.scheduler.address}")
        if volume:
            report = deform_volume_file(args.input, args.output, cage, posed, method=args.method, client=client,
                                        resume=args.resume, grids=args.grids, preserve_mass=args.preserve_mass,
                                        dtype=args.precision, device=args.device, progress=progress, **options)
        else:
            report = deform_file(args.input, args.output, cage, posed, method=args.method,
                                 chunk_points=args.chunk_points, client=client, resume=args.resume,
                                 dtype=args.precision, device=args.device, progress=progress,
                                 vectors=args.vectors, distortion=args.distortion, **options)
    finally:
        if client is not None:
            cluster = client.cluster if args.workers else None
            client.close()
            if cluster is not None:
                cluster.close()
    if volume:
        for grid in report["grids"]:
            say(str(grid))
        parts = f" in {report['parts']} blocks ({report['skipped']} kept from before)" if "parts" in report else ""
        say(f"deformed {len(report['grids'])} grids of {args.input}{parts} with {args.method} "
            f"({len(cage.vertices)}-vertex cage) into {args.output} in {time.perf_counter() - start:.2f} s")
        return
    points = "" if report.get("points") is None else f"{report['points']} points of "
    parts = f", {report['parts']} parts ({report['skipped']} kept from before)" if "parts" in report else ""
    say(f"streamed {points}{args.input} with {args.method} ({len(cage.vertices)}-vertex cage) into {args.output} "
        f"in {time.perf_counter() - start:.2f} s{parts}; memory budget {format_bytes(memory_budget()[0])}")


def _client(args):
    from ..deformation.cluster import local_cluster

    if args.workers:
        return local_cluster(args.workers)
    from distributed import Client

    return Client(args.scheduler)
