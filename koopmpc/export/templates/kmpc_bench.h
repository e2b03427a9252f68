/* Timing helpers of kmpc_bench.c (not part of the embedded library): used by koopmpc.export.load_c
 * through ctypes and by the kmpc_replay program. */
#ifndef KMPC_BENCH_H
#define KMPC_BENCH_H

#include "kmpc.h"

/* Run T steps of Y (T rows of KMPC_P, NaN = lost) with the references Yref (T rows of KMPC_P), writing
 * U (T rows of KMPC_M), each kmpc_step's time in nanoseconds (ns, T) and its return code (codes, T). */
int kmpc_replay(kmpc_t *c, const kmpc_real *Y, const kmpc_real *Yref, int T, kmpc_real *U, double *ns, int *codes);
/* The core clock in GHz, from a chain of n dependent 64-bit integer multiplies. */
double kmpc_clock_ghz(long n);

#endif
