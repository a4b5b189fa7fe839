"""Cages and the questions asked of them: the validated :class:`Cage` (``cage``), the checks it
passes (``validation``) and geometric queries (``queries``: frame, edges, winding numbers,
distances and closest points)."""
from .cage import Cage, CageError, as_cage, posed_positions, validate_cage_file

__all__ = ["Cage", "CageError", "as_cage", "posed_positions", "validate_cage_file"]
