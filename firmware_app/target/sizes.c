/*
 * sizeof the state structs as seen by the ARM compiler, read back by
 * `make arm` from the symbol sizes (arm-none-eabi-nm -S). Never linked.
 */
#include "planner.h"
#include "sm.h"

const char nanonav_sizeof_planner_t[sizeof(planner_t)] = {0};
const char nanonav_sizeof_sm_t[sizeof(sm_t)] = {0};
const char nanonav_sizeof_sm_output_t[sizeof(sm_output_t)] = {0};
