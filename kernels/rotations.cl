// The local step of ARAP: for each covariance M = sum_j w_j e'_j e_j^T (3x3, row-major), the
// rotation R maximising trace(R^T M), by Horn's quaternion method ("Closed-form solution of
// absolute orientation using unit quaternions", JOSA A 1987): the unit eigenvector of the largest
// eigenvalue of a symmetric 4x4 matrix built from M, found by cyclic Jacobi rotations. It is a
// proper rotation by construction (the SVD's "det fix" is built in). The NumPy twin is the SVD of
// spacedeform.editing.rotations.best_rotations; they agree wherever the maximiser is unique.
//
// Build options beyond the common ones: -DSWEEPS=<Jacobi sweeps>.

#include "prelude.cl"

__kernel void best_rotations(__global const REAL *covariances, __global REAL *rotations, const int n)
{
    const int item = get_global_id(0);
    if (item >= n)
        return;
    __global const REAL *m = covariances + 9 * (size_t)item;
    // Horn's S = M^T: S_ab = sum_j w_j e_a e'_b
    const REAL sxx = m[0], syx = m[1], szx = m[2], sxy = m[3], syy = m[4], szy = m[5], sxz = m[6], syz = m[7],
               szz = m[8];
    REAL a[4][4] = {{sxx + syy + szz, syz - szy, szx - sxz, sxy - syx},
                    {syz - szy, sxx - syy - szz, sxy + syx, szx + sxz},
                    {szx - sxz, sxy + syx, -sxx + syy - szz, syz + szy},
                    {sxy - syx, szx + sxz, syz + szy, -sxx - syy + szz}};
    REAL v[4][4] = {{1, 0, 0, 0}, {0, 1, 0, 0}, {0, 0, 1, 0}, {0, 0, 0, 1}};
    REAL scale = (REAL)0;
    for (int i = 0; i < 4; ++i)
        for (int j = 0; j < 4; ++j)
            scale = fmax(scale, fabs(a[i][j]));
    const REAL negligible = scale * (REAL)ROUNDING * (REAL)1e-3;
    for (int sweep = 0; sweep < SWEEPS; ++sweep) {
        for (int p = 0; p < 3; ++p) {
            for (int q = p + 1; q < 4; ++q) {
                const REAL apq = a[p][q];
                if (fabs(apq) <= negligible)
                    continue;
                const REAL theta = (a[q][q] - a[p][p]) / (2 * apq);
                const REAL t = copysign((REAL)1, theta) / (fabs(theta) + sqrt(theta * theta + 1));
                const REAL c = rsqrt(t * t + 1), s = t * c;
                for (int k = 0; k < 4; ++k) {          // columns p and q of A
                    const REAL akp = a[k][p], akq = a[k][q];
                    a[k][p] = c * akp - s * akq;
                    a[k][q] = s * akp + c * akq;
                }
                for (int k = 0; k < 4; ++k) {          // rows p and q of A
                    const REAL apk = a[p][k], aqk = a[q][k];
                    a[p][k] = c * apk - s * aqk;
                    a[q][k] = s * apk + c * aqk;
                }
                for (int k = 0; k < 4; ++k) {          // the eigenvectors
                    const REAL vkp = v[k][p], vkq = v[k][q];
                    v[k][p] = c * vkp - s * vkq;
                    v[k][q] = s * vkp + c * vkq;
                }
            }
        }
    }
    int best = 0;
    for (int i = 1; i < 4; ++i)
        if (a[i][i] > a[best][best])
            best = i;
    REAL w = v[0][best], x = v[1][best], y = v[2][best], z = v[3][best];
    const REAL norm = rsqrt(w * w + x * x + y * y + z * z);
    w *= norm; x *= norm; y *= norm; z *= norm;
    __global REAL *r = rotations + 9 * (size_t)item;
    r[0] = 1 - 2 * (y * y + z * z); r[1] = 2 * (x * y - w * z);     r[2] = 2 * (x * z + w * y);
    r[3] = 2 * (x * y + w * z);     r[4] = 1 - 2 * (x * x + z * z); r[5] = 2 * (y * z - w * x);
    r[6] = 2 * (x * z - w * y);     r[7] = 2 * (y * z + w * x);     r[8] = 1 - 2 * (x * x + y * y);
}
