// Mean value coordinates of points with respect to a closed triangle cage.
// Ju, Schaefer, Warren, "Mean value coordinates for closed triangular meshes", SIGGRAPH 2005.
//
// Build options: -DREAL=float|double -DLANES=<vector width>.
// One work-item evaluates LANES consecutive points held as explicit vectors (realv), so every
// arithmetic operation works on LANES points at once and every weight load/store is contiguous.
// Weights are stored vertex-major: weights[v * weight_stride + column_offset + point].
//
// Per triangle with unit vectors u_i from the point to its corners, distances d_i, and for each
// edge k (opposite corner k) the chord l_k = |u_{k+1} - u_{k+2}|:
//   theta_k = 2 asin(l_k / 2),  sin(theta_k) = l_k sqrt(1 - l_k^2/4),  1 - cos(theta_k) = l_k^2/2,
// the spherical law of cosines gives N_k = sin(theta_{k+1}) sin(theta_{k+2}) c_k without
// cancellation, the triple product det = det[u_0 u_1 u_2] gives the signed sines s_k, and the
// paper's weight w_i = (theta_i - c_{i+1} theta_{i+2} - c_{i+2} theta_{i+1}) / (2 d_i sin(theta_{i+1}) s_{i+2})
// becomes  w_i = (theta_i sin(theta_i) - N_{i+1} q_{i+2} - N_{i+2} q_{i+1}) / (d_i det),
// with q_k = theta_k / sin(theta_k): one division per triangle, no sine of the half perimeter.
// A triangle coplanar with the point (det = 0) contributes nothing, as in the paper.
//
// Points closer to the cage than the float tolerance (half perimeter within GAP_TOLERANCE of pi,
// or a corner nearer than NEAR_TOLERANCE, or every corner farther than FAR_TOLERANCE) are flagged: the host re-evaluates them in float64.

#define CAT_(a, b) a##b
#define CAT(a, b) CAT_(a, b)
typedef CAT(REAL, LANES) realv;
#define vloadv CAT(vload, LANES)
#define vstorev CAT(vstore, LANES)

#ifndef GAP_TOLERANCE
#define GAP_TOLERANCE 1e-3
#endif
#ifndef FAR_TOLERANCE
#define FAR_TOLERANCE 50
#endif
#ifndef NEAR_TOLERANCE
#define NEAR_TOLERANCE 1e-3
#endif

#define PI_R ((REAL)3.14159265358979323846)

// Everything the triangle loop needs of one corner: unit direction and inverse distance.
#define CORNER(V, ux, uy, uz, inv_d)                                   \
    {                                                                  \
        const CAT(REAL, 4) corner = (V);                               \
        realv dx = corner.x - px, dy = corner.y - py, dz = corner.z - pz; \
        realv d2 = dx * dx + dy * dy + dz * dz;                        \
        nearest2 = fmin(nearest2, d2);                                 \
        inv_d = rsqrt(fmax(d2, (REAL)1e-30));                          \
        ux = dx * inv_d; uy = dy * inv_d; uz = dz * inv_d;             \
    }

// Half the angle between two unit vectors from a = sin(half) (half the chord) and b = cos(half).
// float: asin on [0, 1/sqrt 2] by a degree-6 polynomial (relative error 1.7e-8), the larger half
// by pi/2 - asin(b); double: the library's asin.
#ifdef USE_BUILTIN_ASIN
#define HALF_ANGLE(a, b) asin(a)
#else
#define ASIN_POLY(z) ((((((((REAL)0.1096578175018236 * z + (REAL)-0.08975323901701868) * z +        \
                        (REAL)0.07503383247779483) * z + (REAL)0.017035431892362795) * z +    \
                      (REAL)0.04639299242585945) * z + (REAL)0.0748933907958892) * z +        \
                    (REAL)0.16666882977683325))
#define HALF_ANGLE(a, b) half_angle_reduced(a, b)
inline realv half_angle_reduced(realv a, realv b)
{
    const realv m = fmin(a, b), z = m * m;
    const realv p = m + m * z * ASIN_POLY(z);
    return select((REAL)1.57079632679489662 - p, p, a <= b);
}
#endif

// Per edge: angle theta, sin(theta), q = theta / sin(theta), L = 1 - cos(theta).
#define EDGE(ax, ay, az, bx, by, bz, theta, sn, q, L)                  \
    {                                                                  \
        realv ex = ax - bx, ey = ay - by, ez = az - bz;                \
        realv a2 = fmin((REAL)0.25 * (ex * ex + ey * ey + ez * ez), (REAL)1); \
        realv a = sqrt(a2), b = sqrt((REAL)1 - a2);                    \
        theta = (REAL)2 * HALF_ANGLE(a, b);                            \
        sn = (REAL)2 * a * b;                                          \
        q = select((realv)(REAL)1, theta / sn, sn > (REAL)1e-30);      \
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
    realv smallest_gap = (realv)(REAL)10;                                              \
    realv nearest2 = (realv)(REAL)1e30;

// One triangle's contribution from its corners (u, 1/d) and its edges (theta, sin, q, L),
// edge k being the one opposite corner k.
#define ADD_TRIANGLE                                                                   \
    {                                                                                  \
        const realv det = ax * (by * cz - bz * cy) + ay * (bz * cx - bx * cz) +        \
                          az * (bx * cy - by * cx);                                    \
        smallest_gap = fmin(smallest_gap, PI_R - (REAL)0.5 * (t0 + t1 + t2));          \
        const realv N0 = L1 + L2 - L0 - L1 * L2;                                       \
        const realv N1 = L2 + L0 - L1 - L2 * L0;                                       \
        const realv N2 = L0 + L1 - L2 - L0 * L1;                                       \
        const realv inv_det = select((realv)(REAL)0, (REAL)1 / det,                    \
                                     fabs(det) > (REAL)1e-30);                         \
        const realv w0 = (t0 * s0 - N1 * q2 - N2 * q1) * ida * inv_det;                \
        const realv w1 = (t1 * s1 - N2 * q0 - N0 * q2) * idb * inv_det;                \
        const realv w2 = (t2 * s2 - N0 * q1 - N1 * q0) * idc * inv_det;                \
        total += w0 + w1 + w2;                                                         \
        __global REAL *wa = w + ia * stride, *wb = w + ib * stride, *wc = w + ic * stride; \
        vstorev(vloadv(0, wa) + w0, 0, wa);                                            \
        vstorev(vloadv(0, wb) + w1, 0, wb);                                            \
        vstorev(vloadv(0, wc) + w2, 0, wc);                                            \
    }

// Normalise, then flag the points the float tolerance cannot resolve: near a face, an edge or
// a corner, far from every corner, or with a vanishing total weight.
#define END_POINTS                                                                     \
    const realv inv_total = (REAL)1 / total;                                           \
    for (int v = 0; v < n_vertices; ++v)                                               \
        vstorev(vloadv(0, w + v * stride) * inv_total, 0, w + v * stride);             \
    const REAL nearest_tol2 = (REAL)NEAR_TOLERANCE * (REAL)NEAR_TOLERANCE;             \
    const REAL farthest_tol2 = (REAL)FAR_TOLERANCE * (REAL)FAR_TOLERANCE;              \
    REAL gap[LANES], near2[LANES], tot[LANES];                                         \
    vstorev(smallest_gap, 0, gap);                                                     \
    vstorev(nearest2, 0, near2);                                                       \
    vstorev(total, 0, tot);                                                            \
    for (int k = 0; k < LANES; ++k)                                                    \
        near_cage[g * LANES + k] = (gap[k] < (REAL)GAP_TOLERANCE) ||                   \
                                   (near2[k] < nearest_tol2) || (near2[k] > farthest_tol2) || \
                                   !(fabs(tot[k]) > (REAL)1e-20);

// Any device: every triangle computes its own corners and edges.
__kernel void mean_value_weights(__global const REAL *points,  // x[n_padded], y[n_padded], z[n_padded]
                                 __global const REAL *vertices,  // (n_vertices, 4)
                                 __global const int *triangles,  // (n_triangles, 4)
                                 const int n_vertices, const int n_triangles,
                                 const int n_padded,
                                 __global REAL *weights,         // (n_vertices, weight_stride)
                                 const int weight_stride, const int column_offset,
                                 __global int *near_cage)        // (n_padded)
{
    BEGIN_POINTS
    for (int t = 0; t < n_triangles; ++t) {
        const int ia = triangles[4 * t], ib = triangles[4 * t + 1], ic = triangles[4 * t + 2];
        realv ax, ay, az, bx, by, bz, cx, cy, cz, ida, idb, idc;
        CORNER(vload4(ia, vertices), ax, ay, az, ida);
        CORNER(vload4(ib, vertices), bx, by, bz, idb);
        CORNER(vload4(ic, vertices), cx, cy, cz, idc);
        realv t0, s0, q0, L0, t1, s1, q1, L1, t2, s2, q2, L2;
        EDGE(bx, by, bz, cx, cy, cz, t0, s0, q0, L0);
        EDGE(cx, cy, cz, ax, ay, az, t1, s1, q1, L1);
        EDGE(ax, ay, az, bx, by, bz, t2, s2, q2, L2);
        ADD_TRIANGLE
    }
    END_POINTS
}

// CPUs (one work-item per work-group, large local memory): corners and edges are computed once
// each into local memory, then every triangle reads its three of each. Per triangle this does
// half a corner and one and a half edges instead of three of each.
__kernel void mean_value_weights_shared(__global const REAL *points,
                                        __global const REAL *vertices,      // (n_vertices, 4)
                                        __global const int *triangles,      // (n_triangles, 4): corners
                                        __global const int *edges,          // (n_edges, 2): corners
                                        __global const int *triangle_edges, // (n_triangles, 4): edge opposite each corner
                                        const int n_vertices, const int n_triangles, const int n_edges,
                                        const int n_padded,
                                        __global REAL *weights,
                                        const int weight_stride, const int column_offset,
                                        __global int *near_cage,
                                        __local realv *corner_data,         // (n_vertices, 4): ux uy uz 1/d
                                        __local realv *edge_data)           // (n_edges, 4): theta sin q L
{
    BEGIN_POINTS
    for (int v = 0; v < n_vertices; ++v) {
        realv ux, uy, uz, inv_d;
        CORNER(vload4(v, vertices), ux, uy, uz, inv_d);
        corner_data[4 * v] = ux; corner_data[4 * v + 1] = uy;
        corner_data[4 * v + 2] = uz; corner_data[4 * v + 3] = inv_d;
    }
    for (int e = 0; e < n_edges; ++e) {
        const __local realv *a = corner_data + 4 * edges[2 * e], *b = corner_data + 4 * edges[2 * e + 1];
        realv theta, sn, q, L;
        EDGE(a[0], a[1], a[2], b[0], b[1], b[2], theta, sn, q, L);
        edge_data[4 * e] = theta; edge_data[4 * e + 1] = sn;
        edge_data[4 * e + 2] = q; edge_data[4 * e + 3] = L;
    }
    for (int t = 0; t < n_triangles; ++t) {
        const int ia = triangles[4 * t], ib = triangles[4 * t + 1], ic = triangles[4 * t + 2];
        const __local realv *A = corner_data + 4 * ia, *B = corner_data + 4 * ib, *C = corner_data + 4 * ic;
        const realv ax = A[0], ay = A[1], az = A[2], ida = A[3];
        const realv bx = B[0], by = B[1], bz = B[2], idb = B[3];
        const realv cx = C[0], cy = C[1], cz = C[2], idc = C[3];
        const __local realv *E0 = edge_data + 4 * triangle_edges[4 * t];
        const __local realv *E1 = edge_data + 4 * triangle_edges[4 * t + 1];
        const __local realv *E2 = edge_data + 4 * triangle_edges[4 * t + 2];
        const realv t0 = E0[0], s0 = E0[1], q0 = E0[2], L0 = E0[3];
        const realv t1 = E1[0], s1 = E1[1], q1 = E1[2], L1 = E1[3];
        const realv t2 = E2[0], s2 = E2[1], q2 = E2[2], L2 = E2[3];
        ADD_TRIANGLE
    }
    END_POINTS
}
