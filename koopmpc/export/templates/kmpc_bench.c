/* Timing helpers for koopmpc.export.load_c (not part of the embedded library): run T steps of
 * recorded measurements and references and time each step in nanoseconds; estimate the core clock. */
#define _POSIX_C_SOURCE 199309L
#include <time.h>

#include "kmpc_bench.h"

int kmpc_replay(kmpc_t *c, const kmpc_real *Y, const kmpc_real *Yref, int T, kmpc_real *U, double *ns, int *codes)
{
    int k;
    for (k = 0; k < T; ++k) {
        struct timespec t0, t1;
        clock_gettime(CLOCK_MONOTONIC, &t0);
        codes[k] = kmpc_step(c, Y + (size_t)k * KMPC_P, Yref + (size_t)k * KMPC_P, U + (size_t)k * KMPC_M);
        clock_gettime(CLOCK_MONOTONIC, &t1);
        ns[k] = (double)(t1.tv_sec - t0.tv_sec) * 1e9 + (double)(t1.tv_nsec - t0.tv_nsec);
    }
    return 0;
}

/* The core clock in GHz, from a chain of n dependent 64-bit integer multiplies (3 cycles each on x86-64
 * cores since 2011 and on Arm's Cortex-A72/A76): a machine whose clock moves between runs (a shared
 * host) makes every time above move with it. */
double kmpc_clock_ghz(long n)
{
    volatile unsigned long long k = 0x9E3779B97F4A7C15ull | 1;
    volatile unsigned long long sink;
    unsigned long long x = k;
    struct timespec t0, t1;
    long i;
    double ns;
    clock_gettime(CLOCK_MONOTONIC, &t0);
    for (i = 0; i < n; ++i) x *= k; /* (k read each time: the compiler cannot fold multiplies into powers of k) */
    clock_gettime(CLOCK_MONOTONIC, &t1);
    sink = x;
    (void)sink;
    ns = (double)(t1.tv_sec - t0.tv_sec) * 1e9 + (double)(t1.tv_nsec - t0.tv_nsec);
    return ns > 0 ? 3.0 * (double)n / ns : 0.0;
}
