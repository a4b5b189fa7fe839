"""A synthetic laser scan of a "statue" along the z axis, its cage and a posed (bent, twisted) cage.

The shape is a capsule (a cylinder of radius ``BODY_RADIUS`` around the segment
``|z| <= HALF_LENGTH`` of the z axis, with hemispherical ends) carved with relief: rings
along the length and a few dozen Gaussian bumps. It is defined implicitly,
``f(p) = capsule_distance(p) - relief(p) = 0``; samples of the plain capsule are projected
onto it by Newton steps, and the normals are ``grad f / |grad f|``.
"""
import numpy as np

__all__ = ["synthetic_scan", "scan_cage", "posed_cage", "SCAN_BOUNDS"]

BODY_RADIUS = 0.38
HALF_LENGTH = 1.8
RING_AMPLITUDE = 0.025
RING_PERIOD = 0.4
N_BUMPS = 48
BUMP_AMPLITUDE = (0.03, 0.08)
BUMP_WIDTH = (0.08, 0.18)
NORMAL_NOISE = 0.004
TANGENT_NOISE = 0.0015
OUTLIER_FRACTION = 0.001
OUTLIER_REACH = 0.06
SCANNER_DIRECTION = np.array([1.0, -0.6, 0.35]) / np.linalg.norm([1.0, -0.6, 0.35])

_MAX_RELIEF = RING_AMPLITUDE + BUMP_AMPLITUDE[1] + 6 * NORMAL_NOISE
#: every point of :func:`synthetic_scan` (outliers included) lies within this radius of the z axis
#: and within ``|z| <= SCAN_BOUNDS["half_height"]``.
SCAN_BOUNDS = {
    "radius": BODY_RADIUS + _MAX_RELIEF + OUTLIER_REACH,
    "half_height": HALF_LENGTH + BODY_RADIUS + _MAX_RELIEF + OUTLIER_REACH,
}


def _bumps():
    """Fixed bump layout (part of the shape, independent of the sampling seed)."""
    rng = np.random.default_rng(20240601)
    u = rng.random(N_BUMPS)
    theta = 2 * np.pi * rng.random(N_BUMPS)
    z = (2 * u - 1) * (HALF_LENGTH + 0.2)
    centres = np.stack([BODY_RADIUS * np.cos(theta), BODY_RADIUS * np.sin(theta), z], 1)
    amplitude = rng.uniform(*BUMP_AMPLITUDE, N_BUMPS)
    width = rng.uniform(*BUMP_WIDTH, N_BUMPS)
    return centres, amplitude, width


def _capsule(points):
    """Signed distance to the capsule and its gradient."""
    axis_z = np.clip(points[:, 2], -HALF_LENGTH, HALF_LENGTH)
    d = points.copy()
    d[:, 2] -= axis_z
    r = np.linalg.norm(d, axis=1)
    safe = np.where(r > 1e-12, r, 1.0)
    grad = d / safe[:, None]
    grad[r <= 1e-12] = (1.0, 0.0, 0.0)
    return r - BODY_RADIUS, grad


def _relief(points, bumps):
    """Relief height (outward) and its gradient: rings windowed to the body plus bumps."""
    centres, amplitude, width = bumps
    z = points[:, 2]
    k = 2 * np.pi / RING_PERIOD
    # smooth window that fades the rings out over the caps
    s = 3.0
    window = 0.5 * (np.tanh(s * (HALF_LENGTH - z)) + np.tanh(s * (HALF_LENGTH + z)))
    dwindow = 0.5 * s * (-(1 - np.tanh(s * (HALF_LENGTH - z)) ** 2) + (1 - np.tanh(s * (HALF_LENGTH + z)) ** 2))
    rings = RING_AMPLITUDE * np.cos(k * z)
    h = rings * window
    grad = np.zeros_like(points)
    grad[:, 2] = -RING_AMPLITUDE * k * np.sin(k * z) * window + rings * dwindow
    # each bump only touches points within 6 widths of it along z (beyond, exp(-18) ~ 1e-8)
    order = np.argsort(z, kind="stable")
    zs = z[order]
    starts = np.searchsorted(zs, centres[:, 2] - 6 * width)
    stops = np.searchsorted(zs, centres[:, 2] + 6 * width)
    sorted_points = points[order]
    hb = np.zeros(len(points))
    gb = np.zeros_like(points)
    for c, a, w, lo, hi in zip(centres, amplitude, width, starts, stops):
        diff = sorted_points[lo:hi] - c
        g = a * np.exp(np.einsum("ij,ij->i", diff, diff) * (-0.5 / (w * w)))
        hb[lo:hi] += g
        diff *= (g / (w * w))[:, None]
        gb[lo:hi] -= diff
    h[order] += hb
    grad[order] += gb
    return h, grad


def _implicit(points, bumps):
    f, grad = _capsule(points)
    h, dh = _relief(points, bumps)
    return f - h, grad - dh


def _project(points, bumps, steps=4):
    """Newton-project points onto the zero set of the implicit surface; returns points and unit normals."""
    p = points.copy()
    for _ in range(steps):
        f, g = _implicit(p, bumps)
        p -= (f / np.einsum("ij,ij->i", g, g))[:, None] * g
    _, g = _implicit(p, bumps)
    return p, g / np.linalg.norm(g, axis=1, keepdims=True)


def _sample_capsule(rng, n):
    """``n`` points uniform by area on the plain capsule."""
    side = 2 * np.pi * BODY_RADIUS * 2 * HALF_LENGTH
    caps = 4 * np.pi * BODY_RADIUS ** 2
    on_side = rng.random(n) < side / (side + caps)
    pts = np.empty((n, 3))
    m = int(on_side.sum())
    theta = 2 * np.pi * rng.random(m)
    pts[on_side] = np.stack(
        [BODY_RADIUS * np.cos(theta), BODY_RADIUS * np.sin(theta), rng.uniform(-HALF_LENGTH, HALF_LENGTH, m)], 1
    )
    q = n - m
    d = rng.standard_normal((q, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d *= BODY_RADIUS
    d[:, 2] += np.where(d[:, 2] >= 0, HALF_LENGTH, -HALF_LENGTH)
    pts[~on_side] = d
    return pts


def _hsv_to_rgb(h, s, v):
    i = np.floor(h * 6).astype(int) % 6
    f = h * 6 - np.floor(h * 6)
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    choices = [(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)]
    rgb = np.zeros((len(h), 3))
    for k, (r, g, b) in enumerate(choices):
        sel = i == k
        rgb[sel, 0], rgb[sel, 1], rgb[sel, 2] = r[sel], g[sel], b[sel]
    return rgb


def _colours(points):
    """Hue along the length, checker in (angle, z): bending and twisting are easy to see."""
    z = points[:, 2]
    angle = np.arctan2(points[:, 1], points[:, 0])
    zspan = HALF_LENGTH + BODY_RADIUS
    hue = np.clip((z + zspan) / (2 * zspan), 0, 1) * 0.8
    checker = (np.floor(angle / (np.pi / 4)) + np.floor(z / 0.4)).astype(int) % 2
    value = np.where(checker == 0, 1.0, 0.62)
    rgb = _hsv_to_rgb(hue, np.full_like(hue, 0.75), value)
    return np.round(rgb * 255).astype(np.uint8)


def synthetic_scan(n_points=300_000, seed=0):
    """A synthetic laser scan of a carved capsule ("statue") standing along the z axis.

    The surface (radius 0.38, about 4.4 long, rings and bumps of a few centimetres) is
    sampled with a density that follows a simulated scanner direction (faces turned towards
    it are denser), then perturbed like a real scan: Gaussian noise along the normal, small
    tangential jitter and about 0.1 % sparse outliers near the surface.

    Parameters
    ----------
    n_points : int
        Number of points returned (outliers included).
    seed : int or numpy.random.Generator
        Seed of the sampling and noise; the same seed gives the same cloud.

    Returns
    -------
    spacedeform.geometry.PointCloud
        ``points`` (n, 3) float64, unit outward ``normals`` (n, 3) float64, and attributes
        ``red``, ``green``, ``blue`` (uint8, a hue ramp along z with an angular checker),
        ``intensity`` (float64 in [0, 1], a simulated return strength) and
        ``outlier`` (bool, True for the sparse outliers).
    """
    from spacedeform.geometry import PointCloud

    if isinstance(n_points, bool) or not isinstance(n_points, (int, np.integer)) or n_points < 1:
        raise ValueError(f"n_points must be a positive integer, got {n_points!r}")
    n_points = int(n_points)
    rng = np.random.default_rng(seed)
    bumps = _bumps()

    n_out = int(round(n_points * OUTLIER_FRACTION)) if n_points >= 1000 else 0
    n_surface = n_points - n_out

    # rejection sampling by the scanner's view of the plain capsule:
    # acceptance 0.2 + 0.8 * max(0, n.d), about 0.4 on average
    kept, count = [], 0
    while count < n_surface:
        chunk = max(1024, int((n_surface - count) * 2.7) + 64)
        p = _sample_capsule(rng, chunk)
        _, capsule_normal = _capsule(p)
        facing = np.clip(capsule_normal @ SCANNER_DIRECTION, 0.0, 1.0)
        keep = rng.random(chunk) < 0.2 + 0.8 * facing
        kept.append(p[keep])
        count += int(keep.sum())
    start = np.concatenate(kept)[:n_surface]
    # first guess: push along the capsule normal by the relief, then Newton steps
    h, _ = _relief(start, bumps)
    _, capsule_normal = _capsule(start)
    points, normals = _project(start + h[:, None] * capsule_normal, bumps, steps=2)

    # scanner-like noise: along the normal, plus a little tangential jitter
    jitter = rng.normal(0.0, TANGENT_NOISE, (n_surface, 3))
    jitter -= np.einsum("ij,ij->i", jitter, normals)[:, None] * normals
    along = np.clip(rng.normal(0.0, NORMAL_NOISE, n_surface), -6 * NORMAL_NOISE, 6 * NORMAL_NOISE)
    points = points + along[:, None] * normals + jitter
    facing = np.clip(normals @ SCANNER_DIRECTION, 0.0, 1.0)
    intensity = np.clip(0.15 + 0.8 * facing + rng.normal(0, 0.03, n_surface), 0.0, 1.0)

    if n_out:
        base = rng.integers(0, n_surface, n_out)
        offset = rng.uniform(0.01, OUTLIER_REACH, n_out)
        out_points = points[base] + offset[:, None] * normals[base]
        out_normals = rng.standard_normal((n_out, 3))
        out_normals /= np.linalg.norm(out_normals, axis=1, keepdims=True)
        out_intensity = rng.uniform(0.0, 0.3, n_out)
        # scatter the outliers among the surface points, as a scanner would record them
        order = rng.permutation(n_points)
        points = np.concatenate([points, out_points])[order]
        normals = np.concatenate([normals, out_normals])[order]
        intensity = np.concatenate([intensity, out_intensity])[order]
        outlier = np.concatenate([np.zeros(n_surface, bool), np.ones(n_out, bool)])[order]
    else:
        outlier = np.zeros(n_points, bool)

    rgb = _colours(points)
    attributes = {
        "red": np.ascontiguousarray(rgb[:, 0]),
        "green": np.ascontiguousarray(rgb[:, 1]),
        "blue": np.ascontiguousarray(rgb[:, 2]),
        "intensity": intensity.astype(np.float64),
        "outlier": outlier,
    }
    return PointCloud(
        np.ascontiguousarray(points, dtype=np.float64),
        normals=np.ascontiguousarray(normals, dtype=np.float64),
        attributes=attributes,
        source=f"spacedeform.datasets.synthetic_scan(n_points={n_points}, seed={seed!r})",
    )


def scan_cage(*, rings=11, sides=8, margin=0.15):
    """A closed prism cage around :func:`synthetic_scan`, with rings along z so it can bend.

    A ``sides``-gon cross-section whose inscribed circle clears the scan by ``margin``,
    repeated on ``rings`` evenly spaced levels from below to above the scan, closed by a
    centre vertex on each end.

    Parameters
    ----------
    rings : int
        Number of cross-sections (>= 2).
    sides : int
        Number of sides of each cross-section (>= 3).
    margin : float
        Clearance between the scan (outliers included) and the cage.

    Returns
    -------
    vertices : (rings * sides + 2, 3) ndarray of float64
        Ring by ring from the bottom, then the bottom and top centre vertices.
    triangles : (2 * rings * sides, 3) ndarray of int64
        Outward-oriented, closed and manifold.
    """
    for name, value, low in (("rings", rings, 2), ("sides", sides, 3)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
            raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
    margin = float(margin)
    if not np.isfinite(margin) or margin <= 0:
        raise ValueError(f"margin must be a positive finite number, got {margin}")
    rings, sides = int(rings), int(sides)
    circumradius = (SCAN_BOUNDS["radius"] + margin) / np.cos(np.pi / sides)
    half = SCAN_BOUNDS["half_height"] + margin
    theta = 2 * np.pi * (np.arange(sides) + 0.5) / sides
    z = np.linspace(-half, half, rings)
    ring = np.stack([circumradius * np.cos(theta), circumradius * np.sin(theta)], 1)
    vertices = np.empty((rings * sides + 2, 3))
    vertices[: rings * sides, :2] = np.tile(ring, (rings, 1))
    vertices[: rings * sides, 2] = np.repeat(z, sides)
    vertices[-2] = (0.0, 0.0, -half)
    vertices[-1] = (0.0, 0.0, half)

    i = np.arange(rings - 1)[:, None]
    k = np.arange(sides)[None, :]
    a = (i * sides + k).ravel()
    b = (i * sides + (k + 1) % sides).ravel()
    c = ((i + 1) * sides + (k + 1) % sides).ravel()
    d = ((i + 1) * sides + k).ravel()
    side_tris = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    k = np.arange(sides)
    bottom = np.stack([np.full(sides, rings * sides), (k + 1) % sides, k], 1)
    top_ring = (rings - 1) * sides
    top = np.stack([np.full(sides, rings * sides + 1), top_ring + k, top_ring + (k + 1) % sides], 1)
    triangles = np.concatenate([side_tris, bottom, top]).astype(np.int64)
    return vertices, triangles


def posed_cage(vertices, *, bend=90.0, twist=60.0):
    """The cage bent and twisted along its z axis (as a pose for :func:`scan_cage`'s cage).

    Each vertex gets ``t`` in [0, 1], its height along the cage's z extent; it is first
    twisted about the z axis by ``twist * (t - 1/2)`` degrees, then the straight axis is
    wrapped onto a circular arc of the same length turning ``bend`` degrees in total towards
    +x (in the x-z plane). Both are smooth in ``t``, hence in the ring index.

    Parameters
    ----------
    vertices : (V, 3) array_like of float
        Rest cage vertices (not modified).
    bend : float
        Total bend angle of the long axis, end to end, in degrees (0 for none).
    twist : float
        Total twist angle about the long axis, end to end, in degrees (0 for none).

    Returns
    -------
    posed : (V, 3) ndarray of float64
    """
    v = np.array(vertices, dtype=np.float64, copy=True)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise ValueError(f"vertices must be a non-empty (V, 3) array, got shape {v.shape}")
    if not np.all(np.isfinite(v)):
        bad = np.flatnonzero(~np.all(np.isfinite(v), axis=1))[:10]
        raise ValueError(f"vertices has non-finite coordinates at indices {bad.tolist()}")
    bend, twist = np.radians(float(bend)), np.radians(float(twist))
    zmin, zmax = v[:, 2].min(), v[:, 2].max()
    length = zmax - zmin
    if length <= 0:
        raise ValueError("vertices have no extent along z; cannot bend or twist")
    zc = 0.5 * (zmin + zmax)
    t = (v[:, 2] - zmin) / length

    angle = twist * (t - 0.5)
    c, s = np.cos(angle), np.sin(angle)
    x = c * v[:, 0] - s * v[:, 1]
    y = s * v[:, 0] + c * v[:, 1]
    height = v[:, 2] - zc
    if abs(bend) > 1e-12:
        rho = length / bend  # radius of the arc followed by the axis
        phi = height / rho
        new_x = rho - (rho - x) * np.cos(phi)
        new_z = zc + (rho - x) * np.sin(phi)
    else:
        new_x, new_z = x, v[:, 2]
    return np.stack([new_x, y, new_z], 1)
