// C++17 RAII wrapper over the trajgraph C ABI (trajgraph.h). Header-only; link libtrajgraph as for C.
//
//   trajgraph::Predictor p("site.tgm", "model.tgw");           // throws trajgraph::Error on failure
//   p.push(timestamp_us, agents);                              // std::vector<TgAgentState> or pointer + count
//   TgFrameInfo f = p.predict();
//   for (uint32_t i = 0; i < f.num_agents; i++) {
//     TgAgentForecast a = p.agent(i);
//     trajgraph::Mode best = p.mode(i, 0);                     // probability, path, anchor lanelets
//   }
//
// Errors are exceptions carrying the C status and message; the status codes that a frame can legitimately give
// (TG_STATUS_NO_AGENTS) are returned by try_predict instead. A Predictor is movable, not copyable; destruction
// frees the handle. The rules of the C ABI hold (one thread at a time per predictor, no allocation in push and
// predict; mode() allocates its vectors: reuse a Mode with read_mode() in a real-time loop).
#ifndef TRAJGRAPH_HPP
#define TRAJGRAPH_HPP

#include <cstdint>
#include <stdexcept>
#include <string>
#include <utility>
#include <vector>

#include "trajgraph.h"

namespace trajgraph {

class Error : public std::runtime_error {
 public:
  Error(TgStatus status, const std::string& what) : std::runtime_error(what), status_(status) {}
  TgStatus status() const noexcept { return status_; }

 private:
  TgStatus status_;
};

inline void check(TgStatus s, const char* call) {
  if (s != TG_STATUS_OK) throw Error(s, std::string(call) + ": " + tg_last_error());
}

inline TgOptions default_options() {
  TgOptions o;
  check(tg_options_default(&o), "tg_options_default");
  return o;
}

struct Mode {
  TgMode info{};
  std::vector<TgPose> path;
  std::vector<int64_t> anchor_lanelets;
};

class Predictor {
 public:
  Predictor(const std::string& map_path, const std::string& weights_path, const TgOptions& opts = default_options()) {
    check(tg_predictor_open(map_path.c_str(), weights_path.c_str(), &opts, &p_), "tg_predictor_open");
  }
  Predictor(const void* map, size_t map_len, const void* weights, size_t weights_len,
            const TgOptions& opts = default_options()) {
    check(tg_predictor_create(static_cast<const uint8_t*>(map), map_len, static_cast<const uint8_t*>(weights),
                              weights_len, &opts, &p_),
          "tg_predictor_create");
  }
  Predictor(const Predictor&) = delete;
  Predictor& operator=(const Predictor&) = delete;
  Predictor(Predictor&& o) noexcept : p_(std::exchange(o.p_, nullptr)) {}
  Predictor& operator=(Predictor&& o) noexcept {
    if (this != &o) {
      tg_predictor_destroy(p_);
      p_ = std::exchange(o.p_, nullptr);
    }
    return *this;
  }
  ~Predictor() { tg_predictor_destroy(p_); }

  TgInfo info() const {
    TgInfo i;
    check(tg_predictor_info(p_, &i), "tg_predictor_info");
    return i;
  }
  void set_focus(double x, double y) { check(tg_predictor_set_focus(p_, 1, x, y), "tg_predictor_set_focus"); }
  void clear_focus() { check(tg_predictor_set_focus(p_, 0, 0.0, 0.0), "tg_predictor_set_focus"); }
  void reset() { check(tg_predictor_reset(p_), "tg_predictor_reset"); }
  void set_threads(uint32_t threads) { check(tg_predictor_set_threads(p_, threads), "tg_predictor_set_threads"); }
  // TG_RANKING_PROBABILITY (default) or TG_RANKING_EXPECTED_ADE: the order of the modes from the next predict on.
  void set_ranking(uint32_t ranking) { check(tg_predictor_set_ranking(p_, ranking), "tg_predictor_set_ranking"); }

  TgPushReport push(int64_t timestamp_us, const TgAgentState* agents, size_t n) {
    TgPushReport r;
    check(tg_predictor_push(p_, timestamp_us, agents, n, &r), "tg_predictor_push");
    return r;
  }
  TgPushReport push(int64_t timestamp_us, const std::vector<TgAgentState>& agents) {
    return push(timestamp_us, agents.data(), agents.size());
  }

  TgFrameInfo predict() {
    TgFrameInfo f;
    check(tg_predictor_predict(p_, &f), "tg_predictor_predict");
    return f;
  }
  // TG_STATUS_OK with `f` filled, or TG_STATUS_NO_AGENTS (an empty frame); other failures throw.
  TgStatus try_predict(TgFrameInfo& f) {
    TgStatus s = tg_predictor_predict(p_, &f);
    if (s != TG_STATUS_NO_AGENTS) check(s, "tg_predictor_predict");
    return s;
  }

  TgAgentForecast agent(size_t i) const {
    TgAgentForecast a;
    check(tg_forecast_agent(p_, i, &a), "tg_forecast_agent");
    return a;
  }
  // Fills `m` (its vectors keep their capacity from call to call).
  void read_mode(size_t agent, size_t rank, Mode& m) const {
    check(tg_forecast_mode(p_, agent, rank, &m.info, nullptr, 0, nullptr, 0), "tg_forecast_mode");
    m.path.resize(m.info.steps);
    m.anchor_lanelets.resize(m.info.num_anchor_lanelets);
    check(tg_forecast_mode(p_, agent, rank, &m.info, m.path.data(), m.path.size(), m.anchor_lanelets.data(),
                           m.anchor_lanelets.size()),
          "tg_forecast_mode");
  }
  Mode mode(size_t agent, size_t rank) const {
    Mode m;
    read_mode(agent, rank, m);
    return m;
  }

  TgPredictor* handle() noexcept { return p_; }

 private:
  TgPredictor* p_ = nullptr;
};

}  // namespace trajgraph

#endif
