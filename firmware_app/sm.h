/*
 * nanonav onboard state machine (paper Section III-A), synchronised with the
 * OCU, which is its master: the OCU commands, the drone reports.
 *
 *   ground --takeoff--> (climb) --height reached--> hovering --start--> ready
 *   hovering/ready/climb --stop--> stopping --landed--> ground
 *   any --emergency--> ground, motors off at once
 *
 * The state machine owns the planner and the uplink decoding, so that the
 * firmware, the tests and the simulator run the same logic: app_main.c only
 * moves packets, reads the estimate and applies the setpoint that sm_step()
 * passes out. Pure code: time (ms, wrapping uint32) and inputs are passed in.
 *
 * Failsafes (times configurable):
 *  - no DETECTION for perception_timeout_ms while ready: hold position (the
 *    planner must not fly blind); it resumes after resume_frames DETECTIONs
 *    of new frames, which the planner's filters take in while it holds, so
 *    that it does not fly on the first, already old, view of an obstacle it
 *    has come close to.
 *  - no uplink from the mission master for link_timeout_ms while airborne:
 *    land. Only what the master's mission consists of counts as link: an
 *    accepted command or a resend of the last accepted one (the OCU's
 *    keep-alive), a DETECTION of a newer frame than the last, a waypoint chunk
 *    that is taken. A refused command, a refused or absurd plan, a stale
 *    detection and a malformed packet do not: a stray sender cannot keep a
 *    drone whose OCU died in the air.
 *  - the firmware's supervisor tumbled, crashed or locked while airborne
 *    (sm_set_checks): motors off, ground, SM_EVENT_CRASHED.
 * Pre-flight (sm_set_checks): a TAKEOFF is refused without a position source
 * or with the supervisor in a fault state; an accepted one first asks for an
 * estimator reset (sm_output_t.reset_estimator) and climbs only once the
 * estimator has settled, or gives up after preflight_timeout_ms.
 * Times are the caller's clock; a packet stamped a little after the tick that
 * reads it (the firmware task ran late) counts as 0 ms old, never as 49 days.
 * A command that is not valid in the current state is refused: nothing
 * changes, and STATE reports SM_RESULT_REFUSED_STATE for its sequence number.
 */
#ifndef NANONAV_SM_H
#define NANONAV_SM_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#include "nav_protocol.h"
#include "planner.h"

/* The states the OCU and the drone share, numbered as on the wire. */
typedef enum {
  SM_STATE_GROUND = 0,   /* on the ground (climbing: still ground, AIRBORNE flag) */
  SM_STATE_HOVERING = 1, /* at the nominal height, holding, waiting for start */
  SM_STATE_READY = 2,    /* the planner drives towards the waypoints */
  SM_STATE_STOPPING = 3  /* landing */
} sm_state_t;

/* What app_main.c must command on this tick. */
typedef enum {
  SM_SETPOINT_NONE = 0,       /* send nothing: the commander is given back */
  SM_SETPOINT_CLIMB = 1,      /* position (x, y, z, yaw), z ramping up */
  SM_SETPOINT_HOLD = 2,       /* position (x, y, z, yaw) */
  SM_SETPOINT_VELOCITY = 3,   /* body velocity (vx, vy), yaw rate, height z */
  SM_SETPOINT_LAND = 4,       /* position (x, y, z, yaw), z ramping down */
  SM_SETPOINT_MOTORS_OFF = 5  /* stop the motors (release_ms after a flight) */
} sm_setpoint_kind_t;

/* Events, reported in STATE (the latest one and a running count). */
typedef enum {
  SM_EVENT_NONE = 0,
  SM_EVENT_COMMAND_ACCEPTED = 1,
  SM_EVENT_COMMAND_REFUSED = 2,
  SM_EVENT_HOVERING = 3,          /* takeoff height reached */
  SM_EVENT_WAYPOINT_REACHED = 4,  /* an intermediate waypoint */
  SM_EVENT_FINAL_REACHED = 5,     /* the last waypoint: holding on it */
  SM_EVENT_LANDED = 6,
  SM_EVENT_PERCEPTION_LOST = 7,   /* failsafe: holding position */
  SM_EVENT_PERCEPTION_RESUMED = 8,
  SM_EVENT_LINK_LOST = 9,         /* failsafe: landing */
  SM_EVENT_EMERGENCY_STOP = 10,
  SM_EVENT_PLAN_LOADED = 11,      /* all chunks of a plan arrived */
  SM_EVENT_PLAN_REFUSED = 12,     /* a plan too long, or sent while ready */
  SM_EVENT_PREFLIGHT_FAILED = 13, /* the estimator did not settle: no takeoff */
  SM_EVENT_CRASHED = 14,          /* supervisor fault in flight: motors off */
  SM_EVENT_PLAN_OUT_OF_AREA = 15  /* a waypoint beyond flight_area_m: refused */
} sm_event_t;

/* STATE.last_cmd_result */
typedef enum {
  SM_RESULT_NONE = 0,           /* no command seen yet */
  SM_RESULT_ACCEPTED = 1,
  SM_RESULT_REFUSED_STATE = 2,  /* not valid in the current state */
  SM_RESULT_REFUSED_NO_PLAN = 3,/* start without a loaded plan */
  SM_RESULT_REFUSED_ARG = 4,    /* takeoff height out of range */
  SM_RESULT_REFUSED_PREFLIGHT = 5 /* takeoff: no position source, or the
                                     supervisor is locked, tumbled or crashed */
} sm_result_t;

/* Status codes of sm_config_check. */
#define SM_OK 0
#define SM_ERR_INVALID -1

/* STATE.flags bits */
#define SM_FLAG_AIRBORNE 1        /* motors running, off the ground */
#define SM_FLAG_PERCEPTION_HOLD 2 /* holding: no detection for too long */
#define SM_FLAG_PLAN_DONE 4       /* final waypoint reached */
#define SM_FLAG_EMERGENCY 8       /* emergency stop latched until takeoff */
#define SM_FLAG_PREFLIGHT 16      /* takeoff accepted, the estimator settling */
#define SM_FLAG_CRASHED 32        /* the last flight ended in a supervisor fault */
#define SM_FLAG_CAN_TAKE_OFF 64   /* a position source, a healthy supervisor */

/* sm_set_checks bits: what the firmware around the app reports each tick. */
#define SM_CHECK_POSITIONING 1 /* a position source: Flow deck, external pose */
#define SM_CHECK_ESTIMATOR 2   /* the estimator's position variance has settled */
#define SM_CHECK_SUPERVISOR 4  /* the supervisor is not locked, tumbled, crashed */
#define SM_CHECKS_ALL 7

typedef struct {
  float takeoff_height;       /* nominal flight height, m (0.3) */
  float climb_rate;           /* z ramp speed of the takeoff, m/s */
  float land_rate;            /* z ramp speed of the landing, m/s */
  float height_tolerance;     /* |z - height| counting as reached, m */
  float landed_height;        /* an estimate below this is on the ground, m */
  uint32_t perception_timeout_ms; /* ready, no DETECTION: hold (500) */
  uint32_t link_timeout_ms;       /* airborne, no uplink: land (3000) */
  uint32_t land_settle_ms;    /* after the landing ramp reached the floor, the
                                 longest wait for the estimate to agree before
                                 the motors stop anyway */
  uint32_t state_period_ms;   /* STATE heartbeat even without a change */
  uint32_t preflight_timeout_ms; /* longest wait for the estimator (3000) */
  uint32_t release_ms;        /* motors off this long after a flight ends,
                                 then the commander is given back (500) */
  float flight_area_m;        /* waypoints within |x|, |y| <= this of the
                                 takeoff point, m (50; 1 .. 1000) */
  uint32_t resume_frames;     /* DETECTIONs that end a perception hold (3; 1 .. 100) */
} sm_config_t;

typedef struct {
  float x, y, z; /* onboard estimate, m */
  float yaw_deg; /* deg */
} sm_pose_t;

typedef struct {
  sm_setpoint_kind_t setpoint;
  float x, y, z, yaw_deg; /* position setpoints; z is the height for all kinds */
  float vx, vy, yaw_rate; /* VELOCITY: body frame, m/s and deg/s (+ = left) */
  planner_output_t plan;  /* this tick's planner output (zeros unless READY) */
  bool send_state;        /* something changed, or the heartbeat is due */
  bool reset_estimator;   /* reset the state estimator now (pre-flight) */
  bool emergency;         /* an emergency stop is latched: lock the motors */
} sm_output_t;

/* Up to three packets a tick (see sm_downlink). */
#define SM_MAX_DOWNLINK 3
/* Downlink periods, ms: what the OCU uses (a pose for its logs and plots,
 * the planner's output for its logs) at a fraction of the 10 ms tick, so
 * that the app's ~80 packets/s leave room in the CRTP queue for the log and
 * param traffic of cfclient. */
#define SM_POSE_PERIOD_MS 20
#define SM_PLAN_PERIOD_MS 40       /* while the planner drives */
#define SM_PLAN_IDLE_PERIOD_MS 100 /* otherwise */

typedef struct {
  int count;
  uint8_t len[3];      /* SM_MAX_DOWNLINK */
  uint8_t data[3][30]; /* SM_MAX_DOWNLINK x NAV_MTU */
} sm_downlink_t;

typedef struct {
  sm_config_t cfg;
  planner_t planner;
  sm_state_t state;
  bool climbing;        /* takeoff in progress (state is still GROUND) */
  bool airborne;        /* motors running */
  bool emergency;       /* latched until the next takeoff */
  bool perception_hold; /* ready, holding for lack of detections */
  bool has_flown;       /* a takeoff climbed since boot */
  bool have_cmd;        /* last_cmd_seq is valid */
  bool state_dirty;     /* STATE must go out on the next step */
  bool preflight;       /* takeoff accepted, waiting for the estimator */
  bool reset_sent;      /* the pre-flight estimator reset went out */
  bool crashed;         /* the last flight ended in a supervisor fault */
  bool have_frame;      /* last_frame_seq is valid (this flight) */
  uint8_t resume_count; /* DETECTIONs since the perception hold began */
  uint8_t checks;       /* SM_CHECK_* bits of the last sm_set_checks */
  uint8_t last_event;
  uint8_t last_cmd_result;
  uint16_t last_cmd_seq;
  uint16_t event_count;
  uint16_t rx_errors;
  uint32_t last_uplink_ms;     /* the master's last packet that counts as link */
  uint32_t last_detection_ms;  /* any valid DETECTION */
  uint32_t last_state_ms;      /* the last STATE heartbeat */
  uint32_t last_plan_ms;       /* the last PLAN telemetry */
  uint32_t last_pose_ms;       /* the last POSE telemetry */
  uint32_t phase_start_ms;     /* start of the pre-flight, climb or landing */
  uint32_t ground_since_ms;    /* when the last flight ended */
  uint32_t last_frame_seq;     /* the last frame observed */
  uint32_t level_since_ms;     /* when this flight's climb reached its height */
  bool clock_started;          /* the times above are valid */
  bool downlink_started;       /* last_pose_ms and last_plan_ms are valid */
  float target_height;         /* height of this flight, m */
  float ramp_z;                /* start height of the current ramp, m */
  sm_pose_t hold;              /* where HOLD, CLIMB and LAND keep x, y, yaw */
  sm_pose_t last_pose;         /* the last finite estimate */
  /* Plan upload in progress (chunks of plan_rx_id). */
  uint8_t plan_id;             /* id of the loaded plan */
  uint8_t plan_rx_id;
  uint8_t plan_rx_total;
  uint16_t plan_rx_mask;       /* bit i: waypoint i received */
  bool plan_loaded;            /* plan_id names the planner's plan */
  float plan_rx_xy[2 * PLANNER_MAX_WAYPOINTS];
} sm_t;

void sm_config_default(sm_config_t *cfg);

/* SM_OK, or SM_ERR_INVALID if a field is non-finite or out of range. */
int sm_config_check(const sm_config_t *cfg);

/* Ground, no plan. An invalid sm configuration is replaced by the defaults;
 * pcfg may be NULL for the planner's defaults. */
void sm_init(sm_t *sm, const sm_config_t *cfg, const planner_config_t *pcfg);

/* The firmware's pre-flight and in-flight checks (SM_CHECK_* bits), read by
 * the next sm_step and by TAKEOFF. sm_init starts with SM_CHECKS_ALL, for a
 * caller with no firmware around it (the kinematic simulator). */
void sm_set_checks(sm_t *sm, uint8_t checks);

/* Feeds one uplink app-channel packet received at now_ms. Returns NAV_OK, or
 * a NAV_ERR_* code for a malformed packet, which changes nothing but the
 * rx_errors count. Refused commands return NAV_OK: the refusal is reported
 * in STATE. */
int sm_handle_packet(sm_t *sm, uint32_t now_ms, const uint8_t *buf, size_t len);

/* One control tick (every 10 ms) at the onboard estimate; a non-finite pose
 * is treated as the last good one would be: the drone holds, or lands. */
void sm_step(sm_t *sm, uint32_t now_ms, const sm_pose_t *pose, sm_output_t *out);

/* The STATE message describing the machine now. */
void sm_state_message(const sm_t *sm, uint32_t now_ms, nav_state_t *msg);

/* The PLAN message for a step's output. */
void sm_plan_message(const sm_t *sm, uint32_t now_ms, const sm_output_t *out,
                     nav_plan_t *msg);

/* The downlink packets of one tick, in send order: STATE when
 * out->send_state, POSE every SM_POSE_PERIOD_MS (but for a non-finite
 * estimate), PLAN every SM_PLAN_PERIOD_MS while the planner drives, else
 * every SM_PLAN_IDLE_PERIOD_MS. The
 * firmware and the simulator both send exactly these. Returns the count. */
int sm_downlink(sm_t *sm, uint32_t now_ms, const sm_pose_t *pose,
                const sm_output_t *out, sm_downlink_t *dl);

#endif /* NANONAV_SM_H */
