"""The tolerances that several parts of spacedeform share, each with one value.

Implementation notes: ``docs/guide/implementation.md``.
"""

#: A point within this distance of a cage vertex (or this angular gap of a face or an edge) is
#: on the cage: MVC's twin gives it the interpolating limit, Green's moves it with its nearest face.
ON_CAGE = 1e-10
#: A point this close to the cage surface counts as inside it (harmonic coordinates' inside test).
INSIDE_SLACK = 1e-7
#: Winding numbers from a float32 kernel this close to 1/2 are recomputed in float64.
AMBIGUOUS_WINDING = 1e-3
#: One-sided derivatives at points on the cage are taken this far inside.
INSIDE_STEP = 1e-6
#: Re-evaluation thresholds of the MVC and Green kernels by float type (build options of
#: ``kernels/mvc.cl`` and ``kernels/green.cl``, which have no defaults of their own): points
#: nearer than NEAR to a corner, an edge or a face, farther than FAR from every corner, or whose
#: estimated relative rounding error exceeds ERROR are re-evaluated in float64; ROUNDING is the
#: unit roundoff of the type.
KERNEL_TOLERANCES = {
    "float32": dict(NEAR_TOLERANCE=1e-3, FAR_TOLERANCE=50.0, ERROR_TOLERANCE=1e-5, ROUNDING=6e-8),
    "float64": dict(NEAR_TOLERANCE=1e-8, FAR_TOLERANCE=1e100, ERROR_TOLERANCE=1e-12, ROUNDING=1.2e-16),
}
