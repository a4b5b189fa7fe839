"""The checks a cage must pass (closed, manifold, consistently and outwardly oriented, finite, no
degenerate or duplicate triangles) and the report that lists what they found."""
import numpy as np
from scipy.sparse import coo_matrix

#: a triangle is degenerate when its area is at most this times ``scale**2``
DEGENERATE_AREA = 1e-12
#: how many offending indices a message names before "..."
_SHOWN = 10


def listing(items, shown=_SHOWN):
    """``'3, 7, 9'`` or ``'3, 7, 9, ... (12 more)'`` for the first ``shown`` items."""
    items = list(items)
    text = ", ".join(str(item) for item in items[:shown])
    if len(items) > shown:
        text += f", ... ({len(items) - shown} more)"
    return text


def _pairs(pairs):
    return [f"({int(a)}, {int(b)})" for a, b in pairs]


def plural(n, word, plural=None):
    return f"{n} {word if n == 1 else (plural or word + 's')}"


class Analysis:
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


def centre_scale(bbox):
    lo, hi = bbox
    return (lo + hi) / 2.0, float(np.linalg.norm(hi - lo) / 2.0)


def face_cross_products(vertices, triangles, centre):
    p = vertices[triangles] - centre  # (F, 3, 3)
    return p, np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])


def signed_volume(vertices, triangles, centre):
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
                f"{plural(bad.size, 'triangle')} with vertex indices out of range [0, {n_vertices}): "
                f"{listing(bad)}"
            )
            return None
    if t.dtype == np.uint64 and t.size and t.max() > np.iinfo(np.int64).max:  # pragma: no cover
        a.problems.append("triangles hold indices too large for int64")
        return None
    return np.array(t, dtype=np.int64)


def analyse(vertices, triangles):
    """Run every check; never raises for bad input (problems are collected in the result)."""
    a = Analysis()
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
            f"{plural(bad_v.size, 'vertex', 'vertices')} with non-finite coordinates: {listing(bad_v)}"
        )
    a.bbox = _bbox(v, t)
    centre, scale = centre_scale(a.bbox) if a.bbox is not None else (np.zeros(3), 0.0)

    # --- degenerate triangles ------------------------------------------------------------------------
    repeated = (t[:, 0] == t[:, 1]) | (t[:, 1] == t[:, 2]) | (t[:, 2] == t[:, 0])
    if repeated.any():
        idx = np.flatnonzero(repeated)
        a.problems.append(
            f"{plural(idx.size, 'degenerate triangle')} (repeated vertex index): {listing(idx)}"
        )
    finite_f = finite_v[t].all(axis=1) if nf else np.zeros(0, dtype=bool)
    if nf:
        _, cr = face_cross_products(np.where(finite_v[:, None], v, 0.0), t, centre)
        area = 0.5 * np.linalg.norm(cr, axis=1)
        flat = np.flatnonzero(~repeated & finite_f & (area <= DEGENERATE_AREA * scale * scale))
        if flat.size:
            a.problems.append(
                f"{plural(flat.size, 'degenerate triangle')} (area <= {DEGENERATE_AREA:g} x scale^2 = "
                f"{DEGENERATE_AREA * scale * scale:.3g}): {listing(flat)}"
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
                f"{plural(dup.size, 'duplicate triangle')} (same vertices as an earlier one): "
                + listing(f"{d} (= {first[inverse[d]]})" for d in dup)
            )
            good[dup] = False

    _topology(a, t, good, nv)

    # --- outward orientation -------------------------------------------------------------------------
    if nf and not bad_v.size:
        a.signed_volume = signed_volume(v, t, centre)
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
    from scipy.sparse.csgraph import connected_components  # 0.08 s: not imported with spacedeform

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
            f"not closed: {plural(int(boundary.sum()), 'boundary edge')} (used by one triangle): "
            + listing(_pairs(zip(ulo[boundary], uhi[boundary])))
        )
    many = counts > 2
    a.edge_manifold = not many.any()
    if many.any():
        a.problems.append(
            f"{plural(int(many.sum()), 'non-manifold edge')} (used by more than 2 triangles): "
            + listing(f"({ulo[i]}, {uhi[i]}) in {counts[i]} triangles" for i in np.flatnonzero(many))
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
            f"{plural(bad_vertex.size, 'non-manifold vertex', 'non-manifold vertices')} (the triangles "
            "around it form more than one fan): "
            + listing(f"{vv} ({fans[vv]} fans)" for vv in bad_vertex)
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
            f"inconsistent orientation: {plural(twice.size, 'directed edge')} used twice in the same "
            f"direction, by triangles {listing(faces)}"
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
                text += f"; flipping {word} {listing(flip_faces)} would fix it"
        else:
            text += "; no choice of flips fixes it (non-orientable surface)"
        a.problems.append(text)

    used = np.zeros(nv, dtype=bool)
    used[t.reshape(-1)] = True
    a.euler = int(used.sum()) - a.n_edges + nf
    if a.closed and a.edge_manifold and a.vertex_manifold and a.consistent:
        g2 = 2 * a.components - a.euler
        a.genus = g2 // 2 if g2 % 2 == 0 else None


def problems_message(problems, context=""):
    head = f"{context}: invalid cage" if context else "invalid cage"
    if len(problems) == 1:
        return f"{head}: {problems[0]}"
    return f"{head}, {len(problems)} problems:\n" + "\n".join(f"  - {p}" for p in problems)


def _fmt3(x):
    return "(" + ", ".join(f"{c:.6g}" for c in x) + ")"


def report_text(a, notes=(), title="cage"):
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
            centre, scale = centre_scale(a.bbox)
            lines.append(f"bbox: min {_fmt3(a.bbox[0])}, max {_fmt3(a.bbox[1])}")
            lines.append(f"centre: {_fmt3(centre)}; scale (half bbox diagonal): {scale:.6g}")
        if a.unreferenced.size:
            lines.append(f"unreferenced vertices: {a.unreferenced.size}: [{listing(a.unreferenced)}]")
    if a.problems:
        lines.append(f"problems ({len(a.problems)}):")
        lines.extend(f"  - {p}" for p in a.problems)
    else:
        lines.append("valid: yes")
    if notes:
        lines.append("notes:")
        lines.extend(f"  - {n}" for n in notes)
    return "\n".join(lines)
