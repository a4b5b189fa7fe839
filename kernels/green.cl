// Green coordinates of points with respect to a closed triangle cage.
// Lipman, Levin, Cohen-Or, "Green coordinates", SIGGRAPH 2008 (interior formula; the exterior
// extension and points on the cage are finished on the host, see spacedeform/coordinates/green.py).
//
// Build options: -DREAL=float|double -DLANES=<vector width> [-DGRADIENTS=1] [-DFLOAT_ATAN2=1]
// [-DFLOAT_LOG1P=1] (float only: polynomial atan2 and log1p) [-DNONTEMPORAL=1] (CPUs: streaming
// stores of the rows in the shared kernel) [-DPORTABLE_SHUFFLES=1] (the shared kernel's
// transposes with OpenCL's shuffle2 instead of clang's __builtin_shufflevector) [-DPOINT_MAJOR=1]
// (point-major storage, below).
//
// Cost (measured on PoCL, AVX-512, 2 cores; see benchmarks/RESULTS.md, bench_green): one vector
// division per edge (1/P, the gradients reuse it and 1/|a| 1/|b|) and one per triangle (atan2);
// the library's vector log1p (two divisions, a branch) replaced by a polynomial (-20% time);
// phi rows accumulated in local memory and written once (rows of out are a column count apart
// and alias in cache); rows written with streaming stores into 64-byte aligned storage
// (-30% without gradients, -50% with: no read of each output line before its write).
// One work-item evaluates LANES consecutive points held as explicit vectors (realv). A point's
// rows are: phi_v at row v, psi_t at row psi_row + t, and with GRADIENTS d/dx_k phi_v at row
// (k + 1) * n_vertices + v and d/dx_k psi_t at row psi_row + (k + 1) * n_triangles + t. They are
// stored row-major by coordinate, out[row * stride + column_offset + point], or with POINT_MAJOR
// point-major, out[(first_point + point) * out_stride + row]: the shared kernel writes that
// itself, the other one's rows are transposed by rows_to_points.
// Points and cage are in the normalized frame (units of the cage size); psi is stored times
// psi_scale and the gradients of phi times grad_scale, i.e. in the caller's units. Also stored per
// point: the winding number (sum of the signed solid angles / 4 pi, = sum of phi) and the flags.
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

#include "prelude.cl"
#include "tolerances.cl"
#define CORNER_VALUES 5  // ex, ey, ez, r, 1/r
#ifdef GRADIENTS
#define EDGE_VALUES 6    // C, a.b, grad C (3), S (K = (a x b) S)
#else
#define EDGE_VALUES 2    // C, a.b
#endif
#define TRIANGLE_VALUES 24


#define INV_2PI ((REAL)0.15915494309189535)

#include "atan2.cl"
#define INV_4PI ((REAL)0.07957747154594767)

// log1p of x >= 0: the library's in double; in float, u = 1 + x = 2^k m with m in [sqrt(1/2), sqrt(2)),
// log(m) = f - f^2/2 + f^3 P(f), f = m - 1 (f = x itself when k = 0, exact), P Cephes' logf
// polynomial (relative error 7.6e-8), plus the rounding of 1 + x, (x - (u - 1)) / u, with 1/u from
// one Newton step (the correction is below 6e-8, it needs no more). Branch-free, no division: the
// library's vector log1p has two divisions and a branch. Infinity and NaN are passed through.
#ifdef FLOAT_LOG1P
typedef CAT(int, LANES) intv;
#define as_intv CAT(as_int, LANES)
#define as_realv CAT(as_float, LANES)
#define convert_realv CAT(convert_float, LANES)
inline realv log1p_positive(realv x)
{
    const realv u = (REAL)1 + x;
    const intv iu = as_intv(u) + (0x3f800000 - 0x3f3504f3);
    const intv k = (iu >> 23) - 127;
    const realv m = as_realv((iu & 0x007fffff) + 0x3f3504f3);
    const realv f = select(m - (REAL)1, x, k == 0);
    const realv z = f * f;
    const realv p = ((((((((0.070376836292f * f - 0.11514610310f) * f + 0.11676998740f) * f
        - 0.12420140846f) * f + 0.14249322787f) * f - 0.16668057665f) * f + 0.20000714765f) * f
        - 0.24999993993f) * f + 0.33333331174f);
    const realv fk = convert_realv(k);
    realv r0 = (REAL)2.1213203 - m;                              // ~1/m, then one Newton step
    r0 = r0 * ((REAL)2 - m * r0);
    const realv scale = as_realv((127 - k) << 23);               // 2^-k
    const realv correction = select((x - (u - (REAL)1)) * scale * r0, (realv)(REAL)0, k == 0);
    const realv r = fk * (REAL)0.693359375 + (f + (z * (f * p - (REAL)0.5) + (fk * (REAL)-2.12194440e-4 + correction)));
    return select(r, x, !(x < (REAL)INFINITY));
}
#else
#define log1p_positive log1p
#endif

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
// S = R / (|a||b| P) / (4 pi), the scale of the Biot-Savart vector K = (a x b) S (computed per
// triangle from its own corners, oriented: storing K would take 3 values per edge, not 1).
#define EDGE_COMMON(ax, ay, az, ra, ira, bx, by, bz, rb, irb, L, C, D)      \
        D = ax * bx + ay * by + az * bz;                               \
        const realv ab = ra * rb;                                      \
        const realv w_x = ay * bz - az * by, w_y = az * bx - ax * bz, w_z = ax * by - ay * bx; \
        const realv c2 = w_x * w_x + w_y * w_y + w_z * w_z;            \
        const realv inv_den = (REAL)1 / select(ab + D, c2, D < (REAL)0); \
        const realv iP = select(inv_den, (ab - D) * inv_den, D < (REAL)0); /* 1 / P */ \
        const realv R = ra + rb;                                       \
        C = log1p_positive((L) * (R + (L)) * iP) * (INV_4PI / (L));    \
        near_edge = fmin(near_edge, select((realv)(REAL)1e30, c2, D < (REAL)0) * ((REAL)1 / ((L) * (L))));

#ifdef GRADIENTS
#define EDGE(ax, ay, az, ra, ira, bx, by, bz, rb, irb, L, C, D, gx, gy, gz, S) \
    {                                                                  \
        EDGE_COMMON(ax, ay, az, ra, ira, bx, by, bz, rb, irb, L, C, D)      \
        const realv iP4 = INV_4PI * iP;                                \
        gx = (ax * ira + bx * irb) * iP4; gy = (ay * ira + by * irb) * iP4; gz = (az * ira + bz * irb) * iP4; \
        S = R * iP * (ira * irb) * INV_4PI;                            \
    }
#else
#define EDGE(ax, ay, az, ra, ira, bx, by, bz, rb, irb, L, C, D)        \
    { EDGE_COMMON(ax, ay, az, ra, ira, bx, by, bz, rb, irb, L, C, D) }
#endif

#define BEGIN_POINTS(vector_index)                                                     \
    const size_t g = (vector_index);                                                   \
    const realv px = vloadv(g, points);                                                \
    const realv py = vloadv(g, points + n_padded);                                     \
    const realv pz = vloadv(g, points + 2 * (size_t)n_padded);                         \
    realv roundoff = (realv)(REAL)0;                                                   \
    realv near_face = (realv)(REAL)0;                                                  \
    realv near_edge = (realv)(REAL)1e30;                                               \
    realv nearest2 = (realv)(REAL)1e30;                                                \
    realv wind = (realv)(REAL)0;

#ifdef GRADIENTS
#define PHI_BLOCKS 4
#else
#define PHI_BLOCKS 1
#endif

// phi rows (and their gradients) are read-modified-written by every triangle: in global memory
// (ZERO_PHI_GLOBAL, ADD_GLOBAL) or, in the shared kernel, in a contiguous, aligned local array
// written out once at the end (rows of out are a whole column count apart: they alias in cache).
#define ZERO_PHI_GLOBAL                                                                \
    for (int v = 0; v < n_vertices * PHI_BLOCKS; ++v)                                  \
        vstorev((realv)(REAL)0, 0, w + v * stride);
#define ADD_GLOBAL(row, value) { __global REAL *q_ = w + (size_t)(row) * stride; vstorev(vloadv(0, q_) + (value), 0, q_); }
// Row stores (written once): STORE_PLAIN, or STORE_STREAM (prelude.cl) where rows are aligned.

// One triangle: corners (e*, r*) as a*, b*, c* (corners 0, 1, 2), edges 0, 1, 2 (opposite corners)
// with C*, D* (and gradients g*, K* already oriented from corner v+1 to corner v+2, K* / 4 pi).
// Constants k: N (0-2), 2A (3), 1/2A (4), max |G_uv| / 2A (5), m_v / 2A (8-16), G / 2A (17-22:
// G00, G11, G22, G01, G02, G12), so that l* below are l_v / 2A and s* are sum_u C_u G_uv / 2A.
#define ADD_TRIANGLE                                                                   \
    {                                                                                  \
        __global const REAL *k = tri_constants + TRIANGLE_VALUES * t;                \
        const REAL Nx = k[0], Ny = k[1], Nz = k[2], two_area = k[3];                   \
        const realv h = Nx * ax + Ny * ay + Nz * az;                                   \
        const realv div = ra * rb * rc + D0 * ra + D1 * rb + D2 * rc;                  \
        const realv om = solid_angle_atan2(two_area * h, div) * INV_2PI;               \
        const realv l0 = k[8] * cx + k[9] * cy + k[10] * cz;                           \
        const realv l1 = k[11] * ax + k[12] * ay + k[13] * az;                         \
        const realv l2 = k[14] * bx + k[15] * by + k[16] * bz;                         \
        const realv s0 = C0 * k[17] + C1 * k[20] + C2 * k[21];                         \
        const realv s1 = C0 * k[20] + C1 * k[18] + C2 * k[22];                         \
        const realv s2 = C0 * k[21] + C1 * k[22] + C2 * k[19];                         \
        ADD3(ia, h * s0 - om * l0) ADD3(ib, h * s1 - om * l1) ADD3(ic, h * s2 - om * l2) \
        const realv ps = -om * h - two_area * (C0 * l0 + C1 * l1 + C2 * l2);           \
        wind += om;                                                                    \
        STORE_ROW(ps * psi_scale, psi_row + t)                  \
        {                                                                              \
            const realv size = fabs(om) * (fabs(l0) + fabs(l1) + fabs(l2)) +           \
                               fabs(h) * (C0 + C1 + C2) * k[5];                        \
            roundoff += size * size;                                                   \
        }                                                                              \
        near_face = select(near_face, (realv)(REAL)1,                                  \
                           (fabs(h) < (REAL)NEAR_TOLERANCE) & (fabs(om) > (REAL)0.02)); \
        TRIANGLE_GRADIENTS                                                             \
    }

// grad phi_v = (-grad(Omega) l_v + Omega m_v - N s_v + h grad(s_v)) / 2A
//            = -gO l*_v + Omega m*_v + sum_u G*_uv W_u,  W_u = h g_u - N C_u  (* = / 2A);
// grad psi   = -gO h + Omega N + 2A sum_u (C_u m*_u - g_u l*_u).
#ifdef GRADIENTS
#define GRAD_PHI(row, lv, m0, m1, m2, G0, G1, G2)                                      \
    {                                                                                  \
        ADD3G((row) + n_vertices, W0x * k[G0] + W1x * k[G1] + W2x * k[G2] + om * k[m0] - gox * lv) \
        ADD3G((row) + 2 * n_vertices, W0y * k[G0] + W1y * k[G1] + W2y * k[G2] + om * k[m1] - goy * lv) \
        ADD3G((row) + 3 * n_vertices, W0z * k[G0] + W1z * k[G1] + W2z * k[G2] + om * k[m2] - goz * lv) \
    }
#define TRIANGLE_GRADIENTS                                                             \
    {                                                                                  \
        /* grad Omega: the edges' K = (e_{v+1} x e_{v+2}) S_v, oriented by this triangle */ \
        const realv K0x = (by * cz - bz * cy) * S0, K0y = (bz * cx - bx * cz) * S0, K0z = (bx * cy - by * cx) * S0; \
        const realv K1x = (cy * az - cz * ay) * S1, K1y = (cz * ax - cx * az) * S1, K1z = (cx * ay - cy * ax) * S1; \
        const realv K2x = (ay * bz - az * by) * S2, K2y = (az * bx - ax * bz) * S2, K2z = (ax * by - ay * bx) * S2; \
        const realv gox = K0x + K1x + K2x, goy = K0y + K1y + K2y, goz = K0z + K1z + K2z; \
        const realv psx = om * Nx - gox * h + two_area * (C0 * k[8] + C1 * k[11] + C2 * k[14] \
                          - (g0x * l0 + g1x * l1 + g2x * l2));                         \
        STORE_ROW(psx, psi_row + n_triangles + t)                                      \
        const realv psy = om * Ny - goy * h + two_area * (C0 * k[9] + C1 * k[12] + C2 * k[15] \
                          - (g0y * l0 + g1y * l1 + g2y * l2));                         \
        STORE_ROW(psy, psi_row + 2 * n_triangles + t)                                  \
        const realv psz = om * Nz - goz * h + two_area * (C0 * k[10] + C1 * k[13] + C2 * k[16] \
                          - (g0z * l0 + g1z * l1 + g2z * l2));                         \
        STORE_ROW(psz, psi_row + 3 * n_triangles + t)                                  \
        const realv W0x = h * g0x - Nx * C0, W0y = h * g0y - Ny * C0, W0z = h * g0z - Nz * C0; \
        const realv W1x = h * g1x - Nx * C1, W1y = h * g1y - Ny * C1, W1z = h * g1z - Nz * C1; \
        const realv W2x = h * g2x - Nx * C2, W2y = h * g2y - Ny * C2, W2z = h * g2z - Nz * C2; \
        GRAD_PHI(ia, l0, 8, 9, 10, 17, 20, 21)                                         \
        GRAD_PHI(ib, l1, 11, 12, 13, 20, 18, 22)                                       \
        GRAD_PHI(ic, l2, 14, 15, 16, 21, 22, 19)                                       \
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
    vstorev(wind, g, winding);                                                         \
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
                                const int psi_row, __global int *flags,
                                __global REAL *winding, const REAL psi_scale, const REAL grad_scale)
{
#define ADD3 ADD_GLOBAL
#define STORE_ROW(value, row) STORE_PLAIN((value), w + (size_t)(row) * stride)
#define ADD3G(row, value) ADD_GLOBAL(row, (value) * grad_scale)
    BEGIN_POINTS(get_global_id(0))
    __global REAL *w = out + column_offset + g * LANES;
    const size_t stride = (size_t)out_stride;
    ZERO_PHI_GLOBAL
    for (int t = 0; t < n_triangles; ++t) {
        const int ia = triangles[4 * t], ib = triangles[4 * t + 1], ic = triangles[4 * t + 2];
        realv ax, ay, az, ra, ira, bx, by, bz, rb, irb, cx, cy, cz, rc, irc;
        CORNER(vload4(ia, vertices), ax, ay, az, ra, ira);
        CORNER(vload4(ib, vertices), bx, by, bz, rb, irb);
        CORNER(vload4(ic, vertices), cx, cy, cz, rc, irc);
        const real4 L = vload4(t, edge_lengths);
        realv C0, D0, C1, D1, C2, D2;
#ifdef GRADIENTS
        realv g0x, g0y, g0z, S0, g1x, g1y, g1z, S1, g2x, g2y, g2z, S2;
        EDGE(bx, by, bz, rb, irb, cx, cy, cz, rc, irc, L.x, C0, D0, g0x, g0y, g0z, S0)
        EDGE(cx, cy, cz, rc, irc, ax, ay, az, ra, ira, L.y, C1, D1, g1x, g1y, g1z, S1)
        EDGE(ax, ay, az, ra, ira, bx, by, bz, rb, irb, L.z, C2, D2, g2x, g2y, g2z, S2)
#else
        EDGE(bx, by, bz, rb, irb, cx, cy, cz, rc, irc, L.x, C0, D0)
        EDGE(cx, cy, cz, rc, irc, ax, ay, az, ra, ira, L.y, C1, D1)
        EDGE(ax, ay, az, ra, ira, bx, by, bz, rb, irb, L.z, C2, D2)
#endif
        ADD_TRIANGLE
    }
    END_POINTS
#undef ADD3
#undef ADD3G
#undef STORE_ROW
}

// The transpose of LANES x LANES values in registers: log2(LANES) stages, each swapping the
// off-diagonal blocks of size d between rows i and i + d with two-input shuffles (stage d swaps
// bit d of the row and lane indices; after every stage, m[q] holds lane q of every input row).
#if LANES == 16
#define SHUFFLE_8A 0, 1, 2, 3, 4, 5, 6, 7, 16, 17, 18, 19, 20, 21, 22, 23
#define SHUFFLE_8B 8, 9, 10, 11, 12, 13, 14, 15, 24, 25, 26, 27, 28, 29, 30, 31
#define SHUFFLE_4A 0, 1, 2, 3, 16, 17, 18, 19, 8, 9, 10, 11, 24, 25, 26, 27
#define SHUFFLE_4B 4, 5, 6, 7, 20, 21, 22, 23, 12, 13, 14, 15, 28, 29, 30, 31
#define SHUFFLE_2A 0, 1, 16, 17, 4, 5, 20, 21, 8, 9, 24, 25, 12, 13, 28, 29
#define SHUFFLE_2B 2, 3, 18, 19, 6, 7, 22, 23, 10, 11, 26, 27, 14, 15, 30, 31
#define SHUFFLE_1A 0, 16, 2, 18, 4, 20, 6, 22, 8, 24, 10, 26, 12, 28, 14, 30
#define SHUFFLE_1B 1, 17, 3, 19, 5, 21, 7, 23, 9, 25, 11, 27, 13, 29, 15, 31
#elif LANES == 8
#define SHUFFLE_4A 0, 1, 2, 3, 8, 9, 10, 11
#define SHUFFLE_4B 4, 5, 6, 7, 12, 13, 14, 15
#define SHUFFLE_2A 0, 1, 8, 9, 4, 5, 12, 13
#define SHUFFLE_2B 2, 3, 10, 11, 6, 7, 14, 15
#define SHUFFLE_1A 0, 8, 2, 10, 4, 12, 6, 14
#define SHUFFLE_1B 1, 9, 3, 11, 5, 13, 7, 15
#else
#error "the shared kernel's transposes are written for LANES 8 and 16"
#endif
#if defined(__clang__) && !defined(PORTABLE_SHUFFLES)
#define SHUFFLE(x, y, mask) __builtin_shufflevector(x, y, mask)
#else
#define REAL_BITS_float int
#define REAL_BITS_double long
typedef CAT(CAT(u, CAT(REAL_BITS_, REAL)), LANES) maskv;   // uint16, ulong8
#define SHUFFLE(x, y, mask) shuffle2(x, y, (maskv)(mask))
#endif
#define SWAP_BLOCKS(x, y, d)                                                           \
    { const realv t_ = SHUFFLE(x, y, CAT(CAT(SHUFFLE_, d), A)); y = SHUFFLE(x, y, CAT(CAT(SHUFFLE_, d), B)); x = t_; }
#define TRANSPOSE_STAGE(d) for (int i = 0; i < LANES; ++i) if (!(i & d)) SWAP_BLOCKS(m[i], m[i + d], d)

// rows[0 .. row_count) (row_count a multiple of LANES; lane q is point q) to point-major storage:
// point q's rows at base[q * row_count ...], LANES rows at a time, with streaming stores (CPUs,
// NONTEMPORAL) where base is aligned: each point's rows are contiguous, so one work-item writes
// one contiguous block of memory.
inline void store_transposed(__local const realv *rows, __global REAL *base, const int row_count)
{
    const bool aligned_out = ((size_t)base % sizeof(realv)) == 0;
    for (int r0 = 0; r0 < row_count; r0 += LANES) {
        realv m[LANES];
        for (int i = 0; i < LANES; ++i)
            m[i] = rows[r0 + i];
#if LANES == 16
        TRANSPOSE_STAGE(8)
#endif
        TRANSPOSE_STAGE(4)
        TRANSPOSE_STAGE(2)
        TRANSPOSE_STAGE(1)
        for (int q = 0; q < LANES; ++q)
            STORE_STREAM(m[q], base + (size_t)q * row_count + r0)
    }
}

// CPUs (one work-item per work-group, large local memory): corners and edges computed once each
// into local memory; every triangle reads its three of each (edges oriented by a sign). phi rows
// (and their gradients) are summed in local memory and written at the end; psi rows are streamed
// out as they come or, with POINT_MAJOR, wait in local memory too, and all rows go out transposed
// into point-major storage (out_stride = rows padded to LANES): one contiguous block per
// work-item. Rows a column count apart are each a page of their own, and beyond a few thousand
// rows their single-line stores cost a page walk each (benchmarks/RESULTS.md, bench_green); below
// that the row-major stores, spread over the triangle loop, cost less than the transposes.
__kernel void green_coordinates_shared(__global const REAL *points,
                                       __global const REAL *vertices,      // (n_vertices, 4)
                                       __global const int *triangles,      // (n_triangles, 4)
                                       __global const REAL *tri_constants,
                                       __global const int *edges,          // (n_edges, 2)
                                       __global const REAL *edge_lengths_e,// (n_edges)
                                       __global const int *triangle_edges, // (n_triangles, 4): edge, or ~edge when reversed
                                       const int n_vertices, const int n_triangles, const int n_edges,
                                       const int n_padded,
                                       __global REAL *out, const int out_stride, const int first_point,
                                       const int psi_row, __global int *flags,
                                       __global REAL *winding,             // (n_padded): sum of the solid angles / 4 pi
                                       const REAL psi_scale, const REAL grad_scale, // cage size, its inverse
                                       __local realv *corner_data, __local realv *edge_data,
                                       __local realv *rows)    // phi's rows, with POINT_MAJOR all (out_stride)
{
#define ADD3(row, value) { rows[row] += (value); }
#define ADD3G ADD3
    BEGIN_POINTS(get_global_id(0))
#ifdef POINT_MAJOR
#define STORE_ROW(value, row) { rows[row] = (value); }
    for (int r = psi_row + PHI_BLOCKS * n_triangles; r < out_stride; ++r)   // padding rows
        rows[r] = (realv)(REAL)0;
#else
#define STORE_ROW(value, row) STORE_STREAM((value), w + (size_t)(row) * stride)
    __global REAL *w = out + first_point + g * LANES;
    const size_t stride = (size_t)out_stride;
    const bool aligned_out = ((size_t)w % sizeof(realv)) == 0 && (stride % LANES) == 0;
#endif
    for (int r = 0; r < n_vertices * PHI_BLOCKS; ++r)
        rows[r] = (realv)(REAL)0;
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
        EDGE(ax, ay, az, ra, ira, bx, by, bz, rb, irb, L, o[0], o[1], o[2], o[3], o[4], o[5])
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
        const realv g0x = E0[2], g0y = E0[3], g0z = E0[4], S0 = E0[5];
        const realv g1x = E1[2], g1y = E1[3], g1z = E1[4], S1 = E1[5];
        const realv g2x = E2[2], g2y = E2[3], g2z = E2[4], S2 = E2[5];
#endif
        ADD_TRIANGLE
    }
    END_POINTS
    for (int v = n_vertices; v < n_vertices * PHI_BLOCKS; ++v)      // phi's gradients, scaled
        rows[v] *= grad_scale;
#ifdef POINT_MAJOR
    store_transposed(rows, out + (size_t)(first_point + g * LANES) * out_stride, out_stride);
#else
    for (int v = 0; v < n_vertices * PHI_BLOCKS; ++v)
        STORE_STREAM(rows[v], w + v * stride)
#endif
#undef ADD3
#undef ADD3G
#undef STORE_ROW
}

// The other kernel's coordinate-major rows (rows x columns, stride src_stride) into point-major
// storage: row r of point p at dst[(first_point + p) * dst_stride + r]. Global size (columns, rows).
__kernel void rows_to_points(__global const REAL *src, const int src_stride,
                             __global REAL *dst, const int dst_stride, const int first_point)
{
    const size_t p = get_global_id(0), r = get_global_id(1);
    dst[(first_point + p) * (size_t)dst_stride + r] = src[r * (size_t)src_stride + p];
}
