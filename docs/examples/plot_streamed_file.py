"""
A file streamed chunk by chunk
==============================

``sd.deform_file`` deforms a point-cloud file chunk by chunk, so that memory is bounded by the chunk
and not by the file (the command line does it by itself for files larger than an eighth of the memory
budget, or with ``--stream``; with a Dask client the chunks go to a cluster). Here a synthetic scan
is written as a LAS file with its colours and an intensity, streamed through its bent cage in chunks
of 5,000 points, and compared with the in-memory ``read``, ``deform`` and ``write`` of the same file:
the two outputs are the same bytes, every LAS dimension kept.
"""
import hashlib
import tempfile
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

import spacedeform as sd
from spacedeform.datasets import posed_cage, scan_cage, synthetic_scan

scan = synthetic_scan(30_000)
scan.attributes["intensity"] = (1000 * (scan.points[:, 2] - scan.points[:, 2].min())).astype(np.uint16)
cage = sd.Cage(*scan_cage())
posed = posed_cage(cage.vertices, bend=90)

with tempfile.TemporaryDirectory() as folder:
    folder = Path(folder)
    sd.write(folder / "scan.las", scan)
    report = sd.deform_file(folder / "scan.las", folder / "streamed.las", cage, posed, chunk_points=5_000,
                            progress=False)
    sd.write(folder / "in_memory.las", sd.deform(sd.read(folder / "scan.las"), cage, posed, progress=False))
    digests = {name: hashlib.sha256((folder / name).read_bytes()).hexdigest()
               for name in ("streamed.las", "in_memory.las")}
    assert digests["streamed.las"] == digests["in_memory.las"], "the streamed file differs"
    bent = sd.read(folder / "streamed.las")
print(f"{report['points']} points streamed; both files {digests['streamed.las'][:16]}...; dimensions kept: {sorted(bent.attributes)}")

fig, axes = plt.subplots(1, 2, figsize=(12, 5), sharey=True, layout="constrained")
for ax, cloud, title in ((axes[0], scan, "scan.las"), (axes[1], bent, "streamed.las, 6 chunks")):
    front = cloud.points[:, 1] < 0.0
    ax.scatter(cloud.points[front, 0], cloud.points[front, 2], c=cloud.attributes["intensity"][front], s=0.5,
               cmap="viridis")
    ax.set_title(title)
    ax.set_aspect("equal")
fig.suptitle("Streamed and in-memory outputs: the same bytes (coloured by the LAS intensity)")
plt.show()
