"""
Handles posing a cage
=====================

No posed cage at hand: pick a few handle points on the scan and say where they go.
``sd.CagePoser`` finds the posed cage whose coordinates carry the handles to their targets while
the cage stays as rigid as possible (ARAP on its triangles, its matrix factorised once); the scan
then follows through the cage as for any pose. Here the scan's top is pulled sideways, its bottom
and a point half-way up are held.
"""
import matplotlib.pyplot as plt
import numpy as np

import spacedeform as sd
from spacedeform.datasets import scan_cage, synthetic_scan

scan = synthetic_scan(20_000)
cage = sd.Cage(*scan_cage())
points = scan.points
height = float(np.ptp(points[:, 2]))
side = int(np.argmin(np.linalg.norm(points - [points[:, 0].max(), 0.0, 0.0], axis=1)))   # half-way up, on +x
rows = [int(np.argmax(points[:, 2])), int(np.argmin(points[:, 2])), side]                 # top, bottom, side
handles = points[rows]

poser = sd.CagePoser(cage, handles, energy="arap")                    # factorised once
poses = {pull: poser.solve(handles + [[pull * height, 0.0, -0.05 * height], [0, 0, 0], [0, 0, 0]])
         for pull in (0.15, 0.3)}

fig, axes = plt.subplots(1, 3, figsize=(12, 6), sharey=True, layout="constrained")
shown = [(scan.points, cage.vertices, handles, "rest, three handles (red)")]
for pull, posed in poses.items():
    moved = sd.deform(scan, cage, posed, method="mvc", progress=False)
    error = np.linalg.norm(moved.points[rows] - (handles + [[pull * height, 0, -0.05 * height], [0, 0, 0], [0, 0, 0]]), axis=1)
    shown.append((moved.points, posed, moved.points[rows], f"top pulled by {pull:.0%} of the height\n"
                  f"(handles within {error.max():.3f} of their targets)"))
for ax, (cloud, cage_vertices, marked, title) in zip(axes, shown):
    ax.scatter(cloud[:, 0], cloud[:, 2], s=0.3, c=cloud[:, 1], cmap="copper")
    ax.plot(cage_vertices[:, 0], cage_vertices[:, 2], "k.", markersize=3)
    ax.plot(marked[:, 0], marked[:, 2], "o", color="red", markeredgecolor="k", markersize=9)
    ax.set_title(title)
    ax.set_aspect("equal")
fig.suptitle("A cage posed by three handles (sd.CagePoser, ARAP of the cage)")
plt.show()
