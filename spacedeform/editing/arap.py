"""As-rigid-as-possible surface deformation (Sorkine & Alexa, "As-rigid-as-possible surface
modeling", SGP 2007): a few handle vertices are placed, the others follow as rigidly as possible.

Implementation notes: ``docs/guide/implementation.md``.
"""
import numpy as np
from scipy import sparse

from ..geometry.tets import TetMesh
from ..mesh.operators import cell_edges, half_edge_weights, incidence, mesh_arrays, tet_edge_weights
from .cholesky import NotPositiveDefinite, SparseCholesky
from .rotations import LocalGlobalKernel, RotationKernel, best_rotations, rotation_solver

#: The rigidity energies of :class:`ARAP`.
ENERGIES = ("spokes", "spokes_and_rims", "elements", "smooth_rotations")
#: Default weight of the smooth-rotation term (times the surface area).
SMOOTHNESS = 0.02


def greedy_colours(adjacency):
    """``(V,)`` colour of each vertex such that no edge of ``adjacency`` (CSR) joins two of a colour."""
    colour = [-1] * adjacency.shape[0]
    indptr, indices = adjacency.indptr.tolist(), adjacency.indices.tolist()
    for vertex in np.argsort(-np.diff(adjacency.indptr), kind="stable").tolist():
        taken = {colour[j] for j in indices[indptr[vertex]:indptr[vertex + 1]]}
        colour[vertex] = next(c for c in range(len(taken) + 1) if c not in taken)
    return np.array(colour, dtype=np.int64)


def handle_indices(handles, n_vertices):
    """``handles`` as sorted-free ``(k,)`` int64 vertex indices, refusing none, duplicates and
    indices out of range (naming them)."""
    indices = np.asarray(handles)
    if indices.ndim != 1 or indices.size == 0 or indices.dtype.kind not in "iu":
        raise ValueError(f"handles must be a non-empty sequence of vertex indices, got {indices.dtype} "
                         f"{indices.shape}")
    indices = indices.astype(np.int64)
    out = np.flatnonzero((indices < 0) | (indices >= n_vertices))
    if out.size:
        raise ValueError(f"handles {indices[out][:10].tolist()} (rows {out[:10].tolist()}) are not vertices "
                         f"of the mesh, which has {n_vertices}")
    values, counts = np.unique(indices, return_counts=True)
    if (counts > 1).any():
        raise ValueError(f"handles repeat vertices {values[counts > 1][:10].tolist()}")
    return indices


def check_targets(targets, count):
    """``targets`` as a ``(count, 3)`` float64 array of finite positions, else a ValueError."""
    targets = np.asarray(targets, dtype=np.float64)
    if targets.shape != (count, 3):
        raise ValueError(f"targets must have shape ({count}, 3), one per handle, got {targets.shape}")
    bad = np.flatnonzero(~np.isfinite(targets).all(axis=1))
    if bad.size:
        raise ValueError(f"targets of handles {bad[:10].tolist()} are not finite")
    return targets


class PoissonSystem:
    """The global step ``L p = b`` with some vertices fixed: ``L`` restricted to the free vertices,
    factorised once (sparse Cholesky, :mod:`spacedeform.editing.cholesky`); ``solve`` gives every
    vertex's position."""

    def __init__(self, matrix, fixed):
        n = matrix.shape[0]
        self.fixed = np.asarray(fixed, dtype=np.int64)
        self.free = np.setdiff1d(np.arange(n), self.fixed)
        matrix = sparse.csr_matrix(matrix)
        self.free_free = matrix[self.free][:, self.free].tocsc()
        self.free_fixed = matrix[self.free][:, self.fixed].tocsr()
        self.unstack = np.argsort(np.concatenate([self.free, self.fixed]))   # free then fixed -> vertex order
        self.factorizations = 0
        self.factor = self._factorise()

    def _factorise(self):
        """The Cholesky factor of the free vertices' block, counted in :attr:`factorizations`."""
        try:
            factor = SparseCholesky(self.free_free)
        except NotPositiveDefinite as error:   # singular: a vertex held by no positive weight
            raise ValueError(f"the deformation is undetermined: its matrix is singular ({error}); a vertex "
                             f"or part of the mesh has only zero weights (clamped cotangents): try "
                             f"weights='uniform'") from None
        self.factorizations += 1
        return factor

    def solve(self, rhs, fixed_values):
        """Positions ``(n, 3)``: the fixed vertices at ``fixed_values``, the free ones solving the system."""
        # np.take rather than fancy indexing: 4x faster on rows of three (0.2 against 0.8 ms at 41k)
        free = self.factor.solve(np.take(rhs, self.free, axis=0) - self.free_fixed @ fixed_values)
        return np.take(np.concatenate([free, fixed_values]), self.unstack, axis=0)


def rigid_fit(rest, targets):
    """The rotation and translation that best map the points ``rest`` onto ``targets`` (Kabsch);
    a translation alone where the rest points do not span a plane (fewer than three, collinear)."""
    centre, target_centre = rest.mean(axis=0), targets.mean(axis=0)
    spread = np.linalg.svd(rest - centre, compute_uv=False)
    if len(rest) < 3 or spread[1] <= 1e-9 * spread[0]:
        return np.eye(3), target_centre - centre
    rotation = best_rotations(((targets - target_centre).T @ (rest - centre))[None])[0]
    return rotation, target_centre - centre @ rotation.T


def check_components(cells, n_vertices, held):
    """Every connected component of the mesh (triangles or tetrahedra) must hold a handle, else its
    position is undetermined."""
    from scipy.sparse.csgraph import connected_components  # 0.08 s: not imported with spacedeform

    edges = cell_edges(cells).reshape(-1, 2)
    graph = sparse.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n_vertices, n_vertices))
    _, label = connected_components(graph, directed=False)
    used = np.unique(cells)
    loose = np.setdiff1d(np.unique(label[used]), label[held])
    if loose.size:
        first = [int(np.flatnonzero(label == c)[0]) for c in loose[:10]]
        raise ValueError(f"{loose.size} parts of the mesh hold no handle and would be undetermined "
                         f"(their first vertices: {first}): add a handle to each")


class RigidityEnergy:
    """The ARAP energy of a triangle or tetrahedral mesh as weighted edge terms
    ``w ||(p_a - p_b) - R_r (rest_a - rest_b)||^2`` (docs/guide/implementation.md): the local step
    (:meth:`rotations`), the global step's matrix ``D^T W D`` (:attr:`matrix`, the same for every
    pose) and right-hand side (:meth:`rhs`), and the energy. ``cells`` are triangles ``(F, 3)`` or
    tetrahedra ``(T, 4)``; the latter take ``energy="elements"`` only (volume ARAP: one rotation
    per tetrahedron, its six edges with the volume cotangent weights). ``scale`` multiplies every
    term's weight. ``local_step`` takes the covariances to the rotations (:mod:`.rotations`); a
    float64 :class:`~.rotations.RotationKernel` gets the whole of :meth:`step` on its device
    (:class:`~.rotations.LocalGlobalKernel`, the smooth-rotation term's colour classes included)."""

    def __init__(self, vertices, cells, *, energy="spokes", weights="cotangent", smoothness=None,
                 scale=1.0, local_step=best_rotations):
        if energy not in ENERGIES:
            raise ValueError(f"energy must be one of {ENERGIES}, not {energy!r}")
        if smoothness is not None and energy != "smooth_rotations":
            raise ValueError("smoothness applies to energy='smooth_rotations' only")
        tetrahedral = cells.shape[1] == 4
        if tetrahedral and energy != "elements":
            raise ValueError(f"a tetrahedral mesh takes energy='elements' (one rotation per tetrahedron), "
                             f"not {energy!r}")
        n, F = len(vertices), len(cells)
        w = (tet_edge_weights if tetrahedral else half_edge_weights)(vertices, cells, weights)   # (F, 3 or 6)
        edges = cell_edges(cells)                                                         # (F, 3 or 6, 2)
        if energy in ("spokes", "smooth_rotations"):       # each edge in the rotations of its two ends
            owner = np.concatenate([edges[..., 0].reshape(-1), edges[..., 1].reshape(-1)])
            term_edges = np.concatenate([edges.reshape(-1, 2)] * 2)
            term_weights = np.concatenate([w.reshape(-1)] * 2)
            self.n_rotations = n
        elif energy == "spokes_and_rims":   # each edge of a triangle in the rotations of its 3 corners
            owner = np.tile(cells, (1, 3)).reshape(-1)
            term_edges = np.repeat(edges, 3, axis=1).reshape(-1, 2)
            term_weights = np.repeat(w, 3, axis=1).reshape(-1)
            self.n_rotations = n
        else:                        # each edge of a cell in the cell's rotation
            owner = np.repeat(np.arange(F), edges.shape[1])
            term_edges = edges.reshape(-1, 2)
            term_weights = w.reshape(-1)
            self.n_rotations = F
        keep = term_weights > 0
        owner, term_edges, term_weights = owner[keep], term_edges[keep], scale * term_weights[keep]
        difference = incidence(term_edges, n)                        # (terms, V): p_a - p_b
        rest_edges = difference @ vertices                           # (terms, 3)
        self.matrix = (difference.T @ sparse.diags(term_weights) @ difference).tocsr()
        # C (V, 3R): C[v, 3 r + y] = sum over r's terms (a, b) of +-w e_y (+ at a, - at b), so that
        # the covariances are C^T p and the global step's right-hand side is C R (one product each)
        rows = np.concatenate([term_edges[:, 0], term_edges[:, 1]])
        weighted = term_weights[:, None] * rest_edges
        self.edges_to_rotations = sparse.csr_matrix(
            (np.concatenate([weighted, -weighted]).reshape(-1),
             (np.repeat(rows, 3), (3 * np.concatenate([owner, owner])[:, None] + np.arange(3)).reshape(-1))),
            shape=(n, 3 * self.n_rotations))
        self.edges_to_rotations.sum_duplicates()
        self.rest_energy = float(np.dot(term_weights, np.einsum("ti,ti->t", rest_edges, rest_edges)))
        self.local_step = local_step
        self.kernel = None
        self.coupling, colour = None, None
        if energy == "smooth_rotations":
            smoothness = SMOOTHNESS if smoothness is None else float(smoothness)
            if not (np.isfinite(smoothness) and smoothness >= 0):
                raise ValueError(f"smoothness must be a non-negative number, not {smoothness!r}")
            corners = vertices[cells]
            area = 0.5 * np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]),
                                        axis=1).sum()
            # w_ij of each vertex pair (the sum over the edge's triangles), times smoothness * area
            pairs = edges.reshape(-1, 2)
            coupling = sparse.coo_matrix((np.concatenate([w.reshape(-1)] * 2),
                                          (np.concatenate([pairs[:, 0], pairs[:, 1]]),
                                           np.concatenate([pairs[:, 1], pairs[:, 0]]))), shape=(n, n)).tocsr()
            coupling.sum_duplicates()
            coupling.eliminate_zeros()      # pairs of zero weight (clamped cotangents) are not coupled
            self.coupling = smoothness * area * coupling
            self.coupling_pairs = self.coupling.tocoo()
            colour = greedy_colours(coupling)
            self.colours = [np.flatnonzero(colour == c) for c in range(colour.max() + 1)]
            self.colour_coupling = [self.coupling[members] for members in self.colours]
            self._previous = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
        if isinstance(local_step, RotationKernel) and local_step.dtype == "float64":
            self.kernel = LocalGlobalKernel(local_step.engine, owner, term_edges, rest_edges, term_weights,
                                            self.edges_to_rotations, self.coupling, colour)

    @property
    def previous(self):
        """``(V, 3, 3)`` the smooth-rotation term's last rotations, transposed (``R_r^T``), where
        its local step starts from: on the device of :attr:`kernel` where there is one."""
        return self._previous if self.kernel is None else self.kernel.read_rotations()

    @previous.setter
    def previous(self, rotations):
        if self.kernel is None:
            self._previous = rotations
        else:
            self.kernel.write_rotations(rotations)

    def start(self, rotation):
        """Before a solve: the smooth-rotation term's rotations all set to ``rotation`` (the start's)."""
        if self.coupling is None:
            return
        if self.kernel is None:
            self._previous = np.broadcast_to(rotation.T, (self.n_rotations, 3, 3)).copy()
        else:
            self.kernel.fill_rotations(rotation.T)

    def rotations(self, positions):
        """The local step: ``(R, 3, 3)`` rotations minimising the energy for ``positions`` (with the
        smooth-rotation term, one colour class after another from the last rotations)."""
        return self.rotations_for(self.covariances(positions)).transpose(0, 2, 1)

    def rotations_for(self, covariance):
        """The local step from the transposed covariances of :meth:`covariances`: the transposed
        rotations ``R_r^T`` (the rotation closest to ``S^T`` is ``R^T``), as :meth:`rhs` takes them."""
        if self.coupling is None:
            return self.local_step(covariance)
        rotations = self.previous.copy()
        for members, coupling in zip(self.colours, self.colour_coupling):
            pull = (coupling @ rotations.reshape(-1, 9)).reshape(-1, 3, 3)
            rotations[members] = self.local_step(covariance[members] + 2.0 * pull)
        self.previous = rotations
        return rotations

    def covariances(self, positions):
        """``(R, 3, 3)`` contiguous, the transposes ``S_r^T`` of the covariances ``S_r = sum w (p_a -
        p_b) (rest_a - rest_b)^T`` over each rotation's terms: in this layout the local step and the
        right-hand side need no transposed copies (2-3 MB each an iteration at 41k vertices)."""
        return (self.edges_to_rotations.T @ positions).reshape(-1, 3, 3)

    def rhs(self, rotations):
        """The global step's right-hand side ``D^T W (R e)`` ``(V, 3)`` for the transposed rotations
        ``R_r^T`` of :meth:`rotations_for`."""
        return self.edges_to_rotations @ rotations.reshape(-1, 3)

    def step(self, positions, rotate=True):
        """The local step for ``positions`` ``(V, 3)`` and what the energy and the next global step
        need: ``(rhs, stretch, roughness)``, the right-hand side ``(V, 3)`` of the rotations (None
        without ``rotate``: then no rotation is computed), ``sum w ||p_a - p_b||^2`` (``p^T L p``)
        and the smooth-rotation term of the rotations (0 without one). With ``rotate``, on the
        device of :attr:`kernel` where there is one; these sparse products are its NumPy twin."""
        if self.kernel is not None and rotate:
            return self.kernel(positions)
        stretch = float(np.einsum("vi,vi->", positions, self.matrix @ positions))
        if not rotate:
            return None, stretch, 0.0
        rotations = self.rotations_for(self.covariances(positions))
        return self.rhs(rotations), stretch, self.roughness(rotations)

    def roughness(self, rotations):
        """The smooth-rotation term ``smoothness A sum_i sum_j w_ij ||R_i - R_j||_F^2`` (0 without one)."""
        if self.coupling is None:
            return 0.0
        pairs = self.coupling_pairs
        difference = rotations[pairs.row] - rotations[pairs.col]
        return float(np.dot(pairs.data, np.einsum("nij,nij->n", difference, difference)))


def check_iterations(iterations):
    if isinstance(iterations, bool) or not isinstance(iterations, (int, np.integer)) or iterations < 1:
        raise ValueError(f"iterations must be a positive integer, not {iterations!r}")
    return int(iterations)


def alternate(rigidity, positions, global_step, extra_energy, iterations, tolerance, history):
    """The local/global alternation from ``positions``: rotations, then ``global_step(rhs)`` for the
    positions; appends the energy ``sum w ||(p_a - p_b) - R (rest_a - rest_b)||^2`` (plus the
    smooth-rotation term) ``+ extra_energy(positions)`` to ``history`` after each iteration, and
    stops early below ``tolerance`` (relative decrease). Returns the positions. The energy is
    ``p^T L p - 2 p . rhs + sum w ||rest_a - rest_b||^2`` (``p . rhs = sum_r trace(R_r^T S_r)``),
    its ``p^T L p`` from the next local step (:meth:`RigidityEnergy.step`), which runs once per
    iteration."""
    rhs, _, roughness = rigidity.step(positions)
    for iteration in range(iterations):
        positions = global_step(rhs)
        turned = float(np.einsum("vi,vi->", positions, rhs))
        next_rhs, stretch, next_roughness = rigidity.step(positions, rotate=iteration + 1 < iterations)
        energy = max(stretch - 2.0 * turned + rigidity.rest_energy, 0.0) + roughness + extra_energy(positions)
        previous = history[-1] if history else None
        history.append(energy)
        if tolerance is not None and previous is not None and previous - energy <= tolerance * previous:
            break
        rhs, roughness = next_rhs, next_roughness
    return positions


class ARAP:
    """As-rigid-as-possible deformation of a mesh driven by handle vertices (Sorkine & Alexa, SGP 2007;
    ``"smooth_rotations"``: Levi & Gotsman, "Smooth rotation enhanced as-rigid-as-possible mesh
    animation", TVCG 2015; user guide: :doc:`/guide/handles`).

    Parameters
    ----------
    mesh : TriangleMesh, Cage, (vertices, triangles) or TetMesh
        Closed or open, several components allowed (each must hold a handle); degenerate triangles
        are refused by index. A :class:`~spacedeform.TetMesh` gets volume ARAP (``energy="elements"``,
        one rotation per tetrahedron).
    handles : (k,) sequence of int
        The vertices placed by :meth:`solve`.
    energy : {"spokes", "spokes_and_rims", "elements", "smooth_rotations"}
    weights : {"cotangent", "uniform"}
        Edge weights: half cotangents clamped at zero (:mod:`spacedeform.mesh.operators`), or one.
    smoothness : float, optional
        The weight of the smooth-rotation term (``energy="smooth_rotations"``; default 0.02).
    device, dtype
        Where the local step runs (:mod:`spacedeform.editing.rotations`): an OpenCL device (the
        default one, as for the coordinates) in ``dtype``, or ``"numpy"`` for the SVD twin.

    Attributes
    ----------
    energy_history : list of float
        The energy after each iteration of the last :meth:`solve`.
    factorizations : int
        How many times the global matrix was factorised (once, at construction).
    """

    def __init__(self, mesh, handles, *, energy="spokes", weights="cotangent", smoothness=None, device=None,
                 dtype="float64"):
        if isinstance(mesh, TetMesh):
            self.vertices, self.cells = mesh.vertices, mesh.tets
        else:
            self.vertices, self.cells = mesh_arrays(mesh)
        self.energy = energy
        n = len(self.vertices)
        self.handles = handle_indices(handles, n)
        self.rigidity = RigidityEnergy(self.vertices, self.cells, energy=energy, weights=weights,
                                       smoothness=smoothness, local_step=rotation_solver(device, dtype))
        check_components(self.cells, n, self.handles)
        self.unreferenced = np.setdiff1d(np.arange(n), self.cells)   # no edge holds them: they stay
        self.system = PoissonSystem(self.rigidity.matrix, np.concatenate([self.handles, self.unreferenced]))
        self.energy_history = []

    @property
    def factorizations(self):
        return self.system.factorizations

    def solve(self, targets, *, iterations=10, tolerance=None, initial=None):
        """Positions ``(V, 3)`` with the handles at ``targets`` ``(k, 3)``, after at most
        ``iterations`` local/global steps from ``initial`` (default: the rest shape moved by the
        rigid motion that best fits the handles' rest positions to their targets, so that a rigid
        motion of the handles is reproduced at once); the handles are put at their targets first.
        Stops early when an iteration lowers the energy by less than ``tolerance`` times its value.
        The energies are in :attr:`energy_history`."""
        targets = check_targets(targets, len(self.handles))
        iterations = check_iterations(iterations)
        if initial is None:
            rotation, translation = rigid_fit(self.vertices[self.handles], targets)
            positions = self.vertices @ rotation.T + translation
        else:
            rotation, positions = np.eye(3), np.array(initial, dtype=np.float64)
        self.rigidity.start(rotation)
        if positions.shape != self.vertices.shape or not np.isfinite(positions).all():
            raise ValueError(f"initial must be a finite ({len(self.vertices)}, 3) array, got {positions.shape}")
        positions[self.handles] = targets
        fixed_values = np.concatenate([targets, self.vertices[self.unreferenced]])
        self.energy_history = []
        return alternate(self.rigidity, positions, lambda rhs: self.system.solve(rhs, fixed_values),
                         lambda _: 0.0, iterations, tolerance, self.energy_history)
