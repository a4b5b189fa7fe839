"""Newton's method for ``f(x) = y``, and the small 3x3 linear algebra it uses."""
import numpy as np

#: Newton steps with the interpolated inverse Jacobian before exact Jacobians are computed.
CHORD_STEPS = 3


def matvec(matrices, vectors):
    """``M v`` for stacks ``(n, 3, 3)`` and ``(n, 3)`` (faster than einsum or matmul for 3x3)."""
    return (matrices[:, :, 0] * vectors[:, :1] + matrices[:, :, 1] * vectors[:, 1:2]
            + matrices[:, :, 2] * vectors[:, 2:])


def _solve(jacobians, residuals):
    """Newton steps ``J^-1 r`` (zero where J is singular)."""
    step = np.zeros_like(residuals)
    det = np.linalg.det(jacobians)
    ok = np.abs(det) > 1e-300
    if ok.any():
        step[ok] = np.linalg.solve(jacobians[ok], residuals[ok][:, :, None])[:, :, 0]
    return step


def inverse(jacobians):
    """Inverses of a stack ``(n, 3, 3)`` (zero where singular)."""
    out = np.zeros_like(jacobians)
    ok = np.abs(np.linalg.det(jacobians)) > 1e-300
    out[ok] = np.linalg.inv(jacobians[ok])
    return out


def newton(fmap, targets, x, to_voxels, tolerance, iterations, jacobian_inverse=None, chord_steps=0):
    """Refine ``x`` towards ``f(x) = targets``: ``chord_steps`` steps with the given inverse Jacobians,
    then exact Newton steps. Returns ``x``, ``J`` at the last exact evaluation (NaN where
    none was made), converged mask, residual (voxels)."""
    n = len(targets)
    x = np.array(x, dtype=np.float64)
    converged = np.zeros(n, dtype=bool)
    residual = np.full(n, np.inf)
    jac = np.full((n, 3, 3), np.nan)
    active = np.arange(n)
    for iteration in range(iterations):
        if active.size == 0:
            break
        exact = iteration >= chord_steps or jacobian_inverse is None
        if exact:
            fx, j = fmap(x[active], jacobians=True)
            jac[active] = j
        else:
            fx = fmap(x[active])
        r = fx - targets[active]
        norm = np.linalg.norm(r @ to_voxels.T, axis=1)
        residual[active] = norm
        done = norm < tolerance
        converged[active[done]] = True
        keep = ~done
        if exact:
            step = _solve(j[keep], r[keep])
        else:
            step = matvec(jacobian_inverse(active[keep]), r[keep])
        # a step longer than 8 voxels is cut back (Newton far from the root)
        length = np.linalg.norm(step @ to_voxels.T, axis=1)
        step *= np.minimum(1.0, 8.0 / np.maximum(length, 1e-300))[:, None]
        x[active[keep]] -= step
        active = active[keep]
    return x, jac, converged, residual
