// Positive mean value coordinates: the mean value integral restricted to the part of the cage
// visible from the point, found by rasterizing the cage onto a cube map centred on the point.
// Lipman, Kopf, Cohen-Or, Levin, "GPU-assisted positive mean value coordinates for mesh
// deformations", SGP 2007.
//
// Build options: -DREAL=float|double, -DRES=<pixels per face side>, -DSTRIDE=<row stride, RES
// rounded up to 8>, -DGROUP=<work-items per work-group>, -DLOCAL_MAP=0|1 (scratch in local or in
// global memory), -DATOMICS=0|1 (1 when GROUP > 1).
//
// The integrand. For a triangle with corners a, b, c relative to the point and det = a.(b x c),
// the ray of direction d hits its plane at d / q(d) with q(d) = n.d / det, n = (b-a) x (c-a),
// and the hat function of corner a at the hit point divided by the hit distance is
//     Gamma_a / t = (b x c) . omega / det      (omega = d / |d|, unit),
// a linear function of the direction. So for each pixel p the kernel needs only one 3-vector
// m_p that the host precomputes once for all points (the cube map is axis-aligned): either
// Omega_p * omega_p (exact pixel solid angle times the unit direction of the pixel centre: the
// paper's "solid angle x hat / distance" at the centre's hit point) or the exact pixel moment
// integral of omega over the pixel. The weight of corner a is then (b x c) . M_T / det with
// M_T the sum of m_p over the pixels whose visible triangle is T.
//
// Work decomposition. One work-group per point (groups loop over points, p += num_groups, so
// a fixed number of groups share the scratch). The scratch of a group: the cube map, one 64-bit
// key per pixel (high word: ~bits(q), so a smaller key is a nearer hit; low word: triangle
// index: the depth and index buffers in one word), and M, one REAL4 per triangle. Three stages,
// separated by barriers:
//   1. work-items over triangles: each triangle is clipped against the frustum of each of the
//      six cube faces (four planes through the point; with them w >= |u|, |v| >= 0, so the
//      point itself is the near limit), the clipped polygon gives the rows it covers, and each
//      row its span from the three edge functions (b x c).d, (c x a).d, (a x b).d (widened by a
//      pixel, then tested exactly per pixel, eight pixels at a time as vectors). A covered pixel
//      takes the key if it is smaller (atom_min with GROUP > 1). Shared edges give exactly
//      opposite edge functions (canonical per edge, contraction off), so no pixel falls
//      between two triangles. The signed solid angle of every triangle is summed on the way:
//      the winding number, for the inside test.
//   2. work-items over pixels: M[triangle of the pixel] += m_p (runs of one triangle summed
//      first; atomic float adds with GROUP > 1).
//   3. work-items over vertices (vertex -> incident corner lists, no atomics): the weights, a
//      sum and a division.
// No work-item ever loops over all triangles per pixel. On a CPU (PoCL) GROUP is 1: each group
// is one work-item and the explicit 8-wide vectors are the SIMD; on a GPU GROUP is 64+.

#pragma OPENCL FP_CONTRACT OFF
#if ATOMICS
#pragma OPENCL EXTENSION cl_khr_int64_base_atomics : enable
#pragma OPENCL EXTENSION cl_khr_int64_extended_atomics : enable
#endif

#include "prelude.cl"
typedef CAT(REAL, 8) real8;
#if LOCAL_MAP
#define SCRATCH __local
#else
#define SCRATCH __global
#endif
#define EMPTY 0xFFFFFFFFFFFFFFFFUL
#define FACE_PIXELS (RES * STRIDE)
#define MAP_PIXELS (6 * FACE_PIXELS)
#define INV_RES ((REAL)1 / (REAL)RES)

// Pixel centre coordinate in [-1, 1] of index i (the same expression everywhere).
#define CENTRE(i) ((REAL)(2 * (i) + 1) * INV_RES - (REAL)1)

// The face frame of face f: w = s * x_axis, u = x_{axis+1}, v = x_{axis+2}.
inline real4 face_frame(real4 x, int f)
{
    const int axis = f >> 1;
    real4 r = axis == 0 ? x.yzxw : (axis == 1 ? x.zxyw : x);   // (x_{axis+1}, x_{axis+2}, x_axis)
    r.z = (f & 1) ? -r.z : r.z;
    r.w = (REAL)0;
    return r;
}

// Sutherland-Hodgman against the plane value(x) >= 0 of a 3D polygon through the point.
#define CLIP(PLANE)                                                                   \
    {                                                                                 \
        int m = 0;                                                                    \
        for (int k = 0; k < count; ++k) {                                             \
            const real4 p = poly[k], q = poly[(k + 1) % count];                       \
            const REAL dp = PLANE(p), dq = PLANE(q);                                  \
            if (dp >= (REAL)0) clipped[m++] = p;                                      \
            if ((dp >= (REAL)0) != (dq >= (REAL)0))                                   \
                clipped[m++] = p + (q - p) * (dp / (dp - dq));                        \
        }                                                                             \
        count = m;                                                                    \
        for (int k = 0; k < count; ++k) poly[k] = clipped[k];                         \
    }
#define PLANE_U0(P_) ((P_).z - (P_).x)
#define PLANE_U1(P_) ((P_).z + (P_).x)
#define PLANE_V0(P_) ((P_).z - (P_).y)
#define PLANE_V1(P_) ((P_).z + (P_).y)

#if !ITEMS
inline void write_key(SCRATCH ulong *map, int pixel, ulong key)
{
#if ATOMICS
    atom_min(map + pixel, key);
#else
    if (key < map[pixel]) map[pixel] = key;
#endif
}

// Rasterize one triangle (face-frame corners A, B, C; oriented edge vectors E0, E1, E2 in the
// face frame, already multiplied by the sign of det) onto face f.
inline void raster_face(SCRATCH ulong *map, const int f, const uint triangle,
                        const real4 A, const real4 B, const real4 C,
                        const real4 E0, const real4 E1, const real4 E2, const REAL inv_abs_det)
{
    // trivial rejection: the three corners outside one frustum plane
    if ((PLANE_U0(A) < 0 && PLANE_U0(B) < 0 && PLANE_U0(C) < 0) ||
        (PLANE_U1(A) < 0 && PLANE_U1(B) < 0 && PLANE_U1(C) < 0) ||
        (PLANE_V0(A) < 0 && PLANE_V0(B) < 0 && PLANE_V0(C) < 0) ||
        (PLANE_V1(A) < 0 && PLANE_V1(B) < 0 && PLANE_V1(C) < 0))
        return;
    real4 poly[8], clipped[8];
    int count = 3;
    poly[0] = A; poly[1] = B; poly[2] = C;
    CLIP(PLANE_U0) CLIP(PLANE_U1) CLIP(PLANE_V0) CLIP(PLANE_V1)
    if (count < 3) return;
    REAL vmin = (REAL)1, vmax = (REAL)-1;
    for (int k = 0; k < count; ++k) {
        const REAL w = poly[k].z;
        if (w > (REAL)1e-30) {
            const REAL v = poly[k].y / w;
            vmin = fmin(vmin, v); vmax = fmax(vmax, v);
        } else {  // the point itself (on the triangle): every row
            vmin = (REAL)-1; vmax = (REAL)1;
        }
    }
    const REAL half_res = (REAL)0.5 * (REAL)RES;
    int j0 = (int)floor((fmax(vmin, (REAL)-1) + (REAL)1) * half_res - (REAL)0.5) - 1;
    int j1 = (int)ceil((fmin(vmax, (REAL)1) + (REAL)1) * half_res - (REAL)0.5) + 1;
    j0 = max(j0, 0); j1 = min(j1, RES - 1);
    const real8 lane = (real8)(0, 1, 2, 3, 4, 5, 6, 7);
    const ulong low = (ulong)triangle;
    SCRATCH ulong *face = map + f * FACE_PIXELS;
    for (int j = j0; j <= j1; ++j) {
        const REAL v = CENTRE(j);
        // E_k(u) = a_k + b_k u on this row
        const REAL a0 = E0.z + E0.y * v, a1 = E1.z + E1.y * v, a2 = E2.z + E2.y * v;
        const REAL b0 = E0.x, b1 = E1.x, b2 = E2.x;
        REAL lo = (REAL)-1, hi = (REAL)1;
        bool empty = false;
#define SPAN(a, b)                                           \
        if (b > (REAL)0) lo = fmax(lo, -(a) / (b));          \
        else if (b < (REAL)0) hi = fmin(hi, -(a) / (b));     \
        else if (a < (REAL)0) empty = true;
        SPAN(a0, b0) SPAN(a1, b1) SPAN(a2, b2)
        if (empty || !(lo <= hi + (REAL)4 * INV_RES)) continue;
        int i0 = (int)floor((lo + (REAL)1) * half_res - (REAL)0.5) - 1;
        int i1 = (int)ceil((hi + (REAL)1) * half_res - (REAL)0.5) + 1;
        i0 = max(i0, 0); i1 = min(i1, RES - 1);
        if (i0 > i1) continue;
        SCRATCH ulong *row = face + j * STRIDE;
        for (int ib = i0 & ~7; ib <= i1; ib += 8) {
            const real8 index = (real8)((REAL)ib) + lane;
            const real8 u = ((REAL)2 * index + (REAL)1) * INV_RES - (REAL)1;  // CENTRE, as vectors
            const real8 e0 = (real8)a0 + (real8)b0 * u;
            const real8 e1 = (real8)a1 + (real8)b1 * u;
            const real8 e2 = (real8)a2 + (real8)b2 * u;
            const real8 q = (e0 + e1 + e2) * inv_abs_det;
#if ATOMICS || defined(SCALAR_WRITES)
            for (int l = 0; l < 8; ++l) {
                const int i = ib + l;
                const REAL E0l = ((REAL *)&e0)[l], E1l = ((REAL *)&e1)[l], E2l = ((REAL *)&e2)[l];
                if (i >= i0 && i <= i1 && E0l >= 0 && E1l >= 0 && E2l >= 0) {
                    const uint depth = ~as_uint((float)((REAL *)&q)[l]);
                    write_key(row, i, ((ulong)depth << 32) | low);
                }
            }
#else
            const CAT(long, 8) inside = convert_long8(
                (e0 >= (REAL)0) & (e1 >= (REAL)0) & (e2 >= (REAL)0) &
                (index >= (real8)((REAL)i0)) & (index <= (real8)((REAL)i1)));
            const ulong8 keys = (convert_ulong8(~as_uint8(convert_float8(q))) << (ulong)32) | (ulong8)low;
            SCRATCH ulong8 *slot = (SCRATCH ulong8 *)(row + ib);
            const ulong8 old = *slot;
            const ulong8 take = as_ulong8(inside & (keys < old));
            *slot = (old & ~take) | (keys & take);
#endif
        }
    }
}

#endif  // !ITEMS

// Signed solid angle of the triangle (a, b, c) seen from the origin (Van Oosterom, Strackee).
inline REAL solid_angle(real4 a, real4 b, real4 c, REAL det)
{
    const REAL la = length(a.xyz), lb = length(b.xyz), lc = length(c.xyz);
    const REAL denominator = la * lb * lc + dot(a.xyz, b.xyz) * lc + dot(a.xyz, c.xyz) * lb +
                             dot(b.xyz, c.xyz) * la;
    return (REAL)2 * atan2(det, denominator);
}

// The oriented cross product of corners i < j (canonical per edge), negated when the triangle
// lists the edge as (j, i): exactly opposite for the two triangles sharing an edge.
inline real4 edge_cross(real4 p, real4 q, int ip, int iq)
{
    const real4 x = ip < iq ? p : q, y = ip < iq ? q : p;
    const real4 c = (real4)(cross(x.xyz, y.xyz), (REAL)0);
    return ip < iq ? c : -c;
}

#if !ITEMS

#if ATOMICS
inline void add_local_real(SCRATCH REAL *address, REAL value)
{
    volatile SCRATCH uint *word = (volatile SCRATCH uint *)address;
    uint old = *word, assumed;
    do {
        assumed = old;
        old = atomic_cmpxchg(word, assumed, as_uint((float)(as_float(assumed) + (float)value)));
    } while (old != assumed);
}
#endif

__kernel void positive_mean_value_weights(
    __global const real4 *points,       // n, normalized frame
    __global const real4 *vertices,     // V
    __global const int4 *triangles,     // F
    __global const real4 *pixel_table,  // RES x STRIDE face-frame vectors m_p of the +w face
    __global const int2 *incidence,     // per vertex, (triangle, corner) lists ...
    __global const int *incidence_start,  // ... incidence[incidence_start[v] .. [v + 1]]
    const int n_points, const int n_vertices, const int n_triangles,
    __global REAL *weights,             // n x V, point-major
    __global REAL *winding,             // n: winding numbers
    __global uint *index_out,           // n x MAP_PIXELS visible triangles (when keep_index)
    const int keep_index,
    SCRATCH ulong *scratch_map,         // MAP_PIXELS (x groups for global scratch)
    SCRATCH real4 *scratch_moments,     // F (x groups)
    __local REAL *reduction)            // GROUP
{
    const int lid = get_local_id(0);
    const int group = get_group_id(0), groups = get_num_groups(0);
#if LOCAL_MAP
    SCRATCH ulong *map = scratch_map;
    SCRATCH real4 *moments = scratch_moments;
#else
    SCRATCH ulong *map = scratch_map + (size_t)group * MAP_PIXELS;
    SCRATCH real4 *moments = scratch_moments + (size_t)group * n_triangles;
#endif
    for (int point = group; point < n_points; point += groups) {
        const real4 eta = points[point];
        for (int k = lid; k < MAP_PIXELS; k += GROUP) map[k] = EMPTY;
        for (int t = lid; t < n_triangles; t += GROUP) moments[t] = (real4)(0);
        barrier(CLK_LOCAL_MEM_FENCE | CLK_GLOBAL_MEM_FENCE);

        // 1. rasterization, work-items over triangles
        REAL angle_sum = (REAL)0;
        for (int t = lid; t < n_triangles; t += GROUP) {
            const int4 tri = triangles[t];
            const real4 a = vertices[tri.x] - eta, b = vertices[tri.y] - eta, c = vertices[tri.z] - eta;
            const real4 e0 = edge_cross(b, c, tri.y, tri.z);
            const real4 e1 = edge_cross(c, a, tri.z, tri.x);
            const real4 e2 = edge_cross(a, b, tri.x, tri.y);
            const REAL det = dot(a.xyz, e0.xyz);
            angle_sum += solid_angle(a, b, c, det);
            const REAL scale = length(a.xyz) * length(b.xyz) * length(c.xyz);
            if (!(fabs(det) > (REAL)1e-12 * scale)) continue;  // seen edge-on: covers nothing
            const REAL s = det > (REAL)0 ? (REAL)1 : (REAL)-1;
            const REAL inv_abs_det = (REAL)1 / fabs(det);
            for (int f = 0; f < 6; ++f) {
                raster_face(map, f, (uint)t, face_frame(a, f), face_frame(b, f), face_frame(c, f),
                            s * face_frame(e0, f), s * face_frame(e1, f), s * face_frame(e2, f),
                            inv_abs_det);
            }
        }
        reduction[lid] = angle_sum;
        barrier(CLK_LOCAL_MEM_FENCE | CLK_GLOBAL_MEM_FENCE);

        // 2. integration, work-items over pixel rows: runs of one triangle summed, then added to M
        for (int r = lid; r < 6 * RES; r += GROUP) {
            const int f = r / RES, j = r - f * RES;
            const int axis = f >> 1;
            const REAL s = (f & 1) ? (REAL)-1 : (REAL)1;
            SCRATCH const ulong *row = map + f * FACE_PIXELS + j * STRIDE;
            __global const real4 *table = pixel_table + j * STRIDE;
            uint current = 0xFFFFFFFFu;
            real4 run = (real4)(0);
            for (int i = 0; i <= RES; ++i) {
                const ulong key = i < RES ? row[i] : EMPTY;
                const uint t = key == EMPTY ? 0xFFFFFFFFu : (uint)(key & 0xFFFFFFFFUL);
                if (keep_index && i < RES)
                    index_out[(size_t)point * (6 * RES * RES) + (f * RES + j) * RES + i] = t;
                if (t != current) {
                    if (current != 0xFFFFFFFFu) {
                        // face frame (u, v, w) -> world: x_axis = s w, x_{axis+1} = u, x_{axis+2} = v
                        real4 world;
                        world.x = axis == 0 ? s * run.z : (axis == 1 ? run.y : run.x);
                        world.y = axis == 1 ? s * run.z : (axis == 2 ? run.y : run.x);
                        world.z = axis == 2 ? s * run.z : (axis == 0 ? run.y : run.x);
                        world.w = (REAL)0;
#if ATOMICS
                        SCRATCH REAL *m = (SCRATCH REAL *)(moments + current);
                        add_local_real(m, world.x); add_local_real(m + 1, world.y);
                        add_local_real(m + 2, world.z);
#else
                        moments[current] += world;
#endif
                    }
                    current = t;
                    run = (real4)(0);
                }
                if (i < RES) run += table[i];
            }
        }
        barrier(CLK_LOCAL_MEM_FENCE | CLK_GLOBAL_MEM_FENCE);
        if (lid == 0) {
            REAL total = (REAL)0;
            for (int k = 0; k < GROUP; ++k) total += reduction[k];
            winding[point] = total / ((REAL)4 * (REAL)3.14159265358979323846);
        }
        barrier(CLK_LOCAL_MEM_FENCE);

        // 3. weights, work-items over vertices
        REAL partial = (REAL)0;
        for (int v = lid; v < n_vertices; v += GROUP) {
            REAL w = (REAL)0;
            for (int k = incidence_start[v]; k < incidence_start[v + 1]; ++k) {
                const int2 entry = incidence[k];
                const int4 tri = triangles[entry.x];
                const real4 M = moments[entry.x];
                if (M.x == (REAL)0 && M.y == (REAL)0 && M.z == (REAL)0) continue;
                const real4 a = vertices[tri.x] - eta, b = vertices[tri.y] - eta, c = vertices[tri.z] - eta;
                const REAL det = dot(a.xyz, cross(b.xyz, c.xyz));
                const real4 opposite = entry.y == 0 ? (real4)(cross(b.xyz, c.xyz), 0) :
                                       (entry.y == 1 ? (real4)(cross(c.xyz, a.xyz), 0) :
                                                       (real4)(cross(a.xyz, b.xyz), 0));
                w += fmax(dot(opposite.xyz, M.xyz) / det, (REAL)0);
            }
            weights[(size_t)point * n_vertices + v] = w;
            partial += w;
        }
        reduction[lid] = partial;
        barrier(CLK_LOCAL_MEM_FENCE | CLK_GLOBAL_MEM_FENCE);
        REAL total = (REAL)0;
        for (int k = 0; k < GROUP; ++k) total += reduction[k];
        const REAL inv_total = total > (REAL)0 ? (REAL)1 / total : (REAL)0;
        for (int v = lid; v < n_vertices; v += GROUP)
            weights[(size_t)point * n_vertices + v] *= inv_total;
        barrier(CLK_LOCAL_MEM_FENCE | CLK_GLOBAL_MEM_FENCE);
    }
}

#endif  // !ITEMS

#if ITEMS
// ---------------------------------------------------------------------------------------------
// CPU decomposition (-DITEMS=1): one work-item per point, no barriers, no atomics.
//
// A fixed number of work-items loop over the points (p += global size); each owns a slab of
// global scratch: a depth buffer (REAL q per pixel, larger = nearer, -1 = empty), an index
// buffer (uint triangle per pixel) and M (one real4 per triangle). Per point:
//   1. the set-up of LANES triangles at a time (SETUP: edge vectors, depth, back-face and
//      edge-on culling, and per cube face a rejection test, the pixel box and a code) into
//      per-triangle records, then the triangles in index order on the faces of their masks.
//      Nothing is clipped: a pixel is covered iff its centre passes the three edge functions,
//      whatever the face, so the rows and columns tested only bound the work. Where the three
//      corners lie in front of the face's plane that bound is the box of the projected corners
//      (to 0.01 pixel), else each row's span allowed by the edge functions (found LANES rows at
//      a time). Each row is tested LANES pixels at a time (explicit vectors: edge functions,
//      depth test, select-stores of depth and index). Only a strictly nearer hit replaces a
//      pixel, so equal depths keep the smaller triangle index, as the keys of the work-group
//      kernel and the twin's argmax do. (Measured against boxes widened by a pixel, clipping,
//      and scalar set-up: the same pixels and weights, 2.1x faster at resolution 32.)
//   2. each row of the index buffer is cut into runs of one triangle (boundaries found LANES
//      pixels at a time into a 32-pixel bit mask, one step per run); a run adds the difference of two
//      entries of a per-row prefix-sum table of m_p (host-built in float64, rounded once) to
//      M[triangle]: the cost is per run, not per pixel.
//   3. triangles with M != 0 scatter their three corner weights E_k . M / |det| (from the
//      records) into the point's row (and clear M for the next point), which is then normalised.
// The set-up also sums the triangles' signed solid angles: the winding number, for the inside
// test (in float with the polynomial atan2 of atan2.cl, -DFLOAT_ATAN2=1: the host recomputes in
// float64 the points whose winding number is near 1/2). Build options beyond the common ones:
// -DLANES, -DPREFIX=<RES + 1>, -DDOUBLE_REAL=0|1, -DFLOAT_ATAN2=1, -DPORTABLE_MASKS=1.

typedef CAT(uint, LANES) uintv;
#include "atan2.cl"
typedef CAT(int, LANES) intv;
// comparison results of realv, and as intv
#if DOUBLE_REAL
typedef CAT(long, LANES) maskv;
#define MASK_INT(m) CAT(convert_int, LANES)(m)
#else
typedef CAT(int, LANES) maskv;
#define MASK_INT(m) (m)
#endif
#if DOUBLE_REAL
#define UMASK(m) CAT(as_uint, LANES)(CAT(convert_int, LANES)(m))
#else
#define UMASK(m) CAT(as_uint, LANES)(m)
#endif
#define NO_TRIANGLE 0xFFFFFFFFu

// the OR of the lanes of x
inline uint lane_or(uintv x)
{
#if LANES == 16
    const uint8 h8 = x.lo | x.hi;
#else
    const uint8 h8 = x;
#endif
    const uint4 h4 = h8.lo | h8.hi;
    return (h4.x | h4.y) | (h4.z | h4.w);
}

// Bit l set where lanes l of x and y differ: an AVX-512 compare into a mask register where the
// compiler offers it (unless -DPORTABLE_MASKS=1), else a select of per-lane bits and an OR of
// the lanes.
#if defined(__AVX512F__) && LANES == 16 && !PORTABLE_MASKS
typedef int int_x16 __attribute__((vector_size(64)));
#define DIFFERENT_BITS(x, y) ((uint)__builtin_ia32_cmpd512_mask((int_x16)(x), (int_x16)(y), 4, 0xFFFF))
#else
#define DIFFERENT_BITS(x, y) lane_or(select((uintv)0, LANE_BIT, CAT(as_uint, LANES)((x) != (y))))
#endif
// the x of LANES / 2 real4 held in two vectors (shuffle2 masks: as wide as the elements)
#if DOUBLE_REAL
#define MOMENT_X ((CAT(ulong, HALF))(0, 4, 8, 12))
#else
#define MOMENT_X ((CAT(uint, HALF))(0, 4, 8, 12, 16, 20, 24, 28))
#endif
#if LANES == 16
#define LANE_BIT ((uintv)(1u << 0, 1u << 1, 1u << 2, 1u << 3, 1u << 4, 1u << 5, 1u << 6, 1u << 7, \
                          1u << 8, 1u << 9, 1u << 10, 1u << 11, 1u << 12, 1u << 13, 1u << 14, 1u << 15))
#define LANE_INDEX ((realv)(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15))
#else
#define LANE_BIT ((uintv)(1u << 0, 1u << 1, 1u << 2, 1u << 3, 1u << 4, 1u << 5, 1u << 6, 1u << 7))
#define LANE_INDEX ((realv)(0, 1, 2, 3, 4, 5, 6, 7))
#endif

// Test the pixels of columns i0..i1 of row j (the LANES-pixel chunks holding them) of one face's
// buffers. The edge-function test is exact per pixel centre (a ray passes it iff it hits the
// triangle), so the range only bounds the work. Q is (E0 + E1 + E2) / |det|, the depth q as a
// linear function of the direction.
__attribute__((always_inline)) inline void raster_row(__global REAL *depth, __global uint *index, const REAL *centres,
                                                      const uintv id, const int j,
                       const real4 E0, const real4 E1, const real4 E2, const real4 Q, const int i0, const int i1)
{
    const REAL v = CENTRE(j);
    const REAL a0 = E0.z + E0.y * v, a1 = E1.z + E1.y * v, a2 = E2.z + E2.y * v;
    const REAL aq = Q.z + Q.y * v;
    __global REAL *drow = depth + j * STRIDE;
    __global uint *irow = index + j * STRIDE;
    for (int ib = i0 - i0 % LANES; ib <= i1; ib += LANES) {
        const realv u = vloadv(0, centres + ib);                   // CENTRE of the chunk's pixels
        const realv e0 = (realv)a0 + (realv)E0.x * u;
        const realv e1 = (realv)a1 + (realv)E1.x * u;
        const realv e2 = (realv)a2 + (realv)E2.x * u;
        const realv q = (realv)aq + (realv)Q.x * u;
        // rows start at multiples of LANES in LANES-aligned slabs: aligned vector accesses
        __global realv *dslot = (__global realv *)(drow + ib);
        __global uintv *islot = (__global uintv *)(irow + ib);
        const realv old = *dslot;
#define TAKE ((e0 >= (REAL)0) & (e1 >= (REAL)0) & (e2 >= (REAL)0) & (q > old))
        *dslot = select(old, q, TAKE);
        *islot = select(*islot, id, UMASK(TAKE));
#undef TAKE
    }
}

// The same test on two rows j, j + 1 at once, HALF pixels s0.. of each (boxes at most HALF pixels
// wide: most triangles at the usual resolutions), with the same expressions per pixel.
#if LANES == 16
#define HALF 8
#else
#define HALF 4
#endif
typedef CAT(REAL, HALF) realh;
typedef CAT(uint, HALF) uinth;
#define vloadh CAT(vload, HALF)
#define vstoreh CAT(vstore, HALF)
__attribute__((always_inline)) inline void raster_pair(__global REAL *depth, __global uint *index, const REAL *centres,
                                                       const uintv id, const int j, const int s0,
                        const real4 E0, const real4 E1, const real4 E2, const real4 Q)
{
    const realh uh = vloadh(0, centres + s0);
    const realv u = (realv)(uh, uh);
    const realv v = (realv)((realh)centres[j], (realh)centres[j + 1]);
    const realv e0 = ((realv)E0.z + (realv)E0.y * v) + (realv)E0.x * u;
    const realv e1 = ((realv)E1.z + (realv)E1.y * v) + (realv)E1.x * u;
    const realv e2 = ((realv)E2.z + (realv)E2.y * v) + (realv)E2.x * u;
    const realv q = ((realv)Q.z + (realv)Q.y * v) + (realv)Q.x * u;
    __global REAL *d0 = depth + j * STRIDE + s0;
    __global uint *x0 = index + j * STRIDE + s0;
    const realv old = (realv)(vloadh(0, d0), vloadh(0, d0 + STRIDE));
    const uintv owner = (uintv)(CAT(vload, HALF)(0, x0), CAT(vload, HALF)(0, x0 + STRIDE));
    const maskv take = (e0 >= (REAL)0) & (e1 >= (REAL)0) & (e2 >= (REAL)0) & (q > old);
    const realv nd = select(old, q, take);
    const uintv ni = select(owner, id, UMASK(take));
    vstoreh(nd.lo, 0, d0); vstoreh(nd.hi, 0, d0 + STRIDE);
    CAT(vstore, HALF)(ni.lo, 0, x0); CAT(vstore, HALF)(ni.hi, 0, x0 + STRIDE);
}

// Margin of the pixel ranges below, in pixels: far above the rounding of the spans and boxes,
// far below a pixel, so the ranges hold every pixel whose centre passes the exact test.
#define RANGE_MARGIN ((REAL)0.01)
// Pixel index range [k0, k1] of the pixel centres within [lo, hi] (face coordinates, as
// vectors), widened by the margin and clamped to the face (k0 > k1 when empty); floors by
// truncation of x + 4 RES (x >= -4 RES here), not the library's floor.
#define convert_intv CAT(convert_int, LANES)
#define FLOOR_INT(x) (convert_intv((x) + (REAL)(4 * RES)) - 4 * RES)
#define PIXEL_LO(lo) max(-FLOOR_INT((REAL)0.5 + RANGE_MARGIN - (fmax(lo, (REAL)-2) + (REAL)1) * ((REAL)0.5 * (REAL)RES)), 0)
#define PIXEL_HI(hi) min(FLOOR_INT((fmin(hi, (REAL)2) + (REAL)1) * ((REAL)0.5 * (REAL)RES) - (REAL)0.5 + RANGE_MARGIN), RES - 1)

// The span of row v (LANES rows as a vector) allowed by edge E: E.x u + E.y v + E.z >= 0.
#define EDGE_SPAN(E)                                                                  \
    {                                                                                 \
        const realv a_ = (realv)E.z + (realv)E.y * v;                                 \
        if (E.x > (REAL)0) lo = fmax(lo, -a_ * ((REAL)1 / E.x));                      \
        else if (E.x < (REAL)0) hi = fmin(hi, -a_ * ((REAL)1 / E.x));                 \
        else lo = select(lo, (realv)(REAL)4, a_ < (REAL)0);                           \
    }

// Rasterize rows j0..j1 of one face (face-frame edge vectors E0, E1, E2, depth Q): the pixels of
// row v a triangle can cover lie in the span where its three edge functions are non-negative,
// found LANES rows at a time. Directions need no clipping against the face's frustum (the
// pixels' directions are in it) nor at the point (the test selects forward hits only).
__attribute__((always_inline)) inline void raster_rows(__global REAL *depth, __global uint *index, const REAL *centres, const uint triangle,
                        const real4 E0, const real4 E1, const real4 E2, const real4 Q, const int j0, const int j1)
{
    const uintv id = (uintv)triangle;
    for (int jb = j0; jb <= j1; jb += LANES) {
        const realv v = ((REAL)2 * ((realv)((REAL)jb) + LANE_INDEX) + (REAL)1) * INV_RES - (REAL)1;
        realv lo = (realv)(REAL)-2, hi = (realv)(REAL)2;
        EDGE_SPAN(E0) EDGE_SPAN(E1) EDGE_SPAN(E2)
        const intv lo_pixel = PIXEL_LO(lo), hi_pixel = PIXEL_HI(hi);
        if (!any(lo_pixel <= hi_pixel))
            continue;                                   // no pixel in these rows (often a whole face)
        int k0[LANES], k1[LANES];
        CAT(vstore, LANES)(lo_pixel, 0, k0);
        CAT(vstore, LANES)(hi_pixel, 0, k1);
        const int rows = min(LANES, j1 - jb + 1);
        for (int r = 0; r < rows; ++r) {
            if (k0[r] <= k1[r]) raster_row(depth, index, centres, id, jb + r, E0, E1, E2, Q, k0[r], k1[r]);
        }
    }
}

// Face frame (u, v, w) -> world: x_axis = s w, x_{axis+1} = u, x_{axis+2} = v.
inline real4 face_to_world(real4 r, int f)
{
    const int axis = f >> 1;
    r.z = (f & 1) ? -r.z : r.z;                                    // w = s x_axis
    real4 world = axis == 0 ? r.zxyw : (axis == 1 ? r.yzxw : r);
    world.w = (REAL)0;
    return world;
}

// Per-point set-up of LANES triangles tb.. at once (explicit vectors), into the records: the
// oriented edge vectors E0, E1, E2 (s times the canonical cross products of edge_cross, s = sign
// det), Q = (E0 + E1 + E2) / |det| and 1 / |det| (REAL rows 0-12 of records); per face g a code (uint rows
// 1-6 of face_records): the pixel box (i0 | i1 << 8 | j0 << 16 | j1 << 24) of the projected
// corners when all three lie in front of the face's plane (the projection of the triangle is
// then the triangle of the projections), else SPANS (every row of the face gets the span its
// edge functions allow); and (uint row 0) the mask of the faces to rasterize: bit g unless the
// triangle is a back face or seen edge-on, or its three corners lie outside one plane of the
// face's frustum, or its box there is empty. triangle_soa holds per triangle the corners (rows
// 0-8: ax, ay, az, bx, ..., cz) and per edge (b, c), (c, a), (a, b) whether its first corner
// has the larger index (rows 9-11: 1 or 0), so that both triangles of an edge compute the same
// cross product, of the corners in index order. Padding triangles are degenerate (edge-on).
#define RECORDS 13
#define FACE_RECORDS 7
#define SPANS 0xFFFFFFFFu
#define SOA(k) vloadv(0, triangle_soa + (k) * n_padded + tb)
#define STORE_RECORD(k, value) vstorev((value), 0, records + (k) * n_padded + tb);
#define EDGE_CROSS_V(px, py, pz, qx, qy, qz, swap, ox, oy, oz)                       \
    {                                                                                 \
        const realv xx = select(px, qx, swap), xy = select(py, qy, swap), xz = select(pz, qz, swap); \
        const realv yx = select(qx, px, swap), yy = select(qy, py, swap), yz = select(qz, pz, swap); \
        const realv cx_ = xy * yz - xz * yy, cy_ = xz * yx - xx * yz, cz_ = xx * yy - xy * yx; \
        ox = select(cx_, -cx_, swap); oy = select(cy_, -cy_, swap); oz = select(cz_, -cz_, swap); \
    }
// Face g's code and mask bit; face frame u = x_U, v = x_V, w = SIGN x_W of the corners.
#define FACE_CODE(g, U, V, W, SIGN)                                                   \
    {                                                                                 \
        const realv wa = SIGN a##W, wb = SIGN b##W, wc = SIGN c##W;                   \
        const realv ua = a##U, ub = b##U, uc = c##U, va = a##V, vb = b##V, vc = c##V; \
        const maskv outside =                                                         \
            ((wa - ua < (REAL)0) & (wb - ub < (REAL)0) & (wc - uc < (REAL)0)) |       \
            ((wa + ua < (REAL)0) & (wb + ub < (REAL)0) & (wc + uc < (REAL)0)) |       \
            ((wa - va < (REAL)0) & (wb - vb < (REAL)0) & (wc - vc < (REAL)0)) |       \
            ((wa + va < (REAL)0) & (wb + vb < (REAL)0) & (wc + vc < (REAL)0));        \
        const maskv in_front = (wa > (REAL)1e-30) & (wb > (REAL)1e-30) & (wc > (REAL)1e-30); \
        const realv ia = (REAL)1 / wa, ib = (REAL)1 / wb, ic = (REAL)1 / wc;          \
        const realv pa = ua * ia, pb = ub * ib, pc = uc * ic, qa = va * ia, qb = vb * ib, qc = vc * ic; \
        const intv i0 = PIXEL_LO(fmin(pa, fmin(pb, pc))), i1 = PIXEL_HI(fmax(pa, fmax(pb, pc))); \
        const intv j0 = PIXEL_LO(fmin(qa, fmin(qb, qc))), j1 = PIXEL_HI(fmax(qa, fmax(qb, qc))); \
        const intv boxed = MASK_INT(in_front);                                        \
        const intv empty = boxed & ((i0 > i1) | (j0 > j1));                           \
        const intv code = select((intv)(int)SPANS, i0 | (i1 << 8) | (j0 << 16) | (j1 << 24), boxed); \
        CAT(vstore, LANES)(CAT(as_uint, LANES)(code), 0, face_records + (1 + g) * n_padded + tb); \
        faces |= select((intv)0, (intv)(1 << g), usable & ~MASK_INT(outside) & ~empty); \
    }
#define SETUP(tb)                                                                     \
    {                                                                                 \
        const realv ax = SOA(0) - eta.x, ay = SOA(1) - eta.y, az = SOA(2) - eta.z;    \
        const realv bx = SOA(3) - eta.x, by = SOA(4) - eta.y, bz = SOA(5) - eta.z;    \
        const realv cx = SOA(6) - eta.x, cy = SOA(7) - eta.y, cz = SOA(8) - eta.z;    \
        realv e0x, e0y, e0z, e1x, e1y, e1z, e2x, e2y, e2z;                            \
        EDGE_CROSS_V(bx, by, bz, cx, cy, cz, SOA(9) > (REAL)0, e0x, e0y, e0z)         \
        EDGE_CROSS_V(cx, cy, cz, ax, ay, az, SOA(10) > (REAL)0, e1x, e1y, e1z)        \
        EDGE_CROSS_V(ax, ay, az, bx, by, bz, SOA(11) > (REAL)0, e2x, e2y, e2z)        \
        const realv det = ax * e0x + ay * e0y + az * e0z;                             \
        const realv la2 = ax * ax + ay * ay + az * az, lb2 = bx * bx + by * by + bz * bz; \
        const realv lc2 = cx * cx + cy * cy + cz * cz;                                \
        const realv scale2 = la2 * lb2 * lc2;                                         \
        {   /* the signed solid angle (Van Oosterom, Strackee), for the winding number */ \
            const realv la = sqrt(la2), lb = sqrt(lb2), lc = sqrt(lc2);               \
            angle_sum += solid_angle_atan2(det, la * lb * lc + (ax * bx + ay * by + az * bz) * lc + \
                                           (ax * cx + ay * cy + az * cz) * lb + (bx * cx + by * cy + bz * cz) * la); \
        }                                                                             \
        /* back faces are never the nearest hit: the first crossing from inside leaves */ \
        const intv usable = MASK_INT((det * facing >= (REAL)0) & (det * det > (REAL)1e-24 * scale2)); \
        const realv s = select((realv)(REAL)-1, (realv)(REAL)1, det > (REAL)0);       \
        const realv inv_abs_det = (REAL)1 / fabs(det);                                \
        e0x *= s; e0y *= s; e0z *= s; e1x *= s; e1y *= s; e1z *= s; e2x *= s; e2y *= s; e2z *= s; \
        STORE_RECORD(0, e0x) STORE_RECORD(1, e0y) STORE_RECORD(2, e0z)                \
        STORE_RECORD(3, e1x) STORE_RECORD(4, e1y) STORE_RECORD(5, e1z)                \
        STORE_RECORD(6, e2x) STORE_RECORD(7, e2y) STORE_RECORD(8, e2z)                \
        STORE_RECORD(9, (e0x + e1x + e2x) * inv_abs_det)                              \
        STORE_RECORD(10, (e0y + e1y + e2y) * inv_abs_det)                             \
        STORE_RECORD(11, (e0z + e1z + e2z) * inv_abs_det)                             \
        STORE_RECORD(12, inv_abs_det)                                                 \
        intv faces = (intv)0;                                                         \
        FACE_CODE(0, y, z, x, +) FACE_CODE(1, y, z, x, -)                             \
        FACE_CODE(2, z, x, y, +) FACE_CODE(3, z, x, y, -)                             \
        FACE_CODE(4, x, y, z, +) FACE_CODE(5, x, y, z, -)                             \
        CAT(vstore, LANES)(CAT(as_uint, LANES)(faces), 0, face_records + tb);         \
    }

// The integration of face F's rows: each row of the index buffer is cut into runs of one
// triangle (boundaries found LANES pixels at a time into a 32-pixel bit mask, one step per run,
// no branch per pixel); a run adds the difference of two prefix sums to M[triangle].
#define INTEGRATE_FACE(F)                                                                 \
    for (int j = 0; j < RES; ++j) {                                                       \
        __global const uint *row = index + (F) * FACE_PIXELS + j * STRIDE;                \
        __global const real4 *prefix = prefix_table + j * PREFIX;                         \
        if (keep_index) {                                                                 \
            __global uint *out = index_out + (size_t)point * (6 * RES * RES) + ((F) * RES + j) * RES; \
            for (int i = 0; i < RES; ++i) out[i] = row[i];                                \
        }                                                                                 \
        uint current = row[0];                                                            \
        int start = 0;                                                                    \
        for (int i32 = 0; i32 < RES; i32 += 32) {                                         \
            uint bits = 0;                                                                \
            for (int k = 0; k < 32 && i32 + k < RES; k += LANES) {                        \
                const uintv here = CAT(vload, LANES)(0, row + i32 + k);                   \
                const uintv before = CAT(vload, LANES)(0, row + i32 + k - 1); /* row[i - 1 + lane] */ \
                bits |= DIFFERENT_BITS(here, before) << k;                                \
            }                                                                             \
            if (i32 == 0) bits &= ~1u;                   /* pixel 0 opens the first run */ \
            if (RES - i32 < 32) bits &= (1u << (RES - i32)) - 1u;   /* lanes beyond the face */ \
            while (bits) {                                                                \
                const int i = i32 + 31 - clz(bits & (0u - bits));     /* next boundary */ \
                bits &= bits - 1u;                                                        \
                if (current != NO_TRIANGLE)                                               \
                    moments[current] += face_to_world(prefix[i] - prefix[start], (F));    \
                current = row[i];                                                         \
                start = i;                                                                \
            }                                                                             \
        }                                                                                 \
        if (current != NO_TRIANGLE)                                                       \
            moments[current] += face_to_world(prefix[RES] - prefix[start], (F));          \
    }

__kernel void positive_mean_value_weights_items(
    __global const real4 *points,       // n, normalized frame
    __global const int4 *triangles,     // F
    __global const real4 *prefix_table, // RES x PREFIX face-frame prefix sums of m_p along rows
    __global const REAL *triangle_soa,  // 12 x n_padded: corners ax..cz, edge swap flags (see SETUP)
    const int n_points, const int n_vertices, const int n_triangles, const int n_padded,
    const REAL facing,                  // +1 / -1: sign of det of front faces (0: no culling)
    __global REAL *weights,             // n x V, point-major
    __global REAL *winding,             // n: winding numbers
    __global uint *index_out,           // n x 6 RES^2 visible triangles (when keep_index)
    const int keep_index,
    __global REAL *depth_slab,          // MAP_PIXELS + LANES per work-item
    __global uint *index_slab,          // LANES + MAP_PIXELS + LANES per work-item
    __global real4 *moment_slab,        // n_padded per work-item (zero on entry, left zero)
    __global REAL *record_slab,         // RECORDS x n_padded per work-item
    __global uint *face_record_slab)    // FACE_RECORDS x n_padded per work-item
{
    const int item = get_global_id(0), items = get_global_size(0);
    __global REAL *depth = depth_slab + (size_t)item * (MAP_PIXELS + LANES);
    __global uint *index = index_slab + (size_t)item * (MAP_PIXELS + 2 * LANES) + LANES;  // row[-1] readable
    __global real4 *moments = moment_slab + (size_t)item * n_padded;
    __global REAL *records = record_slab + (size_t)item * RECORDS * n_padded;
    __global uint *face_records = face_record_slab + (size_t)item * FACE_RECORDS * n_padded;
    REAL centres[STRIDE];                                     // pixel centre coordinates, by index
    for (int i = 0; i < STRIDE; ++i) centres[i] = CENTRE(i);
    for (int point = item; point < n_points; point += items) {
        const real4 eta = points[point];
        for (int k = 0; k < MAP_PIXELS; k += LANES) {
            vstorev((realv)(REAL)-1, 0, depth + k);
            vstorev((uintv)NO_TRIANGLE, 0, index + k);
        }

        // 1a. set-up, LANES triangles at a time: the records, and the winding number
        realv angle_sum = (realv)(REAL)0;
        for (int tb = 0; tb < n_padded; tb += LANES)
            SETUP(tb)
        {
            REAL angles[LANES];
            vstorev(angle_sum, 0, angles);
            REAL total_angle = (REAL)0;
            for (int l = 0; l < LANES; ++l) total_angle += angles[l];
            winding[point] = total_angle * (REAL)(2.0 / (4.0 * 3.14159265358979323846));
        }

        // 1b. rasterization, triangles in index order, on the faces of their masks
        for (int t = 0; t < n_triangles; ++t) {
            uint faces = face_records[t];
            if (!faces) continue;                                // back face, edge-on, or no pixel
            const uint id = (uint)t;
            __global const REAL *record = records + t;
            do {
                const int g = 31 - clz(faces & (0u - faces));     // lowest face of the mask
                faces &= faces - 1u;
                const uint code = face_records[(1 + g) * n_padded + t];
                // face frame (face_frame) of E0, E1, E2, Q straight from the records' rows:
                // u = x_{axis+1}, v = x_{axis+2}, w = +-x_axis
                const int axis = g >> 1;
                __global const REAL *ru = record + (axis == 2 ? 0 : axis + 1) * n_padded;
                __global const REAL *rv = record + (axis == 0 ? 2 : axis - 1) * n_padded;
                __global const REAL *rw = record + axis * n_padded;
                const REAL sw = (g & 1) ? (REAL)-1 : (REAL)1;
                const int k3 = 3 * n_padded;
#define FACE_EDGE(k) (real4)(ru[(k) * k3], rv[(k) * k3], sw * rw[(k) * k3], (REAL)0)
                const real4 F0 = FACE_EDGE(0), F1 = FACE_EDGE(1), F2 = FACE_EDGE(2), FQ = FACE_EDGE(3);
#undef FACE_EDGE
                __global REAL *face_depth = depth + g * FACE_PIXELS;
                __global uint *face_index = index + g * FACE_PIXELS;
                if (code == SPANS) {
                    raster_rows(face_depth, face_index, centres, id, F0, F1, F2, FQ, 0, RES - 1);
                    continue;
                }
                const int i0 = code & 0xFF, i1 = (code >> 8) & 0xFF, j1 = code >> 24;
                if (i1 - i0 < HALF) {                    // narrow box: two rows per vector
                    const int s0 = min(i0, RES - HALF);
                    for (int j = (code >> 16) & 0xFF; j <= j1; j += 2)
                        raster_pair(face_depth, face_index, centres, (uintv)id, min(j, RES - 2), s0, F0, F1, F2, FQ);
                    continue;
                }
                for (int j = (code >> 16) & 0xFF; j <= j1; ++j)
                    raster_row(face_depth, face_index, centres, (uintv)id, j, F0, F1, F2, FQ, i0, i1);
            } while (faces);
        }

        // 2. integration: runs of one triangle per row, from the prefix sums (a loop per face:
        // its frame's swizzle is then a constant)
#ifndef PROFILE_NO_INTEGRATION
        INTEGRATE_FACE(0) INTEGRATE_FACE(1) INTEGRATE_FACE(2)
        INTEGRATE_FACE(3) INTEGRATE_FACE(4) INTEGRATE_FACE(5)
#endif
        // 3. weights, LANES triangles at a time: corner k's weight (b x c, c x a, a x b) . M / det =
        // E_k . M / |det| (the records), then added to the row in triangle order
        __global REAL *out = weights + (size_t)point * n_vertices;
        for (int v = 0; v < n_vertices; ++v) out[v] = (REAL)0;
        REAL total = (REAL)0;
        for (int tb = 0; tb < n_padded; tb += LANES) {
            __global REAL *mp = (__global REAL *)(moments + tb);     // LANES real4: x y z w x y z w ...
            const realv m0 = vloadv(0, mp), m1 = vloadv(1, mp), m2 = vloadv(2, mp), m3 = vloadv(3, mp);
            const realv Mx = (realv)(shuffle2(m0, m1, MOMENT_X), shuffle2(m2, m3, MOMENT_X));
            const realv My = (realv)(shuffle2(m0, m1, MOMENT_X + 1), shuffle2(m2, m3, MOMENT_X + 1));
            const realv Mz = (realv)(shuffle2(m0, m1, MOMENT_X + 2), shuffle2(m2, m3, MOMENT_X + 2));
            uint seen = DIFFERENT_BITS(CAT(as_uint, LANES)(MASK_INT((Mx != (REAL)0) | (My != (REAL)0) | (Mz != (REAL)0))),
                                       (uintv)0);
            if (!seen) continue;
            for (int k = 0; k < 4; ++k) vstorev((realv)(REAL)0, k, mp);
#define RV(k) vloadv(0, records + (k) * n_padded + tb)
            REAL w0[LANES], w1[LANES], w2[LANES];
            vstorev(fmax((RV(0) * Mx + RV(1) * My + RV(2) * Mz) * RV(12), (REAL)0), 0, w0);
            vstorev(fmax((RV(3) * Mx + RV(4) * My + RV(5) * Mz) * RV(12), (REAL)0), 0, w1);
            vstorev(fmax((RV(6) * Mx + RV(7) * My + RV(8) * Mz) * RV(12), (REAL)0), 0, w2);
#undef RV
            do {
                const int l = 31 - clz(seen & (0u - seen));            // lowest triangle seen
                seen &= seen - 1u;
                const int4 tri = triangles[tb + l];
                out[tri.x] += w0[l]; out[tri.y] += w1[l]; out[tri.z] += w2[l];
                total += w0[l] + w1[l] + w2[l];
            } while (seen);
        }
        const REAL inv_total = total > (REAL)0 ? (REAL)1 / total : (REAL)0;
        for (int v = 0; v < n_vertices; ++v) out[v] *= inv_total;
    }
}

#endif  // ITEMS
