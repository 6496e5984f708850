/*
 * Host check of the core, built by `make sanitize` under ASan and UBSan:
 * the planner vectors of both modes and the guard workload (the same
 * replay.c and workload.c as the target runner), then the fuzz run.
 * Usage: nanonav_check [fuzz_iterations]
 */
#include <stdio.h>
#include <stdlib.h>

#include "fuzz.h"
#include "replay.h"
#include "workload.h"

static void write_line(const char *line) {
  fputs(line, stdout);
  fputc('\n', stdout);
  fflush(stdout);
}

static replay_result_t result;
static workload_result_t workload;

int main(int argc, char **argv) {
  unsigned long long iterations = 200000ull;
  if (argc > 1) {
    char *end = NULL;
    iterations = strtoull(argv[1], &end, 10);
    if (end == argv[1] || *end != '\0') {
      fprintf(stderr, "usage: %s [fuzz_iterations]\n", argv[0]);
      return 2;
    }
  }
  const replay_platform_t plat = {.write = write_line, .clock = NULL};
  int replay_rc = replay_run(&plat, &vec_table_paper, &result);
  replay_rc |= replay_run(&plat, &vec_table_guard, &result);
  replay_rc |= workload_run(&plat, &workload);
  int violations = fuzz_run(iterations, write_line);
  int ok = replay_rc == 0 && violations == 0;
  write_line(ok ? "sanitize: PASS" : "sanitize: FAIL");
  return ok ? 0 : 1;
}
