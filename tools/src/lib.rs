//! Library side of the `trajgraph` command line, and the development code that stays out of the runtime a vehicle
//! links: checkpoint conversion, summaries and pictures, and for tools, tests and benchmarks the procedural maps
//! ([`synth`]), map dumps ([`map_dump`]), the traffic simulator ([`simulate`]), track files ([`tracks`]), random
//! graphs and weights ([`synthetic`]) and the metrics ([`eval`]).
#![forbid(unsafe_code)]

pub mod convert;
pub mod eval;
pub mod inspect;
pub mod map_dump;
pub mod output;
pub mod render;
mod rng;
pub mod simulate;
pub mod synth;
pub mod synthetic;
pub mod tracks;
