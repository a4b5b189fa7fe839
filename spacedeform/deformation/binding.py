"""Bind geometry to a cage once, apply any number of poses.

Implementation notes: ``docs/guide/implementation.md``.
"""
import hashlib
import json
import os
import zipfile

import numpy as np
from scipy import sparse

from ..coordinates.base import Coordinates, product, vertex_major
from ..coordinates.footprint import check_dense_weights
from ..coordinates.outside import deformed_points, needs_rest_points
from ..backend.memory import ResourceError, check_memory
from ..coordinates.registry import method_named
from ..geometry.foreign import from_foreign
from ..geometry.kinds import PointCloud, TriangleMesh
from ..io.atomic import atomic_output
from ..io.errors import irregular_file
from ..mesh.cage import Cage, as_cage, posed_positions
from ..version import __version__
from .fitting import fitted_pose
from .jacobians import DerivedAttributes

FORMAT = "spacedeform-binding"
FORMAT_VERSION = 1


class BindingError(ValueError):
    """A binding file that is unreadable, or that does not match the cage or geometry given."""


def points_of(geometry):
    points = getattr(geometry, "points", geometry)
    return np.asarray(points, dtype=np.float64)


def bound_part(geometry):
    """The part of ``geometry`` that a binding's coordinates are for: a point cloud without its
    missing points (they pass through every deformation unchanged), else the geometry itself."""
    if isinstance(geometry, PointCloud) and geometry.missing.any():
        return geometry.present_part()
    return geometry


def points_hash(points):
    """Hex SHA-256 of the points as float64 little-endian: identifies the bound geometry."""
    return hashlib.sha256(np.ascontiguousarray(points, dtype="<f8").tobytes()).hexdigest()


class Binding:
    """Coordinates of one geometry with respect to a rest cage, ready to apply to any pose.

    Attributes
    ----------
    coordinates : Coordinates
    geometry : PointCloud, TriangleMesh, PolygonSoup, (n, 3) ndarray or None
        What the binding deforms; ``None`` after :meth:`load` without geometry.
    source : str or None
        The geometry file the binding was made from, when known (used by ``spacedeform apply``).
    """

    def __init__(self, coordinates, geometry=None, *, source=None, points_sha256=None):
        self.coordinates = coordinates
        geometry, self._back = from_foreign(geometry)
        self.geometry = geometry
        self.source = source
        self.points_sha256 = points_sha256 or points_hash(points_of(bound_part(geometry)))

    @property
    def cage(self):
        return self.coordinates.cage

    @property
    def method(self):
        return self.coordinates.method

    def __len__(self):
        return len(self.coordinates)

    def __repr__(self):
        return f"Binding(method={self.method!r}, points={len(self)}, cage={self.cage!r})"

    def attach(self, geometry):
        """Attach the geometry this binding was made for, refusing any other."""
        geometry, back = from_foreign(geometry)
        points = points_of(bound_part(geometry))
        if points.ndim != 2 or len(points) != len(self):
            raise BindingError(f"the binding is for {len(self)} points, the geometry has "
                               f"{len(points) if points.ndim == 2 else points.shape}")
        if points_hash(points) != self.points_sha256:
            raise BindingError("the geometry's points differ from those the binding was made for "
                               "(same count, other coordinates)")
        self.geometry, self._back = geometry, back
        return self

    def apply(self, posed_cage, *, vectors=(), distortion=False):
        """The geometry deformed by ``posed_cage`` (a Cage, a (V, 3) array or a cage file).

        With gradients in the binding, point-cloud normals are carried exactly (cofactor of the
        Jacobian); without, they are re-estimated from the deformed neighbourhoods. ``vectors``
        (names of (n, 3) attributes, e.g. a velocity) are transformed by the Jacobian and
        ``distortion=True`` adds ``jacobian_det`` and ``distortion`` attributes; both need a
        binding made with ``gradients=True``.
        """
        if self.geometry is None:
            raise BindingError("this binding has no geometry attached: pass geometry= to Binding.load "
                               "or call attach(geometry)")
        posed = posed_positions(self.cage, posed_cage)
        part = bound_part(self.geometry)
        derived = DerivedAttributes(part, vectors, distortion)
        exact = self.coordinates.gradients is not None or derived.needs_jacobian
        if derived.needed and exact:
            derived.add(slice(None), self.coordinates.jacobians(posed))
        moved = derived.moved(part, deformed_points(self.coordinates, posed, points_of(part)), exact_normals=exact)
        moved = moved if part is self.geometry else self.geometry.with_present_part(moved)
        return moved if self._back is None else self._back(moved)

    def apply_sequence(self, poses, *, vectors=(), distortion=False):
        """The geometry deformed by each pose of ``poses`` in turn: a generator, one matrix product per
        frame (and one per gradient where normals, ``vectors`` or ``distortion`` use the Jacobian),
        written into the storage of the first frame's result.

        Parameters
        ----------
        poses : iterable
            Posed cages (Cage, (V, 3) array_like, cage file) or ``(time, vertices)`` pairs as
            :func:`spacedeform.read_poses` yields them.
        vectors, distortion
            As for :meth:`apply`.

        Yields
        ------
        The geometry of each frame, equal to what :meth:`apply` gives for the pose. It is the same
        object every frame, its arrays overwritten by the next frame: write or copy it before asking
        for the next. (Bindings whose apply needs more than products, e.g. Green's face terms, kept rest
        points, or normals re-estimated from neighbourhoods, give a new object per frame.)
        """
        frames = _Frames(self, vectors, distortion)
        for pose in poses:
            timed = isinstance(pose, tuple) and len(pose) == 2 and np.ndim(pose[0]) == 0
            yield frames.deform(pose[1] if timed else pose)

    def fit(self, targets, *, indices=None, smoothness=1e-3, rigid=False):
        """Posed cage vertices ``(V, 3)`` whose deformation best matches ``targets`` ``(m, 3)``: where
        the bound points (all, or those at ``indices``) should go (least squares on the weights plus
        ``smoothness`` times the cage Laplacian of the displacement; ``rigid=True``: one rigid motion;
        :mod:`spacedeform.deformation.fitting`). The geometry must be attached when the deformation
        keeps rest points (displacement form, fixed outside points)."""
        points = None
        if needs_rest_points(self.coordinates):
            if self.geometry is None:
                raise BindingError("this binding keeps its rest points (displacement form or fixed outside "
                                   "points): attach its geometry before fitting")
            points = points_of(bound_part(self.geometry))
        return fitted_pose(self.coordinates, points, targets, indices=indices, smoothness=smoothness, rigid=rigid)

    def save(self, path):
        """Write the binding atomically to ``path`` (``.npz``: arrays and a JSON header)."""
        header = {
            "format": FORMAT, "version": FORMAT_VERSION, "spacedeform": __version__,
            "method": self.method, "parameters": self.coordinates.parameters,
            "cage_sha256": self.cage.hash(), "point_count": len(self),
            "points_sha256": self.points_sha256,
            "source": os.path.abspath(self.source) if self.source else None,
        }
        arrays = {
            "header": np.frombuffer(json.dumps(header).encode(), dtype=np.uint8),
            "cage_vertices": self.cage.vertices, "cage_triangles": self.cage.triangles,
        }
        c = self.coordinates
        matrices = {"weights": c.weights, "face_weights": c.face_weights}
        for prefix, gradients in (("gradients", c.gradients), ("face_gradients", c.face_gradients)):
            for axis, matrix in zip("xyz", gradients or ()):
                matrices[f"{prefix}_{axis}"] = matrix
        for name, matrix in matrices.items():
            if matrix is not None:
                _store_matrix(arrays, name, matrix)
        if c.inside is not None:
            arrays["inside"] = np.asarray(c.inside, dtype=bool)
        with atomic_output(path) as handle:
            np.savez(handle, **arrays)

    @classmethod
    def load(cls, path, *, geometry=None, cage=None):
        """Read a binding file; refuses a mismatched ``cage`` or ``geometry`` when given, and a damaged
        file (a BindingError naming what is wrong)."""
        name = os.fspath(path)
        kind = irregular_file(name)
        if kind:
            raise BindingError(f"{name}: is {kind}, not a binding file")
        arrays = _read_arrays(name)
        missing = {"header", "cage_vertices", "cage_triangles"} - set(arrays)
        if missing or not {"weights", "weights.data"} & set(arrays):
            raise BindingError(f"{name}: not a spacedeform binding (missing {sorted(missing) or ['weights']})")
        header = _read_header(name, arrays["header"])
        try:
            rest = Cage(arrays["cage_vertices"], arrays["cage_triangles"])
        except (ValueError, TypeError) as error:
            raise BindingError(f"{name}: the stored cage is not valid ({error})") from None
        if rest.hash() != header["cage_sha256"]:
            raise BindingError(f"{name}: the stored cage does not match its recorded hash (corrupt file)")
        if cage is not None and as_cage(cage).hash() != rest.hash():
            raise BindingError(f"{name}: the binding was made for another rest cage "
                               f"({len(rest.vertices)} vertices, hash {rest.hash()[:12]})")
        n = header["point_count"]
        matrices = {}
        for prefix, columns in (("weights", len(rest.vertices)), ("face_weights", len(rest.triangles)),
                                ("gradients", len(rest.vertices)), ("face_gradients", len(rest.triangles))):
            for key in ([prefix] if prefix.endswith("weights") else [f"{prefix}_{a}" for a in "xyz"]):
                matrices[key] = _load_matrix(name, arrays, key, (n, columns))
        if matrices["weights"] is None:
            raise BindingError(f"{name}: the weights are missing")
        inside = arrays.get("inside")
        if inside is not None and (inside.dtype != bool or inside.shape != (n,)):
            raise BindingError(f"{name}: 'inside' must be ({n},) booleans, it is {inside.dtype} {inside.shape}")
        gradients, face_gradients = ([matrices[f"{p}_{a}"] for a in "xyz"] for p in ("gradients", "face_gradients"))
        for what, parts in (("gradients", gradients), ("face_gradients", face_gradients)):
            if any(part is None for part in parts) and any(part is not None for part in parts):
                raise BindingError(f"{name}: {what} are missing some of their x, y, z matrices")
        try:
            coordinates = Coordinates(matrices["weights"], rest, header["method"], header["parameters"],
                                      gradients=None if gradients[0] is None else gradients,
                                      face_weights=matrices["face_weights"],
                                      face_gradients=None if face_gradients[0] is None else face_gradients,
                                      inside=inside)
        except ValueError as error:
            raise BindingError(f"{name}: {error}") from None
        binding = cls(coordinates, None, source=header.get("source"), points_sha256=header["points_sha256"])
        return binding.attach(geometry) if geometry is not None else binding


class _Frames:
    """The frames of :meth:`Binding.apply_sequence`: the first by :meth:`Binding.apply`, the others as
    products into that result's arrays (where the binding's apply is products only)."""

    def __init__(self, binding, vectors, distortion):
        self.binding, self.vectors, self.distortion = binding, vectors, distortion
        c = binding.coordinates
        matrices = [c.weights] + list(c.gradients or ())
        self.products = (all(isinstance(m, np.ndarray) for m in matrices) and c.face_weights is None
                         and c.fixed_points is None and not needs_rest_points(c) and binding._back is None)
        self.result = None

    def deform(self, pose):
        if self.result is None or not self.products:
            self.result = self.binding.apply(pose, vectors=self.vectors, distortion=self.distortion)
            if self.products:
                self._prepare()
            return self.result
        binding = self.binding
        c, centre = binding.coordinates, binding.cage.centre
        offsets = posed_positions(binding.cage, pose) - centre
        moved = product(c.weights, offsets, self.buffer) + centre
        target = getattr(self.result, "points", self.result)
        target[self.keep] = moved
        if self.derived.needed:
            for axis, gradient in enumerate(c.gradients):
                self.jacobians[:, :, axis] = product(gradient, offsets, self.buffer)
            self.derived.add(slice(None), self.jacobians)
            if self.derived.new_normals is not None:
                self.result.normals[self.keep] = self.derived.new_normals
            attributes = getattr(self.result, "attributes", None)
            attributes = getattr(self.result, "vertex_attributes", attributes)
            for name, values in list(self.derived.vectors.items()) + list(self.derived.distortion.items()):
                attributes[name][self.keep] = values
        return self.result

    def _prepare(self):
        """Buffers for the frames after the first; falls back to :meth:`Binding.apply` per frame where the
        result is not products alone (mesh normals recomputed from faces, cloud normals re-estimated)."""
        binding = self.binding
        part = bound_part(binding.geometry)
        self.derived = DerivedAttributes(part, self.vectors, self.distortion)
        c = binding.coordinates
        if (isinstance(part, TriangleMesh) and part.normals is not None) or (
                self.derived.needed and c.gradients is None):
            self.products = False
            return
        missing = getattr(binding.geometry, "missing", None)
        self.keep = slice(None) if missing is None or not missing.any() else ~missing
        self.buffer = np.empty((3, len(binding)) if vertex_major(c.weights) else (len(binding), 3),
                               dtype=c.weights.dtype)
        # entry-major (each J_ia a contiguous row), the layout transformed_normals reads fastest
        self.jacobians = np.empty((3, 3, len(binding))).transpose(2, 0, 1) if self.derived.needed else None


#: Header keys of a binding file and their types.
_HEADER_TYPES = {"format": str, "version": int, "method": str, "parameters": dict, "cage_sha256": str,
                 "point_count": int, "points_sha256": str}


def _read_arrays(name):
    """Every array of a binding file (an .npz: a zip of .npy members) by name. Each member's .npy header
    is checked against the member's size before NumPy reads it, so that no member allocates more than it
    holds, and their total against the memory budget; a damaged archive is a BindingError."""
    try:
        with zipfile.ZipFile(name) as archive:
            total = 0
            for info in archive.infolist():
                with archive.open(info) as member:
                    version = np.lib.format.read_magic(member)
                    if version not in ((1, 0), (2, 0)):
                        raise ValueError(f"member {info.filename!r} has .npy format version {version}")
                    read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                                   else np.lib.format.read_array_header_2_0)
                    shape, _, dtype = read_header(member)
                    data = int(np.prod(shape, dtype=object)) * dtype.itemsize
                    if dtype.hasobject or member.tell() + data != info.file_size:
                        raise ValueError(f"member {info.filename!r}: a {dtype} array of shape {shape} in "
                                         f"{info.file_size} bytes")
                total += info.file_size
        check_memory(total, f"reading the binding {name}", "free memory or raise the memory limit")
        with np.load(name, allow_pickle=False) as archive:
            return {key: archive[key] for key in archive.files}
    except (BindingError, ResourceError):
        raise
    except Exception as error:     # noqa: B902 - zipfile, zlib and NumPy's header parser raise many kinds
        raise BindingError(f"{name}: unreadable binding file, truncated or not a binding ({type(error).__name__}: "
                           f"{error})") from None


def _read_header(name, raw):
    """The JSON header of a binding file, its keys and their types checked."""
    try:
        header = json.loads(raw.tobytes().decode())
    except (UnicodeDecodeError, ValueError) as error:
        raise BindingError(f"{name}: the binding header is not JSON ({error})") from None
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        raise BindingError(f"{name}: not a spacedeform binding file")
    if header.get("version") != FORMAT_VERSION:
        raise BindingError(f"{name}: binding format version {header.get('version')}, this spacedeform "
                           f"reads version {FORMAT_VERSION}")
    for key, kind in _HEADER_TYPES.items():
        value = header.get(key)
        if not isinstance(value, kind) or isinstance(value, bool):
            raise BindingError(f"{name}: the binding header's {key!r} is {value!r}, not a {kind.__name__}")
    try:
        method_named(header["method"])
    except ValueError as error:
        raise BindingError(f"{name}: {error}") from None
    return header


def _store_matrix(arrays, name, matrix):
    """Put a dense or SciPy sparse matrix into ``arrays`` (sparse ones as CSR parts)."""
    if sparse.issparse(matrix):
        matrix = matrix.tocsr()
        arrays.update({f"{name}.data": matrix.data, f"{name}.indices": matrix.indices,
                       f"{name}.indptr": matrix.indptr, f"{name}.shape": np.array(matrix.shape)})
    else:
        arrays[name] = matrix


def _load_matrix(name, arrays, key, shape):
    """The matrix ``key`` stored by :func:`_store_matrix`, or None when absent; a BindingError when it is
    not a finite float matrix of ``shape`` (a valid CSR matrix, if sparse)."""
    if key in arrays:
        matrix = values = arrays[key]
    elif f"{key}.data" in arrays:
        parts = [arrays.get(f"{key}.{part}") for part in ("data", "indices", "indptr", "shape")]
        if any(part is None for part in parts) or tuple(parts[3].tolist()) != shape:
            raise BindingError(f"{name}: sparse {key!r} is incomplete or not of shape {shape}")
        try:
            matrix = sparse.csr_matrix(tuple(parts[:3]), shape=shape)
            matrix.check_format(full_check=True)
        except (ValueError, TypeError, IndexError) as error:
            raise BindingError(f"{name}: sparse {key!r} is damaged ({error})") from None
        values = matrix.data
    else:
        return None
    if values.dtype.kind != "f" or matrix.shape != shape:
        raise BindingError(f"{name}: {key!r} is {values.dtype} of shape {matrix.shape}, not float of shape {shape}")
    if not np.isfinite(values).all():
        raise BindingError(f"{name}: {key!r} has {int((~np.isfinite(values)).sum())} non-finite values")
    return matrix


def bind(geometry, cage, method="mvc", *, dtype="float32", device=None, progress=True, source=None,
         **options):
    """Coordinates of ``geometry``'s points with respect to ``cage``, as a :class:`Binding`.

    Parameters
    ----------
    geometry : PointCloud, TriangleMesh, PolygonSoup, (n, 3) array_like, or an Open3D or pymeshlab object
        (:mod:`spacedeform.geometry.foreign`: :meth:`Binding.apply` gives the same type back).
        A point cloud's missing points (``PointCloud.missing``) are not bound: the binding counts
        the others, and :meth:`Binding.apply` passes the missing ones through unchanged.
    cage : Cage or path
    method : str
        A key of :data:`spacedeform.coordinates.METHODS`: ``"mvc"`` (mean value coordinates), ...
    dtype, device, progress
        As for :func:`spacedeform.mean_value_coordinates`.
    source : str, optional
        The file the geometry came from, recorded in the binding.
    **options
        The method's own options (e.g. ``gradients=True``, ``resolution=``), passed through.
    """
    spec = method_named(method)
    cage = as_cage(cage)
    native, _ = from_foreign(geometry)
    points = points_of(bound_part(native))
    check_dense_weights(len(points), cage, spec, dtype=dtype, device=device, gradients=options.get("gradients", False),
                        operation="bind")
    coordinates = spec.coordinates(points, cage, dtype=dtype, device=device, progress=progress,
                                   **spec.check_options(options))
    return Binding(coordinates, geometry, source=source)
