/* kbox: primal active-set solver for box-constrained QPs, see kbox.h. */
#include "kbox.h"

#include <math.h>
#include <string.h>

#ifdef KOOPMPC_FLOAT
#define KBOX_SQRT sqrtf
#define KBOX_DUAL_TOL 1e-5f
#define KBOX_PIVOT 1e-6f
#else
#define KBOX_SQRT sqrt
#define KBOX_DUAL_TOL 1e-13
#define KBOX_PIVOT 1e-13
#endif
#define KBOX_INF ((kqp_real)1e30)

void kbox_setup(kbox_t *s, int nv, const kqp_real *J0, kqp_real *mem, int *imem)
{
    size_t nn = (size_t)nv * nv;
    int i, j, k;
    s->nv = nv;
    s->max_iter = 1000;
    s->stage_vars = 0;
    s->block_steps = 3;
    s->dual_tol = KBOX_DUAL_TOL;
    s->H = mem;
    s->L = mem + nn;
    s->x = mem + 2 * nn;
    s->c = s->x + nv;
    s->w = s->c + nv;
    s->v = s->w + nv;
    s->xd = s->v + nv;
    s->xunc = s->xd + nv;
    s->dinv = s->xunc + nv;
    s->state = imem;
    s->freel = imem + nv;
    s->list = imem + 2 * nv;
    s->order = imem + 3 * nv;
    s->prev = imem + 4 * nv;
    s->shift_next = 1;
    for (i = 0; i < nv; ++i) s->order[i] = i;
    /* L = J0^-T: solve J0' L' = I column by column into the upper triangle of H (as scratch) ... */
    {
        kqp_real *U = s->H; /* U = J0^-1 (upper), column-major */
        for (i = 0; i < (int)nn; ++i) U[i] = 0;
        for (j = 0; j < nv; ++j) { /* column j of U: J0 U_j = e_j, back substitution */
            kqp_real *u = U + (size_t)j * nv;
            for (i = j; i >= 0; --i) {
                kqp_real t = i == j ? 1 : 0;
                for (k = i + 1; k <= j; ++k) t -= J0[i + (size_t)k * nv] * u[k];
                u[i] = t / J0[i + (size_t)i * nv];
            }
        }
        for (j = 0; j < nv; ++j) /* L = U' (lower) */
            for (i = 0; i < nv; ++i) s->L[i + (size_t)j * nv] = i >= j ? U[j + (size_t)i * nv] : 0;
    }
    /* ... then H = L L' */
    for (j = 0; j < nv; ++j)
        for (i = j; i < nv; ++i) {
            kqp_real t = 0;
            for (k = 0; k <= j; ++k) t += s->L[i + (size_t)k * nv] * s->L[j + (size_t)k * nv];
            s->H[i + (size_t)j * nv] = s->H[j + (size_t)i * nv] = t;
        }
    /* the factor of the full free set is L itself */
    for (i = 0; i < nv; ++i) {
        s->freel[i] = i;
        s->dinv[i] = 1 / s->L[i + (size_t)i * nv];
    }
    s->nf = nv;
    s->has_prev = 0;
    s->status = 0;
    s->iterations = 0;
    s->n_fixed = 0;
    s->d_same = nv;
    s->work = 0;
}

void kbox_cold(kbox_t *s) { s->has_prev = 0; }

/* Cholesky factor of H_FF for the free list, from scratch; 0 if a pivot is not positive */
static int factor(kbox_t *s)
{
    int nv = s->nv, f = s->nf, i, j, k;
    s->work += (long)f * f * f / 6 + f * f;
    kqp_real *L = s->L;
    const kqp_real *H = s->H;
    for (j = 0; j < f; ++j) {
        const kqp_real *hc = H + (size_t)s->freel[j] * nv;
        kqp_real *lc = L + (size_t)j * nv;
        for (i = j; i < f; ++i) lc[i] = hc[s->freel[i]];
    }
    for (j = 0; j < f; ++j) { /* left-looking: column j less the finished columns, four per pass */
        kqp_real *restrict lj = L + (size_t)j * nv, d;
        for (k = 0; k + 4 <= j; k += 4) {
            const kqp_real *restrict l0 = L + (size_t)k * nv, *restrict l1 = l0 + nv, *restrict l2 = l1 + nv,
                           *restrict l3 = l2 + nv;
            kqp_real a0 = l0[j], a1 = l1[j], a2 = l2[j], a3 = l3[j];
            for (i = j; i < f; ++i) lj[i] = lj[i] - a0 * l0[i] - a1 * l1[i] - a2 * l2[i] - a3 * l3[i];
        }
        for (; k < j; ++k) {
            const kqp_real *restrict lk = L + (size_t)k * nv;
            kqp_real a = lk[j];
            for (i = j; i < f; ++i) lj[i] -= a * lk[i];
        }
        d = lj[j];
        if (!(d > 0)) return 0;
        d = KBOX_SQRT(d);
        lj[j] = d;
        d = 1 / d;
        s->dinv[j] = d;
        for (i = j + 1; i < f; ++i) lj[i] *= d;
    }
    return 1;
}

/* w = L^-1 w (first nf entries): four columns at a time, the entries below them updated in one pass
 * (w loaded and stored once per four columns) */
static void lower_solve(const kbox_t *s, kqp_real *restrict w)
{
    int nv = s->nv, f = s->nf, i, k = 0;
    const kqp_real *di = s->dinv;
    for (; k + 4 <= f; k += 4) {
        const kqp_real *restrict l0 = s->L + (size_t)k * nv, *restrict l1 = l0 + nv, *restrict l2 = l1 + nv,
                       *restrict l3 = l2 + nv;
        kqp_real w0 = w[k] * di[k], w1, w2, w3;
        w1 = (w[k + 1] - l0[k + 1] * w0) * di[k + 1];
        w2 = (w[k + 2] - l0[k + 2] * w0 - l1[k + 2] * w1) * di[k + 2];
        w3 = (w[k + 3] - l0[k + 3] * w0 - l1[k + 3] * w1 - l2[k + 3] * w2) * di[k + 3];
        w[k] = w0;
        w[k + 1] = w1;
        w[k + 2] = w2;
        w[k + 3] = w3;
        for (i = k + 4; i < f; ++i) w[i] = w[i] - l0[i] * w0 - l1[i] * w1 - l2[i] * w2 - l3[i] * w3;
    }
    for (; k < f; ++k) {
        const kqp_real *restrict lk = s->L + (size_t)k * nv;
        kqp_real wk = w[k] * di[k];
        w[k] = wk;
        for (i = k + 1; i < f; ++i) w[i] -= lk[i] * wk;
    }
}

/* a' b with four partial sums: the compiler vectorises them (one long chain would need
 * reassociation, which the library is not built with) */
static kqp_real dot4(const kqp_real *restrict a, const kqp_real *restrict b, int n)
{
    kqp_real acc[4] = {0, 0, 0, 0};
    int i = 0, k;
    for (; i + 4 <= n; i += 4)
        for (k = 0; k < 4; ++k) acc[k] += a[i + k] * b[i + k];
    acc[0] = (acc[0] + acc[2]) + (acc[1] + acc[3]);
    for (; i < n; ++i) acc[0] += a[i] * b[i];
    return acc[0];
}

/* w = L'^-1 w (first nf entries): the back substitution takes dot products down L's columns, four
 * columns k - 4 .. k - 1 at a time against the finished w[k:] (whose length is then a multiple of
 * four: one vector of partial sums per column), then their 4 x 4 triangle */
static void upper_solve(const kbox_t *s, kqp_real *restrict w)
{
    int nv = s->nv, f = s->nf, i, j, k = f;
    const kqp_real *di = s->dinv;
    for (; k >= 4; k -= 4) {
        const kqp_real *restrict l0 = s->L + (size_t)(k - 4) * nv, *restrict l1 = l0 + nv, *restrict l2 = l1 + nv,
                       *restrict l3 = l2 + nv;
        kqp_real a0[4] = {0, 0, 0, 0}, a1[4] = {0, 0, 0, 0}, a2[4] = {0, 0, 0, 0}, a3[4] = {0, 0, 0, 0};
        kqp_real w0, w1, w2, w3;
        for (i = k; i < f; i += 4)
            for (j = 0; j < 4; ++j) {
                a0[j] += l0[i + j] * w[i + j];
                a1[j] += l1[i + j] * w[i + j];
                a2[j] += l2[i + j] * w[i + j];
                a3[j] += l3[i + j] * w[i + j];
            }
        w3 = (w[k - 1] - ((a3[0] + a3[2]) + (a3[1] + a3[3]))) * di[k - 1];
        w2 = (w[k - 2] - ((a2[0] + a2[2]) + (a2[1] + a2[3])) - l2[k - 1] * w3) * di[k - 2];
        w1 = (w[k - 3] - ((a1[0] + a1[2]) + (a1[1] + a1[3])) - l1[k - 2] * w2 - l1[k - 1] * w3) * di[k - 3];
        w0 = (w[k - 4] - ((a0[0] + a0[2]) + (a0[1] + a0[3])) - l0[k - 3] * w1 - l0[k - 2] * w2 - l0[k - 1] * w3) *
             di[k - 4];
        w[k - 4] = w0;
        w[k - 3] = w1;
        w[k - 2] = w2;
        w[k - 1] = w3;
    }
    for (k = k - 1; k >= 0; --k) { /* the first f mod 4 */
        const kqp_real *lk = s->L + (size_t)k * nv;
        w[k] = (w[k] - dot4(lk + k + 1, w + k + 1, f - k - 1)) * di[k];
    }
}

/* w = (L L')^-1 w */
static void chol_solve(kbox_t *s, kqp_real *restrict w)
{
    s->work += (long)s->nf * s->nf;
    lower_solve(s, w);
    upper_solve(s, w);
}

/* free variable j: its row appended to the factor; 0 if the new pivot is not positive */
static int chol_append(kbox_t *s, int j)
{
    int nv = s->nv, f = s->nf, k;
    kqp_real *L = s->L, *w = s->v, d;
    const kqp_real *hj = s->H + (size_t)j * nv;
    s->work += (long)f * f / 2 + f;
    for (k = 0; k < f; ++k) w[k] = hj[s->freel[k]];
    lower_solve(s, w);
    d = hj[j];
    for (k = 0; k < f; ++k) {
        d -= w[k] * w[k];
        L[f + (size_t)k * nv] = w[k];
    }
    if (!(d > KBOX_PIVOT * hj[j])) return 0;
    d = KBOX_SQRT(d);
    L[f + (size_t)f * nv] = d;
    s->dinv[f] = 1 / d;
    s->freel[f] = j;
    s->nf = f + 1;
    return 1;
}

/* fix the free variable at factor position p: its row and column deleted, and the trailing block
 * L33 replaced by the factor of L33 L33' + l32 l32' (rank-one update by rotations) */
static void chol_delete(kbox_t *s, int p)
{
    int nv = s->nv, f = s->nf, i, k;
    kqp_real *L = s->L, *v = s->v;
    s->work += 2L * (f - p) * (f - p) + (long)p * (f - p);
    for (i = p + 1; i < f; ++i) v[i - 1] = L[i + (size_t)p * nv];
    for (k = 0; k < p; ++k) { /* row p out of the columns before p */
        kqp_real *lk = L + (size_t)k * nv;
        memmove(lk + p, lk + p + 1, sizeof(kqp_real) * (f - p - 1));
    }
    for (k = p + 1; k < f; ++k) /* the columns after p: one column left, one row up */
        memmove(L + (size_t)(k - 1) * nv + (k - 1), L + (size_t)k * nv + k, sizeof(kqp_real) * (f - k));
    for (k = p; k < f - 1; ++k) {
        s->freel[k] = s->freel[k + 1];
        s->dinv[k] = s->dinv[k + 1];
    }
    f -= 1;
    for (k = p; k < f; ++k) { /* (one division per rotation: 1 / lkk is kept) */
        kqp_real *restrict lk = L + (size_t)k * nv, lkk = lk[k], r = KBOX_SQRT(lkk * lkk + v[k] * v[k]);
        kqp_real ir = 1 / r, cs = r * s->dinv[k], sn = v[k] * s->dinv[k], ic = lkk * ir;
        lk[k] = r;
        s->dinv[k] = ir;
        for (i = k + 1; i < f; ++i) {
            kqp_real li = (lk[i] + sn * v[i]) * ic;
            lk[i] = li;
            v[i] = cs * v[i] - sn * li;
        }
    }
    s->nf = f;
}

/* y += H[:, list] a (n columns): eight columns per pass over y (y loaded and stored once per eight;
 * each entry one chain of multiply-adds, fused where the target has FMA), then four, then one */
static void add_columns(kqp_real *restrict y, const kqp_real *H, int nv, const int *list, const kqp_real *a, int n)
{
    int i, k = 0;
    for (; k + 8 <= n; k += 8) {
        const kqp_real *restrict h0 = H + (size_t)list[k] * nv, *restrict h1 = H + (size_t)list[k + 1] * nv,
                       *restrict h2 = H + (size_t)list[k + 2] * nv, *restrict h3 = H + (size_t)list[k + 3] * nv,
                       *restrict h4 = H + (size_t)list[k + 4] * nv, *restrict h5 = H + (size_t)list[k + 5] * nv,
                       *restrict h6 = H + (size_t)list[k + 6] * nv, *restrict h7 = H + (size_t)list[k + 7] * nv;
        kqp_real a0 = a[k], a1 = a[k + 1], a2 = a[k + 2], a3 = a[k + 3];
        kqp_real a4 = a[k + 4], a5 = a[k + 5], a6 = a[k + 6], a7 = a[k + 7];
        for (i = 0; i < nv; ++i)
            y[i] = y[i] + a0 * h0[i] + a1 * h1[i] + a2 * h2[i] + a3 * h3[i] + a4 * h4[i] + a5 * h5[i] +
                   a6 * h6[i] + a7 * h7[i];
    }
    for (; k + 4 <= n; k += 4) {
        const kqp_real *restrict h0 = H + (size_t)list[k] * nv, *restrict h1 = H + (size_t)list[k + 1] * nv,
                       *restrict h2 = H + (size_t)list[k + 2] * nv, *restrict h3 = H + (size_t)list[k + 3] * nv;
        kqp_real a0 = a[k], a1 = a[k + 1], a2 = a[k + 2], a3 = a[k + 3];
        for (i = 0; i < nv; ++i) y[i] = y[i] + a0 * h0[i] + a1 * h1[i] + a2 * h2[i] + a3 * h3[i];
    }
    for (; k < n; ++k) {
        const kqp_real *restrict h = H + (size_t)list[k] * nv;
        kqp_real ak = a[k];
        for (i = 0; i < nv; ++i) y[i] += ak * h[i];
    }
}

/* y += sign * H[:, j] (x_j - x_unc_j) over the listed variables */
static void add_gradient(kbox_t *s, kqp_real *restrict y, const int *list, int n, kqp_real sign)
{
    int k;
    kqp_real *a = s->v; /* (scratch: no factor update is under way) */
    s->work += (long)n * s->nv;
    for (k = 0; k < n; ++k) a[k] = sign * (s->x[list[k]] - s->xunc[list[k]]);
    add_columns(y, s->H, s->nv, list, a, n);
}

/* the free set's factor for the states in s->state: the kept one with the variables that changed
 * deleted and appended, or refactored when that is cheaper; 0 on a non-positive pivot */
static int refresh_factor(kbox_t *s)
{
    int nv = s->nv, f = s->nf, *isfree = s->list, nchg = 0, i, k;
    const int *st = s->state;
    memset(isfree, 0, sizeof(int) * nv);
    for (k = 0; k < f; ++k) isfree[s->freel[k]] = 1;
    for (i = 0; i < nv; ++i) nchg += isfree[i] != !st[i];
    if (nchg == 0) return 1;
    if (6L * nchg * (f + 1) < (long)f * f) { /* an update costs about f^2, a factorisation f^3 / 6 */
        for (k = f - 1; k >= 0; --k)
            if (st[s->freel[k]]) chol_delete(s, k);
        for (i = 0; i < nv; ++i)
            if (!st[i] && !isfree[i] && !chol_append(s, i)) return 0;
        return 1;
    }
    s->nf = 0;
    for (i = 0; i < nv; ++i)
        if (!st[i]) s->freel[s->nf++] = i;
    return factor(s);
}

/* multipliers of the fixed variables, g_j = c_j + H_jF (x - x_unc)_F (sign: made >= 0 when right):
 * g = c + H_{:,F} (x - x_unc)_F by columns (H is symmetric; the column form vectorises, a row's dot
 * product does not without reassociation); lists the wrong-signed ones (beyond dual_tol) in s->list,
 * the worst first; returns their number */
static int wrong_multipliers(kbox_t *s)
{
    int nv = s->nv, j, n = 0, jw = -1;
    kqp_real *restrict g = s->xd, worst = s->dual_tol;
    const int *st = s->state;
    memcpy(g, s->c, sizeof(kqp_real) * nv);
    add_gradient(s, g, s->freel, s->nf, 1); /* (the factor is up to date: its list is the free set) */
    { /* at a lower bound the multiplier is g, at an upper bound -g, and a free variable has none:
       * first a branch-free count (vectorised), the list only when some are wrong */
        kqp_real tol = s->dual_tol;
        for (j = 0; j < nv; ++j) n += (kqp_real)((st[j] == 1) - (st[j] == 2)) * g[j] < -tol;
        if (n == 0) return 0;
        n = 0;
    }
    for (j = 0; j < nv; ++j) {
        kqp_real gj;
        if (!st[j]) continue;
        gj = st[j] == 2 ? -g[j] : g[j];
        if (gj < -s->dual_tol) {
            if (-gj > worst) worst = -gj, jw = n;
            s->list[n++] = j;
        }
    }
    if (jw > 0) { /* the worst first */
        int t = s->list[0];
        s->list[0] = s->list[jw];
        s->list[jw] = t;
    }
    return n;
}

KQP_DISPATCH int kbox_solve_unc(kbox_t *s, const kqp_real *x_unc, const kqp_real *lb, const kqp_real *ub)
{
    int nv = s->nv, m = s->stage_vars, i, k, n, iter = 0, projected = 0, freed = 0, fresh = 0;
    kqp_real *x = s->x, *w = s->w;
    int *st = s->state;
    s->iterations = 0;
    s->work = 0;
    if (s->max_iter <= 0) {
        s->status = KBOX_ITER_LIMIT;
        return s->status;
    }
    { /* one branch-free pass (vectorised): a NaN fails both comparisons */
        int bad = 0;
        for (i = 0; i < nv; ++i) bad |= !(x_unc[i] < KBOX_INF) | !(x_unc[i] > -KBOX_INF);
        if (bad) {
            s->status = KBOX_NUMERICAL;
            s->has_prev = 0;
            return s->status;
        }
    }
    memcpy(s->xunc, x_unc, sizeof(kqp_real) * nv);
    if (!s->has_prev || s->n_fixed == 0) { /* nothing fixed before (nor after the move): x_unc, if within the bounds */
        for (i = 0; i < nv; ++i)
            if (x_unc[i] < lb[i] || x_unc[i] > ub[i]) break;
        if (i == nv) {
            if (!s->has_prev)
                for (i = 0; i < nv; ++i) st[i] = s->prev[i] = 0;
            memcpy(x, x_unc, sizeof(kqp_real) * nv);
            s->n_fixed = 0;
            s->status = KBOX_SOLVED;
            s->has_prev = 1;
            return s->status;
        }
    }
    if (!s->has_prev) {
        for (i = 0; i < nv; ++i) st[i] = 0;
        memcpy(x, x_unc, sizeof(kqp_real) * nv);
    } else if (m > 0 && m < nv && s->shift_next) { /* the plan one sample later: one stage earlier, the last repeated */
        memmove(x, x + m, sizeof(kqp_real) * (nv - m));
        memmove(st, st + m, sizeof(int) * (nv - m));
    }
    /* a feasible start: the fixed ones at their bound (a bound no longer finite frees it), the free ones clipped */
    memset(s->c, 0, sizeof(kqp_real) * nv);
    { /* (written without &&, on restrict pointers, so that every inlined copy vectorises: 1% fewer
       * instructions per step with bounds binding, docs/benchmarks.md) */
        kqp_real *restrict xr = x;
        int *restrict sr = st;
        const kqp_real *restrict lo = lb, *restrict hi = ub;
        for (i = 0; i < nv; ++i) {
            kqp_real l = lo[i], h = hi[i], xi = xr[i] < l ? l : (xr[i] > h ? h : xr[i]);
            int at_lo = (sr[i] == 1) & (l > -KBOX_INF), at_hi = (sr[i] == 2) & (h < KBOX_INF);
            xr[i] = at_lo ? l : (at_hi ? h : xi);
            sr[i] = at_lo + 2 * at_hi;
        }
    }
    for (i = 0, n = 0; i < nv; ++i) { /* (branch-free) */
        s->list[n] = i;
        n += st[i] != 0;
    }
    /* c = H_{:,A} (x_A - x_unc_A) */
    add_gradient(s, s->c, s->list, n, 1);
    for (;;) {
        int f, blk = -1, bside = 0;
        const int *fl; /* the free variables, in the order of w */
        kqp_real alpha = 1;
        /* the equality problem: (x - x_unc)_F = -H_FF^-1 c_F (n: some variable is fixed); without
         * fixed variables x_unc itself, and the factor is brought up to date only when needed */
        if (n > 0) {
            if (!fresh) {
                if (!refresh_factor(s)) goto numerical;
                fresh = 1;
            }
            f = s->nf;
            fl = s->freel;
            for (k = 0; k < f; ++k) w[k] = -s->c[fl[k]];
            chol_solve(s, w);
        } else {
            f = nv;
            fl = s->order;
            for (k = 0; k < nv; ++k) w[k] = 0;
        }
        for (k = 0; k < f; ++k) { /* w: the solution; alpha: the step to the first bound met */
            int j = fl[k];
            kqp_real xs = s->xunc[j] + w[k], a;
            w[k] = xs;
            if (xs < lb[j]) {
                a = (lb[j] - x[j]) / (xs - x[j]);
                if (a < alpha || blk < 0) alpha = a, blk = k, bside = 1;
            } else if (xs > ub[j]) {
                a = (ub[j] - x[j]) / (xs - x[j]);
                if (a < alpha || blk < 0) alpha = a, blk = k, bside = 2;
            }
        }
        if (blk >= 0) {
            if (++iter > s->max_iter) goto limit;
            n = 0;
            if (projected < s->block_steps) { /* every free variable beyond a bound fixed there, the rest at the solution */
                ++projected;
                for (k = 0; k < f; ++k) {
                    int j = fl[k];
                    x[j] = w[k] < lb[j] ? lb[j] : (w[k] > ub[j] ? ub[j] : w[k]);
                    if (w[k] < lb[j] || w[k] > ub[j]) {
                        st[j] = w[k] < lb[j] ? 1 : 2;
                        s->list[n++] = j;
                    }
                }
            } else { /* the step to the first bound met, which is fixed */
                int jb = fl[blk];
                if (!(alpha > 0)) alpha = 0;
                for (k = 0; k < f; ++k) x[fl[k]] += alpha * (w[k] - x[fl[k]]);
                x[jb] = bside == 1 ? lb[jb] : ub[jb];
                st[jb] = bside;
                s->list[n++] = jb;
            }
            if (fresh) /* (fl is the factor's list) */
                for (k = f - 1; k >= 0; --k)
                    if (st[s->freel[k]]) chol_delete(s, k);
            add_gradient(s, s->c, s->list, n, 1);
            n = 1;
            continue;
        }
        for (k = 0; k < f; ++k) x[fl[k]] = w[k];
        if (f == nv) break; /* nothing fixed: x = x_unc */
        n = wrong_multipliers(s);
        if (n == 0) break;
        if (++iter > s->max_iter) goto limit;
        if (freed++ >= s->block_steps) n = 1; /* the worst only */
        add_gradient(s, s->c, s->list, n, -1);
        for (k = 0; k < n; ++k) {
            st[s->list[k]] = 0;
            if (!chol_append(s, s->list[k])) goto numerical;
        }
        n = f + n < nv;
    }
    { /* the next warm start: moved if that would have fitted this solution better than unmoved
       * (branch-free passes, vectorised) */
        int d_same = 0, d_moved = 0, shift = s->has_prev && m > 0 && m < nv, bad = 0;
        const int *pv = s->prev;
        for (i = 0, n = 0; i < nv; ++i) {
            bad |= x[i] != x[i];
            n += st[i] != 0;
        }
        if (bad) goto numerical;
        if (shift) {
            for (i = 0; i < nv; ++i) d_same += st[i] != pv[i];
            for (i = 0; i < nv - m; ++i) d_moved += st[i] != pv[i + m];
            for (; i < nv; ++i) d_moved += st[i] != pv[i];
            s->shift_next = d_moved <= d_same;
        }
        s->d_same = shift ? d_same : nv;
    }
    memcpy(s->prev, st, sizeof(int) * nv);
    s->n_fixed = n;
    s->iterations = iter;
    s->status = KBOX_SOLVED;
    s->has_prev = 1;
    return s->status;
limit:
    s->iterations = s->max_iter;
    s->status = KBOX_ITER_LIMIT;
    s->has_prev = 0;
    return s->status;
numerical:
    s->iterations = iter;
    s->status = KBOX_NUMERICAL;
    s->has_prev = 0;
    s->nf = 0; /* the factor is rebuilt at the next solve */
    return s->status;
}

void kbox_duals(const kbox_t *s, kqp_real *dual)
{
    int nv = s->nv, i, j;
    for (i = 0; i < nv; ++i) dual[i] = 0;
    if (s->status != KBOX_SOLVED) return;
    for (j = 0; j < nv; ++j) { /* H x + q + dual = 0: dual_j = -g_j = -(H (x - x_unc))_j */
        const kqp_real *hj = s->H + (size_t)j * nv;
        kqp_real g = 0;
        if (!s->state[j]) continue;
        for (i = 0; i < nv; ++i) g += hj[i] * (s->x[i] - s->xunc[i]);
        dual[j] = -g;
    }
}
