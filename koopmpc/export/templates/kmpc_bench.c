/* Timing helper for koopmpc.export.load_c (not part of the embedded library): run T steps of
 * recorded measurements and references and time each step in nanoseconds. */
#define _POSIX_C_SOURCE 199309L
#include <time.h>

#include "kmpc.h"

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
