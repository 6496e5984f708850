#include "replay.h"

#include <math.h>
#include <stdbool.h>
#include <stddef.h>
#include <string.h>

#include "fmt.h"
#include "planner.h"

/* The vectors' tolerance: rel 1e-3 or abs 1e-3. */
#define REPLAY_ABS_TOL 1e-3f
#define REPLAY_REL_TOL 1e-3f

typedef struct {
  const replay_platform_t *plat;
  const vec_table_t *table;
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
  fmt_str(&f, "MISMATCH ");
  fmt_str(&f, c->table->name);
  fmt_str(&f, " scenario ");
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

static void check_status(replay_ctx_t *c, int got, int exp) {
  check_int(c, "status", got, exp);
}

/* The active discs in slot order against the expected ones. */
static void check_discs(replay_ctx_t *c, const planner_t *p, const vec_call_t *call) {
  int n = 0;
  for (int i = 0; i < PLANNER_MEMORY_SLOTS; i++) {
    const planner_disc_t *d = &p->guard.discs[i];
    if (!d->active) {
      continue;
    }
    if (n < call->disc_count) {
      check_float(c, "disc x", d->x, call->discs[3 * n]);
      check_float(c, "disc y", d->y, call->discs[3 * n + 1]);
      check_float(c, "disc radius", d->radius, call->discs[3 * n + 2]);
    }
    n++;
  }
  check_int(c, "active discs", n, call->disc_count);
}

/* Starts from the defaults and applies the fields the scenario names. */
static void scenario_config(const vec_scenario_t *sc, planner_config_t *cfg) {
  planner_config_default(cfg);
  int bit = 0;
#define APPLY(field)                        \
  if ((sc->cfg_mask & (1u << bit)) != 0u) { \
    cfg->field = sc->config.field;          \
  }                                         \
  bit++;
#define APPLY_ARRAY(field, n)                     \
  if ((sc->cfg_mask & (1u << bit)) != 0u) {       \
    for (int k = 0; k < (n); k++) {               \
      cfg->field[k] = sc->config.field[k];        \
    }                                             \
  }                                               \
  bit++;
  VEC_CONFIG_FIELDS(APPLY, APPLY_ARRAY)
#undef APPLY
#undef APPLY_ARRAY
}

static uint32_t clock_now(const replay_platform_t *plat) {
  return plat->clock != NULL ? plat->clock() : 0u;
}

/* One call; returns its status (0 for the calls that have none). */
static int run_call(planner_t *p, const vec_call_t *call, planner_output_t *out) {
  const float *a = call->args;
  switch (call->op) {
    case VEC_OP_NONE:
      planner_observe_none(p);
      return PLANNER_OK;
    case VEC_OP_BOX:
      return planner_observe_box(p, a[0], a[1], a[2], a[3], a[4]);
    case VEC_OP_STEP:
      return planner_step(p, a[0], a[1], a[2], out);
    case VEC_OP_POSE:
      planner_record_pose(p, call->t_ms, a[0], a[1], a[2]);
      return PLANNER_OK;
    case VEC_OP_OBSERVE:
      return planner_observe(p, call->cls, a[0], a[1], a[2], a[3], a[4], a[5], a[6],
                             call->t_ms);
    case VEC_OP_TICK:
      return planner_tick(p, call->t_ms, a[0], a[1], a[2], out);
    default:
      return PLANNER_ERR_INVALID;
  }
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
    if ((unsigned)call->op >= VEC_OP_COUNT) {
      report(c, "unknown op", NULL);
      continue;
    }
    planner_output_t out;
    uint32_t t0 = clock_now(c->plat);
    int rc = run_call(&p, call, &out);
    uint32_t t1 = clock_now(c->plat);
    if (res->samples[call->op] < REPLAY_MAX_SAMPLES) {
      res->ticks[call->op][res->samples[call->op]++] = t1 - t0;
    }
    res->calls[call->op]++;
    /* The paper vectors give no status: an invalid box must leave the state
     * alone, which the next step's expectations check. */
    if (call->op == VEC_OP_OBSERVE || call->op == VEC_OP_TICK) {
      check_status(c, rc, call->rc);
    }
    if (call->op == VEC_OP_STEP || call->op == VEC_OP_TICK) {
      check_output(c, &out, &call->expect);
    }
    if (call->check_discs) {
      check_discs(c, &p, call);
    }
  }
}

/* The summary's counts, in print order; ops without calls are left out. */
static const struct {
  vec_op_t op;
  const char *plural;
} summary_ops[] = {{VEC_OP_STEP, " steps, "},     {VEC_OP_BOX, " boxes, "},
                   {VEC_OP_TICK, " ticks, "},     {VEC_OP_OBSERVE, " observations, "},
                   {VEC_OP_POSE, " poses, "}};

int replay_run(const replay_platform_t *plat, const vec_table_t *table,
               replay_result_t *res) {
  replay_ctx_t c = {.plat = plat, .table = table, .res = res, .scenario = 0, .call = -1};
  res->scenarios = 0;
  res->mismatches = 0;
  for (int op = 0; op < VEC_OP_COUNT; op++) {
    res->calls[op] = 0;
    res->samples[op] = 0;
  }
  for (int s = 0; s < table->count; s++) {
    c.scenario = s;
    run_scenario(&c, &table->scenarios[s]);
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
  const bool pass =
      res->mismatches == 0 && res->calls[VEC_OP_STEP] + res->calls[VEC_OP_TICK] > 0;
  fmt_t f;
  fmt_reset(&f);
  /* The paper table's line keeps the form docs/firmware.md quotes. */
  fmt_str(&f, "replay");
  if (strcmp(table->name, "paper") != 0) {
    fmt_str(&f, " ");
    fmt_str(&f, table->name);
  }
  fmt_str(&f, ": ");
  fmt_int(&f, res->scenarios);
  fmt_str(&f, " scenarios, ");
  for (unsigned k = 0; k < sizeof summary_ops / sizeof summary_ops[0]; k++) {
    if (res->calls[summary_ops[k].op] > 0) {
      fmt_int(&f, res->calls[summary_ops[k].op]);
      fmt_str(&f, summary_ops[k].plural);
    }
  }
  fmt_int(&f, res->mismatches);
  fmt_str(&f, pass ? " mismatches: PASS" : " mismatches: FAIL");
  plat->write(f.buf);
  return pass ? 0 : 1;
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
