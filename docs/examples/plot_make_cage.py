"""
An automatic cage
=================

``sd.make_cage`` wraps any geometry in a valid cage of about the asked number of vertices
(MeshLab's alpha wrap through pymeshlab, around guards that keep every point at least the margin
inside): closed, manifold, outward, without self-intersections, and checked to enclose every
point. Its notes say what it did. Here: the synthetic scan with 60 and 150 vertices, the second one
then bent as the hand-made cage would be.
"""
import matplotlib.pyplot as plt
import numpy as np

import spacedeform as sd
from spacedeform.datasets import posed_cage, synthetic_scan

scan = synthetic_scan(20_000)
cages = {count: sd.make_cage(scan, vertices=count) for count in (60, 150)}
print("\n".join(cages[150].notes))
posed = posed_cage(cages[150].vertices, bend=60.0, twist=30.0)
moved = sd.deform(scan, cages[150], posed, method="mvc", progress=False)

fig, axes = plt.subplots(1, 3, figsize=(12, 6), sharey=True, layout="constrained")
front = scan.points[:, 1] < 0.0
for ax, (count, cage) in zip(axes, cages.items()):
    ax.scatter(scan.points[front, 0], scan.points[front, 2], s=0.3, c="0.6")
    edges = np.concatenate([cage.triangles[:, [0, 1]], cage.triangles[:, [1, 2]], cage.triangles[:, [2, 0]]])
    for a, b in edges[cage.vertices[edges].mean(axis=1)[:, 1] < 0.0]:   # the front half of the wireframe
        ax.plot(cage.vertices[[a, b], 0], cage.vertices[[a, b], 2], "b-", linewidth=0.4)
    ax.set_title(f"asked {count} vertices: {len(cage.vertices)}")
axes[2].scatter(moved.points[front, 0], moved.points[front, 2], s=0.3, c="0.6")
axes[2].plot(posed[:, 0], posed[:, 2], "b.", markersize=3)
axes[2].set_title("the 150-vertex cage, bent")
for ax in axes:
    ax.set_aspect("equal")
fig.suptitle("Automatic cages (sd.make_cage: alpha wrap with a margin)")
plt.show()
