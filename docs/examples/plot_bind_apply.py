"""
Bind once, apply many poses
===========================

Binding computes the coordinates of every point once (the costly step); each pose after that is a
matrix product. Here a synthetic scan is bound to its cage with mean value coordinates and posed
along an animation of five frames, bent from 0° to 120°; the binding is saved to a file and read
back (the file records the method, the rest cage's hash and the point count, and refuses a
different cage or geometry). ``gradients=True`` stores the weights' gradients too, so that each
pose carries the scan's normals exactly through the Jacobian; without them ``apply`` re-estimates
the normals from the deformed neighbourhood, which costs more than the product itself.
"""
import tempfile
import time
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

import spacedeform as sd
from spacedeform.datasets import posed_cage, scan_cage, synthetic_scan

scan = synthetic_scan(20_000)
cage = sd.Cage(*scan_cage())

start = time.perf_counter()
binding = sd.bind(scan, cage, method="mvc", gradients=True, progress=False)
bind_seconds = time.perf_counter() - start
with tempfile.TemporaryDirectory() as folder:
    binding.save(Path(folder) / "scan.binding.npz")
    binding = sd.Binding.load(Path(folder) / "scan.binding.npz", geometry=scan)

angles = np.linspace(0.0, 120.0, 5)
frames, apply_seconds = [], []
for angle in angles:
    posed = posed_cage(cage.vertices, bend=angle, twist=angle / 2)
    start = time.perf_counter()
    frames.append((binding.apply(posed), posed))
    apply_seconds.append(time.perf_counter() - start)
print(f"bind: {bind_seconds:.2f} s; apply: {np.mean(apply_seconds) * 1000:.0f} ms a pose ({binding!r})")

fig, axes = plt.subplots(1, len(frames), figsize=(14, 5), sharey=True, layout="constrained")
colours = np.column_stack([scan.attributes[c] for c in ("red", "green", "blue")]) / 255.0
for ax, angle, (moved, posed) in zip(axes, angles, frames):
    front = moved.points[:, 1] < 0.0
    ax.scatter(moved.points[front, 0], moved.points[front, 2], c=colours[front], s=0.5)
    ax.plot(posed[:, 0], posed[:, 2], "k.", markersize=2)
    ax.set_title(f"bend {angle:.0f}°")
    ax.set_aspect("equal")
fig.suptitle(f"One binding ({bind_seconds:.2f} s), five poses ({np.mean(apply_seconds) * 1000:.0f} ms each)")
plt.show()
