// The local step of ARAP: for each covariance M = sum_j w_j e'_j e_j^T (3x3, row-major), the
// rotation R maximising trace(R^T M), by Horn's quaternion method ("Closed-form solution of
// absolute orientation using unit quaternions", JOSA A 1987): the unit eigenvector of the largest
// eigenvalue of a symmetric, traceless 4x4 matrix N built from M. It is a proper rotation by
// construction (the SVD's "det fix" is built in). As in Theobald's QCP ("Rapid calculation of RMSDs
// using a quaternion-based characteristic polynomial", Acta Cryst. A 2005), the eigenvalue is the
// largest root of N's characteristic polynomial x^4 - 2|M|^2 x^2 - 8 det(M) x + det(N), found by
// Newton's method from sqrt(3)|M| (above every root, so it descends monotonically onto the largest;
// exact at once for a scaled rotation; 7-8 steps for ARAP's covariances on a surface, which are
// near rank 2), polished by one Newton step on det(N - x I)
// itself; the eigenvector is the largest column of the adjugate of N - x I. The NumPy twin is the
// SVD of spacedeform.editing.rotations.best_rotations; they agree wherever the maximiser is unique.
//
// Each work-item takes LANES rotations at once, one a lane of the realv vectors (PoCL does not
// vectorise the scalar code across work-items here: 4.4x slower); each lane stops its Newton steps
// where the scalar code would. Build options beyond the common ones: -DNEWTON_STEPS=<most Newton steps>.

#include "prelude.cl"

// The adjugate's 2x2 minors of the symmetric 4x4 matrix (a b c d / b e f g / c f h i / d g i j):
// rows 0-1 (s) and rows 2-3 (t), as in the cofactor expansion of the determinant.
#define MINORS(a, b, c, d, e, f, g, h, i, j)                                                       \
    const realv s0 = a * e - b * b, s1 = a * f - b * c, s2 = a * g - b * d, s3 = b * f - e * c,      \
                s4 = b * g - e * d, s5 = c * g - f * d;                                              \
    const realv t5 = h * j - i * i, t4 = f * j - g * i, t3 = f * i - g * h, t2 = c * j - d * i,      \
                t1 = c * i - d * h, t0 = c * g - d * f;

// The rotations r[0..8] (row-major entries, one rotation a lane) maximising trace(r^T m) for the
// covariances m[0..8] (row-major entries).
inline void best_rotation_lanes(const realv *m, realv *r)
{
    // Horn's S = M^T: S_ab = sum_j w_j e_a e'_b
    const realv sxx = m[0], syx = m[1], szx = m[2], sxy = m[3], syy = m[4], szy = m[5], sxz = m[6], syz = m[7],
                szz = m[8];
    // N, symmetric: n00 n01 n02 n03 / . n11 n12 n13 / . . n22 n23 / . . . n33
    const realv n00 = sxx + syy + szz, n01 = syz - szy, n02 = szx - sxz, n03 = sxy - syx;
    const realv n11 = sxx - syy - szz, n12 = sxy + syx, n13 = szx + sxz;
    const realv n22 = -sxx + syy - szz, n23 = syz + szy;
    const realv n33 = -sxx - syy + szz;
    const realv squared = sxx * sxx + syx * syx + szx * szx + sxy * sxy + syy * syy + szy * szy + sxz * sxz +
                          syz * syz + szz * szz;
    const realv c2 = (REAL)-2 * squared;
    const realv c1 = (REAL)-8 * (sxx * (syy * szz - szy * syz) - syx * (sxy * szz - szy * sxz) +
                                 szx * (sxy * syz - syy * sxz));
    realv c0;
    {
        MINORS(n00, n01, n02, n03, n11, n12, n13, n22, n23, n33)
        c0 = s0 * t5 - s1 * t4 + s2 * t3 + s3 * t2 - s4 * t1 + s5 * t0;
    }
    realv x = sqrt((REAL)3 * squared), active = (realv)(REAL)1;    // active: 1 in the lanes still stepping
    for (int step = 0; step < NEWTON_STEPS; ++step) {
        const realv f = ((x * x + c2) * x + c1) * x + c0, slope = ((REAL)4 * x * x + (REAL)2 * c2) * x + c1;
        const realv change = select((realv)(REAL)0, f / slope, slope > (REAL)0);
        x = select(x, x - change, active > (REAL)0);
        active = select((realv)(REAL)0, active, change > (REAL)(4 * ROUNDING) * x);
        if (!any(active > (REAL)0))
            break;
    }
    realv a = n00 - x, e = n11 - x, h = n22 - x, j = n33 - x;
    {   // one Newton step on det(N - x I), computed directly: better conditioned than the polynomial
        MINORS(a, n01, n02, n03, e, n12, n13, h, n23, j)
        const realv f = s0 * t5 - s1 * t4 + s2 * t3 + s3 * t2 - s4 * t1 + s5 * t0;
        const realv slope = ((REAL)4 * x * x + (REAL)2 * c2) * x + c1;
        x -= select((realv)(REAL)0, f / slope, slope > (REAL)0);
    }
    a = n00 - x; e = n11 - x; h = n22 - x; j = n33 - x;
    MINORS(a, n01, n02, n03, e, n12, n13, h, n23, j)
    const realv b = n01, c = n02, d = n03, f = n12, g = n13, i = n23;
    // the adjugate's columns (each an eigenvector of x when N - x I has rank 3): take the longest
    realv qw = e * t5 - f * t4 + g * t3, qx = -b * t5 + f * t2 - g * t1, qy = b * t4 - e * t2 + g * t0,
          qz = -b * t3 + e * t1 - f * t0;
    realv best = qw * qw + qx * qx + qy * qy + qz * qz;
    const realv columns[3][4] = {{-b * t5 + c * t4 - d * t3, a * t5 - c * t2 + d * t1, -a * t4 + b * t2 - d * t0,
                                  a * t3 - b * t1 + c * t0},
                                 {g * s5 - i * s4 + j * s3, -d * s5 + i * s2 - j * s1, d * s4 - g * s2 + j * s0,
                                  -d * s3 + g * s1 - i * s0},
                                 {-f * s5 + h * s4 - i * s3, c * s5 - h * s2 + i * s1, -c * s4 + f * s2 - i * s0,
                                  c * s3 - f * s1 + h * s0}};
#pragma unroll
    for (int k = 0; k < 3; ++k) {
        const realv length = columns[k][0] * columns[k][0] + columns[k][1] * columns[k][1] +
                             columns[k][2] * columns[k][2] + columns[k][3] * columns[k][3];
        const realv longer = select((realv)(REAL)0, (realv)(REAL)1, length > best);
        best = select(best, length, longer > (REAL)0);
        qw = select(qw, columns[k][0], longer > (REAL)0); qx = select(qx, columns[k][1], longer > (REAL)0);
        qy = select(qy, columns[k][2], longer > (REAL)0); qz = select(qz, columns[k][3], longer > (REAL)0);
    }
    // M = 0 (or no direction at all): the identity, as the SVD gives
    qw = select((realv)(REAL)1, qw, best > (REAL)0); qx = select((realv)(REAL)0, qx, best > (REAL)0);
    qy = select((realv)(REAL)0, qy, best > (REAL)0); qz = select((realv)(REAL)0, qz, best > (REAL)0);
    best = select((realv)(REAL)1, best, best > (REAL)0);
    const realv norm = rsqrt(best);
    const realv w = qw * norm, x1 = qx * norm, y = qy * norm, z = qz * norm;
    r[0] = (REAL)1 - (REAL)2 * (y * y + z * z); r[1] = (REAL)2 * (x1 * y - w * z); r[2] = (REAL)2 * (x1 * z + w * y);
    r[3] = (REAL)2 * (x1 * y + w * z); r[4] = (REAL)1 - (REAL)2 * (x1 * x1 + z * z); r[5] = (REAL)2 * (y * z - w * x1);
    r[6] = (REAL)2 * (x1 * z - w * y); r[7] = (REAL)2 * (y * z + w * x1); r[8] = (REAL)1 - (REAL)2 * (x1 * x1 + y * y);
}

// The rotations of the LANES covariances in lanes[k * LANES + l] (entry k of lane l), left in
// `lanes` in the same layout.
inline void rotate_lanes(REAL *lanes)
{
    realv m[9], r[9];
    for (int k = 0; k < 9; ++k)
        m[k] = vloadv(0, lanes + k * LANES);
    best_rotation_lanes(m, r);
    for (int k = 0; k < 9; ++k)
        vstorev(r[k], 0, lanes + k * LANES);
}

// rotate_lanes, the rotations also written to rotations[9 * (first + l) + k] for the lanes below n.
inline void store_rotations(REAL *lanes, __global REAL *rotations, const int first, const int n)
{
    rotate_lanes(lanes);
    for (int l = 0; l < LANES && first + l < n; ++l)
        for (int k = 0; k < 9; ++k)
            rotations[9 * (size_t)(first + l) + k] = lanes[k * LANES + l];
}

// The rotations of covariances (n, 3, 3), LANES a work-item.
__kernel void best_rotations(__global const REAL *covariances, __global REAL *rotations, const int n)
{
    const int first = get_global_id(0) * LANES;
    if (first >= n)
        return;
    REAL lanes[9 * LANES];
    for (int l = 0; l < LANES; ++l)
        for (int k = 0; k < 9; ++k)
            lanes[k * LANES + l] = first + l < n ? covariances[9 * (size_t)(first + l) + k] : (REAL)0;
    store_rotations(lanes, rotations, first, n);
}

// The covariance m[0..8] = sum w e (p_a - p_b)^T of rotation k over its terms term_start[k] ..
// term_start[k + 1] (edge ends (a, b), rest (w e, w)), vertices by their places in the host's order
// (positions[3 * place + axis]); returns the stretch sum w |p_a - p_b|^2.
inline REAL term_covariance(const int k, __global const int *term_start, __global const int2 *ends,
                            __global const real4 *rest, __global const REAL *positions, REAL *m)
{
    REAL stretched = 0;
    for (int i = 0; i < 9; ++i)
        m[i] = 0;
    const int last = term_start[k + 1];
    for (int t = term_start[k]; t < last; ++t) {
        const int2 end = ends[t];
        const real4 e = rest[t];
        __global const REAL *pa = positions + 3 * (size_t)end.x, *pb = positions + 3 * (size_t)end.y;
        const REAL dx = pa[0] - pb[0], dy = pa[1] - pb[1], dz = pa[2] - pb[2];
        stretched += e.w * (dx * dx + dy * dy + dz * dz);
        m[0] += e.x * dx; m[1] += e.x * dy; m[2] += e.x * dz;
        m[3] += e.y * dx; m[4] += e.y * dy; m[5] += e.y * dz;
        m[6] += e.z * dx; m[7] += e.z * dy; m[8] += e.z * dz;
    }
    return stretched;
}

// ARAP's local step fused with the covariances it needs (spacedeform.editing.rotations.LocalGlobalKernel;
// its NumPy twin is RigidityEnergy.step's sparse products with best_rotations), LANES rotations a
// work-item: for rotation k, the covariance of its terms (term_covariance), the rotation closest to
// it, and the stretch (the energy's p^T L p, summed on the host).
__kernel void arap_local_step(__global const int *term_start, __global const int2 *ends,
                              __global const real4 *rest, __global const REAL *positions,
                              __global REAL *rotations, __global REAL *stretch, const int n)
{
    const int first = get_global_id(0) * LANES;
    if (first >= n)
        return;
    REAL lanes[9 * LANES];
    for (int l = 0; l < LANES; ++l) {
        REAL m[9] = {0, 0, 0, 0, 0, 0, 0, 0, 0};
        if (first + l < n)
            stretch[first + l] = term_covariance(first + l, term_start, ends, rest, positions, m);
        for (int k = 0; k < 9; ++k)
            lanes[k * LANES + l] = m[k];
    }
    store_rotations(lanes, rotations, first, n);
}

// Every rotation (n, 3, 3) set to `rotation` (9 entries): where the smooth-rotation step starts.
__kernel void fill_rotations(__global const REAL *rotation, __global REAL *rotations, const int n)
{
    const int item = get_global_id(0);
    if (item >= n)
        return;
    for (int e = 0; e < 9; ++e)
        rotations[9 * (size_t)item + e] = rotation[e];
}

// The smooth-rotation local step (Levi & Gotsman 2015) for one colour class, the places
// begin .. end of the sweep (members[i]: the rotation in place i; no two of a class coupled), LANES
// a work-item: for place i, the covariance of its terms (stored in the sweep's order) plus the pull
// 2 sum_j c_ij R_j of its coupled rotations (the CSR row coupling_start[i] .. coupling_start[i + 1]
// of rotations and weights c, those of the classes before first, up to earlier_end[i]; read from
// `rotations`: this sweep's for the classes before, the last sweep's for those after), the closest
// rotation, written in place; its stretch; and roughness[i] = 2 sum_j c_ij |R_i - R_j|_F^2 over the
// classes before (final by then), so that the sum, once every class has run, is the smooth-rotation
// term sum_i sum_j c_ij |R_i - R_j|^2 (c symmetric). The rotations stay in the vertices' order, so
// that coupled rotations, and the right-hand side's, lie near each other in memory. The NumPy twin
// is RigidityEnergy.rotations_for's colour loop and RigidityEnergy.roughness.
__kernel void arap_smooth_local_step(__global const int *term_start, __global const int2 *ends,
                                     __global const real4 *rest, __global const REAL *positions,
                                     __global const int *coupling_start, __global const int *earlier_end,
                                     __global const int *coupling_rotation, __global const REAL *coupling_weight,
                                     __global const int *members, __global REAL *rotations,
                                     __global REAL *stretch, __global REAL *roughness, const int begin,
                                     const int end)
{
    const int first = begin + get_global_id(0) * LANES;
    if (first >= end)
        return;
    REAL lanes[9 * LANES];
    for (int l = 0; l < LANES; ++l) {
        REAL m[9] = {0, 0, 0, 0, 0, 0, 0, 0, 0};
        const int i = first + l;
        if (i < end) {
            stretch[i] = term_covariance(i, term_start, ends, rest, positions, m);
            const int last = coupling_start[i + 1];
            for (int c = coupling_start[i]; c < last; ++c) {
                const REAL pull = (REAL)2 * coupling_weight[c];
                __global const REAL *r = rotations + 9 * (size_t)coupling_rotation[c];
                for (int e = 0; e < 9; ++e)
                    m[e] += pull * r[e];
            }
        }
        for (int e = 0; e < 9; ++e)
            lanes[e * LANES + l] = m[e];
    }
    rotate_lanes(lanes);
    for (int l = 0; l < LANES && first + l < end; ++l) {
        const int i = first + l;
        __global REAL *own = rotations + 9 * (size_t)members[i];
        for (int e = 0; e < 9; ++e)
            own[e] = lanes[e * LANES + l];
        REAL sum = 0;
        const int last = earlier_end[i];
        for (int c = coupling_start[i]; c < last; ++c) {
            __global const REAL *r = rotations + 9 * (size_t)coupling_rotation[c];
            REAL squared = 0;
            for (int e = 0; e < 9; ++e) {
                const REAL d = lanes[e * LANES + l] - r[e];
                squared += d * d;
            }
            sum += coupling_weight[c] * squared;
        }
        roughness[i] = (REAL)2 * sum;
    }
}

// The global step's right-hand side from the rotations of arap_local_step: for the vertex in place
// `item` (vertex[item]), over its blocks row_start[item] .. row_start[item + 1] (a rotation k and
// the row's three coefficients c of it), rhs = sum_k c^T R_k (the rows of
// RigidityEnergy.edges_to_rotations times the rotations), written in the vertices' own order.
__kernel void arap_rhs(__global const int *row_start, __global const int *block_rotation,
                       __global const real4 *coefficients, __global const int *vertex,
                       __global const REAL *rotations, __global REAL *rhs, const int n)
{
    const int item = get_global_id(0);
    if (item >= n)
        return;
    REAL x = 0, y = 0, z = 0;
    const int last = row_start[item + 1];
    for (int k = row_start[item]; k < last; ++k) {
        const real4 c = coefficients[k];
        __global const REAL *r = rotations + 9 * (size_t)block_rotation[k];
        x += c.x * r[0] + c.y * r[3] + c.z * r[6];
        y += c.x * r[1] + c.y * r[4] + c.z * r[7];
        z += c.x * r[2] + c.y * r[5] + c.z * r[8];
    }
    __global REAL *out = rhs + 3 * (size_t)vertex[item];
    out[0] = x;
    out[1] = y;
    out[2] = z;
}
