/*
 * kmpc: one fitted Koopman MPC controller, exported by koopmpc (koopmpc.export.export_c).
 *
 * Each control step runs, without allocation or file I/O:
 *   1. the steady-state lifted Kalman filter: predict with the command applied since the last
 *      step, correct with the new measurement y (NaN entries = lost markers: the exact gain
 *      (P H')[:, s] ((H P H' + R)[s, s])^-1 of the pattern s of seen markers, applied through the
 *      stored full gain and (H P H' + R)^-1 with a Cholesky factorisation of the lost entries'
 *      block), including the constant output disturbance estimate;
 *   2. the condensed MPC quadratic program (box bounds on every move, optional rate limits)
 *      solved exactly (kqp.h): with bounds only by a primal active-set method on an updated
 *      Cholesky factor of the free moves' Hessian (kbox.h), warm-started from the last plan's
 *      active set shifted one stage; with rate limits by a dual active-set method, warm-started
 *      from the last active set (which also takes over when kbox fails);
 *   3. the exact projection of the first move onto its bounds and rate limits, and, if the
 *      solver failed, the fallback: the previous plan shifted by one step, or the steady-state
 *      input of the reference (clipped);
 *   4. the valve map (kmpc_plant_inputs: e.g. inlets u, exhausts 1 - u).
 *
 * Arrays are row-major: y_history is (rows, KMPC_P), oldest row first, the last row the current
 * sample. Build with -DKOOPMPC_FLOAT for single precision (kmpc_real = float).
 * Typical use (30 Hz):
 *     static kmpc_t ctl;                      // all memory, static
 *     kmpc_init(&ctl);
 *     kmpc_reset(&ctl, y_hist, KMPC_HISTORY, u_hist, 1, NULL);
 *     every sample: read y; kmpc_step(&ctl, y, y_ref, u); kmpc_plant_inputs(u, valves); send valves
 */
#ifndef KMPC_H
#define KMPC_H

#include "kmpc_data.h"
#include "kqp.h"

typedef kqp_real kmpc_real;

/* return codes of kmpc_reset / kmpc_step (kmpc_status_t.code) */
#define KMPC_OK 0                  /* the QP was solved; u is its first move */
#define KMPC_FALLBACK_SHIFTED 1    /* the QP solve failed: previous plan shifted by one step */
#define KMPC_FALLBACK_REFERENCE 2  /* the QP solve failed: steady-state input of the reference */
#define KMPC_ERR_NOT_RESET (-1)    /* kmpc_step before kmpc_reset */
#define KMPC_ERR_ARGUMENT (-2)     /* bad argument (too few history rows, non-finite y_ref or u) */
#define KMPC_ERR_NUMERICAL (-3)    /* the filter's state is no longer finite (reset needed) */

typedef struct {
    int code;        /* as returned */
    int qp_status;   /* KQP_SOLVED, KQP_INFEASIBLE, KQP_ITER_LIMIT, KQP_NOT_FINITE */
    int iterations;  /* active-set changes of the last solve */
    int n_seen;      /* finite entries of the last y */
    long n_fallbacks;
} kmpc_status_t;

typedef struct {
    kmpc_real x[KMPC_NA];        /* filter state [z; d] */
    kmpc_real xn[KMPC_NA];
    kmpc_real dense[KMPC_NDENSE > 0 ? KMPC_NDENSE : 1];
    kmpc_real u_prev[KMPC_M];    /* the MPC's previous input: the command applied last (with valve play: the duty held) */
    kmpc_real cmd[KMPC_M], e_prev[KMPC_M]; /* valve play: the command sent and the duty the valves hold */
    int has_u_prev, started, has_x_prev, has_plan, plan_age;
    kmpc_real plan[KMPC_NV];
    kmpc_real lb[KMPC_NV], ub[KMPC_NV];
    kmpc_real xunc[KMPC_NV];
    kmpc_real theta[KMPC_N + KMPC_P + KMPC_M];
    kmpc_real Yt[KMPC_PREVIEW ? KMPC_HOR * KMPC_P : 1];
    kmpc_real e[KMPC_P], w[KMPC_P], Ls[KMPC_P * KMPC_P];
    int seen[KMPC_P];
    kmpc_real base[KMPC_NBASE];
    kqp_t qp[KMPC_NQP];
    kqp_real qp_mem[KMPC_NQP][KQP_MEM_REALS(KMPC_NV, KMPC_NR)];
    int qp_imem[KMPC_NQP][KQP_MEM_INTS(KMPC_NV, KMPC_NR)];
    kmpc_status_t status;
} kmpc_t;

/* Set up the workspace (no allocation). Returns KMPC_OK. */
int kmpc_init(kmpc_t *c);
/* Start from a measured history: y_history (n_rows >= 1 rows of KMPC_P, oldest first, the last row
 * the newest sample, NaN = lost; fewer than KMPC_HISTORY rows are extended backwards with the first
 * row: the plant at rest before it); u_history (n_u_rows rows of KMPC_M commands held before each
 * sample, oldest first; NULL / 0 rows: the lower bounds throughout, a start from rest); u_held
 * (KMPC_M): the command the plant holds now, until the first step (NULL: the last row of
 * u_history). A channel lost in every row takes the rest output (when exported with one), else
 * the model's steady-state output for the last command. A second reset also sets the QP solver up
 * afresh (no warm start, factor or pause carried over; the iteration budget is kept; O((N m)^3),
 * about a millisecond at N m = 90), so the same history and measurements give the same commands bit
 * for bit. Returns KMPC_OK or KMPC_ERR_ARGUMENT (non-finite commands, u_held outside the bounds). */
int kmpc_reset(kmpc_t *c, const kmpc_real *y_history, int n_rows, const kmpc_real *u_history, int n_u_rows,
               const kmpc_real *u_held);
/* One sample: the new measurement y (KMPC_P, NaN = lost) and the reference y_ref (KMPC_P);
 * writes the next command u_out (KMPC_M), always within its bounds and rate limits. */
int kmpc_step(kmpc_t *c, const kmpc_real *y, const kmpc_real *y_ref, kmpc_real *u_out);
/* The same with reference preview: Y_ref (KMPC_HOR rows of KMPC_P), row k the target k + 1 samples
 * after y (exported with preview=True; otherwise returns KMPC_ERR_ARGUMENT). */
int kmpc_step_preview(kmpc_t *c, const kmpc_real *y, const kmpc_real *Y_ref, kmpc_real *u_out);
/* Plant signals (KMPC_NPLANT) of the commands u (KMPC_M), e.g. inlets u then exhausts 1 - u. */
void kmpc_plant_inputs(const kmpc_real *u, kmpc_real *plant);
/* Iteration budget of the QP solver per step (0: every solve fails, for testing the fallback). */
void kmpc_set_max_iter(kmpc_t *c, int max_iter);
/* What the last step did. */
const kmpc_status_t *kmpc_get_status(const kmpc_t *c);
/* The lifted state estimate z (KMPC_N) and the disturbance (KMPC_ND). */
const kmpc_real *kmpc_state(const kmpc_t *c);
/* Bytes of the constant data and of one kmpc_t. */
size_t kmpc_data_bytes(void);
size_t kmpc_workspace_bytes(void);

#endif
