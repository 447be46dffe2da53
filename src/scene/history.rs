//! The history buffer: what the model needs of every track (docs/model.md section 1: the current step and up to four
//! past steps at 0.5 s), kept across frames and resampled onto the model's time grid.
//!
//! Policy (docs/scene.md):
//! - Frames must be strictly newer than the previous one; otherwise the frame is refused and nothing changes.
//!   Frames may come at any rate (10 Hz, 2 Hz, irregular).
//!   The interval since the previous frame is reported, and flagged when it is under 5 ms or over
//!   `drop_after_us` ([`FrameReport::implausible_interval`]: timestamps in another unit than µs, or a stall).
//! - An agent with a non-finite value, a position more than 10^6 m from the map origin, a speed over 150 m/s, or
//!   a negative size is dropped from that frame (counted in [`FrameReport::invalid`]); so is a known track whose
//!   position jumped farther than 150 m/s (+5 m) allows since its last observation ([`FrameReport::jumped`]; the
//!   track keeps its history, unless the next frame's observation agrees with the left-out one and not with the
//!   history: then the id names another object and the track restarts from those two,
//!   [`FrameReport::restarted`]); so is an agent farther
//!   than [`OFF_MAP_M`] from every map segment ([`FrameReport::off_map`]); the rest of the frame is used. Classes
//!   missing from the class table are not tracked ([`FrameReport::unknown_class`]).
//! - Capacity: of the agents left, the `max_tracks` nearest to the focus (the ego vehicle when the caller sets
//!   one, else the midpoint of their bounding box; ties by id, then frame order) are tracked and the rest counted
//!   ([`FrameReport::untracked`]). A frame of any size is taken this way; none is refused for its size.
//! - Two kept agents with one id, or a kept agent and any other agent of the frame with its id: the frame is
//!   refused (duplicates among agents that are left out change nothing and are not looked for).
//! - States at the grid times `now - tau * step` are interpolated linearly between the two observations around
//!   them (yaw along the shorter arc); there is no extrapolation, so a track seen for less than a step has one node.
//! - A gap longer than `max_gap_us` between two observations of a track starts the track afresh (the older
//!   observations are forgotten, so no interpolation spans the gap); so does a track id that comes back with
//!   another class (a tracker reusing ids). Time differences saturate: frames at `i64::MIN` and then 0 are a
//!   gap, never a wrap-around.
//! - Tracks not seen for `drop_after_us` are dropped. Observations older than the history span plus the gap
//!   limit are forgotten.
//! - A new track takes a free slot, or else the slot of the track seen longest ago that is not in this frame
//!   (the frame's known tracks are placed first, so a new one never takes theirs; the result does not depend on
//!   the order of the agents in the frame).
//!
//! Everything is allocated in [`History::new`]; pushing and sampling allocate nothing.

use trajgraph_core::schema::NodeType;

use std::collections::BinaryHeap;

use super::{angle_diff, push_bounded, AgentState, Frame, SceneError};
use crate::config::ClassTable;

/// Limits and policy of the history buffer.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct HistoryOptions {
    /// Most tracks kept at once.
    pub max_tracks: usize,
    /// Most observations kept per track (enough for the history span at the highest frame rate).
    pub max_observations: usize,
    /// A longer gap between two observations restarts the track.
    pub max_gap_us: i64,
    /// A track not seen for this long is dropped.
    pub drop_after_us: i64,
}

impl Default for HistoryOptions {
    fn default() -> Self {
        HistoryOptions {
            max_tracks: 512,
            max_observations: 64,
            max_gap_us: 1_000_000,
            drop_after_us: 2_000_000,
        }
    }
}

/// One stored observation.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
struct Obs {
    t: i64,
    x: f64,
    y: f64,
    vx: f64,
    vy: f64,
    yaw: f64,
    length: f64,
    width: f64,
}

#[derive(Clone, Debug)]
struct Track {
    id: i64,
    ty: NodeType,
    /// Index in the class table ([`ClassTable::index_of`]).
    class: u16,
    /// Ring of observations, oldest first from `start`.
    obs: Vec<Obs>,
    start: usize,
    len: usize,
    last_seen: i64,
    /// Seen in the latest frame.
    current: bool,
    /// The last observation left out as a position jump, if the frame before this one left it out: a next
    /// observation consistent with it (not with the history) means the id now names another object (an id switch,
    /// two tracks swapping ids), and the track restarts from these two.
    pending: Option<Obs>,
}

impl Track {
    fn get(&self, i: usize) -> &Obs {
        &self.obs[(self.start + i) % self.obs.len()]
    }
    fn push(&mut self, o: Obs) {
        let cap = self.obs.len();
        if self.len == cap {
            self.start = (self.start + 1) % cap;
            self.len -= 1;
        }
        self.obs[(self.start + self.len) % cap] = o;
        self.len += 1;
    }
    fn pop_front(&mut self) {
        self.start = (self.start + 1) % self.obs.len();
        self.len -= 1;
    }
    /// The state at time `t`, interpolated; `None` outside the observed interval.
    fn at(&self, t: i64) -> Option<Obs> {
        if self.len == 0 || t < self.get(0).t || t > self.get(self.len - 1).t {
            return None;
        }
        // Observations are few (tens); a linear scan from the newest is fastest for recent times.
        let mut i = self.len - 1;
        while self.get(i).t > t {
            i -= 1;
        }
        let a = *self.get(i);
        if a.t == t || i + 1 == self.len {
            return Some(a);
        }
        let b = *self.get(i + 1);
        let w = (t - a.t) as f64 / (b.t - a.t) as f64;
        let lerp = |p: f64, q: f64| p + (q - p) * w;
        Some(Obs {
            t,
            x: lerp(a.x, b.x),
            y: lerp(a.y, b.y),
            vx: lerp(a.vx, b.vx),
            vy: lerp(a.vy, b.vy),
            yaw: a.yaw + angle_diff(b.yaw, a.yaw) * w,
            length: lerp(a.length, b.length),
            width: lerp(a.width, b.width),
        })
    }
}

/// What happened to the agents of one frame, and how long after the previous frame it came.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct FrameReport {
    /// Agents tracked (and forecast, up to the graph's capacity).
    pub accepted: usize,
    /// Agents whose class is not in the class table: not tracked.
    pub unknown_class: usize,
    /// Agents with a non-finite or implausible value: left out of the frame.
    pub invalid: usize,
    /// Agents farther than [`OFF_MAP_M`] from every map segment: left out of the frame.
    pub off_map: usize,
    /// Of `invalid`: known tracks whose position jumped farther than [`MAX_SPEED_MPS`] allows since their last
    /// observation (left out of this frame; the track keeps its history).
    pub jumped: usize,
    /// Known tracks restarted because two observations in a row agreed with each other but not with the track's
    /// history (an id switch, two tracks swapping ids): the first was counted in `jumped` in the frame before.
    pub restarted: usize,
    /// Agents beyond `max_tracks` in this frame, the farthest from the focus: not tracked.
    pub untracked: usize,
    /// Microseconds since the previous frame (0 for the first frame after creation or a reset).
    pub interval_us: i64,
    /// The interval is under [`MIN_PLAUSIBLE_INTERVAL_US`] (timestamps in ms or s rather than µs?) or over the
    /// history's `drop_after_us` (ns rather than µs, or a stall: every track restarts).
    pub implausible_interval: bool,
}

/// The fastest an agent may move, by its stated velocity or by its position's change since its track's last
/// observation (plus [`JUMP_SLACK_M`] for position noise at high frame rates).
pub const MAX_SPEED_MPS: f64 = 150.0;

/// Position noise allowed on top of [`MAX_SPEED_MPS`] between two observations of a track.
pub const JUMP_SLACK_M: f64 = 5.0;

/// Whether `o`, observed at `now`, is farther from `from` than [`MAX_SPEED_MPS`] (plus [`JUMP_SLACK_M`]) allows.
fn jumped(from: &Obs, o: &Obs, now: i64) -> bool {
    let dt_s = now.saturating_sub(from.t) as f64 * 1e-6;
    libm::hypot(o.x - from.x, o.y - from.y) > MAX_SPEED_MPS * dt_s + JUMP_SLACK_M
}

/// Frames closer together than this (200 Hz) are flagged ([`FrameReport::implausible_interval`]): no tracker
/// runs that fast, but 10 Hz timestamps in milliseconds or seconds read as microseconds do.
pub const MIN_PLAUSIBLE_INTERVAL_US: i64 = 5_000;

/// An agent farther than this from every map segment's node is off the map ([`FrameReport::off_map`]): it would
/// get no map context and no anchors, so its forecast would be the network's guess in a void. The same rule makes
/// the CLI refuse track files wholly off their map.
pub const OFF_MAP_M: f64 = 50.0;

/// What the history does with one agent of a frame.
enum Admit {
    Track(NodeType, u16, Obs),
    UnknownClass,
    Invalid,
    OffMap,
}

/// A distance ordered by `total_cmp`, for the heap of the agents nearest to the focus.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Dist(f64);

impl Eq for Dist {}

impl PartialOrd for Dist {
    fn partial_cmp(&self, other: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(other))
    }
}

impl Ord for Dist {
    fn cmp(&self, other: &Self) -> std::cmp::Ordering {
        self.0.total_cmp(&other.0)
    }
}

/// One node of a sampled agent: the state `tau` steps before now.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct NodeState {
    pub tau: u32,
    pub x: f64,
    pub y: f64,
    /// Finite-difference velocity over the grid (docs/model.md section 2); the measured velocity for a single node.
    pub vx: f64,
    pub vy: f64,
    pub yaw: f64,
}

/// An agent with a state now: its nodes are `nodes[first .. first + n]`, oldest first.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SampledAgent {
    pub id: i64,
    pub ty: NodeType,
    pub first: usize,
    pub n: usize,
    pub length: f64,
    pub width: f64,
}

/// The agents of a frame on the model's time grid.
#[derive(Clone, Debug, Default)]
pub struct Sampled {
    pub timestamp_us: i64,
    pub agents: Vec<SampledAgent>,
    pub nodes: Vec<NodeState>,
}

impl Sampled {
    pub fn with_capacity(agents: usize, steps: usize) -> Sampled {
        Sampled {
            timestamp_us: 0,
            agents: Vec::with_capacity(agents),
            nodes: Vec::with_capacity(agents * steps),
        }
    }

    /// The node of `agent` at `tau`, if it has one.
    pub fn node(&self, agent: &SampledAgent, tau: u32) -> Option<&NodeState> {
        let k = tau as usize;
        (k < agent.n).then(|| &self.nodes[agent.first + agent.n - 1 - k])
    }
}

/// The per-track history (see the module docs).
pub struct History {
    opts: HistoryOptions,
    classes: ClassTable,
    tracks: Vec<Track>,
    /// (id, slot) of live tracks, sorted by id.
    index: Vec<(i64, usize)>,
    free: Vec<usize>,
    last_us: Option<i64>,
    /// Scratch: the `max_tracks` trackable agents nearest to the focus, as (distance, id, index in the frame);
    /// the farthest on top.
    nearest: BinaryHeap<(Dist, i64, usize)>,
    /// Scratch: the kept agents as (id, index in the frame), sorted.
    kept: Vec<(i64, usize)>,
}

impl History {
    /// Bytes [`History::new`] reserves for `opts` (the track slots and their observation rings), saturating.
    pub fn reserved_bytes(opts: &HistoryOptions) -> u64 {
        let per_track = std::mem::size_of::<Track>() as u64
            + 16
            + opts.max_observations.max(2) as u64 * std::mem::size_of::<Obs>() as u64;
        (opts.max_tracks as u64).saturating_mul(per_track)
    }

    pub fn new(classes: ClassTable, opts: HistoryOptions) -> History {
        let opts = HistoryOptions {
            max_tracks: opts.max_tracks.max(1),
            max_observations: opts.max_observations.max(2),
            ..opts
        };
        let tracks = (0..opts.max_tracks)
            .map(|_| Track {
                id: 0,
                ty: NodeType::Rb,
                class: 0,
                obs: vec![Obs::default(); opts.max_observations],
                start: 0,
                len: 0,
                last_seen: i64::MIN,
                current: false,
                pending: None,
            })
            .collect();
        History {
            opts,
            classes,
            tracks,
            index: Vec::with_capacity(opts.max_tracks),
            free: (0..opts.max_tracks).rev().collect(),
            last_us: None,
            nearest: BinaryHeap::with_capacity(opts.max_tracks),
            kept: Vec::with_capacity(opts.max_tracks),
        }
    }

    pub fn options(&self) -> &HistoryOptions {
        &self.opts
    }

    /// Live tracks.
    pub fn len(&self) -> usize {
        self.index.len()
    }

    pub fn is_empty(&self) -> bool {
        self.index.is_empty()
    }

    /// Timestamp of the latest frame.
    pub fn last_timestamp_us(&self) -> Option<i64> {
        self.last_us
    }

    /// Forgets everything.
    /// The class-table index of live track `id`.
    pub fn class_of(&self, id: i64) -> Option<u16> {
        self.index
            .binary_search_by_key(&id, |e| e.0)
            .ok()
            .map(|i| self.tracks[self.index[i].1].class)
    }

    /// The class table the history maps names with.
    pub fn classes(&self) -> &ClassTable {
        &self.classes
    }

    pub fn clear(&mut self) {
        for &(_, s) in &self.index {
            self.tracks[s].len = 0;
            self.free.push(s);
        }
        self.index.clear();
        self.last_us = None;
    }

    /// Adds a frame (see the module docs for the policy). `focus`: the point the agents kept over capacity are
    /// nearest to (`None`: the midpoint of the bounding box of the frame's trackable agents); `on_map`: whether a
    /// position is near enough to the map to be forecast.
    pub fn push(
        &mut self,
        frame: &Frame<'_>,
        history_span_us: i64,
        focus: Option<[f64; 2]>,
        on_map: impl Fn([f64; 2]) -> bool,
    ) -> Result<FrameReport, SceneError> {
        self.push_with(
            frame.timestamp_us,
            frame.agents.len(),
            |i| frame.agents[i],
            history_span_us,
            focus,
            on_map,
        )
    }

    /// [`History::push`] over `n` agents given by `agent(i)` (called several times per agent; it must return the
    /// same state each time), for callers whose agents are not a slice of [`AgentState`] (the C ABI).
    pub fn push_with<'a>(
        &mut self,
        timestamp_us: i64,
        n: usize,
        agent: impl Fn(usize) -> AgentState<'a>,
        history_span_us: i64,
        focus: Option<[f64; 2]>,
        on_map: impl Fn([f64; 2]) -> bool,
    ) -> Result<FrameReport, SceneError> {
        let now = timestamp_us;
        let previous_us = self.last_us;
        let mut report = FrameReport::default();
        if let Some(prev) = self.last_us {
            if now <= prev {
                return Err(SceneError::TimeNotIncreasing {
                    previous_us: prev,
                    got_us: now,
                });
            }
            report.interval_us = now.saturating_sub(prev);
            report.implausible_interval = report.interval_us < MIN_PLAUSIBLE_INTERVAL_US
                || report.interval_us > self.opts.drop_after_us;
        }
        // Which agents could be tracked, and the centre of those.
        let mut bbox = [
            f64::INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::NEG_INFINITY,
        ];
        let mut trackable = 0;
        for i in 0..n {
            match self.admit(&agent(i), &on_map) {
                Admit::Track(..) => {
                    let a = agent(i);
                    bbox = [
                        bbox[0].min(a.x),
                        bbox[1].min(a.y),
                        bbox[2].max(a.x),
                        bbox[3].max(a.y),
                    ];
                    trackable += 1;
                }
                Admit::UnknownClass => report.unknown_class += 1,
                Admit::Invalid => report.invalid += 1,
                Admit::OffMap => report.off_map += 1,
            }
        }
        // Over capacity, the agents nearest to the focus (ties: lower id, then earlier in the frame).
        let centre = focus.unwrap_or([(bbox[0] + bbox[2]) * 0.5, (bbox[1] + bbox[3]) * 0.5]);
        let limit = self.opts.max_tracks;
        self.nearest.clear();
        for i in 0..n {
            let a = agent(i);
            if !matches!(self.admit(&a, &on_map), Admit::Track(..)) {
                continue;
            }
            let key = (Dist(libm::hypot(a.x - centre[0], a.y - centre[1])), a.id, i);
            if self.nearest.len() < limit {
                self.nearest.push(key);
            } else if let Some(mut far) = self.nearest.peek_mut() {
                if key < *far {
                    *far = key;
                }
            }
        }
        report.untracked = trackable - self.nearest.len();
        self.kept.clear();
        self.kept
            .extend(self.nearest.iter().map(|&(_, id, i)| (id, i)));
        self.kept.sort_unstable();
        // Duplicate ids refuse the frame before anything changes: two kept agents with one id, or a kept agent and
        // any other agent of the frame with its id.
        if let Some(w) = self.kept.windows(2).find(|w| w[0].0 == w[1].0) {
            return Err(SceneError::DuplicateId { id: w[0].0 });
        }
        for i in 0..n {
            let id = agent(i).id;
            if let Ok(k) = self.kept.binary_search_by_key(&id, |e| e.0) {
                if self.kept[k].1 != i {
                    return Err(SceneError::DuplicateId { id });
                }
            }
        }
        self.last_us = Some(now);
        for &(_, s) in &self.index {
            self.tracks[s].current = false;
        }
        let keep_from = now.saturating_sub(history_span_us.saturating_add(self.opts.max_gap_us));
        // Known tracks first, so that a new track never takes the slot of a track seen in this frame; then the new
        // ones, in id order.
        for new in [false, true] {
            for k in 0..self.kept.len() {
                let (id, i) = self.kept[k];
                let known = self.index.binary_search_by_key(&id, |e| e.0);
                if known.is_ok() == new {
                    continue;
                }
                let Admit::Track(ty, class, o) = self.admit(&agent(i), &on_map) else {
                    unreachable!("a kept agent is trackable")
                };
                let slot = match known {
                    Ok(at) => self.index[at].1,
                    Err(_) => match self.take_slot() {
                        Some(s) => {
                            let t = &mut self.tracks[s];
                            t.id = id;
                            t.len = 0;
                            t.start = 0;
                            // `take_slot` may have removed an entry, so search again.
                            let at = self.index.binary_search_by_key(&id, |e| e.0).unwrap_err();
                            self.index.insert(at, (id, s));
                            s
                        }
                        // Not reached: at most `max_tracks` agents are kept and the known ones are current.
                        None => {
                            report.untracked += 1;
                            continue;
                        }
                    },
                };
                let t = &mut self.tracks[slot];
                // Only the frame right after a left-out jump can confirm it.
                let pending = t.pending.take();
                if t.len > 0 {
                    let last = *t.get(t.len - 1);
                    let gap = now.saturating_sub(last.t);
                    if gap > self.opts.max_gap_us || t.ty != ty || t.class != class {
                        // A gap, or the id now names an agent of another class (a tracker reusing ids): the
                        // track starts afresh rather than give the new agent the old one's motion.
                        t.len = 0;
                        t.start = 0;
                    } else if jumped(&last, &o, now) {
                        match pending {
                            // Two observations in a row that agree with each other and not with the history:
                            // the id names another object now; its track starts from them.
                            Some(p) if Some(p.t) == previous_us && !jumped(&p, &o, now) => {
                                t.len = 0;
                                t.start = 0;
                                t.push(p);
                                report.restarted += 1;
                            }
                            // A position jump no agent can make (a teleporting track, an id switch to a far
                            // object): this observation is left out and the track keeps its history.
                            _ => {
                                t.pending = Some(Obs { t: now, ..o });
                                t.current = false;
                                report.invalid += 1;
                                report.jumped += 1;
                                continue;
                            }
                        }
                    }
                }
                t.ty = ty;
                t.class = class;
                t.push(Obs { t: now, ..o });
                t.last_seen = now;
                t.current = true;
                report.accepted += 1;
            }
        }
        // Forget old observations and stale tracks.
        let mut i = 0;
        while i < self.index.len() {
            let s = self.index[i].1;
            let t = &mut self.tracks[s];
            while t.len > 1 && t.get(1).t <= keep_from {
                t.pop_front();
            }
            if now.saturating_sub(t.last_seen) > self.opts.drop_after_us {
                t.len = 0;
                self.free.push(s);
                self.index.remove(i);
            } else {
                i += 1;
            }
        }
        Ok(report)
    }

    /// What the history does with `a`: its type, class and observation (time unset) when it is tracked.
    fn admit(&self, a: &AgentState<'_>, on_map: &impl Fn([f64; 2]) -> bool) -> Admit {
        let (Some(ty), Some(class)) = (
            self.classes.node_type(a.class),
            self.classes.index_of(a.class),
        ) else {
            return Admit::UnknownClass;
        };
        // Walkers and cyclists may come without heading or size: the velocity's direction and the default size.
        let (yaw, length, width) = if ty == NodeType::Nrb {
            (
                if a.yaw.is_nan() {
                    if libm::hypot(a.vx, a.vy) > 0.0 {
                        libm::atan2(a.vy, a.vx)
                    } else {
                        0.0
                    }
                } else {
                    a.yaw
                },
                if a.length.is_nan() {
                    super::DEFAULT_LENGTH_M
                } else {
                    a.length
                },
                if a.width.is_nan() {
                    super::DEFAULT_WIDTH_M
                } else {
                    a.width
                },
            )
        } else {
            (a.yaw, a.length, a.width)
        };
        let vals = [a.x, a.y, a.vx, a.vy, yaw, length, width];
        if vals.iter().any(|v| !v.is_finite())
            || a.x.abs() > 1e6
            || a.y.abs() > 1e6
            || libm::hypot(a.vx, a.vy) > MAX_SPEED_MPS
            || length < 0.0
            || width < 0.0
        {
            return Admit::Invalid;
        }
        if !on_map([a.x, a.y]) {
            return Admit::OffMap;
        }
        Admit::Track(
            ty,
            class,
            Obs {
                t: 0,
                x: a.x,
                y: a.y,
                vx: a.vx,
                vy: a.vy,
                yaw,
                length,
                width,
            },
        )
    }

    /// A free slot, or the slot of the track seen longest ago that is not in the current frame.
    fn take_slot(&mut self) -> Option<usize> {
        if let Some(s) = self.free.pop() {
            return Some(s);
        }
        let (pos, _) = self
            .index
            .iter()
            .enumerate()
            .filter(|(_, e)| !self.tracks[e.1].current)
            .min_by_key(|(_, e)| (self.tracks[e.1].last_seen, e.0))?;
        let (_, s) = self.index.remove(pos);
        Some(s)
    }

    /// The agents seen in the latest frame, on the grid `now - tau * step_us` for `tau < steps`, ordered by
    /// (type, id), into `out` (no allocation beyond its capacity).
    pub fn sample(&self, step_us: i64, steps: usize, out: &mut Sampled) -> Result<(), SceneError> {
        let now = self.last_us.ok_or(SceneError::NoFrame)?;
        out.timestamp_us = now;
        out.agents.clear();
        out.nodes.clear();
        let dt = step_us as f64 * 1e-6;
        for ty in NodeType::AGENTS {
            for &(id, s) in &self.index {
                let t = &self.tracks[s];
                if !t.current || t.ty != ty {
                    continue;
                }
                // Count the grid times covered, newest first.
                let mut n = 0;
                while n < steps && t.at(now.saturating_sub(n as i64 * step_us)).is_some() {
                    n += 1;
                }
                if n == 0 {
                    continue;
                }
                let first = out.nodes.len();
                let cur = t.at(now).expect("seen now");
                for k in (0..n).rev() {
                    let o = t
                        .at(now.saturating_sub(k as i64 * step_us))
                        .expect("covered");
                    push_bounded(
                        &mut out.nodes,
                        NodeState {
                            tau: k as u32,
                            x: o.x,
                            y: o.y,
                            vx: o.vx,
                            vy: o.vy,
                            yaw: o.yaw,
                        },
                        "agent nodes",
                    )?;
                }
                // Finite-difference velocities: backward differences, a forward one at the oldest step.
                if n > 1 {
                    let nodes = &mut out.nodes[first..first + n];
                    for i in (0..n).rev() {
                        let (a, b) = if i == 0 { (0, 1) } else { (i - 1, i) };
                        let (vx, vy) = (
                            (nodes[b].x - nodes[a].x) / dt,
                            (nodes[b].y - nodes[a].y) / dt,
                        );
                        nodes[i].vx = vx;
                        nodes[i].vy = vy;
                    }
                }
                push_bounded(
                    &mut out.agents,
                    SampledAgent {
                        id,
                        ty,
                        first,
                        n,
                        length: cur.length,
                        width: cur.width,
                    },
                    "agents",
                )?;
            }
        }
        Ok(())
    }
}
