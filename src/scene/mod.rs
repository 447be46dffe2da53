//! From agent states and a map to the heterogeneous graph (docs/model.md section 3), inside the prediction path.
//!
//! - [`Frame`] / [`AgentState`]: what the vehicle software hands in every frame (map frame, SI units);
//! - [`history::History`]: per-track observations, resampled to the model's 0.5 s grid;
//! - [`builder::GraphBuilder`]: the graph of one frame (agent and map nodes, every relation, anchors, patches),
//!   into buffers allocated once for a [`trajgraph_core::model::Capacity`];
//! - [`mapgraph::MapGraph`], [`matching`], [`ssg`], [`anchors`]: the parts of the builder.

pub mod anchors;
pub mod builder;
pub mod history;
pub mod mapgraph;
pub mod matching;
pub mod node;
pub mod ssg;

use std::fmt;

/// Size assumed for an agent without one (INTERACTION's pedestrian files have none), metres.
pub const DEFAULT_LENGTH_M: f64 = 4.5;
pub const DEFAULT_WIDTH_M: f64 = 1.8;

/// One agent's state in a frame: map frame, metres, m/s, radians. Walkers and cyclists (nrb classes) may leave
/// `yaw`, `length` and `width` NaN (unknown): the history then uses the velocity's direction and the default size.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AgentState<'a> {
    /// Track id, stable over frames.
    pub id: i64,
    /// Class name, nuScenes (`vehicle.car`) or INTERACTION (`car`) style; mapped by the configuration's class table.
    pub class: &'a str,
    pub x: f64,
    pub y: f64,
    pub vx: f64,
    pub vy: f64,
    pub yaw: f64,
    pub length: f64,
    pub width: f64,
}

/// One frame: a timestamp and the agents observed then.
#[derive(Clone, Copy, Debug)]
pub struct Frame<'a> {
    /// Microseconds (any epoch); strictly increasing from frame to frame.
    pub timestamp_us: i64,
    pub agents: &'a [AgentState<'a>],
}

/// Why a frame or a scene was refused. Every variant says what and where.
#[derive(Debug, Clone, PartialEq)]
pub enum SceneError {
    /// The frame is not newer than the previous one (the history is unchanged).
    TimeNotIncreasing { previous_us: i64, got_us: i64 },
    /// Two agents of one frame share an id (the frame is refused).
    DuplicateId { id: i64 },
    /// A buffer sized at initialisation would overflow: `what` needs `needed`, the capacity is `capacity`.
    Capacity {
        what: &'static str,
        needed: usize,
        capacity: usize,
    },
    /// Nothing to build: no agent of a modelled class has a state at the frame time.
    NoAgents { timestamp_us: i64 },
    /// A frame that was never pushed was asked for.
    NoFrame,
    /// The capacity options ask more memory than [`MAX_RESERVED_BYTES`] allows: `what` would reserve `bytes`.
    /// Worked out before anything is allocated, so an option can never make the host abort on an allocation.
    TooLarge { what: &'static str, bytes: u64 },
}

/// The most bytes one graph builder with its engine arena, or one track history, may reserve (4 GiB): far above
/// what a vehicle's capacities need (the default options reserve about 0.2 GB in all), far below what a mistyped
/// option asks (5,000 agents per type: about 260 GB).
pub const MAX_RESERVED_BYTES: u64 = 4 << 30;

impl fmt::Display for SceneError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            SceneError::TimeNotIncreasing {
                previous_us,
                got_us,
            } => {
                write!(
                    f,
                    "frame at {got_us} us is not newer than the previous frame at {previous_us} us"
                )
            }
            SceneError::DuplicateId { id } => write!(f, "agent id {id} appears twice in one frame"),
            SceneError::Capacity {
                what,
                needed,
                capacity,
            } => {
                write!(
                    f,
                    "{what}: {needed} needed, capacity {capacity} (raise the builder's capacity)"
                )
            }
            SceneError::NoAgents { timestamp_us } => {
                write!(f, "no modelled agent at {timestamp_us} us")
            }
            SceneError::NoFrame => write!(f, "no frame has been pushed"),
            SceneError::TooLarge { what, bytes } => write!(
                f,
                "{what} would reserve {:.1} GB, over the bound of {:.1} GB: lower the capacity options",
                *bytes as f64 / 1e9,
                MAX_RESERVED_BYTES as f64 / 1e9
            ),
        }
    }
}

impl std::error::Error for SceneError {}

/// Pushes onto a vector whose capacity was reserved at initialisation, never growing it (growing would allocate
/// inside the prediction path).
#[inline]
pub(crate) fn push_bounded<T>(
    v: &mut Vec<T>,
    item: T,
    what: &'static str,
) -> Result<(), SceneError> {
    if v.len() == v.capacity() {
        return Err(SceneError::Capacity {
            what,
            needed: v.len() + 1,
            capacity: v.capacity(),
        });
    }
    v.push(item);
    Ok(())
}

/// Smallest signed difference `a - b` of two angles, in (-pi, pi].
pub(crate) fn angle_diff(a: f64, b: f64) -> f64 {
    let d = (a - b).rem_euclid(std::f64::consts::TAU);
    if d > std::f64::consts::PI {
        d - std::f64::consts::TAU
    } else {
        d
    }
}
