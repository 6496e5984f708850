# nanonav onboard app: the Crazyflie out-of-tree (OOT) build, plus checks of
# the portable C core that need no firmware checkout.
#
#   make                    build the app into the firmware: build/cf2.bin
#                           (needs CRAZYFLIE_BASE, a recursive firmware clone)
#   make cload              flash build/cf2.bin (CLOAD_CMDS="-w radio://0/80/2M/E7E7E7E7E7")
#   make arm                compile the core with the firmware's flags, print sizes
#   make target-test        replay the planner vectors (both modes) on an emulated
#                           STM32F405 (QEMU), instructions per call
#   make sanitize           replay + fuzz the core on the host under ASan/UBSan
#   make clean              remove build/ (needs no firmware checkout)
#
# docs/firmware.md has the whole recipe.

# Where the firmware lives; a clone beside this repository by default.
CRAZYFLIE_BASE ?= ../../crazyflie-firmware

# The firmware's examples write $(PWD); CURDIR is the same thing when make runs
# in this folder and stays right under `make -C firmware_app`, where PWD is the
# caller's directory.
OOT := $(CURDIR)
OOT_CONFIG := $(CURDIR)/app-config

# Goals served here without the firmware. Any other goal (none = the default,
# cload, menuconfig, ...) is the firmware's OOT build.
LOCAL_GOALS := arm target-test target-build sanitize sanitize-build clean help

ifeq ($(filter-out $(LOCAL_GOALS),$(MAKECMDGOALS))$(if $(MAKECMDGOALS),,default),)
OOT_BUILD :=
else
OOT_BUILD := 1
endif

ifdef OOT_BUILD
ifeq ($(wildcard $(CRAZYFLIE_BASE)/tools/make/oot.mk),)
$(error CRAZYFLIE_BASE=$(CRAZYFLIE_BASE) is not a crazyflie-firmware checkout \
(no tools/make/oot.mk). Clone it with `git clone --recursive \
https://github.com/bitcraze/crazyflie-firmware` and pass CRAZYFLIE_BASE=path/to/crazyflie-firmware; \
`make arm`, `make target-test` and `make sanitize` need no firmware)
endif
# oot.mk runs `make -C $(CRAZYFLIE_BASE)`, so the path must be absolute.
override CRAZYFLIE_BASE := $(abspath $(CRAZYFLIE_BASE))
# `make cload` (from oot.mk) calls the firmware's cload, which runs
# `python3 -m cfloader flash build/cf2.bin stm32-fw` with $(CLOAD_CMDS).
export CLOAD_CMDS
include $(CRAZYFLIE_BASE)/tools/make/oot.mk
else

# ---------------------------------------------------------------------------
# Checks of the portable core (planner, state machine, protocol).

# Overridable so that concurrent runs (tests) can build apart.
BUILD ?= build
CORE := planner sm nav_protocol
CORE_SRC := $(addsuffix .c,$(CORE))
CORE_HDR := planner.h sm.h nav_protocol.h

# The planner contract's worked vectors (the tests' copy of the spec's file),
# and the guard mode's (written by tests/gen_guard_vectors.py).
VECTORS ?= ../tests/vectors/planner_vectors.json
GUARD_VECTORS ?= ../tests/vectors/guard_vectors.json
PYTHON ?= python3
GEN := $(BUILD)/gen/planner_vectors.c $(BUILD)/gen/guard_vectors.c

# The firmware's own flags (tools/make/targets and the Kbuild files), as a
# release build: single-precision FPU, -Os, warnings are errors.
ARM_PREFIX ?= arm-none-eabi-
ARM_CC := $(ARM_PREFIX)gcc
ARM_SIZE := $(ARM_PREFIX)size
ARM_NM := $(ARM_PREFIX)nm
ARM_CPU := -mcpu=cortex-m4 -mthumb -mfloat-abi=hard -mfpu=fpv4-sp-d16
ARM_CFLAGS := $(ARM_CPU) -fno-math-errno -ffunction-sections -fdata-sections \
  -Os -std=gnu11 -Wall -Wextra -Wdouble-promotion -Werror
# The bare-metal runner for QEMU's netduinoplus2 (an STM32F405, the
# Crazyflie's MCU): own vector table and start-up, newlib-nano for libm only.
TARGET_LDFLAGS := $(ARM_CPU) -nostartfiles --specs=nano.specs --specs=nosys.specs \
  -T target/netduinoplus2.ld -Wl,--gc-sections -Wl,-Map=$(BUILD)/target/runner.map
QEMU ?= qemu-system-arm
QEMU_TIMEOUT ?= 120
QEMU_FLAGS := -M netduinoplus2 -nographic -semihosting-config enable=on,target=native \
  -icount shift=0

# Host build under the sanitizers. float-cast-overflow is not part of
# -fsanitize=undefined in GCC; it is added because a NaN or huge float cast to
# an integer saturates on the Cortex-M4 but is undefined (and differs) on the
# host, exactly the kind of divergence between simulator and drone to catch.
HOST_CC ?= gcc
SANITIZE_EXTRA ?= ,float-cast-overflow
HOST_CFLAGS := -std=gnu11 -g -O1 -fno-math-errno \
  -fsanitize=address,undefined$(SANITIZE_EXTRA) -fno-sanitize-recover=all \
  -fno-omit-frame-pointer -Wall -Wextra -Wdouble-promotion -Werror
SAN_ENV := ASAN_OPTIONS=detect_leaks=1:abort_on_error=0:halt_on_error=1 \
  UBSAN_OPTIONS=print_stacktrace=1:halt_on_error=1
FUZZ_ITERATIONS ?= 200000
# A hang (a loop that never ends on a hostile input) fails the run instead of
# stalling it; the run takes a few seconds.
SANITIZE_TIMEOUT ?= 300

.PHONY: arm target-test target-build sanitize sanitize-build clean help

help:
	@sed -n '3,12p' Makefile

# --- make arm: the core alone, with the firmware's flags --------------------
ARM_OBJ := $(addprefix $(BUILD)/arm/,$(CORE:=.o))

$(BUILD)/arm/%.o: %.c $(CORE_HDR) | $(BUILD)/arm
	$(ARM_CC) $(ARM_CFLAGS) -I. -c $< -o $@

# sizeof the state, read back as the size of an array symbol.
$(BUILD)/arm/sizes.o: target/sizes.c $(CORE_HDR) | $(BUILD)/arm
	$(ARM_CC) $(ARM_CFLAGS) -I. -c $< -o $@

# What the drone links of the core: the objects with --gc-sections from the
# functions app_main.c calls (read from its source), so that the encoders and
# decoders only the OCU and the simulator use are not counted.
ARM_LD := $(ARM_PREFIX)ld
LPAREN := (
DRONE_ROOTS = $(sort $(shell grep -oE '\b(sm|planner|nav)_[a-z_]+[$(LPAREN)]' app_main.c | tr -d '$(LPAREN)'))

$(BUILD)/arm/drone_core.o: $(ARM_OBJ) app_main.c
	$(ARM_LD) -r --gc-sections $(addprefix -u ,$(DRONE_ROOTS)) -o $@ $(ARM_OBJ)

arm: $(ARM_OBJ) $(BUILD)/arm/sizes.o $(BUILD)/arm/drone_core.o
	@echo "== nanonav core, $(ARM_CC) $(ARM_CFLAGS)"
	@$(ARM_SIZE) -t $(ARM_OBJ)
	@$(ARM_SIZE) -t $(ARM_OBJ) | awk 'END { \
	  printf "nanonav core objects (text+data): %d bytes\n", $$1 + $$2; \
	  printf "nanonav core static RAM (data+bss): %d bytes\n", $$2 + $$3 }'
	@$(ARM_SIZE) $(BUILD)/arm/drone_core.o | awk 'NR == 2 { \
	  printf "nanonav core flash (text+data): %d bytes as the drone links it (budget 12288)\n", \
	  $$1 + $$2 }'
	@$(ARM_NM) -S -t d $(BUILD)/arm/sizes.o | awk '$$4 ~ /^nanonav_sizeof_/ { \
	  sub(/^nanonav_sizeof_/, "", $$4); \
	  printf "sizeof(%s) = %d bytes%s\n", $$4, $$2, ($$4 == "sm_t") ? " (budget 1152)" : "" }'

# --- the vectors as C tables -------------------------------------------------
$(BUILD)/gen/planner_vectors.c: $(VECTORS) target/gen_vectors.py | $(BUILD)/gen
	$(PYTHON) target/gen_vectors.py $(VECTORS) $@ paper

$(BUILD)/gen/guard_vectors.c: $(GUARD_VECTORS) target/gen_vectors.py | $(BUILD)/gen
	$(PYTHON) target/gen_vectors.py $(GUARD_VECTORS) $@ guard

# --- make target-test: replay on the emulated STM32F405 ----------------------
TARGET_SRC := $(CORE_SRC) target/replay.c target/workload.c target/fmt.c \
  target/target_main.c target/startup.c $(GEN)
TARGET_OBJ := $(addprefix $(BUILD)/target/,$(notdir $(TARGET_SRC:.c=.o)))
TARGET_HDR := $(CORE_HDR) target/replay.h target/workload.h target/fmt.h target/vectors.h \
  target/semihost.h

vpath %.c . target $(BUILD)/gen

$(BUILD)/target/%.o: %.c $(TARGET_HDR) | $(BUILD)/target
	$(ARM_CC) $(ARM_CFLAGS) -I. -Itarget -c $< -o $@

$(BUILD)/target/runner.elf: $(TARGET_OBJ) target/netduinoplus2.ld
	$(ARM_CC) $(TARGET_LDFLAGS) $(TARGET_OBJ) -lm -o $@

target-build: $(BUILD)/target/runner.elf

target-test: $(BUILD)/target/runner.elf
	timeout $(QEMU_TIMEOUT) $(QEMU) $(QEMU_FLAGS) -kernel $<

# --- make sanitize: the same replay plus a fuzz run on the host -------------
HOST_SRC := $(CORE_SRC) target/replay.c target/workload.c target/fmt.c target/fuzz.c \
  target/host_main.c $(GEN)
HOST_HDR := $(CORE_HDR) target/replay.h target/workload.h target/fmt.h target/vectors.h \
  target/fuzz.h

$(BUILD)/host/nanonav_check: $(HOST_SRC) $(HOST_HDR) | $(BUILD)/host
	$(HOST_CC) $(HOST_CFLAGS) -I. -Itarget $(HOST_SRC) -lm -o $@

sanitize-build: $(BUILD)/host/nanonav_check

sanitize: $(BUILD)/host/nanonav_check
	$(SAN_ENV) timeout $(SANITIZE_TIMEOUT) $(abspath $<) $(FUZZ_ITERATIONS)

$(BUILD)/arm $(BUILD)/gen $(BUILD)/target $(BUILD)/host:
	mkdir -p $@

# Everything under build/, the firmware's OOT output included, and what the
# firmware's kbuild leaves beside the sources (as in its own examples).
KBUILD_LEFTOVERS := $(addsuffix .o,app_main $(CORE)) built-in.o $(wildcard .*.o.cmd *.su)

clean:
	rm -rf $(sort $(BUILD) build)
	rm -f $(KBUILD_LEFTOVERS)

endif
