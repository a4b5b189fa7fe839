"""Tetrahedral meshes of closed surfaces, for volume ARAP, through fTetWild (Hu et al., "Fast
tetrahedral meshing in the wild", SIGGRAPH 2020; the PyPI package ``pytetwild``, MPL-2.0): robust to
the self-intersections and gaps of real scans, but it remeshes the surface (the tetrahedra's
boundary approximates the input within ``epsilon`` of its size, its vertices are new)."""
import numpy as np

from ..geometry.tets import TetMesh
from .operators import mesh_arrays


def tetrahedralize(closed_mesh, *, max_volume=None, epsilon=1e-3):
    """A :class:`~spacedeform.TetMesh` filling ``closed_mesh`` (a TriangleMesh, a Cage or
    ``(vertices, triangles)``).

    Parameters
    ----------
    max_volume : float, optional
        The largest tetrahedron volume wanted, in the input's units (it sets fTetWild's target
        edge length, that of a regular tetrahedron of this volume); default: an edge of 5 % of the
        bounding-box diagonal.
    epsilon : float
        How far the boundary may stray from the input, relative to its bounding-box diagonal.
    """
    try:
        import pytetwild
    except ImportError as error:
        raise ImportError(f"tetrahedralize needs pytetwild and pyvista: pip install pytetwild pyvista "
                          f"({error})") from None
    vertices, triangles = mesh_arrays(closed_mesh)
    options = {"epsilon": float(epsilon), "quiet": True}
    if max_volume is not None:
        if not (np.isfinite(max_volume) and max_volume > 0):
            raise ValueError(f"max_volume must be a positive number, not {max_volume!r}")
        options["edge_length_abs"] = float((6.0 * np.sqrt(2.0) * max_volume) ** (1.0 / 3.0))
    tet_vertices, tets = pytetwild.tetrahedralize(vertices, triangles.astype(np.int32), **options)
    return TetMesh(tet_vertices, tets)
