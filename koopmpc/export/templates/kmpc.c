/* kmpc: the exported controller's step (see kmpc.h); the matrices are in kmpc_data.c. */
#include "kmpc.h"

#include <math.h>
#include <string.h>

#ifdef KOOPMPC_FLOAT
#define KMPC_SQRT sqrtf
#else
#define KMPC_SQRT sqrt
#endif
#define KMPC_BIG ((kmpc_real)1e30)

/* (a NaN fails both comparisons; no branch, so that loops over it vectorise) */
static int kmpc_finite(kmpc_real v) { return (v < KMPC_BIG) & (v > -KMPC_BIG); }

/* a' b with independent partial sums: the compiler vectorises them (no reassociation of one long
 * chain is needed) and enough of them are in flight to hide the multiply-add latency */
static kmpc_real dot(const kmpc_real *a, const kmpc_real *b, int n)
{
    kmpc_real acc[32], t = 0;
    int j = 0, k;
    if (n >= 64) {
        for (k = 0; k < 32; ++k) acc[k] = 0;
        for (; j + 32 <= n; j += 32)
            for (k = 0; k < 32; ++k) acc[k] += a[j + k] * b[j + k];
        for (k = 0; k < 8; ++k) acc[k] = (acc[k] + acc[k + 8]) + (acc[k + 16] + acc[k + 24]);
    } else {
        for (k = 0; k < 8; ++k) acc[k] = 0;
    }
    for (; j + 8 <= n; j += 8)
        for (k = 0; k < 8; ++k) acc[k] += a[j + k] * b[j + k];
    t = ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7]));
    for (; j < n; ++j) t += a[j] * b[j];
    return t;
}

size_t kmpc_workspace_bytes(void) { return sizeof(kmpc_t); }

/* the QP solver of each problem set up from its data: no warm start, factor or pause carried over
 * (kmpc_init, and kmpc_reset, which keeps the iteration budget) */
static void qp_setup_all(kmpc_t *c)
{
    int q;
    for (q = 0; q < KMPC_NQP; ++q) {
        int max_iter = c->qp[q].max_iter;
        kqp_setup(&c->qp[q], KMPC_NV, KMPC_NR, kmpc_qp_J0[q], kmpc_rate_ptr, kmpc_rate_idx, kmpc_rate_val,
                  c->qp_mem[q], c->qp_imem[q]);
        if (c->started) c->qp[q].max_iter = max_iter;
        c->qp[q].stage_vars = KMPC_M;
        c->qp[q].stage_rows = KMPC_HOR > 1 ? KMPC_NR / (KMPC_HOR - 1) : 0;
        c->qp[q].shift_after = KMPC_SHIFT_AFTER;
        c->qp[q].use_box = c->qp[q].use_box && KMPC_QP_BOX; /* (bounds only: kbox first) */
        c->qp[q].box_pause = KMPC_QP_BOX_PAUSE;
    }
}

int kmpc_init(kmpc_t *c)
{
    memset(c, 0, sizeof(*c));
    qp_setup_all(c);
    return KMPC_OK;
}

void kmpc_set_max_iter(kmpc_t *c, int max_iter)
{
    int q;
    for (q = 0; q < KMPC_NQP; ++q) c->qp[q].max_iter = max_iter;
}

const kmpc_real *kmpc_state(const kmpc_t *c) { return c->x; }

const kmpc_status_t *kmpc_get_status(const kmpc_t *c) { return &c->status; }

void kmpc_plant_inputs(const kmpc_real *u, kmpc_real *plant)
{
    int i, j;
    for (i = 0; i < KMPC_NPLANT; ++i) {
        kmpc_real t = kmpc_plant_offset[i];
        for (j = 0; j < KMPC_M; ++j) t += kmpc_plant_matrix[i * KMPC_M + j] * u[j];
        plant[i] = t;
    }
}

/* model input of the command u */
static void model_input(const kmpc_real *u, kmpc_real *um)
{
    int i, j;
    for (i = 0; i < KMPC_MB; ++i) {
        kmpc_real t = kmpc_model_offset[i];
        for (j = 0; j < KMPC_M; ++j) t += kmpc_model_matrix[i * KMPC_M + j] * u[j];
        um[i] = t;
    }
}

/* ------------------------------------------------------------------ filter */
/* y (rows) += A x with A column-major (rows, cols): vectorised multiply-adds down the columns
 * (restrict, and no test for a zero x[j]: together they halved the time of these loops), four
 * columns per pass so that y is loaded and stored once per four columns */
static void gemv_cols(const kmpc_real *restrict A, int rows, int cols, const kmpc_real *restrict x,
                      kmpc_real *restrict y)
{
    int i, j = 0;
    for (; j + 4 <= cols; j += 4) {
        const kmpc_real *c0 = A + (size_t)j * rows, *c1 = c0 + rows, *c2 = c1 + rows, *c3 = c2 + rows;
        kmpc_real x0 = x[j], x1 = x[j + 1], x2 = x[j + 2], x3 = x[j + 3];
        for (i = 0; i < rows; ++i) y[i] = y[i] + c0[i] * x0 + c1[i] * x1 + c2[i] * x2 + c3[i] * x3;
    }
    for (; j < cols; ++j) {
        const kmpc_real *col = A + (size_t)j * rows;
        kmpc_real xj = x[j];
        for (i = 0; i < rows; ++i) y[i] += col[i] * xj;
    }
}

static void filter_predict(kmpc_t *c, const kmpc_real *um)
{
    int i;
    for (i = 0; i < KMPC_NDENSE; ++i) c->dense[i] = 0;
#if KMPC_F_CONTIGUOUS /* the columns that are not zero: one range of x */
    gemv_cols(kmpc_F_dense, KMPC_NDENSE, KMPC_NFCOLS, c->x + kmpc_F_cols[0], c->dense);
#else
    for (i = 0; i < KMPC_NFCOLS; ++i) c->xn[i] = c->x[kmpc_F_cols[i]];
    gemv_cols(kmpc_F_dense, KMPC_NDENSE, KMPC_NFCOLS, c->xn, c->dense);
#endif
    gemv_cols(kmpc_G_dense, KMPC_NDENSE, KMPC_MB, um, c->dense);
    for (i = 0; i < KMPC_NCOPYRUNS; ++i) /* the delay shift and the constant disturbance: runs of copies */
        memcpy(c->xn + kmpc_copy_dst[i], c->x + kmpc_copy_src[i], sizeof(kmpc_real) * (size_t)kmpc_copy_len[i]);
    for (i = 0; i < KMPC_NDENSE; ++i) c->xn[kmpc_F_rows[i]] = c->dense[i];
    memcpy(c->x, c->xn, sizeof(c->x));
}

/* Correct with the finite entries s of y: x += K_s e_s with K_s = (P H')[:, s] ((H P H' + R)[s, s])^-1,
 * the exact gain of the pattern (as the Python filter). With T = (H P H' + R)^-1 and K = P H' T the full
 * gain, K_s e_s = K e' where e' is the innovation with the lost entries l set to -v, v = T_ll^-1 (T e0)_l
 * (e0: zeros at l): the Schur complement of T_ll in T is (S_ss)^-1. So a sample with k lost markers
 * costs the full update plus a k x k Cholesky factorisation. Returns 0, or -1 if T_ll is not definite. */
static int filter_correct(kmpc_t *c, const kmpc_real *y)
{
    int i, j, k, nl = 0;
    kmpc_real *e = c->e;
    /* e = y - H x: the dense columns of H, then its unit columns as additions (the disturbance, a
     * delay model's C = [I 0]) */
    for (i = 0; i < KMPC_P; ++i) c->w[i] = 0;
#if KMPC_H_CONTIGUOUS /* the dense columns: one range of x */
    gemv_cols(kmpc_H_dense, KMPC_P, KMPC_NHCOLS, c->x + kmpc_H_cols[0], c->w);
#else
    for (j = 0; j < KMPC_NHCOLS; ++j) c->xn[j] = c->x[kmpc_H_cols[j]]; /* xn: scratch here */
    gemv_cols(kmpc_H_dense, KMPC_P, KMPC_NHCOLS, c->xn, c->w);
#endif
    for (j = 0; j < KMPC_NHUNITRUNS; ++j) {
        kmpc_real *restrict wr = c->w + kmpc_H_run_row[j];
        const kmpc_real *restrict xr = c->x + kmpc_H_run_col[j];
        for (i = 0; i < kmpc_H_run_len[j]; ++i) wr[i] += xr[i];
    }
    for (i = 0; i < KMPC_P; ++i) { /* (branch-free: lost readings come at random, and a branch on them mispredicts) */
        int ok = kmpc_finite(y[i]);
        e[i] = ok ? y[i] - c->w[i] : 0;
        c->seen[KMPC_P - 1 - nl] = i; /* lost entries, from the end */
        nl += !ok;
    }
    c->status.n_seen = KMPC_P - nl;
    if (nl == KMPC_P) return 0;
    if (nl) {
        const int *lost = c->seen + KMPC_P - nl;
        kmpc_real *L = c->Ls, *g = c->w, rd[KMPC_P]; /* rd: 1 / L_jj (one division per pivot) */
        for (i = 0; i < nl; ++i) g[i] = dot(kmpc_Sinv + (size_t)lost[i] * KMPC_P, e, KMPC_P);
        for (i = 0; i < nl; ++i) { /* Cholesky of T_ll (rows of L), then v = T_ll^-1 g */
            const kmpc_real *si = kmpc_Sinv + (size_t)lost[i] * KMPC_P;
            kmpc_real *li = L + (size_t)i * KMPC_P, t;
            for (j = 0; j < i; ++j) {
                const kmpc_real *lj = L + (size_t)j * KMPC_P;
                t = si[lost[j]];
                for (k = 0; k < j; ++k) t -= li[k] * lj[k];
                li[j] = t * rd[j];
            }
            t = si[lost[i]];
            for (k = 0; k < i; ++k) t -= li[k] * li[k];
            if (!(t > 0)) return -1;
            li[i] = KMPC_SQRT(t);
            rd[i] = 1 / li[i];
        }
        for (i = 0; i < nl; ++i) {
            kmpc_real t = g[i];
            for (k = 0; k < i; ++k) t -= L[i * KMPC_P + k] * g[k];
            g[i] = t * rd[i];
        }
        for (i = nl - 1; i >= 0; --i) {
            kmpc_real t = g[i];
            for (k = i + 1; k < nl; ++k) t -= L[k * KMPC_P + i] * g[k];
            g[i] = t * rd[i];
        }
        for (i = 0; i < nl; ++i) e[lost[i]] = -g[i];
    }
    gemv_cols(kmpc_K, KMPC_NA, KMPC_P, e, c->x);
    return 0;
}

/* ------------------------------------------------------------------ reset */
/* value of channel j at row t of the history with lost readings filled (kmpc.h) */
static kmpc_real filled(const kmpc_real *yh, int rows, int t, int j, const kmpc_real *fallback)
{
    int r;
    for (r = t; r >= 0; --r)
        if (kmpc_finite(yh[(size_t)r * KMPC_P + j])) return yh[(size_t)r * KMPC_P + j];
    for (r = t + 1; r < rows; ++r)
        if (kmpc_finite(yh[(size_t)r * KMPC_P + j])) return yh[(size_t)r * KMPC_P + j];
    return fallback[j];
}

static void held_lower(kmpc_real *u)
{
    int j;
    for (j = 0; j < KMPC_M; ++j) u[j] = kmpc_lower[j];
}

int kmpc_reset(kmpc_t *c, const kmpc_real *y_history, int n_rows, const kmpc_real *u_history, int n_u_rows,
               const kmpc_real *u_held)
{
    int i, j, k;
    kmpc_real um[KMPC_MB], fallback[KMPC_P], lower[KMPC_M];
    const kmpc_real *u_last;
    if (n_rows < 1 || !y_history || n_u_rows < 0 || (n_u_rows > 0 && !u_history)) return KMPC_ERR_ARGUMENT;
    for (i = 0; i < n_u_rows * KMPC_M; ++i)
        if (!kmpc_finite(u_history[i])) return KMPC_ERR_ARGUMENT;
    held_lower(lower);
    if (n_u_rows == 0) { /* a start from rest: the lower bound held throughout */
        u_history = lower;
        n_u_rows = 1;
    }
    u_last = u_history + (size_t)(n_u_rows - 1) * KMPC_M;
    if (!u_held) u_held = u_last;
    for (j = 0; j < KMPC_M; ++j)
        if (!kmpc_finite(u_held[j]) || u_held[j] < kmpc_lower[j] || u_held[j] > kmpc_upper[j]) return KMPC_ERR_ARGUMENT;
    /* channels never seen: the rest output where known, else the model's steady state for the last input */
    model_input(u_last, um);
    for (j = 0; j < KMPC_P; ++j) {
        kmpc_real t = 0;
        for (k = 0; k < KMPC_MB; ++k) t += kmpc_steady_gain[j * KMPC_MB + k] * um[k];
        fallback[j] = kmpc_rest_known[j] ? kmpc_rest_output[j] : t;
    }
    /* the lift [y_t; y_t-1; ...; y_t-d; u_t-1; ...; u_t-du] of the history with lost readings filled
     * (rows before the history: copies of its first row), then the projection of a reduced model */
    for (k = 0; k <= KMPC_NDELAYS; ++k) {
        int t = n_rows - 1 - k;
        for (j = 0; j < KMPC_P; ++j) c->base[k * KMPC_P + j] = filled(y_history, n_rows, t < 0 ? 0 : t, j, fallback);
    }
    for (k = 1; k <= KMPC_INPUT_DELAYS; ++k) {
        int t = n_u_rows - k;
        model_input(u_history + (size_t)(t < 0 ? 0 : t) * KMPC_M, um);
        for (j = 0; j < KMPC_MB; ++j) c->base[(KMPC_NDELAYS + 1) * KMPC_P + (k - 1) * KMPC_MB + j] = um[j];
    }
#if KMPC_PROJECTED
    for (i = 0; i < KMPC_N; ++i) {
        kmpc_real t = 0;
        for (j = 0; j < KMPC_NBASE; ++j) t += kmpc_projection[(size_t)i * KMPC_NBASE + j] * c->base[j];
        c->x[i] = t;
    }
#else
    for (i = 0; i < KMPC_N; ++i) c->x[i] = c->base[i];
#endif
    for (i = KMPC_N; i < KMPC_NA; ++i) c->x[i] = 0;
#if KMPC_DIST == 1
    /* the output disturbance starts at the reconstruction error y_t - C z0 of the current sample */
    for (j = 0; j < KMPC_P; ++j) c->x[KMPC_N + j] = c->base[j];
    for (k = 0; k < KMPC_NHCOLS; ++k)
        if (kmpc_H_cols[k] < KMPC_N)
            for (j = 0; j < KMPC_P; ++j) c->x[KMPC_N + j] -= kmpc_H_dense[(size_t)k * KMPC_P + j] * c->x[kmpc_H_cols[k]];
    for (k = 0; k < KMPC_NHUNITRUNS; ++k)
        for (j = 0; j < kmpc_H_run_len[k]; ++j)
            if (kmpc_H_run_col[k] + j < KMPC_N) c->x[KMPC_N + kmpc_H_run_row[k] + j] -= c->x[kmpc_H_run_col[k] + j];
#endif
    if (c->started) qp_setup_all(c); /* (after kmpc_init it is already fresh) */
    memcpy(c->u_prev, u_held, sizeof(c->u_prev));
    memcpy(c->cmd, u_held, sizeof(c->cmd));
    memcpy(c->e_prev, u_held, sizeof(c->e_prev));
    c->has_u_prev = 1;
    c->has_x_prev = 0;
    c->has_plan = 0;
    c->plan_age = 0;
    c->started = 1;
    c->status.code = KMPC_OK;
    c->status.n_fallbacks = 0;
    return KMPC_OK;
}

/* ------------------------------------------------------------------ MPC */
/* y_t: the tracked output (KMPC_P); Yt: with reference preview the tracked outputs along the horizon
 * (KMPC_HOR rows), else NULL */
static int mpc_solve(kmpc_t *c, const kmpc_real *z, const kmpc_real *y_t, const kmpc_real *Yt, kmpc_real *u_out)
{
    int q = c->has_u_prev ? 0 : KMPC_NQP - 1, i, j, st, fallback = KMPC_OK;
    const kmpc_real *W = kmpc_qp_W[q];
    kmpc_real *U = c->plan;
    kqp_t *s = &c->qp[q];
    int nth = KMPC_N + KMPC_P + KMPC_M;
    /* unconstrained minimiser -H^-1 q = W [z; y_t; u_prev] + w0 */
    memcpy(c->theta, z, sizeof(kmpc_real) * KMPC_N);
    memcpy(c->theta + KMPC_N, y_t, sizeof(kmpc_real) * KMPC_P);
    for (j = 0; j < KMPC_M; ++j) c->theta[KMPC_N + KMPC_P + j] = c->has_u_prev ? c->u_prev[j] : 0;
    memcpy(c->xunc, kmpc_qp_w0[q], sizeof(kmpc_real) * KMPC_NV);
#if KMPC_PREVIEW
    if (Yt) { /* -H^-1 q_Y Y_t replaces the constant target's column block */
        for (j = 0; j < KMPC_P; ++j) c->theta[KMPC_N + j] = 0;
        gemv_cols(kmpc_qp0_WY, KMPC_NV, KMPC_HOR * KMPC_P, Yt, c->xunc);
    }
#endif
    gemv_cols(W, KMPC_NV, nth, c->theta, c->xunc);
    for (i = 0; i < KMPC_HOR; ++i)
        for (j = 0; j < KMPC_M; ++j) {
            c->lb[i * KMPC_M + j] = kmpc_lower[j];
            c->ub[i * KMPC_M + j] = kmpc_upper[j];
        }
    if (c->has_u_prev)
        for (j = 0; j < KMPC_M; ++j)
            if (kmpc_du_max[j] < KMPC_BIG) {
                if (c->u_prev[j] - kmpc_du_max[j] > c->lb[j]) c->lb[j] = c->u_prev[j] - kmpc_du_max[j];
                if (c->u_prev[j] + kmpc_du_max[j] < c->ub[j]) c->ub[j] = c->u_prev[j] + kmpc_du_max[j];
            }
    if (!c->has_x_prev) kqp_cold(s);
    st = kqp_solve_unc(s, c->xunc, c->lb, c->ub, kmpc_rate_lo, kmpc_rate_hi);
    c->status.qp_status = st;
    c->status.iterations = s->iterations;
    if (st == KQP_SOLVED) {
        memcpy(U, s->x, sizeof(kmpc_real) * KMPC_NV);
        c->has_x_prev = 1;
    } else {
        c->has_x_prev = 0;
        if (c->has_plan && c->plan_age < KMPC_HOR - 1) {
            memmove(U, U + KMPC_M, sizeof(kmpc_real) * (KMPC_NV - KMPC_M));
            fallback = KMPC_FALLBACK_SHIFTED;
        } else {
            int k;
            for (k = 0; k < KMPC_HOR; ++k) { /* the steady-state input of each stage's target */
                const kmpc_real *yk = Yt ? Yt + (size_t)k * KMPC_P : y_t;
                for (j = 0; j < KMPC_M; ++j) {
                    kmpc_real t = kmpc_u_ref0[j];
                    for (i = 0; i < KMPC_P; ++i) t += kmpc_K_u[j * KMPC_P + i] * yk[i];
                    U[k * KMPC_M + j] = t;
                }
            }
            fallback = KMPC_FALLBACK_REFERENCE;
        }
        c->status.n_fallbacks++;
    }
    /* the first move within its bounds and rate limits exactly */
    for (j = 0; j < KMPC_M; ++j) {
        kmpc_real lo = kmpc_lower[j], hi = kmpc_upper[j];
        if (c->has_u_prev && kmpc_du_max[j] < KMPC_BIG) {
            if (c->u_prev[j] - kmpc_du_max[j] > lo) lo = c->u_prev[j] - kmpc_du_max[j];
            if (c->u_prev[j] + kmpc_du_max[j] < hi) hi = c->u_prev[j] + kmpc_du_max[j];
        }
        if (U[j] > hi) U[j] = hi;
        if (U[j] < lo) U[j] = lo;
        if (U[j] > kmpc_upper[j]) U[j] = kmpc_upper[j];
        if (U[j] < kmpc_lower[j]) U[j] = kmpc_lower[j];
    }
    c->has_plan = fallback != KMPC_FALLBACK_REFERENCE;
    c->plan_age = fallback == KMPC_FALLBACK_SHIFTED ? c->plan_age + 1 : 0;
    memcpy(c->u_prev, U, sizeof(c->u_prev));
    c->has_u_prev = 1;
    memcpy(u_out, U, sizeof(kmpc_real) * KMPC_M);
    return fallback;
}

static int step(kmpc_t *c, const kmpc_real *y, const kmpc_real *y_ref, const kmpc_real *Y_ref, kmpc_real *u_out)
{
    int j, code, rows = Y_ref ? KMPC_HOR * KMPC_P : KMPC_P;
    const kmpc_real *Yt = NULL;
    kmpc_real um[KMPC_MB], yt[KMPC_P];
    if (!c->started) return c->status.code = KMPC_ERR_NOT_RESET;
    if (Y_ref) y_ref = Y_ref;
    {
        int ok = 1;
        for (j = 0; j < rows; ++j) ok &= kmpc_finite(y_ref[j]);
        if (!ok) {
            if (c->has_u_prev) memcpy(u_out, c->u_prev, sizeof(c->u_prev));
            return c->status.code = KMPC_ERR_ARGUMENT;
        }
    }
    /* 1. filter: predict with the command held since the last sample (with valve play: the duty the
     * valves hold, which is also the MPC's previous input), correct with y */
    {
        model_input(c->u_prev, um);
        filter_predict(c, um);
    }
    if (filter_correct(c, y) < 0) return c->status.code = KMPC_ERR_NUMERICAL;
    {
        int ok = 1; /* one branch-free pass (vectorised) over the state */
        for (j = 0; j < KMPC_NA; ++j) ok &= kmpc_finite(c->x[j]);
        if (!ok) {
            if (c->has_u_prev) memcpy(u_out, c->u_prev, sizeof(c->u_prev));
            return c->status.code = KMPC_ERR_NUMERICAL;
        }
    }
    /* 2.-3. MPC on the tracked output y_ref - d */
    for (j = 0; j < KMPC_P; ++j) yt[j] = y_ref[j];
#if KMPC_DIST == 1
    for (j = 0; j < KMPC_P; ++j) yt[j] -= c->x[KMPC_N + j];
#endif
#if KMPC_PREVIEW
    if (Y_ref) {
        int k;
        for (k = 0; k < KMPC_HOR; ++k)
            for (j = 0; j < KMPC_P; ++j)
                c->Yt[k * KMPC_P + j] = Y_ref[k * KMPC_P + j] - (KMPC_DIST == 1 ? c->x[KMPC_N + j] : 0);
        Yt = c->Yt;
        for (j = 0; j < KMPC_P; ++j) yt[j] = Yt[j];
    }
#endif
    code = mpc_solve(c, c->x, yt, Yt, u_out);
#if KMPC_PLAY
    /* play inverse: the valve follows the command only beyond +-play, so ask for v +- play in the
     * direction the effective duty e (= u_prev) must move, hold the command inside the band */
    for (j = 0; j < KMPC_M; ++j) {
        kmpc_real v = u_out[j], e = c->e_prev[j], u;
        if (v > e + (kmpc_real)KMPC_PLAY_DEADBAND)
            u = v + (kmpc_real)KMPC_PLAY_WIDTH;
        else if (v < e - (kmpc_real)KMPC_PLAY_DEADBAND)
            u = v - (kmpc_real)KMPC_PLAY_WIDTH;
        else
            u = c->cmd[j];
        if (u > kmpc_upper[j]) u = kmpc_upper[j];
        if (u < kmpc_lower[j]) u = kmpc_lower[j];
        if (e < u - (kmpc_real)KMPC_PLAY_WIDTH) e = u - (kmpc_real)KMPC_PLAY_WIDTH;
        if (e > u + (kmpc_real)KMPC_PLAY_WIDTH) e = u + (kmpc_real)KMPC_PLAY_WIDTH;
        c->cmd[j] = u;
        c->e_prev[j] = e;
        c->u_prev[j] = e;
        u_out[j] = u;
    }
#endif
    return c->status.code = code;
}

KQP_DISPATCH int kmpc_step(kmpc_t *c, const kmpc_real *y, const kmpc_real *y_ref, kmpc_real *u_out)
{
    return step(c, y, y_ref, NULL, u_out);
}

KQP_DISPATCH int kmpc_step_preview(kmpc_t *c, const kmpc_real *y, const kmpc_real *Y_ref, kmpc_real *u_out)
{
#if KMPC_PREVIEW
    return step(c, y, NULL, Y_ref, u_out);
#else
    (void)y;
    (void)Y_ref;
    (void)u_out;
    return c->status.code = KMPC_ERR_ARGUMENT;
#endif
}
