/*
 * Start-up of the bare-metal runner: vector table, reset handler (FPU on,
 * .data copied, .bss zeroed) and fault handlers that report through
 * semihosting, so a crash ends the emulation with a failure instead of a hang.
 */
#include <stdint.h>

#include "semihost.h"

extern uint32_t _estack, _sidata, _sdata, _edata, _sbss, _ebss;
void target_main(void) __attribute__((noreturn));

#define SCB_CPACR (*(volatile uint32_t *)0xE000ED88u)

void Reset_Handler(void) __attribute__((noreturn));
void Reset_Handler(void) {
  /* CP10 and CP11 full access: the code is built for the hard-float ABI. */
  SCB_CPACR |= 0xFu << 20;
  __asm__ volatile("dsb\n\tisb" ::: "memory");
  uint32_t *src = &_sidata;
  for (uint32_t *dst = &_sdata; dst < &_edata;) {
    *dst++ = *src++;
  }
  for (uint32_t *dst = &_sbss; dst < &_ebss;) {
    *dst++ = 0u;
  }
  target_main();
}

static void fault(const char *what) {
  sh_write0(what);
  sh_exit(0);
}

static void NMI_Handler(void) { fault("FAULT: NMI\n"); }
static void HardFault_Handler(void) { fault("FAULT: HardFault\n"); }
static void MemManage_Handler(void) { fault("FAULT: MemManage\n"); }
static void BusFault_Handler(void) { fault("FAULT: BusFault\n"); }
static void UsageFault_Handler(void) { fault("FAULT: UsageFault\n"); }
static void Default_Handler(void) { fault("FAULT: unexpected interrupt\n"); }

typedef void (*vector_t)(void);

/* The core entries; no peripheral interrupt is enabled. SysTick runs
 * without its interrupt (TICKINT = 0), so its slot is the default too. */
__attribute__((section(".isr_vector"), used)) static const vector_t vectors[16] = {
    (vector_t)(uintptr_t)&_estack,
    Reset_Handler,
    NMI_Handler,
    HardFault_Handler,
    MemManage_Handler,
    BusFault_Handler,
    UsageFault_Handler,
    0,
    0,
    0,
    0,
    Default_Handler, /* SVCall */
    Default_Handler, /* DebugMonitor */
    0,
    Default_Handler, /* PendSV */
    Default_Handler, /* SysTick */
};
