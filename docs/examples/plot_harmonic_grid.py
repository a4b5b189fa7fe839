"""
A harmonic grid
===============

Harmonic coordinates are solved on a voxel grid: one Laplace equation per cage vertex, with the
cage's hat functions as boundary values on the cage. ``keep_grid=True`` keeps the solved grid
(``coords.grid``, a ``HarmonicGrid``): coordinates and gradients of any new point are then a
trilinear look-up. Shown, on a slice through the synthetic scan's cage (a bent one: concave):
the cells' classes (exterior, boundary, interior) and the harmonic function of one vertex, which
is non-negative and fades with the distance inside the cage.
"""
import matplotlib.pyplot as plt
import numpy as np

import spacedeform as sd
from spacedeform.datasets import posed_cage, scan_cage
from spacedeform.mesh.queries import inside_cage

straight, triangles = scan_cage(rings=9, sides=8)
cage = sd.Cage(posed_cage(straight, bend=150.0, twist=0.0), triangles)
candidates = np.random.default_rng(0).uniform(cage.vertices.min(axis=0), cage.vertices.max(axis=0), (4000, 3))
points = candidates[inside_cage(candidates, cage)]                 # points to bind, inside the cage
coords = sd.harmonic_coordinates(points, cage, resolution=32, keep_grid=True, progress=False)
harmonic = coords.grid
print(harmonic, coords.parameters["stage_seconds"])

vertex = int(np.argmax(np.asarray(coords.weights.sum(axis=0)).ravel()))   # the most influential vertex
grid = harmonic.grid
nz, ny, nx = harmonic.node_labels.shape
j = ny // 2                                                  # the node plane nearest y = 0
x = np.linspace(grid.origin[0], grid.origin[0] + grid.spacing * (nx - 1), 200)
z = np.linspace(grid.origin[2], grid.origin[2] + grid.spacing * (nz - 1), 200)
xx, zz = np.meshgrid(x, z)
plane = np.stack([xx.ravel(), np.full(xx.size, grid.origin[1] + grid.spacing * j), zz.ravel()], axis=1)
defined = harmonic.defined(plane) & inside_cage(plane, cage)      # the coordinates live inside the cage
values = np.full(len(plane), np.nan)
values[defined] = np.asarray(harmonic.coordinates(plane[defined]).weights[:, [vertex]].todense()).ravel()

fig, axes = plt.subplots(1, 2, figsize=(11, 5.5), layout="constrained")
labels = axes[0].imshow(harmonic.cell_labels[:, min(j, ny - 2), :], origin="lower", cmap="Pastel1",
                        extent=[x[0], x[-1], z[0], z[-1]])
axes[0].set_title(f"cells: exterior, boundary, interior ({'x'.join(map(str, grid.cells))} cells)")
shown = axes[1].imshow(values.reshape(xx.shape), origin="lower", cmap="viridis", extent=[x[0], x[-1], z[0], z[-1]])
axes[1].plot(*cage.vertices[vertex, [0, 2]], "r*", markersize=14)
axes[1].set_title("the harmonic coordinate of the marked vertex")
fig.colorbar(shown, ax=axes[1], shrink=0.8)
for ax in axes:
    ax.plot(cage.vertices[:, 0], cage.vertices[:, 2], "k.", markersize=3)
    ax.set_aspect("equal")
fig.suptitle("Harmonic coordinates on their grid (resolution 32, slice y = 0)")
plt.show()
