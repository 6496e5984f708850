/* placeholder, being written */
#include "nav_protocol.h"
int nav_peek_type(const uint8_t *buf, size_t len) { (void)buf; (void)len; return NAV_ERR_LENGTH; }
#define STUB(name, T) \
  int nav_encode_##name(const T *m, uint8_t *b, size_t c) { (void)m; (void)b; (void)c; return NAV_ERR_LENGTH; } \
  int nav_decode_##name(const uint8_t *b, size_t l, T *m) { (void)m; (void)b; (void)l; return NAV_ERR_LENGTH; }
STUB(command, nav_command_t)
STUB(detection, nav_detection_t)
STUB(waypoints, nav_waypoints_t)
STUB(state, nav_state_t)
STUB(pose, nav_pose_t)
STUB(plan, nav_plan_t)
