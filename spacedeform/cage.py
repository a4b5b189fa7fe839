"""Closed triangle cages: validation, orientation, hashing and loading.

A :class:`Cage` is the control polyhedron of every coordinate method in spacedeform. It is validated on
construction: it must be a closed, manifold, consistently and outwardly oriented triangle surface with
finite coordinates and no degenerate or duplicate triangles. Every problem found is collected and a single
:class:`CageError` names them all (most basic first), with counts and the offending indices.
"""
import hashlib
import warnings
from pathlib import Path

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

__all__ = ["Cage", "CageError", "validate_cage_file"]

#: a triangle is degenerate when its area is at most this times ``scale**2``
DEGENERATE_AREA = 1e-12
#: how many offending indices a message names before "..."
_SHOWN = 10


class CageError(ValueError):
    """A cage is not a valid closed triangle cage.

    ``problems`` holds one line per problem found, most basic first; the message lists them all.
    """

    def __init__(self, message, problems=None):
        super().__init__(message)
        self.problems = list(problems) if problems is not None else [message]


def _listing(items, shown=_SHOWN):
    """``'3, 7, 9'`` or ``'3, 7, 9, ... (12 more)'`` for the first ``shown`` items."""
    items = list(items)
    text = ", ".join(str(item) for item in items[:shown])
    if len(items) > shown:
        text += f", ... ({len(items) - shown} more)"
    return text


def _pairs(pairs):
    return [f"({int(a)}, {int(b)})" for a, b in pairs]


def _plural(n, word, plural=None):
    return f"{n} {word if n == 1 else (plural or word + 's')}"


class _Analysis:
    """Everything the checks found about a (vertices, triangles) pair; problems in order, most basic first."""

    def __init__(self):
        self.problems = []
        self.vertices = None
        self.triangles = None
        self.n_vertices = None
        self.n_triangles = None
        self.unreferenced = np.zeros(0, dtype=np.int64)
        self.n_edges = None
        self.closed = None
        self.edge_manifold = None
        self.vertex_manifold = None
        self.consistent = None
        self.components = None
        self.euler = None
        self.genus = None
        self.signed_volume = None
        self.bbox = None
        self.flip_suggestion = None


def _bbox(vertices, triangles):
    """(min, max) over referenced, finite vertices (all finite vertices when none is referenced)."""
    finite = np.isfinite(vertices).all(axis=1)
    used = np.zeros(len(vertices), dtype=bool)
    if triangles is not None and triangles.size:
        used[triangles.reshape(-1)] = True
    pick = finite & used
    if not pick.any():
        pick = finite
    if not pick.any():
        return None
    pts = vertices[pick]
    return pts.min(axis=0), pts.max(axis=0)


def _centre_scale(bbox):
    lo, hi = bbox
    return (lo + hi) / 2.0, float(np.linalg.norm(hi - lo) / 2.0)


def _cross(vertices, triangles, centre):
    p = vertices[triangles] - centre  # (F, 3, 3)
    return p, np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])


def _signed_volume(vertices, triangles, centre):
    p = vertices[triangles] - centre
    return float(np.einsum("ij,ij->i", p[:, 0], np.cross(p[:, 1], p[:, 2])).sum() / 6.0)


def _as_vertices(vertices, a):
    try:
        v = np.asarray(vertices)
    except Exception as exc:  # ragged lists and the like
        a.problems.append(f"vertices must be a (V, 3) array of real numbers: {exc}")
        return None
    if v.dtype.kind not in "iuf":
        a.problems.append(f"vertices must be a (V, 3) array of real numbers, got dtype {v.dtype}")
        return None
    if v.ndim != 2 or v.shape[1] != 3:
        a.problems.append(f"vertices must have shape (V, 3), got {v.shape}")
        return None
    return np.array(v, dtype=np.float64)  # always a copy


def _as_triangles(triangles, n_vertices, a):
    try:
        t = np.asarray(triangles)
    except Exception as exc:
        a.problems.append(f"triangles must be an (F, 3) array of integers: {exc}")
        return None
    if t.ndim != 2 or t.shape[1] != 3:
        a.problems.append(f"triangles must have shape (F, 3), got {t.shape}")
        return None
    if t.dtype.kind not in "iu":
        a.problems.append(f"triangles must be integer vertex indices, got dtype {t.dtype}")
        return None
    if n_vertices is not None:
        bad = np.flatnonzero(((t < 0) | (t >= n_vertices)).any(axis=1))
        if bad.size:
            a.problems.append(
                f"{_plural(bad.size, 'triangle')} with vertex indices out of range [0, {n_vertices}): "
                f"{_listing(bad)}"
            )
            return None
    if t.dtype == np.uint64 and t.size and t.max() > np.iinfo(np.int64).max:  # pragma: no cover
        a.problems.append("triangles hold indices too large for int64")
        return None
    return np.array(t, dtype=np.int64)


def _analyse(vertices, triangles):
    """Run every check; never raises for bad input (problems are collected in the result)."""
    a = _Analysis()
    v = _as_vertices(vertices, a)
    t = _as_triangles(triangles, None if v is None else len(v), a)
    if v is None or t is None:
        return a
    a.vertices, a.triangles = v, t
    nv, nf = len(v), len(t)
    a.n_vertices, a.n_triangles = nv, nf

    if nv < 4:
        a.problems.append(f"too few vertices: {nv} (a closed cage needs at least 4)")
    if nf < 4:
        a.problems.append(f"too few triangles: {nf} (a closed cage needs at least 4)")

    used = np.zeros(nv, dtype=bool)
    used[t.reshape(-1)] = True
    a.unreferenced = np.flatnonzero(~used)

    finite_v = np.isfinite(v).all(axis=1)
    bad_v = np.flatnonzero(~finite_v)
    if bad_v.size:
        a.problems.append(
            f"{_plural(bad_v.size, 'vertex', 'vertices')} with non-finite coordinates: {_listing(bad_v)}"
        )
    a.bbox = _bbox(v, t)
    centre, scale = _centre_scale(a.bbox) if a.bbox is not None else (np.zeros(3), 0.0)

    # --- degenerate triangles ------------------------------------------------------------------------
    repeated = (t[:, 0] == t[:, 1]) | (t[:, 1] == t[:, 2]) | (t[:, 2] == t[:, 0])
    if repeated.any():
        idx = np.flatnonzero(repeated)
        a.problems.append(
            f"{_plural(idx.size, 'degenerate triangle')} (repeated vertex index): {_listing(idx)}"
        )
    finite_f = finite_v[t].all(axis=1) if nf else np.zeros(0, dtype=bool)
    if nf:
        _, cr = _cross(np.where(finite_v[:, None], v, 0.0), t, centre)
        area = 0.5 * np.linalg.norm(cr, axis=1)
        flat = np.flatnonzero(~repeated & finite_f & (area <= DEGENERATE_AREA * scale * scale))
        if flat.size:
            a.problems.append(
                f"{_plural(flat.size, 'degenerate triangle')} (area <= {DEGENERATE_AREA:g} x scale^2 = "
                f"{DEGENERATE_AREA * scale * scale:.3g}): {_listing(flat)}"
            )

    # --- duplicate triangles (same vertex set, either orientation) -----------------------------------
    good = ~repeated
    if nf:
        key = np.sort(t, axis=1)
        _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
        inverse = inverse.reshape(-1)
        dup = np.flatnonzero(first[inverse] != np.arange(nf))
        dup = dup[good[dup]]
        if dup.size:
            a.problems.append(
                f"{_plural(dup.size, 'duplicate triangle')} (same vertices as an earlier one): "
                + _listing(f"{d} (= {first[inverse[d]]})" for d in dup)
            )
            good[dup] = False

    _topology(a, t, good, nv)

    # --- outward orientation -------------------------------------------------------------------------
    if nf and not bad_v.size:
        a.signed_volume = _signed_volume(v, t, centre)
    if not a.problems and a.signed_volume is not None:
        if a.signed_volume < 0:
            a.problems.append(
                f"inward orientation: the signed volume is negative ({a.signed_volume:.6g}), the faces point "
                "inwards; use Cage.oriented(vertices, triangles) or Cage.load(path, orient=True) to flip them"
            )
        elif a.signed_volume <= DEGENERATE_AREA * scale ** 3:
            a.problems.append(f"the cage encloses no volume (signed volume {a.signed_volume:.3g})")
    return a


def _topology(a, t_all, good, nv):
    """Edge and vertex checks on the non-degenerate, non-duplicate triangles ``t_all[good]``."""
    face_ids = np.flatnonzero(good)
    t = t_all[good]
    nf = len(t)
    if nf == 0:
        return
    edges = np.stack([t, np.roll(t, -1, axis=1)], axis=2).reshape(-1, 2)  # edges[3f+k] = (t[f,k], t[f,k+1])
    lo, hi = edges.min(axis=1), edges.max(axis=1)
    key = lo * nv + hi
    order = np.argsort(key, kind="stable")
    uniq, start, counts = np.unique(key[order], return_index=True, return_counts=True)
    a.n_edges = len(uniq)
    ulo, uhi = uniq // nv, uniq % nv

    boundary = counts == 1
    a.closed = not boundary.any()
    if boundary.any():
        a.problems.append(
            f"not closed: {_plural(int(boundary.sum()), 'boundary edge')} (used by one triangle): "
            + _listing(_pairs(zip(ulo[boundary], uhi[boundary])))
        )
    many = counts > 2
    a.edge_manifold = not many.any()
    if many.any():
        a.problems.append(
            f"{_plural(int(many.sum()), 'non-manifold edge')} (used by more than 2 triangles): "
            + _listing(f"({ulo[i]}, {uhi[i]}) in {counts[i]} triangles" for i in np.flatnonzero(many))
        )

    # consecutive occurrences of the same undirected edge
    i, j = order[:-1], order[1:]
    same = key[i] == key[j]
    i, j = i[same], j[same]

    # --- non-manifold vertices: corners (3f+k) joined across shared edges; one fan per vertex --------
    def corner(e, vertex):
        f, k = e // 3, e % 3
        return np.where(edges[e, 0] == vertex, e, 3 * f + (k + 1) % 3)

    ci = np.concatenate([corner(i, lo[i]), corner(i, hi[i])])
    cj = np.concatenate([corner(j, lo[j]), corner(j, hi[j])])
    ncorner = 3 * nf
    graph = coo_matrix((np.ones(ci.size), (ci, cj)), shape=(ncorner, ncorner))
    _, fan = connected_components(graph, directed=False)
    corner_vertex = t.reshape(-1)
    pairs = np.unique(np.stack([corner_vertex, fan], axis=1), axis=0)
    fans = np.bincount(pairs[:, 0], minlength=nv)
    bad_vertex = np.flatnonzero(fans > 1)
    a.vertex_manifold = not bad_vertex.size
    if bad_vertex.size:
        a.problems.append(
            f"{_plural(bad_vertex.size, 'non-manifold vertex', 'non-manifold vertices')} (the triangles "
            "around it form more than one fan): "
            + _listing(f"{vv} ({fans[vv]} fans)" for vv in bad_vertex)
        )

    # --- orientation: a directed edge used twice in the same direction --------------------------------
    dkey = edges[:, 0] * nv + edges[:, 1]
    dsorted = np.sort(dkey)
    twice = np.unique(dsorted[1:][dsorted[1:] == dsorted[:-1]])
    # parity graph over manifold edges: node f (as is) and f + nf (flipped)
    manifold_pair = counts[np.searchsorted(uniq, key[i])] == 2
    pi, pj = i[manifold_pair], j[manifold_pair]
    fi, fj = pi // 3, pj // 3
    same_dir = edges[pi, 0] == edges[pj, 0]
    src = np.concatenate([fi, fi + nf])
    dst = np.concatenate([np.where(same_dir, fj + nf, fj), np.where(same_dir, fj, fj + nf)])
    graph = coo_matrix((np.ones(src.size), (src, dst)), shape=(2 * nf, 2 * nf))
    _, label = connected_components(graph, directed=False)
    as_is, flipped = label[:nf], label[nf:]
    comp = np.minimum(as_is, flipped)
    _, comp_index = np.unique(comp, return_inverse=True)
    a.components = int(comp_index.max()) + 1
    a.consistent = not twice.size
    if twice.size:
        in_twice = np.isin(dkey, twice)
        faces = face_ids[np.unique(np.flatnonzero(in_twice) // 3)]
        text = (
            f"inconsistent orientation: {_plural(twice.size, 'directed edge')} used twice in the same "
            f"direction, by triangles {_listing(faces)}"
        )
        orientable = not (as_is == flipped).any()
        if orientable:
            cls = as_is == comp
            n_true = np.bincount(comp_index, weights=cls, minlength=a.components)
            n_all = np.bincount(comp_index, minlength=a.components)
            minority_true = n_true < n_all - n_true
            flip = np.where(minority_true[comp_index], cls, ~cls)
            flip_faces = face_ids[np.flatnonzero(flip)]
            a.flip_suggestion = flip_faces
            if flip_faces.size:
                word = "triangle" if flip_faces.size == 1 else f"these {flip_faces.size} triangles"
                text += f"; flipping {word} {_listing(flip_faces)} would fix it"
        else:
            text += "; no choice of flips fixes it (non-orientable surface)"
        a.problems.append(text)

    used = np.zeros(nv, dtype=bool)
    used[t.reshape(-1)] = True
    a.euler = int(used.sum()) - a.n_edges + nf
    if a.closed and a.edge_manifold and a.vertex_manifold and a.consistent:
        g2 = 2 * a.components - a.euler
        a.genus = g2 // 2 if g2 % 2 == 0 else None


def _message(problems, context=""):
    head = f"{context}: invalid cage" if context else "invalid cage"
    if len(problems) == 1:
        return f"{head}: {problems[0]}"
    return f"{head}, {len(problems)} problems:\n" + "\n".join(f"  - {p}" for p in problems)


def _fmt3(x):
    return "(" + ", ".join(f"{c:.6g}" for c in x) + ")"


def _report(a, notes=(), title="cage"):
    yes = {True: "yes", False: "no", None: "unknown"}
    lines = [f"{title}: {a.n_vertices} vertices, {a.n_triangles} triangles"
             + (f", {a.n_edges} edges" if a.n_edges is not None else "")]
    if a.vertices is not None:
        lines.append(
            f"closed: {yes[a.closed]}; manifold edges: {yes[a.edge_manifold]}; manifold vertices: "
            f"{yes[a.vertex_manifold]}; consistently oriented: {yes[a.consistent]}"
        )
        topo = f"connected components: {a.components}; Euler characteristic (V - E + F): {a.euler}"
        if a.genus is not None:
            topo += f"; genus: {a.genus}"
        lines.append(topo)
        if a.signed_volume is not None:
            side = "outward" if a.signed_volume > 0 else "inward" if a.signed_volume < 0 else "zero"
            lines.append(f"signed volume: {a.signed_volume:.6g} ({side})")
        if a.bbox is not None:
            centre, scale = _centre_scale(a.bbox)
            lines.append(f"bbox: min {_fmt3(a.bbox[0])}, max {_fmt3(a.bbox[1])}")
            lines.append(f"centre: {_fmt3(centre)}; scale (half bbox diagonal): {scale:.6g}")
        if a.unreferenced.size:
            lines.append(f"unreferenced vertices: {a.unreferenced.size}: [{_listing(a.unreferenced)}]")
    if a.problems:
        lines.append(f"problems ({len(a.problems)}):")
        lines.extend(f"  - {p}" for p in a.problems)
    else:
        lines.append("valid: yes")
    if notes:
        lines.append("notes:")
        lines.extend(f"  - {n}" for n in notes)
    return "\n".join(lines)


def _read_mesh(path):
    from spacedeform import io as _io  # imported late: the reader lives in its own module

    mesh = _io.read(path, kind="mesh")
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
        what = _plural(n, "quad") if (big == 4).all() else f"{_plural(n, 'face')} with more than 3 corners"
        return (f"triangulated {what} into {int((big - 2).sum())} triangles (fans); the cage has "
                f"{n_triangles} triangles")
    return f"triangulated {_plural(n, 'face')} with more than 3 corners (fans); the cage has {n_triangles} triangles"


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
    """

    def __init__(self, vertices, triangles):
        self._build(vertices, triangles, [], "")

    def _build(self, vertices, triangles, notes, context):
        a = _analyse(vertices, triangles)
        if a.problems:
            raise CageError(_message(a.problems, context), a.problems)
        v, t = a.vertices, a.triangles
        v.flags.writeable = False
        t.flags.writeable = False
        self._vertices, self._triangles = v, t
        self._analysis = a
        unref = a.unreferenced.copy()
        unref.flags.writeable = False
        self._unreferenced = unref
        self.notes = list(notes)
        if unref.size:
            self.notes.append(f"{_plural(unref.size, 'unreferenced vertex', 'unreferenced vertices')}: "
                              f"[{_listing(unref)}]")
        self._centre, self._scale = _centre_scale(a.bbox)
        self._centre.flags.writeable = False

    @classmethod
    def _make(cls, vertices, triangles, notes, context="", orient=False):
        if orient:
            a = _analyse(vertices, triangles)
            if a.signed_volume is not None and a.signed_volume < 0 and (
                    not a.problems or all(p.startswith("inward orientation") for p in a.problems)):
                triangles = _flip(a.triangles)
                notes = list(notes) + [
                    f"flipped all {len(triangles)} triangles (the signed volume was negative)"]
        cage = cls.__new__(cls)
        cage._build(vertices, triangles, notes, context)
        return cage

    @classmethod
    def oriented(cls, vertices, triangles):
        """Build a cage, flipping every triangle when the signed volume is negative.

        Only a wholly inward cage is fixed; inconsistent orientation (some faces flipped) is still an error.
        """
        return cls._make(vertices, triangles, [], orient=True)

    @classmethod
    def load(cls, path, *, orient=False):
        """Read a cage from an OBJ, PLY or OFF file (polygons are fan-triangulated, with a warning).

        Parameters
        ----------
        path : str or path-like
        orient : bool, keyword-only
            Flip every triangle when the cage points inwards (as :meth:`oriented`).
        """
        mesh, notes = _read_mesh(path)
        for note in notes:
            warnings.warn(f"{path}: {note}", stacklevel=2)
        return cls._make(mesh.vertices, mesh.triangles, notes, context=str(path), orient=orient)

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
        _, cr = _cross(self._vertices, self._triangles, self._centre)
        return cr / np.linalg.norm(cr, axis=1, keepdims=True)

    def face_areas(self):
        """(F,) ndarray of float64: area of each triangle."""
        _, cr = _cross(self._vertices, self._triangles, self._centre)
        return 0.5 * np.linalg.norm(cr, axis=1)

    def signed_volume(self):
        """Signed enclosed volume (positive: the faces point outwards)."""
        return _signed_volume(self._vertices, self._triangles, self._centre)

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
                    f"{_plural(diff.size, 'triangle')} differ: {_listing(diff)}")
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
                f"posed cage has {_plural(bad.size, 'vertex', 'vertices')} with non-finite coordinates: "
                f"{_listing(bad)}")
        return p

    def report(self):
        """Multi-line, human-readable summary: counts, topology, signed volume, bounding box, notes."""
        return _report(self._analysis, self.notes)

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
    a = _analyse(mesh.vertices, mesh.triangles)
    if a.unreferenced.size:
        notes.append(f"{_plural(a.unreferenced.size, 'unreferenced vertex', 'unreferenced vertices')} "
                     f"(allowed): [{_listing(a.unreferenced)}]")
    return not a.problems, _report(a, notes, title=str(Path(path)))
