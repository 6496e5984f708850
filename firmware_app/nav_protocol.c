/*
 * nanonav app-channel protocol: the one definition of the wire format.
 *
 * Bytes are packed by hand, little-endian, rather than by memcpy of the
 * structs: struct padding and the host's byte order then cannot leak onto
 * the wire, and the same code runs on the Cortex-M4 and on the laptop.
 *
 * Every decoder checks, in this order: a buffer at all (NAV_ERR_LENGTH), the
 * type byte (NAV_ERR_TYPE), the version byte (NAV_ERR_VERSION, checked
 * before the exact length so that a packet of another protocol version is
 * reported as such), the exact length (NAV_ERR_LENGTH), then the fields. It
 * decodes into a local and copies it out only on success. Every encoder
 * validates with the same rules before it writes a byte, so it never
 * produces a packet that the decoder would reject.
 */
#include "nav_protocol.h"

#include <math.h>
#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>
#include <string.h>

/* Takeoff heights a COMMAND may ask for, m. Below 0.1 m the drone would hover
 * in its own ground effect, where the height estimate and the thrust are
 * unreliable; above 2 m it would leave the flying arena's safe volume (and
 * the flow deck's reliable range). 0 asks for the configured default. */
#define NAV_TAKEOFF_MIN_M 0.1f
#define NAV_TAKEOFF_MAX_M 2.0f

/* Largest value of an unsigned 16-bit fixed-point field. */
#define NAV_U16_MAX 65535.0f

/* ---- byte packing ---------------------------------------------------- */

static void put_u16(uint8_t *p, uint16_t v) {
  p[0] = (uint8_t)(v & 0xFFu);
  p[1] = (uint8_t)(v >> 8);
}

static uint16_t get_u16(const uint8_t *p) {
  return (uint16_t)((uint16_t)p[0] | (uint16_t)((uint16_t)p[1] << 8));
}

static void put_u32(uint8_t *p, uint32_t v) {
  p[0] = (uint8_t)(v & 0xFFu);
  p[1] = (uint8_t)((v >> 8) & 0xFFu);
  p[2] = (uint8_t)((v >> 16) & 0xFFu);
  p[3] = (uint8_t)(v >> 24);
}

static uint32_t get_u32(const uint8_t *p) {
  return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) |
         ((uint32_t)p[3] << 24);
}

/* IEEE-754 binary32 through its bit pattern: memcpy is the aliasing-safe
 * way, and compiles to a register move. */
static void put_f32(uint8_t *p, float v) {
  uint32_t bits;
  memcpy(&bits, &v, sizeof bits);
  put_u32(p, bits);
}

static float get_f32(const uint8_t *p) {
  uint32_t bits = get_u32(p);
  float v;
  memcpy(&v, &bits, sizeof v);
  return v;
}

/* ---- shared checks --------------------------------------------------- */

static bool all_finite(const float *v, size_t n) {
  for (size_t i = 0; i < n; i++) {
    if (!isfinite(v[i])) {
      return false;
    }
  }
  return true;
}

/* Type, version and exact length of a fixed-length message. */
static int check_header(const uint8_t *buf, size_t len, uint8_t type, size_t want) {
  if (buf == NULL || len < 1) {
    return NAV_ERR_LENGTH;
  }
  if (buf[0] != type) {
    return NAV_ERR_TYPE;
  }
  if (len < 2) {
    return NAV_ERR_LENGTH;
  }
  if (buf[1] != NAV_PROTOCOL_VERSION) {
    return NAV_ERR_VERSION;
  }
  if (len != want) {
    return NAV_ERR_LENGTH;
  }
  return NAV_OK;
}

static int check_command(const nav_command_t *m) {
  if (m->command < NAV_CMD_TAKEOFF || m->command > NAV_CMD_EMERGENCY) {
    return NAV_ERR_COMMAND;
  }
  if (!isfinite(m->arg)) {
    return NAV_ERR_VALUE;
  }
  if (m->command == NAV_CMD_TAKEOFF) {
    if (m->arg != 0.0f && !(m->arg >= NAV_TAKEOFF_MIN_M && m->arg <= NAV_TAKEOFF_MAX_M)) {
      return NAV_ERR_VALUE;
    }
  } else if (m->arg != 0.0f) {
    return NAV_ERR_VALUE; /* only TAKEOFF has an argument */
  }
  return NAV_OK;
}

/* The box rules on the fixed-point values, as the decoder sees them.
 * Bounds are compared in 1/NAV_BOX_SCALE px, so img_w is scaled up (exact:
 * 65535 * 8 fits easily in 32 bits). */
static int check_box_fixed(uint16_t xm, uint16_t ym, uint16_t xM, uint16_t yM, uint16_t img_w,
                           uint16_t img_h) {
  const uint32_t scale = (uint32_t)NAV_BOX_SCALE;
  if (img_w == 0 || img_h == 0) {
    return NAV_ERR_BOX;
  }
  if (xm > xM || ym > yM) {
    return NAV_ERR_BOX;
  }
  if ((uint32_t)xM > (uint32_t)img_w * scale || (uint32_t)yM > (uint32_t)img_h * scale) {
    return NAV_ERR_BOX;
  }
  return NAV_OK;
}

/* A box corner, px, to 1/NAV_BOX_SCALE px fixed point; false if it is
 * negative or does not fit 16 bits. */
static bool box_to_fixed(float px, uint16_t *out) {
  if (!(px >= 0.0f)) {
    return false;
  }
  float q = roundf(px * NAV_BOX_SCALE);
  if (q > NAV_U16_MAX) {
    return false;
  }
  *out = (uint16_t)q;
  return true;
}

/* ---- peek ------------------------------------------------------------ */

int nav_peek_type(const uint8_t *buf, size_t len) {
  if (buf == NULL || len == 0) {
    return NAV_ERR_LENGTH;
  }
  return buf[0];
}

/* ---- COMMAND --------------------------------------------------------- */

int nav_encode_command(const nav_command_t *m, uint8_t *buf, size_t cap) {
  if (m == NULL || buf == NULL) {
    return NAV_ERR_LENGTH;
  }
  int rc = check_command(m);
  if (rc != NAV_OK) {
    return rc;
  }
  if (cap < NAV_LEN_COMMAND) {
    return NAV_ERR_LENGTH;
  }
  buf[0] = NAV_MSG_COMMAND;
  buf[1] = NAV_PROTOCOL_VERSION;
  put_u16(&buf[2], m->seq);
  buf[4] = m->command;
  put_f32(&buf[5], m->arg);
  return NAV_LEN_COMMAND;
}

int nav_decode_command(const uint8_t *buf, size_t len, nav_command_t *m) {
  int rc = check_header(buf, len, NAV_MSG_COMMAND, NAV_LEN_COMMAND);
  if (rc != NAV_OK) {
    return rc;
  }
  if (m == NULL) {
    return NAV_ERR_LENGTH;
  }
  nav_command_t out;
  memset(&out, 0, sizeof out);
  out.seq = get_u16(&buf[2]);
  out.command = buf[4];
  out.arg = get_f32(&buf[5]);
  rc = check_command(&out);
  if (rc != NAV_OK) {
    return rc;
  }
  *m = out;
  return NAV_OK;
}

/* ---- DETECTION ------------------------------------------------------- */

static bool valid_class(uint8_t c) {
  return c <= NAV_CLASS_COLUMN || c == NAV_CLASS_NONE;
}

int nav_encode_detection(const nav_detection_t *m, uint8_t *buf, size_t cap) {
  if (m == NULL || buf == NULL) {
    return NAV_ERR_LENGTH;
  }
  if (!valid_class(m->obstacle_class)) {
    return NAV_ERR_VALUE;
  }
  const float f[5] = {m->score, m->xm, m->ym, m->xM, m->yM};
  if (!all_finite(f, 5)) {
    return NAV_ERR_VALUE;
  }
  uint16_t score = 0;
  uint16_t xm = 0, ym = 0, xM = 0, yM = 0;
  if (m->obstacle_class == NAV_CLASS_NONE) {
    /* No obstacle: nothing to score, no box; exact zeros, so that the
     * decoder's rule (all four box fields and the score 0) holds. */
    if (m->score != 0.0f || m->xm != 0.0f || m->ym != 0.0f || m->xM != 0.0f ||
        m->yM != 0.0f) {
      return NAV_ERR_VALUE;
    }
  } else {
    if (!(m->score >= 0.0f && m->score <= 1.0f)) {
      return NAV_ERR_VALUE;
    }
    score = (uint16_t)roundf(m->score * NAV_SCORE_SCALE);
    if (!box_to_fixed(m->xm, &xm) || !box_to_fixed(m->ym, &ym) || !box_to_fixed(m->xM, &xM) ||
        !box_to_fixed(m->yM, &yM)) {
      return NAV_ERR_BOX;
    }
    /* Rounding is monotonic and the image bounds are whole pixels, so the
     * rules hold on the fixed-point values iff they held on the floats. */
    int rc = check_box_fixed(xm, ym, xM, yM, m->img_w, m->img_h);
    if (rc != NAV_OK) {
      return rc;
    }
  }
  if (cap < NAV_LEN_DETECTION) {
    return NAV_ERR_LENGTH;
  }
  buf[0] = NAV_MSG_DETECTION;
  buf[1] = NAV_PROTOCOL_VERSION;
  put_u32(&buf[2], m->frame_seq);
  put_u32(&buf[6], m->capture_ms);
  buf[10] = m->obstacle_class;
  put_u16(&buf[11], score);
  put_u16(&buf[13], xm);
  put_u16(&buf[15], ym);
  put_u16(&buf[17], xM);
  put_u16(&buf[19], yM);
  put_u16(&buf[21], m->img_w);
  put_u16(&buf[23], m->img_h);
  put_u16(&buf[25], m->age_ms);
  return NAV_LEN_DETECTION;
}

int nav_decode_detection(const uint8_t *buf, size_t len, nav_detection_t *m) {
  int rc = check_header(buf, len, NAV_MSG_DETECTION, NAV_LEN_DETECTION);
  if (rc != NAV_OK) {
    return rc;
  }
  if (m == NULL) {
    return NAV_ERR_LENGTH;
  }
  const uint8_t cls = buf[10];
  const uint16_t score = get_u16(&buf[11]);
  const uint16_t xm = get_u16(&buf[13]);
  const uint16_t ym = get_u16(&buf[15]);
  const uint16_t xM = get_u16(&buf[17]);
  const uint16_t yM = get_u16(&buf[19]);
  const uint16_t img_w = get_u16(&buf[21]);
  const uint16_t img_h = get_u16(&buf[23]);
  if (!valid_class(cls)) {
    return NAV_ERR_VALUE;
  }
  if (cls == NAV_CLASS_NONE) {
    if (score != 0 || xm != 0 || ym != 0 || xM != 0 || yM != 0) {
      return NAV_ERR_VALUE;
    }
  } else {
    rc = check_box_fixed(xm, ym, xM, yM, img_w, img_h);
    if (rc != NAV_OK) {
      return rc;
    }
  }
  nav_detection_t out;
  memset(&out, 0, sizeof out);
  out.frame_seq = get_u32(&buf[2]);
  out.capture_ms = get_u32(&buf[6]);
  out.obstacle_class = cls;
  out.score = (float)score / NAV_SCORE_SCALE;
  out.xm = (float)xm / NAV_BOX_SCALE;
  out.ym = (float)ym / NAV_BOX_SCALE;
  out.xM = (float)xM / NAV_BOX_SCALE;
  out.yM = (float)yM / NAV_BOX_SCALE;
  out.img_w = img_w;
  out.img_h = img_h;
  out.age_ms = get_u16(&buf[25]);
  *m = out;
  return NAV_OK;
}

/* ---- WAYPOINTS ------------------------------------------------------- */

static int check_waypoints_header(uint8_t total, uint8_t first, uint8_t count) {
  if (count < 1 || count > NAV_WAYPOINTS_PER_CHUNK) {
    return NAV_ERR_VALUE;
  }
  /* int arithmetic: first + count must not wrap around 255. */
  if (total < 1 || (int)first + (int)count > (int)total) {
    return NAV_ERR_VALUE;
  }
  return NAV_OK;
}

int nav_encode_waypoints(const nav_waypoints_t *m, uint8_t *buf, size_t cap) {
  if (m == NULL || buf == NULL) {
    return NAV_ERR_LENGTH;
  }
  int rc = check_waypoints_header(m->total, m->first, m->count);
  if (rc != NAV_OK) {
    return rc;
  }
  const size_t n = 2u * (size_t)m->count;
  if (!all_finite(m->xy, n)) {
    return NAV_ERR_VALUE;
  }
  const size_t want = NAV_LEN_WAYPOINTS_HEADER + 4u * n;
  if (cap < want) {
    return NAV_ERR_LENGTH;
  }
  buf[0] = NAV_MSG_WAYPOINTS;
  buf[1] = NAV_PROTOCOL_VERSION;
  buf[2] = m->plan_id;
  buf[3] = m->total;
  buf[4] = m->first;
  buf[5] = m->count;
  for (size_t i = 0; i < n; i++) {
    put_f32(&buf[NAV_LEN_WAYPOINTS_HEADER + 4u * i], m->xy[i]);
  }
  return (int)want;
}

int nav_decode_waypoints(const uint8_t *buf, size_t len, nav_waypoints_t *m) {
  /* The length depends on the count byte: check the header part first. */
  int rc = check_header(buf, len, NAV_MSG_WAYPOINTS, len);
  if (rc != NAV_OK) {
    return rc;
  }
  if (len < NAV_LEN_WAYPOINTS_HEADER || m == NULL) {
    return NAV_ERR_LENGTH;
  }
  nav_waypoints_t out;
  memset(&out, 0, sizeof out); /* unused points read as 0 */
  out.plan_id = buf[2];
  out.total = buf[3];
  out.first = buf[4];
  out.count = buf[5];
  rc = check_waypoints_header(out.total, out.first, out.count);
  if (rc != NAV_OK) {
    return rc;
  }
  const size_t n = 2u * (size_t)out.count;
  if (len != NAV_LEN_WAYPOINTS_HEADER + 4u * n) {
    return NAV_ERR_LENGTH;
  }
  for (size_t i = 0; i < n; i++) {
    out.xy[i] = get_f32(&buf[NAV_LEN_WAYPOINTS_HEADER + 4u * i]);
  }
  if (!all_finite(out.xy, n)) {
    return NAV_ERR_VALUE;
  }
  *m = out;
  return NAV_OK;
}

/* ---- STATE ----------------------------------------------------------- */

/* The highest state number, SM_STATE_STOPPING in sm.h (not included here:
 * the protocol does not depend on the state machine). */
#define NAV_STATE_MAX 3u

int nav_encode_state(const nav_state_t *m, uint8_t *buf, size_t cap) {
  if (m == NULL || buf == NULL) {
    return NAV_ERR_LENGTH;
  }
  if (m->state > NAV_STATE_MAX) {
    return NAV_ERR_VALUE;
  }
  if (cap < NAV_LEN_STATE) {
    return NAV_ERR_LENGTH;
  }
  buf[0] = NAV_MSG_STATE;
  buf[1] = NAV_PROTOCOL_VERSION;
  buf[2] = m->state;
  buf[3] = m->event;
  put_u16(&buf[4], m->event_count);
  buf[6] = m->waypoint_index;
  buf[7] = m->waypoint_count;
  buf[8] = m->plan_id;
  put_u16(&buf[9], m->last_cmd_seq);
  buf[11] = m->last_cmd_result;
  buf[12] = m->flags;
  put_u16(&buf[13], m->rx_errors);
  put_u32(&buf[15], m->time_ms);
  return NAV_LEN_STATE;
}

int nav_decode_state(const uint8_t *buf, size_t len, nav_state_t *m) {
  int rc = check_header(buf, len, NAV_MSG_STATE, NAV_LEN_STATE);
  if (rc != NAV_OK) {
    return rc;
  }
  if (m == NULL) {
    return NAV_ERR_LENGTH;
  }
  if (buf[2] > NAV_STATE_MAX) {
    return NAV_ERR_VALUE;
  }
  nav_state_t out;
  memset(&out, 0, sizeof out);
  out.state = buf[2];
  out.event = buf[3];
  out.event_count = get_u16(&buf[4]);
  out.waypoint_index = buf[6];
  out.waypoint_count = buf[7];
  out.plan_id = buf[8];
  out.last_cmd_seq = get_u16(&buf[9]);
  out.last_cmd_result = buf[11];
  out.flags = buf[12];
  out.rx_errors = get_u16(&buf[13]);
  out.time_ms = get_u32(&buf[15]);
  *m = out;
  return NAV_OK;
}

/* ---- POSE ------------------------------------------------------------ */

int nav_encode_pose(const nav_pose_t *m, uint8_t *buf, size_t cap) {
  if (m == NULL || buf == NULL) {
    return NAV_ERR_LENGTH;
  }
  const float f[4] = {m->x, m->y, m->z, m->yaw_deg};
  if (!all_finite(f, 4)) {
    return NAV_ERR_VALUE;
  }
  if (cap < NAV_LEN_POSE) {
    return NAV_ERR_LENGTH;
  }
  buf[0] = NAV_MSG_POSE;
  buf[1] = NAV_PROTOCOL_VERSION;
  put_u32(&buf[2], m->time_ms);
  for (size_t i = 0; i < 4; i++) {
    put_f32(&buf[6 + 4 * i], f[i]);
  }
  return NAV_LEN_POSE;
}

int nav_decode_pose(const uint8_t *buf, size_t len, nav_pose_t *m) {
  int rc = check_header(buf, len, NAV_MSG_POSE, NAV_LEN_POSE);
  if (rc != NAV_OK) {
    return rc;
  }
  if (m == NULL) {
    return NAV_ERR_LENGTH;
  }
  nav_pose_t out;
  memset(&out, 0, sizeof out);
  out.time_ms = get_u32(&buf[2]);
  out.x = get_f32(&buf[6]);
  out.y = get_f32(&buf[10]);
  out.z = get_f32(&buf[14]);
  out.yaw_deg = get_f32(&buf[18]);
  const float f[4] = {out.x, out.y, out.z, out.yaw_deg};
  if (!all_finite(f, 4)) {
    return NAV_ERR_VALUE;
  }
  *m = out;
  return NAV_OK;
}

/* ---- PLAN ------------------------------------------------------------ */

int nav_encode_plan(const nav_plan_t *m, uint8_t *buf, size_t cap) {
  if (m == NULL || buf == NULL) {
    return NAV_ERR_LENGTH;
  }
  const float f[5] = {m->v_forward, m->yaw_rate, m->safety, m->v_rep, m->risk};
  if (!all_finite(f, 5)) {
    return NAV_ERR_VALUE;
  }
  if (cap < NAV_LEN_PLAN) {
    return NAV_ERR_LENGTH;
  }
  buf[0] = NAV_MSG_PLAN;
  buf[1] = NAV_PROTOCOL_VERSION;
  put_u32(&buf[2], m->time_ms);
  put_u32(&buf[6], m->frame_seq);
  for (size_t i = 0; i < 5; i++) {
    put_f32(&buf[10 + 4 * i], f[i]);
  }
  return NAV_LEN_PLAN;
}

int nav_decode_plan(const uint8_t *buf, size_t len, nav_plan_t *m) {
  int rc = check_header(buf, len, NAV_MSG_PLAN, NAV_LEN_PLAN);
  if (rc != NAV_OK) {
    return rc;
  }
  if (m == NULL) {
    return NAV_ERR_LENGTH;
  }
  nav_plan_t out;
  memset(&out, 0, sizeof out);
  out.time_ms = get_u32(&buf[2]);
  out.frame_seq = get_u32(&buf[6]);
  out.v_forward = get_f32(&buf[10]);
  out.yaw_rate = get_f32(&buf[14]);
  out.safety = get_f32(&buf[18]);
  out.v_rep = get_f32(&buf[22]);
  out.risk = get_f32(&buf[26]);
  const float f[5] = {out.v_forward, out.yaw_rate, out.safety, out.v_rep, out.risk};
  if (!all_finite(f, 5)) {
    return NAV_ERR_VALUE;
  }
  *m = out;
  return NAV_OK;
}
