"""
An animation: poses read from files, applied frame by frame
===========================================================

An animated cage is a sequence of pose files (``cage_####.obj``, ``cage_%04d.ply``, a glob) or a USD
file whose mesh has time samples. ``sd.read_poses`` yields ``(time, vertices)`` for each frame, and
``Binding.apply_sequence`` deforms the bound geometry frame by frame, one matrix product each, into
the same arrays (write or copy a frame before asking for the next). The command line does the same
with ``spacedeform animate --cage REST --poses 'cage_####.obj' scan.ply 'out_####.ply'`` (or a
``.usd`` output, one prim with time samples). Here the cage of a synthetic scan bends over six frames.
"""
import tempfile
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

import spacedeform as sd
from spacedeform.datasets import posed_cage, scan_cage, synthetic_scan

scan = synthetic_scan(15_000)
cage = sd.Cage(*scan_cage())
with tempfile.TemporaryDirectory() as folder:
    folder = Path(folder)
    for frame, angle in enumerate(np.linspace(0.0, 100.0, 6), start=1):
        sd.write(folder / f"cage_{frame:04d}.obj", sd.TriangleMesh(posed_cage(cage.vertices, bend=angle, twist=angle / 3),
                                                                   cage.triangles))
    poses = list(sd.read_poses(folder / "cage_####.obj"))

binding = sd.bind(scan, cage, method="mvc", progress=False)
frames = [(time, moved.points.copy()) for (time, _), moved in zip(poses, binding.apply_sequence(poses))]
for (time, points), (_, vertices) in zip(frames, poses):   # each frame is what apply gives for its pose
    assert np.array_equal(points, binding.apply(vertices).points)
print(f"{len(frames)} frames: {[time for time, _ in frames]}")

fig, axes = plt.subplots(1, len(frames), figsize=(15, 4.5), sharey=True, layout="constrained")
colours = np.column_stack([scan.attributes[c] for c in ("red", "green", "blue")]) / 255.0
for ax, (time, points), (_, vertices) in zip(axes, frames, poses):
    front = points[:, 1] < 0.0
    ax.scatter(points[front, 0], points[front, 2], c=colours[front], s=0.5)
    ax.plot(vertices[:, 0], vertices[:, 2], "k.", markersize=2)
    ax.set_title(f"frame {time:g}")
    ax.set_aspect("equal")
fig.suptitle("Poses read from cage_####.obj, applied by Binding.apply_sequence")
plt.show()
