/* nanonav reactive planner: see planner.h for the contract and the decided
 * points. Float only: every literal carries an f suffix so that the firmware's
 * -Wdouble-promotion -Werror build stays clean on the single-precision FPU. */
#include "planner.h"

#include <math.h>
#include <stdbool.h>

#define RAD_TO_DEG 57.29577951308232f

static float clampf(float v, float lo, float hi) {
  return v < lo ? lo : (v > hi ? hi : v);
}

static bool finite_all(const float *v, int n) {
  for (int i = 0; i < n; i++) {
    if (!isfinite(v[i])) {
      return false;
    }
  }
  return true;
}

void planner_config_default(planner_config_t *cfg) {
  cfg->k_vel = 1.5f;
  cfg->alpha = 0.5f;
  cfg->beta = 0.5f;
  cfg->v_max = 1.0f;
  cfg->yaw_rate_max = 60.0f;
  cfg->dt = 0.2f;
  cfg->margin_px = 20.0f;
  cfg->risk_min = 0.2f;
  cfg->risk_max = 0.8f;
  cfg->target_radius = 0.10f;
}

int planner_config_check(const planner_config_t *cfg) {
  /* Ranges in field order. The filters need a weight in (0, 1] (0 would
   * freeze them for ever); the upper bounds are far beyond any sensible
   * tuning of a nano-drone and keep every intermediate value finite (k_vel
   * bounds |v_rep|, dt the yaw rate). NaN and inf fail every comparison. */
  static const float lo[] = {0.0f, 1e-6f, 1e-6f, 0.0f, 0.0f,
                             0.001f, 0.0f, 0.0f, 0.0f, 1e-6f};
  static const float hi[] = {PLANNER_MAX_K_VEL, 1.0f, 1.0f, PLANNER_MAX_V,
                             PLANNER_MAX_YAW_RATE, 10.0f, 10000.0f, 10.0f,
                             10.0f, 100.0f};
  const float v[] = {cfg->k_vel,    cfg->alpha,        cfg->beta,
                     cfg->v_max,    cfg->yaw_rate_max, cfg->dt,
                     cfg->margin_px, cfg->risk_min,    cfg->risk_max,
                     cfg->target_radius};
  for (unsigned i = 0; i < sizeof v / sizeof v[0]; i++) {
    if (!(v[i] >= lo[i] && v[i] <= hi[i])) {
      return PLANNER_ERR_INVALID;
    }
  }
  return cfg->risk_max > cfg->risk_min ? PLANNER_OK : PLANNER_ERR_INVALID;
}

void planner_init(planner_t *p, const planner_config_t *cfg) {
  if (cfg != 0 && planner_config_check(cfg) == PLANNER_OK) {
    p->cfg = *cfg;
  } else {
    planner_config_default(&p->cfg);
  }
  for (int i = 0; i < 2 * PLANNER_MAX_WAYPOINTS; i++) {
    p->waypoints[i] = 0.0f;
  }
  p->waypoint_count = 0;
  p->waypoint_index = 0;
  p->done = 0;
  planner_reset_filters(p);
}

int planner_set_config(planner_t *p, const planner_config_t *cfg) {
  if (planner_config_check(cfg) != PLANNER_OK) {
    return PLANNER_ERR_INVALID;
  }
  p->cfg = *cfg;
  return PLANNER_OK;
}

int planner_set_waypoints(planner_t *p, const float *xy, int count) {
  if (xy == 0 || count < 1 || count > PLANNER_MAX_WAYPOINTS ||
      !finite_all(xy, 2 * count)) {
    return PLANNER_ERR_INVALID;
  }
  for (int i = 0; i < 2 * count; i++) {
    p->waypoints[i] = xy[i];
  }
  p->waypoint_count = count;
  p->waypoint_index = 0;
  p->done = 0;
  return PLANNER_OK;
}

void planner_reset_filters(planner_t *p) {
  p->safety = 1.0f;
  p->v_rep = 0.0f;
  p->risk = 0.0f;
  p->last_psi_r = 0.0f;
}

/* Both filters take one new raw sample per processed frame. */
static void filter_update(planner_t *p, float safety_raw, float v_rep_raw) {
  p->safety = p->cfg.alpha * safety_raw + (1.0f - p->cfg.alpha) * p->safety;
  p->v_rep = p->cfg.beta * v_rep_raw + (1.0f - p->cfg.beta) * p->v_rep;
}

void planner_observe_none(planner_t *p) {
  p->risk = 0.0f;
  filter_update(p, 1.0f, 0.0f);
}

int planner_observe_box(planner_t *p, float xm, float ym, float xM, float yM,
                        float img_width) {
  const float v[] = {xm, ym, xM, yM, img_width};
  if (!finite_all(v, 5) || xM < xm || yM < ym || img_width <= 0.0f) {
    return PLANNER_ERR_INVALID;
  }
  const float w = img_width;
  const float c = 0.5f * w;
  const float a = xm - p->cfg.margin_px; /* inflated left edge */
  const float b = xM + p->cfg.margin_px; /* inflated right edge */
  const bool critical = a <= c && c <= b;

  float risk = 0.0f;
  if (critical) {
    const float frac = (b - a) / w; /* the inflated width, unclipped */
    risk = clampf((frac - p->cfg.risk_min) / (p->cfg.risk_max - p->cfg.risk_min),
                  0.0f, 1.0f);
  }
  const float s_raw = (risk - 1.0f) * (risk - 1.0f);

  float v_rep_raw = 0.0f;
  if (risk > 0.0f) {
    /* Widths of the inflated, clipped box on each side of the centre line.
     * The box is critical, so a <= c <= b and both are >= 0. */
    const float left = c - clampf(a, 0.0f, w);
    const float right = clampf(b, 0.0f, w) - c;
    float sign;
    float woi; /* width of interest: the free side's share of the box */
    if (left > right) {
      sign = -1.0f; /* obstacle mostly on the left: steer right */
      woi = right;
    } else if (right > left) {
      sign = 1.0f;
      woi = left;
    } else {
      sign = p->last_psi_r >= 0.0f ? 1.0f : -1.0f;
      woi = left;
    }
    v_rep_raw = sign * p->cfg.k_vel * woi / c;
  }
  p->risk = risk;
  filter_update(p, s_raw, v_rep_raw);
  return PLANNER_OK;
}

int planner_step(planner_t *p, float x, float y, float yaw_deg,
                 planner_output_t *out) {
  const float pose[] = {x, y, yaw_deg};
  const bool pose_ok = finite_all(pose, 3);
  /* Zeros unless the planner drives: an invalid pose, no plan, the mission
   * done, or a waypoint reached on this tick (stayOnTarget). */
  float v_d = 0.0f, yaw_rate = 0.0f, psi_r = 0.0f, psi_rep = 0.0f;
  int event = PLANNER_EVENT_NONE;

  if (pose_ok && !p->done && p->waypoint_count > 0) {
    const float xg = p->waypoints[2 * p->waypoint_index] - x;
    const float yg = p->waypoints[2 * p->waypoint_index + 1] - y;
    const float dist = sqrtf(xg * xg + yg * yg);
    if (dist < p->cfg.target_radius) {
      /* updateTarget: stop for this tick, head for the next waypoint. */
      if (p->waypoint_index + 1 < p->waypoint_count) {
        p->waypoint_index++;
        event = PLANNER_EVENT_WAYPOINT_REACHED;
      } else {
        p->done = 1;
        event = PLANNER_EVENT_FINAL_REACHED;
      }
    } else {
      const float yaw = yaw_deg / RAD_TO_DEG;
      const float cy = cosf(yaw);
      const float sy = sinf(yaw);
      const float dx = cy * xg + sy * yg;
      const float dy = -sy * xg + cy * yg;
      psi_r = atan2f(dy, dx) * RAD_TO_DEG;
      if (psi_r <= -180.0f) {
        psi_r = 180.0f; /* the contract's range is (-180, 180] */
      }
      const float heading = 1.0f - fabsf(psi_r) / 180.0f;
      v_d = fminf(p->cfg.v_max, dist * p->safety * heading);
      psi_rep = atan2f(p->v_rep, v_d) * RAD_TO_DEG;
      yaw_rate = clampf((psi_r * p->safety + psi_rep) / p->cfg.dt,
                        -p->cfg.yaw_rate_max, p->cfg.yaw_rate_max);
    }
    p->last_psi_r = psi_r;
  }

  out->v_forward = v_d;
  out->yaw_rate = yaw_rate;
  out->safety = p->safety;
  out->v_rep = p->v_rep;
  out->risk = p->risk;
  out->psi_r = psi_r;
  out->psi_rep = psi_rep;
  out->waypoint_index = p->waypoint_index;
  out->event = event;
  out->done = p->done;
  return pose_ok ? PLANNER_OK : PLANNER_ERR_INVALID;
}
