"""The coordinate methods by name. Adding a method is one module ending with its
:class:`~spacedeform.coordinates.method.Method` and one entry in :data:`METHODS`."""
from .green import METHOD as GREEN
from .harmonic.coordinates import METHOD as HARMONIC
from .mvc import METHOD as MVC
from .pmvc import METHOD as PMVC

#: Method name -> :class:`~spacedeform.coordinates.method.Method`.
METHODS = {method.name: method for method in (MVC, GREEN, HARMONIC, PMVC)}


def method_named(name):
    """The :class:`~spacedeform.coordinates.method.Method` called ``name``, else a ValueError listing them."""
    if name not in METHODS:
        raise ValueError(f"unknown method {name!r}; available: {', '.join(sorted(METHODS))}")
    return METHODS[name]
