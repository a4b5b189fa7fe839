"""``spacedeform animate``: a cage animation applied to geometry, frame by frame, with progress per frame."""
import sys
import time

from ..deformation.animation import animate

HELP = "deform geometry by every pose of an animated cage (frame patterns, globs, USD time samples)"


def add_animate_arguments(parser):
    """The arguments of ``animate`` that are its own (main.py adds the engine, quiet and Jacobian options)."""
    rest = parser.add_mutually_exclusive_group(required=True)
    rest.add_argument("--cage", default=None, help="rest cage file (OBJ, PLY, OFF, USD)")
    rest.add_argument("--binding", default=None, help="binding of INPUT from 'spacedeform bind' (instead of --cage)")
    parser.add_argument("--poses", required=True, metavar="POSES",
                        help="the cage's poses: cage_####.obj, cage_%%04d.ply, a glob ('poses/*.obj'), or a USD "
                             "file whose mesh prim has time samples")
    parser.add_argument("--prim", default=None, metavar="PATH", help="USD: the animated cage's mesh prim")
    parser.add_argument("--input-prim", default=None, metavar="PATH", help="USD input: the prim to deform")
    parser.add_argument("--frames", default=None, metavar="RANGES",
                        help="frames to deform: 10-50, 7, 1,5,10-20 (inclusive; default: all)")
    parser.add_argument("--resume", action="store_true",
                        help="skip the frames already written (files of the output pattern, time samples of a "
                             "USD output)")
    parser.add_argument("--gradients", action="store_true",
                        help="bind with the weights' gradients: point-cloud normals carried exactly by J")
    parser.add_argument("--grids", type=lambda text: [name for name in text.split(",") if name], default=None,
                        metavar="NAMES", help="volumes: comma-separated grids to deform (default: all)")
    parser.add_argument("--preserve-mass", action="store_true", help="volumes: divide fog density by det J")
    parser.add_argument("--volume-files", default=None, metavar="PATTERN",
                        help="a volume into a USD output: the frames' .vdb files (default: OUTPUT's name with "
                             "_####.vdb, beside it)")
    parser.add_argument("input", metavar="INPUT",
                        help="geometry file (PLY, PCD, XYZ, LAS, LAZ, OBJ, OFF, STL, VDB, USD) or a VDB sequence "
                             "(smoke_####.vdb)")
    parser.add_argument("output", metavar="OUTPUT",
                        help="frame pattern (out_####.ply, fog_####.vdb: one file per frame, numbered by the "
                             "pose's frame) or a .usd/.usda/.usdc file (one prim with time samples; a volume's "
                             "fields name its .vdb frames)")


def run_animate(args, options):
    """Run ``animate`` with the method ``options`` given on the command line; one line per frame on stderr."""
    start = time.perf_counter()
    records = animate(args.input, args.output, args.poses, cage=args.cage, binding=args.binding, prim=args.prim,
                      input_prim=args.input_prim, method=args.method, frames=args.frames, resume=args.resume,
                      dtype=args.precision, device=args.device, progress=not args.quiet, vectors=args.vectors,
                      distortion=args.distortion, grids=args.grids, preserve_mass=args.preserve_mass,
                      volume_files=args.volume_files, **options)
    written = skipped = 0
    for record in records:
        written += not record.skipped
        skipped += record.skipped
        if not args.quiet:
            what = "already written, skipped" if record.skipped else f"{record.seconds:.2f} s"
            print(f"frame {record.time:g}: {record.path} ({what})", file=sys.stderr)
    if not args.quiet:
        print(f"animated {args.input} by {written + skipped} poses of {args.poses} into {args.output}: {written} "
              f"frames written{f', {skipped} skipped' if skipped else ''} in {time.perf_counter() - start:.2f} s",
              file=sys.stderr)
