"""``spacedeform blender-addon OUT.zip``: the Blender add-on (:mod:`spacedeform.blender`) as a zip that
Blender installs (Edit > Preferences > Add-ons > Install from Disk, or ``bpy.ops.preferences.addon_install``).

Implementation notes: ``docs/guide/implementation.md``.
"""
import json
import os
import sys
import time
import zipfile

from ..io.atomic import atomic_output

#: The package name of the add-on inside the zip (and inside Blender).
ADDON_PACKAGE = "spacedeform_blender"
#: The modules of spacedeform.blender that run inside Blender (the worker runs with this Python).
ADDON_MODULES = ("__init__.py", "addon.py", "jobs.py")


def write_addon(path, *, python=None):
    """Write the installable add-on zip to ``path`` (atomically).

    Parameters
    ----------
    path : str or os.PathLike
    python : str, optional
        The interpreter with spacedeform that runs the worker (default: this one, ``sys.executable``).
    """
    source = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "blender")
    config = {"python": os.path.abspath(python or sys.executable)}
    if not os.path.isfile(config["python"]):
        raise ValueError(f"--python {python}: no such interpreter")
    with atomic_output(path) as handle, zipfile.ZipFile(handle, "w", zipfile.ZIP_DEFLATED) as archive:
        for name in ADDON_MODULES:
            archive.write(os.path.join(source, name), f"{ADDON_PACKAGE}/{name}")
        archive.writestr(f"{ADDON_PACKAGE}/config.json", json.dumps(config, indent=1) + "\n")
    return config


def _blender_addon(args):
    start = time.perf_counter()
    config = write_addon(args.output, python=args.python)
    if not args.quiet:
        print(f"wrote the Blender add-on {args.output} (worker Python: {config['python']}) in "
              f"{time.perf_counter() - start:.2f} s", file=sys.stderr)


def add_blender_addon_command(commands):
    """Add the ``blender-addon`` command to the ``spacedeform`` subparsers ``commands``."""
    p = commands.add_parser("blender-addon", help="write the Blender add-on as an installable zip")
    p.add_argument("--python", default=None,
                   help="the Python with spacedeform that runs the add-on's worker (default: this one)")
    p.add_argument("--quiet", action="store_true", help="no message")
    p.add_argument("output", metavar="OUT.zip", help="the zip to write")
    p.set_defaults(run=_blender_addon)
