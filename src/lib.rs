//! `trajgraph`: the std runtime of the trajgraph inference engine.
//!
//! Central types so far:
//! - [`config::ConfigFile`]: a JSON model configuration, parsed and validated with the reference's rules;
//! - [`graph::Graph`]: one scene's heterogeneous graph, read from (and written to) the interchange file that the
//!   PyTorch reference also reads;
//! - [`weights::Weights`]: a validated `.tgw` weight file in memory (mapped or read), with f32 views.
//!
//! ```
//! use std::path::Path;
//! use trajgraph::config::ConfigFile;
//! use trajgraph::graph::Graph;
//!
//! let root = Path::new(env!("CARGO_MANIFEST_DIR"));
//! let cfg = ConfigFile::load(&root.join("tools/reference/configs/golden_full.json")).unwrap();
//! let g = Graph::read(&root.join("weights/golden/golden_full.graph0.safetensors"), &cfg.config).unwrap();
//! assert_eq!(g.edges.len(), cfg.config.num_relations());
//! println!("{} rb agents, {} map segments", g.rb.num_agents(), g.m.len());
//! ```
// Unsafe code is confined to the memory map of `weights`, the SIMD kernels of `cpu` and the buffers the
// two-thread predictor lends its helper (`latent_helper`); see their SAFETY notes.
#![deny(unsafe_code)]

#[cfg(feature = "capi")]
#[allow(unsafe_code)]
pub mod capi;
pub mod config;
#[allow(unsafe_code)]
pub mod cpu;
pub mod engine;
pub mod eval;
pub mod graph;
#[allow(unsafe_code)]
mod latent_helper;
pub mod map;
pub mod predictor;
mod rng;
pub mod scene;
pub mod tensorfile;
pub mod timing;
#[allow(unsafe_code)]
pub mod weights;

pub use predictor::{Forecasts, Predictor, PredictorError, PredictorOptions};
