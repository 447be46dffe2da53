//! Library side of the `trajgraph` command line: checkpoint conversion and human-readable summaries.
#![forbid(unsafe_code)]

pub mod convert;
pub mod inspect;
pub mod output;
pub mod render;
