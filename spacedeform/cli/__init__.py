"""The ``spacedeform`` command line (:func:`main`) and its demo."""
from .main import build_parser, main

__all__ = ["build_parser", "main"]
