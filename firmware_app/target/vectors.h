/*
 * The planner vectors as a C table. gen_vectors.py writes the data (into
 * build/gen/planner_vectors.c) from the shared planner_vectors.json; this
 * header is the layout both sides agree on.
 */
#ifndef NANONAV_VECTORS_H
#define NANONAV_VECTORS_H

#include <stdint.h>

#include "planner.h"

typedef enum {
  VEC_OP_NONE = 0, /* planner_observe_none */
  VEC_OP_BOX = 1,  /* planner_observe_box(args[0..4]) */
  VEC_OP_STEP = 2  /* planner_step(args[0..2]), then compare with expect */
} vec_op_t;

typedef struct {
  vec_op_t op;
  float args[5];           /* BOX: xm, ym, xM, yM, img_width; STEP: x, y, yaw_deg */
  planner_output_t expect; /* STEP only */
} vec_call_t;

typedef struct {
  planner_config_t config; /* the fields named in cfg_mask; the rest unused */
  uint32_t cfg_mask;       /* bit i: field i of VEC_CONFIG_FIELDS is given */
  const float *waypoints;  /* x0, y0, x1, y1, ... */
  int waypoint_count;      /* points, 0 = no planner_set_waypoints call */
  const vec_call_t *calls;
  int call_count;
} vec_scenario_t;

/* Bit order of vec_scenario_t.cfg_mask (gen_vectors.py uses the same list). */
#define VEC_CONFIG_FIELDS(X) \
  X(k_vel) X(alpha) X(beta) X(v_max) X(yaw_rate_max) X(dt) X(margin_px) \
  X(risk_min) X(risk_max) X(target_radius)

extern const vec_scenario_t vec_scenarios[];
extern const int vec_scenario_count;

#endif /* NANONAV_VECTORS_H */
