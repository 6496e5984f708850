/*
 * Text formatting without printf: integers and fixed-point floats into a
 * caller-owned line buffer. printf would pull newlib's stdio (and doubles,
 * under -Wdouble-promotion) into the bare-metal runner; this is all it needs.
 */
#ifndef NANONAV_FMT_H
#define NANONAV_FMT_H

#include <stddef.h>
#include <stdint.h>

/* One output line; longer text is cut, never overflows. */
#define FMT_LINE_MAX 160

typedef struct {
  char buf[FMT_LINE_MAX];
  size_t len; /* buf[len] is always '\0' */
} fmt_t;

void fmt_reset(fmt_t *f);
void fmt_str(fmt_t *f, const char *s);
void fmt_uint(fmt_t *f, uint64_t v);
void fmt_int(fmt_t *f, int64_t v);
/* v with `decimals` digits after the point (0 .. 9); "nan", "inf", "-inf";
 * magnitudes from 1e9 on print as ">=1e9" (the replay never needs them). */
void fmt_float(fmt_t *f, float v, int decimals);

#endif /* NANONAV_FMT_H */
