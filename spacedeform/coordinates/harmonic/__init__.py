"""Harmonic coordinates (Joshi et al. 2007): the voxel grid (``grid``), its boundary scheme (``boundary``),
the multigrid-preconditioned Laplace solve (``laplace``), and the coordinates (``coordinates``)."""
from .coordinates import HarmonicGrid, harmonic_coordinates

__all__ = ["HarmonicGrid", "harmonic_coordinates"]
