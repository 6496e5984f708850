/*
 * ARM semihosting, the runner's only output: `bkpt 0xab` with the operation
 * in r0 and its argument in r1, served by QEMU with
 * -semihosting-config enable=on,target=native.
 */
#ifndef NANONAV_SEMIHOST_H
#define NANONAV_SEMIHOST_H

#include <stdint.h>

#define SH_SYS_WRITE0 0x04u
#define SH_SYS_EXIT 0x18u
/* SYS_EXIT reasons: QEMU exits 0 for ApplicationExit, 1 for any other. */
#define SH_ADP_STOPPED_APPLICATION_EXIT 0x20026u
#define SH_ADP_STOPPED_RUNTIME_ERROR 0x20023u

static inline uint32_t sh_call(uint32_t op, const void *arg) {
  register uint32_t r0 __asm__("r0") = op;
  register const void *r1 __asm__("r1") = arg;
  __asm__ volatile("bkpt 0xab" : "+r"(r0) : "r"(r1) : "memory");
  return r0;
}

/* A NUL-terminated string to the host's stdout. */
static inline void sh_write0(const char *s) { (void)sh_call(SH_SYS_WRITE0, s); }

/* Ends the emulation: status 0 when ok, else 1. */
__attribute__((noreturn)) static inline void sh_exit(int ok) {
  /* On AArch32 the reason itself goes in r1, not a parameter block. */
  (void)sh_call(SH_SYS_EXIT, (const void *)(uintptr_t)(
      ok ? SH_ADP_STOPPED_APPLICATION_EXIT : SH_ADP_STOPPED_RUNTIME_ERROR));
  for (;;) {
  }
}

#endif /* NANONAV_SEMIHOST_H */
