#include "workload.h"

#include <math.h>
#include <stdbool.h>
#include <stddef.h>

#include "fmt.h"
#include "planner.h"

#define IMG_W 324.0f
#define IMG_H 244.0f
#define TICK_MS 10u
/* A detection well above the guard's new_score: every box may place a disc. */
#define WORKLOAD_SCORE 0.9f
#define DEG_PER_RAD 57.29577951f
#define PI_F 3.14159265f

typedef struct {
  float x, y;
  int cls;
} obstacle_t;

/* Four cubes and columns near the line to the first waypoint, inside the
 * fence's corridor: every one is within reach of the target all the way, the
 * first blocks its bearing. */
static const obstacle_t obstacles[WORKLOAD_OBSTACLES] = {
    {2.0f, 0.1f, 0}, {2.8f, -0.2f, 3}, {3.6f, 0.25f, 0}, {4.6f, -0.15f, 1}};
/* Every keep-out slot in use, as a furnished room fills them: two desks
 * beside the corridor, within the look-ahead all the way (they block
 * headings every tick), and six pieces along far walls. */
static const float keepouts[4 * PLANNER_KEEPOUTS] = {
    0.2f, 1.4f, 0.45f, 1.0f,   0.4f, 1.6f, -1.0f, -0.45f,
    -2.0f, 0.0f, 3.0f, 3.8f,   1.0f, 3.0f, 3.0f, 3.8f,   3.5f, 5.0f, 3.0f, 3.8f,
    -2.0f, 0.0f, -3.8f, -3.0f, 1.0f, 3.0f, -3.8f, -3.0f, 3.5f, 5.0f, -3.8f, -3.0f};
static const float waypoints[] = {6.0f, 0.0f, 6.0f, 3.0f};

static uint32_t clock_now(const replay_platform_t *plat) {
  return plat->clock != NULL ? plat->clock() : 0u;
}

/* The box a camera at (x, y, yaw) sees of ob, as planner.h's model has it:
 * the nearest edge (width + depth) / pi short of the centre, sized by its
 * depth along the camera's axis, centred on the bearing. */
static void camera_box(const planner_config_t *cfg, const obstacle_t *ob, float x, float y,
                       float yaw_deg, float box[4]) {
  const float dx = ob->x - x, dy = ob->y - y;
  const float range = sqrtf(dx * dx + dy * dy) -
                      (cfg->class_width[ob->cls] + cfg->class_depth[ob->cls]) / PI_F;
  const float bearing = atan2f(dy, dx) - yaw_deg / DEG_PER_RAD;
  const float depth = range * cosf(bearing);
  const float mid = 0.5f * IMG_W - cfg->focal_px * tanf(bearing);
  const float half_w = 0.5f * cfg->focal_px * cfg->class_width[ob->cls] / depth;
  const float half_h = 0.5f * cfg->focal_px * cfg->class_height[ob->cls] / depth;
  box[0] = fmaxf(mid - half_w, 0.0f);
  box[1] = fmaxf(0.5f * IMG_H - half_h, 0.0f);
  box[2] = fminf(mid + half_w, IMG_W);
  box[3] = fminf(0.5f * IMG_H + half_h, IMG_H);
}

static bool output_finite(const planner_output_t *o) {
  return isfinite(o->v_forward) && isfinite(o->yaw_rate) && isfinite(o->safety) &&
         isfinite(o->v_rep) && isfinite(o->risk) && isfinite(o->psi_r) && isfinite(o->psi_rep);
}

static int active_discs(const planner_t *p) {
  int n = 0;
  for (int i = 0; i < PLANNER_MEMORY_SLOTS; i++) {
    n += p->guard.discs[i].active;
  }
  return n;
}

static planner_t planner; /* caller-owned state; static to keep the stack small */

int workload_run(const replay_platform_t *plat, workload_result_t *res) {
  planner_config_t cfg;
  planner_config_default(&cfg);
  cfg.mode = PLANNER_MODE_GUARD;
  /* The empty frames must not drop the discs the flight keeps in view. */
  cfg.forget_frames = 100;
  /* A corridor of a fence 0.35 m either side: both walls block headings
   * every tick, on top of the discs (the second waypoint is outside it). */
  cfg.fence_x_min = -1.0f;
  cfg.fence_x_max = 10.0f;
  cfg.fence_y_min = -0.35f;
  cfg.fence_y_max = 0.35f;
  for (int i = 0; i < 4 * PLANNER_KEEPOUTS; i++) {
    cfg.keepout[i] = keepouts[i];
  }
  planner_init(&planner, &cfg);
  res->ticks = 0;
  res->observations = 0;
  res->failures = 0;
  res->fewest_discs = PLANNER_MEMORY_SLOTS;
  if (planner_set_waypoints(&planner, waypoints, 2) != PLANNER_OK) {
    res->failures++;
  }

  uint32_t now = 1000u;
  float x = 0.0f;
  const float y = 0.0f, yaw = 0.0f;
  float box[4];
  /* Remember all four from the start. */
  planner_record_pose(&planner, now, x, y, yaw);
  for (int i = 0; i < WORKLOAD_OBSTACLES; i++) {
    camera_box(&cfg, &obstacles[i], x, y, yaw, box);
    if (planner_observe(&planner, obstacles[i].cls, box[0], box[1], box[2], box[3], IMG_W,
                        IMG_H, WORKLOAD_SCORE, now) != PLANNER_OK) {
      res->failures++;
    }
  }
  for (int k = 0; k < WORKLOAD_TICKS; k++) {
    now += TICK_MS;
    uint32_t t0 = clock_now(plat);
    planner_record_pose(&planner, now, x, y, yaw);
    res->pose_ticks[k] = clock_now(plat) - t0;

    if (k % WORKLOAD_FRAME_EVERY == 0) {
      /* Each frame shows the next obstacle in turn, every fourth none. */
      const int frame = k / WORKLOAD_FRAME_EVERY;
      const obstacle_t *ob = &obstacles[frame % WORKLOAD_OBSTACLES];
      const bool empty = frame % 4 == 3;
      camera_box(&cfg, ob, x, y, yaw, box);
      t0 = clock_now(plat);
      int rc = planner_observe(&planner, empty ? PLANNER_CLASS_NONE : ob->cls, box[0], box[1],
                               box[2], box[3], IMG_W, IMG_H, WORKLOAD_SCORE, now - 60u);
      res->observe_ticks[res->observations++] = clock_now(plat) - t0;
      res->failures += rc != PLANNER_OK;
    }

    planner_output_t out;
    t0 = clock_now(plat);
    int rc = planner_tick(&planner, now, x, y, yaw, &out);
    res->tick_ticks[res->ticks++] = clock_now(plat) - t0;
    res->failures += rc != PLANNER_OK || !output_finite(&out);
    const int discs = active_discs(&planner);
    res->fewest_discs = discs < res->fewest_discs ? discs : res->fewest_discs;

    /* Scripted, straight along x at 0.2 m/s, not turning as told: the
     * obstacles stay ahead and in view, the target's bearing blocked. */
    x += 0.2f * 0.001f * (float)TICK_MS;
  }
  res->failures += res->fewest_discs != WORKLOAD_OBSTACLES;

  const bool pass = res->failures == 0;
  fmt_t f;
  fmt_reset(&f);
  fmt_str(&f, "workload guard: ");
  fmt_int(&f, res->ticks);
  fmt_str(&f, " ticks, ");
  fmt_int(&f, res->observations);
  fmt_str(&f, " observations, ");
  fmt_int(&f, res->fewest_discs);
  fmt_str(&f, " discs at the fewest, ");
  fmt_int(&f, res->failures);
  fmt_str(&f, pass ? " failures: PASS" : " failures: FAIL");
  plat->write(f.buf);
  return pass ? 0 : 1;
}
