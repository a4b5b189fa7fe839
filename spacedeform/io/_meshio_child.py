"""Run by :func:`spacedeform.io.tets.read` as a child process: read a tetrahedral mesh file with meshio
under an address-space limit and write its points, tetrahedra and per-vertex data to an ``.npz`` file.

Implementation notes: ``docs/guide/implementation.md``.
"""
import sys

del sys.path[0]                 # this folder: its modules must not shadow meshio's imports
import resource  # noqa: E402

import meshio  # noqa: E402
import numpy as np  # noqa: E402


def _address_space():
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith("VmSize:"):
                return int(line.split()[1]) * 1024
    return 0


def main(source, file_format, output, allowance):
    limit = _address_space() + allowance
    resource.setrlimit(resource.RLIMIT_AS, (limit, resource.getrlimit(resource.RLIMIT_AS)[1]))
    mesh = meshio.read(source, file_format=file_format)
    tets = [np.asarray(block.data) for block in mesh.cells if block.type == "tetra"]
    arrays = {"points": np.asarray(mesh.points, dtype=np.float64),
              "tets": np.concatenate(tets).astype(np.int64) if tets else np.zeros((0, 4), np.int64),
              "cell_types": np.array(sorted({block.type for block in mesh.cells}), dtype=str)}
    for key, value in mesh.point_data.items():   # not meshio's own reference numbers ("medit:ref", ...)
        value = np.asarray(value)
        if ":" not in key and value.dtype.kind in "biuf" and len(value) == len(mesh.points):
            arrays[f"point_data/{key}"] = value
    np.savez(output, **arrays)


if __name__ == "__main__":
    try:
        main(sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4]))
    except MemoryError:
        sys.exit(3)
    except Exception as error:     # meshio raises many kinds for truncated or foreign files
        print(f"{type(error).__name__}: {' '.join(str(error).split())}"[:400], file=sys.stderr)
        sys.exit(2)
