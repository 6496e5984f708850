#include "fuzz.h"

#include <float.h>
#include <math.h>
#include <stdbool.h>
#include <stddef.h>
#include <string.h>

#include "fmt.h"
#include "nav_protocol.h"
#include "planner.h"
#include "sm.h"

/* Violations printed; the count goes on beyond. */
#define FUZZ_MAX_REPORTS 20
/* Random packets go a little past the MTU: the app channel crops at 30, but
 * the decoders must not trust that. */
#define FUZZ_MAX_PACKET 40
/* The image of the AI-deck stream, px. */
#define FUZZ_IMG_W 324
#define FUZZ_IMG_H 244

typedef struct {
  uint64_t rng;
  uint64_t iteration;
  int violations;
  void (*write)(const char *line);
  /* Drives the state machine like an OCU would, most of the time. */
  sm_t sm;
  uint32_t now_ms;
  sm_pose_t pose;
  sm_output_t last_out;
  uint16_t cmd_seq;
  uint32_t frame_seq;
  uint8_t plan_id;
  /* Free-running planners for raw planner calls: one started in the paper
   * mode, one in the guard mode (set_config may switch either). */
  planner_t planner;
  planner_t guard;
  uint32_t planner_now_ms; /* their clock, jumping and wrapping */
  /* Coverage, printed at the end. */
  uint64_t ticks_in_state[4];
  uint64_t setpoints[6];
  uint64_t decoded_ok;
  uint64_t packets_accepted;
  uint64_t guard_ticks;     /* planner_tick calls in guard mode that drove */
  uint64_t guard_steering;  /* ... with a committed side */
  uint64_t guard_observed;  /* planner_observe calls in guard mode accepted */
  uint64_t guard_refused;   /* ... refused */
  int guard_discs_most;     /* most discs remembered at once */
} fuzz_t;

/* xorshift64*: tiny, fixed-seed, good enough to pick bytes. */
static uint64_t rnd(fuzz_t *z) {
  z->rng ^= z->rng >> 12;
  z->rng ^= z->rng << 25;
  z->rng ^= z->rng >> 27;
  return z->rng * 0x2545F4914F6CDD1Dull;
}

static uint32_t rnd_below(fuzz_t *z, uint32_t n) { return (uint32_t)((rnd(z) >> 32) % n); }

static float rnd_uniform(fuzz_t *z, float lo, float hi) {
  return lo + (hi - lo) * ((float)(rnd(z) >> 40) / 16777216.0f);
}

/* Floats as a hostile peer or a broken estimator would produce them. */
static float rnd_float(fuzz_t *z) {
  static const float special[] = {NAN, INFINITY, -INFINITY, 0.0f, -0.0f, FLT_MAX, -FLT_MAX,
                                  FLT_MIN, 1e-40f, 1e30f, -1e30f, 1e9f, 65536.0f, -1.0f};
  switch (rnd_below(z, 5)) {
    case 0:
      return special[rnd_below(z, (uint32_t)(sizeof special / sizeof special[0]))];
    case 1: {
      uint32_t bits = (uint32_t)rnd(z);
      float f;
      memcpy(&f, &bits, sizeof f);
      return f;
    }
    case 2:
      return rnd_uniform(z, 0.0f, 400.0f); /* pixel-like */
    default:
      return rnd_uniform(z, -10.0f, 10.0f); /* metre-like */
  }
}

static void violation(fuzz_t *z, const char *what) {
  z->violations++;
  if (z->violations > FUZZ_MAX_REPORTS) {
    return;
  }
  fmt_t f;
  fmt_reset(&f);
  fmt_str(&f, "VIOLATION iteration ");
  fmt_uint(&f, z->iteration);
  fmt_str(&f, ": ");
  fmt_str(&f, what);
  z->write(f.buf);
}

static bool is_nav_error(int rc) { return rc <= NAV_ERR_LENGTH && rc >= NAV_ERR_COMMAND; }

/* ---- packets ---------------------------------------------------------- */

static int make_command(fuzz_t *z, uint8_t *buf) {
  static const uint8_t weights[] = {NAV_CMD_TAKEOFF, NAV_CMD_TAKEOFF, NAV_CMD_START,
                                    NAV_CMD_START,   NAV_CMD_START,   NAV_CMD_STOP,
                                    NAV_CMD_EMERGENCY};
  nav_command_t m = {.seq = z->cmd_seq++, .command = weights[rnd_below(z, sizeof weights)]};
  if (m.command == NAV_CMD_TAKEOFF && rnd_below(z, 2) == 0) {
    m.arg = rnd_uniform(z, 0.2f, 1.5f);
  }
  /* Mostly no emergencies or stops, so that flights get somewhere. */
  if ((m.command == NAV_CMD_EMERGENCY || m.command == NAV_CMD_STOP) && rnd_below(z, 8) != 0) {
    m.command = NAV_CMD_START;
  }
  return nav_encode_command(&m, buf, NAV_MTU);
}

static int make_detection(fuzz_t *z, uint8_t *buf) {
  nav_detection_t m = {.frame_seq = ++z->frame_seq, .capture_ms = z->now_ms};
  if (rnd_below(z, 4) == 0) {
    m.obstacle_class = NAV_CLASS_NONE;
  } else {
    m.obstacle_class = (uint8_t)rnd_below(z, 4);
    m.img_w = FUZZ_IMG_W;
    m.img_h = FUZZ_IMG_H;
    m.score = rnd_uniform(z, 0.0f, 1.0f);
    float a = rnd_uniform(z, 0.0f, FUZZ_IMG_W), b = rnd_uniform(z, 0.0f, FUZZ_IMG_W);
    float c = rnd_uniform(z, 0.0f, FUZZ_IMG_H), d = rnd_uniform(z, 0.0f, FUZZ_IMG_H);
    m.xm = fminf(a, b);
    m.xM = fmaxf(a, b);
    m.ym = fminf(c, d);
    m.yM = fmaxf(c, d);
  }
  return nav_encode_detection(&m, buf, NAV_MTU);
}

static int make_waypoints_chunk(fuzz_t *z, uint8_t *buf, uint8_t total, uint8_t first) {
  nav_waypoints_t m = {.plan_id = z->plan_id, .total = total, .first = first};
  int left = total - first;
  m.count = (uint8_t)(left < NAV_WAYPOINTS_PER_CHUNK ? left : NAV_WAYPOINTS_PER_CHUNK);
  for (int i = 0; i < 2 * m.count; i++) {
    m.xy[i] = rnd_uniform(z, -3.0f, 3.0f);
  }
  return nav_encode_waypoints(&m, buf, NAV_MTU);
}

/* Random bytes, a random length, a plausible header now and then. */
static size_t make_garbage(fuzz_t *z, uint8_t *buf) {
  static const uint8_t types[] = {NAV_MSG_COMMAND, NAV_MSG_DETECTION, NAV_MSG_WAYPOINTS,
                                  NAV_MSG_STATE,   NAV_MSG_POSE,      NAV_MSG_PLAN};
  static const uint8_t lengths[] = {NAV_LEN_COMMAND, NAV_LEN_DETECTION, NAV_LEN_WAYPOINTS_HEADER,
                                    NAV_LEN_STATE,   NAV_LEN_POSE,      NAV_LEN_PLAN};
  size_t len = rnd_below(z, FUZZ_MAX_PACKET + 1);
  for (size_t i = 0; i < len; i++) {
    buf[i] = (uint8_t)rnd(z);
  }
  if (rnd_below(z, 2) == 0) {
    uint32_t t = rnd_below(z, sizeof types);
    len = lengths[t] + (t == 2 ? 8u * rnd_below(z, 4) : 0u); /* waypoints: 0..3 points */
    if (rnd_below(z, 4) == 0) {
      len = len + rnd_below(z, 3) - 1u; /* off by one either way */
    }
    if (len > FUZZ_MAX_PACKET) {
      len = FUZZ_MAX_PACKET;
    }
    for (size_t i = 0; i < len; i++) {
      buf[i] = (uint8_t)rnd(z);
    }
    if (len > 0) {
      buf[0] = types[t];
    }
    if (len > 1 && rnd_below(z, 8) != 0) {
      buf[1] = NAV_PROTOCOL_VERSION;
    }
  }
  return len;
}

static void mutate(fuzz_t *z, uint8_t *buf, size_t len) {
  uint32_t flips = 1u + rnd_below(z, 3);
  for (uint32_t k = 0; k < flips && len > 0; k++) {
    size_t i = rnd_below(z, (uint32_t)len);
    if (rnd_below(z, 2) == 0) {
      buf[i] ^= (uint8_t)(1u << rnd_below(z, 8));
    } else {
      buf[i] = (uint8_t)rnd(z);
    }
  }
}

/* ---- the decoders' contract -------------------------------------------- */

/* Decodes buf with one decoder into a canary-filled struct: on error nothing
 * may be written; on success the message must encode again (what a decoder
 * accepts is valid) and that encoding must decode. */
#define CHECK_DECODER(z, buf, len, name, T)                                          \
  do {                                                                               \
    T m_, canary_;                                                                   \
    memset(&m_, 0xA5, sizeof m_);                                                    \
    memset(&canary_, 0xA5, sizeof canary_);                                          \
    int rc_ = nav_decode_##name(buf, len, &m_);                                      \
    if (rc_ == NAV_OK) {                                                             \
      uint8_t again_[NAV_MTU];                                                       \
      T m2_;                                                                         \
      (z)->decoded_ok++;                                                             \
      int n_ = nav_encode_##name(&m_, again_, sizeof again_);                        \
      if (n_ <= 0) {                                                                 \
        violation(z, "nav_encode_" #name " refuses what nav_decode_" #name " accepted"); \
      } else if (nav_decode_##name(again_, (size_t)n_, &m2_) != NAV_OK) {            \
        violation(z, "nav_decode_" #name " refuses its own re-encoding");            \
      }                                                                              \
    } else if (!is_nav_error(rc_)) {                                                 \
      violation(z, "nav_decode_" #name " returned an unknown status");               \
    } else if (memcmp(&m_, &canary_, sizeof m_) != 0) {                              \
      violation(z, "nav_decode_" #name " wrote its output on error");                \
    }                                                                                \
  } while (0)

static void check_decoders(fuzz_t *z, const uint8_t *buf, size_t len) {
  int type = nav_peek_type(buf, len);
  if (len == 0 ? type != NAV_ERR_LENGTH : type != buf[0]) {
    violation(z, "nav_peek_type");
  }
  CHECK_DECODER(z, buf, len, command, nav_command_t);
  CHECK_DECODER(z, buf, len, detection, nav_detection_t);
  CHECK_DECODER(z, buf, len, waypoints, nav_waypoints_t);
  CHECK_DECODER(z, buf, len, state, nav_state_t);
  CHECK_DECODER(z, buf, len, pose, nav_pose_t);
  CHECK_DECODER(z, buf, len, plan, nav_plan_t);
}

/* One packet into the decoders and the state machine. */
static void feed(fuzz_t *z, const uint8_t *buf, size_t len) {
  check_decoders(z, buf, len);
  uint16_t errors = z->sm.rx_errors;
  int rc = sm_handle_packet(&z->sm, z->now_ms, buf, len);
  if (rc == NAV_OK) {
    z->packets_accepted++;
  } else if (!is_nav_error(rc)) {
    violation(z, "sm_handle_packet returned an unknown status");
  } else if (z->sm.rx_errors != (uint16_t)(errors + 1u)) {
    violation(z, "sm_handle_packet rejected a packet without counting it");
  }
}

static void packet_iteration(fuzz_t *z) {
  uint8_t buf[FUZZ_MAX_PACKET];
  size_t len = 0;
  uint32_t kind = rnd_below(z, 10);
  if (kind < 3) {
    len = make_garbage(z, buf);
  } else if (kind < 5) {
    /* A whole plan, chunk by chunk, as the OCU uploads it. */
    uint8_t total = (uint8_t)(1u + rnd_below(z, rnd_below(z, 8) == 0 ? 20u : 6u));
    z->plan_id++;
    for (uint8_t first = 0; first < total; first = (uint8_t)(first + NAV_WAYPOINTS_PER_CHUNK)) {
      int n = make_waypoints_chunk(z, buf, total, first);
      if (n > 0) {
        feed(z, buf, (size_t)n);
      }
    }
    return;
  } else {
    int n = kind < 7 ? make_detection(z, buf) : make_command(z, buf);
    if (n <= 0) {
      violation(z, "an encoder refused a valid message");
      return;
    }
    len = (size_t)n;
    if (rnd_below(z, 3) == 0) {
      mutate(z, buf, len);
    }
  }
  feed(z, buf, len);
}

/* ---- the control tick ---------------------------------------------------- */

static bool finite4(float a, float b, float c, float d) {
  return isfinite(a) && isfinite(b) && isfinite(c) && isfinite(d);
}

static void check_planner_output(fuzz_t *z, const planner_t *p, const planner_output_t *o) {
  const planner_config_t *c = &p->cfg;
  if (!finite4(o->v_forward, o->yaw_rate, o->safety, o->v_rep) ||
      !finite4(o->risk, o->psi_r, o->psi_rep, 0.0f)) {
    fmt_t f;
    fmt_reset(&f);
    fmt_str(&f, "planner output not finite: v ");
    fmt_float(&f, o->v_forward, 3);
    fmt_str(&f, " yaw_rate ");
    fmt_float(&f, o->yaw_rate, 3);
    fmt_str(&f, " S ");
    fmt_float(&f, o->safety, 3);
    fmt_str(&f, " v_rep ");
    fmt_float(&f, o->v_rep, 3);
    fmt_str(&f, " risk ");
    fmt_float(&f, o->risk, 3);
    fmt_str(&f, " psi_r ");
    fmt_float(&f, o->psi_r, 3);
    fmt_str(&f, " psi_rep ");
    fmt_float(&f, o->psi_rep, 3);
    violation(z, f.buf);
    return;
  }
  if (o->v_forward < 0.0f || o->v_forward > c->v_max || fabsf(o->yaw_rate) > c->yaw_rate_max ||
      o->safety < 0.0f || o->safety > 1.0f || o->risk < 0.0f || o->risk > 1.0f) {
    violation(z, "planner output out of its documented range");
  }
  if (o->event < PLANNER_EVENT_NONE || o->event > PLANNER_EVENT_FINAL_REACHED ||
      (o->done != 0 && o->done != 1) || o->waypoint_index < 0 ||
      o->waypoint_index > PLANNER_MAX_WAYPOINTS) {
    violation(z, "planner output: bad event, done or waypoint index");
  }
}

/* The next pose: mostly an estimator that follows the setpoint, sometimes
 * noise, NaN, inf or huge values. */
static void next_pose(fuzz_t *z) {
  const sm_output_t *o = &z->last_out;
  uint32_t kind = rnd_below(z, 20);
  if (kind == 0) {
    z->pose.x = rnd_float(z);
    z->pose.y = rnd_float(z);
    z->pose.z = rnd_float(z);
    z->pose.yaw_deg = rnd_float(z);
    return;
  }
  if (!finite4(z->pose.x, z->pose.y, z->pose.z, z->pose.yaw_deg)) {
    z->pose = (sm_pose_t){0};
  }
  switch (o->setpoint) {
    case SM_SETPOINT_CLIMB:
    case SM_SETPOINT_HOLD:
    case SM_SETPOINT_LAND:
      if (finite4(o->x, o->y, o->z, o->yaw_deg)) {
        z->pose.x = o->x;
        z->pose.y = o->y;
        z->pose.z = o->z;
        z->pose.yaw_deg = o->yaw_deg;
      }
      break;
    case SM_SETPOINT_VELOCITY: {
      const float dt = 0.01f, yaw = z->pose.yaw_deg * (3.14159265f / 180.0f);
      if (finite4(o->vx, o->vy, o->yaw_rate, o->z)) {
        z->pose.x += dt * (o->vx * cosf(yaw) - o->vy * sinf(yaw));
        z->pose.y += dt * (o->vx * sinf(yaw) + o->vy * cosf(yaw));
        z->pose.yaw_deg = remainderf(z->pose.yaw_deg + dt * o->yaw_rate, 360.0f);
        z->pose.z = o->z;
      }
      break;
    }
    case SM_SETPOINT_MOTORS_OFF:
      z->pose.z = 0.0f;
      break;
    default:
      break;
  }
  z->pose.x += rnd_uniform(z, -0.01f, 0.01f);
  z->pose.y += rnd_uniform(z, -0.01f, 0.01f);
}

static void check_sm_output(fuzz_t *z, const sm_output_t *o) {
  if ((int)o->setpoint < SM_SETPOINT_NONE || (int)o->setpoint > SM_SETPOINT_MOTORS_OFF) {
    violation(z, "sm_step: unknown setpoint kind");
    return;
  }
  z->setpoints[o->setpoint]++;
  if ((int)z->sm.state < SM_STATE_GROUND || (int)z->sm.state > SM_STATE_STOPPING) {
    violation(z, "sm_step: unknown state");
    return;
  }
  z->ticks_in_state[z->sm.state]++;
  bool positional = o->setpoint == SM_SETPOINT_CLIMB || o->setpoint == SM_SETPOINT_HOLD ||
                    o->setpoint == SM_SETPOINT_LAND;
  if (positional && !finite4(o->x, o->y, o->z, o->yaw_deg)) {
    violation(z, "sm_step: a position setpoint that is not finite");
  }
  if (o->setpoint == SM_SETPOINT_VELOCITY && !finite4(o->vx, o->vy, o->yaw_rate, o->z)) {
    violation(z, "sm_step: a velocity setpoint that is not finite");
  }
  if (o->setpoint == SM_SETPOINT_VELOCITY) {
    check_planner_output(z, &z->sm.planner, &o->plan);
  }
  /* The firmware sends these every tick; an encoder refusing them would
   * silence the downlink. */
  uint8_t buf[NAV_MTU];
  nav_state_t st;
  sm_state_message(&z->sm, z->now_ms, &st);
  if (nav_encode_state(&st, buf, sizeof buf) != NAV_LEN_STATE) {
    violation(z, "nav_encode_state refuses sm_state_message");
  }
  nav_plan_t plan;
  sm_plan_message(&z->sm, z->now_ms, o, &plan);
  if (nav_encode_plan(&plan, buf, sizeof buf) != NAV_LEN_PLAN) {
    violation(z, "nav_encode_plan refuses sm_plan_message");
  }
}

static void step_iteration(fuzz_t *z) {
  uint32_t jump = rnd_below(z, 100);
  /* 10 ms ticks, jitter, and now and then a stall past the timeouts. */
  z->now_ms += jump < 90 ? 10u + rnd_below(z, 5) : jump < 98 ? rnd_below(z, 600) : 3000u + rnd_below(z, 5000);
  next_pose(z);
  sm_output_t out;
  memset(&out, 0x5A, sizeof out);
  sm_step(&z->sm, z->now_ms, &z->pose, &out);
  check_sm_output(z, &out);
  z->last_out = out;
}

/* ---- raw planner calls with random floats ---------------------------------- */

/* One field of cfg made odd: a float non-finite, negative, zero or merely
 * plausible; mode or a count a hostile integer. Huge finite floats that pass
 * planner_config_check (k_vel = 1e30 would before its bound) are left out. */
static void mutate_config(fuzz_t *z, planner_config_t *cfg) {
  float *floats[] = {&cfg->k_vel,     &cfg->alpha,     &cfg->beta,
                     &cfg->v_max,     &cfg->yaw_rate_max, &cfg->dt,
                     &cfg->margin_px, &cfg->risk_min,  &cfg->risk_max,
                     &cfg->target_radius, &cfg->focal_px, &cfg->class_width[0],
                     &cfg->class_depth[1], &cfg->class_height[2], &cfg->clearance_m,
                     &cfg->gate_m,    &cfg->k_stop,    &cfg->new_score};
  static const float odd[] = {NAN, INFINITY, -INFINITY, 0.0f, -1.0f, 1.0f, 2.0f};
  static const int32_t modes[] = {-1, 0, 1, 2, INT32_MAX, INT32_MIN};
  static const uint32_t counts[] = {0u, 1u, 100u, 101u, 60000u, 600001u, UINT32_MAX};
  const uint32_t n_floats = sizeof floats / sizeof floats[0];
  const uint32_t field = rnd_below(z, n_floats + 4);
  if (field < n_floats) {
    *floats[field] = rnd_below(z, 2) ? odd[rnd_below(z, sizeof odd / sizeof odd[0])]
                                     : rnd_uniform(z, -1.0f, 5.0f);
  } else if (field == n_floats) {
    cfg->mode = modes[rnd_below(z, sizeof modes / sizeof modes[0])];
  } else {
    uint32_t *count = field == n_floats + 1   ? &cfg->memory_ms
                      : field == n_floats + 2 ? &cfg->release_ms
                                              : &cfg->forget_frames;
    *count = counts[rnd_below(z, sizeof counts / sizeof counts[0])];
  }
}

static void planner_iteration(fuzz_t *z) {
  /* Half on the state machine's own planner, as a DETECTION would reach it. */
  planner_t *p = rnd_below(z, 2) == 0 ? &z->sm.planner : &z->planner;
  planner_t before = *p;
  switch (rnd_below(z, 8)) {
    case 0:
      planner_observe_none(p);
      break;
    case 1:
    case 2:
    case 3: {
      int rc = planner_observe_box(p, rnd_float(z), rnd_float(z), rnd_float(z), rnd_float(z),
                                   rnd_below(z, 2) ? (float)FUZZ_IMG_W : rnd_float(z));
      if (rc != PLANNER_OK && memcmp(&before, p, sizeof before) != 0) {
        violation(z, "planner_observe_box changed the state on error");
      }
      break;
    }
    case 4:
    case 5: {
      if (p == &z->sm.planner) {
        break; /* only sm_step steps the state machine's planner */
      }
      planner_output_t out;
      int rc = planner_step(p, rnd_float(z), rnd_float(z), rnd_float(z), &out);
      if (rc == PLANNER_OK) {
        check_planner_output(z, p, &out);
      } else if (memcmp(&before, p, sizeof before) != 0) {
        violation(z, "planner_step changed the state on error");
      }
      break;
    }
    case 6: {
      if (p == &z->sm.planner) {
        break; /* the plan comes through WAYPOINTS */
      }
      float xy[2 * PLANNER_MAX_WAYPOINTS + 2];
      int count = (int)rnd_below(z, PLANNER_MAX_WAYPOINTS + 2);
      for (int i = 0; i < 2 * count; i++) {
        xy[i] = rnd_below(z, 8) == 0 ? rnd_float(z) : rnd_uniform(z, -3.0f, 3.0f);
      }
      int rc = planner_set_waypoints(p, xy, count);
      if (rc != PLANNER_OK && memcmp(&before, p, sizeof before) != 0) {
        violation(z, "planner_set_waypoints changed the state on error");
      }
      break;
    }
    default: {
      planner_config_t cfg;
      planner_config_default(&cfg);
      cfg.mode = p->cfg.mode; /* the state machine's planner stays in its mode */
      mutate_config(z, &cfg);
      int rc = planner_set_config(p, &cfg);
      if (rc != PLANNER_OK && memcmp(&before, p, sizeof before) != 0) {
        violation(z, "planner_set_config changed the state on error");
      }
      break;
    }
  }
}

/* ---- the calls the state machine makes, in either mode ---------------------- */

/* The planners' clock: mostly 10 ms ticks, sometimes a stall, a step back
 * (a time stamp from the future) or a jump of half the uint32 range. */
static void advance_planner_clock(fuzz_t *z) {
  uint32_t r = rnd_below(z, 100);
  if (r < 85) {
    z->planner_now_ms += 10u + rnd_below(z, 5);
  } else if (r < 93) {
    z->planner_now_ms += rnd_below(z, 6000);
  } else if (r < 98) {
    z->planner_now_ms -= rnd_below(z, 500);
  } else {
    z->planner_now_ms += 0x7FFFFFFFu + rnd_below(z, 3);
  }
}

/* A pose value: mostly plausible metres or degrees, now and then hostile. */
static float rnd_pose(fuzz_t *z, float span) {
  return rnd_below(z, 12) == 0 ? rnd_float(z) : rnd_uniform(z, -span, span);
}

static bool finite3(float a, float b, float c) { return isfinite(a) && isfinite(b) && isfinite(c); }

/* The guard's memory stays within its bounds whatever it was fed. */
static void check_guard_state(fuzz_t *z, const planner_t *p) {
  const planner_guard_t *g = &p->guard;
  int active = 0;
  for (int i = 0; i < PLANNER_MEMORY_SLOTS; i++) {
    const planner_disc_t *d = &g->discs[i];
    if (!d->active) {
      continue;
    }
    active++;
    if (!isfinite(d->x) || !isfinite(d->y) || !(d->radius > 0.0f) || !isfinite(d->radius) ||
        d->cls >= PLANNER_CLASSES) {
      violation(z, "guard: a remembered disc is not finite or of no class");
    }
  }
  if (active > z->guard_discs_most) {
    z->guard_discs_most = active;
  }
  if (g->history_count > PLANNER_HISTORY || g->history_head >= PLANNER_HISTORY ||
      g->side < -1 || g->side > 1) {
    violation(z, "guard: pose history or side out of range");
  }
}

static void check_tick_output(fuzz_t *z, const planner_t *p, const planner_output_t *o) {
  check_planner_output(z, p, o);
  if (p->cfg.mode != PLANNER_MODE_GUARD) {
    return;
  }
  /* A tick that drives reports the committed side (one that outputs zeros
   * repeats the last state, the paper mode's filter after a mode switch). */
  const bool drove = p->waypoint_count > 0 && !p->done && o->event == PLANNER_EVENT_NONE;
  if (drove && o->v_rep != (float)p->guard.side) {
    violation(z, "guard: v_rep is not the committed side");
  }
  if (!(o->psi_r > -180.0f && o->psi_r <= 180.0f) ||
      !(o->psi_rep > -180.0f && o->psi_rep <= 180.0f)) {
    violation(z, "guard: psi_r or psi_rep outside (-180, 180]");
  }
}

/* A frame as a DETECTION brings it, or a hostile one. */
static int observe_random(fuzz_t *z, planner_t *p, bool *valid) {
  static const int classes[] = {0, 1, 2, 3, PLANNER_CLASS_NONE, PLANNER_CLASS_NONE, -1, 4, 254};
  const int cls = rnd_below(z, 4) != 0 ? (int)rnd_below(z, PLANNER_CLASSES)
                                        : classes[rnd_below(z, sizeof classes / sizeof classes[0])];
  float box[4], img_w = FUZZ_IMG_W, img_h = FUZZ_IMG_H;
  if (rnd_below(z, 6) == 0) {
    for (int i = 0; i < 4; i++) {
      box[i] = rnd_float(z);
    }
    if (rnd_below(z, 2) == 0) {
      img_w = rnd_float(z);
      img_h = rnd_float(z);
    }
  } else {
    const float a = rnd_uniform(z, 0.0f, FUZZ_IMG_W), b = rnd_uniform(z, 0.0f, FUZZ_IMG_W);
    const float c = rnd_uniform(z, 0.0f, FUZZ_IMG_H), d = rnd_uniform(z, 0.0f, FUZZ_IMG_H);
    box[0] = fminf(a, b);
    box[1] = fminf(c, d);
    box[2] = rnd_below(z, 8) == 0 ? 0.0f : fmaxf(a, b); /* now and then inverted */
    box[3] = fmaxf(c, d);
  }
  /* Mostly a frame a few hundred ms old; sometimes from the future, or
   * older than any history. */
  uint32_t r = rnd_below(z, 10);
  const uint32_t capture = r < 7   ? z->planner_now_ms - rnd_below(z, 700)
                           : r < 9 ? z->planner_now_ms + rnd_below(z, 100)
                                   : (uint32_t)rnd(z);
  /* Mostly a score the decoder passes; now and then one it never would. */
  static const float odd_scores[] = {NAN, INFINITY, -0.01f, 1.01f, -1e30f};
  const float score = rnd_below(z, 8) != 0
                          ? rnd_uniform(z, 0.0f, 1.0f)
                          : odd_scores[rnd_below(z, sizeof odd_scores / sizeof odd_scores[0])];
  const bool sized = isfinite(img_w) && isfinite(img_h) && img_w >= 1.0f && img_h >= 1.0f;
  *valid = cls == PLANNER_CLASS_NONE ||
           (cls >= 0 && cls < PLANNER_CLASSES && sized && isfinite(box[0]) && isfinite(box[1]) &&
            isfinite(box[2]) && isfinite(box[3]) && box[2] >= box[0] && box[3] >= box[1] &&
            score >= 0.0f && score <= 1.0f);
  return planner_observe(p, cls, box[0], box[1], box[2], box[3], img_w, img_h, score, capture);
}

static void mode_iteration(fuzz_t *z) {
  planner_t *p = rnd_below(z, 4) == 0 ? &z->planner : &z->guard;
  planner_t before;
  memcpy(&before, p, sizeof before);
  advance_planner_clock(z);
  const uint32_t now = z->planner_now_ms;
  switch (rnd_below(z, 16)) {
    case 0:
    case 1:
    case 2:
    case 3: {
      const float x = rnd_pose(z, 6.0f), y = rnd_pose(z, 6.0f), yaw = rnd_pose(z, 200.0f);
      planner_record_pose(p, now, x, y, yaw);
      if (!finite3(x, y, yaw) && memcmp(&before, p, sizeof before) != 0) {
        violation(z, "planner_record_pose changed the state for a non-finite pose");
      }
      break;
    }
    case 4:
    case 5:
    case 6:
    case 7: {
      bool valid;
      int rc = observe_random(z, p, &valid);
      if (rc != PLANNER_OK && rc != PLANNER_ERR_INVALID) {
        violation(z, "planner_observe returned an unknown status");
      } else if ((rc == PLANNER_OK) != valid) {
        violation(z, valid ? "planner_observe refused a valid frame"
                           : "planner_observe accepted an invalid frame");
      } else if (rc != PLANNER_OK && memcmp(&before, p, sizeof before) != 0) {
        violation(z, "planner_observe changed the state on error");
      }
      if (p->cfg.mode == PLANNER_MODE_GUARD) {
        z->guard_observed += rc == PLANNER_OK;
        z->guard_refused += rc != PLANNER_OK;
      }
      break;
    }
    case 8:
    case 9:
    case 10:
    case 11:
    case 12: {
      const float x = rnd_pose(z, 6.0f), y = rnd_pose(z, 6.0f), yaw = rnd_pose(z, 200.0f);
      planner_output_t out;
      memset(&out, 0x5A, sizeof out);
      int rc = planner_tick(p, now, x, y, yaw, &out);
      if (rc == PLANNER_OK) {
        check_tick_output(z, p, &out);
        if (p->cfg.mode == PLANNER_MODE_GUARD && p->waypoint_count > 0 && !p->done) {
          z->guard_ticks++;
          z->guard_steering += p->guard.side != 0;
        }
      } else if (rc != PLANNER_ERR_INVALID || finite3(x, y, yaw)) {
        violation(z, "planner_tick: an error for a finite pose, or an unknown status");
      } else if (memcmp(&before, p, sizeof before) != 0 || out.v_forward != 0.0f ||
                 out.yaw_rate != 0.0f) {
        violation(z, "planner_tick: a non-finite pose moved the drone or changed the state");
      }
      break;
    }
    case 13:
    case 14: {
      float xy[2 * PLANNER_MAX_WAYPOINTS];
      const int count = 1 + (int)rnd_below(z, 4);
      for (int i = 0; i < 2 * count; i++) {
        xy[i] = rnd_uniform(z, -5.0f, 5.0f);
      }
      if (planner_set_waypoints(p, xy, count) != PLANNER_OK) {
        violation(z, "planner_set_waypoints refused a valid plan");
      }
      break;
    }
    default: {
      /* The planner's own mode's defaults, one field made odd. */
      planner_config_t cfg;
      planner_config_default(&cfg);
      cfg.mode = p == &z->guard ? PLANNER_MODE_GUARD : PLANNER_MODE_PAPER;
      mutate_config(z, &cfg);
      int rc = planner_set_config(p, &cfg);
      if (rc != PLANNER_OK && memcmp(&before, p, sizeof before) != 0) {
        violation(z, "planner_set_config changed the state on error");
      }
      if (rnd_below(z, 8) == 0) {
        planner_reset_filters(p);
      }
      break;
    }
  }
  check_guard_state(z, p);
}

static void summary(fuzz_t *z) {
  static const char *const names[4] = {"ground", "hovering", "ready", "stopping"};
  fmt_t f;
  fmt_reset(&f);
  fmt_str(&f, "fuzz coverage: ticks");
  for (int s = 0; s < 4; s++) {
    fmt_str(&f, " ");
    fmt_str(&f, names[s]);
    fmt_str(&f, " ");
    fmt_uint(&f, z->ticks_in_state[s]);
  }
  fmt_str(&f, "; velocity setpoints ");
  fmt_uint(&f, z->setpoints[SM_SETPOINT_VELOCITY]);
  fmt_str(&f, "; packets accepted ");
  fmt_uint(&f, z->packets_accepted);
  fmt_str(&f, "; decodes ok ");
  fmt_uint(&f, z->decoded_ok);
  z->write(f.buf);
  fmt_reset(&f);
  fmt_str(&f, "fuzz guard coverage: ticks driving ");
  fmt_uint(&f, z->guard_ticks);
  fmt_str(&f, " (with a side ");
  fmt_uint(&f, z->guard_steering);
  fmt_str(&f, "); observations accepted ");
  fmt_uint(&f, z->guard_observed);
  fmt_str(&f, ", refused ");
  fmt_uint(&f, z->guard_refused);
  fmt_str(&f, "; discs at most ");
  fmt_int(&f, z->guard_discs_most);
  z->write(f.buf);
  fmt_reset(&f);
  fmt_str(&f, "fuzz: ");
  fmt_uint(&f, z->iteration);
  fmt_str(&f, " iterations, ");
  fmt_int(&f, z->violations);
  fmt_str(&f, z->violations == 0 ? " violations: PASS" : " violations: FAIL");
  z->write(f.buf);
}

static fuzz_t fuzz; /* ~2.5 KB, and the sm inside must outlive every call */

int fuzz_run(uint64_t iterations, void (*write)(const char *line)) {
  fuzz_t *z = &fuzz;
  memset(z, 0, sizeof *z);
  z->rng = FUZZ_SEED;
  z->write = write;
  /* Start near the uint32 wrap so the timeouts are checked across it. */
  z->now_ms = 0xFFFFFFFFu - 60000u;
  z->planner_now_ms = 0xFFFFFFFFu - 60000u;
  planner_config_t guard_cfg;
  planner_config_default(&guard_cfg);
  guard_cfg.mode = PLANNER_MODE_GUARD;
  sm_init(&z->sm, NULL, NULL);
  planner_init(&z->planner, NULL);
  planner_init(&z->guard, &guard_cfg);
  for (z->iteration = 0; z->iteration < iterations; z->iteration++) {
    if (z->iteration == iterations / 2) {
      /* The second half flies the guard mode the app boots in. */
      sm_init(&z->sm, NULL, &guard_cfg);
    }
    uint32_t r = rnd_below(z, 100);
    if (r < 30) {
      packet_iteration(z);
    } else if (r < 72) {
      step_iteration(z);
    } else if (r < 82) {
      planner_iteration(z);
    } else {
      mode_iteration(z);
    }
  }
  summary(z);
  return z->violations;
}
