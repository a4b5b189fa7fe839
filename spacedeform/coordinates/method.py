"""What a coordinate method declares about itself, so that binding, the one-pass deformation, the
volume map and the command line read its capabilities instead of testing names and signatures.

Implementation notes: ``docs/guide/implementation.md``.
"""
from dataclasses import dataclass
from typing import Callable, Optional, Tuple

#: Where a method's coordinates are defined.
DOMAINS = ("everywhere", "inside")
#: How a method stores its coordinates.
STORAGES = ("vertex-major", "coordinate-or-point-major", "point-major", "sparse")


@dataclass(frozen=True)
class Option:
    """A keyword option of a method's coordinate function and, with ``flag``, its command-line flag.

    ``type`` and ``choices`` convert and check the flag's value (argparse); ``help`` says what
    the option does for this method.
    """

    name: str
    help: str
    flag: Optional[str] = None
    type: Optional[Callable] = None
    choices: Optional[Tuple[str, ...]] = None


@dataclass(frozen=True)
class Method:
    """A coordinate method and its capabilities.

    Attributes
    ----------
    name : str
        The key users pass as ``method=`` and ``--method``.
    title : str
        What the coordinates are called, e.g. ``"mean value coordinates"``.
    reference : str
        The paper the method implements.
    coordinates : callable
        ``(points, cage, *, dtype, device, progress, **options) -> Coordinates``.
    domain : {"everywhere", "inside"}
        ``"inside"``: defined inside the cage only; such methods take ``outside=`` (the policy
        for points outside, :mod:`spacedeform.coordinates.outside`).
    gradients : bool
        The coordinate function takes ``gradients=True`` (exact Jacobians).
    face_weights : bool
        The coordinates have face weights (Green's psi) besides the vertex weights.
    storage : str
        Layout of the coordinates: one of :data:`STORAGES`.
    weight_chunks : callable or None
        A generator of weight chunks ``(start, stop, weights, gradients)`` with the coordinate
        function's signature (no options), for a one-pass deformation in bounded memory.
    positions : callable or None
        ``(points, cage, posed, *, dtype, device, progress) -> (n, 3)``: the deformed points without the
        weights (no options), for one-pass deformations that need no Jacobian.
    reusable_storage : callable or None
        ``(n_points, cage, *, dtype, device, gradients) -> storage`` that the coordinate function
        writes into when passed as ``out=``: callers evaluating many chunks reuse one.
    options : tuple of Option
        The method's own keyword options.
    """

    name: str
    title: str
    reference: str
    coordinates: Callable
    domain: str
    gradients: bool
    face_weights: bool
    storage: str
    weight_chunks: Optional[Callable] = None
    positions: Optional[Callable] = None
    reusable_storage: Optional[Callable] = None
    options: Tuple[Option, ...] = ()

    def __post_init__(self):
        if self.domain not in DOMAINS:
            raise ValueError(f"method {self.name!r}: domain must be one of {DOMAINS}, not {self.domain!r}")
        if self.storage not in STORAGES:
            raise ValueError(f"method {self.name!r}: storage must be one of {STORAGES}, not {self.storage!r}")

    @property
    def option_names(self):
        return tuple(option.name for option in self.options)

    @property
    def keywords(self):
        """Every keyword the coordinate function takes beyond ``dtype``, ``device``, ``progress``:
        the options, ``gradients`` where it has them and ``out`` where it has reusable storage."""
        return (self.option_names + (("gradients",) if self.gradients else ())
                + (("out",) if self.reusable_storage is not None else ()))

    def check_options(self, options):
        """``options`` (a dict) if every key is one of :attr:`keywords`, else a ValueError."""
        unknown = sorted(set(options) - set(self.keywords))
        if unknown:
            raise ValueError(f"method {self.name!r} has no option {', '.join(map(repr, unknown))} "
                             f"(its options: {', '.join(self.keywords) or 'none'})")
        return options
