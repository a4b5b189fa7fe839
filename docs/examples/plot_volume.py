"""
A fog volume and a level set warped
===================================

Two OpenVDB volumes made by :mod:`spacedeform.datasets`: a noisy fog sphere and a level set
sphere, each inside an icosphere cage that is twisted, bent and stretched. A deformed volume is sampled at its own voxels: each output voxel finds
the rest-space point that lands on it (Newton's method with exact Jacobians), so the fog is
resampled, with its mass kept (``preserve_mass``), and the level set gets a rebuilt narrow band.
Shown: slices through y = 0 before and after, and the fog rendered (light absorbed along y).
"""
import matplotlib.pyplot as plt
import numpy as np

import spacedeform as sd
from spacedeform.datasets import fog_sphere, level_set_sphere, posed_cage, volume_cage

voxel = 0.06
fog, surface = fog_sphere(1.0, voxel), level_set_sphere(1.0, voxel)
vertices, triangles = volume_cage(fog, 2)
cage = sd.Cage(vertices, triangles)
posed = posed_cage(vertices, bend=70.0, twist=90.0) * [1.0, 1.0, 1.3]   # bent, twisted, stretched

rest = sd.Volume([fog, surface])
moved = sd.deform(rest, cage, posed, method="mvc", preserve_mass=True, progress=False)
print(*moved.report, sep="\n")

size = int(np.ceil(6.4 / voxel))
lo = -size // 2


def slice_y0(grid):
    """The grid's values on the plane y = 0, as a (z, x) image."""
    block = np.full((size, size, size), grid.background, dtype=np.float32)
    grid.copyToArray(block, ijk=(lo, lo, lo))
    return block[:, -lo, :].T


extent = [lo * voxel, (lo + size) * voxel, lo * voxel, (lo + size) * voxel]
fig, axes = plt.subplots(1, 4, figsize=(14, 4), layout="constrained")
for column, (volume, title) in enumerate(((rest, "rest"), (moved, "deformed"))):
    density, distance = (slice_y0(grid) for grid in volume.grids)
    cage_points = vertices if column == 0 else posed
    axes[column].imshow(density, origin="lower", extent=extent, cmap="inferno", vmin=0, vmax=1)
    axes[column].set_title(f"fog density, {title}")
    axes[2 + column].imshow(distance, origin="lower", extent=extent, cmap="coolwarm")
    axes[2 + column].contour(distance, levels=[0.0], origin="lower", extent=extent, colors="k")
    axes[2 + column].set_title(f"level set (zero contour), {title}")
    for ax in (axes[column], axes[2 + column]):
        near = np.abs(cage_points[:, 1]) < 0.3
        ax.plot(cage_points[near, 0], cage_points[near, 2], ".", color="c", markersize=3)
        ax.set_xlabel("x")
        ax.set_ylabel("z")
fig.suptitle("OpenVDB volumes deformed by inverse mapping (slices at y = 0; cage vertices near the plane in cyan)")
plt.show()

# %%
# The fog rendered: the light that crosses it along y, absorbed in proportion to the density.


def transmittance(grid):
    """exp(-k * density integrated along y), as a (z, x) image."""
    block = np.zeros((size, size, size), dtype=np.float32)
    grid.copyToArray(block, ijk=(lo, lo, lo))
    return np.exp(-3.0 * voxel * block.sum(axis=1)).T


fig, axes = plt.subplots(1, 2, figsize=(9, 4.5), layout="constrained")
for ax, volume, title in zip(axes, (rest, moved), ("rest", "deformed (mass kept)")):
    ax.imshow(1.0 - transmittance(volume.grids[0]), origin="lower", extent=extent, cmap="bone", vmin=0, vmax=1)
    ax.set_title(f"fog, {title}")
fig.suptitle("The fog volume rendered (absorption along y)")
plt.show()
