/* Streams the shipped demo scene through the trajgraph C ABI and prints forecasts.
 *
 *   make -C examples/c run          (builds the library first: see the Makefile)
 *
 * Arguments (all optional): MAP WEIGHTS TRACKS PRINT_AT_MS MAX_FRAMES THREADS; the defaults are the repository's
 * weights/ files, 12000 ms, every frame and 2 threads (this example calls tg_predictor_set_threads(p, THREADS); a
 * predictor runs on the calling thread alone until that call).
 * The demo map is an OSM file (compiled in memory at start-up; a car would load a pack made by
 * `trajgraph map compile`), projected with the origin 49, 8.4. */
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "demo_tracks.h"
#include "trajgraph.h"

static double now_ms(void) {
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return ts.tv_sec * 1e3 + ts.tv_nsec / 1e6;
}

static int cmp_double(const void *a, const void *b) {
  double x = *(const double *)a, y = *(const double *)b;
  return (x > y) - (x < y);
}

static int check(TgStatus s, const char *what) {
  if (s != TG_STATUS_OK) fprintf(stderr, "%s: status %d: %s\n", what, (int)s, tg_last_error());
  return s == TG_STATUS_OK;
}

/* Prints every agent's most probable mode (and the runner-up's probability). */
static int print_forecasts(const TgPredictor *p, const TgFrameInfo *fi) {
  printf("forecasts at %lld ms: %u agents (%u dropped over capacity)\n", (long long)(fi->timestamp_us / 1000),
         fi->num_agents, fi->dropped);
  TgPose path[64];
  int64_t lanelets[64];
  for (uint32_t i = 0; i < fi->num_agents; i++) {
    TgAgentForecast a;
    TgMode best, second;
    if (!check(tg_forecast_agent(p, i, &a), "tg_forecast_agent")) return 0;
    if (!check(tg_forecast_mode(p, i, 0, &best, path, 64, lanelets, 64), "tg_forecast_mode")) return 0;
    if (!check(tg_forecast_mode(p, i, 1, &second, NULL, 0, NULL, 0), "tg_forecast_mode")) return 0;
    const TgPose *end = &path[best.steps - 1];
    printf("  track %4lld %-10s at (%7.2f, %7.2f): p %.2f (next %.2f) -> (%7.2f, %7.2f) after %.1f s", (long long)a.track_id,
           a.class_name, a.now.x, a.now.y, best.probability, second.probability, end->x, end->y,
           best.steps * a.step_s);
    if (best.num_anchor_lanelets > 0) {
      printf(", anchor lanelets");
      for (uint32_t k = 0; k < best.num_anchor_lanelets && k < 4; k++) printf(" %lld", (long long)lanelets[k]);
      if (best.num_anchor_lanelets > 4) printf(" ...");
    }
    printf("\n");
  }
  return 1;
}

int main(int argc, char **argv) {
  const char *map = argc > 1 ? argv[1] : "../../weights/demo-map.osm";
  const char *weights = argc > 2 ? argv[2] : "../../weights/demo.tgw";
  const char *tracks_path = argc > 3 ? argv[3] : "../../weights/demo-tracks.csv";
  long long print_at_ms = argc > 4 ? atoll(argv[4]) : 12000;
  size_t max_frames = argc > 5 ? (size_t)atoll(argv[5]) : (size_t)-1;
  uint32_t threads = argc > 6 ? (uint32_t)atoi(argv[6]) : 2;

  if (tg_abi_version() != TG_ABI_VERSION) {
    fprintf(stderr, "header ABI %d, library ABI %u\n", TG_ABI_VERSION, tg_abi_version());
    return 1;
  }
  DemoTracks tracks;
  if (demo_tracks_read(tracks_path, &tracks) != 0) return 1;

  TgOptions opts;
  tg_options_default(&opts);
  opts.has_origin = 1;
  opts.origin_lat = 49.0;
  opts.origin_lon = 8.4;
  TgPredictor *p = NULL;
  double t0 = now_ms();
  if (!check(tg_predictor_open(map, weights, &opts, &p), "tg_predictor_open")) return 1;
  /* A helper thread for half of each frame's large products and map patches (same forecasts, bit for bit). */
  if (!check(tg_predictor_set_threads(p, threads), "tg_predictor_set_threads")) return 1;
  double setup_ms = now_ms() - t0;
  TgInfo info;
  if (!check(tg_predictor_info(p, &info), "tg_predictor_info")) return 1;
  printf("trajgraph %s (C ABI %u): %u modes x %u steps of %.1f s, capacity %u + %u agents, %.1f MB, %u thread(s), "
         "set-up %.0f ms\n",
         tg_version(), tg_abi_version(), info.num_modes, info.steps, info.step_s, info.max_rb_agents,
         info.max_nrb_agents, info.memory_bytes / 1e6, threads, setup_ms);

  TgAgentState *frame = (TgAgentState *)malloc((info.max_tracks + 1) * sizeof *frame);
  double *lat = (double *)malloc((tracks.len + 1) * sizeof *lat);
  size_t frames = 0, predicted = 0;
  int ok = frame && lat;
  for (size_t i = 0; ok && i < tracks.len && frames < max_frames;) {
    int64_t t = tracks.rows[i].timestamp_ms;
    size_t n = 0;
    for (; i < tracks.len && tracks.rows[i].timestamp_ms == t; i++) {
      if (n < info.max_tracks) frame[n++] = tracks.rows[i].state;
    }
    double a = now_ms();
    TgPushReport report;
    ok = check(tg_predictor_push(p, t * 1000, frame, n, &report), "tg_predictor_push");
    if (!ok) break;
    TgFrameInfo fi;
    TgStatus s = tg_predictor_predict(p, &fi);
    double b = now_ms();
    frames++;
    if (s == TG_STATUS_NO_AGENTS) continue;
    ok = check(s, "tg_predictor_predict");
    if (!ok) break;
    lat[predicted++] = b - a;
    if (t == print_at_ms) ok = print_forecasts(p, &fi);
  }
  if (ok && predicted > 0) {
    qsort(lat, predicted, sizeof *lat, cmp_double);
    printf("%zu frames, %zu predicted; push + predict p50 %.1f ms, max %.1f ms\n", frames, predicted,
           lat[predicted / 2], lat[predicted - 1]);
  }
  free(lat);
  free(frame);
  tg_predictor_destroy(p);
  demo_tracks_free(&tracks);
  return ok ? 0 : 1;
}
