"""The deformers' sparse symmetric positive definite solves: CHOLMOD's supernodal Cholesky factor
(Chen, Davis, Hager & Rajamanickam, "Algorithm 887: CHOLMOD", ACM TOMS 2008) through the PyPI package
``cholespy`` (Nicolet et al., "Large steps in inverse rendering", SIGGRAPH Asia 2021; BSD-3-Clause,
CHOLMOD LGPL-2.1), factorised once and solved for any number of right-hand sides. On the global
step of ARAP at 40,962 vertices it solves three right-hand sides in 9 ms where SciPy's SuperLU took
22-31 ms."""
import numpy as np
from scipy import sparse

from ..backend.native import native_output_silenced


class NotPositiveDefinite(ValueError):
    """The matrix has no Cholesky factor (singular or indefinite)."""


class SparseCholesky:
    """``SparseCholesky(matrix)`` factorises a sparse symmetric positive definite ``(n, n)`` matrix;
    :meth:`solve` takes ``(n,)`` or ``(n, k)`` right-hand sides."""

    def __init__(self, matrix):
        from cholespy import CholeskySolverD, MatrixType

        matrix = sparse.coo_matrix(matrix)
        self.size = matrix.shape[0]
        try:
            with native_output_silenced():     # CHOLMOD prints its own warning before the error
                self._solver = CholeskySolverD(self.size, matrix.row.astype(np.int32), matrix.col.astype(np.int32),
                                               matrix.data.astype(np.float64), MatrixType.COO)
        except ValueError as error:
            raise NotPositiveDefinite(str(error)) from None

    def solve(self, rhs):
        """``matrix^-1 rhs``, float64 of the shape of ``rhs``."""
        rhs = np.asarray(rhs, dtype=np.float64)
        columns = np.ascontiguousarray(rhs.reshape(self.size, -1))
        out = np.empty_like(columns)
        self._solver.solve(columns, out)
        return out.reshape(rhs.shape)
