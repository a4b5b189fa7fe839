"""Stage 5: level sets rebuilt as narrow bands (OpenVDB's mesh round trip)."""
import numpy as np

from ...geometry.volume import import_openvdb


def rebuild_level_set(warped, grid, background):
    """A narrow-band level set with the input's half width from warped signed values (mesh round trip)."""
    vdb = import_openvdb()
    warped.signedFloodFill()
    points, triangles, quads = warped.convertToPolygons(isovalue=0.0, adaptivity=0.0)
    voxel = float(np.mean(grid.transform.voxelSize()))
    half_width = float(background) / voxel
    rebuilt = vdb.FloatGrid.createLevelSetFromPolygons(points, triangles=triangles, quads=quads,
                                                       transform=grid.transform.deepCopy(),
                                                       halfWidth=half_width)
    rebuilt.name = grid.name
    rebuilt.gridClass = grid.gridClass
    return rebuilt
