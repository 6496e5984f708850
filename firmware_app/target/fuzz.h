/*
 * Host-only fuzz run of the core under the sanitizers: random and mutated
 * packets through every nav_decode_* and sm_handle_packet, interleaved with
 * sm_step at advancing (wrapping) times and poses that include NaN and inf
 * (the state machine's planner in the paper mode, then in the guard mode),
 * and planner calls of both modes with random and hostile values and times.
 * It checks the headers' contracts (status codes, no output written and no
 * state changed on error, outputs finite and in range, the guard's memory
 * bounded); the sanitizers catch the rest.
 */
#ifndef NANONAV_FUZZ_H
#define NANONAV_FUZZ_H

#include <stdint.h>

/* The fixed seed: a failure reproduces exactly. */
#define FUZZ_SEED 0x9E3779B97F4A7C15ull

/* Returns the number of contract violations (0 = pass); prints the first
 * few and a summary line "fuzz: N iterations, N violations: PASS|FAIL". */
int fuzz_run(uint64_t iterations, void (*write)(const char *line));

#endif /* NANONAV_FUZZ_H */
