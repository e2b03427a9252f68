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
size_t kqp_struct_bytes(void) { return sizeof(kqp_t); }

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
    s->Hinv = mem + 2 * nn;
    s->x = mem + 3 * nn;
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
    s->method = 0;
    s->use_box = nr == 0;
    s->box_bad = s->box_off = 0;
    s->box_pause = KQP_BOX_PAUSE;
    if (nr == 0) /* kbox's memory after kqp's */
        kbox_setup(&s->box, nv, J0, s->dummy + nv, s->list + 2 * (nv + nr));
    { /* H^-1 = J0 J0' (J0 upper triangular): entry (a, b) sums over the columns j >= max(a, b) */
        int a, b, j;
        for (b = 0; b < nv; ++b)
            for (a = 0; a <= b; ++a) {
                kqp_real t = 0;
                for (j = b; j < nv; ++j) t += J0[a + (size_t)j * nv] * J0[b + (size_t)j * nv];
                s->Hinv[a + (size_t)b * nv] = s->Hinv[b + (size_t)a * nv] = t;
            }
    }
    kqp_cold(s);
}

void kqp_cold(kqp_t *s)
{
    int i, nc = s->nv + s->nr;
    s->nact = 0; /* J1 and R empty: the columns of J are written as constraints are added */
    for (i = 0; i < nc; ++i) s->pos[i] = -1;
    if (s->nr == 0) kbox_cold(&s->box);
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
        for (i = 0; i < n; ++i) y[i] = y[i] + a0 * x0[i] + a1 * x1[i] + a2 * x2[i] + a3 * x3[i];
    }
    for (; j < ncols; ++j) axpy(y, X + (size_t)j * n, a[j], n);
}

/* a' b with four partial sums (vectorised without reassociating one long chain) */
static kqp_real dot4(const kqp_real *restrict a, const kqp_real *restrict b, int n)
{
    kqp_real t0 = 0, t1 = 0, t2 = 0, t3 = 0;
    int i = 0;
    for (; i + 4 <= n; i += 4) {
        t0 += a[i] * b[i];
        t1 += a[i + 1] * b[i + 1];
        t2 += a[i + 2] * b[i + 2];
        t3 += a[i + 3] * b[i + 3];
    }
    for (; i < n; ++i) t0 += a[i] * b[i];
    return (t0 + t1) + (t2 + t3);
}

/* r = R^-1 b for the leading k x k block of the upper-triangular R (column-major, leading dimension
 * nv): back substitution four rows at a time, the entries above them updated in one pass over four
 * contiguous columns (vectorised; r is loaded and stored once per four columns) */
static void back_solve(const kqp_real *R, int nv, int k, const kqp_real *b, kqp_real *restrict r)
{
    int i = k - 1, j;
    for (j = 0; j < k; ++j) r[j] = b[j];
    for (; i >= 3; i -= 4) {
        const kqp_real *restrict c0 = R + (size_t)(i - 3) * nv, *restrict c1 = c0 + nv, *restrict c2 = c1 + nv,
                       *restrict c3 = c2 + nv;
        kqp_real r3 = r[i] / c3[i], r2, r1, r0;
        r2 = (r[i - 1] - c3[i - 1] * r3) / c2[i - 1];
        r1 = (r[i - 2] - c3[i - 2] * r3 - c2[i - 2] * r2) / c1[i - 2];
        r0 = (r[i - 3] - c3[i - 3] * r3 - c2[i - 3] * r2 - c1[i - 3] * r1) / c0[i - 3];
        r[i] = r3;
        r[i - 1] = r2;
        r[i - 2] = r1;
        r[i - 3] = r0;
        for (j = 0; j < i - 3; ++j) r[j] -= (c0[j] * r0 + c1[j] * r1) + (c2[j] * r2 + c3[j] * r3);
    }
    for (; i >= 0; --i) {
        const kqp_real *restrict col = R + (size_t)i * nv;
        kqp_real ri = r[i] / col[i];
        r[i] = ri;
        for (j = 0; j < i; ++j) r[j] -= col[j] * ri;
    }
}

/* w = R^-T v for the leading k x k block (R' lower triangular): four entries at a time, their dot
 * products with the entries already solved in one pass over four contiguous columns */
static void forward_solve(const kqp_real *R, int nv, int k, const kqp_real *v, kqp_real *restrict w)
{
    int i = 0, j;
    for (; i + 4 <= k; i += 4) {
        const kqp_real *restrict c0 = R + (size_t)i * nv, *restrict c1 = c0 + nv, *restrict c2 = c1 + nv,
                       *restrict c3 = c2 + nv;
        kqp_real t0 = 0, t1 = 0, t2 = 0, t3 = 0;
        for (j = 0; j < i; ++j) {
            t0 += c0[j] * w[j];
            t1 += c1[j] * w[j];
            t2 += c2[j] * w[j];
            t3 += c3[j] * w[j];
        }
        w[i] = (v[i] - t0) / c0[i];
        w[i + 1] = (v[i + 1] - t1 - c1[i] * w[i]) / c1[i + 1];
        w[i + 2] = (v[i + 2] - t2 - c2[i] * w[i] - c2[i + 1] * w[i + 1]) / c2[i + 2];
        w[i + 3] = (v[i + 3] - t3 - c3[i] * w[i] - c3[i + 1] * w[i + 1] - c3[i + 2] * w[i + 2]) / c3[i + 3];
    }
    for (; i < k; ++i) w[i] = (v[i] - dot4(R + (size_t)i * nv, w, i)) / R[i + (size_t)i * nv];
}

/* Goldfarb-Idnani step 2(a) for the constraint (c, side) with normal n (side 1: -n): d1 = J1' n in d
 * (k = nact entries), the dual direction r = R^-1 d1, and the primal direction
 * z = J2 J2' n = H^-1 n - J1 d1 (J J' = H^-1 for J = L^-T Q): the free columns J2 are never formed,
 * so this costs nv k instead of a reflection of the nv - k free columns. For a bound, n = e_c: d1 is
 * row c of J1 and H^-1 n column c of H^-1 (no matrix-vector product). r only if want_r. Returns n' z
 * (= |J2' n|^2, zero when n depends on the active normals) and *dn = n' H^-1 n. */
static kqp_real step_directions(kqp_t *s, int c, int side, kqp_real *dn, int want_r)
{
    int nv = s->nv, k = s->nact, i, j;
    const kqp_real *J = s->J, *Hinv = s->Hinv;
    kqp_real *restrict d = s->d, *restrict z = s->z, *restrict nd = s->tmp, sg = side ? -1 : 1, nz;
    if (c < nv) {
        const kqp_real *restrict hc = Hinv + (size_t)c * nv;
        for (j = 0; j < k; ++j) d[j] = sg * J[c + (size_t)j * nv];
        if (side)
            for (i = 0; i < nv; ++i) z[i] = -hc[i];
        else
            memcpy(z, hc, sizeof(kqp_real) * nv);
        *dn = hc[c];
    } else {
        int r = c - nv, q;
        for (j = 0; j < k; ++j) d[j] = 0;
        for (i = 0; i < nv; ++i) z[i] = 0;
        for (q = s->row_ptr[r]; q < s->row_ptr[r + 1]; ++q) {
            kqp_real a = sg * s->row_val[q];
            int ii = s->row_idx[q];
            for (j = 0; j < k; ++j) d[j] += a * J[ii + (size_t)j * nv];
            axpy(z, Hinv + (size_t)ii * nv, a, nv);
        }
        *dn = dot_n(s, c, side, z);
    }
    for (j = 0; j < k; ++j) nd[j] = -d[j];
    gemv_acc(z, J, nd, nv, k);
    if (want_r) back_solve(s->R, nv, k, d, s->r);
    nz = dot_n(s, c, side, z);
    return nz > 0 ? nz : 0;
}

/* after drop_constraint during an addition (which rotated d with J1): the dropped direction, the
 * last column of the old J1, joins J2, so z gains that column times its entry of d; r is re-solved */
static kqp_real directions_after_drop(kqp_t *s, int c, int side)
{
    int k = s->nact;
    kqp_real nz;
    axpy(s->z, s->J + (size_t)k * s->nv, s->d[k], s->nv);
    back_solve(s->R, s->nv, k, s->d, s->r);
    nz = dot_n(s, c, side, s->z);
    return nz > 0 ? nz : 0;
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

/* Goldfarb-Idnani step 3 (full step): append constraint (c, side) after step_directions, with
 * nz = n' z > 0: J1 gains z / |J2' n| and R the column (d1, |J2' n|); 0 if n depends on the
 * active normals */
static int append_constraint(kqp_t *s, int c, int side, kqp_real nz, kqp_real dn, kqp_real mult)
{
    int nv = s->nv, k = s->nact, j;
    kqp_real *R = s->R, h, *restrict col = s->J + (size_t)k * nv;
    const kqp_real *restrict z = s->z;
    if (k >= nv || !(nz > KQP_EPS * dn)) return 0;
    h = KQP_SQRT(nz);
    for (j = 0; j < k; ++j) R[j + (size_t)k * nv] = s->d[j];
    R[k + (size_t)k * nv] = h;
    h = 1 / h;
    for (j = 0; j < nv; ++j) col[j] = z[j] * h;
    s->act[k] = 2 * c + side;
    s->u[k] = mult;
    s->pos[c] = k;
    s->nact = k + 1;
    return 1;
}

/* remove the active constraint at position l: Givens rotations of the columns l.. of J1 restore R's
 * triangle (and are applied to d, so that an addition in progress keeps d = J1' n current) */
static void drop_constraint(kqp_t *s, int l)
{
    int nv = s->nv, k = s->nact, i, j, jj;
    kqp_real *R = s->R, *J = s->J, *d = s->d;
    s->pos[s->act[l] >> 1] = -1;
    for (j = l; j < k - 1; ++j) {
        for (i = 0; i <= j + 1; ++i) R[i + (size_t)j * nv] = R[i + (size_t)(j + 1) * nv];
        s->act[j] = s->act[j + 1];
        s->u[j] = s->u[j + 1];
        s->pos[s->act[j] >> 1] = j;
    }
    for (j = l; j < k - 1; ++j) {
        kqp_real h, cs, sn, x, y;
        if (!givens(R[j + (size_t)j * nv], R[j + 1 + (size_t)j * nv], &h, &cs, &sn)) {
            R[j + 1 + (size_t)j * nv] = 0;
            continue;
        }
        R[j + (size_t)j * nv] = h;
        R[j + 1 + (size_t)j * nv] = 0;
        for (jj = j + 1; jj < k - 1; ++jj) {
            x = R[j + (size_t)jj * nv];
            y = R[j + 1 + (size_t)jj * nv];
            R[j + (size_t)jj * nv] = cs * x + sn * y;
            R[j + 1 + (size_t)jj * nv] = -sn * x + cs * y;
        }
        rotate_cols(J + (size_t)j * nv, J + (size_t)(j + 1) * nv, nv, cs, sn);
        x = d[j];
        y = d[j + 1];
        d[j] = cs * x + sn * y;
        d[j + 1] = -sn * x + cs * y;
    }
    s->nact = k - 1;
}

/* Remove the active constraints at the positions i with gone(i) (bulk removal). One by one from the
 * last, each drop costs a Givens rotation of two columns of J1 (4 nv flops) per later position; rebuilding
 * J1 and R from the kept ones costs an addition each (about nv k + 3 nv flops with k added so far):
 * whichever the operation count says is cheaper is done (a set that is mostly replaced, as when a plan
 * that alternates between its bounds moves by one stage, is rebuilt). Multipliers are to be recomputed. */
static int rebuild_cheaper(const kqp_t *s, const int *gone)
{
    long drop = 0, rebuild = 0;
    int k = s->nact, i, after = 0, kept = 0;
    for (i = k - 1; i >= 0; --i) {
        if (gone[i])
            drop += 4L * s->nv * after;
        else
            ++after;
    }
    for (i = 0; i < k; ++i)
        if (!gone[i]) rebuild += (long)s->nv * (kept++ + 3);
    return rebuild < drop;
}

/* add the constraints codes[0..n) (2 c + side) that are not active, in order */
static void add_all(kqp_t *s, const int *codes, int n)
{
    int i;
    for (i = 0; i < n && s->nact < s->nv; ++i) {
        int c = codes[i] >> 1, side = codes[i] & 1;
        kqp_real dn, nz;
        if (s->pos[c] >= 0) continue;
        nz = step_directions(s, c, side, &dn, 0); /* r: not needed to append */
        append_constraint(s, c, side, nz, dn, 0); /* a dependent one is not added */
    }
}

/* remove the active constraints at the positions i with gone[i], the cheaper way (rebuild_cheaper) */
static void remove_active(kqp_t *s, const int *gone)
{
    int i, n = 0;
    if (rebuild_cheaper(s, gone)) {
        int *kept = s->list; /* free here */
        for (i = 0; i < s->nact; ++i)
            if (!gone[i]) kept[n++] = s->act[i];
        kqp_cold(s);
        add_all(s, kept, n);
        return;
    }
    for (i = s->nact - 1; i >= 0; --i)
        if (gone[i]) drop_constraint(s, i);
}

/* x and multipliers of the equality problem on the current active set */
static void active_set_solution(kqp_t *s, const kqp_real *x_unc, const kqp_real *lb, const kqp_real *ub,
                                const kqp_real *rl, const kqp_real *ru)
{
    int nv = s->nv, k = s->nact, i;
    kqp_real *w = s->tmp, *x = s->x;
    const kqp_real *R = s->R, *J = s->J;
    /* w = R^-T v, v_i = b_i - n_i' x_unc */
    for (i = 0; i < k; ++i) {
        int c = s->act[i] >> 1, side = s->act[i] & 1;
        s->r[i] = bound_of(s, c, side, lb, ub, rl, ru) - dot_n(s, c, side, x_unc);
    }
    forward_solve(R, nv, k, s->r, w);
    memcpy(x, x_unc, sizeof(kqp_real) * nv);
    gemv_acc(x, J, w, nv, k);
    back_solve(R, nv, k, w, s->u); /* u = R^-1 w */
}

/* move the active set one stage earlier (the last stage kept too): only the constraints that
 * differ are removed and added, so a set that moves along the horizon costs a few updates */
static void shift_active_set(kqp_t *s)
{
    int nv = s->nv, nc = s->nv + s->nr, m = s->stage_vars, rr = s->stage_rows, N = nv / m, n = 0, i;
    kqp_real *want = s->slack; /* per constraint: 0, or 1 + side in the shifted set */
    int *gone = s->list + nc;  /* per active position: not in the shifted set */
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
    for (i = 0; i < s->nact; ++i) gone[i] = want[s->act[i] >> 1] != 1 + (s->act[i] & 1);
    if (rebuild_cheaper(s, gone))
        kqp_cold(s); /* then all of the shifted set is added */
    else
        for (i = s->nact - 1; i >= 0; --i)
            if (gone[i]) drop_constraint(s, i);
    add_all(s, s->list, n);
}

KQP_DISPATCH int kqp_solve_unc(kqp_t *s, const kqp_real *x_unc, const kqp_real *lb, const kqp_real *ub,
                               const kqp_real *rl, const kqp_real *ru)
{
    int nv = s->nv, nc = s->nv + s->nr, iter = 0, i;
    kqp_real *x = s->x;
    s->iterations_prev = s->iterations;
    s->iterations = 0;
    if (s->use_box && s->nr == 0 && s->box_off > 0) { /* the dual method's turn; then kbox again, cold */
        if (--s->box_off == 0) kbox_cold(&s->box);
    } else if (s->use_box && s->nr == 0) {
        s->method = 1;
        /* (a cap of its own: a cycling primal method hands over to this one early; kbox needs a few) */
        s->box.max_iter = s->max_iter < 2 * nv + 10 ? s->max_iter : 2 * nv + 10;
        s->box.stage_vars = s->stage_vars;
        if (kbox_solve_unc(&s->box, x_unc, lb, ub) == KBOX_SOLVED) {
            memcpy(x, s->box.x, sizeof(kqp_real) * nv);
            s->iterations = s->box.iterations;
            s->status = KQP_SOLVED;
            { /* kbox's work against an estimate of the dual method's from the last set (an addition or
               * removal for each variable whose state changed, about nv k each): 3 solves in a row of more
               * than twice that (a plan whose free set changes at every stage, refactored each time) hand
               * the next box_pause solves to the dual method */
                long a = s->box.n_fixed, dual = (long)(s->box.d_same + 1) * nv * (a + 1) + a * a;
                s->box_bad = s->box.work > 2 * dual ? s->box_bad + 1 : 0;
                if (s->box_bad >= 3 && s->box_pause > 0) {
                    s->box_bad = 0;
                    s->box_off = s->box_pause;
                    s->nact = 0;
                    for (i = 0; i < nc; ++i) s->pos[i] = -1;
                    s->iterations_prev = 0;
                }
            }
            return s->status;
        }
        /* the dual method from scratch */
        s->nact = 0;
        for (i = 0; i < nc; ++i) s->pos[i] = -1;
        s->iterations_prev = 0;
    }
    s->method = 2;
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
    for (;;) { /* every constraint with a negative multiplier dropped at once (from the last, whose
                * removal rotates the fewest columns), then the equality problem solved again */
        int dropped = 0, *gone = s->list + nc;
        for (i = 0; i < s->nact; ++i) {
            gone[i] = s->u[i] < 0;
            dropped += gone[i];
        }
        if (!dropped) break;
        iter += dropped;
        if (iter > s->max_iter) goto limit;
        remove_active(s, gone);
        active_set_solution(s, x_unc, lb, ub, rl, ru);
    }
    for (;;) {
        /* the most violated inactive constraint */
        int c, p = -1, ps = 0;
        kqp_real smin = -s->tol, sp;
        /* (an unbounded side, +-1e30 or beyond, has a slack of about 1e30: never the most violated) */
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
            if (ax - lo < smin) {
                smin = ax - lo;
                p = c;
                ps = 0;
            }
            if (hi - ax < smin) {
                smin = hi - ax;
                p = c;
                ps = 1;
            }
        }
        if (p < 0) break;
        if (++iter > s->max_iter) goto limit;
        {
            kqp_real up = 0, nz, dn;
            int fresh = 1;
            for (;;) {
                int k = s->nact, l = -1;
                kqp_real t1 = KQP_INF, t2 = KQP_INF, t;
                /* step 2(a): z, r (after a partial step's drop: updated, as d was rotated with J1) */
                nz = fresh ? step_directions(s, p, ps, &dn, 1) : directions_after_drop(s, p, ps);
                fresh = 0;
                /* step 2(b): the dual step length t1 (the first multiplier to reach zero), the primal t2 */
                for (i = 0; i < k; ++i)
                    if (s->r[i] > KQP_EPS) {
                        kqp_real ratio = s->u[i] / s->r[i];
                        if (ratio < t1) {
                            t1 = ratio;
                            l = i;
                        }
                    }
                sp = dot_n(s, p, ps, x) - bound_of(s, p, ps, lb, ub, rl, ru);
                if (k < nv && nz > KQP_EPS * dn) t2 = -sp / nz;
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
                if (t == t2) { /* full step: p joins the active set */
                    if (!append_constraint(s, p, ps, nz, dn, up)) {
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
    s->iterations = s->max_iter; /* the budget was spent */
    s->status = KQP_ITER_LIMIT;
    kqp_cold(s);
    return s->status;
}

KQP_DISPATCH int kqp_solve(kqp_t *s, const kqp_real *q, const kqp_real *lb, const kqp_real *ub, const kqp_real *rl,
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
    if (s->method == 1) {
        kbox_duals(&s->box, dual);
        return;
    }
    for (i = 0; i < s->nact; ++i) {
        int c = s->act[i] >> 1, side = s->act[i] & 1;
        dual[c] = side ? s->u[i] : -s->u[i];
    }
}
