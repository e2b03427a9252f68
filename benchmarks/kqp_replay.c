/* Replay a recorded sequence of box-constrained QPs to the kqp solver (koopmpc/control/csrc/kqp.h),
 * timing every solve with CLOCK_MONOTONIC: the measurement loop of benchmarks/bench_kbox.py. */
#define _POSIX_C_SOURCE 199309L
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "kqp.h"

static double now(void)
{
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (double)t.tv_sec + 1e-9 * (double)t.tv_nsec;
}

/* use_box 0: kqp's dual method only; 1: kbox first. Solves nqp QPs (x_unc, lb, ub rows of nv), the
 * warm start cleared where cold[t]; writes the time (s), iterations, status, method (1: kbox, 2: the
 * dual method) and solution of each.
 * Returns 0, or -1 when the memory could not be allocated. */
int kqp_replay(int use_box, int nv, int nqp, const double *J0, const double *XU, const double *LB, const double *UB,
               const unsigned char *cold, int stage_vars, int shift_after, double *times, int *iters, int *status,
               int *method, double *X)
{
    kqp_t s;
    double *mem = malloc(sizeof(double) * kqp_mem_reals(nv, 0));
    int *imem = malloc(sizeof(int) * kqp_mem_ints(nv, 0)), t;
    if (!mem || !imem) {
        free(mem);
        free(imem);
        return -1;
    }
    kqp_setup(&s, nv, 0, J0, NULL, NULL, NULL, mem, imem);
    s.use_box = use_box;
    s.stage_vars = stage_vars;
    s.shift_after = shift_after;
    for (t = 0; t < nqp; ++t) {
        size_t o = (size_t)t * nv;
        double t0;
        if (cold[t]) kqp_cold(&s);
        t0 = now();
        status[t] = kqp_solve_unc(&s, XU + o, LB + o, UB + o, NULL, NULL);
        times[t] = now() - t0;
        iters[t] = s.iterations;
        method[t] = s.method;
        memcpy(X + o, s.x, sizeof(double) * nv);
    }
    free(mem);
    free(imem);
    return 0;
}
