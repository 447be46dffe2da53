//! An agent node of one frame's graph and the default geometric edge feature: shared by the graph builder, the
//! SSG and the anchors (kept apart from builder.rs so that those modules do not import each other).

use trajgraph_core::schema::NodeType;

use super::history::NodeState;
use super::{push_bounded, SceneError};
use crate::graph::EdgeList;

/// Default geometric edge feature `[|d|, dx, dy]`, `d = p_src - p_dst` (scene frame).
#[inline]
pub(crate) fn geom(
    e: &mut EdgeList,
    src: u32,
    dst: u32,
    ps: [f64; 2],
    pd: [f64; 2],
    what: &'static str,
) -> Result<(), SceneError> {
    let (dx, dy) = (ps[0] - pd[0], ps[1] - pd[1]);
    push_bounded(&mut e.src, src, what)?;
    e.dst.push(dst);
    e.attr
        .extend_from_slice(&[libm::hypot(dx, dy) as f32, dx as f32, dy as f32]);
    Ok(())
}

/// An agent node of the graph: its type, index among the nodes of that type, agent index and state.
#[derive(Clone, Copy, Debug)]
pub struct NodeRef {
    pub ty: NodeType,
    pub index: u32,
    pub agent: u32,
    pub state: NodeState,
    /// Heading used for drives-on and patches: the velocity's if faster than the configured speed, else yaw.
    pub heading: f64,
    pub length: f64,
    pub width: f64,
}
