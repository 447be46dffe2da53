//! Scene graphs: the interchange file format (and, later, the graph builder).

pub mod file;

pub use file::{AgentNodes, Anchors, EdgeList, Graph, GraphFileError};
