"""Tetrahedral meshes of closed surfaces, for volume ARAP, through one of two well-kept libraries:

Implementation notes: ``docs/guide/implementation.md``.
"""
import numpy as np

from ..backend.native import native_output_silenced
from ..geometry.kinds import GeometryError
from ..geometry.tets import TetMesh
from .operators import mesh_arrays

TETRAHEDRALIZE_METHODS = ("tetgen", "ftetwild")


def tetrahedralize(closed_mesh, *, max_volume=None, method="tetgen", epsilon=1e-3):
    """A :class:`~spacedeform.TetMesh` filling ``closed_mesh`` (a TriangleMesh, a Cage or
    ``(vertices, triangles)``).

    Parameters
    ----------
    max_volume : float, optional
        The largest tetrahedron volume wanted, in the input's units. TetGen then adds interior
        vertices (quality tetrahedra, radius-edge ratio 1.414) but never splits the boundary, so a
        few tetrahedra may exceed it (1 % of them, by up to a third, in a sphere); fTetWild
        takes it as the target edge length of a regular tetrahedron of this volume. Default: TetGen
        only adds what its quality bound needs; fTetWild an edge of 5 % of the bounding-box diagonal.
    method : {"tetgen", "ftetwild"}
        Which library (see the module's note): TetGen keeps the surface exactly, fTetWild tolerates a
        broken one.
    epsilon : float
        fTetWild only: how far the boundary may stray from the input, relative to its diagonal.
    """
    if method not in TETRAHEDRALIZE_METHODS:
        raise ValueError(f"tetrahedralize: method must be one of {', '.join(TETRAHEDRALIZE_METHODS)}, "
                         f"not {method!r}")
    if max_volume is not None and not (np.isfinite(max_volume) and max_volume > 0):
        raise ValueError(f"max_volume must be a positive number, not {max_volume!r}")
    vertices, triangles = mesh_arrays(closed_mesh)
    if method == "tetgen":
        return _tetgen(vertices, triangles, max_volume)
    return _ftetwild(vertices, triangles, max_volume, epsilon)


def _tetgen(vertices, triangles, max_volume):
    try:
        import tetgen
    except ImportError as error:
        raise ImportError(f"tetrahedralize(method='tetgen') needs tetgen: pip install tetgen ({error})") from None
    # p: the input is a surface to fill; q1.414: quality bound; Y: never split the boundary, so the
    # input's vertices and triangles stay those of the result; a: the volume bound; Q: quiet
    switches = "pq1.414Y" + ("" if max_volume is None else f"a{max_volume:.17g}") + "Q"
    generator = tetgen.TetGen(np.ascontiguousarray(vertices, dtype=np.float64),
                              np.ascontiguousarray(triangles, dtype=np.int32))
    try:
        with native_output_silenced():
            tet_vertices, tets = generator.tetrahedralize(switches=switches)[:2]
    except RuntimeError as error:
        raise GeometryError(f"tetrahedralize: TetGen cannot fill this surface: {error} "
                            f"(method='ftetwild' tolerates self-intersections, and remeshes the surface)") from None
    if not np.array_equal(tet_vertices[:len(vertices)], vertices):
        raise GeometryError("tetrahedralize: TetGen moved or dropped input vertices (duplicate vertices "
                            "in the surface?)")
    return TetMesh(tet_vertices, tets)


def _ftetwild(vertices, triangles, max_volume, epsilon):
    try:
        import pytetwild
    except ImportError as error:
        raise ImportError(f"tetrahedralize(method='ftetwild') needs pytetwild and pyvista: "
                          f"pip install pytetwild pyvista ({error})") from None
    options = {"epsilon": float(epsilon), "quiet": True}
    if max_volume is not None:
        options["edge_length_abs"] = float((6.0 * np.sqrt(2.0) * max_volume) ** (1.0 / 3.0))
    with native_output_silenced():
        tet_vertices, tets = pytetwild.tetrahedralize(vertices, triangles.astype(np.int32), **options)
    return TetMesh(tet_vertices, tets)

