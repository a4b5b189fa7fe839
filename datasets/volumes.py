"""Small OpenVDB volumes made with OpenVDB itself: a noise-modulated fog sphere, a level-set
sphere, a swirling velocity field, and an icosphere cage around a grid's active region.

Deterministic (for a ``seed``); each grid is small enough for tests (a few 10k voxels by default).
Needs Debian's ``python3-openvdb`` (``pyopenvdb``).
"""
import numpy as np

from .shapes import icosphere

__all__ = ["fog_sphere", "level_set_sphere", "swirl_velocity", "sample_volume", "volume_cage"]


def _vdb():
    import pyopenvdb
    return pyopenvdb


def _ball_lattice(radius, voxel_size, centre, pad):
    centre = np.asarray(centre, dtype=np.float64)
    lo = np.floor((centre - radius) / voxel_size).astype(int) - pad
    hi = np.ceil((centre + radius) / voxel_size).astype(int) + pad
    axes = [np.arange(lo[k], hi[k] + 1) for k in range(3)]
    ijk = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
    return lo, ijk * voxel_size - centre


def fog_sphere(radius=1.0, voxel_size=0.1, *, centre=(0.0, 0.0, 0.0), noise=0.35, seed=0, name="density"):
    """A fog volume: density falling smoothly from 1 at the centre to 0 at ``radius``, modulated by
    a sum of random sinusoids (amplitude ``noise``). Voxel centres at integer multiples of
    ``voxel_size`` (a uniform scale transform)."""
    vdb = _vdb()
    rng = np.random.default_rng(seed)
    lo, local = _ball_lattice(radius, voxel_size, centre, 1)
    r = np.linalg.norm(local, axis=-1) / radius
    falloff = np.clip(1.0 - r ** 2, 0.0, None) ** 2
    modulation = np.ones(r.shape)
    for _ in range(6):
        k = rng.normal(size=3) * 3.0 / radius
        modulation += noise / 3.0 * np.sin(local @ k + rng.uniform(0, 2 * np.pi))
    density = np.clip(falloff * modulation, 0.0, None).astype(np.float32)
    grid = vdb.FloatGrid(0.0)
    grid.copyFromArray(density, ijk=tuple(int(v) for v in lo), tolerance=0.0)
    grid.transform = vdb.createLinearTransform(voxelSize=voxel_size)
    grid.name = name
    grid.gridClass = vdb.GridClass.FOG_VOLUME
    grid["generator"] = "spacedeform.datasets.fog_sphere"
    grid.prune()
    return grid


def level_set_sphere(radius=1.0, voxel_size=0.1, *, centre=(0.0, 0.0, 0.0), half_width=3.0, name="surface"):
    """A narrow-band level-set sphere (OpenVDB's ``createLevelSetSphere``)."""
    vdb = _vdb()
    grid = vdb.createLevelSetSphere(radius=float(radius), center=tuple(float(c) for c in centre),
                                    voxelSize=float(voxel_size), halfWidth=float(half_width))
    grid.name = name
    return grid


def swirl_velocity(radius=1.0, voxel_size=0.1, *, centre=(0.0, 0.0, 0.0), name="vel"):
    """A vec3s velocity field in a ball: a rigid swirl about z, ``v = (-y, x, 0.2) * falloff``."""
    vdb = _vdb()
    lo, local = _ball_lattice(radius, voxel_size, centre, 1)
    r = np.linalg.norm(local, axis=-1) / radius
    falloff = np.clip(1.0 - r ** 2, 0.0, None)
    v = np.stack([-local[..., 1], local[..., 0], np.full(r.shape, 0.2 * radius)], axis=-1) * falloff[..., None]
    grid = vdb.Vec3SGrid((0.0, 0.0, 0.0))
    grid.copyFromArray(v.astype(np.float32), ijk=tuple(int(c) for c in lo), tolerance=(0.0, 0.0, 0.0))
    grid.transform = vdb.createLinearTransform(voxelSize=voxel_size)
    grid.name = name
    grid.vectorType = "contravariant relative"
    grid.prune(tolerance=(0.0, 0.0, 0.0))
    return grid


def sample_volume(radius=1.0, voxel_size=0.1):
    """A :class:`spacedeform.Volume` with the three grids above (``density``, ``surface``, ``vel``)."""
    from spacedeform.geometry import Volume

    return Volume([fog_sphere(radius, voxel_size), level_set_sphere(0.7 * radius, voxel_size),
                   swirl_velocity(radius, voxel_size)], {"creator": "spacedeform.datasets.sample_volume"})


def volume_cage(grid, subdivisions=2, *, padding=1.25):
    """An icosphere cage enclosing ``grid``'s active bounding box (world space): vertices, triangles.

    The sphere is centred on the box and scaled per axis to ``padding`` times the box's half
    diagonal along each axis (so that it encloses the box)."""
    lo, hi = (np.array(c, dtype=np.float64) for c in grid.evalActiveVoxelBoundingBox())
    corners = np.array([[x, y, z] for x in (lo[0] - 0.5, hi[0] + 0.5) for y in (lo[1] - 0.5, hi[1] + 0.5)
                        for z in (lo[2] - 0.5, hi[2] + 0.5)])
    world = np.array([grid.transform.indexToWorld(tuple(c)) for c in corners])
    wlo, whi = world.min(axis=0), world.max(axis=0)
    vertices, triangles = icosphere(subdivisions)
    # a box of half extents h lies in the ellipsoid of semi-axes sqrt(3) h; the faceted unit
    # sphere contains the ball of its faces' smallest distance to the centre (its inradius)
    v0, v1, v2 = (vertices[triangles[:, k]] for k in range(3))
    normals = np.cross(v1 - v0, v2 - v0)
    inradius = np.min(np.einsum("fd,fd->f", normals, v0) / np.linalg.norm(normals, axis=1))
    half = 0.5 * (whi - wlo) * np.sqrt(3.0) * padding / inradius
    return 0.5 * (wlo + whi) + vertices * half, triangles
