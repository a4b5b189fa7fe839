"""Cage coordinates: the :class:`Coordinates` of points, and the methods that compute them
(mean value, Green, harmonic, positive mean value), each declared in :data:`METHODS`."""
from .base import Coordinates, GradientsMissing
from .green import green_coordinates
from .harmonic import harmonic_coordinates
from .method import Method, Option
from .mvc import mean_value_coordinates
from .pmvc import positive_mean_value_coordinates
from .registry import METHODS, method_named

__all__ = ["Coordinates", "GradientsMissing", "METHODS", "Method", "Option", "green_coordinates",
           "harmonic_coordinates", "mean_value_coordinates", "method_named", "positive_mean_value_coordinates"]
