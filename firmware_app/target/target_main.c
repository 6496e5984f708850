/*
 * The bare-metal runner on QEMU's netduinoplus2: replays the planner vectors
 * of both modes (replay.c), runs the guard mode's workload with four
 * remembered discs (workload.c), and measures instructions per call with
 * SysTick.
 *
 * Under `-icount shift=0` each instruction advances QEMU's virtual clock by
 * 1 ns, and SysTick on the processor clock counts at 168 MHz, so one tick is
 * nominally 1e9 / 168e6 = 5.95 instructions. The runner measures the ratio
 * with a loop of known length instead of trusting it, and subtracts the cost
 * of reading the timer.
 */
#include <stdint.h>

#include "fmt.h"
#include "planner.h"
#include "replay.h"
#include "semihost.h"
#include "sm.h"
#include "workload.h"

#define SYST_CSR (*(volatile uint32_t *)0xE000E010u)
#define SYST_RVR (*(volatile uint32_t *)0xE000E014u)
#define SYST_CVR (*(volatile uint32_t *)0xE000E018u)
#define SYST_CSR_ENABLE 1u
#define SYST_CSR_CLKSOURCE_CPU 4u
#define SYST_MAX 0x00FFFFFFu /* a 24-bit down-counter */

/* Calibration loop lengths (2 instructions per iteration); the difference of
 * the two runs cancels the timer's and the call's own cost. */
#define CAL_SHORT 50000u
#define CAL_LONG 150000u

/* The planner's budget, median instructions per planner_step, and in guard
 * mode per planner_tick and per planner_observe. */
#define STEP_BUDGET 3000u

static uint32_t clock_last;
static uint32_t clock_acc;

/* SysTick extended to 32 bits; needs a call at least every 2^24 ticks
 * (0.1 s of virtual time), which the replay does many times over. */
static uint32_t systick_clock(void) {
  uint32_t v = SYST_CVR;
  clock_acc += (clock_last - v) & SYST_MAX;
  clock_last = v;
  return clock_acc;
}

static void systick_start(void) {
  SYST_RVR = SYST_MAX;
  SYST_CVR = 0u; /* any write clears it; it reloads on the next tick */
  SYST_CSR = SYST_CSR_CLKSOURCE_CPU | SYST_CSR_ENABLE;
  clock_last = SYST_CVR;
  clock_acc = 0u;
}

static void write_line(const char *line) {
  sh_write0(line);
  sh_write0("\n");
}

/* Exactly 2 * n instructions (subs, bne per iteration), n > 0. */
__attribute__((noinline)) static void spin(uint32_t n) {
  __asm__ volatile("1: subs %0, %0, #1\n\tbne 1b" : "+r"(n) : : "cc");
}

static uint32_t time_spin(uint32_t n) {
  uint32_t t0 = systick_clock();
  spin(n);
  return systick_clock() - t0;
}

typedef struct {
  uint32_t instr; /* instructions of the calibration difference */
  uint32_t ticks; /* ticks they took */
  uint32_t overhead; /* ticks of an empty measurement */
} calibration_t;

static uint32_t to_instructions(const calibration_t *cal, uint32_t ticks) {
  uint32_t t = ticks > cal->overhead ? ticks - cal->overhead : 0u;
  return (uint32_t)(((uint64_t)t * cal->instr + cal->ticks / 2u) / cal->ticks);
}

static calibration_t calibrate(void) {
  calibration_t cal;
  uint32_t short_ticks = time_spin(CAL_SHORT);
  uint32_t long_ticks = time_spin(CAL_LONG);
  cal.instr = 2u * (CAL_LONG - CAL_SHORT);
  cal.ticks = long_ticks - short_ticks;
  if (cal.ticks == 0u) {
    cal.ticks = 1u; /* not counting: reported below, avoids a division by 0 */
  }
  cal.overhead = UINT32_MAX;
  for (int i = 0; i < 8; i++) {
    uint32_t t0 = systick_clock();
    uint32_t d = systick_clock() - t0;
    if (d < cal.overhead) {
      cal.overhead = d;
    }
  }
  fmt_t f;
  fmt_reset(&f);
  fmt_str(&f, "calibration: ");
  fmt_uint(&f, cal.instr);
  fmt_str(&f, " loop instructions = ");
  fmt_uint(&f, cal.ticks);
  fmt_str(&f, " SysTick ticks -> ");
  fmt_float(&f, (float)cal.instr / (float)cal.ticks, 3);
  fmt_str(&f, " instructions/tick (nominal 1e9/168e6 = 5.952); timer overhead ");
  fmt_uint(&f, cal.overhead);
  fmt_str(&f, " ticks, subtracted");
  write_line(f.buf);
  return cal;
}

static void print_stats(const calibration_t *cal, const char *what, uint32_t *ticks, int n) {
  fmt_t f;
  fmt_reset(&f);
  fmt_str(&f, "instructions per ");
  fmt_str(&f, what);
  if (n <= 0) {
    fmt_str(&f, ": no samples");
  } else {
    replay_stats_t st = replay_stats(ticks, n);
    fmt_str(&f, ": min ");
    fmt_uint(&f, to_instructions(cal, st.min));
    fmt_str(&f, " median ");
    fmt_uint(&f, to_instructions(cal, st.median));
    fmt_str(&f, " max ");
    fmt_uint(&f, to_instructions(cal, st.max));
    fmt_str(&f, " (n=");
    fmt_int(&f, n);
    fmt_str(&f, ")");
  }
  write_line(f.buf);
}

/* 24 KB of samples each: static, not on the stack. */
static replay_result_t result;
static workload_result_t workload;

void target_main(void) {
  systick_start();
  write_line("nanonav target runner: STM32F405 (QEMU netduinoplus2)");
  calibration_t cal = calibrate();

  const replay_platform_t plat = {.write = write_line, .clock = systick_clock};
  int rc = replay_run(&plat, &vec_table_paper, &result);
  print_stats(&cal, "planner_step", result.ticks[VEC_OP_STEP], result.samples[VEC_OP_STEP]);
  print_stats(&cal, "planner_observe_box", result.ticks[VEC_OP_BOX],
              result.samples[VEC_OP_BOX]);

  rc |= replay_run(&plat, &vec_table_guard, &result);
  print_stats(&cal, "planner_tick (guard vectors)", result.ticks[VEC_OP_TICK],
              result.samples[VEC_OP_TICK]);
  print_stats(&cal, "planner_observe (guard vectors)", result.ticks[VEC_OP_OBSERVE],
              result.samples[VEC_OP_OBSERVE]);
  print_stats(&cal, "planner_record_pose (guard vectors)", result.ticks[VEC_OP_POSE],
              result.samples[VEC_OP_POSE]);

  rc |= workload_run(&plat, &workload);
  print_stats(&cal, "planner_tick (guard, 4 discs, 2 walls, 8 keep-outs)",
              workload.tick_ticks, workload.ticks);
  print_stats(&cal, "planner_observe (guard, 4 discs, 2 walls, 8 keep-outs)",
              workload.observe_ticks, workload.observations);
  print_stats(&cal, "planner_record_pose (guard, 4 discs, 2 walls, 8 keep-outs)",
              workload.pose_ticks, workload.ticks);

  fmt_t f;
  fmt_reset(&f);
  fmt_str(&f, "sizeof(planner_t) = ");
  fmt_uint(&f, sizeof(planner_t));
  fmt_str(&f, " bytes, sizeof(sm_t) = ");
  fmt_uint(&f, sizeof(sm_t));
  fmt_str(&f, " bytes");
  write_line(f.buf);
  fmt_reset(&f);
  fmt_str(&f, "budget: median instructions per planner_step, planner_tick and planner_observe <= ");
  fmt_uint(&f, STEP_BUDGET);
  write_line(f.buf);

  write_line(rc == 0 ? "target-test: PASS" : "target-test: FAIL");
  sh_exit(rc == 0);
}
