//! The history buffer: what the model needs of every track (MODEL.md section 1: the current step and up to four
//! past steps at 0.5 s), kept across frames and resampled onto the model's time grid.
//!
//! Policy (docs/scene.md):
//! - Frames must be strictly newer than the previous one; otherwise the frame is refused and nothing changes.
//!   Frames may come at any rate (10 Hz, 2 Hz, irregular).
//! - Two agents with one id in a frame: the frame is refused.
//! - An agent with a non-finite value, a position more than 10^6 m from the map origin, a speed over 150 m/s, or
//!   a negative size is dropped from that frame (counted in [`FrameReport::invalid`]); the rest of the frame is
//!   used. Classes missing from the class table are not tracked ([`FrameReport::unknown_class`]).
//! - States at the grid times `now - tau * step` are interpolated linearly between the two observations around
//!   them (yaw along the shorter arc); there is no extrapolation, so a track seen for less than a step has one node.
//! - A gap longer than `max_gap_us` between two observations of a track starts the track afresh (the older
//!   observations are forgotten, so no interpolation spans the gap).
//! - Tracks not seen for `drop_after_us` are dropped. Observations older than the history span plus the gap
//!   limit are forgotten.
//! - When every slot is taken by a track seen in this frame, further new tracks are not tracked
//!   ([`FrameReport::untracked`]); otherwise a new track takes the slot of the track seen longest ago.
//!
//! Everything is allocated in [`History::new`]; pushing and sampling allocate nothing.

use trajgraph_core::schema::NodeType;

use super::{angle_diff, push_bounded, Frame, SceneError};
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

/// What happened to the agents of one frame.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct FrameReport {
    pub accepted: usize,
    pub unknown_class: usize,
    pub invalid: usize,
    pub untracked: usize,
}

/// One node of a sampled agent: the state `tau` steps before now.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct NodeState {
    pub tau: u32,
    pub x: f64,
    pub y: f64,
    /// Finite-difference velocity over the grid (MODEL.md section 2); the measured velocity for a single node.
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
    /// Scratch: ids of the frame being pushed, for the duplicate check.
    ids: Vec<i64>,
}

impl History {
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
            })
            .collect();
        History {
            opts,
            classes,
            tracks,
            index: Vec::with_capacity(opts.max_tracks),
            free: (0..opts.max_tracks).rev().collect(),
            last_us: None,
            ids: Vec::with_capacity(opts.max_tracks * 4),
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

    /// Adds a frame (see the module docs for the policy).
    pub fn push(
        &mut self,
        frame: &Frame<'_>,
        history_span_us: i64,
    ) -> Result<FrameReport, SceneError> {
        let now = frame.timestamp_us;
        if let Some(prev) = self.last_us {
            if now <= prev {
                return Err(SceneError::TimeNotIncreasing {
                    previous_us: prev,
                    got_us: now,
                });
            }
        }
        // Duplicate ids refuse the frame before anything changes.
        self.ids.clear();
        for a in frame.agents {
            if self.ids.len() == self.ids.capacity() {
                return Err(SceneError::Capacity {
                    what: "agents in one frame",
                    needed: frame.agents.len(),
                    capacity: self.ids.capacity(),
                });
            }
            self.ids.push(a.id);
        }
        self.ids.sort_unstable();
        if let Some(w) = self.ids.windows(2).find(|w| w[0] == w[1]) {
            return Err(SceneError::DuplicateId { id: w[0] });
        }
        self.last_us = Some(now);
        for &(_, s) in &self.index {
            self.tracks[s].current = false;
        }
        let mut report = FrameReport::default();
        let keep_from = now.saturating_sub(history_span_us.saturating_add(self.opts.max_gap_us));
        for a in frame.agents {
            let (Some(ty), Some(class)) = (
                self.classes.node_type(a.class),
                self.classes.index_of(a.class),
            ) else {
                report.unknown_class += 1;
                continue;
            };
            // Walkers and cyclists may come without heading or size: the velocity's direction and the default size.
            let (yaw, length, width) = if ty == NodeType::Nrb {
                (
                    if a.yaw.is_nan() {
                        if a.vx.hypot(a.vy) > 0.0 {
                            a.vy.atan2(a.vx)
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
                || a.vx.hypot(a.vy) > 150.0
                || length < 0.0
                || width < 0.0
            {
                report.invalid += 1;
                continue;
            }
            let slot = match self.index.binary_search_by_key(&a.id, |e| e.0) {
                Ok(i) => self.index[i].1,
                Err(_) => match self.take_slot() {
                    Some(s) => {
                        let t = &mut self.tracks[s];
                        t.id = a.id;
                        t.len = 0;
                        t.start = 0;
                        // `take_slot` may have removed an entry, so search again.
                        let at = self.index.binary_search_by_key(&a.id, |e| e.0).unwrap_err();
                        self.index.insert(at, (a.id, s));
                        s
                    }
                    None => {
                        report.untracked += 1;
                        continue;
                    }
                },
            };
            let t = &mut self.tracks[slot];
            if t.len > 0 && now - t.get(t.len - 1).t > self.opts.max_gap_us {
                t.len = 0;
                t.start = 0;
            }
            t.ty = ty;
            t.class = class;
            t.push(Obs {
                t: now,
                x: a.x,
                y: a.y,
                vx: a.vx,
                vy: a.vy,
                yaw,
                length,
                width,
            });
            t.last_seen = now;
            t.current = true;
            report.accepted += 1;
        }
        // Forget old observations and stale tracks.
        let mut i = 0;
        while i < self.index.len() {
            let s = self.index[i].1;
            let t = &mut self.tracks[s];
            while t.len > 1 && t.get(1).t <= keep_from {
                t.pop_front();
            }
            if now - t.last_seen > self.opts.drop_after_us {
                t.len = 0;
                self.free.push(s);
                self.index.remove(i);
            } else {
                i += 1;
            }
        }
        Ok(report)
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
                while n < steps && t.at(now - n as i64 * step_us).is_some() {
                    n += 1;
                }
                if n == 0 {
                    continue;
                }
                let first = out.nodes.len();
                let cur = t.at(now).expect("seen now");
                for k in (0..n).rev() {
                    let o = t.at(now - k as i64 * step_us).expect("covered");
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
