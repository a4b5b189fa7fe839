"""Procedural sample data for spacedeform, and a registry of the shared third-party files.

Everything here is generated (deterministic for a ``seed``, float64); nothing third-party is
shipped. The shared files are only referenced by SHA-256, see :func:`shared_file`.
"""
from .registry import SHARED_FILES, SharedFileError, sha256_of, shared_data_root, shared_file
from .scan import SCAN_BOUNDS, posed_cage, scan_cage, synthetic_scan
from .shapes import icosphere, uniform_ball
from .volumes import fog_sphere, level_set_sphere, sample_volume, swirl_velocity, volume_cage

__all__ = [
    "icosphere",
    "uniform_ball",
    "synthetic_scan",
    "scan_cage",
    "posed_cage",
    "SCAN_BOUNDS",
    "SHARED_FILES",
    "SharedFileError",
    "shared_file",
    "shared_data_root",
    "sha256_of",
    "fog_sphere",
    "level_set_sphere",
    "swirl_velocity",
    "sample_volume",
    "volume_cage",
]
