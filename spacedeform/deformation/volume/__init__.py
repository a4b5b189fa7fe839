"""OpenVDB volumes deformed through a cage, by inverse mapping.

Implementation notes: ``docs/guide/implementation.md``.
"""
import numpy as np

from ...geometry.volume import Volume, grid_kind
from ...mesh.cage import as_cage, posed_positions, warn_if_self_intersecting
from .cage_map import CageMap
from .grid import GridDeformation, deform_grid
from .report import GridReport, OutsideCageWarning

__all__ = ["GridReport", "deform_volume", "OutsideCageWarning"]


def deform_volume(volume, cage, posed_cage, method="mvc", *, grids=None, preserve_mass=False, tolerance=0.01,
                  max_iterations=12, dtype="float32", device=None, progress=True, rest_work=None, blocks=None,
                  **options):
    """``volume`` deformed from ``cage`` to ``posed_cage`` by inverse mapping (see the module docstring).

    Parameters
    ----------
    volume : Volume
    cage : Cage or path
    posed_cage : Cage, (V, 3) array_like or path
    method : str
        A key of :data:`spacedeform.coordinates.METHODS`.
    grids : sequence of str, optional
        Names of the grids to deform (default: all); the others are copied unchanged.
    preserve_mass : bool
        Divide fog density (float grids that are not level sets) by ``det J`` of the forward map.
    tolerance : float
        Residual ``|f(x) - y|`` at which a voxel's inverse map has converged, in output voxels.
    max_iterations : int
        Newton steps at most per voxel.
    dtype, device, progress, **options
        As for :func:`spacedeform.deform`; ``options`` go to the coordinate method.
    rest_work : dict, optional
        The rest-side work of each grid (:class:`~.rest.RestWork`: occupied leaves, content masks, the
        inside test's boxes), kept here by grid name and reused by later calls with the same grids and
        rest cage (the poses of an animation); the results are the same as without it.
    blocks : callable, optional
        ``blocks(deformation, out_leaves) -> gather``: starts stages 2-4 of a grid elsewhere (``deformation``: its
        :class:`~.grid.GridDeformation`, ``out_leaves``: its output leaves ``(m, 3)`` int64), for instance by
        blocks of output leaves across a Dask cluster (:func:`spacedeform.deformation.cluster.deform_volume_file`);
        ``gather()``, called once every grid is started, returns the grid's ``(ijk, values)`` and adds the
        blocks' counters to ``deformation.report`` (:func:`~.grid.add_block_report`). The result is the same
        as without it.

    Returns
    -------
    Volume
        With ``report``: a :class:`GridReport` per grid.
    """
    if not isinstance(volume, Volume):
        raise TypeError(f"volume must be a Volume, not {type(volume).__name__}")
    if not (np.isfinite(tolerance) and tolerance > 0):
        raise ValueError(f"tolerance must be a positive number of voxels, got {tolerance}")
    cage = as_cage(cage)
    warn_if_self_intersecting(cage, "the volume deformation's active region and content masks")
    posed = posed_positions(cage, posed_cage)
    names = volume.names
    selected = names if grids is None else list(grids)
    unknown = [name for name in selected if name not in names]
    if unknown:
        raise ValueError(f"grids {unknown} are not in the volume, which has {names}")
    fmap = CageMap(cage, posed, method, dtype=dtype, device=device, options=options)
    settings = dict(tolerance=tolerance, max_iterations=max_iterations, preserve_mass=preserve_mass,
                    rest_work=rest_work)
    out_grids, reports, pending = [], [], []
    for grid in volume.grids:
        if grid.name not in selected:
            copy = grid.deepCopy()
            report = GridReport(grid.name, grid_kind(grid), grid.gridClass)
            report.deformed = False
            out_grids.append(copy)
            reports.append(report)
            continue
        if blocks is None:
            deformed, report = deform_grid(grid, fmap, progress=progress, **settings)
        else:   # stage 1 here, stages 2-4 elsewhere: every grid's blocks under way before the first is merged
            deformation = GridDeformation(grid, fmap, **settings)
            pending.append((len(out_grids), deformation, blocks(deformation, deformation.region())))
            deformed, report = None, deformation.report
        out_grids.append(deformed)
        reports.append(report)
    for index, deformation, gather in pending:
        out_grids[index] = deformation.finish(*gather())
    result = Volume(out_grids, volume.metadata, source=None)
    result.report = reports
    return result
