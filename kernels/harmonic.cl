// Harmonic coordinates: the grid Laplace solve (multigrid-preconditioned conjugate gradients).
// Joshi, Meyer, DeRose, Green, Sanocki, "Harmonic coordinates for character articulation", SIGGRAPH 2007.
//
// Build options: -DREAL=float|double -DLANES=<vector width>.
// One grid node holds LANES right-hand sides (cage vertices) as one explicit vector (realv), so
// every operation works on LANES coordinate functions at once, with one mask test per node and
// contiguous loads and stores. Node (i, j, k) of an (nx, ny, nz) grid is at ((k * ny + j) * nx + i).
// The host launches every kernel with one work-group size (GROUP work-items along x), the global
// size rounded up to it, so that PoCL builds each kernel once, not once per grid size (about 0.15 s
// each, 5 s for a harmonic bind on a grid of new dimensions); work-items past the grid return.
// mask: UNKNOWN marks the nodes solved for; the known values (Dirichlet nodes, cut edges) are all in
// the right-hand side, so every vector holds zeros at every node that is not UNKNOWN and the
// kernels write nothing there. Unknown nodes are never on the grid's border, so their six
// neighbours always exist.
//
// Operator (without the 1/h^2 factor): (A u)_i = diag_i u_i - sum of the neighbours linked to i,
// where bit 2 * axis + (0: -, 1: +) of links[i] marks a linked unknown neighbour. On the finest
// level this is the symmetric Shortley-Weller scheme of harmonic/boundary.py (diag = sum of the coupling
// weights, 1 per grid edge and 1/theta per edge cut by the cage, the cut edges' known values
// being in the right-hand side); on coarse levels (spacing 2h) diag = 6 and every neighbour is
// linked (the coarse right-hand side is 4 R r, R: full weighting). A is symmetric positive definite.

#include "prelude.cl"
#define UNKNOWN 2

#define NODE(i, j, k) (((size_t)(k) * ny + (j)) * nx + (i))

inline realv linked_sum(__global const REAL* u, size_t node, size_t sy, size_t sz, uint l) {
    realv s = (realv)(0);
    if (l & 1u) s += vloadv(node - 1, u);
    if (l & 2u) s += vloadv(node + 1, u);
    if (l & 4u) s += vloadv(node - sy, u);
    if (l & 8u) s += vloadv(node + sy, u);
    if (l & 16u) s += vloadv(node - sz, u);
    if (l & 32u) s += vloadv(node + sz, u);
    return s;
}

// q = A p at the unknown nodes.
__kernel void laplacian(__global const REAL* p, __global REAL* q, __global const uchar* mask,
                        __global const REAL* diag, __global const uchar* links, int nx, int ny, int nz) {
    int i = get_global_id(0), j = get_global_id(1), k = get_global_id(2);
    if (i >= nx) return;
    size_t node = NODE(i, j, k);
    if (mask[node] != UNKNOWN) return;
    size_t sy = nx, sz = (size_t)nx * ny;
    vstorev(diag[node] * vloadv(node, p) - linked_sum(p, node, sy, sz, links[node]), node, q);
}

// r = f - A u at the unknown nodes.
__kernel void residual(__global const REAL* u, __global const REAL* f, __global REAL* r,
                       __global const uchar* mask, __global const REAL* diag, __global const uchar* links,
                       int nx, int ny, int nz) {
    int i = get_global_id(0), j = get_global_id(1), k = get_global_id(2);
    if (i >= nx) return;
    size_t node = NODE(i, j, k);
    if (mask[node] != UNKNOWN) return;
    size_t sy = nx, sz = (size_t)nx * ny;
    vstorev(vloadv(node, f) + linked_sum(u, node, sy, sz, links[node]) - diag[node] * vloadv(node, u), node, r);
}

// One Gauss-Seidel half sweep over the nodes of one colour ((i + j + k) % 2 == colour):
// u = (f + sum of linked neighbours) / diag. Work-item x covers every other node of a row.
__kernel void smooth(__global REAL* u, __global const REAL* f, __global const uchar* mask,
                     __global const REAL* diag, __global const uchar* links,
                     int nx, int ny, int nz, int colour) {
    int j = get_global_id(1), k = get_global_id(2);
    int i = 2 * get_global_id(0) + ((j + k + colour) & 1);
    if (i >= nx) return;
    size_t node = NODE(i, j, k);
    if (mask[node] != UNKNOWN) return;
    size_t sy = nx, sz = (size_t)nx * ny;
    vstorev((vloadv(node, f) + linked_sum(u, node, sy, sz, links[node])) / diag[node], node, u);
}

// The first red half-sweep of smooth from u = 0: u = f / diag at the unknowns of `colour` and 0 at
// every other node (the whole grid: it stands for zeroing u, then smooth, in one pass).
__kernel void smooth_from_zero(__global REAL* u, __global const REAL* f, __global const uchar* mask,
                               __global const REAL* diag, int nx, int ny, int nz, int colour) {
    int i = get_global_id(0), j = get_global_id(1), k = get_global_id(2);
    if (i >= nx) return;
    size_t node = NODE(i, j, k);
    if (mask[node] == UNKNOWN && ((i + j + k) & 1) == colour)
        vstorev(vloadv(node, f) / diag[node], node, u);
    else
        vstorev((realv)(0), node, u);
}

// Coarse right-hand side fc = 4 * full weighting of the fine residual r, at the coarse unknowns.
// Coarse node (I, J, K) sits on fine node (2I, 2J, 2K); weights (2 - |dx|)(2 - |dy|)(2 - |dz|) / 64.
__kernel void restrict_residual(__global const REAL* r, __global REAL* fc, __global const uchar* maskc,
                                int nx, int ny, int nz, int cx, int cy, int cz) {
    int I = get_global_id(0), J = get_global_id(1), K = get_global_id(2);
    if (I >= cx) return;
    size_t coarse = ((size_t)K * cy + J) * cx + I;
    if (maskc[coarse] != UNKNOWN) return;
    realv sum = (realv)(0);
    for (int dz = -1; dz <= 1; ++dz)
        for (int dy = -1; dy <= 1; ++dy) {
            size_t row = NODE(2 * I, 2 * J + dy, 2 * K + dz);
            REAL w = (REAL)((2 - abs(dy)) * (2 - abs(dz)));
            sum += w * (vloadv(row - 1, r) + (REAL)2 * vloadv(row, r) + vloadv(row + 1, r));
        }
    vstorev(sum * (REAL)(1.0 / 16.0), coarse, fc);
}

// u += trilinear interpolation of the coarse correction ec, at the fine unknowns.
__kernel void prolong_add(__global const REAL* ec, __global REAL* u, __global const uchar* mask,
                          int nx, int ny, int nz, int cx, int cy, int cz) {
    int i = get_global_id(0), j = get_global_id(1), k = get_global_id(2);
    if (i >= nx) return;
    size_t node = NODE(i, j, k);
    if (mask[node] != UNKNOWN) return;
    int i0 = i >> 1, i1 = (i + 1) >> 1, j0 = j >> 1, j1 = (j + 1) >> 1, k0 = k >> 1, k1 = (k + 1) >> 1;
    size_t sy = cx, sz = (size_t)cx * cy;
    size_t a = k0 * sz, b = k1 * sz, c = j0 * sy, d = j1 * sy;
    realv sum = vloadv(a + c + i0, ec) + vloadv(a + c + i1, ec) + vloadv(a + d + i0, ec) + vloadv(a + d + i1, ec)
              + vloadv(b + c + i0, ec) + vloadv(b + c + i1, ec) + vloadv(b + d + i0, ec) + vloadv(b + d + i1, ec);
    vstorev(vloadv(node, u) + sum * (REAL)0.125, node, u);
}

// x += alpha p, r -= alpha q (alpha per lane), at the unknown nodes (flat index).
__kernel void update_solution(__global REAL* x, __global REAL* r, __global const REAL* p,
                              __global const REAL* q, __global const REAL* alpha,
                              __global const uchar* mask, int n) {
    size_t node = get_global_id(0);
    if (node >= (size_t)n || mask[node] != UNKNOWN) return;
    realv a = vloadv(0, alpha);
    vstorev(vloadv(node, x) + a * vloadv(node, p), node, x);
    vstorev(vloadv(node, r) - a * vloadv(node, q), node, r);
}

// p = z + beta p, at the unknown nodes.
__kernel void update_direction(__global REAL* p, __global const REAL* z, __global const REAL* beta,
                               __global const uchar* mask, int n) {
    size_t node = get_global_id(0);
    if (node >= (size_t)n || mask[node] != UNKNOWN) return;
    vstorev(vloadv(node, z) + vloadv(0, beta) * vloadv(node, p), node, p);
}

// Partial sums of a.b and of the diagonally scaled a.c (sum of a c / diag^2) per lane: work-item g
// sums the g-th of G contiguous runs of nodes (G work-items; a node's LANES values fill whole cache
// lines, so runs stream on a CPU and cost a GPU nothing); the host adds the G partial sums in
// double precision.
__kernel void dot_pair(__global const REAL* a, __global const REAL* b, __global const REAL* c,
                       __global REAL* partial, __global const uchar* mask, __global const REAL* diag, int n) {
    size_t g = get_global_id(0), run = ((size_t)n + get_global_size(0) - 1) / get_global_size(0);
    size_t end = min((g + 1) * run, (size_t)n);
    realv ab = (realv)(0), ac = (realv)(0);
    for (size_t node = g * run; node < end; ++node) {
        if (mask[node] != UNKNOWN) continue;
        realv x = vloadv(node, a);
        REAL w = (REAL)1 / diag[node];
        ab += x * vloadv(node, b);
        ac += (w * w) * x * vloadv(node, c);
    }
    vstorev(ab, 2 * g, partial);
    vstorev(ac, 2 * g + 1, partial);
}

// The values of x at the nodes listed in `nodes` (those the points' interpolation reads), packed:
// the host reads them instead of the whole grid.
__kernel void gather_nodes(__global const REAL* x, __global const int* nodes, __global REAL* out, int n) {
    size_t i = get_global_id(0);
    if (i >= (size_t)n) return;
    vstorev(vloadv(nodes[i], x), i, out);
}

// A sparse right-hand side written into a zeroed vector: value e at lane lanes[e] of node nodes[e].
__kernel void scatter_entries(__global REAL* f, __global const int* nodes, __global const int* lanes,
                              __global const REAL* values, int n) {
    size_t e = get_global_id(0);
    if (e >= (size_t)n) return;
    f[(size_t)nodes[e] * LANES + lanes[e]] = values[e];
}

// The finest level's CG products fused into the passes that produce their operands, one grid row
// (j, k) per work-item, the row's partial sums to `partial` (row k * ny + j; the host adds them in
// double precision): a separate dot_pair read both vectors again.
// q = A p at the row's unknowns (as `laplacian`), and the row's sum of p . q.
__kernel void laplacian_dot(__global const REAL* p, __global REAL* q, __global const uchar* mask,
                            __global const REAL* diag, __global const uchar* links, int nx, int ny, int nz,
                            __global REAL* partial) {
    int j = get_global_id(0), k = get_global_id(1);
    if (j >= ny) return;
    size_t sy = nx, sz = (size_t)nx * ny;
    realv pq = (realv)(0);
    for (int i = 0; i < nx; ++i) {
        size_t node = NODE(i, j, k);
        if (mask[node] != UNKNOWN) continue;
        realv pv = vloadv(node, p);
        realv qv = diag[node] * pv - linked_sum(p, node, sy, sz, links[node]);
        vstorev(qv, node, q);
        pq += pv * qv;
    }
    vstorev(pq, (size_t)k * ny + j, partial);
}

// The half sweep of `smooth` over the row's nodes of `colour`, then the row's sums of f . u and of
// f . f / diag^2 over all its unknowns (those of the other colour are final: this sweep reads them).
__kernel void smooth_dot(__global REAL* u, __global const REAL* f, __global const uchar* mask,
                         __global const REAL* diag, __global const uchar* links, int nx, int ny, int nz,
                         int colour, __global REAL* partial) {
    int j = get_global_id(0), k = get_global_id(1);
    if (j >= ny) return;
    size_t sy = nx, sz = (size_t)nx * ny;
    realv fu = (realv)(0), ff = (realv)(0);
    for (int i = 0; i < nx; ++i) {
        size_t node = NODE(i, j, k);
        if (mask[node] != UNKNOWN) continue;
        realv fv = vloadv(node, f), uv;
        if (((i + j + k) & 1) == colour) {
            uv = (fv + linked_sum(u, node, sy, sz, links[node])) / diag[node];
            vstorev(uv, node, u);
        } else {
            uv = vloadv(node, u);
        }
        REAL w = (REAL)1 / diag[node];
        fu += fv * uv;
        ff += (w * w) * fv * fv;
    }
    vstorev(fu, 2 * ((size_t)k * ny + j), partial);
    vstorev(ff, 2 * ((size_t)k * ny + j) + 1, partial);
}
