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

#define CAT_(a, b) a##b
#define CAT(a, b) CAT_(a, b)
typedef CAT(REAL, 4) real4;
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

// Component k (0, 1, 2) of a real4.
inline REAL comp(real4 v, int k) { return k == 0 ? v.x : (k == 1 ? v.y : v.z); }

// The face frame of face f: w = s * x_axis, u = x_{axis+1}, v = x_{axis+2}.
inline real4 face_frame(real4 x, int f)
{
    const int axis = f >> 1;
    const REAL s = (f & 1) ? (REAL)-1 : (REAL)1;
    return (real4)(comp(x, (axis + 1) % 3), comp(x, (axis + 2) % 3), s * comp(x, axis), (REAL)0);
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
