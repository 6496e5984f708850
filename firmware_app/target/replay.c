#include "replay.h"

#include <math.h>
#include <stdbool.h>
#include <stddef.h>

#include "fmt.h"
#include "planner.h"

/* The vectors' tolerance: rel 1e-3 or abs 1e-3. */
#define REPLAY_ABS_TOL 1e-3f
#define REPLAY_REL_TOL 1e-3f

typedef struct {
  const replay_platform_t *plat;
  replay_result_t *res;
  int scenario;
  int call;
} replay_ctx_t;

static void report(replay_ctx_t *c, const char *what, fmt_t *detail) {
  c->res->mismatches++;
  if (c->res->mismatches > REPLAY_MAX_REPORTS) {
    return;
  }
  fmt_t f;
  fmt_reset(&f);
  fmt_str(&f, "MISMATCH scenario ");
  fmt_int(&f, c->scenario);
  fmt_str(&f, " call ");
  fmt_int(&f, c->call);
  fmt_str(&f, ": ");
  fmt_str(&f, what);
  if (detail != NULL) {
    fmt_str(&f, detail->buf);
  }
  c->plat->write(f.buf);
}

static bool float_close(float got, float exp) {
  if (isnan(exp)) {
    return isnan(got);
  }
  if (isinf(exp)) {
    return got == exp;
  }
  return fabsf(got - exp) <= REPLAY_ABS_TOL + REPLAY_REL_TOL * fabsf(exp);
}

static void check_float(replay_ctx_t *c, const char *name, float got, float exp) {
  if (!float_close(got, exp)) {
    fmt_t d;
    fmt_reset(&d);
    fmt_str(&d, " got ");
    fmt_float(&d, got, 6);
    fmt_str(&d, " expected ");
    fmt_float(&d, exp, 6);
    report(c, name, &d);
  }
}

static void check_int(replay_ctx_t *c, const char *name, int got, int exp) {
  if (got != exp) {
    fmt_t d;
    fmt_reset(&d);
    fmt_str(&d, " got ");
    fmt_int(&d, got);
    fmt_str(&d, " expected ");
    fmt_int(&d, exp);
    report(c, name, &d);
  }
}

static void check_output(replay_ctx_t *c, const planner_output_t *got,
                         const planner_output_t *exp) {
#define CHECK_F(field) check_float(c, #field, got->field, exp->field);
#define CHECK_I(field) check_int(c, #field, got->field, exp->field);
  CHECK_F(v_forward)
  CHECK_F(yaw_rate)
  CHECK_F(safety)
  CHECK_F(v_rep)
  CHECK_F(risk)
  CHECK_F(psi_r)
  CHECK_F(psi_rep)
  CHECK_I(waypoint_index)
  CHECK_I(event)
  CHECK_I(done)
#undef CHECK_F
#undef CHECK_I
}

/* Starts from the defaults and applies the fields the scenario names. */
static void scenario_config(const vec_scenario_t *sc, planner_config_t *cfg) {
  planner_config_default(cfg);
  int bit = 0;
#define APPLY(field)                         \
  if ((sc->cfg_mask & (1u << bit)) != 0u) {  \
    cfg->field = sc->config.field;           \
  }                                          \
  bit++;
  VEC_CONFIG_FIELDS(APPLY)
#undef APPLY
}

static uint32_t clock_now(const replay_platform_t *plat) {
  return plat->clock != NULL ? plat->clock() : 0u;
}

static void run_scenario(replay_ctx_t *c, const vec_scenario_t *sc) {
  planner_config_t cfg;
  planner_t p;
  scenario_config(sc, &cfg);
  c->call = -1;
  if (planner_config_check(&cfg) != PLANNER_OK) {
    report(c, "config rejected by planner_config_check", NULL);
  }
  planner_init(&p, &cfg);
  if (sc->waypoint_count > 0 &&
      planner_set_waypoints(&p, sc->waypoints, sc->waypoint_count) != PLANNER_OK) {
    report(c, "planner_set_waypoints failed", NULL);
  }
  replay_result_t *res = c->res;
  for (int i = 0; i < sc->call_count; i++) {
    const vec_call_t *call = &sc->calls[i];
    c->call = i;
    switch (call->op) {
      case VEC_OP_NONE:
        planner_observe_none(&p);
        break;
      case VEC_OP_BOX: {
        const float *a = call->args;
        uint32_t t0 = clock_now(c->plat);
        /* The status is not part of the vectors: an invalid box must leave
         * the state alone, which the next step's expectations check. */
        (void)planner_observe_box(&p, a[0], a[1], a[2], a[3], a[4]);
        uint32_t t1 = clock_now(c->plat);
        if (res->box_samples < REPLAY_MAX_SAMPLES) {
          res->box_ticks[res->box_samples++] = t1 - t0;
        }
        res->boxes++;
        break;
      }
      case VEC_OP_STEP: {
        planner_output_t out;
        const float *a = call->args;
        uint32_t t0 = clock_now(c->plat);
        (void)planner_step(&p, a[0], a[1], a[2], &out);
        uint32_t t1 = clock_now(c->plat);
        if (res->step_samples < REPLAY_MAX_SAMPLES) {
          res->step_ticks[res->step_samples++] = t1 - t0;
        }
        res->steps++;
        check_output(c, &out, &call->expect);
        break;
      }
      default:
        report(c, "unknown op", NULL);
        break;
    }
  }
}

int replay_run(const replay_platform_t *plat, replay_result_t *res) {
  replay_ctx_t c = {.plat = plat, .res = res, .scenario = 0, .call = -1};
  res->scenarios = 0;
  res->steps = 0;
  res->boxes = 0;
  res->mismatches = 0;
  res->step_samples = 0;
  res->box_samples = 0;
  for (int s = 0; s < vec_scenario_count; s++) {
    c.scenario = s;
    run_scenario(&c, &vec_scenarios[s]);
    res->scenarios++;
  }
  if (res->mismatches > REPLAY_MAX_REPORTS) {
    fmt_t f;
    fmt_reset(&f);
    fmt_str(&f, "... ");
    fmt_int(&f, res->mismatches - REPLAY_MAX_REPORTS);
    fmt_str(&f, " more mismatches not shown");
    plat->write(f.buf);
  }
  fmt_t f;
  fmt_reset(&f);
  fmt_str(&f, "replay: ");
  fmt_int(&f, res->scenarios);
  fmt_str(&f, " scenarios, ");
  fmt_int(&f, res->steps);
  fmt_str(&f, " steps, ");
  fmt_int(&f, res->boxes);
  fmt_str(&f, " boxes, ");
  fmt_int(&f, res->mismatches);
  fmt_str(&f, res->mismatches == 0 && res->steps > 0 ? " mismatches: PASS" : " mismatches: FAIL");
  plat->write(f.buf);
  return (res->mismatches == 0 && res->steps > 0) ? 0 : 1;
}

replay_stats_t replay_stats(uint32_t *v, int n) {
  /* Insertion sort: a few hundred samples, no library qsort needed. */
  for (int i = 1; i < n; i++) {
    uint32_t x = v[i];
    int j = i - 1;
    while (j >= 0 && v[j] > x) {
      v[j + 1] = v[j];
      j--;
    }
    v[j + 1] = x;
  }
  replay_stats_t st = {v[0], v[(n - 1) / 2], v[n - 1]};
  return st;
}
