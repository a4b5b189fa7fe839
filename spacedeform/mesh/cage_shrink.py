"""Pulling an enclosing cage in: a constrained flow of its vertices down the gradient of its volume,
and edge flips that lower the volume, keeping every point at least a margin inside and the cage free
of self-intersections.

Implementation notes: ``docs/guide/implementation.md``.
"""
import time

import numpy as np

from ..geometry.normals import vertex_normals
from .queries import projected_barycentric

__all__ = ["shrink_cage"]

#: Largest move of a vertex in one step, as a fraction of the distance kept.
STEP = 0.9
#: A vertex whose move is undone tries half of it next; one whose move is kept, this much more.
GROWTH = 1.5
#: A flow ends when no vertex may move more than this fraction of the distance kept...
SMALLEST_STEP = 1e-3
#: ...or after this many steps in all, or when the time allowed is spent.
STEPS = 200
#: A step whose triangle turns by more than this (its normal's cosine below) is undone there.
LARGEST_TURN = 0.5
#: Where a point comes too close, the corners of its nearest triangle whose weight at its nearest
#: point is at least this times the largest are moved back first.
UNDO_WEIGHT = 0.5
#: A triangle whose area is below this times the square of the cage's size is undone.
SMALLEST_AREA = 1e-8
#: Rounds of edge flips (each followed by a flow), and the most points a round may look at (the
#: points that the flips might come near); a round that would look at more flips nothing.
FLIP_ROUNDS = 4
FLIP_POINTS = 200_000


def shrink_cage(vertices, triangles, points, lower, keep, *, seconds):
    """A smaller cage, of the same vertex count, that still holds every point ``keep`` inside.

    Parameters
    ----------
    vertices : (V, 3) ndarray of float64
        A cage that encloses ``points`` (winding number 1), at least ``keep`` from every one, and
        has no self-intersections; its triangles face outward.
    triangles : (F, 3) ndarray of int64
        Its triangles (closed and manifold).
    points : (n, 3) ndarray of float64
        The points to keep inside.
    lower : (n,) ndarray of float64
        A lower bound of each point's distance from the cage (exact distances will do).
    keep : float
        The distance to keep (above 0).
    seconds : float, keyword-only
        Time allowed; the cage reached when it is spent is returned.

    Returns
    -------
    vertices : (V, 3) ndarray of float64
    triangles : (F, 3) ndarray of int64
        The smaller cage: it encloses every point, at least ``keep`` from each (by libigl's
        distances), with no self-intersecting triangle pair, and has the genus of the given one.
    steps, flips : int
        How many flow steps were taken and how many edges were flipped.
    """
    deadline = time.perf_counter() + seconds
    x = np.array(vertices, dtype=np.float64)
    triangles = np.array(triangles, dtype=np.int64)
    points = np.ascontiguousarray(points, dtype=np.float64)
    lower = np.array(lower, dtype=np.float64)
    steps = flips = 0
    for round_ in range(FLIP_ROUNDS + 1):
        steps = _flow(x, triangles, points, lower, keep, deadline, steps)
        if round_ == FLIP_ROUNDS or time.perf_counter() >= deadline:
            break
        flipped = _flip(x, triangles, points, lower, keep, deadline)
        flips += flipped
        if not flipped:
            break
    return x, triangles, steps, flips


def _violations(x, triangles, near, before=None):
    """``(distance, nearest, closest, bad)`` of the points ``near`` for the cage ``x``: their
    distances, nearest triangles and nearest points (libigl's AABB queries), and the triangles that
    meet another (libigl's exact predicates), have almost no area (:data:`SMALLEST_AREA`) or turned
    by more than :data:`LARGEST_TURN` from the normals ``before`` (when given)."""
    import igl
    import igl.predicates

    distance, nearest, closest = igl.point_mesh_squared_distance(near, x, triangles)
    after = _face_normals(x, triangles)
    squared = np.einsum("ij,ij->i", after, after)      # (twice the area) squared
    bad = squared <= (SMALLEST_AREA * float(np.ptp(x, axis=0).max()) ** 2) ** 2
    if before is not None:
        bad |= np.einsum("ij,ij->i", before, after) <= LARGEST_TURN * np.sqrt(
            np.einsum("ij,ij->i", before, before) * squared)
    _, pairs, _ = igl.predicates.find_self_intersections(x, triangles)
    bad[np.asarray(pairs, dtype=np.int64).reshape(-1)] = True
    return np.sqrt(distance), nearest, closest, bad


def _flow(x, triangles, points, lower, keep, deadline, steps):
    """Move ``x`` (in place) down the volume's gradient until no vertex can move, the time is spent
    or :data:`STEPS` steps were taken in all; keep ``lower`` (in place) a lower bound of each
    point's distance. Returns the step count."""
    largest = STEP * keep
    step = np.full(len(x), largest)
    while steps < STEPS and step.max() > SMALLEST_STEP * keep and time.perf_counter() < deadline:
        steps += 1
        before = _face_normals(x, triangles)
        proposal = x - step[:, None] * vertex_normals(x, triangles)
        reach = float(step.max())
        pending = np.flatnonzero(lower < keep + reach)
        # every cage tried is within reach of the first (each vertex at x or at its proposal): the
        # points at least keep + reach from the first need no look again
        near = pending
        moving = np.ones(len(x), dtype=bool)
        while True:
            y = np.where(moving[:, None], proposal, x)
            distance, nearest, closest, bad = _violations(y, triangles, points[near], before)
            if near is pending:
                first = distance
                within = distance < keep + reach
                near, distance, nearest, closest = near[within], distance[within], nearest[within], closest[within]
            changed = moving[triangles].any(axis=1)      # the others are as in the valid cage x
            bad &= changed
            close = (distance < keep) & changed[nearest]
            if not (close.any() or bad.any()):
                break
            undo = np.zeros(len(x), dtype=bool)
            undo[triangles[bad].reshape(-1)] = True
            corners = triangles[nearest[close]]
            weights = projected_barycentric(closest[close], y[corners])
            undo[corners[(weights >= UNDO_WEIGHT * weights.max(axis=1, keepdims=True)) & moving[corners]]] = True
            if not (undo & moving).any():
                undo[corners.reshape(-1)] = True
            if not (undo & moving).any():      # only the cage before the step is sure
                moving[:] = False
                y = x.copy()
                break
            moving &= ~undo
            if time.perf_counter() >= deadline:     # no time to finish the step: undo it
                moving[:] = False
                y = x.copy()
                break
        step = np.where(moving, np.minimum(step * GROWTH, largest), step * 0.5)
        lower -= float(np.linalg.norm(y - x, axis=1).max())
        if moving.any():       # y was the last cage looked at
            lower[pending] = np.maximum(lower[pending], first - reach)
            lower[near] = distance
        x[:] = y
    return steps


def _flip(x, triangles, points, lower, keep, deadline):
    """Flip (in place) the edges of ``triangles`` whose flip lowers the enclosed volume, at most one
    per triangle, and undo those whose tetrahedron (the space the flip sweeps) holds a point, or
    whose new triangles come closer than ``keep`` to a point, meet another triangle or have almost
    no area; ``lower`` is kept a lower bound of each point's distance. Nothing is flipped when more
    than :data:`FLIP_POINTS` points would need a look, or when the ``deadline`` passes. Returns how
    many flips were kept."""
    count = len(triangles)
    face = np.repeat(np.arange(count), 3)
    k = np.tile(np.arange(3), count)
    a, b, c = triangles[face, k], triangles[face, (k + 1) % 3], triangles[face, (k + 2) % 3]
    # each edge a -> b of one triangle is b -> a of the other; pair them by the undirected key
    key = np.minimum(a, b) * len(x) + np.maximum(a, b)
    order = np.argsort(key, kind="stable")
    first, second = order[0::2], order[1::2]
    if not np.array_equal(key[first], key[second]):
        return 0
    ea, eb, ec, ed = a[first], b[first], c[first], c[second]
    f1, f2 = face[first], face[second]
    p, q, r, s = x[ea], x[eb], x[ec], x[ed]
    # new triangles (c, a, d) and (d, b, c): the volume changes by their tetrahedron's
    change = (_det(r, p, s) + _det(s, q, r) - _det(p, q, r) - _det(q, p, s)) / 6.0
    existing = set(key.tolist())
    candidates = np.flatnonzero((change < 0) & (ec != ed))
    candidates = candidates[np.argsort(change[candidates])]
    used = np.zeros(count, dtype=bool)
    chosen = []
    for e in candidates:
        new = min(ec[e], ed[e]) * len(x) + max(ec[e], ed[e])
        if used[f1[e]] or used[f2[e]] or new in existing:
            continue
        used[f1[e]] = used[f2[e]] = True
        existing.add(new)
        chosen.append(e)
    chosen = np.array(chosen, dtype=np.int64)
    old = triangles.copy()
    while len(chosen):
        triangles[:] = old
        triangles[f1[chosen]] = np.stack([ec[chosen], ea[chosen], ed[chosen]], axis=1)
        triangles[f2[chosen]] = np.stack([ed[chosen], eb[chosen], ec[chosen]], axis=1)
        tetrahedra = x[np.stack([ea[chosen], eb[chosen], ec[chosen], ed[chosen]], axis=1)]
        # a point's distance changes by at most the largest tetrahedron's diameter (its longest edge)
        reach = float(np.linalg.norm(tetrahedra[:, :, None] - tetrahedra[:, None], axis=3).max())
        pending = np.flatnonzero(lower < keep + reach)
        if len(pending) > FLIP_POINTS or time.perf_counter() >= deadline:
            break
        distance, nearest, _, bad = _violations(x, triangles, points[pending])
        bad[nearest[distance < keep]] = True
        kept = ~(bad[f1[chosen]] | bad[f2[chosen]] | _holding(points[pending], tetrahedra))
        if kept.all():
            lower -= reach
            lower[pending] = distance
            return len(chosen)
        chosen = chosen[kept]
    triangles[:] = old
    return 0


def _holding(points, tetrahedra):
    """``(t,)``: whether some of the ``points`` ``(n, 3)`` lie in (or on) each of the
    ``tetrahedra`` ``(t, 4, 3)``: the space a flip sweeps, which a point in it would cross."""
    from scipy.spatial import cKDTree

    if not len(points):
        return np.zeros(len(tetrahedra), dtype=bool)
    centre = tetrahedra.mean(axis=1)
    radius = np.linalg.norm(tetrahedra - centre[:, None], axis=2).max(axis=1)
    tree = cKDTree(points)
    holding = _inside(points[tree.query(centre)[1]], tetrahedra)   # the point nearest the centre first
    rest = np.flatnonzero(~holding)
    found = tree.query_ball_point(centre[rest], radius[rest] * (1.0 + 1e-9))
    which = np.repeat(rest, [len(f) for f in found])
    if len(which):
        holding[which[_inside(points[np.concatenate(found).astype(np.int64)], tetrahedra[which])]] = True
    return holding


def _inside(z, t):
    """``(m,)``: whether each point ``z`` ``(m, 3)`` lies in (or on) its tetrahedron ``t`` ``(m, 4, 3)``."""
    whole = _det(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0], t[:, 3] - t[:, 0])
    inside = np.ones(len(z), dtype=bool)
    for k in range(4):      # z on the side of each face that holds the opposite corner
        corners = t.copy()
        corners[:, k] = z
        part = _det(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0], corners[:, 3] - corners[:, 0])
        inside &= part * whole >= 0
    return inside


def _det(p, q, r):
    """``(m,)``: the triple products ``p · (q × r)``."""
    return np.einsum("ij,ij->i", p, np.cross(q, r))


def _face_normals(vertices, triangles):
    """``(F, 3)``: each triangle's normal, of length twice its area."""
    corners = vertices[triangles]
    return np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
