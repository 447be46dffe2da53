//! Per-stage timing of forward passes (used by `trajgraph bench`, the benches and the latency report).
//!
//! [`StageTimer`] is a [`Probe`] that stores one timestamp per stage boundary in a fixed array, so timing a
//! forward pass allocates nothing. [`Stats`] summarises many runs (median, p99, max), nearest-rank percentiles.

use std::time::Instant;

use trajgraph_core::model::{Mark, Probe};

/// Stage names in report order (a stage ends at the [`Mark`] of the same position).
pub const STAGES: [&str; 9] = [
    "graph",
    "embedding",
    "agent",
    "map",
    "fusion",
    "map_encoder",
    "merge",
    "anchors",
    "decoder",
];

fn slot(m: Mark) -> usize {
    match m {
        Mark::Start => 0,
        Mark::Graph => 1,
        Mark::Embedding => 2,
        Mark::Agent => 3,
        Mark::Map => 4,
        Mark::Fusion => 5,
        Mark::MapEncoder => 6,
        Mark::Merge => 7,
        Mark::Anchors => 8,
        Mark::Decoder => 9,
    }
}

/// Records the time of each stage boundary of one forward pass.
#[derive(Clone, Copy, Debug)]
pub struct StageTimer {
    at: [Option<Instant>; 10],
}

impl Default for StageTimer {
    fn default() -> Self {
        StageTimer { at: [None; 10] }
    }
}

impl Probe for StageTimer {
    fn mark(&mut self, mark: Mark) {
        self.at[slot(mark)] = Some(Instant::now());
    }
}

impl StageTimer {
    pub fn reset(&mut self) {
        self.at = [None; 10];
    }

    /// Seconds per stage (0 for stages the variant skips) and in total.
    pub fn seconds(&self) -> ([f64; 9], f64) {
        let mut out = [0.0; 9];
        let mut prev = self.at[0];
        for (i, o) in out.iter_mut().enumerate() {
            if let (Some(p), Some(t)) = (prev, self.at[i + 1]) {
                *o = t.duration_since(p).as_secs_f64();
                prev = Some(t);
            }
        }
        let total = match (self.at[0], self.at[9]) {
            (Some(a), Some(b)) => b.duration_since(a).as_secs_f64(),
            _ => 0.0,
        };
        (out, total)
    }
}

/// Summary of repeated measurements, in seconds.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Stats {
    pub min: f64,
    pub median: f64,
    pub p99: f64,
    pub p999: f64,
    pub max: f64,
}

impl Stats {
    /// Nearest-rank statistics of `samples` (sorted in place).
    pub fn of(samples: &mut [f64]) -> Stats {
        if samples.is_empty() {
            return Stats::default();
        }
        samples.sort_by(f64::total_cmp);
        let rank = |q: f64| {
            samples[((q * samples.len() as f64).ceil() as usize).clamp(1, samples.len()) - 1]
        };
        Stats {
            min: samples[0],
            median: rank(0.5),
            p99: rank(0.99),
            p999: rank(0.999),
            max: samples[samples.len() - 1],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_rank_percentiles() {
        let mut v: Vec<f64> = (1..=100).rev().map(f64::from).collect();
        let s = Stats::of(&mut v);
        assert_eq!((s.min, s.median, s.p99, s.max), (1.0, 50.0, 99.0, 100.0));
        assert_eq!(Stats::of(&mut []), Stats::default());
    }
}
