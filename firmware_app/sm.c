/* placeholder, being written */
#include "sm.h"
void sm_config_default(sm_config_t *cfg) { (void)cfg; }
int sm_config_check(const sm_config_t *cfg) { (void)cfg; return -1; }
void sm_init(sm_t *sm, const sm_config_t *cfg, const planner_config_t *pcfg) { (void)sm; (void)cfg; (void)pcfg; }
int sm_handle_packet(sm_t *sm, uint32_t now_ms, const uint8_t *buf, size_t len) { (void)sm; (void)now_ms; (void)buf; (void)len; return -1; }
void sm_step(sm_t *sm, uint32_t now_ms, const sm_pose_t *pose, sm_output_t *out) { (void)sm; (void)now_ms; (void)pose; (void)out; }
void sm_state_message(const sm_t *sm, uint32_t now_ms, nav_state_t *msg) { (void)sm; (void)now_ms; (void)msg; }
void sm_plan_message(const sm_t *sm, uint32_t now_ms, const sm_output_t *out, nav_plan_t *msg) { (void)sm; (void)now_ms; (void)out; (void)msg; }
