"""
A fitted pose
=============

Given where the bound points should go, ``Binding.fit`` finds the posed cage (least squares on
the targets plus a smoothness term on the cage's Laplacian). Targets here: the scan moved by a
known pose, with noise of 1 % of its size. Without smoothness the fit follows the noise and the
cage comes out rough; ``smoothness=1e-3`` gives a smooth cage close to the true pose.
"""
import matplotlib.pyplot as plt
import numpy as np

import spacedeform as sd
from spacedeform.datasets import posed_cage, scan_cage, synthetic_scan

scan = synthetic_scan(20_000)
cage = sd.Cage(*scan_cage())
binding = sd.bind(scan, cage, method="mvc", progress=False)
truth = posed_cage(cage.vertices, bend=70.0, twist=40.0)
size = float(np.ptp(cage.vertices, axis=0).max())
targets = binding.apply(truth).points + np.random.default_rng(0).normal(0.0, 0.01 * size, (len(scan), 3))

fits = {s: binding.fit(targets, smoothness=s) for s in (0.0, 1e-3)}
fig, axes = plt.subplots(1, 3, figsize=(12, 6), sharey=True, layout="constrained")
axes[0].scatter(targets[:, 0], targets[:, 2], s=0.2, c="0.6")
axes[0].plot(truth[:, 0], truth[:, 2], "k.", markersize=4)
axes[0].set_title("noisy targets, and the true pose")
for ax, (smoothness, fitted) in zip(axes[1:], fits.items()):
    error = np.linalg.norm(fitted - truth, axis=1).max() / size
    moved = binding.apply(fitted)
    ax.scatter(moved.points[:, 0], moved.points[:, 2], s=0.2, c="0.6")
    ax.plot(fitted[:, 0], fitted[:, 2], "r.", markersize=4)
    ax.set_title(f"fit, smoothness={smoothness:g}\nlargest vertex error {error:.1%} of the size")
    print(f"smoothness {smoothness:g}: largest cage vertex error {error:.2%} of the cage size")
for ax in axes:
    ax.set_aspect("equal")
fig.suptitle("The posed cage that best matches targets (Binding.fit)")
plt.show()
