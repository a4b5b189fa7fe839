"""Deform geometry from a rest cage to a posed cage in one pass.

Implementation notes: ``docs/guide/implementation.md``.
"""
import numpy as np

from ..coordinates.base import apply_weights, jacobians_from_gradients
from ..coordinates.footprint import check_dense_weights
from ..coordinates.registry import method_named
from ..geometry.foreign import from_foreign
from ..geometry.kinds import PointCloud
from ..geometry.volume import Volume
from ..mesh.cage import as_cage, posed_positions
from .binding import points_of
from .jacobians import DerivedAttributes
from .volume import deform_volume


def deform(geometry, cage, posed_cage, method="mvc", *, dtype="float32", device=None, progress=True,
           vectors=(), distortion=False, **options):
    """``geometry`` deformed from ``cage`` to ``posed_cage`` in one pass.

    For methods with weight chunks (``Method.weight_chunks``: ``"mvc"``), bind and apply are fused chunk by chunk: each
    chunk's weights are used and dropped, so peak memory is bounded by the chunk size whatever the
    point count; where no Jacobian is needed, the method's positions kernel (``Method.positions``) deforms
    the points without weights at all. Returns the same kind of geometry (an ``(n, 3)`` array for an array input), every
    attribute kept. Point-cloud normals, ``vectors`` (names of (n, 3) attributes transformed by
    the Jacobian) and ``distortion`` (adds ``jacobian_det`` and ``distortion``) come from the exact
    Jacobian where the method has gradients; mesh normals are recomputed from the faces.

    Open3D and pymeshlab objects are taken and given back (:mod:`spacedeform.geometry.foreign`).
    A point cloud's missing points (``PointCloud.missing``) pass through unchanged, never evaluated.
    A :class:`~spacedeform.geometry.Volume` is deformed by inverse mapping instead
    (:func:`spacedeform.deformation.volume.deform_volume`, which takes ``grids=``, ``preserve_mass=``,
    ``tolerance=`` and ``max_iterations=`` in ``options``).

    Parameters
    ----------
    geometry : PointCloud, TriangleMesh, PolygonSoup, Volume, Open3D or pymeshlab object, or (n, 3) array_like of float
        What to deform (not modified).
    cage : Cage or cage file
        The rest cage.
    posed_cage : Cage, (V, 3) array_like of float or cage file
        The posed cage, with the rest cage's connectivity.
    method : {"mvc", "green", "harmonic", "pmvc"}
        A name of :data:`~spacedeform.METHODS`.
    dtype : {"float32", "float64"}
        Precision on the device.
    device : str, optional
        ``"numpy"``, ``"cpu"``, ``"gpu"``, ``"P:D"`` or part of a device name; ``None``: the default.
    progress : bool
        Show a progress bar on a terminal.
    vectors : sequence of str
        Names of ``(n, 3)`` attributes to transform by the Jacobian.
    distortion : bool
        Add the ``jacobian_det`` and ``distortion`` attributes.
    **options
        The method's options (``resolution=``, ``outside=``, ...; see ``METHODS[method].options``).

    Returns
    -------
    deformed : the type of ``geometry``
        A new object with the deformed points, every attribute kept.
    """
    geometry, back = from_foreign(geometry)
    if back is not None:
        return back(deform(geometry, cage, posed_cage, method, dtype=dtype, device=device, progress=progress,
                           vectors=vectors, distortion=distortion, **options))
    if isinstance(geometry, Volume):
        return deform_volume(geometry, cage, posed_cage, method, dtype=dtype, device=device,
                             progress=progress, **options)
    if isinstance(geometry, PointCloud) and geometry.missing.any():     # missing points pass through
        return geometry.with_present_part(deform(geometry.present_part(), cage, posed_cage, method, dtype=dtype,
                                                 device=device, progress=progress, vectors=vectors,
                                                 distortion=distortion, **options))
    spec = method_named(method)
    spec.check_options(options)
    cage = as_cage(cage)
    posed = posed_positions(cage, posed_cage)
    points = points_of(geometry)
    derived = DerivedAttributes(geometry, vectors, distortion)
    with_gradients = derived.needed and spec.gradients
    if derived.needs_jacobian and not with_gradients:
        raise ValueError(f"method {method!r} has no gradients: vectors and distortion need them")
    if with_gradients:
        options = dict(options, gradients=True)
    if spec.weight_chunks is None:
        check_dense_weights(len(points), cage, spec, dtype=dtype, device=device, gradients=with_gradients,
                            operation="deform")
        coordinates = spec.coordinates(points, cage, dtype=dtype, device=device, progress=progress, **options)
        if with_gradients:
            derived.add(slice(None), coordinates.jacobians(posed))
        return derived.moved(geometry, coordinates.deform(posed), exact_normals=with_gradients)
    if spec.positions is not None and not with_gradients and not options:
        moved = spec.positions(points, cage, posed, dtype=dtype, device=device, progress=progress)
        return derived.moved(geometry, moved, exact_normals=False)
    moved = np.empty_like(points)
    for chunk in spec.weight_chunks(points, cage, dtype=dtype, device=device, progress=progress, **options):
        rows = slice(chunk.start, chunk.stop)
        moved[rows] = apply_weights(chunk.weights, cage, posed)
        if with_gradients:
            derived.add(rows, jacobians_from_gradients(chunk.gradients, cage, posed))
    return derived.moved(geometry, moved, exact_normals=with_gradients)
