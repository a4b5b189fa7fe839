"""Sphinx extension: the API reference pages written from ``spacedeform.__all__`` at each build.

A name added to ``__all__`` gets its page and its row in the reference with no edit here: it is
grouped by the subpackage that defines it (``spacedeform.deformation.binding`` -> "Deformation"),
documented by ``autoclass`` / ``autoexception`` / ``autofunction`` from its numpydoc docstring, and
a constant (``METHODS``, ``__version__``) by the ``#:`` comment of the assignment that defines it.
The pages go to ``docs/api/`` (generated; not kept in git).
"""
import importlib
import inspect
import sys
from pathlib import Path

from sphinx.errors import PycodeError
from sphinx.pycode import ModuleAnalyzer

PACKAGE = "spacedeform"

#: Section of the reference by subpackage, in reading order; a new subpackage gets its own name.
SECTIONS = {
    "coordinates": ("Coordinate methods", "Cage coordinates of query points, one function per method, and the registry of methods."),
    "deformation": ("Deformation", "Binding once and applying poses, one-shot deformation, posing a cage by handles."),
    "mesh": ("Cages", "The validated cage, automatic cages, tetrahedral meshes."),
    "geometry": ("Geometry", "What a cage deforms: point clouds, meshes, polygon soups, tetrahedral meshes, volumes."),
    "io": ("Files", "Reading and writing geometry files (atomic writes; nothing in a file is ever run)."),
    "editing": ("Surface deformers", "Handle-driven deformation of meshes and cages (ARAP, Laplacian editing)."),
    "backend": ("Devices and resources", "Errors of the OpenCL devices and of the memory budget."),
    "version": ("Package", "The package's own constants."),
}


def _section(name, obj):
    module = getattr(obj, "__module__", None) if (inspect.isclass(obj) or inspect.isroutine(obj)) else None
    if module is None:
        module = _defining_module(name, obj)[0]
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def _defining_module(name, obj):
    """(module name, ``#:`` comment) of the module-level assignment that defines the constant ``name``,
    searched in the package's modules already imported (importing the package loads them all)."""
    for module_name in sorted(sys.modules):
        if not module_name.startswith(PACKAGE + ".") or getattr(sys.modules[module_name], name, None) is not obj:
            continue
        try:
            comment = ModuleAnalyzer.for_module(module_name).find_attr_docs().get(("", name))
        except PycodeError:
            continue  # no source (a compiled module)
        if comment:
            return module_name, " ".join(line.strip() for line in comment if line.strip())
    raise ValueError(f"{PACKAGE}.{name} is a constant without a '#:' comment where it is assigned: "
                     f"add one (the API reference reads it)")


def _page(name, obj):
    title = f"{PACKAGE}.{name}"
    lines = [title, "=" * len(title), "", f".. currentmodule:: {PACKAGE}", ""]
    if inspect.isclass(obj) and issubclass(obj, BaseException):
        lines += [f".. autoexception:: {name}", "   :show-inheritance:"]
    elif inspect.isclass(obj):
        lines += [f".. autoclass:: {name}", "   :members:", "   :show-inheritance:"]
    elif inspect.isroutine(obj):
        lines += [f".. autofunction:: {name}"]
    else:
        _, comment = _defining_module(name, obj)
        value = repr(obj) if isinstance(obj, (str, int, float)) else None
        lines += [f".. data:: {name}"] + ([f"   :value: {value}"] if value else []) + ["", f"   {comment}"]
    return "\n".join(lines) + "\n"


def _write_if_changed(path, text):
    if not path.is_file() or path.read_text() != text:
        path.write_text(text)


def write_reference(app):
    """Write ``api/index.rst`` and one page per public name into the documentation source."""
    package = importlib.import_module(PACKAGE)
    out = Path(app.srcdir) / "api"
    out.mkdir(exist_ok=True)
    groups = {}
    for name in package.__all__:
        groups.setdefault(_section(name, getattr(package, name)), []).append(name)
    order = list(SECTIONS) + sorted(set(groups) - set(SECTIONS))
    lines = ["API reference", "=============", "",
             f"Every public name of ``{PACKAGE}`` (``import {PACKAGE} as sd``; its ``__all__``), "
             "grouped by the subpackage that defines it. Arrays are documented with their shapes and "
             "dtypes; each method's page names the paper it implements.", "",
             f".. currentmodule:: {PACKAGE}", ""]
    pages = set()
    for key in order:
        if key not in groups:
            continue
        title, summary = SECTIONS.get(key, (key.replace("_", " ").capitalize() or "Package", ""))
        lines += [title, "-" * len(title), "", summary, ""]
        documented = [name for name in groups[key] if inspect.isclass(getattr(package, name))
                      or inspect.isroutine(getattr(package, name))]
        if documented:
            lines += [".. autosummary::", ""] + [f"   {name}" for name in documented] + [""]
        for name in groups[key]:
            if name not in documented:   # constants: autosummary has no docstring to show for them
                lines += [f"- :data:`{name}`: {_defining_module(name, getattr(package, name))[1]}"]
        lines += ["", ".. toctree::", "   :hidden:", ""] + [f"   {name}" for name in groups[key]] + [""]
        for name in groups[key]:
            _write_if_changed(out / f"{name}.rst", _page(name, getattr(package, name)))
            pages.add(f"{name}.rst")
    for stale in out.glob("*.rst"):
        if stale.name not in pages and stale.name != "index.rst":
            stale.unlink()
    _write_if_changed(out / "index.rst", "\n".join(lines))


def setup(app):
    app.connect("builder-inited", write_reference)
    return {"parallel_read_safe": True, "parallel_write_safe": True}
