"""What the add-on needs inside Blender without spacedeform, SciPy or OpenCL: the worker process that
runs spacedeform's jobs, and the binding file's weights read with NumPy alone.

Implementation notes: ``docs/guide/implementation.md``.
"""
import atexit
import importlib.util
import json
import os
import subprocess
import sys
import zipfile

import numpy as np

#: The binding file format this reader understands (spacedeform.deformation.binding).
BINDING_FORMAT, BINDING_VERSION = "spacedeform-binding", 1
#: Methods whose deformation is one matrix product of the weights and the posed cage.
PRODUCT_METHODS = ("mvc", "harmonic", "pmvc")
ENVIRONMENT_VARIABLE = "SPACEDEFORM_PYTHON"


class WorkerError(RuntimeError):
    """The worker could not be started, or a job failed (the message is the worker's)."""


class WeightsError(ValueError):
    """A binding file that the add-on cannot apply (unreadable, another format, or face weights)."""


def worker_python(config_path=None):
    """The interpreter that runs the worker (module docstring); a WorkerError when none is known."""
    if os.environ.get(ENVIRONMENT_VARIABLE):
        return os.environ[ENVIRONMENT_VARIABLE]
    if config_path and os.path.isfile(config_path):
        try:
            with open(config_path, encoding="utf-8") as handle:
                python = json.load(handle)["python"]
        except (OSError, ValueError, KeyError, TypeError) as error:
            raise WorkerError(f"{config_path}: not the add-on's configuration ({error}); write the add-on "
                              f"again with 'spacedeform blender-addon OUT.zip'") from None
        if isinstance(python, str) and os.path.isfile(python):
            return python
    if importlib.util.find_spec("spacedeform") is not None and importlib.util.find_spec("pyopencl") is not None:
        return sys.executable
    raise WorkerError(f"no Python with spacedeform is known: set ${ENVIRONMENT_VARIABLE} to one, or make the "
                      f"add-on with that Python's 'spacedeform blender-addon OUT.zip'")


class Worker:
    """The worker process (module docstring), started on first use and kept for the session."""

    def __init__(self, python):
        self.python = python
        self.process = None

    def start(self):
        """Start the worker when it is not running (it warms up its OpenCL engine before its first job)."""
        if self.process is not None and self.process.poll() is None:
            return
        env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
        try:
            self.process = subprocess.Popen([self.python, "-m", "spacedeform.blender.worker"], stdin=subprocess.PIPE,
                                            stdout=subprocess.PIPE, env=env, text=True, bufsize=1)
        except OSError as error:
            raise WorkerError(f"cannot start the spacedeform worker with {self.python}: {error}") from None

    def run(self, job, **fields):
        """Run ``job`` with ``fields`` in the worker and return its reply (a dict); a WorkerError with the
        worker's message when the job fails."""
        self.start()
        try:
            self.process.stdin.write(json.dumps(dict(fields, job=job)) + "\n")
            self.process.stdin.flush()
            line = self.process.stdout.readline()
        except OSError:
            line = ""
        if not line:
            code = self.process.wait()
            self.process = None
            raise WorkerError(f"the spacedeform worker ({self.python}) stopped with exit status {code} (its "
                              f"messages are on standard error)")
        reply = json.loads(line)
        if not reply.get("ok"):
            raise WorkerError(reply.get("error", "the job failed"))
        return reply

    def stop(self):
        """End the worker (it exits when its input closes)."""
        if self.process is not None:
            self.process.stdin.close()
            try:
                self.process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
            self.process = None


_workers = {}


def worker(config_path=None):
    """The session's :class:`Worker` for :func:`worker_python`."""
    python = worker_python(config_path)
    if python not in _workers:
        _workers[python] = Worker(python)
    return _workers[python]


@atexit.register
def stop_workers():
    """End every worker this process started."""
    for running in _workers.values():
        running.stop()
    _workers.clear()


def read_weights(path):
    """The weights of a binding file, read with NumPy alone (``allow_pickle=False``).

    Parameters
    ----------
    path : str
        A binding ``.npz`` written by :meth:`spacedeform.Binding.save`.

    Returns
    -------
    (n, V) ndarray of float32
        The weights, dense (sparse ones, as harmonic coordinates store them, are expanded) and in
        float32 (Blender's positions are float32; half the memory read per frame of float64).
    """
    try:
        with np.load(path, allow_pickle=False) as archive:
            arrays = {key: archive[key] for key in archive.files}
    except (OSError, ValueError, zipfile.BadZipFile) as error:
        raise WeightsError(f"{path}: unreadable binding file ({error})") from None
    try:
        header = json.loads(arrays["header"].tobytes().decode())
    except (KeyError, UnicodeDecodeError, ValueError):
        raise WeightsError(f"{path}: not a spacedeform binding file (no JSON header)") from None
    if not isinstance(header, dict) or (header.get("format"), header.get("version")) != (BINDING_FORMAT,
                                                                                           BINDING_VERSION):
        raise WeightsError(f"{path}: not a version {BINDING_VERSION} spacedeform binding file")
    parameters = header.get("parameters") or {}
    if (header.get("method") not in PRODUCT_METHODS or parameters.get("form", "position") != "position"
            or parameters.get("outside") == "fixed"):
        raise WeightsError(f"{path}: a {header.get('method')} binding with {parameters}: the add-on applies "
                           f"bindings of {', '.join(PRODUCT_METHODS)} in the position form only")
    n, columns = header.get("point_count"), len(arrays.get("cage_vertices", ()))
    if "weights" in arrays:
        weights = arrays["weights"]
        if weights.dtype.kind != "f" or weights.shape != (n, columns):
            raise WeightsError(f"{path}: weights are {weights.dtype} {weights.shape}, not float ({n}, {columns})")
        return weights.astype(np.float32, copy=False)
    parts = [arrays.get(f"weights.{part}") for part in ("data", "indices", "indptr", "shape")]
    if any(part is None for part in parts) or tuple(parts[3].tolist()) != (n, columns):
        raise WeightsError(f"{path}: the weights are missing or not of shape ({n}, {columns})")
    data, indices, indptr = parts[:3]
    if (len(indptr) != n + 1 or indptr[0] != 0 or np.any(np.diff(indptr) < 0) or indptr[-1] != len(data)
            or len(indices) != len(data) or (len(indices) and not 0 <= indices.min() <= indices.max() < columns)):
        raise WeightsError(f"{path}: the sparse weights are damaged")
    dense = np.zeros((n, columns), dtype=np.float32)        # each frame is then one dense product
    np.add.at(dense, (np.repeat(np.arange(n), np.diff(indptr)), indices), data)
    return dense


def deformed_positions(weights, posed, out=None):
    """``weights @ posed``: the bound points moved by the posed cage.

    Parameters
    ----------
    weights : (n, V) ndarray of float32
        From :func:`read_weights`.
    posed : (V, 3) ndarray
        The posed cage's vertices, in the space the binding was made in (or a linear map of it).
    out : (n, 3) ndarray of float32, optional
        Storage for the result, reused frame after frame (fresh pages cost more than the product).

    Returns
    -------
    (n, 3) ndarray of float32
    """
    return np.matmul(weights, posed.astype(weights.dtype), out=out)
