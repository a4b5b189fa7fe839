// Mean value coordinates of points with respect to a closed triangle cage.
// Ju, Schaefer, Warren, "Mean value coordinates for closed triangular meshes", SIGGRAPH 2005.
//
// Build options: -DREAL=float|double -DLANES=<vector width>.
// One work-item evaluates LANES consecutive points held as explicit vectors (realv), so every
// arithmetic operation works on LANES points at once and every weight load/store is contiguous.
// Weights are stored vertex-major: weights[v * weight_stride + column_offset + point]. The
// positions kernels store no weights: each triangle's three weights times the posed cage's offsets
// are summed in registers, and the deformed point sum_i w_i o_i / sum_i w_i is written (x, y, z planes).
//
// Per triangle, with unit vectors u_i from the point to its corners and distances d_i, and per
// edge k (opposite corner k) the angle theta_k between u_{k+1} and u_{k+2}, the paper's weight
//   w_i = (theta_i - c_{i+1} theta_{i+2} - c_{i+2} theta_{i+1}) / (2 d_i sin(theta_{i+1}) s_{i+2})
// is rewritten with the spherical law of cosines (c_k) and the triple product det[u_0 u_1 u_2]
// (s_k = det / (sin theta_{k+1} sin theta_{k+2})) as
//   w_i = (theta_i sin theta_i - N_{i+1} q_{i+2} - N_{i+2} q_{i+1}) / (d_i det),
// with q = theta / sin(theta) and N_k = sin theta_{k+1} sin theta_{k+2} c_k: one division per
// triangle and no sine of the half perimeter. Chords between unit vectors come from the exact
// edge vectors, and det from the triangle's exact normal (det = n . u_0 / (d_1 d_2)), so nearby
// unit vectors (far points, small faces) lose nothing to cancellation. The numerator's O(theta^2) parts cancel exactly,
// so it is summed from O(theta^4) terms only (NUMERATOR): small spherical triangles (far or
// fine cages) lose nothing to cancellation. A triangle coplanar with the point (det = 0)
// contributes nothing, as in the paper.
//
// Outside the cage front and back faces cancel, so the kernel also sums a rounding estimate,
// sum |terms| / |d det|, and flags points where ROUNDING times it exceeds ERROR_TOLERANCE times
// the total weight. It also flags points it cannot resolve near the cage (half perimeter within
// GAP_TOLERANCE of pi: on a face or an edge; a corner nearer than NEAR_TOLERANCE) and points
// farther than FAR_TOLERANCE from every corner. The host re-evaluates flagged points in float64.

#include "prelude.cl"
#include "tolerances.cl"
#define CORNER_VALUES 5  // ux, uy, uz, 1/d, d
#define EDGE_VALUES 5    // theta, q, q - 1, G, L

#define GAP_TOLERANCE NEAR_TOLERANCE

#define PI_R ((REAL)3.14159265358979323846)

// A triangle counts as coplanar with the point (and contributes nothing, as in the paper) when
// n . u_a is within rounding of zero: otherwise rounding noise divided by a det of the size of
// rounding gives contributions of any size to points in the plane of a face, outside it.
#define COPLANAR(nu, norm) (fabs(nu) > (REAL)(16 * ROUNDING) * (norm))

// One corner: unit direction u, 1/d and d.
#define CORNER(V, ux, uy, uz, inv_d, d)                                \
    {                                                                  \
        const real4 corner = (V);                                      \
        const realv dx = corner.x - px, dy = corner.y - py, dz = corner.z - pz; \
        const realv d2 = dx * dx + dy * dy + dz * dz;                  \
        nearest2 = fmin(nearest2, d2);                                 \
        inv_d = rsqrt(fmax(d2, (REAL)1e-30));                          \
        d = d2 * inv_d;                                                \
        ux = dx * inv_d; uy = dy * inv_d; uz = dz * inv_d;             \
    }

#ifdef DOUBLE_ASIN
inline realv asin_ratio(realv z, realv m)
{
    const realv taylor = ((((((((((0.0073125258735988454 * z + 0.008390335809616815) * z +
        0.009761609529194078) * z + 0.011551800896139705) * z + 0.01396484375) * z +
        0.017352764423076924) * z + 0.022372159090909092) * z + 0.030381944444444444) * z +
        0.044642857142857144) * z + 0.075) * z + 0.16666666666666666);
    const realv direct = (asin(m) / m - (REAL)1) / z;
    return select(direct, taylor, z < (REAL)0.05);
}
#else
inline realv asin_ratio(realv z, realv m)
{
    return ((((((((REAL)0.10901717820875072 * z + (REAL)-0.12133638985984527) * z +
        (REAL)0.09396837677762723) * z + (REAL)-0.008800525862024032) * z +
        (REAL)0.027211576833465527) * z + (REAL)0.029890355117607414) * z +
        (REAL)0.044667469391914655) * z + (REAL)0.0749995316210432) * z + (REAL)0.16666666811730593;
}
#endif

// One edge between corners j and k with exact edge vector delta = v_j - v_k:
//   u_j - u_k = (delta - u_k (d_j - d_k)) / d_j,  d_j - d_k = delta . (e_j + e_k) / (d_j + d_k),
// then a = |u_j - u_k| / 2 = sin(theta/2), b = |u_j + u_k| / 2 = cos(theta/2) (not sqrt(1 - a^2),
// which loses half the digits near theta = pi: points on or next to an edge), and the
// quantities above.
#define EDGE_TERMS(ujx, ujy, ujz, dj, inv_dj, ukx, uky, ukz, dk, delta, theta, q, qm1, G, L)              \
        const real4 dl = (delta);                                                                         \
        const realv gap = (dl.x * (ujx * dj + ukx * dk) + dl.y * (ujy * dj + uky * dk) +                  \
                           dl.z * (ujz * dj + ukz * dk)) / (dj + dk);                                     \
        const realv chord_x = (dl.x - ukx * gap) * inv_dj,                                                \
                    chord_y = (dl.y - uky * gap) * inv_dj,                                                \
                    chord_z = (dl.z - ukz * gap) * inv_dj;                                                \
        const realv a2 = fmin((REAL)0.25 * (chord_x * chord_x + chord_y * chord_y +                       \
                                            chord_z * chord_z), (REAL)1);                                 \
        const realv sum_x = ujx + ukx, sum_y = ujy + uky, sum_z = ujz + ukz;                              \
        const realv a = sqrt(a2);                                                                         \
        const realv b = fmin((REAL)0.5 * sqrt(sum_x * sum_x + sum_y * sum_y + sum_z * sum_z), (REAL)1);   \
        const realv m = fmin(a, b), z = m * m;                                                            \
        const realv P = asin_ratio(z, m);                                                                 \
        const realv asin_m = m + m * z * P;                                                               \
        theta = (REAL)2 * select((REAL)1.57079632679489662 - asin_m, asin_m, a <= b);                     \
        const realv sn = (REAL)2 * a * b;                                                                 \
        const realv inv_1b = (REAL)1 / ((REAL)1 + b);                                                     \
        const realv q_large = select((realv)(REAL)1, theta / sn, sn > (REAL)1e-30);                       \
        qm1 = select(q_large - (REAL)1, a2 * (inv_1b + P) / b, a <= b);                                   \
        q = (REAL)1 + qm1;                                                                                \
        G = select(theta * sn - (REAL)4 * a2,                                                             \
                   (REAL)4 * a2 * a2 * (P * b - inv_1b), a <= b);                                         \
        L = (REAL)2 * a2;

#define EDGE(ujx, ujy, ujz, dj, inv_dj, ukx, uky, ukz, dk, delta, theta, q, qm1, G, L) \
    { EDGE_TERMS(ujx, ujy, ujz, dj, inv_dj, ukx, uky, ukz, dk, delta, theta, q, qm1, G, L) }

// Clear this work-item's weight rows (kernels that accumulate in the output).
#define ZERO_WEIGHTS                                                                   \
    for (int v = 0; v < n_vertices; ++v)                                               \
        vstorev((realv)(REAL)0, 0, w + v * stride);

// The shared-corner kernels: every corner's (u, 1/d, d) once into local memory.
#define SHARED_CORNERS                                                                 \
    for (int v = 0; v < n_vertices; ++v) {                                             \
        __local realv *c = corner_data + CORNER_VALUES * v;                            \
        CORNER(vload4(v, vertices), c[0], c[1], c[2], c[3], c[4]);                     \
    }

// Shared by every kernel: load this work-item's points (vector ``vector_index``), start its sums.
#define BEGIN_POINTS BEGIN_POINTS_AT(get_global_id(0))
#define BEGIN_POINTS_AT(vector_index)                                                  \
    const size_t g = (vector_index);                                                   \
    const realv px = vloadv(g, points);                                                \
    const realv py = vloadv(g, points + n_padded);                                     \
    const realv pz = vloadv(g, points + 2 * (size_t)n_padded);                         \
    realv total = (realv)(REAL)0;                                                      \
    realv roundoff = (realv)(REAL)0;                                                   \
    realv smallest_gap = (realv)(REAL)10;                                              \
    realv nearest2 = (realv)(REAL)1e30;

// The weight rows of this work-item's points (after BEGIN_POINTS).
#define WEIGHT_ROWS                                                                    \
    __global REAL *w = weights + column_offset + g * LANES;                            \
    const size_t stride = (size_t)weight_stride;

// One triangle's contribution from its corners (u, 1/d), its edges (theta, q, q - 1, G, L; edge
// k opposite corner k) and its normal n (n.w = |n|): det = n . u_a / (d_b d_c). The rounding
// estimate adds the numerators' terms and the relative error of det, |n| / |n . u_a| (large
// near the triangle's plane).
#define TRIANGLE_WEIGHTS(normal)                                                       \
        const real4 n = (normal);                                                      \
        const realv nu = n.x * ax + n.y * ay + n.z * az;                               \
        const realv det = nu * idb * idc;                                              \
        const realv inv_bc = idb * idc;                                                \
        smallest_gap = fmin(smallest_gap, PI_R - (REAL)0.5 * (t0 + t1 + t2));          \
        const realv inv_det = select((realv)(REAL)0, (REAL)1 / det, COPLANAR(nu, n.w));  \
        NUMERATOR(w0, e0, G0, L0, L1, L2, q1, qm1_1, q2, qm1_2)                         \
        NUMERATOR(w1, e1, G1, L1, L2, L0, q2, qm1_2, q0, qm1_0)                         \
        NUMERATOR(w2, e2, G2, L2, L0, L1, q0, qm1_0, q1, qm1_1)                         \
        w0 *= ida * inv_det; w1 *= idb * inv_det; w2 *= idc * inv_det;                 \
        total += w0 + w1 + w2;                                                         \
        roundoff += (e0 * ida + e1 * idb + e2 * idc) * fabs(inv_det) +                 \
                    (fabs(w0) + fabs(w1) + fabs(w2)) * n.w * fabs(inv_det) * inv_bc;

// The weights added to the rows of the triangle's corners.
#define ADD_TRIANGLE(normal)                                                           \
    {                                                                                  \
        TRIANGLE_WEIGHTS(normal)                                                       \
        __global REAL *wa = w + ia * stride, *wb = w + ib * stride, *wc = w + ic * stride; \
        vstorev(vloadv(0, wa) + w0, 0, wa);                                            \
        vstorev(vloadv(0, wb) + w1, 0, wb);                                            \
        vstorev(vloadv(0, wc) + w2, 0, wc);                                            \
    }

// The weights times the corners' posed offsets (``offsets``: (n_vertices, 4)), summed.
#define ADD_TRIANGLE_POSITIONS(normal)                                                 \
    {                                                                                  \
        TRIANGLE_WEIGHTS(normal)                                                       \
        const real4 oa = vload4(ia, offsets), ob = vload4(ib, offsets), oc = vload4(ic, offsets); \
        mx += w0 * oa.x + w1 * ob.x + w2 * oc.x;                                       \
        my += w0 * oa.y + w1 * ob.y + w2 * oc.y;                                       \
        mz += w0 * oa.z + w1 * ob.z + w2 * oc.z;                                       \
    }

// The paper's numerator theta_i - c_j theta_k - c_k theta_j, times sin(theta_i), is
//   theta_i sin(theta_i) - N_j q_k - N_k q_j  with  N_j = L_k + L_i - L_j - L_k L_i;
// its O(l^2) parts cancel exactly (L_k + L_i - L_j + L_i + L_j - L_k = 2 L_i = l_i^2), so it is
// summed from O(l^4) terms only. Also sums |terms| into the rounding estimate e.
#define NUMERATOR(w, e, Gi, Li, Lj, Lk, qj, qm1_j, qk, qm1_k)                           \
    realv w, e;                                                                        \
    {                                                                                  \
        const realv Aj = Lk + Li - Lj, Ak = Li + Lj - Lk;                              \
        const realv t1 = Aj * qm1_k, t2 = Lk * Li * qk, t3 = Ak * qm1_j, t4 = Li * Lj * qj; \
        w = Gi - t1 + t2 - t3 + t4;                                                    \
        e = fabs(Gi) + fabs(t1) + t2 + fabs(t3) + t4;                                  \
    }

// Normalise, then flag the points the float tolerance cannot resolve: near a face, an edge or
// a corner, far from every corner, or with a vanishing total weight.
#define END_POINTS                                                                     \
    const realv inv_total = (REAL)1 / total;                                           \
    for (int v = 0; v < n_vertices; ++v)                                               \
        vstorev(vloadv(0, w + v * stride) * inv_total, 0, w + v * stride);             \
    FLAG_POINTS

// The deformed points (offsets from the cage's centre) into their x, y and z planes, then the flags.
#define END_POSITIONS                                                                  \
    const realv inv_total = (REAL)1 / total;                                           \
    vstorev(mx * inv_total, g, positions);                                             \
    vstorev(my * inv_total, g, positions + n_padded);                                  \
    vstorev(mz * inv_total, g, positions + 2 * (size_t)n_padded);                      \
    FLAG_POINTS

#define FLAG_POINTS                                                                    \
    const REAL nearest_tol2 = (REAL)NEAR_TOLERANCE * (REAL)NEAR_TOLERANCE;             \
    const REAL farthest_tol2 = (REAL)FAR_TOLERANCE * (REAL)FAR_TOLERANCE;              \
    const realv trusted = fabs(total) * (REAL)(ERROR_TOLERANCE / ROUNDING);            \
    REAL gap[LANES], near2[LANES], tot[LANES], err[LANES], ok[LANES];                  \
    vstorev(smallest_gap, 0, gap);                                                     \
    vstorev(nearest2, 0, near2);                                                       \
    vstorev(total, 0, tot);                                                            \
    vstorev(roundoff, 0, err);                                                         \
    vstorev(trusted, 0, ok);                                                           \
    for (int k = 0; k < LANES; ++k)                                                    \
        near_cage[g * LANES + k] = (gap[k] < (REAL)GAP_TOLERANCE) ||                   \
                                   (near2[k] < nearest_tol2) || (near2[k] > farthest_tol2) || \
                                   !(fabs(tot[k]) > (REAL)1e-20) || !(err[k] <= ok[k]);

// Any device: every triangle computes its own corners and edges, and adds its weights by ADD.
#define EVERY_TRIANGLE(ADD)                                                            \
    for (int t = 0; t < n_triangles; ++t) {                                            \
        const int ia = triangles[4 * t], ib = triangles[4 * t + 1], ic = triangles[4 * t + 2]; \
        realv ax, ay, az, ida, da, bx, by, bz, idb, db, cx, cy, cz, idc, dc;           \
        CORNER(vload4(ia, vertices), ax, ay, az, ida, da);                             \
        CORNER(vload4(ib, vertices), bx, by, bz, idb, db);                             \
        CORNER(vload4(ic, vertices), cx, cy, cz, idc, dc);                             \
        realv t0, q0, qm1_0, G0, L0, t1, q1, qm1_1, G1, L1, t2, q2, qm1_2, G2, L2;     \
        EDGE(bx, by, bz, db, idb, cx, cy, cz, dc, vload4(3 * t, triangle_edge_vectors), t0, q0, qm1_0, G0, L0);     \
        EDGE(cx, cy, cz, dc, idc, ax, ay, az, da, vload4(3 * t + 1, triangle_edge_vectors), t1, q1, qm1_1, G1, L1); \
        EDGE(ax, ay, az, da, ida, bx, by, bz, db, vload4(3 * t + 2, triangle_edge_vectors), t2, q2, qm1_2, G2, L2); \
        ADD(vload4(t, normals))                                                        \
    }

// CPUs (one work-item per work-group, large local memory): corners and edges are computed once
// each into local memory, then every triangle reads its three of each and adds its weights by ADD.
// Per triangle this does half a corner and one and a half edges instead of three of each.
#define SHARED_TRIANGLES(ADD)                                                          \
    SHARED_CORNERS                                                                     \
    for (int e = 0; e < n_edges; ++e) {                                                \
        const __local realv *j = corner_data + CORNER_VALUES * edges[2 * e];           \
        const __local realv *k = corner_data + CORNER_VALUES * edges[2 * e + 1];       \
        __local realv *data = edge_data + EDGE_VALUES * e;                             \
        EDGE(j[0], j[1], j[2], j[4], j[3], k[0], k[1], k[2], k[4], vload4(e, edge_vectors), \
             data[0], data[1], data[2], data[3], data[4]);                             \
    }                                                                                  \
    for (int t = 0; t < n_triangles; ++t) {                                            \
        const int ia = triangles[4 * t], ib = triangles[4 * t + 1], ic = triangles[4 * t + 2]; \
        const __local realv *A = corner_data + CORNER_VALUES * ia;                     \
        const __local realv *B = corner_data + CORNER_VALUES * ib;                     \
        const __local realv *C = corner_data + CORNER_VALUES * ic;                     \
        const realv ax = A[0], ay = A[1], az = A[2], ida = A[3];                       \
        const realv idb = B[3], idc = C[3];                                            \
        const __local realv *E0 = edge_data + EDGE_VALUES * triangle_edges[4 * t];     \
        const __local realv *E1 = edge_data + EDGE_VALUES * triangle_edges[4 * t + 1]; \
        const __local realv *E2 = edge_data + EDGE_VALUES * triangle_edges[4 * t + 2]; \
        const realv t0 = E0[0], q0 = E0[1], qm1_0 = E0[2], G0 = E0[3], L0 = E0[4];     \
        const realv t1 = E1[0], q1 = E1[1], qm1_1 = E1[2], G1 = E1[3], L1 = E1[4];     \
        const realv t2 = E2[0], q2 = E2[1], qm1_2 = E2[2], G2 = E2[3], L2 = E2[4];     \
        ADD(vload4(t, normals))                                                        \
    }

#define ANY_DEVICE_INPUTS                                                              \
    __global const REAL *points,                 /* x[n_padded], y[n_padded], z[n_padded] */ \
    __global const REAL *vertices,               /* (n_vertices, 4) */                 \
    __global const int *triangles,               /* (n_triangles, 4) */                \
    __global const REAL *normals,                /* (n_triangles, 4): (v1 - v0) x (v2 - v0), its norm */ \
    __global const REAL *triangle_edge_vectors,  /* (n_triangles, 3, 4): v1 - v2, v2 - v0, v0 - v1 */ \
    const int n_vertices, const int n_triangles, const int n_padded

#define SHARED_INPUTS                                                                  \
    __global const REAL *points, __global const REAL *vertices,                        \
    __global const int *triangles,               /* (n_triangles, 4): corners */       \
    __global const REAL *normals,                                                      \
    __global const int *edges,                   /* (n_edges, 2): corners j, k */      \
    __global const REAL *edge_vectors,           /* (n_edges, 4): v_j - v_k */         \
    __global const int *triangle_edges,          /* (n_triangles, 4): edge opposite each corner */ \
    const int n_vertices, const int n_triangles, const int n_edges, const int n_padded

#define SHARED_SCRATCH                                                                 \
    __local realv *corner_data,                  /* (n_vertices, CORNER_VALUES) */     \
    __local realv *edge_data                     /* (n_edges, EDGE_VALUES) */

__kernel void mean_value_weights(ANY_DEVICE_INPUTS,
                                 __global REAL *weights,         // (n_vertices, weight_stride)
                                 const int weight_stride, const int column_offset,
                                 __global int *near_cage)        // (n_padded)
{
    BEGIN_POINTS
    WEIGHT_ROWS
    ZERO_WEIGHTS
    EVERY_TRIANGLE(ADD_TRIANGLE)
    END_POINTS
}

__kernel void mean_value_weights_shared(SHARED_INPUTS, __global REAL *weights,
                                        const int weight_stride, const int column_offset,
                                        __global int *near_cage, SHARED_SCRATCH)
{
    BEGIN_POINTS
    WEIGHT_ROWS
    ZERO_WEIGHTS
    SHARED_TRIANGLES(ADD_TRIANGLE)
    END_POINTS
}

// The deformed points without weights: ``offsets`` (n_vertices, 4) are the posed cage's vertices
// minus the rest cage's centre, ``positions`` x[n_padded], y[n_padded], z[n_padded] the result
// (minus the centre), ``near_cage`` the same flags as the weight kernels'.
#define BEGIN_POSITIONS realv mx = (realv)(REAL)0, my = (realv)(REAL)0, mz = (realv)(REAL)0;

__kernel void mean_value_positions(ANY_DEVICE_INPUTS, __global const REAL *offsets, __global REAL *positions,
                                   __global int *near_cage)
{
    BEGIN_POINTS
    BEGIN_POSITIONS
    EVERY_TRIANGLE(ADD_TRIANGLE_POSITIONS)
    END_POSITIONS
}

__kernel void mean_value_positions_shared(SHARED_INPUTS, __global const REAL *offsets, __global REAL *positions,
                                          __global int *near_cage, SHARED_SCRATCH)
{
    BEGIN_POINTS
    BEGIN_POSITIONS
    SHARED_TRIANGLES(ADD_TRIANGLE_POSITIONS)
    END_POSITIONS
}

// ---------------------------------------------------------------------------------------------
// Weights and their exact gradients with respect to the point (chain rule through the formulas
// above; any device, every triangle computing its own corners and edges).
//
// Corner: du/dp = (u u^T - I) / d, d(1/d)/dp = u / d^2. Edge: a^2 = |u_j - u_k|^2 / 4 has
//   grad a^2 = ((u_j - u_k) (d_j - d_k) / (d_j d_k) + 2 a^2 (u_j / d_j + u_k / d_k)) / 2,
// and theta, q, G, L are functions of a^2 alone (their derivatives below, again free of
// cancellation for small angles). det = (n . u_a) / (d_b d_c). The numerator depends on the three
// a^2 only. Finally grad w_i = (grad w^_i - w_i grad T) / T with T the total weight.

#ifdef DOUBLE_ASIN
// dP/dz: the derivative of the Taylor series below z = 0.05, of the direct form above.
inline realv asin_ratio_derivative(realv z, realv m, realv P)
{
    const realv taylor = (((((((((10 * 0.0073125258735988454 * z + 9 * 0.008390335809616815) * z +
        8 * 0.009761609529194078) * z + 7 * 0.011551800896139705) * z + 6 * 0.01396484375) * z +
        5 * 0.017352764423076924) * z + 4 * 0.022372159090909092) * z + 3 * 0.030381944444444444) * z +
        2 * 0.044642857142857144) * z + 0.075);
    const realv direct = (((REAL)0.5 / sqrt((REAL)1 - z) - (REAL)0.5 * asin(m) / m) / z - P) / z;
    return select(direct, taylor, z < (REAL)0.05);
}
#else
inline realv asin_ratio_derivative(realv z, realv m, realv P)
{
    return (((((((REAL)8 * (REAL)0.10901717820875072 * z + (REAL)7 * (REAL)-0.12133638985984527) * z +
        (REAL)6 * (REAL)0.09396837677762723) * z + (REAL)5 * (REAL)-0.008800525862024032) * z +
        (REAL)4 * (REAL)0.027211576833465527) * z + (REAL)3 * (REAL)0.029890355117607414) * z +
        (REAL)2 * (REAL)0.044667469391914655) * z + (REAL)0.0749995316210432;
}
#endif

// EDGE plus dq/da^2 (= d(q - 1)/da^2), dG/da^2 and grad a^2 (gx, gy, gz).
#define EDGE_GRADIENT(ujx, ujy, ujz, dj, inv_dj, ukx, uky, ukz, dk, inv_dk, delta,        \
                      theta, q, qm1, G, L, dq, dG, gx, gy, gz)                            \
    {                                                                                     \
        EDGE_TERMS(ujx, ujy, ujz, dj, inv_dj, ukx, uky, ukz, dk, delta, theta, q, qm1, G, L) \
        const realv dP = asin_ratio_derivative(z, m, P);                                  \
        const realv inv_b = (REAL)1 / b;                                                  \
        const realv d_inv_1b = (REAL)0.5 * inv_b * inv_1b * inv_1b;                       \
        const realv dq_small = (inv_1b + P) * inv_b +                                     \
                               a2 * ((d_inv_1b + dP) * inv_b + (REAL)0.5 * (inv_1b + P) * inv_b * inv_b * inv_b); \
        const realv dG_small = (REAL)8 * a2 * (P * b - inv_1b) +                          \
                               (REAL)4 * a2 * a2 * (dP * b - (REAL)0.5 * P * inv_b - d_inv_1b); \
        const realv t_cos_ab = select((realv)(REAL)0, theta * ((REAL)1 - (REAL)2 * a2) / (a * b), sn > (REAL)1e-30); \
        dq = select(((REAL)2 - t_cos_ab) / fmax(sn * sn, (REAL)1e-30), dq_small, a <= b);   \
        dG = select(t_cos_ab - (REAL)2, dG_small, a <= b);                                 \
        const realv spread = gap * inv_dj * inv_dk;                                       \
        const realv two_a2 = (REAL)2 * a2;                                                \
        gx = (REAL)0.5 * (chord_x * spread + two_a2 * (ujx * inv_dj + ukx * inv_dk));      \
        gy = (REAL)0.5 * (chord_y * spread + two_a2 * (ujy * inv_dj + uky * inv_dk));      \
        gz = (REAL)0.5 * (chord_z * spread + two_a2 * (ujz * inv_dj + ukz * inv_dk));      \
    }

// d(numerator_i)/d(a^2_i), /d(a^2_j), /d(a^2_k), with j = i + 1, k = i + 2 (see NUMERATOR).
#define NUMERATOR_PARTIALS(si, sj, sk, dGi, Li, Lj, Lk, qj, qm1_j, dqj, qk, qm1_k, dqk)   \
    const realv si = dGi - (REAL)2 * qm1_k + (REAL)2 * Lk * qk - (REAL)2 * qm1_j + (REAL)2 * Lj * qj; \
    const realv sj = (REAL)2 * qm1_k - (REAL)2 * qm1_j - (Li + Lj - Lk) * dqj +            \
                     (REAL)2 * Li * qj + Li * Lj * dqj;                                    \
    const realv sk = -(REAL)2 * qm1_k - (Lk + Li - Lj) * dqk + (REAL)2 * Li * qk +         \
                     Lk * Li * dqk + (REAL)2 * qm1_j;

// Accumulate one corner's weight w and gradient (weight, d/dx, d/dy, d/dz). With LOCAL_ACCUMULATE
// (CPUs: one work-item per work-group) in local memory, acc[4 v + k], and every output row written
// once at the end (streaming stores where aligned: no read of the lines before they are written);
// else in the output rows themselves (read, add, write per triangle).
#ifdef LOCAL_ACCUMULATE
#define ACCUMULATE(row, wv, wx, wy, wz)                                                    \
    {                                                                                     \
        __local realv *a_ = acc + 4 * (row);                                              \
        a_[0] += (wv); a_[1] += (wx); a_[2] += (wy); a_[3] += (wz);                       \
    }
#else
#define ACCUMULATE(row, wv, wx, wy, wz)                                                    \
    {                                                                                     \
        __global REAL *r = w + (row) * stride;                                            \
        vstorev(vloadv(0, r) + (wv), 0, r);                                               \
        vstorev(vloadv(0, r + plane) + (wx), 0, r + plane);                               \
        vstorev(vloadv(0, r + 2 * plane) + (wy), 0, r + 2 * plane);                       \
        vstorev(vloadv(0, r + 3 * plane) + (wz), 0, r + 3 * plane);                       \
    }
#endif
#define STORE_ROW STORE_STREAM
#if defined(NONTEMPORAL) && defined(__clang__)
#define ALIGNED_OUT                                                                        \
    const bool aligned_out = ((size_t)w % sizeof(realv)) == 0 && (stride % LANES) == 0;
#else
#define ALIGNED_OUT
#endif

// Weight gradient of corner i: d/dp [num_i (1/d_i) inv_det].
#define CORNER_GRADIENT(wi, numi, idi, uix, uiy, uiz, si, gi, sj, gj, sk, gk, out_x, out_y, out_z) \
    {                                                                                     \
        const realv f = idi * inv_det, h = numi * inv_det * idi * idi;                     \
        const realv c = numi * idi * inv_det;                                             \
        out_x = (si * gi##x + sj * gj##x + sk * gk##x) * f + h * uix - c * inv_det * ddet_x; \
        out_y = (si * gi##y + sj * gj##y + sk * gk##y) * f + h * uiy - c * inv_det * ddet_y; \
        out_z = (si * gi##z + sj * gj##z + sk * gk##z) * f + h * uiz - c * inv_det * ddet_z; \
    }

// Shared by both gradient kernels: clear the gradient planes; one triangle's weights and
// gradients from its corners (u, 1/d) and edges (EDGE_GRADIENT's outputs) and normal n, with
//   grad det = grad(n . u_a) idb idc + nu (grad idb idc + idb grad idc),
//   grad(n . u_a) = (u_a nu - n) / d_a, grad(1/d) = u / d^2;
// then the weights and gradients of the normalised coordinates: (grad w^ - w grad T) / T.
#ifdef LOCAL_ACCUMULATE
#define BEGIN_GRADIENTS                                                                   \
    const size_t plane = (size_t)n_vertices * stride;                                     \
    for (int v = 0; v < 4 * n_vertices; ++v)                                              \
        acc[v] = (realv)(REAL)0;                                                          \
    realv total_x = (realv)(REAL)0, total_y = (realv)(REAL)0, total_z = (realv)(REAL)0;
#else
#define BEGIN_GRADIENTS                                                                   \
    const size_t plane = (size_t)n_vertices * stride;                                     \
    ZERO_WEIGHTS                                                                          \
    for (int v = 0; v < n_vertices; ++v)                                                  \
        for (int k = 1; k < 4; ++k)                                                       \
            vstorev((realv)(REAL)0, 0, w + v * stride + k * plane);                       \
    realv total_x = (realv)(REAL)0, total_y = (realv)(REAL)0, total_z = (realv)(REAL)0;
#endif

#define ADD_TRIANGLE_GRADIENT(normal)                                                                                \
    {                                                                                                                \
        const real4 n = (normal);                                                                                    \
        const realv nu = n.x * ax + n.y * ay + n.z * az;                                                             \
        const realv det = nu * idb * idc;                                                                            \
        smallest_gap = fmin(smallest_gap, PI_R - (REAL)0.5 * (t0 + t1 + t2));                                        \
        const realv inv_det = select((realv)(REAL)0, (REAL)1 / det, COPLANAR(nu, n.w));                             \
        const realv bc = idb * idc, nb = nu * idb * idb * idc, nc = nu * idb * idc * idc;                            \
        const realv ddet_x = (ax * nu - n.x) * ida * bc + nb * bx + nc * cx;                                         \
        const realv ddet_y = (ay * nu - n.y) * ida * bc + nb * by + nc * cy;                                         \
        const realv ddet_z = (az * nu - n.z) * ida * bc + nb * bz + nc * cz;                                         \
        NUMERATOR(w0, e0, G0, L0, L1, L2, q1, qm1_1, q2, qm1_2)                                                      \
        NUMERATOR(w1, e1, G1, L1, L2, L0, q2, qm1_2, q0, qm1_0)                                                      \
        NUMERATOR(w2, e2, G2, L2, L0, L1, q0, qm1_0, q1, qm1_1)                                                      \
        NUMERATOR_PARTIALS(s00, s01, s02, dG0, L0, L1, L2, q1, qm1_1, dq1, q2, qm1_2, dq2)                           \
        NUMERATOR_PARTIALS(s11, s12, s10, dG1, L1, L2, L0, q2, qm1_2, dq2, q0, qm1_0, dq0)                           \
        NUMERATOR_PARTIALS(s22, s20, s21, dG2, L2, L0, L1, q0, qm1_0, dq0, q1, qm1_1, dq1)                           \
        realv w0x, w0y, w0z, w1x, w1y, w1z, w2x, w2y, w2z;                                                           \
        CORNER_GRADIENT(w0, w0, ida, ax, ay, az, s00, g0, s01, g1, s02, g2, w0x, w0y, w0z);                          \
        CORNER_GRADIENT(w1, w1, idb, bx, by, bz, s11, g1, s12, g2, s10, g0, w1x, w1y, w1z);                          \
        CORNER_GRADIENT(w2, w2, idc, cx, cy, cz, s22, g2, s20, g0, s21, g1, w2x, w2y, w2z);                          \
        roundoff += (e0 * ida + e1 * idb + e2 * idc) * fabs(inv_det) +                                               \
                    (fabs(w0 * ida) + fabs(w1 * idb) + fabs(w2 * idc)) * n.w * fabs(inv_det) * bc * fabs(inv_det);   \
        const realv v0 = w0 * ida * inv_det, v1 = w1 * idb * inv_det, v2 = w2 * idc * inv_det;                       \
        total += v0 + v1 + v2;                                                                                       \
        total_x += w0x + w1x + w2x; total_y += w0y + w1y + w2y; total_z += w0z + w1z + w2z;                          \
        ACCUMULATE(ia, v0, w0x, w0y, w0z)                                                                            \
        ACCUMULATE(ib, v1, w1x, w1y, w1z)                                                                            \
        ACCUMULATE(ic, v2, w2x, w2y, w2z)                                                                            \
    }

#ifdef LOCAL_ACCUMULATE
#define READ_SUMS(v)                                                                        \
    const __local realv *r = acc + 4 * v;                                                   \
    const realv s0 = r[0], s1 = r[1], s2 = r[2], s3 = r[3];
#else
#define READ_SUMS(v)                                                                        \
    const __global REAL *r = w + v * stride;                                                \
    const realv s0 = vloadv(0, r), s1 = vloadv(0, r + plane), s2 = vloadv(0, r + 2 * plane), \
                s3 = vloadv(0, r + 3 * plane);
#endif
#define END_GRADIENTS                                                                       \
    const realv inv_total = (REAL)1 / total, grad_factor = inv_total * grad_scale;          \
    ALIGNED_OUT                                                                             \
    for (int v = 0; v < n_vertices; ++v) {                                                  \
        READ_SUMS(v)                                                                        \
        __global REAL *o = w + v * stride;                                                  \
        const realv wv = s0 * inv_total;                                                    \
        STORE_ROW(wv, o)                                                                    \
        STORE_ROW((s1 - wv * total_x) * grad_factor, o + plane)                             \
        STORE_ROW((s2 - wv * total_y) * grad_factor, o + 2 * plane)                         \
        STORE_ROW((s3 - wv * total_z) * grad_factor, o + 3 * plane)                         \
    }                                                                                       \
    FLAG_POINTS

__kernel void mean_value_weights_gradients(
    __global const REAL *points, __global const REAL *vertices, __global const int *triangles,
    __global const REAL *normals, __global const REAL *triangle_edge_vectors,
    const int n_vertices, const int n_triangles, const int n_padded,
    __global REAL *weights,  // (4 n_vertices, weight_stride): weights, then d/dx, d/dy, d/dz planes
    const int weight_stride, const int column_offset, __global int *near_cage,
    const REAL grad_scale,   // gradients stored times this (1 / cage size: the caller's units)
    __local realv *acc)      // (4 n_vertices) with LOCAL_ACCUMULATE
{
    BEGIN_POINTS
    WEIGHT_ROWS
    BEGIN_GRADIENTS
    for (int t = 0; t < n_triangles; ++t) {
        const int ia = triangles[4 * t], ib = triangles[4 * t + 1], ic = triangles[4 * t + 2];
        realv ax, ay, az, ida, da, bx, by, bz, idb, db, cx, cy, cz, idc, dc;
        CORNER(vload4(ia, vertices), ax, ay, az, ida, da);
        CORNER(vload4(ib, vertices), bx, by, bz, idb, db);
        CORNER(vload4(ic, vertices), cx, cy, cz, idc, dc);
        realv t0, q0, qm1_0, G0, L0, dq0, dG0, g0x, g0y, g0z;
        realv t1, q1, qm1_1, G1, L1, dq1, dG1, g1x, g1y, g1z;
        realv t2, q2, qm1_2, G2, L2, dq2, dG2, g2x, g2y, g2z;
        EDGE_GRADIENT(bx, by, bz, db, idb, cx, cy, cz, dc, idc, vload4(3 * t, triangle_edge_vectors),
                      t0, q0, qm1_0, G0, L0, dq0, dG0, g0x, g0y, g0z);
        EDGE_GRADIENT(cx, cy, cz, dc, idc, ax, ay, az, da, ida, vload4(3 * t + 1, triangle_edge_vectors),
                      t1, q1, qm1_1, G1, L1, dq1, dG1, g1x, g1y, g1z);
        EDGE_GRADIENT(ax, ay, az, da, ida, bx, by, bz, db, idb, vload4(3 * t + 2, triangle_edge_vectors),
                      t2, q2, qm1_2, G2, L2, dq2, dG2, g2x, g2y, g2z);
        ADD_TRIANGLE_GRADIENT(vload4(t, normals))
    }
    END_GRADIENTS
}

#define EDGE_GRADIENT_VALUES 10  // theta, q, q - 1, G, L, dq, dG, grad a^2 (3)

// CPUs: corners and edges (with their derivatives) computed once each into local memory. A
// work-item evaluates POINT_VECTORS consecutive vectors of points in turn, each with its sums in
// local memory, and stores their rows side by side, POINT_VECTORS cache lines at a time: the
// rows are a column count apart, each in its own page, and where one vector's rows are more
// pages than the TLB holds (642 vertices: 2,568 rows) single-line stores miss it every time (the
// same in green.cl; benchmarks/RESULTS.md).
#ifndef POINT_VECTORS
#define POINT_VECTORS 1
#endif
__kernel void mean_value_weights_gradients_shared(
    __global const REAL *points, __global const REAL *vertices, __global const int *triangles,
    __global const REAL *normals, __global const int *edges, __global const REAL *edge_vectors,
    __global const int *triangle_edges, const int n_vertices, const int n_triangles, const int n_edges,
    const int n_padded, __global REAL *weights, const int weight_stride, const int column_offset,
    __global int *near_cage, const REAL grad_scale, __local realv *corner_data, __local realv *edge_data,
    __local realv *accumulators)   // (POINT_VECTORS, 4 n_vertices) with LOCAL_ACCUMULATE
{
    const int first_vector = get_global_id(0) * POINT_VECTORS;
    const int last = min(POINT_VECTORS, n_padded / LANES - first_vector) - 1;
    realv totals[POINT_VECTORS][4];    // per vector: 1 / total, and the total's gradient
    for (int j = 0; j <= last; ++j) {
        BEGIN_POINTS_AT(first_vector + j)
        WEIGHT_ROWS
        __local realv *acc = accumulators + j * 4 * n_vertices;
        BEGIN_GRADIENTS
        SHARED_CORNERS
        for (int e = 0; e < n_edges; ++e) {
            const __local realv *jc = corner_data + CORNER_VALUES * edges[2 * e];
            const __local realv *k = corner_data + CORNER_VALUES * edges[2 * e + 1];
            __local realv *o = edge_data + EDGE_GRADIENT_VALUES * e;
            EDGE_GRADIENT(jc[0], jc[1], jc[2], jc[4], jc[3], k[0], k[1], k[2], k[4], k[3], vload4(e, edge_vectors),
                          o[0], o[1], o[2], o[3], o[4], o[5], o[6], o[7], o[8], o[9]);
        }
        for (int t = 0; t < n_triangles; ++t) {
            const int ia = triangles[4 * t], ib = triangles[4 * t + 1], ic = triangles[4 * t + 2];
            const __local realv *A = corner_data + CORNER_VALUES * ia;
            const __local realv *B = corner_data + CORNER_VALUES * ib;
            const __local realv *C = corner_data + CORNER_VALUES * ic;
            const realv ax = A[0], ay = A[1], az = A[2], ida = A[3];
            const realv bx = B[0], by = B[1], bz = B[2], idb = B[3];
            const realv cx = C[0], cy = C[1], cz = C[2], idc = C[3];
            // the edge opposite corner k, oriented from corner k+1 to k+2 in EDGE_GRADIENT: grad a^2
            // and every other edge value are symmetric in the two corners
            const __local realv *E0 = edge_data + EDGE_GRADIENT_VALUES * triangle_edges[4 * t];
            const __local realv *E1 = edge_data + EDGE_GRADIENT_VALUES * triangle_edges[4 * t + 1];
            const __local realv *E2 = edge_data + EDGE_GRADIENT_VALUES * triangle_edges[4 * t + 2];
            const realv t0 = E0[0], q0 = E0[1], qm1_0 = E0[2], G0 = E0[3], L0 = E0[4], dq0 = E0[5], dG0 = E0[6];
            const realv g0x = E0[7], g0y = E0[8], g0z = E0[9];
            const realv t1 = E1[0], q1 = E1[1], qm1_1 = E1[2], G1 = E1[3], L1 = E1[4], dq1 = E1[5], dG1 = E1[6];
            const realv g1x = E1[7], g1y = E1[8], g1z = E1[9];
            const realv t2 = E2[0], q2 = E2[1], qm1_2 = E2[2], G2 = E2[3], L2 = E2[4], dq2 = E2[5], dG2 = E2[6];
            const realv g2x = E2[7], g2y = E2[8], g2z = E2[9];
            ADD_TRIANGLE_GRADIENT(vload4(t, normals))
        }
#ifdef LOCAL_ACCUMULATE
        totals[j][0] = (REAL)1 / total;
        totals[j][1] = total_x; totals[j][2] = total_y; totals[j][3] = total_z;
        FLAG_POINTS
#else
        END_GRADIENTS              // sums in the output rows (POINT_VECTORS 1)
#endif
    }
#ifdef LOCAL_ACCUMULATE
    __global REAL *w = weights + column_offset + (size_t)first_vector * LANES;   // every vector's rows
    const size_t stride = (size_t)weight_stride;
    const size_t plane = (size_t)n_vertices * stride;
    ALIGNED_OUT
    for (int v = 0; v < n_vertices; ++v) {
        __global REAL *o = w + v * stride;
        for (int i = 0; i <= last; ++i) {
            const __local realv *r = accumulators + i * 4 * n_vertices + 4 * v;
            const realv inv_total = totals[i][0], grad_factor = inv_total * grad_scale;
            const realv wv = r[0] * inv_total;
            STORE_ROW(wv, o + i * LANES)
            STORE_ROW((r[1] - wv * totals[i][1]) * grad_factor, o + plane + i * LANES)
            STORE_ROW((r[2] - wv * totals[i][2]) * grad_factor, o + 2 * plane + i * LANES)
            STORE_ROW((r[3] - wv * totals[i][3]) * grad_factor, o + 3 * plane + i * LANES)
        }
    }
#endif
}
