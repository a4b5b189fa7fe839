"""The package's version (also in setup.cfg)."""
#: The version of this copy of spacedeform (PEP 440).
__version__ = "0.1.0"
