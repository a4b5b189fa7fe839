// solid_angle_atan2(y, x) on vectors realv of REAL (both defined by the including kernel):
// included by spacedeform.backend.engine.kernel_source into kernels that sum solid angles.
//
// atan2: the library's in double; in float, atan on [0, 1] by a degree-8 polynomial in t^2
// (absolute error 2.3e-8) and the usual octant reduction -- the library's vector atan2 halves
// the Green kernel's throughput on PoCL.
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
