"""Normals of triangles and meshes, and point-cloud normals carried through a deformation."""
import numpy as np


def _normalized(vectors):
    length = np.linalg.norm(vectors, axis=-1, keepdims=True)
    out = np.zeros_like(vectors)
    np.divide(vectors, length, out=out, where=length > 0)
    return out


def face_normals(corners):
    """Unit normals of triangles given by their corners.

    Parameters
    ----------
    corners : (m, 3, 3) ndarray of float64

    Returns
    -------
    normals : (m, 3) ndarray of float64
        ``(b - a) x (c - a)`` normalised; zero for degenerate triangles.
    """
    c = np.asarray(corners, dtype=np.float64)
    return _normalized(np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0]))


def vertex_normals(vertices, triangles):
    """Area-weighted unit vertex normals.

    Each triangle adds its unnormalised cross product (twice its area times its unit normal)
    to its three corners; the sums are normalised. Vertices in no triangle get a zero normal.

    Parameters
    ----------
    vertices : (n, 3) ndarray of float64
    triangles : (m, 3) ndarray of int

    Returns
    -------
    normals : (n, 3) ndarray of float64
    """
    v = np.asarray(vertices, dtype=np.float64)
    t = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    cross = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
    acc = np.zeros_like(v)
    for k in range(3):
        np.add.at(acc, t[:, k], cross)
    return _normalized(acc)


def transported_normals(rest_points, new_points, rest_normals, *, k=16, chunk_size=65536):
    """Normals of a deformed point cloud, re-estimated from its deformed neighbourhoods.

    For every point, its ``k`` nearest neighbours are found in the **deformed** cloud
    (``scipy.spatial.cKDTree``). The new normal is the principal-component normal of that
    neighbourhood: the eigenvector of the smallest eigenvalue of the local covariance
    (batched ``np.linalg.eigh``). Its sign is chosen to agree with the old normal carried
    along by the local motion: the proper rotation ``R`` that best maps the rest offsets
    ``e_j = p_j - p_i`` onto the deformed offsets ``e'_j = p'_j - p'_i`` (SVD of
    ``sum_j e'_j e_j^T``, Kabsch) is applied to the old normal, and the PCA normal is flipped
    where its dot product with ``R n`` is negative. Where the neighbourhood is degenerate (all
    neighbours on a line or at one spot, or fewer than 3 points), ``R n`` itself is used.

    Work is done ``chunk_size`` points at a time so that memory stays bounded; there is no
    Python loop per point.

    Parameters
    ----------
    rest_points, new_points : (n, 3) ndarray of float64
    rest_normals : (n, 3) ndarray of float64
    k : int, optional
        Neighbourhood size (including the point itself).
    chunk_size : int, optional

    Returns
    -------
    normals : (n, 3) ndarray of float64
        Unit normals.
    """
    from scipy.spatial import cKDTree

    rest = np.asarray(rest_points, dtype=np.float64)
    new = np.asarray(new_points, dtype=np.float64)
    old_n = np.asarray(rest_normals, dtype=np.float64)
    n = new.shape[0]
    out = np.empty((n, 3), dtype=np.float64)
    if n == 0:
        return out
    k = int(max(1, min(k, n)))
    tree = cKDTree(new)
    for start in range(0, n, chunk_size):
        stop = min(n, start + chunk_size)
        if k > 1:
            _, nbr = tree.query(new[start:stop], k=k, workers=-1)
        else:
            nbr = np.arange(start, stop)[:, None]
        nbr = nbr.reshape(stop - start, k)
        e_new = new[nbr] - new[start:stop, None, :]
        e_old = rest[nbr] - rest[start:stop, None, :]
        # Local rotation (Kabsch): H = sum_j e'_j e_j^T = U S V^T, R = U diag(1, 1, d) V^T.
        h = np.matmul(e_new.transpose(0, 2, 1), e_old)
        u, _, vt = np.linalg.svd(h)
        d = np.sign(np.linalg.det(u @ vt))
        d[d == 0] = 1.0
        u[:, :, 2] *= d[:, None]
        rot = u @ vt
        carried = np.matmul(rot, old_n[start:stop, :, None])[:, :, 0]
        # PCA normal of the deformed neighbourhood.
        centred = e_new - e_new.mean(axis=1, keepdims=True)
        cov = np.matmul(centred.transpose(0, 2, 1), centred)
        evals, evecs = np.linalg.eigh(cov)
        normal = evecs[:, :, 0]
        scale = np.maximum(evals[:, 2], np.finfo(np.float64).tiny)
        degenerate = (evals[:, 1] <= 1e-12 * scale) | (k < 3)
        flip = (normal * carried).sum(axis=1) < 0
        normal[flip] *= -1.0
        normal[degenerate] = carried[degenerate]
        out[start:stop] = _normalized(normal)
    return out
