/*
 * nanonav reactive planner (paper Section III-D, Algorithm 2).
 *
 * Turns the best bounding box of the latest camera frame into a forward speed
 * and a yaw rate that steer the drone towards its current waypoint while
 * turning away from the obstacle. The exact contract is the project's planner
 * specification; the points it decides where the paper is ambiguous are:
 *
 *  [decided] risk uses the inflated box width, xM - xm + 2 margin_px, not
 *            clipped to the image (contract revision 2: the paper's text
 *            reads the risk off the inflated box).
 *  [decided] L == R (a box centred on the image) steers towards the current
 *            target: left if the last psi_r >= 0, right otherwise.
 *  [decided] with no critical obstacle the raw repulsive velocity is 0, so the
 *            low-pass filter decays the memory of a past danger.
 *  [decided] the heading factor of the forward speed is 1 - |psi_r|/180, not
 *            the paper's |psi_r/180 - 1|, which is asymmetric left/right.
 *
 * Plain C99, float only (the STM32F405 FPU is single precision), O(1) per
 * call, no allocation, all state in the caller-owned planner_t. Every function
 * that takes input validates it and leaves the state unchanged on error.
 *
 * Frames: global x, y in metres; yaw in degrees, counter-clockwise positive
 * (stateEstimate.yaw); body x forward, y left; a positive yaw rate turns left.
 * Image x grows to the drone's right; boxes are (xm, ym) top-left and
 * (xM, yM) bottom-right, in pixels.
 */
#ifndef NANONAV_PLANNER_H
#define NANONAV_PLANNER_H

#include <stdint.h>

/* Waypoints a plan may hold. 16 keeps planner_t at 200 bytes of RAM and is
 * far more than a 7-minute flight visits. */
#define PLANNER_MAX_WAYPOINTS 16

/* Upper bounds of planner_config_check (see there). */
#define PLANNER_MAX_K_VEL 10
#define PLANNER_MAX_V 5
#define PLANNER_MAX_YAW_RATE 720

/* Status codes. */
#define PLANNER_OK 0
#define PLANNER_ERR_INVALID -1

/* planner_output_t.event */
#define PLANNER_EVENT_NONE 0
#define PLANNER_EVENT_WAYPOINT_REACHED 1
#define PLANNER_EVENT_FINAL_REACHED 2

typedef struct {
  float k_vel;         /* strength of the repulsive action (paper: 0.5 .. 2) */
  float alpha;         /* low-pass weight of a new safety factor, (0, 1] */
  float beta;          /* low-pass weight of a new repulsive velocity, (0, 1] */
  float v_max;         /* forward speed cap, m/s */
  float yaw_rate_max;  /* symmetric yaw-rate cap, deg/s */
  float dt;            /* s; turns a yaw offset (deg) into a yaw rate (deg/s) */
  float margin_px;     /* horizontal inflation of the box on each side, px */
  float risk_min;      /* box width / image width mapped to risk 0 */
  float risk_max;      /* box width / image width mapped to risk 1 */
  float target_radius; /* a waypoint counts as reached inside this radius, m */
} planner_config_t;

typedef struct {
  float v_forward; /* m/s along body x, in [0, v_max] */
  float yaw_rate;  /* deg/s, + turns left, in [-yaw_rate_max, yaw_rate_max] */
  float safety;    /* filtered safety factor S, in [0, 1] (1 = no danger) */
  float v_rep;     /* filtered repulsive velocity, + = turn left */
  float risk;      /* collision risk of the last observation, in [0, 1] */
  float psi_r;     /* bearing of the target in the body frame, deg */
  float psi_rep;   /* repulsive yaw, deg */
  int waypoint_index; /* the waypoint headed for (after this step's update) */
  int event;          /* PLANNER_EVENT_* raised by this step */
  int done;           /* 1 once the final waypoint was reached */
} planner_output_t;

typedef struct {
  planner_config_t cfg;
  float waypoints[2 * PLANNER_MAX_WAYPOINTS]; /* x0, y0, x1, y1, ... m */
  int waypoint_count; /* 0 = no plan: steps output zeros */
  int waypoint_index; /* the current target */
  int done;           /* 1 once the final waypoint was reached */
  float safety;       /* filter state S, starts at 1 */
  float v_rep;        /* filter state v_rep, starts at 0 */
  float risk;         /* risk of the last observation */
  float last_psi_r;   /* psi_r of the last step, breaks L == R ties */
} planner_t;

/* The paper's parameters (see the planner specification's table). */
void planner_config_default(planner_config_t *cfg);

/* PLANNER_OK if every parameter is finite and in its range, else an error. */
int planner_config_check(const planner_config_t *cfg);

/* Resets the filters and clears the plan. An invalid configuration is
 * replaced by the defaults so the planner is never left undefined. */
void planner_init(planner_t *p, const planner_config_t *cfg);

/* Replaces the configuration, keeping the plan and the filter state.
 * Returns PLANNER_ERR_INVALID and changes nothing if cfg is invalid. */
int planner_set_config(planner_t *p, const planner_config_t *cfg);

/* xy = x0, y0, x1, y1, ... (count points, 1 .. PLANNER_MAX_WAYPOINTS, all
 * finite). Restarts the mission at the first waypoint; the filters keep
 * their state. Returns PLANNER_OK or PLANNER_ERR_INVALID (nothing changed). */
int planner_set_waypoints(planner_t *p, const float *xy, int count);

/* Forgets past observations: S = 1, v_rep = 0, risk = 0 (as at init). The
 * state machine calls it when the planner takes over, so frames seen on the
 * ground or while hovering do not steer the first metres. */
void planner_reset_filters(planner_t *p);

/* A processed frame with no obstacle. */
void planner_observe_none(planner_t *p);

/* A processed frame whose best detection is this box (any class).
 * Returns PLANNER_ERR_INVALID, changing nothing, for a non-finite value,
 * xM < xm, yM < ym or img_width <= 0. */
int planner_observe_box(planner_t *p, float xm, float ym, float xM, float yM,
                        float img_width);

/* One control tick at the estimated pose (x, y in m, yaw in deg). Fills out;
 * a non-finite pose outputs zeros (v = 0, yaw rate = 0), changes nothing
 * and returns PLANNER_ERR_INVALID. */
int planner_step(planner_t *p, float x, float y, float yaw_deg,
                 planner_output_t *out);

#endif /* NANONAV_PLANNER_H */
