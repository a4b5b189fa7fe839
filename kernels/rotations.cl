// The local step of ARAP: for each covariance M = sum_j w_j e'_j e_j^T (3x3, row-major), the
// rotation R maximising trace(R^T M), by Horn's quaternion method ("Closed-form solution of
// absolute orientation using unit quaternions", JOSA A 1987): the unit eigenvector of the largest
// eigenvalue of a symmetric, traceless 4x4 matrix N built from M. It is a proper rotation by
// construction (the SVD's "det fix" is built in). As in Theobald's QCP ("Rapid calculation of RMSDs
// using a quaternion-based characteristic polynomial", Acta Cryst. A 2005), the eigenvalue is the
// largest root of N's characteristic polynomial x^4 - 2|M|^2 x^2 - 8 det(M) x + det(N), found by
// Newton's method from sqrt(3)|M| (above every root, so it descends monotonically onto the largest;
// exact at once for a scaled rotation, ARAP's usual case), polished by one Newton step on det(N - x I)
// itself; the eigenvector is the largest column of the adjugate of N - x I. The NumPy twin is the
// SVD of spacedeform.editing.rotations.best_rotations; they agree wherever the maximiser is unique.
//
// Build options beyond the common ones: -DNEWTON_STEPS=<most Newton steps>.

#include "prelude.cl"

// The adjugate's 2x2 minors of the symmetric 4x4 matrix (a b c d / b e f g / c f h i / d g i j):
// rows 0-1 (s) and rows 2-3 (t), as in the cofactor expansion of the determinant.
#define MINORS(a, b, c, d, e, f, g, h, i, j)                                                       \
    const REAL s0 = a * e - b * b, s1 = a * f - b * c, s2 = a * g - b * d, s3 = b * f - e * c,       \
               s4 = b * g - e * d, s5 = c * g - f * d;                                               \
    const REAL t5 = h * j - i * i, t4 = f * j - g * i, t3 = f * i - g * h, t2 = c * j - d * i,       \
               t1 = c * i - d * h, t0 = c * g - d * f;

__kernel void best_rotations(__global const REAL *covariances, __global REAL *rotations, const int n)
{
    const int item = get_global_id(0);
    if (item >= n)
        return;
    __global const REAL *m = covariances + 9 * (size_t)item;
    // Horn's S = M^T: S_ab = sum_j w_j e_a e'_b
    const REAL sxx = m[0], syx = m[1], szx = m[2], sxy = m[3], syy = m[4], szy = m[5], sxz = m[6], syz = m[7],
               szz = m[8];
    // N, symmetric: n00 n01 n02 n03 / . n11 n12 n13 / . . n22 n23 / . . . n33
    const REAL n00 = sxx + syy + szz, n01 = syz - szy, n02 = szx - sxz, n03 = sxy - syx;
    const REAL n11 = sxx - syy - szz, n12 = sxy + syx, n13 = szx + sxz;
    const REAL n22 = -sxx + syy - szz, n23 = syz + szy;
    const REAL n33 = -sxx - syy + szz;
    const REAL squared = sxx * sxx + syx * syx + szx * szx + sxy * sxy + syy * syy + szy * szy + sxz * sxz +
                         syz * syz + szz * szz;
    const REAL c2 = -2 * squared;
    const REAL c1 = -8 * (sxx * (syy * szz - szy * syz) - syx * (sxy * szz - szy * sxz) + szx * (sxy * syz - syy * sxz));
    REAL c0;
    {
        MINORS(n00, n01, n02, n03, n11, n12, n13, n22, n23, n33)
        c0 = s0 * t5 - s1 * t4 + s2 * t3 + s3 * t2 - s4 * t1 + s5 * t0;
    }
    REAL x = sqrt(3 * squared);
    for (int step = 0; step < NEWTON_STEPS; ++step) {
        const REAL f = ((x * x + c2) * x + c1) * x + c0, slope = (4 * x * x + 2 * c2) * x + c1;
        const REAL change = slope > 0 ? f / slope : (REAL)0;
        x -= change;
        if (!(change > 4 * (REAL)ROUNDING * x))
            break;
    }
    REAL a = n00 - x, e = n11 - x, h = n22 - x, j = n33 - x;
    {   // one Newton step on det(N - x I), computed directly: better conditioned than the polynomial
        MINORS(a, n01, n02, n03, e, n12, n13, h, n23, j)
        const REAL f = s0 * t5 - s1 * t4 + s2 * t3 + s3 * t2 - s4 * t1 + s5 * t0;
        const REAL slope = (4 * x * x + 2 * c2) * x + c1;
        x -= slope > 0 ? f / slope : (REAL)0;
    }
    a = n00 - x; e = n11 - x; h = n22 - x; j = n33 - x;
    MINORS(a, n01, n02, n03, e, n12, n13, h, n23, j)
    const REAL b = n01, c = n02, d = n03, f = n12, g = n13, i = n23;
    // the adjugate's columns (each an eigenvector of x when N - x I has rank 3): take the longest
    REAL qw = e * t5 - f * t4 + g * t3, qx = -b * t5 + f * t2 - g * t1, qy = b * t4 - e * t2 + g * t0,
         qz = -b * t3 + e * t1 - f * t0;
    REAL best = qw * qw + qx * qx + qy * qy + qz * qz;
    const REAL columns[3][4] = {{-b * t5 + c * t4 - d * t3, a * t5 - c * t2 + d * t1, -a * t4 + b * t2 - d * t0,
                                 a * t3 - b * t1 + c * t0},
                                {g * s5 - i * s4 + j * s3, -d * s5 + i * s2 - j * s1, d * s4 - g * s2 + j * s0,
                                 -d * s3 + g * s1 - i * s0},
                                {-f * s5 + h * s4 - i * s3, c * s5 - h * s2 + i * s1, -c * s4 + f * s2 - i * s0,
                                 c * s3 - f * s1 + h * s0}};
#pragma unroll
    for (int k = 0; k < 3; ++k) {
        const REAL length = columns[k][0] * columns[k][0] + columns[k][1] * columns[k][1] +
                            columns[k][2] * columns[k][2] + columns[k][3] * columns[k][3];
        const int longer = length > best;
        best = longer ? length : best;
        qw = longer ? columns[k][0] : qw; qx = longer ? columns[k][1] : qx;
        qy = longer ? columns[k][2] : qy; qz = longer ? columns[k][3] : qz;
    }
    if (!(best > 0)) {      // M = 0 (or no direction at all): the identity, as the SVD gives
        qw = 1; qx = 0; qy = 0; qz = 0; best = 1;
    }
    const REAL norm = rsqrt(best);
    const REAL w = qw * norm, x1 = qx * norm, y = qy * norm, z = qz * norm;
    __global REAL *r = rotations + 9 * (size_t)item;
    r[0] = 1 - 2 * (y * y + z * z);  r[1] = 2 * (x1 * y - w * z);      r[2] = 2 * (x1 * z + w * y);
    r[3] = 2 * (x1 * y + w * z);     r[4] = 1 - 2 * (x1 * x1 + z * z); r[5] = 2 * (y * z - w * x1);
    r[6] = 2 * (x1 * z - w * y);     r[7] = 2 * (y * z + w * x1);     r[8] = 1 - 2 * (x1 * x1 + y * y);
}
