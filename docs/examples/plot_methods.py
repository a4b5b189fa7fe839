"""
The four coordinate methods side by side
========================================

A concave cage — the synthetic scan's prism cage bent into a "C" — and a grid of points in its
plane of symmetry (y = 0). For each method, the top row colours the points by the weight of one
cage vertex (the marked one, on the inside of the bend), the middle row by each point's most
negative weight, and the bottom row shows the points carried by the pose that straightens the
cage again.

* Mean value coordinates (``mvc``) are smooth and defined everywhere, but a concave cage gives
  them negative weights: a point in one arm "sees" the other arm through the cage's wall.
* Green coordinates (``green``) have vertex and face weights; their vertex weights go negative too,
  and the straightened grid keeps its right angles (quasi-conformal).
* Harmonic coordinates (``harmonic``) and positive mean value coordinates (``pmvc``) are never
  negative: their weights fade with the distance *inside* the cage, not through its walls.
"""
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.colors import TwoSlopeNorm

import spacedeform as sd
from spacedeform.datasets import posed_cage, scan_cage
from spacedeform.mesh.queries import inside_cage

straight, triangles = scan_cage(rings=17, sides=8)
straight[:, :2] *= 0.8                                 # a slimmer prism
bent = posed_cage(straight, bend=340.0, twist=0.0)     # concave: a horseshoe in the x-z plane
cage = sd.Cage(bent, triangles)

# a grid in the plane y = 0, kept where it is inside the cage
lo, hi = bent.min(axis=0), bent.max(axis=0)
x, z = np.meshgrid(np.linspace(lo[0], hi[0], 90), np.linspace(lo[2], hi[2], 90))
grid = np.stack([x.ravel(), np.zeros(x.size), z.ravel()], axis=1)
points = grid[inside_cage(grid, cage)]

methods = {
    "mvc": sd.mean_value_coordinates(points, cage, progress=False),
    "green": sd.green_coordinates(points, cage, progress=False),
    "harmonic": sd.harmonic_coordinates(points, cage, resolution=24, progress=False),
    "pmvc": sd.positive_mean_value_coordinates(points, cage, resolution=16, progress=False),
}

def dense(matrix):
    return np.asarray(matrix.todense() if hasattr(matrix, "todense") else matrix)


vertex = int(np.argmin(dense(methods["mvc"].weights).min(axis=0)))  # MVC's most negative column
fig, axes = plt.subplots(3, 4, figsize=(13, 10), layout="constrained")
for column, (name, coords) in enumerate(methods.items()):
    weights = dense(coords.weights)
    moved = coords.deform(straight)
    top = axes[0, column].scatter(points[:, 0], points[:, 2], c=weights[:, vertex], s=6, cmap="RdBu_r",
                                  norm=TwoSlopeNorm(0.0, -0.05, 0.3))
    axes[0, column].plot(bent[vertex, 0], bent[vertex, 2], "k*", markersize=12)
    axes[0, column].set_title(f"{name}\nweight of the marked vertex")
    low = weights.min(axis=1)
    middle = axes[1, column].scatter(points[:, 0], points[:, 2], c=low, s=6, cmap="RdBu_r", vmin=-0.05, vmax=0.05)
    axes[1, column].set_title(f"smallest weight: {low.min():.3f}")
    axes[2, column].scatter(moved[:, 0], moved[:, 2], c=points[:, 0], s=4, cmap="viridis")
    axes[2, column].set_title("the cage straightened")
for row in axes:
    for ax in row:
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
for ax in axes[:2].ravel():
    ax.plot(bent[:, 0], bent[:, 2], ".", color="0.5", markersize=3)
for ax in axes[2]:
    ax.plot(straight[:, 0], straight[:, 2], ".", color="0.5", markersize=3)
fig.colorbar(top, ax=axes[0], shrink=0.8, label="weight")
fig.colorbar(middle, ax=axes[1], shrink=0.8, label="smallest weight of the point")
fig.suptitle(f"Cage coordinates of {len(points):,} points in a concave cage of {len(bent)} vertices")
plt.show()
