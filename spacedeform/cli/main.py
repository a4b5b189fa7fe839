"""The ``spacedeform`` command line: deform, bind, apply, validate-cage, info, demo.

Every command exits 0 on success; on failure it prints one line ``spacedeform: error: ...`` on
stderr, exits 1 and leaves no output file (all writes are atomic).
"""
import argparse
import sys
import time

import numpy

from ..coordinates.registry import METHODS, method_named
from ..deformation.binding import Binding, BindingError, bind
from ..deformation.one_pass import deform
from ..geometry.volume import Volume
from ..io import read, write
from ..mesh.cage import as_cage, validate_cage_file
from ..backend.engine import device_report
from ..version import __version__
from .demo import run_demo

_FAILURES = (ValueError, TypeError, OSError, RuntimeError)


def _flagged_options():
    """``{flag: [(method, option), ...]}`` for every method option that has a command-line flag."""
    flags = {}
    for method in METHODS.values():
        for option in method.options:
            if option.flag:
                flags.setdefault(option.flag, []).append((method, option))
    return flags


def _add_engine_options(parser):
    parser.add_argument("--method", default="mvc", choices=sorted(METHODS),
                        help="coordinate method: " + "; ".join(f"{name}: {METHODS[name].title}"
                                                               for name in sorted(METHODS)) + " (default: mvc)")
    for flag, declared in sorted(_flagged_options().items()):
        option = declared[0][1]
        parser.add_argument(flag, dest=option.name, default=None, type=option.type, choices=option.choices,
                            help="; ".join(f"{method.name}: {o.help}" for method, o in declared))
    parser.add_argument("--device", default=None,
                        help="numpy, cpu, gpu, P:D or a name substring (default: $SPACEDEFORM_DEVICE, "
                             "else the first GPU, else the first OpenCL device)")
    parser.add_argument("--precision", choices=("float32", "float64"), default="float32",
                        help="floating-point type on the device (default: float32)")


def _add_quiet(parser):
    parser.add_argument("--quiet", action="store_true", help="no progress bars or messages")


def _method_options(args):
    """The options of ``args.method`` given on the command line (those left out take the method's
    defaults); a flag that the method does not have is an error naming the methods that do."""
    method = method_named(args.method)
    given = {}
    for flag, declared in _flagged_options().items():
        name = declared[0][1].name
        if getattr(args, name, None) is None:
            continue
        if name not in method.option_names:
            owners = ", ".join(m.name for m, _ in declared)
            raise ValueError(f"{flag} does not apply to method {method.name} (it is an option of {owners})")
        given[name] = getattr(args, name)
    if getattr(args, "gradients", False):
        if not method.gradients:
            raise ValueError(f"method {method.name} has no gradients (--gradients)")
        given["gradients"] = True
    return given


def _add_jacobian_options(parser):
    parser.add_argument("--vectors", type=lambda text: tuple(filter(None, text.split(","))), default=(),
                        metavar="NAMES", help="comma-separated (n, 3) attributes to transform by the "
                                              "Jacobian (e.g. velocity)")
    parser.add_argument("--distortion", action="store_true",
                        help="add per-point jacobian_det and distortion (s_max / s_min of the Jacobian)")


def _say(args, message):
    if not args.quiet:
        print(message, file=sys.stderr)


def _deform(args):
    start = time.perf_counter()
    geometry = read(args.input)
    cage = as_cage(args.cage)
    if isinstance(geometry, Volume):
        result = deform(geometry, cage, args.posed, method=args.method, dtype=args.precision,
                        device=args.device, progress=not args.quiet, grids=args.grids,
                        preserve_mass=args.preserve_mass, **_method_options(args))
        write(args.output, result)
        for report in result.report:
            _say(args, str(report))
        _say(args, f"deformed {len(geometry.grids)} grids of {args.input} with {args.method} "
                   f"({len(cage.vertices)}-vertex cage) into {args.output} in {time.perf_counter() - start:.2f} s")
        return
    if args.grids is not None or args.preserve_mass:
        raise ValueError("--grids and --preserve-mass apply to volumes (.vdb input) only")
    result = deform(geometry, cage, args.posed, method=args.method, dtype=args.precision,
                    device=args.device, progress=not args.quiet, vectors=args.vectors,
                    distortion=args.distortion, **_method_options(args))
    write(args.output, result)
    _say(args, f"deformed {len(geometry.points)} points of {args.input} with {args.method} "
               f"({len(cage.vertices)}-vertex cage) into {args.output} in {time.perf_counter() - start:.2f} s")


def _bind(args):
    start = time.perf_counter()
    geometry = read(args.input)
    binding = bind(geometry, args.cage, method=args.method, dtype=args.precision, device=args.device,
                   progress=not args.quiet, source=args.input, **_method_options(args))
    binding.save(args.binding)
    _say(args, f"bound {len(binding)} points of {args.input} to {args.cage} with {args.method} "
               f"into {args.binding} in {time.perf_counter() - start:.2f} s")


def _apply(args):
    binding = Binding.load(args.binding)
    source = args.input or binding.source
    if not source:
        raise BindingError(f"{args.binding} records no input geometry file: pass --input INPUT")
    binding.attach(read(source))
    write(args.output, binding.apply(args.posed, vectors=args.vectors, distortion=args.distortion))
    _say(args, f"applied {args.posed} to {len(binding)} points of {source} into {args.output}")


def _validate_cage(args):
    ok, text = validate_cage_file(args.file)
    print(text)
    return 0 if ok else 1


def _info(args):

    print(f"spacedeform {__version__}, numpy {numpy.__version__}, python {sys.version.split()[0]}")
    for line in device_report():
        print(line)


def _demo(args):
    run_demo(args.outdir, n_points=args.points, device=args.device, dtype=args.precision,
             progress=not args.quiet)


def build_parser():
    parser = argparse.ArgumentParser(prog="spacedeform", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"spacedeform {__version__}")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = commands.add_parser("deform", help="deform geometry from a rest cage to a posed cage in one pass")
    p.add_argument("--cage", required=True, help="rest cage file (OBJ, PLY, OFF)")
    p.add_argument("--posed", required=True, help="posed cage file, same triangles as the rest cage")
    _add_engine_options(p)
    _add_quiet(p)
    _add_jacobian_options(p)
    p.add_argument("--grids", type=lambda text: [name for name in text.split(",") if name], default=None,
                   metavar="NAMES", help="volumes: comma-separated grids to deform (default: all; the "
                                         "others are copied unchanged)")
    p.add_argument("--preserve-mass", action="store_true",
                   help="volumes: divide fog density by det J so that total mass is kept")
    p.add_argument("input", metavar="INPUT", help="geometry file (PLY, PCD, XYZ, LAS, LAZ, OBJ, OFF, STL, VDB)")
    p.add_argument("output", metavar="OUTPUT", help="deformed geometry file")
    p.set_defaults(run=_deform)

    p = commands.add_parser("bind", help="compute the coordinates of geometry in a rest cage, save a binding")
    p.add_argument("--cage", required=True, help="rest cage file")
    _add_engine_options(p)
    p.add_argument("--gradients", action="store_true",
                   help="also store the weights' gradients (3x the size), for exact Jacobians at apply")
    _add_quiet(p)
    p.add_argument("input", metavar="INPUT", help="geometry file")
    p.add_argument("binding", metavar="BINDING", help="binding file to write (.npz)")
    p.set_defaults(run=_bind)

    p = commands.add_parser("apply", help="deform bound geometry by a posed cage")
    p.add_argument("--input", default=None,
                   help="the bound geometry file (default: the one recorded in the binding)")
    _add_quiet(p)
    _add_jacobian_options(p)
    p.add_argument("binding", metavar="BINDING", help="binding file from 'spacedeform bind'")
    p.add_argument("posed", metavar="POSED", help="posed cage file")
    p.add_argument("output", metavar="OUTPUT", help="deformed geometry file")
    p.set_defaults(run=_apply)

    p = commands.add_parser("validate-cage", help="check a cage file; exit 1 when it is not a valid cage")
    p.add_argument("file", metavar="FILE")
    p.set_defaults(run=_validate_cage)

    p = commands.add_parser("info", help="OpenCL platforms, devices, float64 support, memory, versions")
    p.set_defaults(run=_info)

    p = commands.add_parser("demo", help="deform a generated scan by a generated cage into OUTDIR")
    p.add_argument("outdir", metavar="OUTDIR")
    p.add_argument("--points", type=int, default=300_000, help="points in the synthetic scan")
    p.add_argument("--device", default=None, help="as for deform")
    p.add_argument("--precision", choices=("float32", "float64"), default="float32")
    _add_quiet(p)
    p.set_defaults(run=_demo)
    return parser


def main(argv=None):
    args = build_parser().parse_args(argv)
    try:
        status = args.run(args)
    except KeyboardInterrupt:
        print("spacedeform: interrupted", file=sys.stderr)
        return 130
    except _FAILURES as error:
        message = " ".join(str(error).split()) or type(error).__name__
        print(f"spacedeform: error: {message}", file=sys.stderr)
        return 1
    return status or 0


if __name__ == "__main__":
    sys.exit(main())
