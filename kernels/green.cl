// Green coordinates of points with respect to a closed triangle cage.
// Lipman, Levin, Cohen-Or, "Green coordinates", SIGGRAPH 2008 (interior formula; the exterior
// extension and points on the cage are finished on the host, see spacedeform/green.py).
//
// Build options: -DREAL=float|double -DLANES=<vector width> [-DGRADIENTS=1].
// One work-item evaluates LANES consecutive points held as explicit vectors (realv); outputs are
// stored row-major by coordinate: out[row * stride + column_offset + point], with
//   phi_v at row v, psi_t at row psi_row + t, and with GRADIENTS d/dx_k phi_v at row
//   (k + 1) * n_vertices + v and d/dx_k psi_t at row psi_row + (k + 1) * n_triangles + t.
//
// Per triangle t (unit normal N, area A, corners c_v, edge vectors d_v = c_{v+1} - c_{v+2}) and
// point x, with e_v = c_v - x, r_v = |e_v|:
//   h = N . e_0 (distance to the plane, positive on the inner side), l_v = (d_v x N) . e_{v+2},
//   Omega = atan2(2A h, r0 r1 r2 + sum_v (e_{v+1} . e_{v+2}) r_v) / (2 pi)  (signed solid angle / 4 pi,
//   Van Oosterom & Strackee), and per edge v, with a = e_{v+1}, b = e_{v+2}, |d| = |d_v|:
//   P = |a||b| + a.b (as |a x b|^2 / (|a||b| - a.b) when a.b < 0: no cancellation near the edge),
//   C_v = log((R + |d|) / (R - |d|)) / (4 pi |d|) = log1p(|d| (R + |d|) / P) / (4 pi |d|), R = |a| + |b|.
// The reference code's Pt . J_v / (2A) and psi are rewritten as
//   phi_v += (-Omega l_v + h sum_u C_u G_uv) / (2A),   G_uv = d_u . d_v,
//   psi_t  = -Omega h - sum_v C_v l_v,
// (J_v = e_{v+2} x d_v, N . J_v = l_v, (N x d_u) . J_v = h G_uv). Gradients (chain rule):
//   grad h = -N, grad l_v = -m_v, grad C_v = (a/|a| + b/|b|) / (4 pi P),
//   grad Omega = sum over edges of (a x b) R / (|a||b| P) / (4 pi)  (Biot-Savart of the edges).
//
// Flags (points the host re-evaluates in float64): within NEAR_TOLERANCE of a corner, an edge or a
// face, farther than FAR_TOLERANCE from every corner, a non-finite result, or a rounding estimate
// above ERROR_TOLERANCE: ROUNDING * sqrt(sum over triangles of |terms|^2), the typical size of
// independent per-triangle rounding errors (the worst case, sum |terms|, grows with the triangle
// count and would flag every point of a fine cage while the measured errors stay near 1e-7).

#define CAT_(a, b) a##b
#define CAT(a, b) CAT_(a, b)
typedef CAT(REAL, LANES) realv;
typedef CAT(REAL, 4) real4;
#define vloadv CAT(vload, LANES)
#define vstorev CAT(vstore, LANES)
#define CORNER_VALUES 5  // ex, ey, ez, r, 1/r
#ifdef GRADIENTS
#define EDGE_VALUES 8    // C, a.b, grad C (3), K (3)
#else
#define EDGE_VALUES 2    // C, a.b
#endif
#define TRIANGLE_VALUES 24

#ifndef NEAR_TOLERANCE
#define NEAR_TOLERANCE 1e-3
#endif
#ifndef FAR_TOLERANCE
#define FAR_TOLERANCE 50
#endif
#ifndef ERROR_TOLERANCE
#define ERROR_TOLERANCE 1e-5
#endif
#ifndef ROUNDING
#define ROUNDING 6e-8
#endif

#define INV_2PI ((REAL)0.15915494309189535)

// atan2: the library's in double; in float, atan on [0, 1] by a degree-8 polynomial in t^2
// (absolute error 2.3e-8) and the usual octant reduction -- the library's vector atan2 halves
// this kernel's throughput on PoCL.
#ifdef FLOAT_ATAN2
inline realv solid_angle_atan2(realv y, realv x)
{
    const realv ax = fabs(x), ay = fabs(y);
    const realv big = fmax(ax, ay), small = fmin(ax, ay);
    const realv t = select(small / big, (realv)(REAL)0, big == (REAL)0);
    const realv s = t * t;
    const realv p = t * (((((((((REAL)0.0029327619364111143 * s + (REAL)-0.016413190395106858) * s + (REAL)0.04327824173895701) * s + (REAL)-0.07556900202173726) * s + (REAL)0.1066748690215829) * s + (REAL)-0.14211106054468678) * s + (REAL)0.1999369431937983) * s + (REAL)-0.33333137974717497) * s + (REAL)0.9999999937538805);
    realv r = select(p, (REAL)1.5707963267948966 - p, ay > ax);
    r = select(r, (REAL)3.141592653589793 - r, x < (REAL)0);
    return copysign(r, y);
}
#else
#define solid_angle_atan2 atan2
#endif
#define INV_4PI ((REAL)0.07957747154594767)

#define CORNER(V, ex, ey, ez, r, inv_r)                                 \
    {                                                                  \
        const real4 corner = (V);                                      \
        ex = corner.x - px; ey = corner.y - py; ez = corner.z - pz;    \
        const realv r2 = ex * ex + ey * ey + ez * ez;                  \
        nearest2 = fmin(nearest2, r2);                                 \
        inv_r = rsqrt(fmax(r2, (REAL)1e-30));                          \
        r = r2 * inv_r;                                                \
    }

// Edge from corner a to corner b, exact length L: C, the dot a.b, and with GRADIENTS grad C and
// the Biot-Savart vector K = (a x b) R / (|a||b| P).
#define EDGE_COMMON(ax, ay, az, ra, ira, bx, by, bz, rb, irb, L, C, D)      \
        D = ax * bx + ay * by + az * bz;                               \
        const realv ab = ra * rb;                                      \
        const realv w_x = ay * bz - az * by, w_y = az * bx - ax * bz, w_z = ax * by - ay * bx; \
        const realv c2 = w_x * w_x + w_y * w_y + w_z * w_z;            \
        const realv P = select(ab + D, c2 / (ab - D), D < (REAL)0);    \
        const realv R = ra + rb;                                       \
        C = log1p((L) * (R + (L)) / P) * (INV_4PI / (L));              \
        near_edge = fmin(near_edge, select((realv)(REAL)1e30, c2, D < (REAL)0) / ((L) * (L)));

#ifdef GRADIENTS
#define EDGE(ax, ay, az, ra, ira, bx, by, bz, rb, irb, L, C, D, gx, gy, gz, kx, ky, kz) \
    {                                                                  \
        EDGE_COMMON(ax, ay, az, ra, ira, bx, by, bz, rb, irb, L, C, D)      \
        const realv iP = INV_4PI / P;                                  \
        gx = (ax * ira + bx * irb) * iP; gy = (ay * ira + by * irb) * iP; gz = (az * ira + bz * irb) * iP; \
        const realv s = R / (ab * P);                                  \
        kx = w_x * s; ky = w_y * s; kz = w_z * s;                      \
    }
#else
#define EDGE(ax, ay, az, ra, ira, bx, by, bz, rb, irb, L, C, D)        \
    { EDGE_COMMON(ax, ay, az, ra, ira, bx, by, bz, rb, irb, L, C, D) }
#endif

#define BEGIN_POINTS                                                                   \
    const size_t g = get_global_id(0);                                                 \
    const realv px = vloadv(g, points);                                                \
    const realv py = vloadv(g, points + n_padded);                                     \
    const realv pz = vloadv(g, points + 2 * (size_t)n_padded);                         \
    __global REAL *w = out + column_offset + g * LANES;                                \
    const size_t stride = (size_t)out_stride;                                          \
    for (int v = 0; v < n_vertices * PHI_BLOCKS; ++v)                                   \
        vstorev((realv)(REAL)0, 0, w + v * stride);                                    \
    realv roundoff = (realv)(REAL)0;                                                   \
    realv near_face = (realv)(REAL)0;                                                  \
    realv near_edge = (realv)(REAL)1e30;                                               \
    realv nearest2 = (realv)(REAL)1e30;

#ifdef GRADIENTS
#define PHI_BLOCKS 4
#else
#define PHI_BLOCKS 1
#endif

#define ADD3(row, value) { __global REAL *q_ = w + (size_t)(row) * stride; vstorev(vloadv(0, q_) + (value), 0, q_); }

// One triangle: corners (e*, r*) as a*, b*, c* (corners 0, 1, 2), edges 0, 1, 2 (opposite corners)
// with C*, D* (and gradients g*, K* already oriented from corner v+1 to corner v+2).
#define ADD_TRIANGLE                                                                   \
    {                                                                                  \
        __global const REAL *k = tri_constants + TRIANGLE_VALUES * t;                \
        const REAL Nx = k[0], Ny = k[1], Nz = k[2], two_area = k[3], inv2a = k[4];     \
        const realv h = Nx * ax + Ny * ay + Nz * az;                                   \
        const realv div = ra * rb * rc + D0 * ra + D1 * rb + D2 * rc;                  \
        const realv om = solid_angle_atan2(two_area * h, div) * INV_2PI;                           \
        const realv l0 = k[8] * cx + k[9] * cy + k[10] * cz;                           \
        const realv l1 = k[11] * ax + k[12] * ay + k[13] * az;                         \
        const realv l2 = k[14] * bx + k[15] * by + k[16] * bz;                         \
        const realv s0 = C0 * k[17] + C1 * k[20] + C2 * k[21];                         \
        const realv s1 = C0 * k[20] + C1 * k[18] + C2 * k[22];                         \
        const realv s2 = C0 * k[21] + C1 * k[22] + C2 * k[19];                         \
        const realv f0 = (h * s0 - om * l0) * inv2a;                                   \
        const realv f1 = (h * s1 - om * l1) * inv2a;                                   \
        const realv f2 = (h * s2 - om * l2) * inv2a;                                   \
        const realv ps = -om * h - (C0 * l0 + C1 * l1 + C2 * l2);                      \
        ADD3(ia, f0) ADD3(ib, f1) ADD3(ic, f2)                                         \
        vstorev(ps, 0, w + (size_t)(psi_row + t) * stride);                            \
        {                                                                              \
            const realv size = (fabs(om) * (fabs(l0) + fabs(l1) + fabs(l2)) +          \
                                fabs(h) * (C0 + C1 + C2) * k[5]) * inv2a;              \
            roundoff += size * size;                                                   \
        }                                                                              \
        near_face = select(near_face, (realv)(REAL)1,                                  \
                           (fabs(h) < (REAL)NEAR_TOLERANCE) & (fabs(om) > (REAL)0.02)); \
        TRIANGLE_GRADIENTS                                                             \
    }

#ifdef GRADIENTS
#define GRAD_PHI(row, lv, sv, m0, m1, m2, gs)                                          \
    {                                                                                  \
        ADD3((row) + n_vertices, (-gox * lv + om * k[m0] - Nx * sv + h * gs##x) * inv2a) \
        ADD3((row) + 2 * n_vertices, (-goy * lv + om * k[m1] - Ny * sv + h * gs##y) * inv2a) \
        ADD3((row) + 3 * n_vertices, (-goz * lv + om * k[m2] - Nz * sv + h * gs##z) * inv2a) \
    }
#define TRIANGLE_GRADIENTS                                                             \
    {                                                                                  \
        const realv gox = (K0x + K1x + K2x) * INV_4PI;                                 \
        const realv goy = (K0y + K1y + K2y) * INV_4PI;                                 \
        const realv goz = (K0z + K1z + K2z) * INV_4PI;                                 \
        const realv gs0x = g0x * k[17] + g1x * k[20] + g2x * k[21];                    \
        const realv gs0y = g0y * k[17] + g1y * k[20] + g2y * k[21];                    \
        const realv gs0z = g0z * k[17] + g1z * k[20] + g2z * k[21];                    \
        const realv gs1x = g0x * k[20] + g1x * k[18] + g2x * k[22];                    \
        const realv gs1y = g0y * k[20] + g1y * k[18] + g2y * k[22];                    \
        const realv gs1z = g0z * k[20] + g1z * k[18] + g2z * k[22];                    \
        const realv gs2x = g0x * k[21] + g1x * k[22] + g2x * k[19];                    \
        const realv gs2y = g0y * k[21] + g1y * k[22] + g2y * k[19];                    \
        const realv gs2z = g0z * k[21] + g1z * k[22] + g2z * k[19];                    \
        GRAD_PHI(ia, l0, s0, 8, 9, 10, gs0)                                            \
        GRAD_PHI(ib, l1, s1, 11, 12, 13, gs1)                                          \
        GRAD_PHI(ic, l2, s2, 14, 15, 16, gs2)                                          \
        const realv psx = -gox * h + om * Nx - (g0x * l0 + g1x * l1 + g2x * l2)        \
                          + (C0 * k[8] + C1 * k[11] + C2 * k[14]);          \
        const realv psy = -goy * h + om * Ny - (g0y * l0 + g1y * l1 + g2y * l2)        \
                          + (C0 * k[9] + C1 * k[12] + C2 * k[15]);          \
        const realv psz = -goz * h + om * Nz - (g0z * l0 + g1z * l1 + g2z * l2)        \
                          + (C0 * k[10] + C1 * k[13] + C2 * k[16]);         \
        vstorev(psx, 0, w + (size_t)(psi_row + n_triangles + t) * stride);             \
        vstorev(psy, 0, w + (size_t)(psi_row + 2 * n_triangles + t) * stride);         \
        vstorev(psz, 0, w + (size_t)(psi_row + 3 * n_triangles + t) * stride);         \
    }
#else
#define TRIANGLE_GRADIENTS
#endif

#define END_POINTS                                                                     \
    const REAL near2_tol = (REAL)NEAR_TOLERANCE * (REAL)NEAR_TOLERANCE;                \
    const REAL far2_tol = (REAL)FAR_TOLERANCE * (REAL)FAR_TOLERANCE;                   \
    REAL near2[LANES], nearf[LANES], neare[LANES], err[LANES];                         \
    vstorev(nearest2, 0, near2);                                                       \
    vstorev(near_face, 0, nearf);                                                      \
    vstorev(near_edge, 0, neare);                                                      \
    vstorev(roundoff, 0, err);                                                         \
    for (int q = 0; q < LANES; ++q)                                                    \
        flags[g * LANES + q] = (near2[q] < near2_tol) || (near2[q] > far2_tol) ||       \
                               (nearf[q] > (REAL)0.5) || (neare[q] < near2_tol) ||     \
                               !(sqrt(err[q]) * (REAL)ROUNDING <= (REAL)ERROR_TOLERANCE);

// Any device: every triangle computes its own corners and edges.
__kernel void green_coordinates(__global const REAL *points,        // x[n_padded], y[], z[]
                                __global const REAL *vertices,      // (n_vertices, 4)
                                __global const int *triangles,      // (n_triangles, 4)
                                __global const REAL *tri_constants, // (n_triangles, TRIANGLE_VALUES)
                                __global const REAL *edge_lengths,  // (n_triangles, 4): |d_0|, |d_1|, |d_2|
                                const int n_vertices, const int n_triangles, const int n_padded,
                                __global REAL *out, const int out_stride, const int column_offset,
                                const int psi_row, __global int *flags)
{
    BEGIN_POINTS
    for (int t = 0; t < n_triangles; ++t) {
        const int ia = triangles[4 * t], ib = triangles[4 * t + 1], ic = triangles[4 * t + 2];
        realv ax, ay, az, ra, ira, bx, by, bz, rb, irb, cx, cy, cz, rc, irc;
        CORNER(vload4(ia, vertices), ax, ay, az, ra, ira);
        CORNER(vload4(ib, vertices), bx, by, bz, rb, irb);
        CORNER(vload4(ic, vertices), cx, cy, cz, rc, irc);
        const real4 L = vload4(t, edge_lengths);
        realv C0, D0, C1, D1, C2, D2;
#ifdef GRADIENTS
        realv g0x, g0y, g0z, K0x, K0y, K0z, g1x, g1y, g1z, K1x, K1y, K1z, g2x, g2y, g2z, K2x, K2y, K2z;
        EDGE(bx, by, bz, rb, irb, cx, cy, cz, rc, irc, L.x, C0, D0, g0x, g0y, g0z, K0x, K0y, K0z)
        EDGE(cx, cy, cz, rc, irc, ax, ay, az, ra, ira, L.y, C1, D1, g1x, g1y, g1z, K1x, K1y, K1z)
        EDGE(ax, ay, az, ra, ira, bx, by, bz, rb, irb, L.z, C2, D2, g2x, g2y, g2z, K2x, K2y, K2z)
#else
        EDGE(bx, by, bz, rb, irb, cx, cy, cz, rc, irc, L.x, C0, D0)
        EDGE(cx, cy, cz, rc, irc, ax, ay, az, ra, ira, L.y, C1, D1)
        EDGE(ax, ay, az, ra, ira, bx, by, bz, rb, irb, L.z, C2, D2)
#endif
        ADD_TRIANGLE
    }
    END_POINTS
}

// CPUs (one work-item per work-group, large local memory): corners and edges computed once each
// into local memory; every triangle reads its three of each (edges oriented by a sign).
__kernel void green_coordinates_shared(__global const REAL *points,
                                       __global const REAL *vertices,      // (n_vertices, 4)
                                       __global const int *triangles,      // (n_triangles, 4)
                                       __global const REAL *tri_constants,
                                       __global const int *edges,          // (n_edges, 2)
                                       __global const REAL *edge_lengths_e,// (n_edges)
                                       __global const int *triangle_edges, // (n_triangles, 4): edge, or ~edge when reversed
                                       const int n_vertices, const int n_triangles, const int n_edges,
                                       const int n_padded,
                                       __global REAL *out, const int out_stride, const int column_offset,
                                       const int psi_row, __global int *flags,
                                       __local realv *corner_data, __local realv *edge_data)
{
    BEGIN_POINTS
    for (int v = 0; v < n_vertices; ++v) {
        __local realv *c = corner_data + CORNER_VALUES * v;
        CORNER(vload4(v, vertices), c[0], c[1], c[2], c[3], c[4]);
    }
    for (int e = 0; e < n_edges; ++e) {
        const __local realv *A = corner_data + CORNER_VALUES * edges[2 * e];
        const __local realv *B = corner_data + CORNER_VALUES * edges[2 * e + 1];
        __local realv *o = edge_data + EDGE_VALUES * e;
        const realv ax = A[0], ay = A[1], az = A[2], ra = A[3], ira = A[4];
        const realv bx = B[0], by = B[1], bz = B[2], rb = B[3], irb = B[4];
        const REAL L = edge_lengths_e[e];
#ifdef GRADIENTS
        EDGE(ax, ay, az, ra, ira, bx, by, bz, rb, irb, L, o[0], o[1], o[2], o[3], o[4], o[5], o[6], o[7])
#else
        EDGE(ax, ay, az, ra, ira, bx, by, bz, rb, irb, L, o[0], o[1])
#endif
    }
    for (int t = 0; t < n_triangles; ++t) {
        const int ia = triangles[4 * t], ib = triangles[4 * t + 1], ic = triangles[4 * t + 2];
        const __local realv *A = corner_data + CORNER_VALUES * ia;
        const __local realv *B = corner_data + CORNER_VALUES * ib;
        const __local realv *Cc = corner_data + CORNER_VALUES * ic;
        const realv ax = A[0], ay = A[1], az = A[2], ra = A[3];
        const realv bx = B[0], by = B[1], bz = B[2], rb = B[3];
        const realv cx = Cc[0], cy = Cc[1], cz = Cc[2], rc = Cc[3];
        const int te0 = triangle_edges[4 * t], te1 = triangle_edges[4 * t + 1], te2 = triangle_edges[4 * t + 2];
        const __local realv *E0 = edge_data + EDGE_VALUES * (te0 < 0 ? ~te0 : te0);
        const __local realv *E1 = edge_data + EDGE_VALUES * (te1 < 0 ? ~te1 : te1);
        const __local realv *E2 = edge_data + EDGE_VALUES * (te2 < 0 ? ~te2 : te2);
        const realv C0 = E0[0], D0 = E0[1], C1 = E1[0], D1 = E1[1], C2 = E2[0], D2 = E2[1];
#ifdef GRADIENTS
        const REAL s0 = te0 < 0 ? (REAL)-1 : (REAL)1, s1 = te1 < 0 ? (REAL)-1 : (REAL)1,
                   s2 = te2 < 0 ? (REAL)-1 : (REAL)1;
        const realv g0x = E0[2], g0y = E0[3], g0z = E0[4], K0x = s0 * E0[5], K0y = s0 * E0[6], K0z = s0 * E0[7];
        const realv g1x = E1[2], g1y = E1[3], g1z = E1[4], K1x = s1 * E1[5], K1y = s1 * E1[6], K1z = s1 * E1[7];
        const realv g2x = E2[2], g2y = E2[3], g2z = E2[4], K2x = s2 * E2[5], K2y = s2 * E2[6], K2z = s2 * E2[7];
#endif
        ADD_TRIANGLE
    }
    END_POINTS
}
