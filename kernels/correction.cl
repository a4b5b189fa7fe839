// The positivity-preserving correction of harmonic coordinates, one work-item per point (row):
// exponential tilting w_j exp(mu . d_j) / Z of the row's kept weights w_j (d_j = v_j - x, the
// normalized cage frame, computed here from the weight's vertex index: not stored per weight), mu
// minimising the convex F(mu) = log sum_j w_j exp(mu . d_j) by damped Newton steps with an Armijo
// line search, so that the row reproduces its point (sum p_j d_j = 0) with a partition of unity.
// The same algorithm, step for step, as its NumPy twin
// spacedeform.coordinates.harmonic.coordinates._positive_correction. Built in float64 only.
//
// Build options beyond the common ones: -DITERATIONS=<Newton steps> -DCORRECTION_TOL=<stop when
// the largest |sum p_j d_j| is at most this> -DSEARCH_STEPS=<line-search halvings>.

#include "prelude.cl"

// d_j = v_j - x of entry j (x: the row's point x0, x1, x2), as the host computes it
#define OFFSETS(j)                                                                     \
    const int vertex = indices[j];                                                     \
    const REAL x = vertices[3 * vertex] - x0, y = vertices[3 * vertex + 1] - x1,        \
               z = vertices[3 * vertex + 2] - x2;

#define CORRECTION_INPUTS                                                              \
    __global const REAL *w, __global const int *indices,                               \
    __global const REAL *vertices,       /* (V, 3), normalized cage frame */           \
    const REAL x0, const REAL x1, const REAL x2

// F(mu) of the row's entries first..last-1; p_j (unnormalised e_j) are not kept
static REAL objective(CORRECTION_INPUTS, const long first, const long last, const REAL m0, const REAL m1,
                      const REAL m2)
{
    REAL top = -INFINITY;
    for (long j = first; j < last; ++j) {
        OFFSETS(j)
        top = fmax(top, x * m0 + y * m1 + z * m2);
    }
    REAL Z = 0;
    for (long j = first; j < last; ++j) {
        OFFSETS(j)
        Z += w[j] * exp(x * m0 + y * m1 + z * m2 - top);
    }
    return log(Z) + top;
}

__kernel void positive_correction(__global const REAL *w, __global const int *indices,
                                  __global const REAL *vertices, __global const REAL *points,  /* (n, 3) */
                                  __global const long *indptr, __global REAL *out, __global REAL *deviation,
                                  const int n)
{
    const int row = get_global_id(0);
    if (row >= n)
        return;
    const REAL x0 = points[3 * row], x1 = points[3 * row + 1], x2 = points[3 * row + 2];
    const long first = indptr[row], last = indptr[row + 1];
    deviation[row] = 0;
    if (last == first)
        return;
    REAL m0 = 0, m1 = 0, m2 = 0;
    for (int iteration = 0; iteration <= ITERATIONS; ++iteration) {
        // p = w exp(mu . d) / Z at the current mu; its first and second moments
        REAL top = -INFINITY;
        for (long j = first; j < last; ++j) {
            OFFSETS(j)
            top = fmax(top, x * m0 + y * m1 + z * m2);
        }
        REAL Z = 0;
        for (long j = first; j < last; ++j) {
            OFFSETS(j)
            const REAL e = w[j] * exp(x * m0 + y * m1 + z * m2 - top);
            out[j] = e;
            Z += e;
        }
        const REAL F = log(Z) + top;
        REAL g0 = 0, g1 = 0, g2 = 0, h00 = 0, h01 = 0, h02 = 0, h11 = 0, h12 = 0, h22 = 0;
        for (long j = first; j < last; ++j) {
            OFFSETS(j)
            const REAL p = out[j] / Z;
            out[j] = p;
            g0 += p * x; g1 += p * y; g2 += p * z;
            h00 += p * x * x; h01 += p * x * y; h02 += p * x * z;
            h11 += p * y * y; h12 += p * y * z; h22 += p * z * z;
        }
        const REAL worst = fmax(fabs(g0), fmax(fabs(g1), fabs(g2)));
        deviation[row] = worst;
        if (iteration == ITERATIONS || !(worst > (REAL)CORRECTION_TOL))
            break;
        // Newton step: (H - g g^T + 1e-12 trace I) step = -g
        h00 -= g0 * g0; h01 -= g0 * g1; h02 -= g0 * g2; h11 -= g1 * g1; h12 -= g1 * g2; h22 -= g2 * g2;
        const REAL ridge = (REAL)1e-12 * fmax(h00 + h11 + h22, (REAL)1e-300);
        h00 += ridge; h11 += ridge; h22 += ridge;
        const REAL c00 = h11 * h22 - h12 * h12, c01 = h02 * h12 - h01 * h22, c02 = h01 * h12 - h02 * h11;
        const REAL c11 = h00 * h22 - h02 * h02, c12 = h01 * h02 - h00 * h12, c22 = h00 * h11 - h01 * h01;
        const REAL det = h00 * c00 + h01 * c01 + h02 * c02;
        const REAL s0 = -(c00 * g0 + c01 * g1 + c02 * g2) / det;
        const REAL s1 = -(c01 * g0 + c11 * g1 + c12 * g2) / det;
        const REAL s2 = -(c02 * g0 + c12 * g1 + c22 * g2) / det;
        const REAL slope = g0 * s0 + g1 * s1 + g2 * s2;
        REAL t = 1;
        int accepted = 0;
        for (int search = 0; search < SEARCH_STEPS; ++search) {
            const REAL trial = objective(w, indices, vertices, x0, x1, x2, first, last,
                                         m0 + t * s0, m1 + t * s1, m2 + t * s2);
            // Armijo's decrease, or a decrease below F's rounding (near the optimum, where
            // Newton's full step is right and no trial can be told apart from F)
            if (trial <= F + (REAL)1e-4 * t * slope || -slope <= (REAL)1e-15 * (fabs(F) + 1)) {
                accepted = (m0 + t * s0 != m0) || (m1 + t * s1 != m1) || (m2 + t * s2 != m2);
                m0 += t * s0; m1 += t * s1; m2 += t * s2;
                break;
            }
            t *= (REAL)0.5;
        }
        if (!accepted)          // no step changes mu: the row stays where it is
            break;
    }
}
