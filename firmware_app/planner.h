/*
 * nanonav reactive planner, in two modes (planner_config_t.mode).
 *
 * PLANNER_MODE_PAPER (paper Section III-D, Algorithm 2) turns the best
 * bounding box of the latest camera frame into a forward speed and a yaw rate
 * that steer the drone towards its current waypoint while turning away from
 * the obstacle. The exact contract is the project's planner specification;
 * the points it decides where the paper is ambiguous are:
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
 * PLANNER_MODE_GUARD places each detected obstacle in the world and steers
 * round the remembered ones by geometry. Its choices:
 *
 *  [guard] range from the box: focal_px x the class's known height / box
 *          height in px (a box's width changes with the obstacle's rotation
 *          and when two obstacles make one box; its height does not); from
 *          the width instead when the box touches the image's top or bottom,
 *          and the smaller of the two when it touches both the top or bottom
 *          and a side (a top or bottom within 4 px of the border counts as
 *          cut: a detector's edges are a few px off). Either is a depth along the
 *          camera's axis, which a pinhole camera sizes things by: the range is it over cos of the
 *          bearing of the box's centre (30 deg off the axis, 15 % further).
 *          A box cut by one side edge is centred from its visible edge and
 *          the class's angular half-width. A box cut by a side and by the top
 *          or bottom ranges nothing well (the drone is beside or close to
 *          the obstacle): it keeps a disc it matches alive, where it is;
 *          unmatched, it places a new one only if it fills the view (cut by
 *          both sides: something is right in front), not from beside. For
 *          this a box cut at the top or bottom, ranged by its width, counts
 *          as cut by a side within 8 px of it: a detector's edges are a few
 *          px off, and a sliver of an obstacle cut by the border, taken for
 *          its whole width, was ranged 1-2 m too far (with 3 px of jitter
 *          such discs closed both ways round a pair of obstacles). A box in
 *          full view narrower than half what the class's narrowest side
 *          makes at the depth its height gives (its height in px x that
 *          side / the class's height) is a sliver of an obstacle mostly
 *          hidden behind another, its centre not the obstacle's (a disc so
 *          placed lay 0.6 m off and closed the way round a row): it also
 *          only keeps a disc it matches alive.
 *  [guard] the obstacle is a disc: centre range + (width + depth) / pi
 *          along the box's bearing (the box ranges the nearest edge; the
 *          centre lies half the depth beyond it face-on, half the diagonal
 *          corner-on, (width + depth) / pi on average over the rotations),
 *          radius half the footprint's diagonal. For a class wider than
 *          deep (the large) and a box touching neither side and as wide as
 *          the class face-on (its edges at least 0.9 x the width apart at
 *          the nearest edge's depth), the centre lies no farther beyond
 *          than keeps those two edge points inside the radius: face-on,
 *          its front corners are there, and (width + depth) / pi behind
 *          they stuck out of the disc by 0.13 m; a box too wide for that is
 *          two obstacles side by side, placed as above. Placed from the
 *          pose at the frame's capture time (capture_ms, the drone's clock:
 *          the caller subtracts the frame's age), interpolated in a short
 *          pose history (planner_record_pose) - latency compensation.
 *  [guard] a memory of PLANNER_MEMORY_SLOTS discs: a detection within
 *          0.3 m + 0.15 x range of a disc's centre refines it (half-way), else
 *          takes a free slot or the one seen least recently. Only a box
 *          scoring new_score (0.6) or more places a new disc; one below it
 *          (but above the detector's threshold, which the OCU applies) only
 *          refines a disc it matches and keeps it alive: the learned
 *          detector's false alarms on furniture score low (in benchmark
 *          flights 45 % of its boxes at 0.5-0.6 were on nothing, 24 % at
 *          0.6-0.7, 3 % above), and each had taken a slot and blocked a way.
 *          A disc is of the class of its most confident box in full view
 *          (touching no border of the image); any other box that refines it
 *          is placed as the disc's class. A detector calls a large seen up
 *          close and cut by the image's edge a cube, and a cube up close a
 *          large (placed as a large, a cube's box lands 0.2-0.5 m off), so
 *          a cut box sets no class; of two boxes in full view the more
 *          confident one names it. A disc whose centre falls
 *          inside the radius of the one just refined or added is the same
 *          obstacle placed twice: the one of the two farther from the drone
 *          is dropped (the nearer is the one to steer round; a misranged
 *          box had pushed the disc in front of the drone behind it, and the
 *          drone flew into the obstacle). A disc is
 *          forgotten memory_ms (15 s) after it was last seen (4 s forgot
 *          obstacles beside a drone that had turned away from them), or after
 *          forget_frames frames with no obstacle at all while it stood well
 *          inside the view (a false alarm); a frame reports only its best box,
 *          so a box elsewhere says nothing of the other discs.
 *  [guard] steering: each disc within reach (its surface no farther than the
 *          target + gate_m) blocks the headings within asin((r + clearance_m)
 *          / distance) of its bearing, a half-plane and more once the drone
 *          is inside that inflated disc. The heading is the target's bearing
 *          swept past every blocked interval on one side. A target inside an
 *          inflated disc shrinks that disc to 5 cm short of the target, so
 *          a waypoint just behind an obstacle is still reached.
 *  [guard] side commitment: the side with the smaller sweep is chosen when
 *          the target's bearing first becomes blocked, and kept (ties go
 *          left) until the bearing has been free for release_ms, or until the
 *          kept side needs 90 deg more sweep than the other. Blocked all round
 *          (overlapping discs), the heading points away from the nearest disc.
 *  [guard] the fence (optional, off by default): the flight area as a
 *          rectangle, the room the operator knows. Each wall nearer than
 *          min(fence_m, distance to target) blocks, as a disc does, the
 *          headings that would reach it within that look-ahead: an interval
 *          of acos(distance / look-ahead) about its outward normal (a
 *          half-plane and more once outside). The look-ahead never exceeds
 *          the target's distance, so the straight line to a target inside
 *          the area is never blocked; a target outside it turns the fence
 *          off for that leg. Without it the sweep round a row of false
 *          alarms along a wall can lead through the wall.
 *  [guard] keep-outs (optional, none by default): up to PLANNER_KEEPOUTS
 *          axis-aligned boxes the operator knows, such as the furniture
 *          along the walls, which the detector is not trained to report.
 *          Each is the half-plane that touches it at its point nearest the
 *          drone (it holds the whole box, so this errs on the safe side) and
 *          blocks headings as a wall of the fence does; from inside one, the
 *          half-plane of its nearest side, so the way out is free. A target
 *          inside a box turns that box off for the leg. Without them a
 *          detour round an obstacle leads into a desk the detector does not
 *          see. A box placed 0.1 m or more inside a keep-out, or beyond the
 *          fence, is not remembered: it is the furniture (or the wall), which
 *          the detector takes for an obstacle now and then, and such
 *          phantoms took the memory's slots from the real obstacles. A real
 *          obstacle stands clear of the furniture, its centre outside the
 *          keep-out (grown by 0.2 m); placed that deep it is misplaced by
 *          0.15 m or more, and the keep-out covers most of it even so.
 *  [guard] speed: min(v_max, distance to target) x max(0, cos(heading
 *          error))^2 (squared: the yaw rate is capped, so the drone turns
 *          most of the way before it speeds up, rather than skid into the
 *          side of a disc it is turning from), and at most k_stop x the free
 *          run along the current heading to 0.1 m short of a disc's own
 *          radius (the drone's size and a margin; never past its inflated
 *          radius, so a target inside that is still reached), of the fence
 *          or of a keep-out's half-plane. A disc filling the view puts the
 *          heading beyond 90 deg: the drone turns in place towards the free
 *          side, no dead end. Yaw rate: heading error / dt, capped, as in the
 *          paper mode.
 *  [guard] outputs: risk 0 .. 1 as the nearest disc's surface comes from
 *          2.5 m to 0.5 m, safety = 1 - risk, v_rep = the committed side
 *          (+1 left, -1 right, 0 none), psi_rep = heading - target bearing.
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

/* planner_config_t.mode */
#define PLANNER_MODE_PAPER 0
#define PLANNER_MODE_GUARD 1

/* Obstacle classes (the protocol's numbering) and "no obstacle". */
#define PLANNER_CLASSES 4
#define PLANNER_CLASS_NONE 255

/* Guard mode: remembered obstacles, and poses kept for latency compensation
 * (one every PLANNER_HISTORY_PERIOD_MS: 16 x 40 ms covers 0.64 s, the RAW
 * stream's capture-to-command delay with room to spare). */
#define PLANNER_MEMORY_SLOTS 6
/* Guard mode: known keep-out boxes (the room's furniture, the operator's). */
#define PLANNER_KEEPOUTS 8
#define PLANNER_HISTORY 16
#define PLANNER_HISTORY_PERIOD_MS 40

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
  /* Guard mode only (the paper mode ignores them). */
  int32_t mode;        /* PLANNER_MODE_* */
  float focal_px;      /* the camera's focal length, px (AI-deck: 170.7) */
  float class_width[PLANNER_CLASSES];  /* m, across the image */
  float class_depth[PLANNER_CLASSES];  /* m, along the line of sight */
  float class_height[PLANNER_CLASSES]; /* m */
  float clearance_m;   /* the drone's radius + a margin, m */
  float gate_m;        /* discs beyond the target + this are ignored, m */
  float k_stop;        /* 1/s: speed cap per metre of free run */
  uint32_t memory_ms;  /* a disc not seen for this long is forgotten */
  uint32_t release_ms; /* the target's bearing free this long releases the side */
  uint32_t forget_frames; /* empty frames with a disc in view that drop it */
  float new_score;     /* a box scoring less places no new disc, [0, 1] */
  /* The flight area, world frame, m: a heading that would leave it within
   * fence_m is blocked as a disc's are. fence_x_min >= fence_x_max: none. */
  float fence_x_min, fence_x_max, fence_y_min, fence_y_max;
  float fence_m;
  /* Known keep-out boxes, world frame, m, axis-aligned: x_min, x_max, y_min,
   * y_max per box; a box with x_min >= x_max or y_min >= y_max is unused
   * (the default). Headings that would reach one within fence_m are blocked
   * as the fence's are. */
  float keepout[4 * PLANNER_KEEPOUTS];
} planner_config_t;

typedef struct {
  float x, y;       /* m, world */
  float radius;     /* m */
  float score;      /* of the box in full view that set its class; 0: none */
  uint32_t seen_ms; /* the capture time of its last detection */
  uint8_t active;
  uint8_t misses;   /* empty frames while in view, since last seen */
  uint8_t cls;
} planner_disc_t;

typedef struct {
  uint32_t t_ms;
  float x, y, yaw_deg;
} planner_pose_t;

typedef struct {
  planner_disc_t discs[PLANNER_MEMORY_SLOTS];
  planner_pose_t history[PLANNER_HISTORY]; /* a ring, newest at head - 1 */
  uint8_t history_head;
  uint8_t history_count;
  int8_t side;          /* committed side: +1 left, -1 right, 0 none */
  uint8_t have_free;    /* free_since_ms is valid */
  uint32_t free_since_ms; /* since when the target's bearing is free */
} planner_guard_t;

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
  planner_guard_t guard; /* guard mode's memory (unused in paper mode) */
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

/* Forgets past observations: S = 1, v_rep = 0, risk = 0 (as at init), and
 * in guard mode the remembered obstacles, the committed side and the pose
 * history. The state machine calls it when the planner takes over, so frames
 * seen on the ground or while hovering do not steer the first metres. */
void planner_reset_filters(planner_t *p);

/* A processed frame with no obstacle. */
void planner_observe_none(planner_t *p);

/* A processed frame whose best detection is this box (any class).
 * Returns PLANNER_ERR_INVALID, changing nothing, for a non-finite value,
 * xM < xm, yM < ym or img_width < 1 px. */
int planner_observe_box(planner_t *p, float xm, float ym, float xM, float yM,
                        float img_width);

/* One control tick at the estimated pose (x, y in m, yaw in deg). Fills out;
 * a non-finite pose outputs zeros (v = 0, yaw rate = 0), changes nothing
 * and returns PLANNER_ERR_INVALID. */
int planner_step(planner_t *p, float x, float y, float yaw_deg,
                 planner_output_t *out);

/* The calls the state machine makes, in either mode. */

/* A processed frame: cls PLANNER_CLASS_NONE (the box and score are ignored)
 * or 0 .. PLANNER_CLASSES - 1 with its box; img_w, img_h the image size, px;
 * score the detector's, in [0, 1] (the guard's new_score reads it); capture_ms
 * the frame's capture time on the drone's clock. The paper mode calls
 * planner_observe_none or planner_observe_box. Returns PLANNER_ERR_INVALID,
 * changing nothing, for an unknown class, a non-finite value, an inverted
 * box, an image under 1 px or a score outside [0, 1]. */
int planner_observe(planner_t *p, int cls, float xm, float ym, float xM,
                    float yM, float img_w, float img_h, float score,
                    uint32_t capture_ms);

/* 1 when a box touches none of the image's borders as the guard counts them
 * (a side within 0.5 px, the top or bottom within 4 px), else 0. Such a box
 * is ranged by its height and centred on itself, and a camera below the
 * flight height sizes it as well as one at it (a pinhole sizes a vertical
 * edge by its depth alone): the state machine hands the guard the boxes of
 * its climb only when they are in full view. */
int planner_box_in_full_view(float xm, float ym, float xM, float yM, float img_w,
                             float img_h);

/* Keeps the pose estimate at now_ms for latency compensation, at most one
 * every PLANNER_HISTORY_PERIOD_MS; a non-finite pose is ignored. Call it
 * every tick, flying or not (cheap in both modes). */
void planner_record_pose(planner_t *p, uint32_t now_ms, float x, float y,
                         float yaw_deg);

/* One control tick at now_ms: planner_step in paper mode, the guard's step
 * (same outputs, same waypoint logic) in guard mode. */
int planner_tick(planner_t *p, uint32_t now_ms, float x, float y,
                 float yaw_deg, planner_output_t *out);

#endif /* NANONAV_PLANNER_H */
