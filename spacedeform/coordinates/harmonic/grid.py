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
#: Cells of a triangle's bounding box up to which :func:`boundary_cells` tests it with others.
SMALL_BOX = 1024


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
    """(nz, ny, nx) bool: cells the closed cage surface touches (conservative overlap test: the
    separating axes of a box and a triangle, the box widened by OVERLAP_EPSILON). The cells of
    the triangles whose bounding boxes hold at most SMALL_BOX cells are tested all together (a
    loop over triangles took 0.24 s at 64^3 for 320 triangles, this 0.01-0.05 s); a larger box
    is tested alone, its triangle's axes broadcast."""
    out = np.zeros(grid.cell_shape, dtype=bool)
    corners = grid.index_coordinates(cage.vertices)[cage.triangles]          # (F, 3, 3) in grid units
    cells, eps, half = grid.cells, OVERLAP_EPSILON, 0.5 + OVERLAP_EPSILON
    lo = np.clip(np.floor(corners.min(axis=1) - eps).astype(np.int64), 0, cells - 1)
    hi = np.clip(np.floor(corners.max(axis=1) + eps).astype(np.int64), 0, cells - 1)
    edges = np.stack([corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 1],
                      corners[:, 0] - corners[:, 2]], axis=1)                 # (F, 3, 3)
    normal = np.cross(edges[:, 0], edges[:, 1])
    across = np.cross(np.eye(3)[None, :, None, :], edges[:, None, :, :])      # (F, axis, edge, 3)
    axes = np.concatenate([normal[:, None], across.reshape(len(edges), 9, 3)], axis=1)   # (F, 10, 3)
    radius = half * np.abs(axes).sum(axis=2)                                 # box projection radius
    projected = np.einsum("fcd,fad->fca", corners, axes)                     # (F, corner, axis)
    low, high = projected.min(axis=1) - radius, projected.max(axis=1) + radius
    sizes = hi - lo + 1                                                      # (F, 3): x, y, z
    counts = np.prod(sizes, axis=1)

    def mark(triangles, local):
        """Mark the cells ``local`` (row-major within each box) of ``triangles`` (one per cell, or
        one slice of length 1 broadcast) that overlap their triangle."""
        t = triangles
        sx, sy = sizes[t, 0], sizes[t, 1]
        cell = lo[t] + np.stack([local % sx, (local // sx) % sy, local // (sx * sy)], axis=1)
        if isinstance(t, slice):                                            # one triangle: its axes
            c = (cell + 0.5) @ axes[t][0].T                                  # (m, 10)
        else:
            c = np.einsum("md,mad->ma", cell + 0.5, axes[t])
        hit = cell[np.all((low[t] <= c) & (c <= high[t]), axis=1)]
        out[hit[:, 2], hit[:, 1], hit[:, 0]] = True

    small = np.flatnonzero(counts <= SMALL_BOX)
    ends = np.cumsum(counts[small])
    for chunk in np.array_split(small, max(1, int(np.ceil(ends[-1] / BLOCK))) if small.size else []):
        n = counts[chunk]
        mark(np.repeat(chunk, n), np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n))
    for t in np.flatnonzero(counts > SMALL_BOX):
        for start in range(0, counts[t], BLOCK):
            mark(slice(t, t + 1), np.arange(start, min(start + BLOCK, counts[t])))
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

