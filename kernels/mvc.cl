// Mean value coordinates of points with respect to a closed triangle cage.
// Ju, Schaefer, Warren, "Mean value coordinates for closed triangular meshes", SIGGRAPH 2005.
//
// Build options: -DREAL=float|double -DLANES=<vector width>.
// One work-item evaluates LANES consecutive points held as explicit vectors (realv), so every
// arithmetic operation works on LANES points at once and every weight load/store is contiguous.
// Weights are stored vertex-major: weights[v * weight_stride + column_offset + point].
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

#define CAT_(a, b) a##b
#define CAT(a, b) CAT_(a, b)
typedef CAT(REAL, LANES) realv;
typedef CAT(REAL, 4) real4;
#define vloadv CAT(vload, LANES)
#define vstorev CAT(vstore, LANES)
#define CORNER_VALUES 5  // ux, uy, uz, 1/d, d
#define EDGE_VALUES 5    // theta, q, q - 1, G, L

#ifndef GAP_TOLERANCE
#define GAP_TOLERANCE 1e-3
#endif
#ifndef NEAR_TOLERANCE
#define NEAR_TOLERANCE 1e-3
#endif
#ifndef FAR_TOLERANCE
#define FAR_TOLERANCE 50
#endif
#ifndef ERROR_TOLERANCE
#define ERROR_TOLERANCE 1e-4
#endif
#ifndef ROUNDING
#define ROUNDING 6e-8
#endif

#define PI_R ((REAL)3.14159265358979323846)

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
// then a^2 = |u_j - u_k|^2 / 4 and the quantities above.
#define EDGE(ujx, ujy, ujz, dj, inv_dj, ukx, uky, ukz, dk, delta, theta, q, qm1, G, L) \
    {                                                                  \
        const real4 dl = (delta);                                      \
        const realv gap = (dl.x * (ujx * dj + ukx * dk) + dl.y * (ujy * dj + uky * dk) + \
                           dl.z * (ujz * dj + ukz * dk)) / (dj + dk);  \
        const realv chord_x = (dl.x - ukx * gap) * inv_dj,              \
                    chord_y = (dl.y - uky * gap) * inv_dj,              \
                    chord_z = (dl.z - ukz * gap) * inv_dj;              \
        const realv a2 = fmin((REAL)0.25 * (chord_x * chord_x + chord_y * chord_y + \
                                            chord_z * chord_z), (REAL)1); \
        const realv a = sqrt(a2), b = sqrt((REAL)1 - a2);              \
        const realv m = fmin(a, b), z = m * m;                         \
        const realv P = asin_ratio(z, m);                              \
        const realv asin_m = m + m * z * P;                            \
        theta = (REAL)2 * select((REAL)1.57079632679489662 - asin_m, asin_m, a <= b); \
        const realv sn = (REAL)2 * a * b;                              \
        const realv inv_1b = (REAL)1 / ((REAL)1 + b);                  \
        const realv q_large = select((realv)(REAL)1, theta / sn, sn > (REAL)1e-30); \
        qm1 = select(q_large - (REAL)1, a2 * (inv_1b + P) / b, a <= b); \
        q = (REAL)1 + qm1;                                             \
        G = select(theta * sn - (REAL)4 * a2,                          \
                   (REAL)4 * a2 * a2 * (P * b - inv_1b), a <= b);      \
        L = (REAL)2 * a2;                                              \
    }

// Shared by both kernels: load this work-item's points, clear its weights.
#define BEGIN_POINTS                                                                   \
    const size_t g = get_global_id(0);                                                 \
    const realv px = vloadv(g, points);                                                \
    const realv py = vloadv(g, points + n_padded);                                     \
    const realv pz = vloadv(g, points + 2 * (size_t)n_padded);                         \
    __global REAL *w = weights + column_offset + g * LANES;                            \
    const size_t stride = (size_t)weight_stride;                                       \
    for (int v = 0; v < n_vertices; ++v)                                               \
        vstorev((realv)(REAL)0, 0, w + v * stride);                                    \
    realv total = (realv)(REAL)0;                                                      \
    realv roundoff = (realv)(REAL)0;                                                   \
    realv smallest_gap = (realv)(REAL)10;                                              \
    realv nearest2 = (realv)(REAL)1e30;

// One triangle's contribution from its corners (u, 1/d), its edges (theta, q, q - 1, G, L; edge
// k opposite corner k) and its normal n (n.w = |n|): det = n . u_a / (d_b d_c). The rounding
// estimate adds the numerators' terms and the relative error of det, |n| / |n . u_a| (large
// near the triangle's plane).
#define ADD_TRIANGLE(normal)                                                           \
    {                                                                                  \
        const real4 n = (normal);                                                      \
        const realv det = (n.x * ax + n.y * ay + n.z * az) * idb * idc;                \
        const realv inv_bc = idb * idc;                                                \
        smallest_gap = fmin(smallest_gap, PI_R - (REAL)0.5 * (t0 + t1 + t2));          \
        const realv inv_det = select((realv)(REAL)0, (REAL)1 / det,                    \
                                     fabs(det) > (REAL)1e-37);                         \
        NUMERATOR(w0, e0, G0, L0, L1, L2, q1, qm1_1, q2, qm1_2)                         \
        NUMERATOR(w1, e1, G1, L1, L2, L0, q2, qm1_2, q0, qm1_0)                         \
        NUMERATOR(w2, e2, G2, L2, L0, L1, q0, qm1_0, q1, qm1_1)                         \
        w0 *= ida * inv_det; w1 *= idb * inv_det; w2 *= idc * inv_det;                 \
        total += w0 + w1 + w2;                                                         \
        roundoff += (e0 * ida + e1 * idb + e2 * idc) * fabs(inv_det) +                 \
                    (fabs(w0) + fabs(w1) + fabs(w2)) * n.w * fabs(inv_det) * inv_bc;   \
        __global REAL *wa = w + ia * stride, *wb = w + ib * stride, *wc = w + ic * stride; \
        vstorev(vloadv(0, wa) + w0, 0, wa);                                            \
        vstorev(vloadv(0, wb) + w1, 0, wb);                                            \
        vstorev(vloadv(0, wc) + w2, 0, wc);                                            \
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

// Any device: every triangle computes its own corners and edges.
__kernel void mean_value_weights(__global const REAL *points,  // x[n_padded], y[n_padded], z[n_padded]
                                 __global const REAL *vertices,  // (n_vertices, 4)
                                 __global const int *triangles,  // (n_triangles, 4)
                                 __global const REAL *normals,   // (n_triangles, 4): (v1 - v0) x (v2 - v0), its norm
                                 __global const REAL *triangle_edge_vectors, // (n_triangles, 3, 4): v1 - v2, v2 - v0, v0 - v1
                                 const int n_vertices, const int n_triangles,
                                 const int n_padded,
                                 __global REAL *weights,         // (n_vertices, weight_stride)
                                 const int weight_stride, const int column_offset,
                                 __global int *near_cage)        // (n_padded)
{
    BEGIN_POINTS
    for (int t = 0; t < n_triangles; ++t) {
        const int ia = triangles[4 * t], ib = triangles[4 * t + 1], ic = triangles[4 * t + 2];
        realv ax, ay, az, ida, da, bx, by, bz, idb, db, cx, cy, cz, idc, dc;
        CORNER(vload4(ia, vertices), ax, ay, az, ida, da);
        CORNER(vload4(ib, vertices), bx, by, bz, idb, db);
        CORNER(vload4(ic, vertices), cx, cy, cz, idc, dc);
        realv t0, q0, qm1_0, G0, L0, t1, q1, qm1_1, G1, L1, t2, q2, qm1_2, G2, L2;
        EDGE(bx, by, bz, db, idb, cx, cy, cz, dc, vload4(3 * t, triangle_edge_vectors), t0, q0, qm1_0, G0, L0);
        EDGE(cx, cy, cz, dc, idc, ax, ay, az, da, vload4(3 * t + 1, triangle_edge_vectors), t1, q1, qm1_1, G1, L1);
        EDGE(ax, ay, az, da, ida, bx, by, bz, db, vload4(3 * t + 2, triangle_edge_vectors), t2, q2, qm1_2, G2, L2);
        ADD_TRIANGLE(vload4(t, normals))
    }
    END_POINTS
}

// CPUs (one work-item per work-group, large local memory): corners and edges are computed once
// each into local memory, then every triangle reads its three of each. Per triangle this does
// half a corner and one and a half edges instead of three of each.
__kernel void mean_value_weights_shared(__global const REAL *points,
                                        __global const REAL *vertices,      // (n_vertices, 4)
                                        __global const int *triangles,      // (n_triangles, 4): corners
                                        __global const REAL *normals,       // (n_triangles, 4)
                                        __global const int *edges,          // (n_edges, 2): corners j, k
                                        __global const REAL *edge_vectors,  // (n_edges, 4): v_j - v_k
                                        __global const int *triangle_edges, // (n_triangles, 4): edge opposite each corner
                                        const int n_vertices, const int n_triangles, const int n_edges,
                                        const int n_padded,
                                        __global REAL *weights,
                                        const int weight_stride, const int column_offset,
                                        __global int *near_cage,
                                        __local realv *corner_data,         // (n_vertices, CORNER_VALUES)
                                        __local realv *edge_data)           // (n_edges, EDGE_VALUES)
{
    BEGIN_POINTS
    for (int v = 0; v < n_vertices; ++v) {
        __local realv *c = corner_data + CORNER_VALUES * v;
        CORNER(vload4(v, vertices), c[0], c[1], c[2], c[3], c[4]);
    }
    for (int e = 0; e < n_edges; ++e) {
        const __local realv *j = corner_data + CORNER_VALUES * edges[2 * e];
        const __local realv *k = corner_data + CORNER_VALUES * edges[2 * e + 1];
        __local realv *data = edge_data + EDGE_VALUES * e;
        EDGE(j[0], j[1], j[2], j[4], j[3], k[0], k[1], k[2], k[4], vload4(e, edge_vectors),
             data[0], data[1], data[2], data[3], data[4]);
    }
    for (int t = 0; t < n_triangles; ++t) {
        const int ia = triangles[4 * t], ib = triangles[4 * t + 1], ic = triangles[4 * t + 2];
        const __local realv *A = corner_data + CORNER_VALUES * ia;
        const __local realv *B = corner_data + CORNER_VALUES * ib;
        const __local realv *C = corner_data + CORNER_VALUES * ic;
        const realv ax = A[0], ay = A[1], az = A[2], ida = A[3];
        const realv idb = B[3], idc = C[3];
        const __local realv *E0 = edge_data + EDGE_VALUES * triangle_edges[4 * t];
        const __local realv *E1 = edge_data + EDGE_VALUES * triangle_edges[4 * t + 1];
        const __local realv *E2 = edge_data + EDGE_VALUES * triangle_edges[4 * t + 2];
        const realv t0 = E0[0], q0 = E0[1], qm1_0 = E0[2], G0 = E0[3], L0 = E0[4];
        const realv t1 = E1[0], q1 = E1[1], qm1_1 = E1[2], G1 = E1[3], L1 = E1[4];
        const realv t2 = E2[0], q2 = E2[1], qm1_2 = E2[2], G2 = E2[3], L2 = E2[4];
        ADD_TRIANGLE(vload4(t, normals))
    }
    END_POINTS
}
