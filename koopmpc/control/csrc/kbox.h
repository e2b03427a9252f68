/*
 * kbox: a primal active-set solver for the box-constrained QP
 *
 *     minimise    0.5 (x - x_unc)' H (x - x_unc)      (= 0.5 x' H x + q' x + const, x_unc = -H^-1 q)
 *     subject to  lb <= x <= ub
 *
 * with a fixed positive definite H. Each variable is free or fixed at one of its bounds; the free
 * ones F solve H_FF (x_F - x_unc_F) = -H_FA (x_A - x_unc_A) through a Cholesky factor of H_FF that
 * is kept between solves and updated, not refactored, when a variable is fixed (its row and column
 * deleted: a rank-one update of the trailing block, O(|F|^2)) or freed (a row appended, O(|F|^2)).
 * An iteration either steps towards that solution until a free variable meets a bound (which is
 * then fixed) or frees the fixed variables whose multipliers have the wrong sign; the first few
 * of each kind act on every offending variable at once (a projected step, several freed), later
 * ones on one (the classical method, whose objective decreases monotonically). A solve ends on the
 * exact KKT conditions of its final set: free variables inside their bounds (by construction),
 * multipliers of the fixed ones of the right sign (to dual_tol), so the result is the QP's exact
 * solution (to rounding).
 *
 * Warm start (MPC): the previous solution and its set of fixed variables, moved one stage earlier
 * (stage_vars variables per stage; the last stage repeats), which is the plan one sample later; or
 * not moved, when the last solution's set was closer to its predecessor's unmoved than moved (a
 * plan that alternates between its bounds from one stage to the next).
 *
 * Used by kqp (kqp.h) for QPs without general rows; kqp's dual method takes over when kbox reports
 * a failure. No allocation: the caller gives KBOX_MEM_REALS(nv) reals and KBOX_MEM_INTS(nv) ints.
 */
#ifndef KBOX_H
#define KBOX_H

#include <limits.h> /* (__GLIBC__, for KQP_DISPATCH) */
#include <stddef.h>

/* Runtime dispatch of the hot entry points (the solves, and the exported controller's step): on
 * x86-64 with GCC 11 or later and glibc, each is built twice with its callees inlined, for the
 * x86-64 baseline (SSE2) and for x86-64-v3 (AVX2 and FMA: a third to a half of the instructions
 * at the sizes of docs/benchmarks.md), and the loader picks the one the CPU runs. Off with
 * -DKOOPMPC_NO_DISPATCH, and when the build targets a CPU with AVX2 already (-march=...). */
#if !defined(KOOPMPC_NO_DISPATCH) && defined(__GNUC__) && !defined(__clang__) && __GNUC__ >= 11 && \
    defined(__x86_64__) && defined(__GLIBC__) && !defined(__AVX2__)
#define KQP_DISPATCH __attribute__((target_clones("arch=x86-64-v3", "default"), flatten))
#else
#define KQP_DISPATCH
#endif

#ifndef KQP_REAL_DEFINED
#define KQP_REAL_DEFINED
#ifdef KOOPMPC_FLOAT
typedef float kqp_real;
#else
typedef double kqp_real;
#endif
#endif

#define KBOX_SOLVED 1
#define KBOX_ITER_LIMIT (-4)
#define KBOX_NUMERICAL (-8)

#define KBOX_MEM_REALS(nv) (2 * (size_t)(nv) * (nv) + 7 * (size_t)(nv))
#define KBOX_MEM_INTS(nv) (5 * (size_t)(nv))

typedef struct {
    int nv;
    int max_iter;        /* iterations (variables fixed or freeing steps) per solve */
    int stage_vars;      /* variables per stage for the shifted warm start (0: the previous set itself) */
    int block_steps;     /* steps of each kind that act on every offending variable at once */
    kqp_real dual_tol;   /* wrong-sign multiplier tolerated (units of H x) */
    /* workspace */
    kqp_real *H;         /* (nv, nv) column-major, formed at setup */
    kqp_real *L;         /* (nv, nv) column-major: Cholesky factor of H_FF, variables in the order of freel */
    kqp_real *x, *c, *w, *v, *xd, *xunc;
    kqp_real *dinv;      /* (nv) 1 / L_kk: the triangular solves multiply (a division's latency is 3-4x) */
    int *state;          /* (nv) 0 free, 1 at lower bound, 2 at upper bound */
    int *freel;          /* (nv) free variables in factor order */
    int *list;           /* (nv) scratch */
    int *order;          /* (nv) 0, 1, ..., nv - 1 */
    int *prev;           /* (nv) the state of the last solution */
    int nf, has_prev, shift_next;
    /* outcome of the last solve */
    int status, iterations, n_fixed;
    int d_same;          /* variables whose state differs from the previous solution's (nv: none known) */
    long work;           /* multiply-adds of the solve, estimated from the sizes of its operations */
} kbox_t;

/* Set up on the caller's memory from J0 = L^-T (upper triangular, column-major) of H = L L'. */
void kbox_setup(kbox_t *s, int nv, const kqp_real *J0, kqp_real *real_mem, int *int_mem);
/* Forget the warm start (the factor is kept: it holds for any data). */
void kbox_cold(kbox_t *s);
/* Solve for x_unc, lb, ub (nv each; beyond +-1e30: unbounded); the solution is in s->x. */
int kbox_solve_unc(kbox_t *s, const kqp_real *x_unc, const kqp_real *lb, const kqp_real *ub);
/* Multipliers (nv): positive at an upper bound, negative at a lower one, 0 for free variables. */
void kbox_duals(const kbox_t *s, kqp_real *dual);

#endif
