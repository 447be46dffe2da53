// The demo scene through the C++ RAII wrapper (src/capi/trajgraph.hpp): the same stream as examples/c, with
// exceptions for errors.
//
//   cargo build --release --features capi && make -C examples/cpp run
#include <chrono>
#include <cstdio>
#include <vector>

#include "demo_tracks.h"
#include "trajgraph.hpp"

int main(int argc, char** argv) {
  const char* map = argc > 1 ? argv[1] : "../../weights/demo-map.osm";
  const char* weights = argc > 2 ? argv[2] : "../../weights/demo.tgw";
  const char* tracks_path = argc > 3 ? argv[3] : "../../weights/demo-tracks.csv";
  DemoTracks tracks;
  if (demo_tracks_read(tracks_path, &tracks) != 0) return 1;
  int rc = 0;
  try {
    TgOptions opts = trajgraph::default_options();
    opts.has_origin = 1;
    opts.origin_lat = 49.0;
    opts.origin_lon = 8.4;
    trajgraph::Predictor p(map, weights, opts);
    p.set_threads(2);  // a helper thread; the same forecasts, bit for bit
    TgInfo info = p.info();
    std::vector<TgAgentState> frame;
    frame.reserve(info.max_tracks);
    trajgraph::Mode best;
    size_t frames = 0, agents = 0;
    double longest_ms = 0;
    for (size_t i = 0; i < tracks.len;) {
      int64_t t = tracks.rows[i].timestamp_ms;
      frame.clear();
      for (; i < tracks.len && tracks.rows[i].timestamp_ms == t; i++) {
        if (frame.size() < info.max_tracks) frame.push_back(tracks.rows[i].state);
      }
      auto a = std::chrono::steady_clock::now();
      p.push(t * 1000, frame);
      TgFrameInfo f;
      if (p.try_predict(f) != TG_STATUS_OK) continue;
      std::chrono::duration<double, std::milli> d = std::chrono::steady_clock::now() - a;
      longest_ms = d.count() > longest_ms ? d.count() : longest_ms;
      frames++;
      agents += f.num_agents;
      if (t % 5000 == 0) {
        std::printf("t %6.1f s: %2u agents;", t / 1000.0, f.num_agents);
        for (uint32_t k = 0; k < f.num_agents && k < 3; k++) {
          TgAgentForecast fa = p.agent(k);
          p.read_mode(k, 0, best);
          const TgPose& end = best.path.back();
          std::printf(" track %lld p %.2f -> (%.1f, %.1f);", static_cast<long long>(fa.track_id),
                      best.info.probability, end.x, end.y);
        }
        std::printf("\n");
      }
    }
    std::printf("%zu frames predicted, %zu agent forecasts, slowest frame %.1f ms\n", frames, agents, longest_ms);
    // Errors come back as exceptions with the C status.
    try {
      p.push(0, frame);
    } catch (const trajgraph::Error& e) {
      std::printf("an old frame is refused: status %d (%s)\n", static_cast<int>(e.status()), e.what());
    }
  } catch (const trajgraph::Error& e) {
    std::fprintf(stderr, "%s\n", e.what());
    rc = 1;
  }
  demo_tracks_free(&tracks);
  return rc;
}
