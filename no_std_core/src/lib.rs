//! `trajgraph-core`: the part of trajgraph that runs on the ECU without an operating system.
//!
//! `#![no_std]`, and no `alloc` either: everything here works on caller-provided memory. This crate holds
//!
//! - [`config::ModelConfig`]: every number that shapes the graph and the network, with the validation rules of
//!   the PyTorch reference;
//! - [`schema`]: the node types, relations, operators and stages a configuration implies, in the canonical order
//!   shared by graph files, weight files, the reference and the engine;
//! - [`manifest`]: the exact list of engine tensors (names, shapes) a configuration implies, and its fingerprint;
//! - [`format::WeightFile`]: zero-copy parsing and complete validation of the `.tgw` weight format.
//!
//! ```
//! use trajgraph_core::config::ModelConfig;
//! use trajgraph_core::schema::{Op, Stage};
//!
//! let cfg = ModelConfig::paper();
//! cfg.validate().unwrap();
//! // The fusion stage runs 26 relations: temporal, SSG, 14 map relations and 4 agent-map relations.
//! assert_eq!(cfg.stage_relations(Stage::Fusion).len(), 26);
//! let first = cfg.relation(0);
//! assert_eq!(first.op(), Op::Egcn);
//! // A heapless formatter would do on the ECU; the key is `rb__suc__rb`.
//! # extern crate std;
//! # use std::string::ToString;
//! assert_eq!(first.key().to_string(), "rb__suc__rb");
//! ```
#![no_std]
#![forbid(unsafe_code)]

pub mod config;
pub mod format;
pub mod kernels;
#[macro_use]
pub mod name;
pub mod manifest;
pub mod model;
pub mod schema;

#[cfg(test)]
extern crate std;
