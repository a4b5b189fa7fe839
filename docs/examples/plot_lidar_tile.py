"""
A LiDAR tile bent by its cage, attributes kept
==============================================

A generated airborne-LiDAR-like tile (terrain with a few buildings and trees; ``intensity``,
``classification``, ``return_number`` and ``gps_time`` per point) inside a box cage with rings
along its length. The cage is curved like a road bend and lifted in its middle; the tile is
deformed through it, written to a LAS file and read back: every attribute comes back unchanged,
only the coordinates moved.
"""
import tempfile
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

import spacedeform as sd
from spacedeform.datasets import scan_cage

rng = np.random.default_rng(0)
n = 40_000
xy = rng.uniform([0.0, 0.0], [200.0, 50.0], size=(n, 2))           # metres
ground = 2.0 * np.sin(xy[:, 0] / 30.0) + 0.5 * np.cos(xy[:, 1] / 9.0)
classification = np.full(n, 2, np.uint8)                             # 2: ground
height = np.zeros(n)
for cx, cy, size in ((40, 15, 12), (95, 32, 16), (150, 18, 10)):     # three buildings (6)
    roof = (np.abs(xy[:, 0] - cx) < size / 2) & (np.abs(xy[:, 1] - cy) < size / 2)
    height[roof], classification[roof] = 8.0 + size / 4, 6
trees = (classification == 2) & (rng.random(n) < 0.08)               # tall vegetation (5)
height[trees], classification[trees] = rng.uniform(3, 12, trees.sum()), 5
points = np.column_stack([xy + 500_000.0 * np.array([1, 10]), 300.0 + ground + height])  # georeferenced
tile = sd.PointCloud(points, attributes={
    "intensity": rng.integers(200, 4000, n).astype(np.uint16),
    "classification": classification,
    "return_number": np.where(trees, rng.integers(1, 3, n), 1).astype(np.uint8),
    "gps_time": np.sort(rng.uniform(1e5, 1e5 + 60.0, n)),
})

# a box cage with 9 rings along x: scan_cage's square prism (sides=4), axes turned (z, x, y) -> (x, y, z)
box, triangles = scan_cage(rings=9, sides=4)
box = box[:, [2, 0, 1]]
lo, hi = points.min(axis=0) - [2.0, 2.0, 2.0], points.max(axis=0) + [2.0, 2.0, 2.0]
rest = lo + (box - box.min(axis=0)) / np.ptp(box, axis=0) * (hi - lo)
cage = sd.Cage(rest, triangles)

t = (rest[:, 0] - lo[0]) / (hi[0] - lo[0])                           # 0 .. 1 along the tile
posed = rest + np.column_stack([np.zeros_like(t), 60.0 * (t - 0.5) ** 2, 15.0 * np.sin(np.pi * t)])

bent = sd.deform(tile, cage, posed, method="mvc", progress=False)
with tempfile.TemporaryDirectory() as folder:
    sd.write(Path(folder) / "tile_bent.las", bent)
    back = sd.read(Path(folder) / "tile_bent.las")
for name, values in tile.attributes.items():
    assert np.array_equal(back.attributes[name], values), name      # attributes kept, bit for bit
print(f"{len(back):,} points written and read back; attributes kept: {', '.join(tile.attributes)}; "
      f"largest coordinate change from the LAS quantisation: "
      f"{1000 * np.abs(back.points - bent.points).max():.2f} mm")

fig, axes = plt.subplots(2, 2, figsize=(12, 6.5), layout="constrained")
for column, (cloud, cage_vertices, title) in enumerate(((tile, rest, "rest"), (back, posed, "bent, read back from LAS"))):
    shown = cloud.points - [500_000.0, 5_000_000.0, 0.0]
    edges = cage_vertices - [500_000.0, 5_000_000.0, 0.0]
    top = axes[0, column]
    top.scatter(shown[:, 0], shown[:, 1], c=cloud.attributes["classification"], s=0.5, cmap="Set2", vmin=1, vmax=8)
    top.plot(edges[:, 0], edges[:, 1], "k.", markersize=4)
    top.set_title(f"{title}: from above, by classification")
    top.set_aspect("equal")
    side = axes[1, column]
    side.scatter(shown[:, 0], shown[:, 2], c=cloud.attributes["intensity"], s=0.5, cmap="gray")
    side.plot(edges[:, 0], edges[:, 2], "k.", markersize=4)
    side.set_title(f"{title}: from the side, by intensity")
fig.suptitle("A LiDAR tile deformed through its cage (mean value coordinates)")
plt.show()
