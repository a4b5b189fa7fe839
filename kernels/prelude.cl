// Prelude of every kernel file: token pasting, the vector types of REAL, and row stores.
// Build options set by spacedeform.backend.engine: -DREAL=float|double -DLANES=<vector width>.

#define CAT_(a, b) a##b
#define CAT(a, b) CAT_(a, b)
typedef CAT(REAL, 4) real4;
typedef CAT(REAL, LANES) realv;
#define vloadv CAT(vload, LANES)
#define vstorev CAT(vstore, LANES)

// Rows written once: plain stores, or with -DNONTEMPORAL=1 (CPUs, clang-based compilers)
// streaming stores of whole cache lines where the destination is aligned (a bool aligned_out in
// scope says so): no read of the lines before the write.
#define STORE_PLAIN(value, p) vstorev((value), 0, (p));
#if defined(NONTEMPORAL) && defined(__clang__)
#define STORE_STREAM(value, p)                                                         \
    { if (aligned_out) __builtin_nontemporal_store((value), (__global realv *)(p)); else vstorev((value), 0, (p)); }
#else
#define STORE_STREAM STORE_PLAIN
#endif
