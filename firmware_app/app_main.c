/*
 * nanonav Crazyflie app: the firmware glue around the portable core.
 *
 * sm.c (which owns planner.c and decodes the uplink with nav_protocol.c)
 * decides everything; this file only moves bytes and numbers:
 *   app channel -> sm_handle_packet,
 *   stateEstimate (log) -> sm_step every 10 ms -> commanderSetSetpoint,
 *   decks, estimator, supervisor -> sm_set_checks (pre-flight and in-flight),
 *   sm -> estimator reset, supervisor emergency stop,
 *   sm / planner -> STATE, POSE, PLAN on the app channel,
 *   PARAM group nanonav -> planner and state-machine configuration,
 *   LOG group nanonav <- the planner's outputs, for cfclient's plotter.
 *
 * Commander priority: NANONAV_SETPOINT_PRIORITY, COMMANDER_PRIORITY_EXTRX (3)
 * by default, as Bitcraze's own autonomous demos (push, wall following). It
 * must be above COMMANDER_PRIORITY_HIGHLEVEL: the stabilizer asks the idle
 * high-level commander for a setpoint on every step, and that one is the
 * null setpoint at priority HIGHLEVEL, so an app at that priority is
 * overwritten every time and the motors never start. Above CRTP (2), a
 * cfclient or cflib setpoint stream cannot take over while the app flies; the
 * operator stops the app through the OCU (STOP, EMERGENCY), and the app gives
 * the commander back (commanderRelaxPriority) release_ms after every flight.
 *
 * Emergency: the supervisor's own emergency stop (param stabilizer.stop), so
 * that no setpoint of any priority can spin the motors again; the firmware
 * keeps them locked until a reboot, and the app refuses a takeoff while the
 * supervisor is locked (SM_RESULT_REFUSED_PREFLIGHT).
 *
 * Pre-flight: a takeoff needs a position source (a Flow, Lighthouse or Loco
 * deck, or an external pose received in the last 500 ms) and a supervisor
 * that can fly; the estimator is reset and its velocity variances must
 * settle (spread below ESTIMATOR_SETTLED_SPREAD over ESTIMATOR_WINDOW_TICKS
 * ticks, as cflib's wait_for_position_estimator) before the climb starts. In
 * flight, a tumbled, crashed or locked supervisor ends the flight at once
 * (SM_EVENT_CRASHED), so STATE never reports AIRBORNE with the motors off.
 *
 * Time: one clock, xTaskGetTickCount, for the packets and the tick, read
 * when each happens; sm.c counts a packet newer than the tick as 0 ms old.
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
#include "supervisor.h"

#define DEBUG_MODULE "NANONAV"
#include "debug.h"

#include "nav_protocol.h"
#include "planner.h"
#include "sm.h"

/* The control tick; sm.c's timeouts assume it is about 10 ms. */
#define NANONAV_TICK_MS 10u

#ifndef NANONAV_SETPOINT_PRIORITY
#define NANONAV_SETPOINT_PRIORITY COMMANDER_PRIORITY_EXTRX
#endif

/* Tuning limits of the PARAM group, tighter than planner_config_check's. */
/* The planner mode the app boots in (PARAM nanonav.mode changes it). */
#ifndef NANONAV_PLANNER_MODE
#define NANONAV_PLANNER_MODE PLANNER_MODE_GUARD
#endif
#define NANONAV_K_VEL_MAX 10.0f /* the paper sweeps 0.5 .. 2 */
#define NANONAV_V_MAX_MAX 2.0f  /* m/s, far above the paper's 1 m/s */

/* An external pose older than this is no position source, ms. */
#define EXT_POSE_FRESH_MS 1000u
/* Estimator settled: each velocity variance spreads less than this... */
#define ESTIMATOR_SETTLED_SPREAD 0.001f
/* ...over this many ticks (0.3 s). */
#define ESTIMATOR_WINDOW_TICKS 30

static sm_t sm; /* ~900 bytes: static, not on the 1.4 KB task stack */

/* PARAM nanonav: written by the param task, applied by this task. */
static float pKVel;
static float pAlpha;
static float pBeta;
static float pVMax;
static float pMarginPx;
static uint8_t pMode;
static float pClearance;
static float pNewScore;
static float pFenceX0, pFenceX1, pFenceY0, pFenceY1, pFenceM;
static float pKeepout[4 * PLANNER_KEEPOUTS]; /* ko<k>_x0, _x1, _y0, _y1 */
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
static uint8_t logChecks;
static uint16_t logRxOverflows;
static uint16_t logTxDropped;

static logVarId_t idX, idY, idZ, idYaw;
static logVarId_t idVarPX, idVarPY, idVarPZ;
static logVarId_t idExtPoseTick;
static paramVarId_t idResetEstimation, idEmergencyStop;
static paramVarId_t idFlowDeck, idFlow2Deck, idLighthouseDeck, idLocoDeck;

/* The spread of the estimator's velocity variances over the current window. */
typedef struct {
  float lo[3], hi[3];
  int samples;
  bool settled; /* the last complete window was settled */
} estimatorWatch_t;

static estimatorWatch_t watch;

/* Runs in the param task: only flag the change, never touch sm there. */
static void onParamChanged(void) { paramsChanged = true; }

static void paramsFromConfig(void) {
  pKVel = sm.planner.cfg.k_vel;
  pAlpha = sm.planner.cfg.alpha;
  pBeta = sm.planner.cfg.beta;
  pVMax = sm.planner.cfg.v_max;
  pMarginPx = sm.planner.cfg.margin_px;
  pMode = (uint8_t)sm.planner.cfg.mode;
  pClearance = sm.planner.cfg.clearance_m;
  pNewScore = sm.planner.cfg.new_score;
  pFenceX0 = sm.planner.cfg.fence_x_min;
  pFenceX1 = sm.planner.cfg.fence_x_max;
  pFenceY0 = sm.planner.cfg.fence_y_min;
  pFenceY1 = sm.planner.cfg.fence_y_max;
  pFenceM = sm.planner.cfg.fence_m;
  for (int i = 0; i < 4 * PLANNER_KEEPOUTS; i++) {
    pKeepout[i] = sm.planner.cfg.keepout[i];
  }
  pHeight = sm.cfg.takeoff_height;
  pPerceptionTimeoutMs = sm.cfg.perception_timeout_ms;
  pLinkTimeoutMs = sm.cfg.link_timeout_ms;
}

/* The keep-out PARAMs' names, in pKeepout's order (the PARAM table below). */
#define KEEPOUT_NAMES(k) "ko" #k "_x0", "ko" #k "_x1", "ko" #k "_y0", "ko" #k "_y1"
_Static_assert(PLANNER_KEEPOUTS == 8, "KEEPOUT_NAMES and KEEPOUT_PARAMS list 8 boxes");
static const char *const keepoutNames[4 * PLANNER_KEEPOUTS] = {
    KEEPOUT_NAMES(0), KEEPOUT_NAMES(1), KEEPOUT_NAMES(2), KEEPOUT_NAMES(3),
    KEEPOUT_NAMES(4), KEEPOUT_NAMES(5), KEEPOUT_NAMES(6), KEEPOUT_NAMES(7)};

/* Puts a rejected PARAM value back through the param module, which tells a
 * connected cfclient (a direct write would leave it showing the bad value). */
static void revertFloat(const char *name, float *param, float active) {
  paramVarId_t id = paramGetVarId("nanonav", name);
  if (*param != active && PARAM_VARID_IS_VALID(id)) {
    paramSetFloat(id, active);
  }
  *param = active;
}

static void revertUint8(const char *name, uint8_t *param, uint8_t active) {
  paramVarId_t id = paramGetVarId("nanonav", name);
  if (*param != active && PARAM_VARID_IS_VALID(id)) {
    paramSetInt(id, (int)active);
  }
  *param = active;
}

static void revertUint(const char *name, uint32_t *param, uint32_t active) {
  paramVarId_t id = paramGetVarId("nanonav", name);
  if (*param != active && PARAM_VARID_IS_VALID(id)) {
    paramSetInt(id, (int)active);
  }
  *param = active;
}

/* Validates the PARAM values as a whole and applies them, or puts the
 * active values back. The flag is cleared before the values are read, so a
 * set that lands meanwhile raises it again and is applied next tick. A new
 * height applies from the next takeoff; the gains and timeouts at once. */
static void applyParams(void) {
  paramsChanged = false;
  planner_config_t pcfg = sm.planner.cfg;
  pcfg.k_vel = pKVel;
  pcfg.alpha = pAlpha;
  pcfg.beta = pBeta;
  pcfg.v_max = pVMax;
  pcfg.margin_px = pMarginPx;
  pcfg.mode = pMode;
  pcfg.clearance_m = pClearance;
  pcfg.new_score = pNewScore;
  pcfg.fence_x_min = pFenceX0;
  pcfg.fence_x_max = pFenceX1;
  pcfg.fence_y_min = pFenceY0;
  pcfg.fence_y_max = pFenceY1;
  pcfg.fence_m = pFenceM;
  for (int i = 0; i < 4 * PLANNER_KEEPOUTS; i++) {
    pcfg.keepout[i] = pKeepout[i];
  }
  sm_config_t scfg = sm.cfg;
  scfg.takeoff_height = pHeight;
  scfg.perception_timeout_ms = pPerceptionTimeoutMs;
  scfg.link_timeout_ms = pLinkTimeoutMs;

  bool ok = pcfg.k_vel <= NANONAV_K_VEL_MAX && pcfg.v_max <= NANONAV_V_MAX_MAX &&
            planner_config_check(&pcfg) == PLANNER_OK && sm_config_check(&scfg) == SM_OK;
  if (ok) {
    (void)planner_set_config(&sm.planner, &pcfg);
    sm.cfg = scfg;
    return;
  }
  DEBUG_PRINT("nanonav: parameters out of range, kept the active ones\n");
  revertFloat("k_vel", &pKVel, sm.planner.cfg.k_vel);
  revertFloat("alpha", &pAlpha, sm.planner.cfg.alpha);
  revertFloat("beta", &pBeta, sm.planner.cfg.beta);
  revertFloat("v_max", &pVMax, sm.planner.cfg.v_max);
  revertFloat("margin_px", &pMarginPx, sm.planner.cfg.margin_px);
  revertUint8("mode", &pMode, (uint8_t)sm.planner.cfg.mode);
  revertFloat("clearance", &pClearance, sm.planner.cfg.clearance_m);
  revertFloat("new_score", &pNewScore, sm.planner.cfg.new_score);
  revertFloat("fence_x0", &pFenceX0, sm.planner.cfg.fence_x_min);
  revertFloat("fence_x1", &pFenceX1, sm.planner.cfg.fence_x_max);
  revertFloat("fence_y0", &pFenceY0, sm.planner.cfg.fence_y_min);
  revertFloat("fence_y1", &pFenceY1, sm.planner.cfg.fence_y_max);
  revertFloat("fence_m", &pFenceM, sm.planner.cfg.fence_m);
  for (int i = 0; i < 4 * PLANNER_KEEPOUTS; i++) {
    revertFloat(keepoutNames[i], &pKeepout[i], sm.planner.cfg.keepout[i]);
  }
  revertFloat("height", &pHeight, sm.cfg.takeoff_height);
  revertUint("perc_to_ms", &pPerceptionTimeoutMs, sm.cfg.perception_timeout_ms);
  revertUint("link_to_ms", &pLinkTimeoutMs, sm.cfg.link_timeout_ms);
  paramsChanged = false; /* the reverts' own notifications change nothing */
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

/* ---- the firmware's checks (sm_set_checks) ---- */

static bool deckPresent(paramVarId_t id) {
  return PARAM_VARID_IS_VALID(id) && paramGetUint(id) != 0u;
}

static bool positioningPresent(TickType_t now) {
  if (deckPresent(idFlowDeck) || deckPresent(idFlow2Deck) ||
      deckPresent(idLighthouseDeck) || deckPresent(idLocoDeck)) {
    return true;
  }
  if (!logVarIdIsValid(idExtPoseTick)) {
    return false;
  }
  /* locSrvZ.tick: the low 16 bits of the tick of the last external position
   * or pose; 0 until the first one arrives. */
  uint16_t last = (uint16_t)logGetUint(idExtPoseTick);
  uint16_t age = (uint16_t)((uint16_t)now - last);
  return last != 0u && T2M(age) < EXT_POSE_FRESH_MS;
}

static void estimatorWatchRestart(void) {
  watch.samples = 0;
  watch.settled = false;
}

static void estimatorWatchUpdate(void) {
  if (!(logVarIdIsValid(idVarPX) && logVarIdIsValid(idVarPY) && logVarIdIsValid(idVarPZ))) {
    watch.settled = false; /* no Kalman estimator: no position to fly on */
    return;
  }
  const float v[3] = {logGetFloat(idVarPX), logGetFloat(idVarPY), logGetFloat(idVarPZ)};
  for (int i = 0; i < 3; i++) {
    if (watch.samples == 0 || v[i] < watch.lo[i]) {
      watch.lo[i] = v[i];
    }
    if (watch.samples == 0 || v[i] > watch.hi[i]) {
      watch.hi[i] = v[i];
    }
  }
  if (++watch.samples < ESTIMATOR_WINDOW_TICKS) {
    return;
  }
  bool settled = true;
  for (int i = 0; i < 3; i++) {
    settled = settled && isfinite(watch.lo[i]) && isfinite(watch.hi[i]) &&
              watch.hi[i] - watch.lo[i] < ESTIMATOR_SETTLED_SPREAD;
  }
  watch.settled = settled;
  watch.samples = 0;
}

static bool supervisorHealthy(void) {
  return supervisorCanFly() && !supervisorIsTumbled() && !supervisorIsLocked() &&
         !supervisorIsCrashed();
}

static uint8_t readChecks(TickType_t now) {
  estimatorWatchUpdate();
  uint8_t checks = 0;
  if (positioningPresent(now)) {
    checks |= SM_CHECK_POSITIONING;
  }
  if (watch.settled) {
    checks |= SM_CHECK_ESTIMATOR;
  }
  if (supervisorHealthy()) {
    checks |= SM_CHECK_SUPERVISOR;
  }
  return checks;
}

/* What sm_step asks of the firmware besides a setpoint. */
static void applyRequests(const sm_output_t *out, bool *emergencyLatched) {
  if (out->reset_estimator) {
    if (PARAM_VARID_IS_VALID(idResetEstimation)) {
      paramSetInt(idResetEstimation, 1);
    }
    estimatorWatchRestart();
  }
  if (out->emergency && !*emergencyLatched && PARAM_VARID_IS_VALID(idEmergencyStop)) {
    paramSetInt(idEmergencyStop, 1); /* the supervisor locks the motors */
    DEBUG_PRINT("nanonav: emergency stop, motors locked until reboot\n");
  }
  *emergencyLatched = out->emergency;
}

/* ---- setpoints ---- */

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
      break; /* the zeroed setpoint is the commander's null setpoint */
    default:
      /* Unknown kind: hold where the state machine says, the safe action. */
      setPosition(&sp, out);
      break;
  }
  *last = out->setpoint;
  commanderSetSetpoint(&sp, NANONAV_SETPOINT_PRIORITY);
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
  logChecks = sm.checks;
}

/* STATE first: it is the one the OCU must not miss. */
static void sendTelemetry(uint32_t nowMs, const sm_pose_t *pose, const sm_output_t *out) {
  sm_downlink_t dl;
  sm_downlink(&sm, nowMs, pose, out, &dl);
  for (int i = 0; i < dl.count; i++) {
    if (!appchannelSendDataPacket(dl.data[i], dl.len[i])) {
      logTxDropped++;
      if (i == 0 && out->send_state) {
        sm.state_dirty = true; /* queue full: STATE goes again next tick */
      }
    }
  }
}

static void lookUpFirmwareVariables(void) {
  idX = logGetVarId("stateEstimate", "x");
  idY = logGetVarId("stateEstimate", "y");
  idZ = logGetVarId("stateEstimate", "z");
  idYaw = logGetVarId("stateEstimate", "yaw");
  idVarPX = logGetVarId("kalman", "varPX");
  idVarPY = logGetVarId("kalman", "varPY");
  idVarPZ = logGetVarId("kalman", "varPZ");
  idExtPoseTick = logGetVarId("locSrvZ", "tick");
  idResetEstimation = paramGetVarId("kalman", "resetEstimation");
  idEmergencyStop = paramGetVarId("stabilizer", "stop"); /* the supervisor's */
  idFlowDeck = paramGetVarId("deck", "bcFlow");
  idFlow2Deck = paramGetVarId("deck", "bcFlow2");
  idLighthouseDeck = paramGetVarId("deck", "bcLighthouse4");
  idLocoDeck = paramGetVarId("deck", "bcDWM1000");
}

void appMain(void) {
  planner_config_t pcfg;
  planner_config_default(&pcfg); /* the paper's parameters... */
  pcfg.mode = NANONAV_PLANNER_MODE; /* ...in the mode the app flies by default */
  sm_init(&sm, NULL, &pcfg);
  paramsFromConfig();
  lookUpFirmwareVariables();
  estimatorWatchRestart();
  if (!PARAM_VARID_IS_VALID(idEmergencyStop) || !PARAM_VARID_IS_VALID(idResetEstimation)) {
    DEBUG_PRINT("nanonav: WARNING: no stabilizer.stop or kalman.resetEstimation param\n");
  }
  DEBUG_PRINT("nanonav: waiting for the OCU on the app channel (setpoint priority %d)\n",
              NANONAV_SETPOINT_PRIORITY);

  uint8_t rx[NAV_MTU];
  sm_setpoint_kind_t lastKind = SM_SETPOINT_NONE;
  bool emergencyLatched = false;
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

    /* The tick runs at the time it actually runs: a late task must not make
     * the packets it just read look newer than the step. */
    const TickType_t now = xTaskGetTickCount();
    const uint32_t nowMs = T2M(now);
    if (appchannelHasOverflowOccurred()) {
      logRxOverflows++;
      DEBUG_PRINT("nanonav: app-channel receive queue overflowed (%u)\n", logRxOverflows);
    }
    if (paramsChanged) {
      applyParams();
    }
    const uint8_t checks = readChecks(now);
    if (checks != sm.checks) {
      /* On the console (cfclient, cf2's stdout): why a takeoff is refused. */
      DEBUG_PRINT("nanonav: checks positioning %d, estimator settled %d, supervisor %d\n",
                  (checks & SM_CHECK_POSITIONING) != 0, (checks & SM_CHECK_ESTIMATOR) != 0,
                  (checks & SM_CHECK_SUPERVISOR) != 0);
    }
    sm_set_checks(&sm, checks);
    sm_pose_t pose;
    readPose(&pose);
    sm_output_t out;
    sm_step(&sm, nowMs, &pose, &out);
    applyRequests(&out, &emergencyLatched);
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
/* Horizontal inflation of the box on each side, px (the paper's 20). */
PARAM_ADD_WITH_CALLBACK(PARAM_FLOAT, margin_px, &pMarginPx, onParamChanged)
/* Planner mode: 0 the paper's Algorithm 2, 1 the guard (planner.h). A change
 * applies on the next tick; the guard's memory starts empty at START. */
PARAM_ADD_WITH_CALLBACK(PARAM_UINT8, mode, &pMode, onParamChanged)
/* Guard mode: the drone's radius plus a margin kept from obstacles, m. */
PARAM_ADD_WITH_CALLBACK(PARAM_FLOAT, clearance, &pClearance, onParamChanged)
/* Guard mode: a detection scoring less places no new obstacle; it only
 * refines one it matches (the detector's false alarms score low), [0, 1]. */
PARAM_ADD_WITH_CALLBACK(PARAM_FLOAT, new_score, &pNewScore, onParamChanged)
/* Guard mode: the flight area, world frame, m (x0 >= x1: no fence, the
 * default). Headings that would leave it within fence_m are avoided. */
PARAM_ADD_WITH_CALLBACK(PARAM_FLOAT, fence_x0, &pFenceX0, onParamChanged)
PARAM_ADD_WITH_CALLBACK(PARAM_FLOAT, fence_x1, &pFenceX1, onParamChanged)
PARAM_ADD_WITH_CALLBACK(PARAM_FLOAT, fence_y0, &pFenceY0, onParamChanged)
PARAM_ADD_WITH_CALLBACK(PARAM_FLOAT, fence_y1, &pFenceY1, onParamChanged)
PARAM_ADD_WITH_CALLBACK(PARAM_FLOAT, fence_m, &pFenceM, onParamChanged)
/* Guard mode: PLANNER_KEEPOUTS known keep-out boxes (the furniture), world
 * frame, m, ko<k>_x0 .. _x1 by _y0 .. _y1 (x0 >= x1: unused, the default). */
#define KEEPOUT_PARAMS(k)                                                          \
  PARAM_ADD_WITH_CALLBACK(PARAM_FLOAT, ko##k##_x0, &pKeepout[4 * (k)], onParamChanged) \
  PARAM_ADD_WITH_CALLBACK(PARAM_FLOAT, ko##k##_x1, &pKeepout[4 * (k) + 1], onParamChanged) \
  PARAM_ADD_WITH_CALLBACK(PARAM_FLOAT, ko##k##_y0, &pKeepout[4 * (k) + 2], onParamChanged) \
  PARAM_ADD_WITH_CALLBACK(PARAM_FLOAT, ko##k##_y1, &pKeepout[4 * (k) + 3], onParamChanged)
KEEPOUT_PARAMS(0)
KEEPOUT_PARAMS(1)
KEEPOUT_PARAMS(2)
KEEPOUT_PARAMS(3)
KEEPOUT_PARAMS(4)
KEEPOUT_PARAMS(5)
KEEPOUT_PARAMS(6)
KEEPOUT_PARAMS(7)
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
/* SM_CHECK_* bits: positioning 1, estimator settled 2, supervisor healthy 4. */
LOG_ADD(LOG_UINT8, checks, &logChecks)
/* App-channel receive-queue overflows (uplink packets lost on board). */
LOG_ADD(LOG_UINT16, rxOvf, &logRxOverflows)
/* Downlink packets the radio queue had no room for. */
LOG_ADD(LOG_UINT16, txDrop, &logTxDropped)
LOG_GROUP_STOP(nanonav)
