/*
 * kqp: a dense dual active-set QP solver (Goldfarb and Idnani's method) for
 *
 *     minimise    0.5 x' H x + q' x
 *     subject to  lb <= x <= ub              (one simple bound pair per variable)
 *                 rl <= a_r' x <= ru          (sparse rows a_r, compressed-row storage)
 *
 * with a fixed positive definite H, given once as the upper-triangular factor
 * J0 = L^-T of H = L L' (column-major). The method starts from the unconstrained
 * minimiser -H^-1 q and adds violated constraints one at a time, keeping the
 * multipliers of the active set non-negative. Only the active part J1 of
 * J = L^-T Q is kept (J1' N = R, N the active normals); the step direction
 * J2 J2' n is H^-1 n - J1 J1' n with H^-1 formed once, so a bound (n a unit
 * vector) costs nv k per addition, k active. Every iterate solves the KKT
 * system of its active set exactly, so the result is the QP's exact solution
 * (to rounding). Between solves the active set and its factorisation are kept
 * (only q and the bounds change in MPC): the next solve starts from that set.
 *
 * A QP without general rows (nr = 0, bounds only) is solved by the primal active-set method of
 * kbox.h instead (use_box; fewer iterations, and a cheaper warm start, on MPC sequences whose
 * bounds bind: benchmarks/bench_kbox.py); this dual method takes over from the previous active set
 * cleared whenever kbox fails (its iteration limit, min(max_iter, 2 nv + 10), or a numerical
 * failure), and for the next box_pause solves (KQP_BOX_PAUSE) when kbox's work exceeded twice an
 * estimate of this method's three times in a row (a plan whose free set changes at every stage,
 * so that kbox refactors at every solve).
 *
 * No allocation: the caller gives one block of KQP_MEM_REALS(nv, nr) reals and
 * KQP_MEM_INTS(nv, nr) ints.
 */
#ifndef KQP_H
#define KQP_H

#include <stddef.h>

#include "kbox.h" /* (kqp_real) */

/* status codes */
#define KQP_SOLVED 1
#define KQP_INFEASIBLE (-1)
#define KQP_ITER_LIMIT (-4)
#define KQP_NOT_FINITE (-8)

/* solves handed to the dual method when kbox was dearer than it three times in a row (default of box_pause) */
#define KQP_BOX_PAUSE 50

#define KQP_MEM_REALS(nv, nr) \
    (3 * (size_t)(nv) * (nv) + 6 * (size_t)(nv) + 2 * ((size_t)(nv) + (nr)) + ((nr) == 0 ? KBOX_MEM_REALS(nv) : 0))
#define KQP_MEM_INTS(nv, nr) ((size_t)(nv) + 3 * ((size_t)(nv) + (nr)) + ((nr) == 0 ? KBOX_MEM_INTS(nv) : 0))

typedef struct {
    int nv, nr;
    const kqp_real *J0;    /* (nv, nv) column-major, L^-T */
    const int *row_ptr;    /* (nr + 1) */
    const int *row_idx;    /* (row_ptr[nr]) */
    const kqp_real *row_val;
    int max_iter;          /* iterations (additions + removals) per solve; 0: no solve at all */
    kqp_real tol;          /* violation tolerance (absolute, in the units of the rows) */
    /* MPC structure for a shifted warm start (0: none): variables and rows per stage; after a solve
     * of more than shift_after iterations the next starts from that solve's active set moved one
     * stage earlier (the last stage keeping its own), instead of the set itself */
    int stage_vars, stage_rows, shift_after;
    /* workspace */
    kqp_real *J, *R;       /* (nv, nv) each: the first k columns of J = L^-T Q (J1), R upper triangular (k, k) */
    kqp_real *Hinv;        /* (nv, nv) H^-1 = J0 J0', formed at setup */
    kqp_real *x, *d, *z, *r, *u, *tmp;
    kqp_real *slack;       /* (nv + nr) scratch */
    kqp_real *dummy;
    int *act;              /* (nv) active constraints: 2 * index + side (side 1: upper) */
    int *pos;              /* (nv + nr) position in act, or -1 */
    int *list;             /* (2 (nv + nr)) scratch */
    int nact;
    /* outcome of the last solve; method: 1 kbox, 2 this dual method */
    int status, iterations, iterations_prev, method;
    int use_box; /* 1 (the default when nr = 0): kbox first */
    int box_pause;        /* solves handed to the dual method when kbox was dearer (KQP_BOX_PAUSE; 0: never) */
    int box_bad, box_off; /* kbox solves in a row dearer than the dual method's estimate; solves left to it */
    kbox_t box;
} kqp_t;

/* Set up the solver on the caller's memory (KQP_MEM_REALS / KQP_MEM_INTS entries). */
void kqp_setup(kqp_t *s, int nv, int nr, const kqp_real *J0, const int *row_ptr, const int *row_idx,
               const kqp_real *row_val, kqp_real *real_mem, int *int_mem);
/* Forget the active set (the next solve starts cold). */
void kqp_cold(kqp_t *s);
/* Solve from the unconstrained minimiser x_unc = -H^-1 q; bounds lb, ub (nv), rl, ru (nr)
 * (+-1e30 or beyond means unbounded). The solution is in s->x; returns s->status. */
int kqp_solve_unc(kqp_t *s, const kqp_real *x_unc, const kqp_real *lb, const kqp_real *ub,
                  const kqp_real *rl, const kqp_real *ru);
/* The same from q (computes x_unc = -J0 J0' q). */
int kqp_solve(kqp_t *s, const kqp_real *q, const kqp_real *lb, const kqp_real *ub, const kqp_real *rl,
              const kqp_real *ru);
/* Multiplier of every constraint (nv + nr): positive at an upper bound, negative at a lower one. */
void kqp_duals(const kqp_t *s, kqp_real *dual);
size_t kqp_mem_reals(int nv, int nr);
size_t kqp_mem_ints(int nv, int nr);
size_t kqp_struct_bytes(void);

#endif
