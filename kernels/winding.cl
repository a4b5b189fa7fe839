// Generalized winding numbers (Jacobson, Kavan, Sorkine-Hornung, "Robust inside-outside segmentation
// using generalized winding numbers", SIGGRAPH 2013): per point, the sum over the triangles of their
// signed solid angles (Van Oosterom & Strackee's atan2 formula) over 4 pi. One work-item per point,
// the cage's corners read from global memory; built in float64 only. The NumPy twin is
// spacedeform.mesh.queries.winding_numbers_numpy, the same formula in the same frame.

#include "prelude.cl"

__kernel void winding_numbers(__global const REAL *points, __global const REAL *corners, const int n,
                              const int triangles, __global REAL *out)
{
    const int item = get_global_id(0);
    if (item >= n)
        return;
    const REAL px = points[3 * item], py = points[3 * item + 1], pz = points[3 * item + 2];
    REAL sum = 0;
    for (int t = 0; t < triangles; ++t) {
        __global const REAL *c = corners + 9 * t;
        const REAL ax = c[0] - px, ay = c[1] - py, az = c[2] - pz;
        const REAL bx = c[3] - px, by = c[4] - py, bz = c[5] - pz;
        const REAL cx = c[6] - px, cy = c[7] - py, cz = c[8] - pz;
        const REAL la = sqrt(ax * ax + ay * ay + az * az), lb = sqrt(bx * bx + by * by + bz * bz),
                   lc = sqrt(cx * cx + cy * cy + cz * cz);
        const REAL det = ax * (by * cz - bz * cy) + ay * (bz * cx - bx * cz) + az * (bx * cy - by * cx);
        const REAL denominator = la * lb * lc + (ax * bx + ay * by + az * bz) * lc +
                                 (ax * cx + ay * cy + az * cz) * lb + (bx * cx + by * cy + bz * cz) * la;
        sum += atan2(det, denominator);
    }
    out[item] = sum / (REAL)(2 * M_PI);
}
