// The float64 re-evaluation thresholds of the MVC and Green kernels have one value each, on the
// host (spacedeform.tolerances.KERNEL_TOLERANCES), which the engine passes as build options to
// every program: no default here.
#if !defined(NEAR_TOLERANCE) || !defined(FAR_TOLERANCE) || !defined(ERROR_TOLERANCE) || !defined(ROUNDING)
#error "build with -DNEAR_TOLERANCE -DFAR_TOLERANCE -DERROR_TOLERANCE -DROUNDING (spacedeform.tolerances)"
#endif
