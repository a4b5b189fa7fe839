"""The spacedeform command line: deform, bind, apply, animate, fit, pose, edit, cage, validate-cage, info, demo.

Implementation notes: ``docs/guide/implementation.md``.
"""
import argparse
import os
import sys
import time
import warnings
from contextlib import contextmanager

import numpy

from ..coordinates.outside import deformed_points, needs_rest_points
from ..coordinates.registry import METHODS, method_named
from ..deformation.binding import Binding, BindingError, bind
from ..deformation.one_pass import deform
from ..deformation.posing import POSER_ENERGIES, CagePoser
from ..editing.arap import ENERGIES, ARAP
from ..editing.laplacian import LaplacianEditor
from ..geometry import TriangleMesh
from ..geometry.volume import Volume
from ..io import read, write
from ..io.handles import read_handles
from ..mesh.cage import as_cage, validate_cage_file
from ..mesh.make_cage import make_cage
from ..mesh.operators import WEIGHTS
from ..notes import Note
from ..backend.engine import device_report
from ..backend.memory import ENVIRONMENT_VARIABLE, format_bytes, memory_budget, parse_size
from ..version import __version__
from .blender_addon import add_blender_addon_command
from .animate import HELP as ANIMATE_HELP, add_animate_arguments, run_animate
from .demo import run_demo
from .stream import add_stream_options, run_streamed, wants_stream

_FAILURES = (ValueError, TypeError, OSError, RuntimeError, MemoryError)
#: The commands that allocate in proportion to their input: they take --memory-limit.
ALLOCATING = ("deform", "bind", "apply", "pose", "edit", "fit", "cage", "demo", "animate")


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


def _posed_by_handles(args, cage):
    """The cage posed by ``--handles`` (cage vertices or points anywhere) with ``--energy``."""
    handles = read_handles(args.handles)
    poser = CagePoser(cage, handles.positions(cage.vertices), method=args.method, energy=args.energy,
                      handle_weight=args.handle_weight, smoothness=args.smoothness, device=args.device,
                      **_method_options(args))
    posed = poser.solve(handles.target, iterations=args.iterations)
    _say(args, f"posed the {len(cage.vertices)}-vertex cage by {len(handles)} handles ({args.energy}, "
               f"{args.method} coordinates)")
    return posed


def _deform(args):
    start = time.perf_counter()
    if wants_stream(args):      # large files, tiles, --stream / cluster options: spacedeform.cli.stream
        cage = as_cage(args.cage)
        posed = args.posed if args.handles is None else _posed_by_handles(args, cage)
        return run_streamed(args, cage, posed, _method_options(args), lambda message: _say(args, message))
    geometry = read(args.input)
    cage = as_cage(args.cage)
    posed = args.posed if args.handles is None else _posed_by_handles(args, cage)
    if isinstance(geometry, Volume):
        result = deform(geometry, cage, posed, method=args.method, dtype=args.precision,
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
    result = deform(geometry, cage, posed, method=args.method, dtype=args.precision,
                    device=args.device, progress=not args.quiet, vectors=args.vectors,
                    distortion=args.distortion, **_method_options(args))
    write(args.output, result)
    missing = int(getattr(geometry, "missing", numpy.zeros(0)).sum())
    _say(args, f"deformed {len(geometry.points)} points of {args.input} with {args.method} "
               f"({len(cage.vertices)}-vertex cage) into {args.output} in {time.perf_counter() - start:.2f} s"
               + (f"; {missing} missing points (NaN) passed through unchanged" if missing else ""))


def _pose(args):
    cage = as_cage(args.cage)
    write(args.posed_out, TriangleMesh(_posed_by_handles(args, cage), cage.triangles))
    _say(args, f"wrote the posed cage to {args.posed_out}")


def _edit(args):
    start = time.perf_counter()
    mesh = read(args.mesh, kind="mesh")
    handles = read_handles(args.handles)
    if not handles.all_vertices:
        raise ValueError(f"{args.handles}: 'edit' moves mesh vertices: every handle must name a vertex (point "
                         f"handles anywhere need a cage: 'spacedeform pose' or 'deform --handles')")
    handles.positions(mesh.vertices)    # refuses vertices out of range, naming the rows
    if args.energy == "laplacian":
        moved = LaplacianEditor(mesh, handles.vertex, weights=args.weights, rotations="implicit").solve(
            handles.target, handle_weight=args.handle_weight)
    else:
        moved = ARAP(mesh, handles.vertex, energy=args.energy, weights=args.weights,
                     smoothness=args.smoothness).solve(handles.target, iterations=args.iterations)
    write(args.output, mesh.moved(moved))
    _say(args, f"edited {len(mesh.vertices)} vertices of {args.mesh} by {len(handles)} handles ({args.energy}) "
               f"into {args.output} in {time.perf_counter() - start:.2f} s")


HANDLES_HELP = ('handle file: JSON {"handles": [{"vertex": i, "target": [x, y, z]}, {"point": [x, y, z], '
                '"target": [x, y, z]}]} or CSV with the header vertex,tx,ty,tz or x,y,z,tx,ty,tz')


def _add_pose_options(parser, energies, default, handle_weight):
    parser.add_argument("--energy", choices=energies, default=default, help=f"rigidity energy (default: {default})")
    parser.add_argument("--handle-weight", type=float, default=handle_weight,
                        help=f"how strongly handles pull (default: {handle_weight:g})")
    parser.add_argument("--iterations", type=int, default=10, help="ARAP iterations (default: 10)")
    parser.add_argument("--smoothness", type=float, default=None,
                        help="smooth_rotations: weight of the rotation coupling (default: 0.02)")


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


def _fit(args):
    start = time.perf_counter()
    binding = Binding.load(args.binding)
    targets = read(args.targets)
    indices = None
    if "index" in getattr(targets, "attributes", {}):
        indices = targets.attributes["index"]
    elif len(targets.points) != len(binding):
        raise ValueError(f"{args.targets} has {len(targets.points)} points and the binding {len(binding)}: give "
                         f"every bound point in order, or an 'index' attribute naming each target's point")
    if needs_rest_points(binding.coordinates):
        if not binding.source:
            raise BindingError(f"{args.binding} keeps its rest points but records no geometry file")
        binding.attach(read(binding.source))
    posed = binding.fit(targets.points, indices=indices, smoothness=args.smoothness, rigid=args.rigid)
    write(args.posed_out, TriangleMesh(posed, binding.cage.triangles))
    moved = deformed_points(binding.coordinates, posed, None if binding.geometry is None else binding.geometry.points)
    error = numpy.linalg.norm((moved if indices is None else moved[indices]) - targets.points, axis=1)
    _say(args, f"fitted the {len(posed)}-vertex cage to {len(targets.points)} targets of {args.targets} "
               f"({'rigid' if args.rigid else f'smoothness {args.smoothness:g}'}): distance to the targets "
               f"{numpy.sqrt(numpy.mean(error ** 2)):.4g} RMS, {error.max():.4g} at most; wrote {args.posed_out} "
               f"in {time.perf_counter() - start:.2f} s")


def _cage(args):
    start = time.perf_counter()
    geometry = read(args.input)
    try:
        cage = make_cage(geometry, vertices=args.vertices, margin=args.margin)
    except ImportError as error:
        raise RuntimeError(str(error)) from None
    write(args.output, TriangleMesh(cage.vertices, cage.triangles))
    for note in cage.notes:
        _say(args, f"spacedeform: note: {note}")
    _say(args, f"wrote the {len(cage.vertices)}-vertex cage of {args.input} to {args.output} in "
               f"{time.perf_counter() - start:.2f} s")


def _validate_cage(args):
    ok, text = validate_cage_file(args.file)
    print(text)
    return 0 if ok else 1


def _info(args):

    print(f"spacedeform {__version__}, numpy {numpy.__version__}, python {sys.version.split()[0]}")
    for line in device_report():
        print(line)
    budget, source = memory_budget()
    print(f"memory budget: {format_bytes(budget)} ({source}; ${ENVIRONMENT_VARIABLE} or --memory-limit lowers it)")


def _demo(args):
    run_demo(args.outdir, n_points=args.points, device=args.device, dtype=args.precision,
             progress=not args.quiet)


def build_parser():
    parser = argparse.ArgumentParser(prog="spacedeform", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"spacedeform {__version__}")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = commands.add_parser("deform", help="deform geometry from a rest cage to a posed cage in one pass")
    p.add_argument("--cage", required=True, help="rest cage file (OBJ, PLY, OFF)")
    pose = p.add_mutually_exclusive_group(required=True)
    pose.add_argument("--posed", default=None, help="posed cage file, same triangles as the rest cage")
    pose.add_argument("--handles", default=None, help=HANDLES_HELP + " (the cage is posed by them)")
    _add_pose_options(p, POSER_ENERGIES, "arap", 100.0)
    _add_engine_options(p)
    _add_quiet(p)
    _add_jacobian_options(p)
    p.add_argument("--grids", type=lambda text: [name for name in text.split(",") if name], default=None,
                   metavar="NAMES", help="volumes: comma-separated grids to deform (default: all; the "
                                         "others are copied unchanged)")
    p.add_argument("--preserve-mass", action="store_true",
                   help="volumes: divide fog density by det J so that total mass is kept")
    add_stream_options(p)
    p.add_argument("input", metavar="INPUT", help="geometry file (PLY, PCD, XYZ, LAS, LAZ, E57, OBJ, OFF, STL, VDB), "
                                                  "or a directory / glob of point-cloud tiles")
    p.add_argument("output", metavar="OUTPUT", help="deformed geometry file (a directory for tiles)")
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

    p = commands.add_parser("animate", help=ANIMATE_HELP)
    add_animate_arguments(p)
    _add_engine_options(p)
    _add_quiet(p)
    _add_jacobian_options(p)
    p.set_defaults(run=lambda args: run_animate(args, _method_options(args)))

    p = commands.add_parser("pose", help="pose a cage by handles (cage vertices or points anywhere)")
    p.add_argument("--cage", required=True, help="rest cage file")
    p.add_argument("--handles", required=True, help=HANDLES_HELP + " (vertex: of the cage)")
    _add_pose_options(p, POSER_ENERGIES, "arap", 100.0)
    _add_engine_options(p)
    _add_quiet(p)
    p.add_argument("posed_out", metavar="POSED_OUT", help="posed cage file to write (OBJ, PLY, OFF)")
    p.set_defaults(run=_pose)

    p = commands.add_parser("edit", help="deform a mesh by handle vertices (ARAP or Laplacian editing)")
    p.add_argument("--handles", required=True, help=HANDLES_HELP + " (vertex handles only: of the mesh)")
    _add_pose_options(p, ENERGIES + ("laplacian",), "spokes_and_rims", 10.0)
    p.add_argument("--weights", choices=WEIGHTS, default="cotangent", help="edge weights (default: cotangent)")
    _add_quiet(p)
    p.add_argument("mesh", metavar="MESH", help="triangle mesh file (OBJ, PLY, OFF, STL)")
    p.add_argument("output", metavar="OUTPUT", help="edited mesh file")
    p.set_defaults(run=_edit)

    p = commands.add_parser("fit", help="fit the posed cage whose deformation best matches target positions")
    p.add_argument("--smoothness", type=float, default=1e-3,
                   help="weight of the cage Laplacian of the displacement (default: 1e-3; 0: plain least squares)")
    p.add_argument("--rigid", action="store_true", help="fit one rigid motion of the cage")
    _add_quiet(p)
    p.add_argument("binding", metavar="BINDING", help="binding file from 'spacedeform bind'")
    p.add_argument("targets", metavar="TARGETS",
                   help="point file: the bound points' targets in order, or with an 'index' attribute")
    p.add_argument("posed_out", metavar="POSED_OUT", help="posed cage file to write (OBJ, PLY, OFF)")
    p.set_defaults(run=_fit)

    p = commands.add_parser("cage", help="make a cage enclosing geometry: an alpha wrap, enclosure checked")
    p.add_argument("--vertices", type=int, default=200, help="about how many cage vertices (default: 200)")
    p.add_argument("--margin", type=float, default=None,
                   help="smallest distance from the input's points to the cage, in its units (default: 0.25 %% "
                        "of its bounding-box diagonal)")
    _add_quiet(p)
    p.add_argument("input", metavar="INPUT", help="geometry file (PLY, PCD, XYZ, LAS, LAZ, OBJ, OFF, STL, VDB)")
    p.add_argument("output", metavar="OUTPUT", help="cage file to write (OBJ, PLY, OFF)")
    p.set_defaults(run=_cage)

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
    add_blender_addon_command(commands)
    for name in ALLOCATING:
        commands.choices[name].add_argument(
            "--memory-limit", type=_memory_size, default=None, metavar="SIZE",
            help=f"memory budget: bytes or a size such as 8G (default: ${ENVIRONMENT_VARIABLE}, else the memory "
                 f"available); work that would need more is refused before it starts")
    return parser


def _memory_size(text):
    """argparse type of --memory-limit: ``text``, once it reads as a size."""
    try:
        parse_size(text)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None
    return text


@contextmanager
def _memory_limit(limit):
    """``$SPACEDEFORM_MEMORY_LIMIT`` set to ``limit`` (when given) for the block, then restored."""
    previous = os.environ.get(ENVIRONMENT_VARIABLE)
    if limit:
        os.environ[ENVIRONMENT_VARIABLE] = limit
    try:
        yield
    finally:
        if previous is None:
            os.environ.pop(ENVIRONMENT_VARIABLE, None)
        else:
            os.environ[ENVIRONMENT_VARIABLE] = previous


def _print_warning(message, category, filename, lineno, file=None, line=None):
    """Warnings as one line each: ``spacedeform: note: ...`` for notes, ``spacedeform: warning: ...``."""
    kind = "note" if issubclass(category, Note) else "warning"
    print(f"spacedeform: {kind}: {' '.join(str(message).split())}", file=sys.stderr)


def main(argv=None):
    args = build_parser().parse_args(argv)
    try:
        with warnings.catch_warnings(), _memory_limit(getattr(args, "memory_limit", None)):
            warnings.showwarning = _print_warning
            warnings.simplefilter("ignore" if getattr(args, "quiet", False) else "always", Note)
            warnings.filterwarnings("ignore", message="Non-empty compiler output")   # pyopencl's build log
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
