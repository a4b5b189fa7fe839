"""Bind geometry to a cage once, apply any number of poses.

``bind`` computes the coordinates (the costly step) and returns a :class:`Binding`, which saves
to a versioned ``.npz`` file (NumPy arrays and a JSON header; never pickled) recording the
method, its parameters, the rest cage (and its hash) and the geometry it was made for.
"""
import hashlib
import json
import os
import zipfile

import numpy as np
from scipy import sparse

from ..coordinates.base import Coordinates
from ..coordinates.outside import deformed_points, needs_rest_points
from ..coordinates.registry import method_named
from ..geometry.foreign import from_foreign
from ..geometry.kinds import PointCloud
from ..io.atomic import atomic_output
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
        """Read a binding file; refuses a mismatched ``cage`` or ``geometry`` when given."""
        name = os.fspath(path)
        try:
            with np.load(name, allow_pickle=False) as archive:
                files = set(archive.files)
                missing = {"header", "cage_vertices", "cage_triangles"} - files
                if missing or not {"weights", "weights.data"} & files:
                    raise BindingError(f"{name}: not a spacedeform binding (missing "
                                       f"{sorted(missing) or ['weights']})")
                header = json.loads(archive["header"].tobytes().decode())
                vertices, triangles = archive["cage_vertices"], archive["cage_triangles"]
                matrices = {key: _load_matrix(archive, key) for key in
                            ["weights", "face_weights"] + [f"{p}_{a}" for p in ("gradients", "face_gradients")
                                                           for a in "xyz"]}
                inside = archive["inside"] if "inside" in files else None
                weights = matrices["weights"]
        except (zipfile.BadZipFile, EOFError, OSError, ValueError, KeyError) as error:
            if isinstance(error, (BindingError, FileNotFoundError)):
                raise
            raise BindingError(f"{name}: unreadable binding file, truncated or not a binding ({error})") from None
        if header.get("format") != FORMAT:
            raise BindingError(f"{name}: not a spacedeform binding file")
        if header.get("version") != FORMAT_VERSION:
            raise BindingError(f"{name}: binding format version {header.get('version')}, this spacedeform "
                               f"reads version {FORMAT_VERSION}")
        rest = Cage(vertices, triangles)
        if rest.hash() != header["cage_sha256"]:
            raise BindingError(f"{name}: the stored cage does not match its recorded hash (corrupt file)")
        if cage is not None and as_cage(cage).hash() != rest.hash():
            raise BindingError(f"{name}: the binding was made for another rest cage "
                               f"({len(rest.vertices)} vertices, hash {rest.hash()[:12]})")
        if weights.shape != (header["point_count"], len(rest.vertices)):
            raise BindingError(f"{name}: weights have shape {weights.shape}, expected "
                               f"({header['point_count']}, {len(rest.vertices)})")
        gradients, face_gradients = ([matrices[f"{p}_{a}"] for a in "xyz"] for p in ("gradients", "face_gradients"))
        coordinates = Coordinates(weights, rest, header["method"], header["parameters"],
                                  gradients=None if gradients[0] is None else gradients,
                                  face_weights=matrices["face_weights"],
                                  face_gradients=None if face_gradients[0] is None else face_gradients,
                                  inside=inside)
        binding = cls(coordinates, None, source=header.get("source"),
                      points_sha256=header["points_sha256"])
        return binding.attach(geometry) if geometry is not None else binding


def _store_matrix(arrays, name, matrix):
    """Put a dense or SciPy sparse matrix into ``arrays`` (sparse ones as CSR parts)."""
    if sparse.issparse(matrix):
        matrix = matrix.tocsr()
        arrays.update({f"{name}.data": matrix.data, f"{name}.indices": matrix.indices,
                       f"{name}.indptr": matrix.indptr, f"{name}.shape": np.array(matrix.shape)})
    else:
        arrays[name] = matrix


def _load_matrix(archive, name):
    """A matrix stored by :func:`_store_matrix`, or None when absent."""
    if name in archive.files:
        return archive[name]
    if f"{name}.data" in archive.files:
        parts = [archive[f"{name}.{part}"] for part in ("data", "indices", "indptr", "shape")]
        return sparse.csr_matrix(tuple(parts[:3]), shape=tuple(parts[3]))
    return None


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
    coordinates = spec.coordinates(points_of(bound_part(native)), cage, dtype=dtype, device=device, progress=progress,
                                   **spec.check_options(options))
    return Binding(coordinates, geometry, source=source)
