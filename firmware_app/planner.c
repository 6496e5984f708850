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

/* fmaxf and fminf are calls into libm on the Cortex-M4 (no VMAXNM): these
 * compare inline. Like them they ignore a NaN in b (an overflow far beyond
 * any room can make one), so a running minimum started finite stays so. */
static float maxf(float a, float b) { return b > a ? b : a; }
static float minf(float a, float b) { return b < a ? b : a; }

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
  /* Guard mode: the AI-deck's camera (324 px across 87 deg) and the paper's
   * obstacles (0.5 m boxes: cube, short = two stacked, large = two side by
   * side, column = three stacked). */
  cfg->mode = PLANNER_MODE_PAPER;
  cfg->focal_px = 170.7f;
  static const float width[] = {0.5f, 0.5f, 1.0f, 0.5f};
  static const float height[] = {0.5f, 1.0f, 0.5f, 1.5f};
  for (int i = 0; i < PLANNER_CLASSES; i++) {
    cfg->class_width[i] = width[i];
    cfg->class_depth[i] = 0.5f;
    cfg->class_height[i] = height[i];
  }
  cfg->clearance_m = 0.25f; /* 0.065 m of drone and propellers, 0.185 m margin */
  cfg->gate_m = 0.3f;
  cfg->k_stop = 1.0f;
  cfg->memory_ms = 15000;
  cfg->release_ms = 500;
  cfg->forget_frames = 3;
  cfg->new_score = 0.6f;
  cfg->fence_x_min = 0.0f; /* no fence */
  cfg->fence_x_max = 0.0f;
  cfg->fence_y_min = 0.0f;
  cfg->fence_y_max = 0.0f;
  cfg->fence_m = 0.5f;
  for (int i = 0; i < 4 * PLANNER_KEEPOUTS; i++) {
    cfg->keepout[i] = 0.0f; /* none */
  }
}

static bool in_range(float v, float lo, float hi) { return v >= lo && v <= hi; }

static int guard_config_check(const planner_config_t *cfg) {
  bool ok = (cfg->mode == PLANNER_MODE_PAPER || cfg->mode == PLANNER_MODE_GUARD) &&
            in_range(cfg->focal_px, 10.0f, 5000.0f) &&
            in_range(cfg->clearance_m, 0.0f, 2.0f) &&
            in_range(cfg->gate_m, 0.0f, 10.0f) &&
            in_range(cfg->k_stop, 0.01f, 100.0f) && cfg->memory_ms >= 1 &&
            cfg->memory_ms <= 600000 && cfg->release_ms <= 60000 &&
            cfg->forget_frames >= 1 && cfg->forget_frames <= 100 &&
            in_range(cfg->new_score, 0.0f, 1.0f) &&
            in_range(cfg->fence_x_min, -1000.0f, 1000.0f) &&
            in_range(cfg->fence_x_max, -1000.0f, 1000.0f) &&
            in_range(cfg->fence_y_min, -1000.0f, 1000.0f) &&
            in_range(cfg->fence_y_max, -1000.0f, 1000.0f) &&
            in_range(cfg->fence_m, 0.05f, 5.0f);
  for (int i = 0; i < 4 * PLANNER_KEEPOUTS; i++) {
    ok = ok && in_range(cfg->keepout[i], -1000.0f, 1000.0f);
  }
  for (int i = 0; i < PLANNER_CLASSES; i++) {
    ok = ok && in_range(cfg->class_width[i], 0.01f, 10.0f) &&
         in_range(cfg->class_depth[i], 0.01f, 10.0f) &&
         in_range(cfg->class_height[i], 0.01f, 10.0f);
  }
  return ok ? PLANNER_OK : PLANNER_ERR_INVALID;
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
  if (!(cfg->risk_max > cfg->risk_min)) {
    return PLANNER_ERR_INVALID;
  }
  return guard_config_check(cfg);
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
  p->guard = (planner_guard_t){0};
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
  planner_guard_t *g = &p->guard;
  for (int i = 0; i < PLANNER_MEMORY_SLOTS; i++) {
    g->discs[i].active = 0;
  }
  g->history_head = 0;
  g->history_count = 0;
  g->side = 0;
  g->have_free = 0;
  g->free_since_ms = 0;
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
  /* An image under a pixel wide is no image: half of a denormal width
   * underflows to 0 and would make the width of interest 0 / 0. */
  if (!finite_all(v, 5) || xM < xm || yM < ym || !(img_width >= 1.0f)) {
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

/* updateTarget, shared by both modes: true (and the event) when the current
 * waypoint is within target_radius, which moves on to the next one. */
static bool update_target(planner_t *p, float x, float y, float *dist,
                          int *event) {
  const float xg = p->waypoints[2 * p->waypoint_index] - x;
  const float yg = p->waypoints[2 * p->waypoint_index + 1] - y;
  *dist = sqrtf(xg * xg + yg * yg);
  if (*dist >= p->cfg.target_radius) {
    return false;
  }
  if (p->waypoint_index + 1 < p->waypoint_count) {
    p->waypoint_index++;
    *event = PLANNER_EVENT_WAYPOINT_REACHED;
  } else {
    p->done = 1;
    *event = PLANNER_EVENT_FINAL_REACHED;
  }
  return true;
}

/* The target's bearing in the body frame, deg in (-180, 180]. */
static float target_bearing(const planner_t *p, float x, float y, float yaw_deg) {
  const float xg = p->waypoints[2 * p->waypoint_index] - x;
  const float yg = p->waypoints[2 * p->waypoint_index + 1] - y;
  const float yaw = yaw_deg / RAD_TO_DEG;
  const float cy = cosf(yaw);
  const float sy = sinf(yaw);
  const float dx = cy * xg + sy * yg;
  const float dy = -sy * xg + cy * yg;
  float psi_r = atan2f(dy, dx) * RAD_TO_DEG;
  if (psi_r <= -180.0f) {
    psi_r = 180.0f; /* the contract's range is (-180, 180] */
  }
  return psi_r;
}

static void fill_output(const planner_t *p, float v_d, float yaw_rate,
                        float psi_r, float psi_rep, int event,
                        planner_output_t *out) {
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
    float dist;
    if (!update_target(p, x, y, &dist, &event)) {
      psi_r = target_bearing(p, x, y, yaw_deg);
      const float heading = 1.0f - fabsf(psi_r) / 180.0f;
      v_d = fminf(p->cfg.v_max, dist * p->safety * heading);
      psi_rep = atan2f(p->v_rep, v_d) * RAD_TO_DEG;
      yaw_rate = clampf((psi_r * p->safety + psi_rep) / p->cfg.dt,
                        -p->cfg.yaw_rate_max, p->cfg.yaw_rate_max);
    }
    p->last_psi_r = psi_r;
  }

  fill_output(p, v_d, yaw_rate, psi_r, psi_rep, event, out);
  return pose_ok ? PLANNER_OK : PLANNER_ERR_INVALID;
}

/* ---- guard mode -------------------------------------------------------- */

/* Wraps an angle in degrees into (-180, 180]. remainderf is exact and
 * bounded for any finite angle; subtracting 360 in a loop never ends on a
 * huge one (1e30f - 360.0f == 1e30f), such as a broken estimate's yaw. */
static float wrap_deg(float a) {
  if (a > 180.0f || a <= -180.0f) {
    a = remainderf(a, 360.0f); /* [-180, 180] */
    if (a <= -180.0f) {
      a = 180.0f;
    }
  }
  return a;
}

/* Surface distances (m) that map to risk 0 and risk 1 (telemetry only). */
#define GUARD_RISK_FAR_M 2.5f
#define GUARD_RISK_NEAR_M 0.5f
/* A box edge this close to the image border (px) counts as cut by it. The
 * top and bottom take more: a detector's edges are a few px off, and a cut
 * top or bottom taken for a whole one ranges by the height an obstacle far
 * beyond where it is (with 0.5 px, 3 px of jitter on each edge put discs
 * 0.2-0.5 m behind obstacles seen close). The sides do not: 4 px there
 * centred the learned detector's boxes of a large obstacle seen head-on
 * from an edge they did not reach, and it was hit. */
#define GUARD_EDGE_PX 0.5f
#define GUARD_EDGE_V_PX 4.0f
/* A box cut at the top or bottom, and so ranged by its width, whose side is
 * this close to the border (px) may be cut there too: it places no disc. */
#define GUARD_NEAR_SIDE_PX 8.0f
/* A box in full view narrower than this share of what the class's narrowest
 * side makes at the depth its height gives is a sliver: it places no disc. */
#define GUARD_SLIVER 0.5f
/* In-view test for forgetting: inside the view by this much, and a disc
 * surface between these distances (nearer, its base may be out of view). */
#define GUARD_VIEW_INSET_DEG 10.0f
#define GUARD_VIEW_NEAR_M 0.4f
#define GUARD_VIEW_FAR_M 3.0f
/* The shrunk disc of a target inside it stops this short of the target, and
 * a disc that would shrink below GUARD_MIN_RADIUS_M is not avoided at all. */
#define GUARD_TARGET_GAP_M 0.05f
#define GUARD_MIN_RADIUS_M 0.1f
/* The kept side yields when it needs this much more sweep than the other. */
#define GUARD_SWITCH_DEG 90.0f
/* A heading swept past an interval's edge goes this far beyond it. */
#define GUARD_SWEEP_EPS_DEG 0.5f
/* A box placed this deep inside a keep-out (or beyond the fence) is taken
 * for the furniture (or the wall), m. A real obstacle stands clear of the
 * furniture, its centre at least half its width (0.25 m) from it, so outside
 * a keep-out grown by 0.2 m; it is placed this deep only if misplaced by
 * 0.15 m or more, and the keep-out covers most of it even then. */
#define GUARD_KNOWN_INSET_M 0.1f
#define GUARD_INV_PI 0.31830989f
/* A box at least this share of its class's width across, at its nearest
 * edge's depth, is taken for the obstacle seen face-on. */
#define GUARD_FACE_ON 0.9f
/* Speed is capped to stop this short of the fence along the heading, m. */
#define GUARD_FENCE_STOP_M 0.1f
/* ... and this short of a disc's own radius (never past its inflated one):
 * the drone's radius, 0.065 m, and a margin. */
#define GUARD_DISC_STOP_M 0.1f

static uint32_t ms_since(uint32_t now_ms, uint32_t then_ms) {
  /* Wrap-safe; a time stamp from the future counts as now. */
  int32_t d = (int32_t)(now_ms - then_ms);
  return d > 0 ? (uint32_t)d : 0u;
}

void planner_record_pose(planner_t *p, uint32_t now_ms, float x, float y,
                         float yaw_deg) {
  const float pose[] = {x, y, yaw_deg};
  if (!finite_all(pose, 3)) {
    return;
  }
  planner_guard_t *g = &p->guard;
  if (g->history_count > 0) {
    const planner_pose_t *last =
        &g->history[(g->history_head + PLANNER_HISTORY - 1) % PLANNER_HISTORY];
    if (ms_since(now_ms, last->t_ms) < PLANNER_HISTORY_PERIOD_MS) {
      return;
    }
  }
  g->history[g->history_head] = (planner_pose_t){now_ms, x, y, yaw_deg};
  g->history_head = (uint8_t)((g->history_head + 1) % PLANNER_HISTORY);
  if (g->history_count < PLANNER_HISTORY) {
    g->history_count++;
  }
}

/* The pose at t_ms, interpolated between the two recorded poses around it;
 * the oldest or the newest outside the history. False with no history. */
static bool pose_at(const planner_guard_t *g, uint32_t t_ms, planner_pose_t *out) {
  if (g->history_count == 0) {
    return false;
  }
  /* Walk from the newest back; i = 0 is the newest. */
  const planner_pose_t *newer = 0;
  for (int i = 0; i < g->history_count; i++) {
    const planner_pose_t *h =
        &g->history[(g->history_head + 2 * PLANNER_HISTORY - 1 - i) % PLANNER_HISTORY];
    if ((int32_t)(t_ms - h->t_ms) >= 0) {
      if (newer == 0) {
        *out = *h; /* newer than every record */
        return true;
      }
      const float span = (float)(newer->t_ms - h->t_ms);
      const float f = span > 0.0f ? (float)(t_ms - h->t_ms) / span : 0.0f;
      out->t_ms = t_ms;
      out->x = h->x + f * (newer->x - h->x);
      out->y = h->y + f * (newer->y - h->y);
      out->yaw_deg = wrap_deg(h->yaw_deg + f * wrap_deg(newer->yaw_deg - h->yaw_deg));
      return true;
    }
    newer = h;
  }
  *out = *newer; /* older than every record: the oldest */
  return true;
}

static float disc_radius(const planner_config_t *cfg, int cls) {
  const float w = cfg->class_width[cls];
  const float d = cfg->class_depth[cls];
  return 0.5f * sqrtf(w * w + d * d);
}

/* Empty frame: a disc well inside the view that is not seen again is a
 * false alarm (or gone) after forget_frames such frames. */
static void guard_observe_none(planner_t *p, float img_w, const planner_pose_t *cam) {
  planner_guard_t *g = &p->guard;
  const float half_view =
      atanf(0.5f * img_w / p->cfg.focal_px) * RAD_TO_DEG - GUARD_VIEW_INSET_DEG;
  for (int i = 0; i < PLANNER_MEMORY_SLOTS; i++) {
    planner_disc_t *d = &g->discs[i];
    if (!d->active) {
      continue;
    }
    const float dx = d->x - cam->x;
    const float dy = d->y - cam->y;
    const float surface = sqrtf(dx * dx + dy * dy) - d->radius;
    const float bearing = wrap_deg(atan2f(dy, dx) * RAD_TO_DEG - cam->yaw_deg);
    if (fabsf(bearing) < half_view && surface > GUARD_VIEW_NEAR_M &&
        surface < GUARD_VIEW_FAR_M) {
      if (++d->misses >= p->cfg.forget_frames) {
        d->active = 0;
      }
    }
  }
}

/* Which of the image's borders a box touches. */
typedef struct {
  bool left, right;
  bool vertical; /* the top or the bottom */
  /* A side within GUARD_NEAR_SIDE_PX of the border: with the top or bottom
   * cut, the box may be cut there too. */
  bool near_left, near_right;
} box_cuts_t;

static box_cuts_t box_cuts(float xm, float ym, float xM, float yM, float img_w,
                           float img_h) {
  const box_cuts_t cut = {
      .left = xm <= GUARD_EDGE_PX,
      .right = xM >= img_w - GUARD_EDGE_PX,
      .vertical = ym <= GUARD_EDGE_V_PX || yM >= img_h - GUARD_EDGE_V_PX,
      .near_left = xm <= GUARD_NEAR_SIDE_PX,
      .near_right = xM >= img_w - GUARD_NEAR_SIDE_PX,
  };
  return cut;
}

/* A box touching none of the borders: ranged by its height, centred on itself. */
static bool in_full_view(box_cuts_t cut) {
  return !cut.left && !cut.right && !cut.vertical;
}

int planner_box_in_full_view(float xm, float ym, float xM, float yM, float img_w,
                             float img_h) {
  return in_full_view(box_cuts(xm, ym, xM, yM, img_w, img_h));
}

/* Where a box puts an obstacle of class cls: the centre, world frame. */
static void place(const planner_config_t *cfg, int cls, float xm, float ym,
                  float xM, float yM, float img_w, box_cuts_t cut,
                  const planner_pose_t *cam, float *ox, float *oy, float *range_out) {
  const float f = cfg->focal_px;
  const float c = 0.5f * img_w;
  const float width = cfg->class_width[cls];
  /* Boxes are at least a pixel: a degenerate one must not give range 0. */
  const float bw = maxf(xM - xm, 1.0f);
  const float bh = maxf(yM - ym, 1.0f);
  const float range_w = f * width / bw;
  const float range_h = f * cfg->class_height[cls] / bh;
  /* The height first: a box's width changes with the obstacle's rotation
   * (a large seen end-on is half as wide) and when two obstacles side by
   * side make one box; its height does neither. */
  float range;
  if (!cut.vertical) {
    range = range_h;
  } else if (!cut.left && !cut.right) {
    range = range_w;
  } else {
    range = minf(range_w, range_h); /* both cut: both overestimate */
  }
  /* A pinhole camera sizes things by their depth along the optical axis,
   * not by their distance: off the axis the distance is depth / cos of the
   * bearing of what is seen (30 deg off, 15 % further). */
  const float seen = atanf((c - 0.5f * (xm + xM)) / f);
  range = clampf(range / cosf(seen), 0.05f, 20.0f);

  float bearing; /* deg, + left, of the obstacle's centre */
  const float half_angle = atanf(0.5f * width / range) * RAD_TO_DEG;
  if (cut.left && !cut.right) {
    bearing = atanf((c - xM) / f) * RAD_TO_DEG + half_angle;
  } else if (cut.right && !cut.left) {
    bearing = atanf((c - xm) / f) * RAD_TO_DEG - half_angle;
  } else {
    bearing = seen * RAD_TO_DEG;
  }
  /* The box ranges the obstacle's nearest edge; the centre lies beyond by
   * half the depth (face-on) to half the diagonal (corner-on): by (width +
   * depth) / pi on average over the rotations, which no box shows. */
  float behind = (width + cfg->class_depth[cls]) * GUARD_INV_PI;
  if (!cut.left && !cut.right && width > cfg->class_depth[cls]) {
    /* An obstacle wider than deep seen face-on has its front corners where
     * the box's edges are, at the nearest edge's depth, and that far behind
     * they stick out of the disc (a large's by 0.13 m): no farther than
     * keeps both in it. Face-on, the edges' spread at that depth is the
     * class's width; seen askew, its far corners make the box narrower
     * (furniture called a large, too), and the average stands. A box too
     * wide for both corners to fit is two obstacles side by side, placed
     * as before. (Square footprints stick out 0.05 m at most, and their
     * discs moved nearer closed passages.) */
    const float h = 0.5f * range * cosf(seen) * (xM - xm) / f; /* half the edges' spread */
    const float r = disc_radius(cfg, cls);
    const float across = h * cosf(seen);
    const float q = r * r - across * across;
    if (q > 0.0f && h >= GUARD_FACE_ON * 0.5f * width) {
      behind = clampf(sqrtf(q) - h * fabsf(sinf(seen)), 0.0f, behind);
    }
  }
  const float centre = range + behind;
  const float heading = (cam->yaw_deg + bearing) / RAD_TO_DEG;
  *ox = cam->x + centre * cosf(heading);
  *oy = cam->y + centre * sinf(heading);
  *range_out = range;
}

static float dist_sq(float ax, float ay, float bx, float by) {
  return (ax - bx) * (ax - bx) + (ay - by) * (ay - by);
}

/* The remembered disc nearest (ox, oy) within the association gate, or -1. */
static int associate(const planner_guard_t *g, float ox, float oy, float gate) {
  int match = -1;
  float best = gate;
  for (int i = 0; i < PLANNER_MEMORY_SLOTS; i++) {
    const planner_disc_t *d = &g->discs[i];
    if (!d->active) {
      continue;
    }
    const float dist = sqrtf(dist_sq(d->x, d->y, ox, oy));
    if (dist < best) {
      best = dist;
      match = i;
    }
  }
  return match;
}

/* Whether the disc (x, y, r) lies wholly where the operator's map already
 * keeps the drone away: inside a keep-out box (the furniture, which the
 * detector takes for an obstacle now and then) or beyond the fence (the
 * walls). Such a disc would only take a slot: a real obstacle there is
 * avoided anyway, so dropping it is safe whatever it is. */
static bool known_ground(const planner_config_t *cfg, float x, float y, float r) {
  if (cfg->fence_x_min < cfg->fence_x_max && cfg->fence_y_min < cfg->fence_y_max &&
      (x < cfg->fence_x_min - r || x > cfg->fence_x_max + r || y < cfg->fence_y_min - r ||
       y > cfg->fence_y_max + r)) {
    return true;
  }
  for (int k = 0; k < PLANNER_KEEPOUTS; k++) {
    const float *b = &cfg->keepout[4 * k];
    if (x >= b[0] + r && x <= b[1] - r && y >= b[2] + r && y <= b[3] - r) {
      return true; /* an unused box (x_min >= x_max) holds nothing */
    }
  }
  return false;
}

static void guard_observe_box(planner_t *p, int cls, float xm, float ym, float xM,
                              float yM, float img_w, float img_h, float score,
                              uint32_t capture_ms, const planner_pose_t *cam) {
  const planner_config_t *cfg = &p->cfg;
  planner_guard_t *g = &p->guard;
  const box_cuts_t cut = box_cuts(xm, ym, xM, yM, img_w, img_h);
  float ox, oy, range;
  place(cfg, cls, xm, ym, xM, yM, img_w, cut, cam, &ox, &oy, &range);
  int match = associate(g, ox, oy, 0.3f + 0.15f * range);
  /* The class of a disc is that of its most confident box in full view. A
   * box touching a border is often of another class (a large seen up close
   * and cut is called a cube; a cube up close, a large): it, or a box less
   * confident than the disc's best, is placed as the disc's class and
   * leaves it as it is. */
  const bool full_view = in_full_view(cut);
  const bool sets_class = full_view && (match < 0 || score > g->discs[match].score);
  int keep = cls;
  if (match >= 0 && !sets_class && g->discs[match].cls != cls) {
    keep = g->discs[match].cls;
    place(cfg, keep, xm, ym, xM, yM, img_w, cut, cam, &ox, &oy, &range);
  }
  if (known_ground(cfg, ox, oy, GUARD_KNOWN_INSET_M)) {
    return; /* furniture or the walls: the map has it already */
  }
  /* Cut by a side and by the top or bottom, a box ranges nothing well (the
   * drone is beside the obstacle, or close to it; both ranges are too far):
   * it keeps a disc it matches alive, where it is. Cut by one side only (the
   * drone is beside it), it places no new disc: such discs lay 0.2-0.4 m
   * behind the obstacle and, remembered, blocked free ways. One filling the
   * view still does: something is right in front. Ranged by its width, a
   * box counts as cut by a side within GUARD_NEAR_SIDE_PX of it: a
   * detector's edges are a few px off, and a sliver of an obstacle cut by
   * the border, taken for all of its width, was ranged 1-2 m too far (with
   * 3 px of jitter, such discs closed both ways round a `gap`'s pair). */
  planner_disc_t *d;
  const bool cut_badly = cut.vertical && (cut.near_left || cut.near_right);
  /* A box in full view is at least as wide as the class's narrowest side at
   * the depth its height gives (height x narrowest / the class's height in
   * px, at any rotation). Much narrower, it is a sliver of an obstacle
   * mostly hidden behind another (the rest of it anywhere behind that one):
   * the sliver's centre is not the obstacle's, and a disc placed there,
   * 0.6 m off, had closed the way round a row. It counts as a box cut
   * badly does. */
  const float narrowest = minf(cfg->class_width[keep], cfg->class_depth[keep]);
  const bool sliver = full_view && (xM - xm) * cfg->class_height[keep] <
                                       GUARD_SLIVER * (yM - ym) * narrowest;
  const bool ranges_badly = cut_badly || sliver;
  if (ranges_badly && match >= 0) {
    d = &g->discs[match];
    d->seen_ms = capture_ms;
    d->misses = 0;
    return;
  }
  if (ranges_badly && !(cut.near_left && cut.near_right)) {
    return; /* from beside, or mostly hidden: nothing new */
  }
  if (match < 0 && score < cfg->new_score) {
    return; /* a weak box: the detector's false alarms score low */
  }
  const bool refined = match >= 0;
  if (refined) {
    d = &g->discs[match];
    d->x += 0.5f * (ox - d->x);
    d->y += 0.5f * (oy - d->y);
  } else {
    /* A free slot, else the one seen least recently. */
    int slot = -1;
    uint32_t oldest_age = 0;
    for (int i = 0; i < PLANNER_MEMORY_SLOTS && slot < 0; i++) {
      if (!g->discs[i].active) {
        slot = i;
      }
    }
    for (int i = 0; i < PLANNER_MEMORY_SLOTS && slot < 0; i++) {
      const uint32_t age = ms_since(capture_ms, g->discs[i].seen_ms);
      if (age >= oldest_age) {
        oldest_age = age;
        match = i;
      }
    }
    if (slot < 0) {
      slot = match;
    }
    d = &g->discs[slot];
    d->x = ox;
    d->y = oy;
  }
  d->radius = disc_radius(cfg, keep);
  if (sets_class) {
    d->score = score;
  } else if (!refined) {
    d->score = 0.0f; /* placed by a box that fills the view: any full one sets it */
  }
  d->seen_ms = capture_ms;
  d->active = 1;
  d->misses = 0;
  d->cls = (uint8_t)keep;
  /* One obstacle placed twice (its range misjudged): a disc whose centre
   * lies inside this one's radius is the same obstacle, and the one of the
   * two farther from the drone goes. Keeping the nearer errs on the safe
   * side: a box misranged too far (cut, or of a wider class) had pushed the
   * disc of the obstacle in front of the drone away behind it. */
  const float d_near = dist_sq(d->x, d->y, cam->x, cam->y);
  for (int i = 0; i < PLANNER_MEMORY_SLOTS; i++) {
    planner_disc_t *o = &g->discs[i];
    if (o != d && o->active &&
        sqrtf(dist_sq(o->x, o->y, d->x, d->y)) < maxf(d->radius, o->radius)) {
      if (dist_sq(o->x, o->y, cam->x, cam->y) < d_near) {
        o->seen_ms = capture_ms; /* seen again, as the nearer */
        o->misses = 0;
        d->active = 0;
        return;
      }
      o->active = 0;
    }
  }
}

int planner_observe(planner_t *p, int cls, float xm, float ym, float xM,
                    float yM, float img_w, float img_h, float score,
                    uint32_t capture_ms) {
  if (cls == PLANNER_CLASS_NONE) {
    if (p->cfg.mode == PLANNER_MODE_PAPER) {
      planner_observe_none(p);
      return PLANNER_OK;
    }
    /* Without an image size the view is unknown: nothing is forgotten. */
    planner_pose_t cam;
    if (isfinite(img_w) && img_w >= 1.0f && pose_at(&p->guard, capture_ms, &cam)) {
      guard_observe_none(p, img_w, &cam);
    }
    return PLANNER_OK;
  }
  const float v[] = {xm, ym, xM, yM, img_w, img_h};
  if (cls < 0 || cls >= PLANNER_CLASSES || !finite_all(v, 6) || xM < xm ||
      yM < ym || !(img_w >= 1.0f) || !(img_h >= 1.0f) || !in_range(score, 0.0f, 1.0f)) {
    return PLANNER_ERR_INVALID;
  }
  if (p->cfg.mode == PLANNER_MODE_PAPER) {
    return planner_observe_box(p, xm, ym, xM, yM, img_w);
  }
  planner_pose_t cam;
  if (!pose_at(&p->guard, capture_ms, &cam)) {
    return PLANNER_OK; /* no pose yet: nowhere to put it */
  }
  guard_observe_box(p, cls, xm, ym, xM, yM, img_w, img_h, score, capture_ms, &cam);
  return PLANNER_OK;
}

/* A disc as the steering sees it from (x, y). */
typedef struct {
  float bearing;  /* deg, world */
  float half;     /* deg, half-width of the blocked interval */
  float dist;     /* m, to the centre */
  float radius;   /* m, the disc's own */
  float cx, cy;   /* m, centre */
} guard_view_t;

/* Sweeps the world heading h past every blocked interval towards side
 * (+1 ccw, -1 cw); returns the swept angle (deg, >= 0), 360 if blocked all
 * round. */
static float sweep(const guard_view_t *v, int n, float goal, int side, float *h) {
  float swept = 0.0f;
  *h = goal;
  for (int pass = 0; pass <= n; pass++) {
    bool moved = false;
    for (int i = 0; i < n; i++) {
      const float off = wrap_deg(*h - v[i].bearing);
      if (fabsf(off) < v[i].half) {
        /* Out through the edge on this side. */
        const float step = v[i].half + GUARD_SWEEP_EPS_DEG - (float)side * off;
        swept += step;
        *h = wrap_deg(*h + (float)side * step);
        moved = true;
      }
    }
    if (!moved) {
      return swept;
    }
  }
  return 360.0f;
}

/* A half-plane the speed must stop short of: a wall of the fence or a
 * keep-out, its distance (m, <= 0 beyond it) and unit normal. */
typedef struct {
  float d, nx, ny;
} guard_plane_t;

/* Adds the half-plane (d, nx, ny), normal at world bearing deg, seen from
 * (x, y): it caps the speed, and blocks the headings that would reach it
 * within the look-ahead, an interval of acos(d / look) about the normal (a
 * half-plane and more from beyond it). */
static void add_half_plane(guard_plane_t *planes, int *n_planes, guard_view_t *v, int *n,
                           guard_plane_t plane, float bearing, float look, float x,
                           float y) {
  planes[(*n_planes)++] = plane;
  if (plane.d >= look) {
    return;
  }
  guard_view_t *w = &v[(*n)++];
  w->bearing = bearing;
  w->half = plane.d > 0.0f ? acosf(plane.d / look) * RAD_TO_DEG : 100.0f;
  w->dist = 0.0f;
  w->radius = -1.0f; /* a half-plane: no free run to a disc */
  w->cx = x;
  w->cy = y;
}

static int guard_tick(planner_t *p, uint32_t now_ms, float x, float y,
                      float yaw_deg, planner_output_t *out) {
  planner_guard_t *g = &p->guard;
  const planner_config_t *cfg = &p->cfg;
  float v_d = 0.0f, yaw_rate = 0.0f, psi_r = 0.0f, psi_rep = 0.0f;
  int event = PLANNER_EVENT_NONE;

  for (int i = 0; i < PLANNER_MEMORY_SLOTS; i++) {
    if (g->discs[i].active && ms_since(now_ms, g->discs[i].seen_ms) > cfg->memory_ms) {
      g->discs[i].active = 0;
    }
  }
  float dist;
  if (p->done || p->waypoint_count == 0 || update_target(p, x, y, &dist, &event)) {
    fill_output(p, 0.0f, 0.0f, 0.0f, 0.0f, event, out);
    return PLANNER_OK;
  }
  const float tx = p->waypoints[2 * p->waypoint_index];
  const float ty = p->waypoints[2 * p->waypoint_index + 1];
  const float goal = atan2f(ty - y, tx - x) * RAD_TO_DEG;

  guard_view_t v[PLANNER_MEMORY_SLOTS + 4 + PLANNER_KEEPOUTS];
  int n = 0;
  float nearest = INFINITY; /* surface distance of the nearest disc in reach */
  int nearest_i = 0;
  for (int i = 0; i < PLANNER_MEMORY_SLOTS; i++) {
    const planner_disc_t *d = &g->discs[i];
    if (!d->active) {
      continue;
    }
    const float dx = d->x - x;
    const float dy = d->y - y;
    const float dd = sqrtf(dx * dx + dy * dy);
    if (dd - d->radius > dist + cfg->gate_m) {
      continue; /* beyond the target */
    }
    float inflated = d->radius + cfg->clearance_m;
    const float to_target = sqrtf(dist_sq(tx, ty, d->x, d->y));
    if (to_target < inflated + GUARD_TARGET_GAP_M) {
      inflated = to_target - GUARD_TARGET_GAP_M;
      if (inflated < GUARD_MIN_RADIUS_M) {
        continue; /* the target is on it: nothing to steer round */
      }
    }
    guard_view_t *w = &v[n++];
    w->bearing = atan2f(dy, dx) * RAD_TO_DEG;
    w->dist = dd;
    /* The speed stops short of the disc by the drone's own size. */
    w->radius = minf(d->radius + GUARD_DISC_STOP_M, inflated);
    w->cx = d->x;
    w->cy = d->y;
    if (dd > inflated) {
      w->half = asinf(inflated / dd) * RAD_TO_DEG;
    } else {
      /* Inside the inflated disc: the half-plane towards it, and more the
       * deeper in, so the way out also leads away. */
      const float depth = clampf((inflated - dd) / maxf(inflated - w->radius, 1e-3f),
                                 0.0f, 1.0f);
      w->half = 90.0f + 45.0f * depth;
    }
    if (dd - d->radius < nearest) {
      nearest = dd - d->radius;
      nearest_i = n - 1;
    }
  }

  /* The fence's walls and the keep-outs. */
  guard_plane_t planes[4 + PLANNER_KEEPOUTS];
  int n_planes = 0;
  const float look = minf(cfg->fence_m, dist);

  /* The fence: each wall nearer than the look-ahead blocks the headings that
   * would reach it within it, an interval about its outward normal. The
   * look-ahead never exceeds the target's distance, so the straight line to
   * a target inside the (convex) area is never blocked. A target outside
   * it, or no fence, leaves the walls out. */
  /* The walls' distances, +x, -y, -x, +y, and outward normals; the
   * distances infinite without a fence. */
  static const float nx4[4] = {1.0f, 0.0f, -1.0f, 0.0f};
  static const float ny4[4] = {0.0f, -1.0f, 0.0f, 1.0f};
  static const float normal4[4] = {0.0f, -90.0f, 180.0f, 90.0f};
  float d4[4] = {INFINITY, INFINITY, INFINITY, INFINITY};
  if (cfg->fence_x_min < cfg->fence_x_max && cfg->fence_y_min < cfg->fence_y_max &&
      tx >= cfg->fence_x_min && tx <= cfg->fence_x_max && ty >= cfg->fence_y_min &&
      ty <= cfg->fence_y_max) {
    d4[0] = cfg->fence_x_max - x;
    d4[1] = y - cfg->fence_y_min;
    d4[2] = x - cfg->fence_x_min;
    d4[3] = cfg->fence_y_max - y;
    for (int k = 0; k < 4; k++) {
      const guard_plane_t wall = {d4[k], nx4[k], ny4[k]};
      add_half_plane(planes, &n_planes, v, &n, wall, normal4[k], look, x, y);
    }
  }

  /* The keep-outs: the half-plane touching each at its point nearest the
   * drone holds the whole box, so blocking what reaches it within the
   * look-ahead errs on the safe side. From inside, the nearest side's
   * half-plane, so the way out is free. A target inside a box leaves it out. */
  /* A box farther (on either axis) than both the look-ahead and the free run
   * that could cap the speed changes nothing: skipped before the square root. */
  float no_effect_m = cfg->v_max / cfg->k_stop + GUARD_FENCE_STOP_M;
  no_effect_m = maxf(look, no_effect_m);
  for (int k = 0; k < PLANNER_KEEPOUTS; k++) {
    const float *b = &cfg->keepout[4 * k];
    /* Plain comparisons, the most likely first: most boxes are far. */
    if (b[0] - x > no_effect_m || x - b[1] > no_effect_m || b[2] - y > no_effect_m ||
        y - b[3] > no_effect_m || !(b[0] < b[1] && b[2] < b[3]) ||
        (tx >= b[0] && tx <= b[1] && ty >= b[2] && ty <= b[3])) {
      continue;
    }
    const float dx = clampf(x, b[0], b[1]) - x;
    const float dy = clampf(y, b[2], b[3]) - y;
    float d = sqrtf(dx * dx + dy * dy);
    float nx, ny, bearing;
    if (d > 0.0f && (dx == 0.0f || dy == 0.0f)) {
      /* Beside a side: a wall's normal, and a nearer wall of the fence
       * with that normal blocks more and stops sooner (a desk against it). */
      const int wall = dx > 0.0f ? 0 : (dy < 0.0f ? 1 : (dx < 0.0f ? 2 : 3));
      if (d4[wall] <= d) {
        continue;
      }
      nx = dx / d;
      ny = dy / d;
      bearing = normal4[wall];
    } else if (d > 0.0f) {
      nx = dx / d;
      ny = dy / d;
      bearing = atan2f(dy, dx) * RAD_TO_DEG;
    } else {
      /* Inside: the side least deep wins (the first of equals); the normal
       * points into the box, away from that side. */
      const float depth4[4] = {x - b[0], b[1] - x, y - b[2], b[3] - y};
      static const float into_x[4] = {1.0f, -1.0f, 0.0f, 0.0f};
      static const float into_y[4] = {0.0f, 0.0f, 1.0f, -1.0f};
      static const float into_deg[4] = {0.0f, 180.0f, 90.0f, -90.0f};
      int s = 0;
      for (int j = 1; j < 4; j++) {
        s = depth4[j] < depth4[s] ? j : s;
      }
      d = -depth4[s];
      nx = into_x[s];
      ny = into_y[s];
      bearing = into_deg[s];
    }
    const guard_plane_t side = {d, nx, ny};
    add_half_plane(planes, &n_planes, v, &n, side, bearing, look, x, y);
  }

  float heading = goal;
  bool blocked = false;
  for (int i = 0; i < n; i++) {
    blocked = blocked || fabsf(wrap_deg(goal - v[i].bearing)) < v[i].half;
  }
  if (blocked) {
    g->have_free = 0;
    float h_left, h_right;
    const float left = sweep(v, n, goal, 1, &h_left);
    const float right = sweep(v, n, goal, -1, &h_right);
    if (g->side == 0) {
      g->side = right < left ? -1 : 1;
    } else if (g->side > 0 && left > right + GUARD_SWITCH_DEG) {
      g->side = -1;
    } else if (g->side < 0 && right > left + GUARD_SWITCH_DEG) {
      g->side = 1;
    }
    heading = g->side > 0 ? h_left : h_right;
    if (left >= 360.0f && right >= 360.0f) {
      /* Hemmed in all round (discs that overlap, or a false alarm beside a
       * real obstacle): back away from the nearest disc. */
      heading = wrap_deg(v[nearest_i].bearing + 180.0f);
    }
  } else if (g->side != 0) {
    if (!g->have_free) {
      g->have_free = 1;
      g->free_since_ms = now_ms;
    }
    /* Tested on the first free tick too: release_ms = 0 keeps no side. */
    if (ms_since(now_ms, g->free_since_ms) >= cfg->release_ms) {
      g->side = 0;
      g->have_free = 0;
    }
  }

  const float error = wrap_deg(heading - yaw_deg);
  /* Free run along the current heading to a disc's own radius. */
  const float yaw = yaw_deg / RAD_TO_DEG;
  const float ux = cosf(yaw), uy = sinf(yaw);
  float run = INFINITY;
  for (int i = 0; i < n; i++) {
    if (v[i].radius < 0.0f) {
      continue; /* a wall or a keep-out: below */
    }
    const float dx = v[i].cx - x, dy = v[i].cy - y;
    const float b = dx * ux + dy * uy;
    const float c2 = v[i].dist * v[i].dist - v[i].radius * v[i].radius;
    if (b > 0.0f && b * b >= c2) {
      run = minf(run, c2 > 0.0f ? b - sqrtf(b * b - c2) : 0.0f);
    }
  }
  /* Free run to the fence's and the keep-outs' half-planes along the current
   * heading, less a stop margin: (max(d, 0) - stop cos) / cos. Along a plane
   * or away from it the run is huge or infinite, the same speed either way,
   * so the test on cos decides nothing (the reference computes it with cos
   * floored at 1e-6). */
  for (int k = 0; k < n_planes; k++) {
    const float c = ux * planes[k].nx + uy * planes[k].ny;
    if (c > 0.0f) {
      const float ahead = maxf(0.0f, planes[k].d) - GUARD_FENCE_STOP_M * c;
      run = minf(run, ahead > 0.0f ? ahead / c : 0.0f);
    }
  }
  const float align = maxf(0.0f, cosf(error / RAD_TO_DEG));
  v_d = minf(cfg->v_max, dist) * align * align;
  v_d = minf(v_d, cfg->k_stop * run);
  yaw_rate = clampf(error / cfg->dt, -cfg->yaw_rate_max, cfg->yaw_rate_max);
  /* The same angle as target_bearing's, without its rotation and atan2f. */
  psi_r = wrap_deg(goal - yaw_deg);
  psi_rep = wrap_deg(heading - goal);
  p->last_psi_r = psi_r;
  p->risk = clampf((GUARD_RISK_FAR_M - nearest) / (GUARD_RISK_FAR_M - GUARD_RISK_NEAR_M),
                   0.0f, 1.0f);
  p->safety = 1.0f - p->risk;
  p->v_rep = (float)g->side;
  fill_output(p, v_d, yaw_rate, psi_r, psi_rep, event, out);
  return PLANNER_OK;
}

int planner_tick(planner_t *p, uint32_t now_ms, float x, float y,
                 float yaw_deg, planner_output_t *out) {
  if (p->cfg.mode == PLANNER_MODE_PAPER) {
    return planner_step(p, x, y, yaw_deg, out);
  }
  const float pose[] = {x, y, yaw_deg};
  if (!finite_all(pose, 3)) {
    fill_output(p, 0.0f, 0.0f, 0.0f, 0.0f, PLANNER_EVENT_NONE, out);
    return PLANNER_ERR_INVALID;
  }
  return guard_tick(p, now_ms, x, y, yaw_deg, out);
}
