/*
 * Replays a table of planner vectors (vectors.h) through planner.c and
 * compares every expected field. The same file runs on the emulated
 * STM32F405 (target_main.c) and on the host under the sanitizers
 * (host_main.c); each supplies the two platform hooks below.
 */
#ifndef NANONAV_REPLAY_H
#define NANONAV_REPLAY_H

#include <stdint.h>

#include "vectors.h"

/* Samples kept per op; later calls are checked but not timed. */
#define REPLAY_MAX_SAMPLES 1024
/* Mismatch lines printed; the count goes on beyond. */
#define REPLAY_MAX_REPORTS 40

typedef struct {
  void (*write)(const char *line); /* one line, without '\n' */
  uint32_t (*clock)(void);         /* a rising tick count, or NULL: no timing */
} replay_platform_t;

typedef struct {
  int scenarios;
  int calls[VEC_OP_COUNT];   /* calls replayed, per vec_op_t */
  int mismatches;            /* fields out of tolerance, plus setup failures */
  int samples[VEC_OP_COUNT]; /* entries of ticks[op] */
  uint32_t ticks[VEC_OP_COUNT][REPLAY_MAX_SAMPLES]; /* clock ticks per call */
} replay_result_t;

typedef struct {
  uint32_t min, median, max;
} replay_stats_t;

/* Runs every scenario of the table; prints each mismatch and a summary line
 * "replay: N scenarios, N steps, N boxes, N mismatches: PASS|FAIL" (the
 * paper table), "replay guard: N scenarios, N ticks, N observations,
 * N poses, N mismatches: PASS|FAIL" (the guard table). Returns 0 when
 * everything matched. */
int replay_run(const replay_platform_t *plat, const vec_table_t *table,
               replay_result_t *res);

/* Sorts v (n > 0) in place and reads min / median (lower middle) / max. */
replay_stats_t replay_stats(uint32_t *v, int n);

#endif /* NANONAV_REPLAY_H */
