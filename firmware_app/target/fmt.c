#include "fmt.h"

#include <math.h>

void fmt_reset(fmt_t *f) {
  f->len = 0;
  f->buf[0] = '\0';
}

static void put(fmt_t *f, char c) {
  if (f->len + 1 < sizeof f->buf) {
    f->buf[f->len++] = c;
    f->buf[f->len] = '\0';
  }
}

void fmt_str(fmt_t *f, const char *s) {
  while (*s != '\0') {
    put(f, *s++);
  }
}

void fmt_uint(fmt_t *f, uint64_t v) {
  char digits[20]; /* 2^64 - 1 has 20 */
  int n = 0;
  do {
    digits[n++] = (char)('0' + (int)(v % 10u));
    v /= 10u;
  } while (v != 0u);
  while (n > 0) {
    put(f, digits[--n]);
  }
}

void fmt_int(fmt_t *f, int64_t v) {
  if (v < 0) {
    put(f, '-');
    /* -(v + 1) + 1 avoids overflowing on INT64_MIN. */
    fmt_uint(f, (uint64_t)(-(v + 1)) + 1u);
  } else {
    fmt_uint(f, (uint64_t)v);
  }
}

void fmt_float(fmt_t *f, float v, int decimals) {
  if (isnan(v)) {
    fmt_str(f, "nan");
    return;
  }
  if (v < 0.0f) {
    put(f, '-');
    v = -v;
  }
  if (isinf(v)) {
    fmt_str(f, "inf");
    return;
  }
  if (v >= 1e9f) {
    fmt_str(f, ">=1e9");
    return;
  }
  if (decimals < 0) {
    decimals = 0;
  } else if (decimals > 9) {
    decimals = 9;
  }
  uint32_t scale = 1u;
  for (int i = 0; i < decimals; i++) {
    scale *= 10u;
  }
  uint32_t ip = (uint32_t)v;
  uint32_t frac = (uint32_t)((v - (float)ip) * (float)scale + 0.5f);
  if (frac >= scale) { /* rounding carried into the integer part */
    ip += 1u;
    frac -= scale;
  }
  fmt_uint(f, ip);
  if (decimals > 0) {
    put(f, '.');
    for (uint32_t d = scale / 10u; d > 0u; d /= 10u) {
      put(f, (char)('0' + (int)((frac / d) % 10u)));
    }
  }
}
