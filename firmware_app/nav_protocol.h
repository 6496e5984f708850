/*
 * nanonav app-channel protocol between the OCU (laptop) and the drone.
 *
 * Every message fits one app-channel packet (APPCHANNEL_MTU = 30 bytes),
 * little-endian and packed, and starts with two bytes: the message type and
 * NAV_PROTOCOL_VERSION. docs/protocol.md has the byte tables. This module is
 * the single definition of the wire format: the firmware, the simulator and
 * the OCU (through cffi) all encode and decode with it.
 *
 * Decoders validate everything (length, type, version, non-finite floats,
 * boxes outside the image, unknown commands) and return a NAV_ERR_* code
 * without writing to their output on error. Encoders return the number of
 * bytes written, or a NAV_ERR_* code when the message is invalid or the
 * buffer is too small (nothing is written then either).
 */
#ifndef NANONAV_NAV_PROTOCOL_H
#define NANONAV_NAV_PROTOCOL_H

#include <stddef.h>
#include <stdint.h>

/* 2: DETECTION carries the frame's age (age_ms). */
#define NAV_PROTOCOL_VERSION 2

/* The firmware crops app-channel packets longer than this. */
#define NAV_MTU 30

/* Message types, byte 0. Uplink (OCU -> drone) below 0x80, downlink above. */
#define NAV_MSG_COMMAND 1
#define NAV_MSG_DETECTION 2
#define NAV_MSG_WAYPOINTS 3
#define NAV_MSG_STATE 129
#define NAV_MSG_POSE 130
#define NAV_MSG_PLAN 131

/* Encoded lengths, bytes. */
#define NAV_LEN_COMMAND 9
#define NAV_LEN_DETECTION 27
#define NAV_LEN_WAYPOINTS_HEADER 6
#define NAV_LEN_STATE 19
#define NAV_LEN_POSE 22
#define NAV_LEN_PLAN 30

/* Waypoints per WAYPOINTS chunk: 6 header bytes + 3 x (x, y) float32 = 30. */
#define NAV_WAYPOINTS_PER_CHUNK 3

/* COMMAND.command */
#define NAV_CMD_TAKEOFF 1   /* ground -> climb; arg = height m, 0 = default */
#define NAV_CMD_START 2     /* hovering -> ready (the planner drives) */
#define NAV_CMD_STOP 3      /* hovering/ready/climbing -> stopping (land) */
#define NAV_CMD_EMERGENCY 4 /* motors off at once, from any state */

/* DETECTION.obstacle_class: the paper's four classes, or none in the frame. */
#define NAV_CLASS_CUBE 0
#define NAV_CLASS_SHORT 1
#define NAV_CLASS_LARGE 2
#define NAV_CLASS_COLUMN 3
#define NAV_CLASS_NONE 255

/* Boxes travel as unsigned 16-bit fixed point, 1/8 px (0 .. 8191.875 px):
 * exact for the detector's sub-pixel output at a 324 px wide image. */
#define NAV_BOX_SCALE 8.0f
/* Scores travel as unsigned 16-bit fixed point, 1/65535. */
#define NAV_SCORE_SCALE 65535.0f
/* DETECTION.age_ms when the OCU does not know the frame's age. */
#define NAV_AGE_UNKNOWN 65535

/* Status codes (0 or a positive length = success). */
#define NAV_OK 0
#define NAV_ERR_LENGTH -1  /* wrong length for the type, or buffer too small */
#define NAV_ERR_TYPE -2    /* unknown message type */
#define NAV_ERR_VERSION -3 /* other protocol version */
#define NAV_ERR_VALUE -4   /* non-finite or out-of-range field */
#define NAV_ERR_BOX -5     /* box inverted or outside the image */
#define NAV_ERR_COMMAND -6 /* unknown command */

typedef struct {
  uint16_t seq;    /* the OCU numbers commands; a repeat has the same seq */
  uint8_t command; /* NAV_CMD_* */
  float arg;       /* TAKEOFF: height in m (0 = default); others: 0 */
} nav_command_t;

typedef struct {
  uint32_t frame_seq;     /* the camera frame's sequence number */
  uint32_t capture_ms;    /* capture time, OCU clock, ms (0 = unknown) */
  uint8_t obstacle_class; /* NAV_CLASS_*; NAV_CLASS_NONE: the rest is 0 */
  float score;            /* [0, 1] */
  float xm, ym, xM, yM;   /* box corners, px, inside [0, img_w] x [0, img_h] */
  uint16_t img_w, img_h;  /* image size, px (> 0 with a box) */
  uint16_t age_ms; /* capture to this message's sending, ms, as the OCU
                      estimates it; NAV_AGE_UNKNOWN if it cannot */
} nav_detection_t;

typedef struct {
  uint8_t plan_id;    /* changes with every new plan; chunks of one id mix */
  uint8_t total;      /* waypoints in the whole plan, 1 .. 255 */
  uint8_t first;      /* index of this chunk's first waypoint */
  uint8_t count;      /* waypoints in this chunk, 1 .. NAV_WAYPOINTS_PER_CHUNK */
  float xy[2 * NAV_WAYPOINTS_PER_CHUNK]; /* x0, y0, ... m, global frame */
} nav_waypoints_t;

typedef struct {
  uint8_t state;          /* SM_STATE_*: ground 0, hovering 1, ready 2, stopping 3 */
  uint8_t event;          /* SM_EVENT_*: the latest event */
  uint16_t event_count;   /* events so far (wraps); shows events a loss hid */
  uint8_t waypoint_index; /* the waypoint headed for */
  uint8_t waypoint_count; /* waypoints of the loaded plan (0 = none) */
  uint8_t plan_id;        /* id of the loaded plan */
  uint16_t last_cmd_seq;  /* the last command seen */
  uint8_t last_cmd_result; /* SM_RESULT_* of that command */
  uint8_t flags;          /* SM_FLAG_* */
  uint16_t rx_errors;     /* uplink packets rejected so far (wraps) */
  uint32_t time_ms;       /* drone clock */
} nav_state_t;

typedef struct {
  uint32_t time_ms; /* drone clock */
  float x, y, z;    /* onboard estimate, m */
  float yaw_deg;    /* deg, counter-clockwise positive */
} nav_pose_t;

typedef struct {
  uint32_t time_ms;   /* drone clock */
  uint32_t frame_seq; /* the last frame the planner observed */
  float v_forward;    /* m/s */
  float yaw_rate;     /* deg/s */
  float safety;       /* S */
  float v_rep;
  float risk;
} nav_plan_t;

/* The message type of a packet (byte 0), or NAV_ERR_LENGTH when empty. */
int nav_peek_type(const uint8_t *buf, size_t len);

int nav_encode_command(const nav_command_t *m, uint8_t *buf, size_t cap);
int nav_decode_command(const uint8_t *buf, size_t len, nav_command_t *m);

int nav_encode_detection(const nav_detection_t *m, uint8_t *buf, size_t cap);
int nav_decode_detection(const uint8_t *buf, size_t len, nav_detection_t *m);

int nav_encode_waypoints(const nav_waypoints_t *m, uint8_t *buf, size_t cap);
int nav_decode_waypoints(const uint8_t *buf, size_t len, nav_waypoints_t *m);

int nav_encode_state(const nav_state_t *m, uint8_t *buf, size_t cap);
int nav_decode_state(const uint8_t *buf, size_t len, nav_state_t *m);

int nav_encode_pose(const nav_pose_t *m, uint8_t *buf, size_t cap);
int nav_decode_pose(const uint8_t *buf, size_t len, nav_pose_t *m);

int nav_encode_plan(const nav_plan_t *m, uint8_t *buf, size_t cap);
int nav_decode_plan(const uint8_t *buf, size_t len, nav_plan_t *m);

#endif /* NANONAV_NAV_PROTOCOL_H */
