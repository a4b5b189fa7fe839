"""The voxel grid of harmonic coordinates: placement, robust cell classification, point location
and trilinear interpolation (with its gradient).

Implementation notes: ``docs/guide/implementation.md``.
"""
import numpy as np
from scipy import sparse

from ...mesh.queries import closest_cage_points, winding_numbers
from ...tolerances import INSIDE_SLACK

#: Cells of margin around the cage's bounding box.
MARGIN = 2
#: Each axis' cell count is a multiple of this (three coarse multigrid levels at least).
ALIGN = 8
#: Cell labels.
EXTERIOR, BOUNDARY, INTERIOR = 0, 1, 2
#: Node label of a Dirichlet node (the nodes solved for are the solver's ``laplace.UNKNOWN``).
FIXED = 1
#: Enlargement of each cell in the overlap test, in cells.
OVERLAP_EPSILON = 1e-6
#: Candidate cells per block of the overlap test.
BLOCK = 1 << 20


class Grid:
    """Placement of the grid: ``origin`` (node (0, 0, 0)), ``spacing`` and ``cells`` (x, y, z).

    Node (i, j, k) is at ``origin + spacing * (i, j, k)``; node arrays are (nz, ny, nx) in C
    order, so the flat index of node (i, j, k) is ``(k * ny + j) * nx + i``.
    """

    def __init__(self, origin, spacing, cells):
        self.origin = np.asarray(origin, dtype=np.float64)
        self.spacing = float(spacing)
        self.cells = np.asarray(cells, dtype=np.int64)

    @classmethod
    def around(cls, cage, resolution):
        if not isinstance(resolution, (int, np.integer)) or resolution < 4:
            raise ValueError(f"resolution must be an integer of at least 4, not {resolution!r}")
        used = np.unique(cage.triangles)
        lo, hi = cage.vertices[used].min(axis=0), cage.vertices[used].max(axis=0)
        extent = hi - lo
        h = extent.max() / resolution
        centre = 0.5 * (lo + hi)
        needed = np.ceil(extent / h - 1e-9).astype(np.int64) + 2 * MARGIN
        cells = -(-needed // ALIGN) * ALIGN
        return cls(centre - 0.5 * h * cells, h, cells)

    @property
    def node_shape(self):
        """(nz, ny, nx)."""
        return tuple(int(c) + 1 for c in self.cells[::-1])

    @property
    def cell_shape(self):
        return tuple(int(c) for c in self.cells[::-1])

    @property
    def n_nodes(self):
        return int(np.prod(self.node_shape))

    def index_coordinates(self, points):
        """Points in grid units: node (i, j, k) is at (i, j, k)."""
        return (np.asarray(points, dtype=np.float64) - self.origin) / self.spacing

    def node_positions(self, flat_indices):
        nz, ny, nx = self.node_shape
        k, rest = np.divmod(np.asarray(flat_indices, dtype=np.int64), ny * nx)
        j, i = np.divmod(rest, nx)
        return self.origin + self.spacing * np.stack([i, j, k], axis=1).astype(np.float64)

    def to_dict(self):
        return {"origin": self.origin.tolist(), "spacing": self.spacing, "cells": self.cells.tolist()}


def boundary_cells(grid, cage):
    """(nz, ny, nx) bool: cells the closed cage surface touches (conservative overlap test)."""
    out = np.zeros(grid.cell_shape, dtype=bool)
    q = grid.index_coordinates(cage.vertices)
    cells = grid.cells
    eps = OVERLAP_EPSILON
    half = 0.5 + eps
    for tri in cage.triangles:
        v = q[tri]                                            # (3, 3) corners in grid units
        lo = np.clip(np.floor(v.min(axis=0) - eps).astype(np.int64), 0, cells - 1)
        hi = np.clip(np.floor(v.max(axis=0) + eps).astype(np.int64), 0, cells - 1)
        edges = np.array([v[1] - v[0], v[2] - v[1], v[0] - v[2]])
        normal = np.cross(edges[0], edges[1])
        axes = [normal] + [np.cross(np.eye(3)[a], e) for a in range(3) for e in edges]
        axes = np.array(axes)                                 # (10, 3)
        radius = half * np.abs(axes).sum(axis=1)              # box projection radius per axis
        projected = v @ axes.T                                # (3 corners, 10 axes)
        pmin, pmax = projected.min(axis=0), projected.max(axis=0)
        ranges = [np.arange(lo[d], hi[d] + 1) for d in range(3)]
        # chunk along z so that the candidate block stays small
        per_slice = len(ranges[0]) * len(ranges[1])
        step = max(1, BLOCK // max(per_slice, 1))
        for z0 in range(0, len(ranges[2]), step):
            zs = ranges[2][z0:z0 + step]
            cz, cy, cx = np.meshgrid(zs, ranges[1], ranges[0], indexing="ij")
            centres = np.stack([cx, cy, cz], axis=-1).reshape(-1, 3) + 0.5
            c = centres @ axes.T                              # (m, 10)
            overlap = np.all((pmin[None] - c <= radius[None]) & (pmax[None] - c >= -radius[None]), axis=1)
            hit = overlap.reshape(cz.shape)
            out[zs[0]:zs[-1] + 1, lo[1]:hi[1] + 1, lo[0]:hi[0] + 1] |= hit
    return out


def classify_cells(grid, cage):
    """(nz, ny, nx) uint8 cell labels: EXTERIOR, BOUNDARY or INTERIOR."""
    from scipy import ndimage  # 0.1 s: imported by the first harmonic bind, not with spacedeform

    boundary = boundary_cells(grid, cage)
    labels, count = ndimage.label(~boundary)                  # 6-connected components
    border = np.zeros_like(boundary)
    border[[0, -1], :, :] = border[:, [0, -1], :] = border[:, :, [0, -1]] = True
    outside_labels = np.unique(labels[border & ~boundary])
    exterior = np.isin(labels, outside_labels) & ~boundary
    out = np.full(boundary.shape, INTERIOR, dtype=np.uint8)
    out[exterior] = EXTERIOR
    out[boundary] = BOUNDARY
    return out


def locate(grid, points):
    """Cell of each point as (nz, ny, nx) indices, its fractional position, and whether it is on
    the grid at all. Points on the far face of the last cell belong to that cell."""
    q = grid.index_coordinates(points)
    cell = np.floor(q).astype(np.int64)
    on_grid = np.all((q >= 0) & (q <= grid.cells), axis=1)
    cell = np.clip(cell, 0, grid.cells - 1)
    return cell, q - cell, on_grid


def points_inside(grid, cell_labels, points, cage):
    """Which points lie inside the cage (or within INSIDE_SLACK cage sizes of its surface).

    Points in interior cells are inside and points off the grid or in exterior cells outside,
    from the classification alone; points in boundary cells get an exact test (generalized
    winding number above one half, or on the surface).
    """
    cell, _, on_grid = locate(grid, points)
    label = np.where(on_grid, cell_labels[cell[:, 2], cell[:, 1], cell[:, 0]], EXTERIOR)
    inside = label == INTERIOR
    near = np.flatnonzero(label == BOUNDARY)
    if near.size:
        p = points[near]
        exact = winding_numbers(p, cage) > 0.5
        undecided = np.flatnonzero(~exact)
        if undecided.size:
            exact[undecided] = closest_cage_points(p[undecided], cage)[2] <= INSIDE_SLACK * cage.scale
        inside[near] = exact
    return inside


def interpolation_matrices(grid, points, *, gradients=False):
    """Trilinear interpolation ``T`` (n, nodes) at ``points`` (CSR, 8 entries a row) and, with
    ``gradients``, its derivatives d/dx, d/dy, d/dz in world units."""
    cell, f, _ = locate(grid, points)
    nz, ny, nx = grid.node_shape
    n = len(points)
    rows = np.repeat(np.arange(n), 8)
    columns, values = [], []
    derivative = [[], [], []]
    for dz in (0, 1):
        for dy in (0, 1):
            for dx in (0, 1):
                offset = np.array([dx, dy, dz])
                node = ((cell[:, 2] + dz) * ny + cell[:, 1] + dy) * nx + cell[:, 0] + dx
                factors = np.where(offset == 1, f, 1 - f)       # (n, 3)
                columns.append(node)
                values.append(factors.prod(axis=1))
                if gradients:
                    for axis in range(3):
                        others = np.prod(np.delete(factors, axis, axis=1), axis=1)
                        sign = 1.0 if offset[axis] else -1.0
                        derivative[axis].append(sign * others / grid.spacing)
    columns = np.stack(columns, axis=1).ravel()

    def matrix(parts):
        return sparse.csr_matrix((np.stack(parts, axis=1).ravel(), (rows, columns)),
                                 shape=(n, grid.n_nodes))

    T = matrix(values)
    return (T, [matrix(d) for d in derivative]) if gradients else (T, None)

