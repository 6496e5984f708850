/* nanonav onboard state machine: see sm.h for the states, the failsafes and
 * the division of work with app_main.c. sm_step() is the firmware's pattern:
 * first handle transitions, then handle actions, with a default that falls
 * back to the safe action (hold position). */
#include "sm.h"

#include <math.h>

/* Takeoff heights the OCU may ask for, m: above the floor effect, below the
 * ceiling of an office room. */
#define SM_MIN_HEIGHT 0.1f
#define SM_MAX_HEIGHT 2.0f

/* Milliseconds since `since` on a wrapping clock; 0 if `since` is later than
 * `now`. The firmware stamps a packet when it arrives and runs the tick on its
 * schedule, so a packet may be a few ms newer than the tick that reads it:
 * that is no timeout, and must not wrap into one. */
static uint32_t elapsed_ms(uint32_t now, uint32_t since) {
  int32_t d = (int32_t)(now - since);
  return d > 0 ? (uint32_t)d : 0u;
}

static float seconds(uint32_t ms) { return (float)ms * 0.001f; }

/* A ramp starts from the estimated height, within what a room can hold: an
 * estimate gone wild must not stretch a landing for minutes. */
static float ramp_start(float z) {
  return z < 0.0f ? 0.0f : (z > 2.0f * SM_MAX_HEIGHT ? 2.0f * SM_MAX_HEIGHT : z);
}

static bool pose_finite(const sm_pose_t *p) {
  return isfinite(p->x) && isfinite(p->y) && isfinite(p->z) &&
         isfinite(p->yaw_deg);
}

static void emit(sm_t *sm, sm_event_t event) {
  sm->last_event = (uint8_t)event;
  sm->event_count++;
  sm->state_dirty = true;
}

/* What TAKEOFF needs of the firmware's checks (the estimator settles after). */
static bool can_take_off(const sm_t *sm) {
  const uint8_t needed = SM_CHECK_POSITIONING | SM_CHECK_SUPERVISOR;
  return (sm->checks & needed) == needed;
}

void sm_config_default(sm_config_t *cfg) {
  cfg->takeoff_height = 0.3f;
  cfg->climb_rate = 0.4f;
  cfg->land_rate = 0.3f;
  cfg->height_tolerance = 0.05f;
  cfg->landed_height = 0.05f;
  cfg->perception_timeout_ms = 500;
  cfg->link_timeout_ms = 3000;
  cfg->land_settle_ms = 2000;
  cfg->state_period_ms = 250;
  cfg->preflight_timeout_ms = 3000;
  cfg->release_ms = 500;
  cfg->flight_area_m = 50.0f;
  cfg->resume_frames = 3;
}

int sm_config_check(const sm_config_t *cfg) {
  /* takeoff_height, climb_rate, land_rate, height_tolerance, landed_height:
   * the two thresholds stay below the lowest flight height (0.1 m), or a
   * takeoff would end at once. NaN and inf fail every comparison. */
  static const float lo[] = {SM_MIN_HEIGHT, 1e-3f, 1e-3f, 1e-3f, 1e-3f};
  static const float hi[] = {SM_MAX_HEIGHT, 2.0f, 2.0f, 0.09f, 0.09f};
  const float v[] = {cfg->takeoff_height, cfg->climb_rate, cfg->land_rate,
                     cfg->height_tolerance, cfg->landed_height};
  for (unsigned i = 0; i < sizeof v / sizeof v[0]; i++) {
    if (!(v[i] >= lo[i] && v[i] <= hi[i])) {
      return SM_ERR_INVALID;
    }
  }
  bool ok = cfg->perception_timeout_ms > 0 && cfg->link_timeout_ms > 0 &&
            cfg->state_period_ms > 0 && cfg->preflight_timeout_ms > 0 &&
            cfg->flight_area_m >= 1.0f && cfg->flight_area_m <= 1000.0f &&
            cfg->resume_frames >= 1 && cfg->resume_frames <= 100;
  return ok ? SM_OK : SM_ERR_INVALID;
}

void sm_init(sm_t *sm, const sm_config_t *cfg, const planner_config_t *pcfg) {
  *sm = (sm_t){0};
  if (cfg != 0 && sm_config_check(cfg) == SM_OK) {
    sm->cfg = *cfg;
  } else {
    sm_config_default(&sm->cfg);
  }
  planner_init(&sm->planner, pcfg);
  sm->state = SM_STATE_GROUND;
  sm->target_height = sm->cfg.takeoff_height;
  sm->last_cmd_result = SM_RESULT_NONE;
  sm->checks = SM_CHECKS_ALL;
  sm->state_dirty = true; /* announce the boot state */
}

void sm_set_checks(sm_t *sm, uint8_t checks) {
  const bool could = can_take_off(sm);
  sm->checks = (uint8_t)(checks & SM_CHECKS_ALL);
  if (can_take_off(sm) != could) {
    sm->state_dirty = true; /* STATE's CAN_TAKE_OFF changed */
  }
}

/* ---- transitions started by the OCU or by a failsafe ---- */

static void begin_landing(sm_t *sm, uint32_t now_ms) {
  sm->state = SM_STATE_STOPPING;
  sm->climbing = false;
  sm->perception_hold = false;
  sm->phase_start_ms = now_ms;
  sm->ramp_z = ramp_start(sm->last_pose.z);
  sm->hold = sm->last_pose;
  sm->state_dirty = true;
}

/* Motors off at once, from any state: the flight (if any) is over. */
static void cut_motors(sm_t *sm, uint32_t now_ms) {
  if (sm->airborne || sm->climbing || sm->state != SM_STATE_GROUND) {
    sm->ground_since_ms = now_ms;
  }
  sm->state = SM_STATE_GROUND;
  sm->climbing = false;
  sm->airborne = false;
  sm->preflight = false;
  sm->perception_hold = false;
}

static void emergency_stop(sm_t *sm, uint32_t now_ms) {
  cut_motors(sm, now_ms);
  sm->ground_since_ms = now_ms; /* motors off for release_ms, even on the ground */
  sm->emergency = true;
  emit(sm, SM_EVENT_EMERGENCY_STOP);
}

/* The climb of a takeoff, once the pre-flight checks passed. */
static void begin_climb(sm_t *sm, uint32_t now_ms) {
  sm->preflight = false;
  sm->climbing = true;
  sm->airborne = true;
  sm->has_flown = true;
  sm->phase_start_ms = now_ms;
  sm->ramp_z = ramp_start(sm->last_pose.z);
  sm->hold = sm->last_pose;
  sm->state_dirty = true;
}

static sm_result_t apply_command(sm_t *sm, uint32_t now_ms,
                                 const nav_command_t *cmd) {
  switch (cmd->command) {
  case NAV_CMD_TAKEOFF: {
    if (sm->state != SM_STATE_GROUND || sm->climbing || sm->preflight) {
      return SM_RESULT_REFUSED_STATE;
    }
    float height = cmd->arg == 0.0f ? sm->cfg.takeoff_height : cmd->arg;
    if (!(height >= SM_MIN_HEIGHT && height <= SM_MAX_HEIGHT)) {
      return SM_RESULT_REFUSED_ARG;
    }
    if (!can_take_off(sm)) {
      return SM_RESULT_REFUSED_PREFLIGHT;
    }
    sm->target_height = height;
    sm->emergency = false;
    sm->crashed = false;
    sm->preflight = true; /* sm_step resets the estimator, then climbs */
    sm->reset_sent = false;
    sm->phase_start_ms = now_ms;
    return SM_RESULT_ACCEPTED;
  }
  case NAV_CMD_START:
    if (sm->state != SM_STATE_HOVERING) {
      return SM_RESULT_REFUSED_STATE;
    }
    if (!sm->plan_loaded || sm->planner.done) {
      return SM_RESULT_REFUSED_NO_PLAN;
    }
    sm->state = SM_STATE_READY;
    sm->perception_hold = false;
    sm->last_detection_ms = now_ms; /* perception gets its full timeout */
    return SM_RESULT_ACCEPTED;
  case NAV_CMD_STOP:
    if (sm->preflight) {
      sm->preflight = false; /* still on the ground: nothing to land */
      return SM_RESULT_ACCEPTED;
    }
    if (!(sm->climbing || sm->state == SM_STATE_HOVERING ||
          sm->state == SM_STATE_READY)) {
      return SM_RESULT_REFUSED_STATE;
    }
    begin_landing(sm, now_ms);
    return SM_RESULT_ACCEPTED;
  default:
    /* The decoder rejects unknown commands; refuse rather than guess. */
    return SM_RESULT_REFUSED_STATE;
  }
}

/* The handlers return whether the packet counts as link (see sm.h). */

static bool handle_command(sm_t *sm, uint32_t now_ms, const nav_command_t *cmd) {
  if (cmd->command == NAV_CMD_EMERGENCY) {
    /* Always obeyed, repeats included: cutting the motors twice is harmless. */
    emergency_stop(sm, now_ms);
    sm->last_cmd_seq = cmd->seq;
    sm->have_cmd = true;
    sm->last_cmd_result = SM_RESULT_ACCEPTED;
    return true;
  }
  if (sm->have_cmd && cmd->seq == sm->last_cmd_seq) {
    /* A resend of a command already handled: answer again, change nothing.
     * The resent accepted command is the OCU's keep-alive. */
    sm->state_dirty = true;
    return sm->last_cmd_result == SM_RESULT_ACCEPTED;
  }
  sm_result_t result = apply_command(sm, now_ms, cmd);
  if (result == SM_RESULT_ACCEPTED && cmd->command == NAV_CMD_START) {
    /* The planner takes over from S = 1: frames seen on the ground or while
     * hovering must not steer the first metres. */
    planner_reset_filters(&sm->planner);
  }
  if (result == SM_RESULT_ACCEPTED && cmd->command == NAV_CMD_TAKEOFF) {
    sm->have_frame = false; /* a new flight, maybe a new OCU: frames restart */
  }
  sm->last_cmd_seq = cmd->seq;
  sm->have_cmd = true;
  sm->last_cmd_result = (uint8_t)result;
  emit(sm, result == SM_RESULT_ACCEPTED ? SM_EVENT_COMMAND_ACCEPTED
                                        : SM_EVENT_COMMAND_REFUSED);
  return result == SM_RESULT_ACCEPTED;
}

static bool handle_detection(sm_t *sm, uint32_t now_ms,
                             const nav_detection_t *det) {
  if (sm->have_frame && (int32_t)(det->frame_seq - sm->last_frame_seq) <= 0) {
    /* A resent or reordered older frame: the planner has seen newer. */
    return false;
  }
  /* The frame's capture time on the drone's clock: the OCU's estimate of its
   * age, less nothing for the radio (a few ms). */
  const uint32_t capture_ms =
      det->age_ms == NAV_AGE_UNKNOWN ? now_ms : now_ms - det->age_ms;
  /* A frame of the climb is seen from below the flight height. A box cut
   * at its top there would be ranged from its width and placed short, and
   * an empty frame says little of what the flight height will see: the
   * guard gets neither (they still count as perception). A box in full
   * view is ranged by its height, which the camera's height does not
   * change, and the guard gets it: with none of the climb's frames it
   * started to fly blind, its first level frame still 0.3 s old (a large
   * 0.6 m in front went unseen and was hit), and it turned late round what
   * it then saw. The paper mode reads only the box's width, and gets every
   * frame as it always has. */
  const bool from_climb =
      sm->planner.cfg.mode == PLANNER_MODE_GUARD &&
      (sm->climbing || ((sm->state == SM_STATE_HOVERING || sm->state == SM_STATE_READY) &&
                        (int32_t)(capture_ms - sm->level_since_ms) < 0));
  const bool withheld =
      from_climb && (det->obstacle_class == NAV_CLASS_NONE ||
                     !planner_box_in_full_view(det->xm, det->ym, det->xM, det->yM,
                                               (float)det->img_w, (float)det->img_h));
  if (!withheld &&
      planner_observe(&sm->planner, det->obstacle_class, det->xm, det->ym, det->xM,
                      det->yM, (float)det->img_w, (float)det->img_h, det->score,
                      capture_ms) != PLANNER_OK) {
    return false; /* cannot happen after the decoder's checks; never fly on it */
  }
  sm->last_detection_ms = now_ms;
  sm->last_frame_seq = det->frame_seq;
  sm->have_frame = true;
  if (sm->perception_hold && ++sm->resume_count >= sm->cfg.resume_frames) {
    sm->perception_hold = false;
    emit(sm, SM_EVENT_PERCEPTION_RESUMED);
  }
  return true;
}

static bool in_area(const sm_t *sm, const float *xy, int count) {
  const float a = sm->cfg.flight_area_m;
  for (int i = 0; i < 2 * count; i++) {
    if (!(xy[i] >= -a && xy[i] <= a)) {
      return false;
    }
  }
  return true;
}

static bool handle_waypoints(sm_t *sm, const nav_waypoints_t *wp) {
  if (sm->plan_loaded && wp->plan_id == sm->plan_id &&
      wp->total == sm->planner.waypoint_count) {
    sm->state_dirty = true; /* a resent chunk of the loaded plan */
    return true;
  }
  if (sm->state == SM_STATE_READY || wp->total > PLANNER_MAX_WAYPOINTS) {
    /* Never swap the plan under a flying planner: the OCU stops first. */
    emit(sm, SM_EVENT_PLAN_REFUSED);
    return false;
  }
  if (!in_area(sm, wp->xy, wp->count)) {
    /* The decoder takes any finite number; 1e30 m is no waypoint. */
    sm->plan_rx_total = 0;
    sm->plan_rx_mask = 0;
    emit(sm, SM_EVENT_PLAN_OUT_OF_AREA);
    return false;
  }
  if (sm->plan_rx_total == 0 || wp->plan_id != sm->plan_rx_id ||
      wp->total != sm->plan_rx_total) {
    sm->plan_rx_id = wp->plan_id;
    sm->plan_rx_total = wp->total;
    sm->plan_rx_mask = 0;
  }
  for (int i = 0; i < wp->count; i++) {
    int index = wp->first + i;
    sm->plan_rx_xy[2 * index] = wp->xy[2 * i];
    sm->plan_rx_xy[2 * index + 1] = wp->xy[2 * i + 1];
    sm->plan_rx_mask = (uint16_t)(sm->plan_rx_mask | (1u << index));
  }
  uint16_t full = (uint16_t)((1u << sm->plan_rx_total) - 1u);
  if (sm->plan_rx_mask != full) {
    return true;
  }
  bool loaded = planner_set_waypoints(&sm->planner, sm->plan_rx_xy,
                                      sm->plan_rx_total) == PLANNER_OK;
  if (loaded) {
    sm->plan_id = sm->plan_rx_id;
    sm->plan_loaded = true;
    emit(sm, SM_EVENT_PLAN_LOADED);
  } else {
    emit(sm, SM_EVENT_PLAN_REFUSED);
  }
  sm->plan_rx_total = 0;
  sm->plan_rx_mask = 0;
  return loaded;
}

int sm_handle_packet(sm_t *sm, uint32_t now_ms, const uint8_t *buf,
                     size_t len) {
  int rc = nav_peek_type(buf, len);
  bool link = false;
  if (rc >= 0) {
    switch (rc) {
    case NAV_MSG_COMMAND: {
      nav_command_t cmd;
      rc = nav_decode_command(buf, len, &cmd);
      if (rc >= 0) {
        link = handle_command(sm, now_ms, &cmd);
      }
      break;
    }
    case NAV_MSG_DETECTION: {
      nav_detection_t det;
      rc = nav_decode_detection(buf, len, &det);
      if (rc >= 0) {
        link = handle_detection(sm, now_ms, &det);
      }
      break;
    }
    case NAV_MSG_WAYPOINTS: {
      nav_waypoints_t wp;
      rc = nav_decode_waypoints(buf, len, &wp);
      if (rc >= 0) {
        link = handle_waypoints(sm, &wp);
      }
      break;
    }
    default:
      rc = NAV_ERR_TYPE; /* downlink types, or unknown */
      break;
    }
  }
  if (rc < 0) {
    sm->rx_errors++;
    return rc;
  }
  if (link) {
    sm->last_uplink_ms = now_ms;
  }
  return NAV_OK;
}

/* ---- the control tick ---- */

static void set_position(sm_output_t *out, sm_setpoint_kind_t kind,
                         const sm_pose_t *at, float z) {
  out->setpoint = kind;
  out->x = at->x;
  out->y = at->y;
  out->z = z;
  out->yaw_deg = at->yaw_deg;
}

void sm_step(sm_t *sm, uint32_t now_ms, const sm_pose_t *pose,
             sm_output_t *out) {
  const bool pose_ok = pose != 0 && pose_finite(pose);
  if (pose_ok) {
    sm->last_pose = *pose;
    planner_record_pose(&sm->planner, now_ms, pose->x, pose->y, pose->yaw_deg);
  }
  if (!sm->clock_started) {
    sm->clock_started = true;
    sm->last_uplink_ms = now_ms;
    sm->last_detection_ms = now_ms;
    sm->last_state_ms = now_ms;
  }
  const sm_pose_t *now_pose = &sm->last_pose;
  *out = (sm_output_t){0};
  out->plan.safety = sm->planner.safety;
  out->plan.v_rep = sm->planner.v_rep;
  out->plan.risk = sm->planner.risk;
  out->plan.waypoint_index = sm->planner.waypoint_index;
  out->plan.done = sm->planner.done;

  /* Handle transitions. */
  if (sm->airborne && !(sm->checks & SM_CHECK_SUPERVISOR)) {
    /* Tumbled, crashed or locked: the supervisor has the motors already;
     * landing is no longer possible, so stop asking for thrust. */
    cut_motors(sm, now_ms);
    sm->crashed = true;
    emit(sm, SM_EVENT_CRASHED);
  }
  if (sm->preflight) {
    if (!sm->reset_sent) {
      out->reset_estimator = true; /* the checks seen next tick follow it */
      sm->reset_sent = true;
    } else if ((sm->checks & SM_CHECKS_ALL) == SM_CHECKS_ALL) {
      begin_climb(sm, now_ms);
    } else if (elapsed_ms(now_ms, sm->phase_start_ms) > sm->cfg.preflight_timeout_ms) {
      sm->preflight = false;
      emit(sm, SM_EVENT_PREFLIGHT_FAILED);
    }
  }
  if (sm->airborne && sm->state != SM_STATE_STOPPING &&
      elapsed_ms(now_ms, sm->last_uplink_ms) > sm->cfg.link_timeout_ms) {
    begin_landing(sm, now_ms);
    emit(sm, SM_EVENT_LINK_LOST);
  }
  if (sm->climbing &&
      now_pose->z >= sm->target_height - sm->cfg.height_tolerance) {
    sm->climbing = false;
    sm->state = SM_STATE_HOVERING;
    sm->level_since_ms = now_ms;
    sm->hold.x = now_pose->x;
    sm->hold.y = now_pose->y;
    sm->hold.yaw_deg = now_pose->yaw_deg;
    emit(sm, SM_EVENT_HOVERING);
  }
  if (sm->state == SM_STATE_STOPPING) {
    /* In float seconds: a huge (finite) estimate must not overflow a cast. */
    float limit_s = sm->ramp_z / sm->cfg.land_rate + seconds(sm->cfg.land_settle_ms);
    if (now_pose->z <= sm->cfg.landed_height ||
        seconds(elapsed_ms(now_ms, sm->phase_start_ms)) > limit_s) {
      cut_motors(sm, now_ms);
      emit(sm, SM_EVENT_LANDED);
    }
  }
  if (sm->state == SM_STATE_READY && !sm->perception_hold &&
      elapsed_ms(now_ms, sm->last_detection_ms) > sm->cfg.perception_timeout_ms) {
    sm->perception_hold = true;
    sm->resume_count = 0;
    sm->hold = *now_pose;
    emit(sm, SM_EVENT_PERCEPTION_LOST);
  }
  bool drive = sm->state == SM_STATE_READY && !sm->perception_hold &&
               !sm->planner.done && pose_ok;
  if (drive) {
    planner_tick(&sm->planner, now_ms, pose->x, pose->y, pose->yaw_deg, &out->plan);
    if (out->plan.event == PLANNER_EVENT_WAYPOINT_REACHED) {
      emit(sm, SM_EVENT_WAYPOINT_REACHED);
    } else if (out->plan.event == PLANNER_EVENT_FINAL_REACHED) {
      /* Hold on the target itself, not where the estimate crossed the radius. */
      int last = sm->planner.waypoint_count - 1;
      sm->hold.x = sm->planner.waypoints[2 * last];
      sm->hold.y = sm->planner.waypoints[2 * last + 1];
      sm->hold.yaw_deg = now_pose->yaw_deg;
      emit(sm, SM_EVENT_FINAL_REACHED);
    }
  } else if (sm->state == SM_STATE_READY && !pose_ok && !sm->perception_hold &&
             !sm->planner.done) {
    sm->hold = *now_pose; /* no estimate this tick: stay where we last were */
  }

  /* Handle actions. */
  switch (sm->state) {
  case SM_STATE_GROUND:
    if (sm->climbing) {
      float z = sm->ramp_z +
                sm->cfg.climb_rate * seconds(elapsed_ms(now_ms, sm->phase_start_ms));
      set_position(out, SM_SETPOINT_CLIMB, &sm->hold,
                   z < sm->target_height ? z : sm->target_height);
    } else {
      /* After a landing, a crash or an emergency the motors are held off
       * for release_ms, then the commander is given back (NONE), as before
       * the first flight and during the pre-flight checks. */
      bool ending = (sm->has_flown || sm->emergency) && !sm->preflight &&
                    elapsed_ms(now_ms, sm->ground_since_ms) < sm->cfg.release_ms;
      out->setpoint = ending ? SM_SETPOINT_MOTORS_OFF : SM_SETPOINT_NONE;
    }
    break;
  case SM_STATE_HOVERING:
    set_position(out, SM_SETPOINT_HOLD, &sm->hold, sm->target_height);
    break;
  case SM_STATE_READY:
    if (drive) {
      set_position(out, SM_SETPOINT_VELOCITY, now_pose, sm->target_height);
      out->vx = out->plan.v_forward; /* vy stays 0: the planner flies forward */
      out->yaw_rate = out->plan.yaw_rate;
    } else {
      set_position(out, SM_SETPOINT_HOLD, &sm->hold, sm->target_height);
    }
    break;
  case SM_STATE_STOPPING: {
    float z = sm->ramp_z -
              sm->cfg.land_rate * seconds(elapsed_ms(now_ms, sm->phase_start_ms));
    set_position(out, SM_SETPOINT_LAND, &sm->hold, z > 0.0f ? z : 0.0f);
    break;
  }
  default:
    set_position(out, SM_SETPOINT_HOLD, now_pose, now_pose->z);
    break;
  }

  out->emergency = sm->emergency;
  if (elapsed_ms(now_ms, sm->last_state_ms) >= sm->cfg.state_period_ms) {
    sm->state_dirty = true; /* heartbeat: a lost STATE is repaired */
  }
  if (sm->state_dirty) {
    out->send_state = true;
    sm->state_dirty = false;
    sm->last_state_ms = now_ms;
  }
}

void sm_state_message(const sm_t *sm, uint32_t now_ms, nav_state_t *msg) {
  msg->state = (uint8_t)sm->state;
  msg->event = sm->last_event;
  msg->event_count = sm->event_count;
  msg->waypoint_index = (uint8_t)sm->planner.waypoint_index;
  msg->waypoint_count = (uint8_t)sm->planner.waypoint_count;
  msg->plan_id = sm->plan_id;
  msg->last_cmd_seq = sm->last_cmd_seq;
  msg->last_cmd_result = sm->last_cmd_result;
  msg->flags = (uint8_t)((sm->airborne ? SM_FLAG_AIRBORNE : 0) |
                         (sm->perception_hold ? SM_FLAG_PERCEPTION_HOLD : 0) |
                         (sm->planner.done ? SM_FLAG_PLAN_DONE : 0) |
                         (sm->emergency ? SM_FLAG_EMERGENCY : 0) |
                         (sm->preflight ? SM_FLAG_PREFLIGHT : 0) |
                         (sm->crashed ? SM_FLAG_CRASHED : 0) |
                         (can_take_off(sm) ? SM_FLAG_CAN_TAKE_OFF : 0));
  msg->rx_errors = sm->rx_errors;
  msg->time_ms = now_ms;
}

void sm_plan_message(const sm_t *sm, uint32_t now_ms, const sm_output_t *out,
                     nav_plan_t *msg) {
  msg->time_ms = now_ms;
  msg->frame_seq = sm->last_frame_seq;
  msg->v_forward = out->plan.v_forward;
  msg->yaw_rate = out->plan.yaw_rate;
  msg->safety = out->plan.safety;
  msg->v_rep = out->plan.v_rep;
  msg->risk = out->plan.risk;
}

/* sm.h spells the sizes out for cffi, which reads no preprocessor macros. */
_Static_assert(sizeof(((sm_downlink_t *)0)->data[0]) == NAV_MTU, "packet size");
_Static_assert(sizeof(((sm_downlink_t *)0)->len) == SM_MAX_DOWNLINK, "packets");

static void add_packet(sm_downlink_t *dl, int n) {
  if (n > 0) {
    dl->len[dl->count++] = (uint8_t)n;
  }
}

int sm_downlink(sm_t *sm, uint32_t now_ms, const sm_pose_t *pose,
                const sm_output_t *out, sm_downlink_t *dl) {
  dl->count = 0;
  if (out->send_state) {
    nav_state_t st;
    sm_state_message(sm, now_ms, &st);
    add_packet(dl, nav_encode_state(&st, dl->data[dl->count], NAV_MTU));
  }
  /* A period is due when the time since the last send reaches it, less
   * half a tick: ticks that run a millisecond early keep the rate. */
  if (!sm->downlink_started ||
      elapsed_ms(now_ms, sm->last_pose_ms) + 5u >= SM_POSE_PERIOD_MS) {
    const nav_pose_t p = {now_ms, pose->x, pose->y, pose->z, pose->yaw_deg};
    int n = nav_encode_pose(&p, dl->data[dl->count], NAV_MTU);
    add_packet(dl, n);
    if (n > 0) {
      sm->last_pose_ms = now_ms;
    }
  }
  const uint32_t plan_period = out->setpoint == SM_SETPOINT_VELOCITY
                                   ? SM_PLAN_PERIOD_MS
                                   : SM_PLAN_IDLE_PERIOD_MS;
  if (!sm->downlink_started ||
      elapsed_ms(now_ms, sm->last_plan_ms) + 5u >= plan_period) {
    nav_plan_t plan;
    sm_plan_message(sm, now_ms, out, &plan);
    add_packet(dl, nav_encode_plan(&plan, dl->data[dl->count], NAV_MTU));
    sm->last_plan_ms = now_ms;
  }
  sm->downlink_started = true;
  return dl->count;
}
/* The planner takes the protocol's class numbers as they are. */
_Static_assert(PLANNER_CLASS_NONE == NAV_CLASS_NONE, "no-obstacle class");
_Static_assert(PLANNER_CLASSES == NAV_CLASS_COLUMN + 1, "obstacle classes");
