// Generalized winding numbers (Jacobson, Kavan, Sorkine-Hornung, "Robust inside-outside segmentation
// using generalized winding numbers", SIGGRAPH 2013): per point, the sum over the triangles of their
// signed solid angles (Van Oosterom & Strackee's atan2 formula) over 4 pi. LANES points a work-item,
// the cage's corners read from global memory; built in float64 only. The NumPy twin is
// spacedeform.mesh.queries.winding_numbers_numpy, the same formula in the same frame.

#include "prelude.cl"

__kernel void winding_numbers(__global const REAL *points, __global const REAL *corners, const int n,
                              const int triangles, __global REAL *out)
{
    // LANES points a work-item, one a lane of the realv vectors (PoCL does not vectorise the
    // scalar code across work-items here); the last work-item repeats its last point in the lanes
    // past n and stores only those below
    const int first = get_global_id(0) * LANES;
    if (first >= n)
        return;
    REAL lanes[3 * LANES];
    for (int l = 0; l < LANES; ++l)
        for (int k = 0; k < 3; ++k)
            lanes[k * LANES + l] = points[3 * min(first + l, n - 1) + k];
    const realv px = vloadv(0, lanes), py = vloadv(0, lanes + LANES), pz = vloadv(0, lanes + 2 * LANES);
    realv sum = (realv)(0);
    for (int t = 0; t < triangles; ++t) {
        __global const REAL *c = corners + 9 * t;
        const realv ax = c[0] - px, ay = c[1] - py, az = c[2] - pz;
        const realv bx = c[3] - px, by = c[4] - py, bz = c[5] - pz;
        const realv cx = c[6] - px, cy = c[7] - py, cz = c[8] - pz;
        const realv la = sqrt(ax * ax + ay * ay + az * az), lb = sqrt(bx * bx + by * by + bz * bz),
                    lc = sqrt(cx * cx + cy * cy + cz * cz);
        const realv det = ax * (by * cz - bz * cy) + ay * (bz * cx - bx * cz) + az * (bx * cy - by * cx);
        const realv denominator = la * lb * lc + (ax * bx + ay * by + az * bz) * lc +
                                  (ax * cx + ay * cy + az * cz) * lb + (bx * cx + by * cy + bz * cz) * la;
        sum += atan2(det, denominator);
    }
    vstorev(sum / (REAL)(2 * M_PI), 0, lanes);
    for (int l = 0; l < LANES && first + l < n; ++l)
        out[first + l] = lanes[l];
}
