//! `trajgraph`: the std runtime of the trajgraph inference engine.
//!
//! The front door is [`Predictor`]: made once at start-up from a map and a weight file (every buffer allocated
//! there), then per frame `push` the tracked objects and `predict` map-frame forecasts, with no allocation and
//! bit-identical results whatever the history or thread count. The C ABI (`capi` feature) wraps it. Below it:
//! - [`engine::Engine`]: the network's forward pass over one graph (arenas planned at init, kernels chosen from the
//!   CPU's features: [`cpu`]);
//! - [`scene`]: tracks to the frame's heterogeneous graph (history, map crop, relations, SSG, anchors);
//! - [`map`]: Lanelet2 maps compiled into packs (`.tgm`) with their anchor tables;
//! - [`weights::Weights`]: a validated `.tgw` weight file in memory (mapped or read), with f32 views;
//! - [`config::ConfigFile`] and [`graph::Graph`]: the JSON model configuration and the graph interchange file that
//!   the PyTorch reference also reads.
//!
//! docs/architecture.md has the module map and one frame's data flow.
//!
//! ```
//! use std::path::Path;
//! use trajgraph::scene::{AgentState, Frame};
//! use trajgraph::weights::Weights;
//! use trajgraph::{Predictor, PredictorOptions};
//!
//! let root = Path::new(env!("CARGO_MANIFEST_DIR"));
//! let weights = Weights::open(&root.join("weights/demo.tgw")).unwrap();
//! // A pack from `trajgraph map compile` loads in milliseconds; an OSM file is compiled here (seconds).
//! let map = trajgraph::map::open_for_model(
//!     &root.join("weights/demo-map.osm"),
//!     Some((49.0, 8.4)),
//!     &weights.config().graph.anchors,
//! )
//! .unwrap();
//! let mut p = Predictor::new(map, weights, PredictorOptions::default()).unwrap();
//! for step in 0..5 {
//!     // One car driving south at 10 m/s, seen at 2 Hz.
//!     let t = 0.5 * step as f64;
//!     let car = AgentState {
//!         id: 1,
//!         class: "car",
//!         x: -3.1,
//!         y: -15.7 - 10.0 * t,
//!         vx: 0.0,
//!         vy: -10.0,
//!         yaw: -std::f64::consts::FRAC_PI_2,
//!         length: 4.3,
//!         width: 1.8,
//!     };
//!     p.push(&Frame { timestamp_us: (t * 1e6) as i64, agents: &[car] }).unwrap();
//! }
//! let forecasts = p.predict().unwrap();
//! let car = forecasts.agent(0);
//! let best = car.mode(0); // modes by probability, descending
//! assert_eq!(car.track_id(), 1);
//! assert_eq!(best.path.len(), 12); // 6 s at 2 Hz
//! println!("p {:.2}: ({:.1}, {:.1}) in 6 s", best.probability, best.path[11].x, best.path[11].y);
//! ```
// Unsafe code is confined to the memory map of `weights`, the SIMD kernels of `cpu` and the buffers the
// two-thread predictor lends its helper (`latent_helper`); see their SAFETY notes.
#![deny(unsafe_code)]

pub mod backend;
#[cfg(feature = "capi")]
#[allow(unsafe_code)]
pub mod capi;
pub mod config;
#[allow(unsafe_code)]
pub mod cpu;
pub mod engine;
pub mod filekind;
#[cfg(feature = "wgpu")]
pub mod gpu;
pub mod graph;
#[allow(unsafe_code)]
mod latent_helper;
pub mod map;
pub mod predictor;
pub mod ranking;
pub mod scene;
pub mod tensorfile;
pub mod timing;
#[allow(unsafe_code)]
pub mod weights;

pub use predictor::{Forecasts, FrameWork, Predictor, PredictorError, PredictorOptions};
pub use ranking::Ranking;
