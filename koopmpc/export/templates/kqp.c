/* kqp: dual active-set QP solver (Goldfarb-Idnani), see kqp.h. */
#include "kqp.h"

#include <math.h>
#include <string.h>

#ifdef KOOPMPC_FLOAT
#define KQP_EPS 1e-6f
#define KQP_SQRT sqrtf
#define KQP_FABS fabsf
#else
#define KQP_EPS 1e-13
#define KQP_SQRT sqrt
#define KQP_FABS fabs
#endif
#define KQP_INF ((kqp_real)1e30)

size_t kqp_mem_reals(int nv, int nr) { return KQP_MEM_REALS(nv, nr); }
size_t kqp_mem_ints(int nv, int nr) { return KQP_MEM_INTS(nv, nr); }

void kqp_setup(kqp_t *s, int nv, int nr, const kqp_real *J0, const int *row_ptr, const int *row_idx,
               const kqp_real *row_val, kqp_real *mem, int *imem)
{
    size_t nn = (size_t)nv * nv;
    s->nv = nv;
    s->nr = nr;
    s->J0 = J0;
    s->row_ptr = row_ptr;
    s->row_idx = row_idx;
    s->row_val = row_val;
    s->max_iter = 1000;
#ifdef KOOPMPC_FLOAT
    s->tol = 1e-5f;
#else
    s->tol = 1e-11;
#endif
    s->J = mem;
    s->R = mem + nn;
    s->x = mem + 2 * nn;
    s->d = s->x + nv;
    s->z = s->d + nv;
    s->r = s->z + nv;
    s->u = s->r + nv;
    s->tmp = s->u + nv;
    s->slack = s->tmp + nv;
    s->dummy = s->slack + (nv + nr);
    s->act = imem;
    s->pos = imem + nv;
    s->list = imem + nv + (nv + nr);
    s->stage_vars = s->stage_rows = 0;
    s->shift_after = 8;
    s->status = 0;
    s->iterations = 0;
    kqp_cold(s);
}

void kqp_cold(kqp_t *s)
{
    int i, nc = s->nv + s->nr;
    memcpy(s->J, s->J0, sizeof(kqp_real) * (size_t)s->nv * s->nv);
    s->nact = 0;
    for (i = 0; i < nc; ++i) s->pos[i] = -1;
}

/* n' v for constraint c (side 0: +a, side 1: -a) */
static kqp_real dot_n(const kqp_t *s, int c, int side, const kqp_real *v)
{
    kqp_real t;
    if (c < s->nv) {
        t = v[c];
    } else {
        int r = c - s->nv, k;
        t = 0;
        for (k = s->row_ptr[r]; k < s->row_ptr[r + 1]; ++k) t += s->row_val[k] * v[s->row_idx[k]];
    }
    return side ? -t : t;
}

/* b of constraint c, side */
static kqp_real bound_of(const kqp_t *s, int c, int side, const kqp_real *lb, const kqp_real *ub,
                         const kqp_real *rl, const kqp_real *ru)
{
    if (c < s->nv) return side ? -ub[c] : lb[c];
    return side ? -ru[c - s->nv] : rl[c - s->nv];
}

/* y += a x (restrict: vectorised without overlap checks) */
static void axpy(kqp_real *restrict y, const kqp_real *restrict x, kqp_real a, int n)
{
    int i;
    for (i = 0; i < n; ++i) y[i] += a * x[i];
}

/* y += sum_j a[j] X[:, j] over ncols columns of the column-major X (leading dimension n), four
 * columns per pass over y */
static void gemv_acc(kqp_real *restrict y, const kqp_real *restrict X, const kqp_real *a, int n, int ncols)
{
    int i, j = 0;
    for (; j + 4 <= ncols; j += 4) {
        const kqp_real *x0 = X + (size_t)j * n, *x1 = x0 + n, *x2 = x1 + n, *x3 = x2 + n;
        kqp_real a0 = a[j], a1 = a[j + 1], a2 = a[j + 2], a3 = a[j + 3];
        for (i = 0; i < n; ++i) y[i] += (a0 * x0[i] + a1 * x1[i]) + (a2 * x2[i] + a3 * x3[i]);
    }
    for (; j < ncols; ++j) axpy(y, X + (size_t)j * n, a[j], n);
}

/* d = J' n for constraint c, side */
static void compute_d(kqp_t *s, int c, int side)
{
    int nv = s->nv, j;
    const kqp_real *J = s->J;
    kqp_real *d = s->d;
    if (c < nv) {
        for (j = 0; j < nv; ++j) d[j] = J[c + (size_t)j * nv];
    } else {
        int r = c - nv, k;
        for (j = 0; j < nv; ++j) d[j] = 0;
        for (k = s->row_ptr[r]; k < s->row_ptr[r + 1]; ++k) {
            kqp_real a = s->row_val[k];
            int i = s->row_idx[k];
            for (j = 0; j < nv; ++j) d[j] += a * J[i + (size_t)j * nv];
        }
    }
    if (side)
        for (j = 0; j < nv; ++j) d[j] = -d[j];
}

/* after rotate_d: z = J2 d2 = d[k] J[:, k] (the only nonzero entry of d2), r = R^-1 d1 */
static void directions(kqp_t *s)
{
    int nv = s->nv, k = s->nact, i, j;
    kqp_real *z = s->z, *r = s->r, *d = s->d;
    const kqp_real *R = s->R;
    if (k < nv) {
        const kqp_real *col = s->J + (size_t)k * nv;
        kqp_real dk = d[k];
        for (i = 0; i < nv; ++i) z[i] = dk * col[i];
    } else {
        for (i = 0; i < nv; ++i) z[i] = 0;
    }
    for (i = k - 1; i >= 0; --i) {
        kqp_real t = d[i];
        for (j = i + 1; j < k; ++j) t -= R[i + (size_t)j * nv] * r[j];
        r[i] = t / R[i + (size_t)i * nv];
    }
}

/* Givens rotation [c s; -s c] taking (a, b) to (h, 0), with scaling against under/overflow; 0: b negligible */
static int givens(kqp_real a, kqp_real b, kqp_real *h, kqp_real *cs, kqp_real *sn)
{
    kqp_real fa = KQP_FABS(a), fb = KQP_FABS(b), m = fa > fb ? fa : fb, ra, rb;
    if (fb == 0 || fb <= KQP_EPS * 1e-3 * fa) return 0;
    ra = a / m;
    rb = b / m;
    *h = m * KQP_SQRT(ra * ra + rb * rb);
    *cs = a / *h;
    *sn = b / *h;
    return 1;
}

static void rotate_cols(kqp_real *restrict a, kqp_real *restrict b, int n, kqp_real c, kqp_real sn)
{
    int i;
    for (i = 0; i < n; ++i) {
        kqp_real x = a[i], y = b[i];
        a[i] = c * x + sn * y;
        b[i] = -sn * x + c * y;
    }
}

/* transform the columns nact.. of J (one Householder reflection) so that d = J' n has a single
 * nonzero entry d[nact] past the active part (J2's span, the null space of the active normals, is
 * unchanged: harmless even when the constraint is not added) */
static void rotate_d(kqp_t *s)
{
    int nv = s->nv, k = s->nact, m = nv - k, i, j;
    kqp_real *d = s->d, *J = s->J, *v = s->tmp, *w = s->slack, alpha = 0, vtv, sign, scale = 0;
    if (m <= 1) return;
    for (j = k; j < nv; ++j)
        if (KQP_FABS(d[j]) > scale) scale = KQP_FABS(d[j]);
    if (scale == 0) return;
    for (j = k; j < nv; ++j) alpha += (d[j] / scale) * (d[j] / scale);
    alpha = scale * KQP_SQRT(alpha);
    sign = d[k] >= 0 ? 1 : -1;
    for (j = 0; j < m; ++j) v[j] = d[k + j];
    v[0] += sign * alpha;
    vtv = 2 * alpha * (alpha + KQP_FABS(d[k]));
    for (i = 0; i < nv; ++i) w[i] = 0;
    gemv_acc(w, J + (size_t)k * nv, v, nv, m);
    for (j = 0; j < m; ++j) axpy(J + (size_t)(k + j) * nv, w, -2 * v[j] / vtv, nv);
    d[k] = -sign * alpha;
    for (j = k + 1; j < nv; ++j) d[j] = 0;
}

/* append constraint (c, side) whose d has been rotated (rotate_d); 0 if it depends on the active ones */
static int append_constraint(kqp_t *s, int c, int side, kqp_real mult)
{
    int nv = s->nv, k = s->nact, j;
    kqp_real *d = s->d, *R = s->R;
    if (k >= nv || KQP_FABS(d[k]) <= KQP_EPS) return 0;
    for (j = 0; j <= k; ++j) R[j + (size_t)k * nv] = d[j];
    s->act[k] = 2 * c + side;
    s->u[k] = mult;
    s->pos[c] = k;
    s->nact = k + 1;
    return 1;
}

/* append constraint (c, side) with d = J' n already computed */
static int add_constraint(kqp_t *s, int c, int side, kqp_real mult)
{
    rotate_d(s);
    return append_constraint(s, c, side, mult);
}

/* remove the active constraint at position l */
static void drop_constraint(kqp_t *s, int l)
{
    int nv = s->nv, k = s->nact, i, j, jj;
    kqp_real *R = s->R, *J = s->J;
    s->pos[s->act[l] >> 1] = -1;
    for (j = l; j < k - 1; ++j) {
        for (i = 0; i <= j + 1; ++i) R[i + (size_t)j * nv] = R[i + (size_t)(j + 1) * nv];
        s->act[j] = s->act[j + 1];
        s->u[j] = s->u[j + 1];
        s->pos[s->act[j] >> 1] = j;
    }
    for (j = l; j < k - 1; ++j) {
        kqp_real h, cs, sn;
        if (!givens(R[j + (size_t)j * nv], R[j + 1 + (size_t)j * nv], &h, &cs, &sn)) {
            R[j + 1 + (size_t)j * nv] = 0;
            continue;
        }
        R[j + (size_t)j * nv] = h;
        R[j + 1 + (size_t)j * nv] = 0;
        for (jj = j + 1; jj < k - 1; ++jj) {
            kqp_real x = R[j + (size_t)jj * nv], y = R[j + 1 + (size_t)jj * nv];
            R[j + (size_t)jj * nv] = cs * x + sn * y;
            R[j + 1 + (size_t)jj * nv] = -sn * x + cs * y;
        }
        rotate_cols(J + (size_t)j * nv, J + (size_t)(j + 1) * nv, nv, cs, sn);
    }
    s->nact = k - 1;
}

/* x and multipliers of the equality problem on the current active set */
static void active_set_solution(kqp_t *s, const kqp_real *x_unc, const kqp_real *lb, const kqp_real *ub,
                                const kqp_real *rl, const kqp_real *ru)
{
    int nv = s->nv, k = s->nact, i, j;
    kqp_real *w = s->tmp, *x = s->x;
    const kqp_real *R = s->R, *J = s->J;
    /* w = R^-T v, v_i = b_i - n_i' x_unc */
    for (i = 0; i < k; ++i) {
        int c = s->act[i] >> 1, side = s->act[i] & 1;
        kqp_real t = bound_of(s, c, side, lb, ub, rl, ru) - dot_n(s, c, side, x_unc);
        for (j = 0; j < i; ++j) t -= R[j + (size_t)i * nv] * w[j];
        w[i] = t / R[i + (size_t)i * nv];
    }
    memcpy(x, x_unc, sizeof(kqp_real) * nv);
    gemv_acc(x, J, w, nv, k);
    /* u = R^-1 w */
    for (i = k - 1; i >= 0; --i) {
        kqp_real t = w[i];
        for (j = i + 1; j < k; ++j) t -= R[i + (size_t)j * nv] * s->u[j];
        s->u[i] = t / R[i + (size_t)i * nv];
    }
}

/* move the active set one stage earlier (the last stage kept too): only the constraints that
 * differ are removed and added, so a set that moves along the horizon costs a few updates */
static void shift_active_set(kqp_t *s)
{
    int nv = s->nv, nc = s->nv + s->nr, m = s->stage_vars, rr = s->stage_rows, N = nv / m, n = 0, i;
    kqp_real *want = s->slack; /* per constraint: 0, or 1 + side in the shifted set */
    for (i = 0; i < nc; ++i) want[i] = 0;
    for (i = 0; i < s->nact; ++i) {
        int c = s->act[i] >> 1, side = s->act[i] & 1, k;
        if (c < nv) {
            k = c / m;
            if (k > 0 && want[c - m] == 0) want[c - m] = 1 + side, s->list[n++] = 2 * (c - m) + side;
            if (k == N - 1 && want[c] == 0) want[c] = 1 + side, s->list[n++] = 2 * c + side;
        } else if (rr > 0) {
            k = (c - nv) / rr; /* rows of stage k + 1 */
            if (k > 0 && want[c - rr] == 0) want[c - rr] = 1 + side, s->list[n++] = 2 * (c - rr) + side;
            if (k == N - 2 && want[c] == 0) want[c] = 1 + side, s->list[n++] = 2 * c + side;
        }
    }
    for (i = s->nact - 1; i >= 0; --i) {
        int c = s->act[i] >> 1, side = s->act[i] & 1;
        if (want[c] != 1 + side) drop_constraint(s, i);
    }
    for (i = 0; i < n && s->nact < nv; ++i) {
        int c = s->list[i] >> 1, side = s->list[i] & 1;
        if (s->pos[c] >= 0) continue;
        compute_d(s, c, side);
        add_constraint(s, c, side, 0); /* a dependent one is not added */
    }
}

int kqp_solve_unc(kqp_t *s, const kqp_real *x_unc, const kqp_real *lb, const kqp_real *ub, const kqp_real *rl,
                  const kqp_real *ru)
{
    int nv = s->nv, nc = s->nv + s->nr, iter = 0, i;
    kqp_real *x = s->x;
    s->iterations_prev = s->iterations;
    s->iterations = 0;
    if (s->max_iter <= 0) {
        s->status = KQP_ITER_LIMIT;
        return s->status;
    }
    for (i = 0; i < nv; ++i) {
        if (!(x_unc[i] == x_unc[i]) || KQP_FABS(x_unc[i]) >= KQP_INF) {
            s->status = KQP_NOT_FINITE;
            return s->status;
        }
    }
    /* warm start: the previous active set (or, after a long solve, that set one stage earlier),
     * its multipliers made non-negative by removals */
    if (s->stage_vars > 0 && s->iterations_prev > s->shift_after && s->nact > 0) shift_active_set(s);
    active_set_solution(s, x_unc, lb, ub, rl, ru);
    for (;;) {
        int l = -1;
        kqp_real worst = 0;
        for (i = 0; i < s->nact; ++i)
            if (s->u[i] < worst) {
                worst = s->u[i];
                l = i;
            }
        if (l < 0) break;
        if (++iter > s->max_iter) goto limit;
        drop_constraint(s, l);
        active_set_solution(s, x_unc, lb, ub, rl, ru);
    }
    for (;;) {
        /* the most violated inactive constraint */
        int c, p = -1, ps = 0;
        kqp_real smin = -s->tol, sp;
        for (c = 0; c < nc; ++c) {
            kqp_real lo, hi, ax;
            if (s->pos[c] >= 0) continue;
            if (c < nv) {
                lo = lb[c];
                hi = ub[c];
                ax = x[c];
            } else {
                lo = rl[c - nv];
                hi = ru[c - nv];
                ax = dot_n(s, c, 0, x);
            }
            if (lo > -KQP_INF && ax - lo < smin) {
                smin = ax - lo;
                p = c;
                ps = 0;
            }
            if (hi < KQP_INF && hi - ax < smin) {
                smin = hi - ax;
                p = c;
                ps = 1;
            }
        }
        if (p < 0) break;
        if (++iter > s->max_iter) goto limit;
        {
            kqp_real up = 0;
            for (;;) {
                int k = s->nact, l = -1;
                kqp_real t1 = KQP_INF, t2 = KQP_INF, t, zn = 0, dn = 0;
                compute_d(s, p, ps);
                rotate_d(s);
                directions(s);
                for (i = 0; i < k; ++i)
                    if (s->r[i] > KQP_EPS) {
                        kqp_real ratio = s->u[i] / s->r[i];
                        if (ratio < t1) {
                            t1 = ratio;
                            l = i;
                        }
                    }
                for (i = 0; i < nv; ++i) dn += s->d[i] * s->d[i];
                if (k < nv) zn = s->d[k] * s->d[k];
                sp = dot_n(s, p, ps, x) - bound_of(s, p, ps, lb, ub, rl, ru);
                if (zn > KQP_EPS * dn) t2 = -sp / zn;
                t = t1 < t2 ? t1 : t2;
                if (t >= KQP_INF) {
                    s->status = KQP_INFEASIBLE;
                    kqp_cold(s);
                    return s->status;
                }
                if (t2 >= KQP_INF) { /* dual step only */
                    for (i = 0; i < k; ++i) s->u[i] -= t * s->r[i];
                    up += t;
                    if (++iter > s->max_iter) goto limit;
                    drop_constraint(s, l);
                    continue;
                }
                axpy(x, s->z, t, nv);
                for (i = 0; i < k; ++i) s->u[i] -= t * s->r[i];
                up += t;
                if (t == t2) {
                    if (!append_constraint(s, p, ps, up)) {
                        s->status = KQP_INFEASIBLE;
                        kqp_cold(s);
                        return s->status;
                    }
                    break;
                }
                if (++iter > s->max_iter) goto limit;
                drop_constraint(s, l);
            }
        }
    }
    for (i = 0; i < nv; ++i)
        if (!(x[i] == x[i])) {
            s->status = KQP_NOT_FINITE;
            kqp_cold(s);
            return s->status;
        }
    s->iterations = iter;
    s->status = KQP_SOLVED;
    return s->status;
limit:
    s->iterations = iter - 1;
    s->status = KQP_ITER_LIMIT;
    kqp_cold(s);
    return s->status;
}

int kqp_solve(kqp_t *s, const kqp_real *q, const kqp_real *lb, const kqp_real *ub, const kqp_real *rl,
              const kqp_real *ru)
{
    int nv = s->nv, i, j;
    kqp_real *w = s->slack, *xu = s->slack + nv; /* slack has nv + nr >= nv entries: use d for x_unc */
    (void)xu;
    /* w = J0' q ; x_unc = -J0 w (stored in z, then copied to the caller-visible d buffer) */
    for (j = 0; j < nv; ++j) {
        const kqp_real *col = s->J0 + (size_t)j * nv;
        kqp_real t = 0;
        for (i = 0; i <= j; ++i) t += col[i] * q[i];
        w[j] = t;
    }
    for (i = 0; i < nv; ++i) s->dummy[i] = 0;
    for (j = 0; j < nv; ++j) {
        const kqp_real *col = s->J0 + (size_t)j * nv;
        kqp_real wj = w[j];
        for (i = 0; i <= j; ++i) s->dummy[i] -= col[i] * wj;
    }
    return kqp_solve_unc(s, s->dummy, lb, ub, rl, ru);
}

void kqp_duals(const kqp_t *s, kqp_real *dual)
{
    int i, nc = s->nv + s->nr;
    for (i = 0; i < nc; ++i) dual[i] = 0;
    if (s->status != KQP_SOLVED) return;
    for (i = 0; i < s->nact; ++i) {
        int c = s->act[i] >> 1, side = s->act[i] & 1;
        dual[c] = side ? s->u[i] : -s->u[i];
    }
}
