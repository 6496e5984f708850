/*
 * A representative guard-mode workload, for timing: a drone flying past four
 * remembered obstacles, the target's bearing blocked most of the way, with a
 * frame every fifth tick (an obstacle's box, or now and then an empty frame)
 * and a pose recorded every tick, as the state machine calls the planner.
 * It runs on the target (timed) and on the host under the sanitizers.
 */
#ifndef NANONAV_WORKLOAD_H
#define NANONAV_WORKLOAD_H

#include <stdint.h>

#include "replay.h"

/* Obstacles remembered all the way (at most PLANNER_MEMORY_SLOTS). */
#define WORKLOAD_OBSTACLES 4
#define WORKLOAD_TICKS 400
#define WORKLOAD_FRAME_EVERY 5
#define WORKLOAD_FRAMES (WORKLOAD_TICKS / WORKLOAD_FRAME_EVERY)

typedef struct {
  int ticks;
  int observations;
  int failures;      /* an error status, a non-finite output, a lost disc */
  int fewest_discs;  /* active discs at the emptiest tick */
  uint32_t tick_ticks[WORKLOAD_TICKS];      /* clock ticks per planner_tick */
  uint32_t observe_ticks[WORKLOAD_FRAMES];  /* ... per planner_observe */
  uint32_t pose_ticks[WORKLOAD_TICKS];      /* ... per planner_record_pose */
} workload_result_t;

/* Runs the workload (timing with plat->clock if set) and prints
 * "workload guard: N ticks, N observations, N discs at the fewest,
 * N failures: PASS|FAIL". Returns 0 on PASS. */
int workload_run(const replay_platform_t *plat, workload_result_t *res);

#endif /* NANONAV_WORKLOAD_H */
