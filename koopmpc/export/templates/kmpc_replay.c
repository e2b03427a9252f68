/* kmpc_replay: run recorded measurements through the exported controller and write its commands
 * and the time of each step, to check and time a build on the computer it is for (not part of the
 * embedded library; koopmpc.export.replay.record_replay writes the input, read_replay_output reads
 * the output: docs/embedded.md, "Check the build there").
 *
 *     kmpc_replay IN OUT [PASSES]
 *
 * IN (little-endian): the 8 bytes "KMPCRIN1"; int32 p, m, n_y_rows, n_u_rows, T, has_u_held,
 * has_expected; float64 tolerance; then float64 y_history (n_y_rows, p) with NaN = lost, u_history
 * (n_u_rows, m), u_held (m) when has_u_held, Y (T, p) with NaN = lost, Y_ref (T, p), and when
 * has_expected the commands expected (T, m) (the Python controller's: koopmpc.export.replay.
 * record_replay), which the program compares with its own; all row-major.
 * OUT: the 8 bytes "KMPCROUT"; int32 T, m, passes, bytes per real of the build (8 or 4),
 * identical (1 when every pass gave the first pass's commands bit for bit); float64 clock in GHz;
 * float64 U (T, m) of the first pass; int32 codes (T) of kmpc_step; float64 step times (T) in ns,
 * each step's minimum over the passes.
 * Each pass starts from the same kmpc_reset. Exit status 0, or 1 (bad arguments or file), 2 (the
 * file's sizes are not this library's), 3 (kmpc_reset refused the history), 4 (the commands differ
 * from the expected ones by more than the tolerance; the output is written). */
#define _POSIX_C_SOURCE 199309L
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "kmpc_bench.h"

static kmpc_t ctl; /* all of the controller's memory, static */

/* n float64 from f into a new array of kmpc_real (NULL for n = 0 or on a short read: *ok = 0) */
static kmpc_real *read_reals(FILE *f, size_t n, int *ok)
{
    kmpc_real *out;
    size_t i;
    if (n == 0 || !*ok) return NULL;
    out = malloc(sizeof(kmpc_real) * n);
    if (!out) {
        *ok = 0;
        return NULL;
    }
    for (i = 0; i < n; ++i) {
        double v;
        if (fread(&v, sizeof v, 1, f) != 1) {
            *ok = 0;
            break;
        }
        out[i] = (kmpc_real)v;
    }
    return out;
}

static int cmp_double(const void *a, const void *b)
{
    double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}

int main(int argc, char **argv)
{
    FILE *f;
    char magic[8];
    int32_t h[7];
    int p, m, ny, nu, T, has_held, has_exp, passes = 20, ok = 1, identical = 1, n_err = 0, n_fb = 0, k, j, pass;
    kmpc_real *yh, *uh, *held, *Y, *R, *U, *U1, *expected;
    double *ns, *best, *sorted, clock, tol, worst_du = 0;
    int has_nan = 0, match = 1;
    int *codes, *codes1;
    if (argc < 3 || argc > 4 || (argc == 4 && (passes = atoi(argv[3])) < 1)) {
        fprintf(stderr, "usage: %s IN OUT [PASSES >= 1]\n", argv[0]);
        return 1;
    }
    f = fopen(argv[1], "rb");
    if (!f) {
        fprintf(stderr, "kmpc_replay: cannot open %s\n", argv[1]);
        return 1;
    }
    if (fread(magic, 1, 8, f) != 8 || memcmp(magic, "KMPCRIN1", 8) != 0 || fread(h, sizeof(int32_t), 7, f) != 7 ||
        fread(&tol, sizeof tol, 1, f) != 1) {
        fprintf(stderr, "kmpc_replay: %s is not a replay input (koopmpc.export.write_replay_input)\n", argv[1]);
        fclose(f);
        return 1;
    }
    p = h[0], m = h[1], ny = h[2], nu = h[3], T = h[4], has_held = h[5], has_exp = h[6];
    if (p != KMPC_P || m != KMPC_M) {
        fprintf(stderr, "kmpc_replay: %s has %d outputs and %d commands; this library has %d and %d\n", argv[1], p,
                m, KMPC_P, KMPC_M);
        fclose(f);
        return 2;
    }
    if (ny < 1 || nu < 0 || T < 1 || (has_held != 0 && has_held != 1) || (has_exp != 0 && has_exp != 1)) {
        fprintf(stderr, "kmpc_replay: %s: bad sizes (y_history rows %d >= 1, u_history rows %d >= 0, steps %d >= 1)\n",
                argv[1], ny, nu, T);
        fclose(f);
        return 1;
    }
    yh = read_reals(f, (size_t)ny * p, &ok);
    uh = read_reals(f, (size_t)nu * m, &ok);
    held = has_held ? read_reals(f, (size_t)m, &ok) : NULL;
    Y = read_reals(f, (size_t)T * p, &ok);
    R = read_reals(f, (size_t)T * p, &ok);
    expected = has_exp ? read_reals(f, (size_t)T * m, &ok) : NULL;
    fclose(f);
    U = malloc(sizeof(kmpc_real) * (size_t)T * m);
    U1 = malloc(sizeof(kmpc_real) * (size_t)T * m);
    ns = malloc(sizeof(double) * (size_t)T);
    best = malloc(sizeof(double) * (size_t)T);
    sorted = malloc(sizeof(double) * (size_t)T);
    codes = malloc(sizeof(int) * (size_t)T);
    codes1 = malloc(sizeof(int) * (size_t)T);
    if (!ok || !U || !U1 || !ns || !best || !sorted || !codes || !codes1) {
        fprintf(stderr, "kmpc_replay: %s is shorter than its sizes say (or out of memory)\n", argv[1]);
        return 1;
    }
    kmpc_init(&ctl);
    for (pass = 0; pass < passes; ++pass) {
        int rc = kmpc_reset(&ctl, yh, ny, uh, nu, held);
        if (rc != KMPC_OK) {
            fprintf(stderr, "kmpc_replay: kmpc_reset returned %d (u_held outside the bounds, or u_history not finite)\n",
                    rc);
            return 3;
        }
        kmpc_replay(&ctl, Y, R, T, pass ? U : U1, ns, pass ? codes : codes1);
        for (k = 0; k < T; ++k) best[k] = pass == 0 || ns[k] < best[k] ? ns[k] : best[k];
        if (pass) {
            identical &= memcmp(U, U1, sizeof(kmpc_real) * (size_t)T * m) == 0;
            identical &= memcmp(codes, codes1, sizeof(int) * (size_t)T) == 0;
        }
    }
    clock = kmpc_clock_ghz(10000000L); /* (after the passes: a core that idled has ramped its clock up by then) */
    f = fopen(argv[2], "wb");
    if (!f) {
        fprintf(stderr, "kmpc_replay: cannot write %s\n", argv[2]);
        return 1;
    }
    {
        int32_t o[5];
        o[0] = T, o[1] = m, o[2] = passes, o[3] = (int32_t)sizeof(kmpc_real), o[4] = identical;
        ok = fwrite("KMPCROUT", 1, 8, f) == 8 && fwrite(o, sizeof(int32_t), 5, f) == 5 &&
             fwrite(&clock, sizeof clock, 1, f) == 1;
    }
    for (k = 0; ok && k < T * m; ++k) {
        double v = (double)U1[k];
        ok = fwrite(&v, sizeof v, 1, f) == 1;
    }
    for (k = 0; ok && k < T; ++k) {
        int32_t c32 = codes1[k];
        ok = fwrite(&c32, sizeof c32, 1, f) == 1;
        n_err += codes1[k] < 0;
        n_fb += codes1[k] > 0;
    }
    ok = ok && fwrite(best, sizeof(double), (size_t)T, f) == (size_t)T;
    if (fclose(f) != 0 || !ok) {
        fprintf(stderr, "kmpc_replay: writing %s failed\n", argv[2]);
        return 1;
    }
    if (has_exp)
        for (k = 0; k < T * m; ++k) {
            double du = (double)U1[k] - (double)expected[k];
            du = du < 0 ? -du : du;
            if (du != du) has_nan = 1;
            else if (du > worst_du) worst_du = du;
        }
    match = !has_nan && worst_du <= tol;
    memcpy(sorted, best, sizeof(double) * (size_t)T);
    qsort(sorted, (size_t)T, sizeof(double), cmp_double);
    j = (int)(0.9 * T);
    printf("kmpc_replay: n = %d, %d steps x %d passes (%s): step median %.2f us, 90th percentile %.2f us, worst "
           "%.2f us (each step's minimum over the passes); clock about %.2f GHz; %d fallbacks, %d errors; passes %s\n",
           KMPC_N, T, passes, sizeof(kmpc_real) == 8 ? "double" : "float", 1e-3 * sorted[T / 2],
           1e-3 * sorted[j < T ? j : T - 1], 1e-3 * sorted[T - 1], clock, n_fb, n_err,
           identical ? "identical" : "DIFFER");
    if (has_exp)
        printf("kmpc_replay: commands against the expected ones: max |du| = %.2g%s (tolerance %.2g): %s\n", worst_du,
               has_nan ? " and NaN" : "", tol, match ? "match" : "DIFFER");
    free(yh), free(uh), free(held), free(Y), free(R), free(U), free(U1), free(ns), free(best), free(sorted);
    free(codes), free(codes1), free(expected);
    return match ? 0 : 4;
}
