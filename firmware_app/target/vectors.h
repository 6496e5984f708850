/*
 * The planner vectors as C tables. gen_vectors.py writes the data (into
 * build/gen/<name>_vectors.c) from a vectors JSON file: the shared
 * planner_vectors.json of the paper mode, and guard_vectors.json of the
 * guard mode; this header is the layout both sides agree on.
 */
#ifndef NANONAV_VECTORS_H
#define NANONAV_VECTORS_H

#include <stdint.h>

#include "planner.h"

typedef enum {
  VEC_OP_NONE = 0,    /* planner_observe_none */
  VEC_OP_BOX = 1,     /* planner_observe_box(args[0..4]) */
  VEC_OP_STEP = 2,    /* planner_step(args[0..2]), then compare with expect */
  VEC_OP_POSE = 3,    /* planner_record_pose(t_ms, args[0..2]) */
  VEC_OP_OBSERVE = 4, /* planner_observe(cls, args[0..6], t_ms): compare rc */
  VEC_OP_TICK = 5,    /* planner_tick(t_ms, args[0..2]): compare rc, expect */
  VEC_OP_COUNT
} vec_op_t;

typedef struct {
  vec_op_t op;
  int32_t cls;  /* OBSERVE: the class, or PLANNER_CLASS_NONE */
  uint32_t t_ms; /* POSE, TICK: now_ms; OBSERVE: capture_ms */
  int32_t rc;   /* OBSERVE, TICK: the expected status */
  /* BOX: xm, ym, xM, yM, img_width; OBSERVE: xm, ym, xM, yM, img_w, img_h, score;
   * STEP, POSE, TICK: x, y, yaw_deg */
  float args[7];
  planner_output_t expect; /* STEP, TICK */
  /* After the call, when check_discs: the active discs in slot order,
   * x, y, radius each. */
  const float *discs;
  int32_t disc_count;
  int32_t check_discs;
} vec_call_t;

typedef struct {
  planner_config_t config; /* the fields named in cfg_mask; the rest unused */
  uint32_t cfg_mask;       /* bit i: field i of VEC_CONFIG_FIELDS is given */
  const float *waypoints;  /* x0, y0, x1, y1, ... */
  int waypoint_count;      /* points, 0 = no planner_set_waypoints call */
  const vec_call_t *calls;
  int call_count;
} vec_scenario_t;

typedef struct {
  const char *name; /* "paper", "guard": the summary line's label */
  const vec_scenario_t *scenarios;
  int count;
} vec_table_t;

/* Bit order of vec_scenario_t.cfg_mask, the order of planner_config_t
 * (gen_vectors.py has the same list). X: a scalar field, A: an array of
 * floats and its length. */
#define VEC_CONFIG_FIELDS(X, A) \
  X(k_vel) X(alpha) X(beta) X(v_max) X(yaw_rate_max) X(dt) X(margin_px) \
  X(risk_min) X(risk_max) X(target_radius) X(mode) X(focal_px) \
  A(class_width, PLANNER_CLASSES) A(class_depth, PLANNER_CLASSES) \
  A(class_height, PLANNER_CLASSES) X(clearance_m) X(gate_m) \
  X(k_stop) X(memory_ms) X(release_ms) X(forget_frames) X(new_score) X(fence_x_min) \
  X(fence_x_max) X(fence_y_min) X(fence_y_max) X(fence_m) \
  A(keepout, 4 * PLANNER_KEEPOUTS)

extern const vec_table_t vec_table_paper;
extern const vec_table_t vec_table_guard;

#endif /* NANONAV_VECTORS_H */
