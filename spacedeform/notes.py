"""Notes: what the library did or noticed that a user may want to know but that is not wrong (a
cage file's polygons triangulated, triangles flipped). They are warnings of the category
:class:`Note`, so that Python code sees them as usual, and the command line prints each as one
line ``spacedeform: note: ...`` (not with a source line), leaving them out with ``--quiet``."""


class Note(UserWarning):
    """The category of spacedeform's notes."""
