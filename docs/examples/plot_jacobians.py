"""
Jacobians and distortion
========================

``sd.deform(..., distortion=True)`` computes the exact Jacobian J of the deformation at every
point (from the exact gradients of the mean value weights) and adds two attributes:
``jacobian_det`` (volume change, negative where space folds) and ``distortion`` (the ratio of
J's largest to smallest singular value: 1 for a similarity). ``vectors=["velocity"]``
transforms a vector attribute by J, and point normals are carried by the cofactor of J.
"""
import matplotlib.pyplot as plt
import numpy as np

import spacedeform as sd
from spacedeform.datasets import posed_cage, scan_cage, synthetic_scan

scan = synthetic_scan(30_000)
vertices, triangles = scan_cage()
cage = sd.Cage(vertices, triangles)
posed = posed_cage(vertices, bend=90.0, twist=60.0)
scan.attributes["velocity"] = np.tile([0.0, 0.0, 1.0], (len(scan), 1))   # a vertical vector field

moved = sd.deform(scan, cage, posed, method="mvc", distortion=True, vectors=["velocity"], progress=False)
det, distortion = moved.attributes["jacobian_det"], moved.attributes["distortion"]
print(f"det J in [{det.min():.3f}, {det.max():.3f}]; distortion in [{distortion.min():.3f}, {distortion.max():.3f}]")

front = moved.points[:, 1] < 0.0                    # the half facing the viewer
p, v = moved.points[front], moved.attributes["velocity"][front]
fig, axes = plt.subplots(1, 3, figsize=(13, 6), layout="constrained")
for ax, values, label, cmap in ((axes[0], det[front], "det J (volume change)", "coolwarm"),
                                (axes[1], distortion[front], "distortion (s_max / s_min)", "magma")):
    shown = ax.scatter(p[:, 0], p[:, 2], c=values, s=1, cmap=cmap)
    fig.colorbar(shown, ax=ax, shrink=0.7, label=label)
every = slice(None, None, 60)
axes[2].scatter(p[:, 0], p[:, 2], s=0.3, c="0.8")
axes[2].quiver(p[every, 0], p[every, 2], v[every, 0], v[every, 2], angles="xy", scale=25, width=0.004)
axes[2].set_title("a vertical vector field, transformed by J")
axes[0].set_title("volume change")
axes[1].set_title("distortion")
for ax in axes:
    ax.plot(posed[:, 0], posed[:, 2], "k.", markersize=3)
    ax.set_aspect("equal")
fig.suptitle("The scan bent by 90° and twisted by 60°: what its exact Jacobians say")
plt.show()
