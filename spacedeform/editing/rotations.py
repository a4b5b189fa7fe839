"""The local step of ARAP: the rotation closest to each covariance ``S = sum_j w_j e'_j e_j^T``,
``R = U diag(1, 1, det(U V^T)) V^T`` for ``S = U Sigma V^T`` (Sorkine & Alexa 2007; the slides'
"det fix" keeps R a rotation, never a reflection)."""
import numpy as np


def best_rotations(covariances):
    """``(n, 3, 3)`` rotations maximising ``trace(R^T S)`` for each covariance ``S`` ``(n, 3, 3)``."""
    u, _, vt = np.linalg.svd(covariances)
    d = np.sign(np.linalg.det(u @ vt))
    d[d == 0] = 1.0
    u[:, :, 2] *= d[:, None]          # the smallest singular value's column (numpy sorts them down)
    return u @ vt
