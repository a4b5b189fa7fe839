"""OpenVDB volumes deformed through a cage, by inverse mapping.

A deformed volume is sampled at its own voxels: every output voxel centre ``y`` (deformed space,
the grid's own index space and transform) needs the rest-space point ``x`` with ``f(x) = y``,
where ``f`` is the cage deformation (coordinates w.r.t. the rest cage applied to the posed cage:
:class:`~.cage_map.CageMap`). The input grid is then sampled at ``x``. Per grid
(:func:`~.grid.deform_grid`, one function per stage; :class:`~.grid.GridDeformation` runs stages 2-4
on any block of output leaves, so that a cluster can share them out), the stages are:

1. **Active region** (:func:`~.grid.active_region`, :mod:`.region`). The input's leaf nodes and
   active tiles are found by probing the tree (one accessor probe per internal node, then per
   leaf position inside the nodes that have children: work per leaf, never per voxel). The
   corners and centres of those leaves are mapped forward by ``f``; each leaf's image box,
   widened by a margin (1 voxel for the trilinear support, plus twice the deviation of the
   mapped centre from the mean of the mapped corners, a measure of the map's curvature over the
   leaf), marks the output leaves to look at. The input's content (values other than the
   background) is read once by dense 32³ pieces (:class:`~.region.Content`): the 4³ blocks with
   content, and a sparse mask of the voxels within ``SUPPORT_MARGIN`` (2) voxels of content.
2. **Inverse map** (:func:`~.grid.inverse_map`, :mod:`.newton`). On a lattice of every 4th voxel
   of those output leaves, ``x`` is found by Newton's method with the exact Jacobians (the
   gradients of the rest-cage coordinates at ``x``), from the first guess "coordinates of ``y``
   w.r.t. the posed cage, applied to the rest cage". Lattice cells whose rest-space image (the
   box of their nodes' ``x`` widened by one voxel) touches no 4³ input block with content are
   dropped; in the others, ``x`` is interpolated trilinearly from the cell's nodes and voxels
   whose interpolated ``x`` is not near content (the mask) are dropped too (all keep the
   background). The remaining voxels are refined by Newton steps: with exact Jacobians from the
   first step where ``J`` is used later (``preserve_mass`` fog, vec3s grids: so det J and J v
   are exact at each voxel's converged ``x``), else with the interpolated inverse Jacobian
   (exact after ``CHORD_STEPS``). MVC is evaluated through
   :func:`~spacedeform.coordinates.mvc.mean_value_weight_chunks` (one kernel set-up, weights and
   gradients used chunk by chunk). A voxel is converged when its residual ``|f(x) - y|``,
   measured in output voxels, is below ``tolerance`` (default 0.01 voxel). Voxels that do not
   converge within ``max_iterations``, and voxels whose ``x`` lies outside the rest cage
   (:func:`~.inside.inside_rest_cage`, tested only where the value differs from the background),
   get the background and are counted in the report (:class:`~.report.GridReport`).
3. **Sampling** (:func:`~.grid.sample`, :mod:`.sampling`): trilinear in the input's index space
   (OpenVDB's ``BoxSampler``: voxel centres at integer index coordinates, values of active and
   inactive voxels and tiles alike), from dense blocks of 32³ (+1) voxels copied out of the tree
   only where samples fall.
4. **Values** (:func:`~.grid.carried_values`): fog with ``preserve_mass=True`` is divided by
   ``det J`` of the forward map; vec3s grids are transformed by ``J`` (``J^-T``, normalised where
   asked, for covariant vector types).
5. **Output grid** (:func:`~.grid.output_grid`): output voxels are active where their value
   differs from the background; the tree is pruned. Level sets (:mod:`.level_set`) are rebuilt
   as narrow bands with the input's half width and class: the warped values are
   sign-flood-filled, meshed at the zero crossing and the mesh converted back into a signed
   distance field (OpenVDB's mesh round trip).

Names, grid classes, vector types, transforms, per-grid and file metadata survive.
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
