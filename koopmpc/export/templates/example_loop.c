/* A 30 Hz loop around the exported controller. Replace read_markers / send_valves with the
 * robot's I/O; here they are stubs (the markers stay at their first reading), so the program
 * shows the call sequence and the time per step. */
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <time.h>

#include "kmpc.h"

static kmpc_t ctl; /* all of the controller's memory, static */

static void read_markers(kmpc_real *y)
{
    int j;
    for (j = 0; j < KMPC_P; ++j) y[j] = kmpc_rest_known[j] ? kmpc_rest_output[j] : 0; /* stub */
}

static void send_valves(const kmpc_real *valves) { (void)valves; /* stub: write the duty cycles */ }

int main(void)
{
    kmpc_real y[KMPC_P], y_ref[KMPC_P], u[KMPC_M], valves[KMPC_NPLANT];
    int k, j, code;
    double worst = 0, total = 0;
    kmpc_init(&ctl);
    read_markers(y);
    kmpc_reset(&ctl, y, 1, NULL, 0, NULL); /* a start from rest */
    for (j = 0; j < KMPC_P; ++j) y_ref[j] = y[j];
    for (k = 0; k < 300; ++k) { /* 10 s at 30 Hz */
        struct timespec t0, t1;
        double us;
        read_markers(y);
        clock_gettime(CLOCK_MONOTONIC, &t0);
        code = kmpc_step(&ctl, y, y_ref, u);
        clock_gettime(CLOCK_MONOTONIC, &t1);
        kmpc_plant_inputs(u, valves);
        send_valves(valves);
        us = (t1.tv_sec - t0.tv_sec) * 1e6 + (t1.tv_nsec - t0.tv_nsec) * 1e-3;
        total += us;
        if (us > worst) worst = us;
        if (code < 0) printf("step %d: error %d\n", k, code);
        /* a real loop sleeps here until the next 33.3 ms tick (clock_nanosleep with TIMER_ABSTIME) */
    }
    printf("kmpc: n = %d, horizon %d, %d commands; mean %.1f us, worst %.1f us per step; "
           "memory %lu bytes data + %lu bytes workspace\n",
           KMPC_N, KMPC_HOR, KMPC_M, total / 300, worst, (unsigned long)kmpc_data_bytes(),
           (unsigned long)kmpc_workspace_bytes());
    return 0;
}
