#include "demo_tracks.h"

#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

static const char *intern(DemoTracks *t, const char *name) {
  for (size_t i = 0; i < t->num_classes; i++) {
    if (strcmp(t->classes[i], name) == 0) return t->classes[i];
  }
  if (t->num_classes == sizeof t->classes / sizeof t->classes[0] || strlen(name) >= sizeof t->classes[0]) {
    return NULL;
  }
  strcpy(t->classes[t->num_classes], name);
  return t->classes[t->num_classes++];
}

static int by_time(const void *a, const void *b) {
  const DemoRow *x = (const DemoRow *)a, *y = (const DemoRow *)b;
  if (x->timestamp_ms != y->timestamp_ms) return x->timestamp_ms < y->timestamp_ms ? -1 : 1;
  return x->state.track_id < y->state.track_id ? -1 : x->state.track_id > y->state.track_id;
}

int demo_tracks_read(const char *path, DemoTracks *out) {
  memset(out, 0, sizeof *out);
  FILE *f = fopen(path, "r");
  if (!f) {
    fprintf(stderr, "%s: cannot open\n", path);
    return -1;
  }
  char line[512];
  size_t cap = 0, lineno = 0;
  int status = 0;
  while (fgets(line, sizeof line, f)) {
    lineno++;
    if (lineno == 1 || line[0] == '\n') continue; /* header */
    char *fields[11] = {0};
    size_t n = 0;
    for (char *p = strtok(line, ",\r\n"); p && n < 11; p = strtok(NULL, ",\r\n")) fields[n++] = p;
    if (n != 8 && n != 11) {
      fprintf(stderr, "%s:%zu: %zu columns, expected 8 or 11\n", path, lineno, n);
      status = -1;
      break;
    }
    if (out->len == cap) {
      cap = cap ? 2 * cap : 1024;
      DemoRow *grown = (DemoRow *)realloc(out->rows, cap * sizeof *grown);
      if (!grown) {
        status = -1;
        break;
      }
      out->rows = grown;
    }
    DemoRow *r = &out->rows[out->len];
    /* Pedestrian ids are "P<n>": they become -n, as the library's own reader does. */
    r->state.track_id = fields[0][0] == 'P' ? -strtoll(fields[0] + 1, NULL, 10) : strtoll(fields[0], NULL, 10);
    r->timestamp_ms = strtoll(fields[2], NULL, 10);
    r->state.class_name = intern(out, fields[3]);
    if (!r->state.class_name) {
      fprintf(stderr, "%s:%zu: too many classes or a class name too long\n", path, lineno);
      status = -1;
      break;
    }
    r->state.x = strtod(fields[4], NULL);
    r->state.y = strtod(fields[5], NULL);
    r->state.vx = strtod(fields[6], NULL);
    r->state.vy = strtod(fields[7], NULL);
    r->state.yaw = n == 11 ? strtod(fields[8], NULL) : NAN;
    r->state.length = n == 11 ? strtod(fields[9], NULL) : NAN;
    r->state.width = n == 11 ? strtod(fields[10], NULL) : NAN;
    out->len++;
  }
  fclose(f);
  if (status != 0) {
    demo_tracks_free(out);
    return status;
  }
  qsort(out->rows, out->len, sizeof *out->rows, by_time);
  return 0;
}

void demo_tracks_free(DemoTracks *t) {
  free(t->rows);
  t->rows = NULL;
  t->len = 0;
}
