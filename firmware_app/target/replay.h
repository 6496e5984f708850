/*
 * Replays the shared planner vectors (vectors.h) through planner.c and
 * compares every expected field. The same file runs on the emulated
 * STM32F405 (target_main.c) and on the host under the sanitizers
 * (host_main.c); each supplies the two platform hooks below.
 */
#ifndef NANONAV_REPLAY_H
#define NANONAV_REPLAY_H

#include <stdint.h>

#include "vectors.h"

/* Samples kept per measured call; later calls are checked but not timed. */
#define REPLAY_MAX_SAMPLES 1024
/* Mismatch lines printed; the count goes on beyond. */
#define REPLAY_MAX_REPORTS 40

typedef struct {
  void (*write)(const char *line); /* one line, without '\n' */
  uint32_t (*clock)(void);         /* a rising tick count, or NULL: no timing */
} replay_platform_t;

typedef struct {
  int scenarios;
  int steps;
  int boxes;
  int mismatches;        /* fields out of tolerance, plus setup failures */
  int step_samples;      /* entries of step_ticks */
  int box_samples;       /* entries of box_ticks */
  uint32_t step_ticks[REPLAY_MAX_SAMPLES]; /* clock ticks per planner_step */
  uint32_t box_ticks[REPLAY_MAX_SAMPLES];  /* ... per planner_observe_box */
} replay_result_t;

typedef struct {
  uint32_t min, median, max;
} replay_stats_t;

/* Runs every scenario; prints each mismatch and a summary line
 * "replay: N scenarios, N steps, N boxes, N mismatches: PASS|FAIL".
 * Returns 0 when everything matched. */
int replay_run(const replay_platform_t *plat, replay_result_t *res);

/* Sorts v (n > 0) in place and reads min / median (lower middle) / max. */
replay_stats_t replay_stats(uint32_t *v, int n);

#endif /* NANONAV_REPLAY_H */
