/* A reader for INTERACTION-style track CSV files (the demo's weights/demo-tracks.csv), shared by the C and C++
 * examples. Columns: track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy[,psi_rad,length,width]; pedestrian
 * files have the first eight only (yaw and size are then NaN: unknown). Rows are sorted by time on load. */
#ifndef TRAJGRAPH_DEMO_TRACKS_H
#define TRAJGRAPH_DEMO_TRACKS_H

#include <stddef.h>
#include <stdint.h>

#include "trajgraph.h"

#ifdef __cplusplus
extern "C" {
#endif

typedef struct DemoRow {
  int64_t timestamp_ms;
  TgAgentState state; /* class_name points into DemoTracks.classes */
} DemoRow;

typedef struct DemoTracks {
  DemoRow *rows;
  size_t len;
  /* Distinct class names, NUL-terminated, owned here. */
  char classes[16][32];
  size_t num_classes;
} DemoTracks;

/* Reads `path`; returns 0 on success, else -1 with a message on stderr. Free with demo_tracks_free. */
int demo_tracks_read(const char *path, DemoTracks *out);
void demo_tracks_free(DemoTracks *t);

#ifdef __cplusplus
}
#endif

#endif
