"""Posing a cage by a few handles anywhere in space (the course's "combinaison de manipulateurs").

Implementation notes: ``docs/guide/implementation.md``.
"""
import numpy as np
from scipy import linalg, sparse

from ..coordinates.base import as_query_points
from ..coordinates.registry import method_named
from ..editing.arap import RigidityEnergy, alternate, check_iterations, check_targets, rigid_fit
from ..editing.laplacian import implicit_transform_matrix, one_rings
from ..editing.rotations import rotation_solver
from ..mesh.cage import as_cage
from ..mesh.operators import TET_EDGES, laplacian
from ..mesh.tetrahedralize import tetrahedralize

#: The rigidity energies of the cage in :class:`CagePoser`.
POSER_ENERGIES = ("arap", "smooth_rotations", "volume_arap", "laplacian")


class CagePoser:
    """Posed cage vertices from handle points and their targets: the handles' cage coordinates plus a
    rigidity energy of the cage (ARAP, Sorkine & Alexa 2007, on its triangles or tetrahedra; or
    Laplacian editing, Sorkine et al. 2004); user guide: :doc:`/guide/handles`.

    Parameters
    ----------
    cage : Cage or path
    handle_points : (k, 3) array_like
        Where the handles are, anywhere the method has coordinates (usually on the bound geometry).
    method : str
        A coordinate method of :data:`spacedeform.coordinates.METHODS` without face weights
        (its deformation is linear in the cage vertices): ``"mvc"``, ``"harmonic"``, ``"pmvc"``.
    energy : {"arap", "smooth_rotations", "volume_arap", "laplacian"}
    smoothness : float, optional
        The smooth-rotation term's weight (``energy="smooth_rotations"``; default 0.02).
    handle_weight : float
        How strongly the handles pull against the cage's rigidity (the energy is scale-free:
        it does not depend on the cage's size).
    dtype, device, **options
        For the handles' coordinates (float64 by default: there are few of them) and the ARAP
        local step (:mod:`spacedeform.editing.rotations`).

    Attributes
    ----------
    handle_coordinates : (k, V) ndarray of float64
    tets : TetMesh or None
        The cage's tetrahedralisation (``"volume_arap"``): its first ``V`` vertices are the cage's.
    energy_history : list of float
        The energy after each iteration of the last :meth:`solve` (all but ``"laplacian"``).
    factorizations : int
    """

    def __init__(self, cage, handle_points, *, method="mvc", energy="arap", handle_weight=100.0,
                 smoothness=None, dtype="float64", device=None, **options):
        if energy not in POSER_ENERGIES:
            raise ValueError(f"energy must be one of {POSER_ENERGIES}, not {energy!r}")
        if smoothness is not None and energy != "smooth_rotations":
            raise ValueError("smoothness applies to energy='smooth_rotations' only")
        if not (np.isfinite(handle_weight) and handle_weight > 0):
            raise ValueError(f"handle_weight must be a positive number, not {handle_weight!r}")
        self.cage = as_cage(cage)
        spec = method_named(method)
        if spec.face_weights:
            raise ValueError(f"method {method!r} has face weights: its deformation is not linear in the cage "
                             f"vertices, so it cannot pose a cage by handles (use mvc, harmonic or pmvc)")
        self.handle_points = as_query_points(handle_points, "handle_points")
        if len(self.handle_points) == 0:
            raise ValueError("handle_points must hold at least one point")
        coordinates = spec.coordinates(self.handle_points, self.cage, dtype=dtype, device=device, progress=False,
                                       **spec.check_options(options))
        if coordinates.fixed_points is not None and len(coordinates.fixed_points[0]):
            raise ValueError(f"handles {coordinates.fixed_points[0][:10].tolist()} lie outside the cage, where "
                             f"{method} coordinates leave them fixed: they cannot pull the cage")
        weights = coordinates.weights
        self.handle_coordinates = np.asarray(weights.toarray() if sparse.issparse(weights) else weights,
                                             dtype=np.float64)
        self.energy = energy
        self.handle_weight = float(handle_weight)
        vertices, triangles = self.cage.vertices, self.cage.triangles
        pull = self.handle_weight ** 2 * self.handle_coordinates.T @ self.handle_coordinates      # (V, V)
        self.tets = None
        self.rest_positions = vertices
        if energy == "volume_arap":
            self.tets = tetrahedralize(self.cage)
            self.rest_positions = self.tets.vertices
            # the volume cotangent weights have the units of a length: divided by the mean edge, the
            # energy is scale-free as the surface one is
            corners = self.tets.vertices[self.tets.tets]
            mean_edge = np.mean(np.linalg.norm(corners[:, TET_EDGES[:, 0]] - corners[:, TET_EDGES[:, 1]], axis=2))
            self.rigidity = RigidityEnergy(self.tets.vertices, self.tets.tets, energy="elements",
                                           scale=1.0 / mean_edge, local_step=rotation_solver(device, dtype))
            normal = self.rigidity.matrix.toarray()
            normal[:len(vertices), :len(vertices)] += pull
        elif energy != "laplacian":
            self.rigidity = RigidityEnergy(vertices, triangles, smoothness=smoothness,
                                           energy="spokes_and_rims" if energy == "arap" else energy,
                                           local_step=rotation_solver(device, dtype))
            normal = self.rigidity.matrix.toarray() + pull
        else:
            spread = np.linalg.svd(self.handle_points - self.handle_points.mean(axis=0), compute_uv=False)
            if len(self.handle_points) < 3 or spread[1] <= 1e-9 * spread[0]:
                raise ValueError("energy='laplacian' needs at least three handles not on one line: the "
                                 "linearised rotations leave a turn about the handles' line undetermined")
            L = laplacian(vertices, triangles)
            self.operator = (sparse.kron(L, sparse.identity(3))
                             - implicit_transform_matrix(vertices, L @ vertices, one_rings(triangles, len(vertices))))
            normal = (self.operator.T @ self.operator).toarray() + np.kron(pull, np.eye(3))
        self.factorizations = 0
        try:
            self.factor = linalg.cho_factor(normal)
        except linalg.LinAlgError:
            raise ValueError(f"the handles do not determine the cage's pose with energy={energy!r} (the "
                             f"laplacian energy needs at least three handles not on one line)") from None
        self.factorizations += 1
        self.energy_history = []

    def _handle_energy(self, positions, targets):
        residual = self.handle_coordinates @ positions - targets
        return self.handle_weight ** 2 * float(np.sum(residual * residual))

    def solve(self, targets, *, iterations=10, tolerance=None):
        """Posed cage vertices ``(V, 3)`` for the handles' ``targets`` ``(k, 3)``: from the rest cage
        moved by the rigid motion that best fits the handles to their targets (a rigid motion of the
        handles is reproduced exactly), ``iterations`` local/global steps (``"arap"``), stopping
        early below ``tolerance`` (relative energy decrease); ``"laplacian"`` is one solve."""
        targets = check_targets(targets, len(self.handle_points))
        iterations = check_iterations(iterations)
        rotation, translation = rigid_fit(self.handle_points, targets)
        if self.energy == "laplacian":   # in the rest frame of the best rigid fit, then moved by it
            pulled = self.handle_weight ** 2 * self.handle_coordinates.T @ ((targets - translation) @ rotation)
            local = linalg.cho_solve(self.factor, pulled.reshape(-1)).reshape(-1, 3)
            return local @ rotation.T + translation
        n = len(self.cage.vertices)
        pulled = np.zeros_like(self.rest_positions)
        pulled[:n] = self.handle_weight ** 2 * self.handle_coordinates.T @ targets      # (V, 3)
        start = self.rest_positions @ rotation.T + translation
        self.rigidity.start(rotation)
        self.energy_history = []
        return alternate(self.rigidity, start, lambda rhs: linalg.cho_solve(self.factor, rhs + pulled),
                         lambda positions: self._handle_energy(positions[:n], targets), iterations, tolerance,
                         self.energy_history)[:n]
