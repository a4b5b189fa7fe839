"""Closed triangle cages: the validated class, its orientation, hash, poses and loading.

Implementation notes: ``docs/guide/implementation.md``.
"""
import hashlib
import os
import warnings
from pathlib import Path

import numpy as np

from ..geometry.foreign import foreign_kind, from_foreign
from ..geometry.kinds import TriangleMesh
from ..io import read
from ..notes import Note
from .validation import (analyse, centre_scale, face_cross_products, listing, plural,
                         problems_message, report_text, signed_volume)

__all__ = ["Cage", "CageError", "as_cage", "posed_positions", "validate_cage_file"]


class CageError(ValueError):
    """A cage is not a valid closed triangle cage.

    ``problems`` holds one line per problem found, most basic first; the message lists them all.
    """

    def __init__(self, message, problems=None):
        super().__init__(message)
        self.problems = list(problems) if problems is not None else [message]


class CageWarning(UserWarning):
    """A valid cage that can still mislead a method: its triangles intersect one another."""


def self_intersecting_pairs(vertices, triangles):
    """``(k, 2)`` int64: the pairs of triangles that intersect other than at a shared vertex or edge
    (libigl's ``find_self_intersections``: an AABB tree and exact predicates)."""
    import igl.predicates

    _, pairs, _ = igl.predicates.find_self_intersections(np.ascontiguousarray(vertices, dtype=np.float64),
                                                        np.ascontiguousarray(triangles, dtype=np.int64))
    return np.asarray(pairs, dtype=np.int64).reshape(-1, 2)


def warn_if_self_intersecting(cage, methods):
    """A :class:`CageWarning` when ``cage``'s triangles intersect: ``methods`` (e.g. "harmonic
    coordinates") tell inside from outside by winding numbers, which such a cage misleads."""
    pairs = cage.self_intersections
    if len(pairs):
        warnings.warn(f"the cage has {plural(len(pairs), 'self-intersecting triangle pair')} "
                      f"({listing(_pair_text(pairs))}): {methods} tell inside from outside by winding numbers, "
                      f"which such a cage misleads (parts of the shape can read as outside); mean value "
                      f"coordinates are not affected", CageWarning, stacklevel=3)


def _pair_text(pairs):
    return [f"({int(a)}, {int(b)})" for a, b in pairs]


def _self_intersection_note(pairs):
    return (f"{plural(len(pairs), 'self-intersecting triangle pair')}: [{listing(_pair_text(pairs))}] "
            f"(harmonic, positive mean value and Green coordinates and volume deformation can be misled by them)")


def _read_mesh(path, **usd_options):
    mesh = read(path, kind="mesh", **usd_options)
    notes = []
    n = int(getattr(mesh, "triangulated", 0) or 0)
    if n:
        notes.append(_triangulation_note(n, getattr(mesh, "faces", None), len(mesh.triangles)))
    return mesh, notes


def _triangulation_note(n, faces, n_triangles):
    """'triangulated 6 quads into 12 triangles' (or '... 6 faces with more than 3 corners ...')."""
    try:
        sizes = np.array([len(f) for f in faces]) if faces is not None else None
    except TypeError:
        sizes = None
    if sizes is not None and sizes.size and int((sizes > 3).sum()) == n:
        big = sizes[sizes > 3]
        what = plural(n, "quad") if (big == 4).all() else f"{plural(n, 'face')} with more than 3 corners"
        return (f"triangulated {what} into {int((big - 2).sum())} triangles (fans); the cage has "
                f"{n_triangles} triangles")
    return f"triangulated {plural(n, 'face')} with more than 3 corners (fans); the cage has {n_triangles} triangles"


def _flip(triangles):
    t = np.array(triangles)
    return t[:, [0, 2, 1]]


class Cage:
    """A closed, manifold, outward-oriented triangle cage, validated on construction.

    Parameters
    ----------
    vertices : (V, 3) array_like of float
        Cage vertex positions; copied to a read-only float64 array.
    triangles : (F, 3) array_like of int
        Vertex indices of each triangle, counter-clockwise seen from outside; copied to read-only int64.

    Raises
    ------
    CageError
        Listing every problem found (shape/dtype, index range, vertex count, non-finite coordinates,
        degenerate and duplicate triangles, boundary edges, non-manifold edges and vertices, inconsistent
        and inward orientation), each with its count and the offending indices.

    Attributes
    ----------
    vertices : (V, 3) ndarray of float64, read-only
    triangles : (F, 3) ndarray of int64, read-only
    unreferenced_vertices : (k,) ndarray of int64
        Vertices used by no triangle: allowed, and reported in ``notes``.
    notes : list of str
        What was done or noticed while building the cage (triangulation, flips, unreferenced vertices).
    self_intersections : (k, 2) ndarray of int64
        Pairs of triangles that intersect (other than at shared vertices and edges): allowed, reported
        in ``notes``, and warned about by the methods that an intersecting cage can mislead.
    faces : (F, k) ndarray or list of ndarray
        The polygons as the cage file stored them (before fan triangulation); ``triangles`` otherwise.
        A posed cage file matches when its polygons are these, in any order and from any corner.
    """

    def __init__(self, vertices, triangles=None):
        if triangles is None:        # a mesh object: an Open3D TriangleMesh, a pymeshlab Mesh, a TriangleMesh
            vertices, triangles = _mesh_of(vertices)
        self._build(vertices, triangles, [], "")

    def _build(self, vertices, triangles, notes, context, faces=None):
        a = analyse(vertices, triangles)
        if a.problems:
            raise CageError(problems_message(a.problems, context), a.problems)
        v, t = a.vertices, a.triangles
        v.flags.writeable = False
        t.flags.writeable = False
        self._vertices, self._triangles = v, t
        self.faces = t if faces is None else faces
        self.self_intersections = self_intersecting_pairs(v, t)
        self._analysis = a
        unref = a.unreferenced.copy()
        unref.flags.writeable = False
        self._unreferenced = unref
        self.notes = list(notes)
        if len(self.self_intersections):
            self.notes.append(_self_intersection_note(self.self_intersections))
        if unref.size:
            self.notes.append(f"{plural(unref.size, 'unreferenced vertex', 'unreferenced vertices')}: "
                              f"[{listing(unref)}]")
        self._centre, self._scale = centre_scale(a.bbox)
        self._centre.flags.writeable = False

    @classmethod
    def _make(cls, vertices, triangles, notes, context="", orient=False, faces=None):
        if orient:
            a = analyse(vertices, triangles)
            if a.signed_volume is not None and a.signed_volume < 0 and (
                    not a.problems or all(p.startswith("inward orientation") for p in a.problems)):
                triangles = _flip(a.triangles)
                faces = None if faces is None else [np.asarray(face)[::-1] for face in faces]
                notes = list(notes) + [
                    f"flipped all {len(triangles)} triangles (the signed volume was negative)"]
        cage = cls.__new__(cls)
        cage._build(vertices, triangles, notes, context, faces)
        return cage

    @classmethod
    def oriented(cls, vertices, triangles):
        """Build a cage, flipping every triangle when the signed volume is negative.

        Only a wholly inward cage is fixed; inconsistent orientation (some faces flipped) is still an error.
        """
        return cls._make(vertices, triangles, [], orient=True)

    @classmethod
    def load(cls, path, *, orient=False, prim=None, time=None):
        """Read a cage from an OBJ, PLY, OFF or USD file (polygons are fan-triangulated, with a warning).

        Parameters
        ----------
        path : str or path-like
        orient : bool, keyword-only
            Flip every triangle when the cage points inwards (as :meth:`oriented`).
        prim, time : keyword-only
            USD files: the mesh prim's path (when the stage holds several) and the time code
            (:func:`spacedeform.read`).
        """
        mesh, notes = _read_mesh(path, **({} if prim is None and time is None else {"prim": prim, "time": time}))
        for note in notes:
            warnings.warn(f"{path}: {note}", Note, stacklevel=2)
        return cls._make(mesh.vertices, mesh.triangles, notes, context=str(path), orient=orient, faces=mesh.faces)

    # --- data ----------------------------------------------------------------------------------------
    @property
    def vertices(self):
        """(V, 3) read-only ndarray of float64."""
        return self._vertices

    @property
    def triangles(self):
        """(F, 3) read-only ndarray of int64."""
        return self._triangles

    @property
    def unreferenced_vertices(self):
        """Indices of vertices that no triangle uses."""
        return self._unreferenced

    @property
    def n_vertices(self):
        return len(self._vertices)

    @property
    def n_triangles(self):
        return len(self._triangles)

    @property
    def centre(self):
        """(3,) ndarray: centre of the bounding box of the referenced vertices."""
        return self._centre

    @property
    def scale(self):
        """Half the bounding-box diagonal; the engine works on ``(p - centre) / scale``."""
        return self._scale

    def face_normals(self):
        """(F, 3) ndarray of float64: unit outward normal of each triangle."""
        _, cr = face_cross_products(self._vertices, self._triangles, self._centre)
        return cr / np.linalg.norm(cr, axis=1, keepdims=True)

    def face_areas(self):
        """(F,) ndarray of float64: area of each triangle."""
        _, cr = face_cross_products(self._vertices, self._triangles, self._centre)
        return 0.5 * np.linalg.norm(cr, axis=1)

    def signed_volume(self):
        """Signed enclosed volume (positive: the faces point outwards)."""
        return signed_volume(self._vertices, self._triangles, self._centre)

    def hash(self):
        """Hex SHA-256 of vertices (float64 little-endian, -0.0 as 0.0) then triangles (int64 little-endian)."""
        h = hashlib.sha256()
        h.update(np.ascontiguousarray(self._vertices + 0.0, dtype="<f8").tobytes())
        h.update(np.ascontiguousarray(self._triangles, dtype="<i8").tobytes())
        return h.hexdigest()

    def posed_vertices(self, posed):
        """Vertex positions of a pose of this cage.

        Parameters
        ----------
        posed : Cage or (V, 3) array_like of float
            A cage with the same triangles, or the posed vertex positions.

        Returns
        -------
        (V, 3) ndarray of float64, a new array.

        Raises
        ------
        CageError
            When the vertex count or the triangles differ, or a coordinate is not finite.
        """
        nv = len(self._vertices)
        if isinstance(posed, Cage):
            if len(posed.vertices) != nv:
                raise CageError(f"posed cage has {len(posed.vertices)} vertices, the rest cage has {nv}")
            if posed.triangles.shape != self._triangles.shape:
                raise CageError(
                    f"posed cage has {len(posed.triangles)} triangles, the rest cage has {len(self._triangles)}")
            diff = np.flatnonzero((posed.triangles != self._triangles).any(axis=1))
            if diff.size:
                raise CageError(
                    f"posed cage has different triangles from the rest cage: "
                    f"{plural(diff.size, 'triangle')} differ: {listing(diff)}")
            p = np.array(posed.vertices, dtype=np.float64)
        else:
            try:
                p = np.array(posed, dtype=np.float64)
            except (TypeError, ValueError) as exc:
                raise CageError(f"posed vertices must be a ({nv}, 3) array of real numbers: {exc}") from None
            if p.ndim == 2 and p.shape[1] == 3 and p.shape[0] != nv:
                raise CageError(f"posed cage has {p.shape[0]} vertices, the rest cage has {nv}")
            if p.shape != (nv, 3):
                raise CageError(f"posed vertices must have shape ({nv}, 3), got {p.shape}")
        bad = np.flatnonzero(~np.isfinite(p).all(axis=1))
        if bad.size:
            raise CageError(
                f"posed cage has {plural(bad.size, 'vertex', 'vertices')} with non-finite coordinates: "
                f"{listing(bad)}")
        return p

    def report(self):
        """Multi-line, human-readable summary: counts, topology, signed volume, bounding box, notes."""
        return report_text(self._analysis, self.notes)

    def __repr__(self):
        return f"Cage({len(self._vertices)} vertices, {len(self._triangles)} triangles)"


def validate_cage_file(path):
    """Check a cage file; never raises.

    Returns
    -------
    ok : bool
        True when the file holds a valid cage (as :class:`Cage` would accept it).
    text : str
        A report listing every problem found (not just the first), plus counts and topology.
    """
    try:
        mesh, notes = _read_mesh(path)
    except Exception as exc:  # unreadable, missing, unknown format: all reported, not raised
        return False, f"{path}: cannot read the file: {exc}"
    a = analyse(mesh.vertices, mesh.triangles)
    if a.unreferenced.size:
        notes.append(f"{plural(a.unreferenced.size, 'unreferenced vertex', 'unreferenced vertices')} "
                     f"(allowed): [{listing(a.unreferenced)}]")
    if not a.problems:
        pairs = self_intersecting_pairs(a.vertices, a.triangles)
        if len(pairs):
            notes.append(_self_intersection_note(pairs))
    return not a.problems, report_text(a, notes, title=str(Path(path)))


def _mesh_of(mesh):
    """``(vertices, triangles)`` of a TriangleMesh or an Open3D / pymeshlab triangle mesh."""
    native = from_foreign(mesh)[0] if foreign_kind(mesh) in (None, "open3d.geometry.TriangleMesh",
                                                            "pymeshlab.Mesh") else None
    if not isinstance(native, TriangleMesh):
        raise TypeError(f"a cage is built from vertices and triangles or a triangle mesh, not "
                        f"{type(mesh).__module__}.{type(mesh).__name__}")
    return native.vertices, native.triangles


def as_cage(cage):
    """A :class:`Cage` from a Cage, a cage file path or a triangle mesh object (TriangleMesh, Open3D,
    pymeshlab)."""
    if isinstance(cage, Cage):
        return cage
    if isinstance(cage, (str, os.PathLike)):
        return Cage.load(cage)
    if isinstance(cage, TriangleMesh) or foreign_kind(cage) is not None:
        return Cage(cage)
    raise TypeError(f"cage must be a Cage, a path to a cage file or a triangle mesh, not {type(cage).__name__}")


def posed_positions(cage, posed):
    """Posed vertex positions ``(V, 3)`` from a Cage, an array, or a mesh file or mesh object (Open3D,
    pymeshlab, TriangleMesh) with the rest cage's faces (the same polygons, in any order, each from
    any corner)."""
    if isinstance(posed, (str, os.PathLike)):
        mesh = read(posed, kind="mesh")
        if len(mesh.vertices) != len(cage.vertices):
            raise CageError(f"{os.fspath(posed)}: the posed cage has {len(mesh.vertices)} vertices, the rest cage "
                            f"{len(cage.vertices)}")
        difference = _first_different_face(mesh.faces, cage.faces)
        if difference:
            raise CageError(f"{os.fspath(posed)}: the posed cage's faces differ from the rest cage's: {difference}")
        posed = mesh.vertices
    elif isinstance(posed, TriangleMesh) or foreign_kind(posed) is not None:
        posed, posed_triangles = _mesh_of(posed)
        difference = _first_different_face(posed_triangles, cage.triangles)
        if difference:
            raise CageError(f"the posed cage's faces differ from the rest cage's: {difference}")
    return cage.posed_vertices(posed)


def _canonical_face(face):
    """A polygon as a tuple starting at its smallest index, its corners' order (orientation) kept."""
    face = [int(i) for i in face]
    start = face.index(min(face))
    return tuple(face[start:] + face[:start])


def _first_different_face(posed_faces, rest_faces):
    """``None`` when both are the same polygons as sets (up to each one's starting corner), else what
    differs first: a posed face that the rest cage lacks, or a rest face that the posed cage lacks."""
    if len(posed_faces) != len(rest_faces):
        return f"it has {len(posed_faces)} faces, the rest cage {len(rest_faces)}"
    posed = [_canonical_face(face) for face in posed_faces]
    rest = [_canonical_face(face) for face in rest_faces]
    rest_set, posed_set = set(rest), set(posed)
    for index, face in enumerate(posed):
        if face not in rest_set:
            return f"its face {index} {list(posed_faces[index])} is not a face of the rest cage"
    for index, face in enumerate(rest):
        if face not in posed_set:
            return f"the rest cage's face {index} {list(rest_faces[index])} is missing"
    return None
