/*
 * nanonav Crazyflie app: the firmware glue around the portable core.
 *
 * sm.c (which owns planner.c and decodes the uplink with nav_protocol.c)
 * decides everything; this file only moves bytes and numbers:
 *   app channel -> sm_handle_packet,
 *   stateEstimate (log) -> sm_step every 10 ms -> commanderSetSetpoint,
 *   sm / planner -> STATE, POSE, PLAN on the app channel,
 *   PARAM group nanonav -> planner and state-machine configuration,
 *   LOG group nanonav <- the planner's outputs, for cfclient's plotter.
 *
 * Commander priority: COMMANDER_PRIORITY_HIGHLEVEL, the lowest active one.
 * The commander accepts a setpoint only at a priority >= the current one, so
 * a pilot's CRTP setpoints (cfclient or cflib, a gamepad) and an external
 * receiver always win over the app: taking over by hand needs no cooperation
 * from the app, which is what you want from an autonomous flyer in a lab.
 * Setpoints above HIGHLEVEL would also stop the high-level commander.
 * The cost: while a client streams CRTP setpoints (an input device selected
 * in cfclient), the app is overridden until that client sends
 * notifySetpointsStop.
 *
 * Motors off: a zeroed setpoint_t is modeDisable on every axis with zero
 * thrust, the commander's own "null setpoint" (commander.c), which the
 * controller turns into stopped motors. It is re-sent every tick like any
 * setpoint, so the supervisor's setpoint watchdog never fires. The firmware's
 * emergency-stop path (crtpSupervisorSetEmergencyStop) is not used: it locks
 * the drone until a reboot, whereas the OCU may take off again after an
 * emergency stop (sm.h).
 */
#include <math.h>
#include <stdbool.h>
#include <stdint.h>
#include <string.h>

#include "FreeRTOS.h"
#include "task.h"

#include "app.h"
#include "app_channel.h"
#include "commander.h"
#include "log.h"
#include "param.h"

#define DEBUG_MODULE "NANONAV"
#include "debug.h"

#include "nav_protocol.h"
#include "planner.h"
#include "sm.h"

/* The control tick; sm.c's timeouts assume it is about 10 ms. */
#define NANONAV_TICK_MS 10u
#define NANONAV_PRIORITY COMMANDER_PRIORITY_HIGHLEVEL

/* Tuning limits of the PARAM group, tighter than planner_config_check's. */
#define NANONAV_K_VEL_MAX 10.0f /* the paper sweeps 0.5 .. 2 */
#define NANONAV_V_MAX_MAX 2.0f  /* m/s, far above the paper's 1 m/s */

static sm_t sm; /* ~450 bytes: static, not on the 1.4 KB task stack */

/* PARAM nanonav: written by the param task, applied by this task. */
static float pKVel;
static float pAlpha;
static float pBeta;
static float pVMax;
static float pMarginPx;
static float pHeight;
static uint32_t pPerceptionTimeoutMs;
static uint32_t pLinkTimeoutMs;
static volatile bool paramsChanged;

/* LOG nanonav: this tick's planner output and the state. */
static float logVd;
static float logYawRate;
static float logSafety;
static float logVRep;
static float logRisk;
static uint8_t logState;
static uint8_t logWaypoint;
static uint8_t logFlags;

static logVarId_t idX, idY, idZ, idYaw;

/* Runs in the param task: only flag the change, never touch sm there. */
static void onParamChanged(void) { paramsChanged = true; }

static void paramsFromConfig(void) {
  pKVel = sm.planner.cfg.k_vel;
  pAlpha = sm.planner.cfg.alpha;
  pBeta = sm.planner.cfg.beta;
  pVMax = sm.planner.cfg.v_max;
  pMarginPx = sm.planner.cfg.margin_px;
  pHeight = sm.cfg.takeoff_height;
  pPerceptionTimeoutMs = sm.cfg.perception_timeout_ms;
  pLinkTimeoutMs = sm.cfg.link_timeout_ms;
}

/* Validates the PARAM values as a whole and applies them, or puts the
 * active values back into the params. A new height applies from the next
 * takeoff; the gains and timeouts at once. */
static void applyParams(void) {
  paramsChanged = false;
  planner_config_t pcfg = sm.planner.cfg;
  pcfg.k_vel = pKVel;
  pcfg.alpha = pAlpha;
  pcfg.beta = pBeta;
  pcfg.v_max = pVMax;
  pcfg.margin_px = pMarginPx;
  sm_config_t scfg = sm.cfg;
  scfg.takeoff_height = pHeight;
  scfg.perception_timeout_ms = pPerceptionTimeoutMs;
  scfg.link_timeout_ms = pLinkTimeoutMs;

  bool ok = pcfg.k_vel <= NANONAV_K_VEL_MAX && pcfg.v_max <= NANONAV_V_MAX_MAX &&
            planner_config_check(&pcfg) == PLANNER_OK && sm_config_check(&scfg) == SM_OK;
  if (ok) {
    (void)planner_set_config(&sm.planner, &pcfg);
    sm.cfg = scfg;
  } else {
    DEBUG_PRINT("nanonav: parameters out of range, kept the active ones\n");
  }
  paramsFromConfig();
}

static void readPose(sm_pose_t *pose) {
  if (logVarIdIsValid(idX) && logVarIdIsValid(idY) && logVarIdIsValid(idZ) &&
      logVarIdIsValid(idYaw)) {
    pose->x = logGetFloat(idX);
    pose->y = logGetFloat(idY);
    pose->z = logGetFloat(idZ);
    pose->yaw_deg = logGetFloat(idYaw);
  } else {
    /* No estimator variables: sm_step treats a non-finite pose as lost. */
    pose->x = pose->y = pose->z = pose->yaw_deg = NAN;
  }
}

static void setPosition(setpoint_t *sp, const sm_output_t *out) {
  sp->mode.x = modeAbs;
  sp->mode.y = modeAbs;
  sp->mode.z = modeAbs;
  sp->position.x = out->x;
  sp->position.y = out->y;
  sp->position.z = out->z;
  sp->mode.yaw = modeAbs;
  sp->attitude.yaw = out->yaw_deg;
}

static void applySetpoint(const sm_output_t *out, sm_setpoint_kind_t *last) {
  setpoint_t sp;
  memset(&sp, 0, sizeof sp);
  switch (out->setpoint) {
    case SM_SETPOINT_NONE:
      /* Give the commander back once, if the app had been commanding. */
      if (*last != SM_SETPOINT_NONE) {
        commanderRelaxPriority();
      }
      *last = SM_SETPOINT_NONE;
      return;
    case SM_SETPOINT_CLIMB:
    case SM_SETPOINT_HOLD:
    case SM_SETPOINT_LAND:
      setPosition(&sp, out);
      break;
    case SM_SETPOINT_VELOCITY:
      /* Hover-style: body-frame velocity, absolute height, yaw rate. */
      sp.mode.x = modeVelocity;
      sp.mode.y = modeVelocity;
      sp.velocity.x = out->vx;
      sp.velocity.y = out->vy;
      sp.velocity_body = true;
      sp.mode.z = modeAbs;
      sp.position.z = out->z;
      sp.mode.yaw = modeVelocity;
      sp.attitudeRate.yaw = out->yaw_rate;
      break;
    case SM_SETPOINT_MOTORS_OFF:
      break; /* the zeroed setpoint: motors off */
    default:
      /* Unknown kind: hold where the state machine says, the safe action. */
      setPosition(&sp, out);
      break;
  }
  *last = out->setpoint;
  commanderSetSetpoint(&sp, NANONAV_PRIORITY);
}

static void updateLog(const sm_output_t *out, const nav_state_t *st) {
  logVd = out->plan.v_forward;
  logYawRate = out->plan.yaw_rate;
  logSafety = out->plan.safety;
  logVRep = out->plan.v_rep;
  logRisk = out->plan.risk;
  logState = st->state;
  logWaypoint = st->waypoint_index;
  logFlags = st->flags;
}

/* STATE first: it is the one the OCU must not miss. */
static void sendTelemetry(uint32_t nowMs, const sm_pose_t *pose, const sm_output_t *out) {
  sm_downlink_t dl;
  sm_downlink(&sm, nowMs, pose, out, &dl);
  for (int i = 0; i < dl.count; i++) {
    if (!appchannelSendDataPacket(dl.data[i], dl.len[i]) && i == 0 && out->send_state) {
      sm.state_dirty = true; /* queue full: STATE goes again next tick */
    }
  }
}

void appMain(void) {
  sm_init(&sm, NULL, NULL);
  paramsFromConfig();
  idX = logGetVarId("stateEstimate", "x");
  idY = logGetVarId("stateEstimate", "y");
  idZ = logGetVarId("stateEstimate", "z");
  idYaw = logGetVarId("stateEstimate", "yaw");
  DEBUG_PRINT("nanonav: waiting for the OCU on the app channel\n");

  uint8_t rx[NAV_MTU];
  sm_setpoint_kind_t lastKind = SM_SETPOINT_NONE;
  TickType_t nextTick = xTaskGetTickCount() + M2T(NANONAV_TICK_MS);

  for (;;) {
    /* Until the next tick, handle packets as they come (the queue holds 10). */
    int32_t wait = (int32_t)(nextTick - xTaskGetTickCount());
    if (wait > 0) {
      size_t len = appchannelReceiveDataPacket(rx, sizeof rx, (int)T2M(wait));
      if (len > 0) {
        (void)sm_handle_packet(&sm, T2M(xTaskGetTickCount()), rx, len);
      }
      continue;
    }

    const uint32_t nowMs = T2M(nextTick);
    if (paramsChanged) {
      applyParams();
    }
    sm_pose_t pose;
    readPose(&pose);
    sm_output_t out;
    sm_step(&sm, nowMs, &pose, &out);
    applySetpoint(&out, &lastKind);

    nav_state_t st;
    sm_state_message(&sm, nowMs, &st);
    updateLog(&out, &st);
    sendTelemetry(nowMs, &pose, &out);

    nextTick += M2T(NANONAV_TICK_MS);
    if ((int32_t)(xTaskGetTickCount() - nextTick) > 0) {
      /* Fell a whole tick behind: restart the schedule, do not burst. */
      nextTick = xTaskGetTickCount() + M2T(NANONAV_TICK_MS);
    }
  }
}

PARAM_GROUP_START(nanonav)
/* Strength of the repulsive action (0 .. 10; the paper sweeps 0.5 .. 2). */
PARAM_ADD_WITH_CALLBACK(PARAM_FLOAT, k_vel, &pKVel, onParamChanged)
/* Low-pass weight of a new safety factor, (0, 1]. */
PARAM_ADD_WITH_CALLBACK(PARAM_FLOAT, alpha, &pAlpha, onParamChanged)
/* Low-pass weight of a new repulsive velocity, (0, 1]. */
PARAM_ADD_WITH_CALLBACK(PARAM_FLOAT, beta, &pBeta, onParamChanged)
/* Forward speed cap, m/s (0 .. 2). */
PARAM_ADD_WITH_CALLBACK(PARAM_FLOAT, v_max, &pVMax, onParamChanged)
/* Horizontal inflation of the box on each side, px (the paper's 20; wider
 * keeps a jittery detector's box critical longer, docs/experiments.md). */
PARAM_ADD_WITH_CALLBACK(PARAM_FLOAT, margin_px, &pMarginPx, onParamChanged)
/* Flight height of the next takeoff without an explicit height, m. */
PARAM_ADD_WITH_CALLBACK(PARAM_FLOAT, height, &pHeight, onParamChanged)
/* Ready without a DETECTION this long: hold position, ms. */
PARAM_ADD_WITH_CALLBACK(PARAM_UINT32, perc_to_ms, &pPerceptionTimeoutMs, onParamChanged)
/* Airborne without any uplink packet this long: land, ms. */
PARAM_ADD_WITH_CALLBACK(PARAM_UINT32, link_to_ms, &pLinkTimeoutMs, onParamChanged)
PARAM_GROUP_STOP(nanonav)

LOG_GROUP_START(nanonav)
/* Forward speed command, m/s. */
LOG_ADD(LOG_FLOAT, vd, &logVd)
/* Yaw-rate command, deg/s, + turns left. */
LOG_ADD(LOG_FLOAT, yawrate, &logYawRate)
/* Filtered safety factor S, 1 = no danger. */
LOG_ADD(LOG_FLOAT, S, &logSafety)
/* Filtered repulsive velocity, + = turn left. */
LOG_ADD(LOG_FLOAT, vrep, &logVRep)
/* Collision risk of the last observation, 0 .. 1. */
LOG_ADD(LOG_FLOAT, risk, &logRisk)
/* SM_STATE_*: ground 0, hovering 1, ready 2, stopping 3. */
LOG_ADD(LOG_UINT8, state, &logState)
/* The waypoint headed for. */
LOG_ADD(LOG_UINT8, wp, &logWaypoint)
/* SM_FLAG_* bits. */
LOG_ADD(LOG_UINT8, flags, &logFlags)
LOG_GROUP_STOP(nanonav)
