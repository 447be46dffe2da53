//! The graph of one frame (docs/model.md section 3, D4-D9), built into buffers allocated once.
//!
//! Order of work in [`GraphBuilder::build`]: sample the history onto the time grid; choose the agents (at most the
//! capacity per type: the nearest to the scene origin, ties by id; then ordered by id); scene origin = midpoint of
//! the bounding box of the current positions; map nodes = segments whose node lies in the crop square (ascending
//! segment index = lanelet id, then index along the lanelet); then every relation of the configuration; anchors;
//! patches. Same frames in, same graph out, bit for bit, whatever order the agents were listed in.
//!
//! The scene's extent: when every agent fits in one crop around the midpoint of their bounding box, all of them
//! are in the scene. Otherwise the scene holds the agents within half a crop (per axis) of a robust centre (the
//! focus when the caller set one, else the per-axis median of the current positions, lower median for an even
//! count) and the rest are left out, counted in [`BuildReport::outside_crop`]: a far ghost detection or one
//! stray track no longer moves the crop off the traffic (which left every other agent without map context).

use std::time::Instant;

use trajgraph_core::config::ModelConfig;
use trajgraph_core::model::Capacity;
use trajgraph_core::schema::{NodeType, RelKind};

use super::anchors::{AnchorTable, Anchors as AnchorState};
use super::history::{FrameReport, History, HistoryOptions, Sampled, SampledAgent};
use super::mapgraph::{MapGraph, NONE};
use super::node::{geom, NodeRef};
use super::ssg::Ssg;
use super::{push_bounded, AgentState, Frame, SceneError};
use crate::config::ConfigFile;
use crate::graph::{Anchors, EdgeList, Graph};
use crate::map::compiled::CompiledMap;
use crate::map::raster::{render_patch, PatchScratch, PatchSpec};

/// Sizes and policies of a builder.
#[derive(Clone, Copy, Debug)]
pub struct BuilderOptions {
    /// Most agents per type (rb, nrb) in one graph.
    pub agents: [usize; 2],
    /// Most map nodes in one graph.
    pub map_nodes: usize,
    pub history: HistoryOptions,
    /// Most lanelet matches kept per agent node (the most probable).
    pub max_matches: usize,
    /// Most points of one anchor polyline.
    pub anchor_points: usize,
    /// Render every agent node's map patch into the graph (MA variant). Off for a caller that renders and
    /// encodes only the patches it has not seen (`crate::predictor`), from [`GraphBuilder::nodes`].
    pub render_patches: bool,
}

impl Default for BuilderOptions {
    fn default() -> Self {
        BuilderOptions {
            agents: [64, 64],
            map_nodes: 4096,
            history: HistoryOptions::default(),
            max_matches: 4,
            anchor_points: 1024,
            render_patches: true,
        }
    }
}

/// Seconds spent in each part of the last build.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct BuildTimings {
    pub history: f64,
    pub map: f64,
    pub agent_edges: f64,
    pub social: f64,
    pub anchors: f64,
    pub patches: f64,
}

impl BuildTimings {
    pub const NAMES: [&'static str; 6] = [
        "history",
        "map",
        "agent_edges",
        "social",
        "anchors",
        "patches",
    ];

    pub fn values(&self) -> [f64; 6] {
        [
            self.history,
            self.map,
            self.agent_edges,
            self.social,
            self.anchors,
            self.patches,
        ]
    }

    pub fn total(&self) -> f64 {
        self.values().iter().sum()
    }
}

/// What the last build contains.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct BuildReport {
    /// Agents left out because a type had more than the capacity.
    pub dropped_agents: usize,
    /// Agents left out because they are outside the scene's crop (module docs: the scene's extent); not counted
    /// in `dropped_agents`.
    pub outside_crop: usize,
    pub agents: [usize; 2],
    pub map_nodes: usize,
}

/// Builds graphs from frames and a map (see the module docs).
pub struct GraphBuilder {
    cfg: ModelConfig,
    map: CompiledMap,
    mg: MapGraph,
    opts: BuilderOptions,
    cap: Capacity,
    history: History,
    sampled: Sampled,
    /// Indices into `sampled.agents` of the chosen agents, per type, by id.
    chosen: [Vec<usize>; 2],
    order: Vec<(f64, i64, usize)>,
    /// Global segment -> local map node, or NONE.
    local: Vec<u32>,
    crop: Vec<u32>,
    near: Vec<u32>,
    ranked: Vec<(f64, u32)>,
    nodes: Vec<NodeRef>,
    graph: Graph,
    origin: [f64; 2],
    ssg: Ssg,
    anchors: AnchorState,
    patch: PatchScratch,
    /// The four social relations' indices (rb-rb, rb-nrb, nrb-rb, nrb-nrb in canonical order).
    social: Option<[usize; 4]>,
    timings: BuildTimings,
    report: BuildReport,
    /// Over capacity, keep the agents nearest to this point (map frame); `None`: the centre of all agents.
    focus: Option<[f64; 2]>,
}

fn reserve_edges(cfg: &ModelConfig, cap: &Capacity) -> Vec<EdgeList> {
    cfg.relations()
        .enumerate()
        .map(|(i, r)| {
            let n = cap.edges[i] as usize;
            EdgeList {
                src: Vec::with_capacity(n),
                dst: Vec::with_capacity(n),
                attr: Vec::with_capacity(n * r.edge_dim()),
                dim: r.edge_dim(),
            }
        })
        .collect()
}

impl GraphBuilder {
    /// A builder for `map` and the configuration `cfg`; everything is allocated here. The anchor table is the
    /// map's stored one (`map compile`) when its settings are the configuration's; otherwise it is built now
    /// (seconds to minutes on a large map: a car uses a compiled pack).
    pub fn new(
        mut map: CompiledMap,
        cfg: &ConfigFile,
        opts: BuilderOptions,
    ) -> Result<GraphBuilder, SceneError> {
        let c = cfg.config;
        let mg = MapGraph::new(&map, c.map_dilations as usize);
        let stored = std::mem::take(&mut map.anchors);
        let table = match c.anchors {
            false => AnchorTable::default(),
            true if stored.matches(&c.graph.anchors) => stored,
            true => AnchorTable::build(&map, &c.graph.anchors, 2),
        };
        Self::with_anchor_table(map, mg, table, cfg, opts)
    }

    /// As [`GraphBuilder::new`], with derived tables made before (to share them between builders or tests).
    pub fn with_anchor_table(
        map: CompiledMap,
        mg: MapGraph,
        table: AnchorTable,
        cfg: &ConfigFile,
        opts: BuilderOptions,
    ) -> Result<GraphBuilder, SceneError> {
        let c = cfg.config;
        let steps = c.history_steps as usize;
        let [na_rb, na_nrb] = opts.agents;
        let nm = opts.map_nodes;
        let fanout = mg.max_fanout.first().copied().unwrap_or(1).max(1);
        let mut cap = Capacity::for_scene(
            &c,
            [na_rb as u32, na_nrb as u32],
            nm as u32,
            fanout,
            table.max_segments().min(nm) as u32,
        );
        // The map relations' exact worst case from the map: each crop segment has at most max_fanout[i] i-th
        // successors.
        for (i, r) in c.relations().enumerate() {
            match r.kind {
                RelKind::MapSuc(k) | RelKind::MapPre(k) => {
                    cap.edges[i] = (nm as u64 * u64::from(mg.max_fanout[k as usize - 1]))
                        .min(u64::from(u32::MAX)) as u32
                }
                RelKind::Left | RelKind::Right => cap.edges[i] = nm as u32,
                _ => {}
            }
        }
        // What these options make the engine's arena and this builder's graph reserve, worked out before anything
        // is allocated (the plan's sizes are sums of products of u32 capacities: no overflow in u64); over the
        // bound, a typed error instead of an allocation the host cannot meet.
        let plan = trajgraph_core::model::Plan::new(&c, &cap);
        let edges: u64 = cap.edges.iter().map(|&e| u64::from(e) * 8).sum();
        let reserved = (trajgraph_core::model::footprint::Footprint::new(&c, &plan).bytes() as u64)
            .saturating_add(edges)
            .saturating_add(History::reserved_bytes(&opts.history));
        if reserved > super::MAX_RESERVED_BYTES {
            return Err(SceneError::TooLarge {
                what: "the graph, the track history and the engine arena for these capacities",
                bytes: reserved,
            });
        }
        let agent_nodes = |t: usize| opts.agents[t] * steps;
        let patch_bytes = if c.map_ae {
            (c.map_encoder.channels * c.map_encoder.patch_px * c.map_encoder.patch_px / 8) as usize
        } else {
            0
        };
        let nodes = |t: usize| crate::graph::AgentNodes {
            x: Vec::with_capacity(agent_nodes(t)),
            tau: Vec::with_capacity(agent_nodes(t)),
            agent: Vec::with_capacity(agent_nodes(t)),
            cur: Vec::with_capacity(opts.agents[t]),
            track_id: Vec::with_capacity(opts.agents[t]),
            patches: c.map_ae.then(|| {
                Vec::with_capacity(if opts.render_patches {
                    agent_nodes(t) * patch_bytes
                } else {
                    0
                })
            }),
            gt: None,
        };
        let k = c.num_modes as usize;
        let graph = Graph {
            rb: nodes(0),
            nrb: nodes(1),
            m: Vec::with_capacity(nm),
            edges: reserve_edges(&c, &cap),
            anchors: c.anchors.then(|| Anchors {
                mask: Vec::with_capacity(na_rb * k),
                ptr: Vec::with_capacity(na_rb * k + 1),
                xy: Vec::with_capacity(na_rb * k * opts.anchor_points),
            }),
            origin: None,
            metadata: Default::default(),
        };
        let tracked = opts.history.max_tracks;
        let total_nodes = (na_rb + na_nrb) * steps;
        Ok(GraphBuilder {
            cfg: c,
            ssg: Ssg::new(&map, &mg, &c, na_rb + na_nrb, opts.max_matches),
            anchors: AnchorState::new(&map, table, &c, na_rb, opts.max_matches),
            local: vec![NONE; map.segment.len()],
            mg,
            map,
            opts,
            cap,
            history: History::new(cfg.classes.clone(), opts.history),
            sampled: Sampled::with_capacity(tracked, steps),
            chosen: [Vec::with_capacity(tracked), Vec::with_capacity(tracked)],
            order: Vec::with_capacity(tracked),
            crop: Vec::with_capacity(nm),
            near: Vec::with_capacity(4096),
            ranked: Vec::with_capacity(4096),
            nodes: Vec::with_capacity(total_nodes),
            graph,
            origin: [0.0; 2],
            patch: PatchScratch::with_capacity(4096),
            social: {
                let v: Vec<usize> = (0..c.num_relations())
                    .filter(|&i| matches!(c.relation(i).kind, RelKind::Social { .. }))
                    .collect();
                (v.len() == 4).then(|| [v[0], v[1], v[2], v[3]])
            },
            timings: BuildTimings::default(),
            report: BuildReport::default(),
            focus: None,
        })
    }

    pub fn config(&self) -> &ModelConfig {
        &self.cfg
    }

    pub fn map(&self) -> &CompiledMap {
        &self.map
    }

    pub fn map_graph(&self) -> &MapGraph {
        &self.mg
    }

    pub fn anchor_table(&self) -> &AnchorTable {
        self.anchors.table()
    }

    /// The capacity the graphs respect; size the engine with it.
    pub fn capacity(&self) -> Capacity {
        self.cap
    }

    pub fn history(&self) -> &History {
        &self.history
    }

    pub fn timings(&self) -> &BuildTimings {
        &self.timings
    }

    pub fn report(&self) -> &BuildReport {
        &self.report
    }

    /// The agent nodes of the last graph: rb nodes, then nrb nodes, in graph order.
    pub fn nodes(&self) -> &[NodeRef] {
        &self.nodes
    }

    /// The last graph built.
    pub fn graph(&self) -> &Graph {
        &self.graph
    }

    /// Scene origin of the last graph (map = scene + origin).
    pub fn origin(&self) -> [f64; 2] {
        self.origin
    }

    /// Anchor polylines and matches of the last graph, per rb agent.
    pub fn anchors(&self) -> &AnchorState {
        &self.anchors
    }

    /// The time of the last built graph (the latest frame), microseconds.
    pub fn time_us(&self) -> i64 {
        self.sampled.timestamp_us
    }

    /// Over capacity, keep the agents nearest to `focus` (the ego vehicle's position, map frame) rather than
    /// nearest to the centre of all agents.
    pub fn set_focus(&mut self, focus: Option<[f64; 2]>) {
        self.focus = focus;
    }

    /// Forgets the history (a new drive; the map tables stay).
    pub fn reset(&mut self) {
        self.history.clear();
    }

    /// Adds a frame to the history (the policy: [`super::history`]).
    pub fn push(&mut self, frame: &Frame<'_>) -> Result<FrameReport, SceneError> {
        self.push_with(frame.timestamp_us, frame.agents.len(), |i| frame.agents[i])
    }

    /// [`GraphBuilder::push`] over `n` agents given by `agent(i)` ([`super::history::History::push_with`]).
    pub fn push_with<'a>(
        &mut self,
        timestamp_us: i64,
        n: usize,
        agent: impl Fn(usize) -> AgentState<'a>,
    ) -> Result<FrameReport, SceneError> {
        let span = (self.cfg.history_steps as i64 - 1) * self.step_us();
        let map = &self.map;
        self.history
            .push_with(timestamp_us, n, agent, span, self.focus, |p| {
                map.has_segment_within(p, super::history::OFF_MAP_M)
            })
    }

    fn step_us(&self) -> i64 {
        (f64::from(self.cfg.step_s) * 1e6).round() as i64
    }

    /// Builds the graph of the latest frame.
    pub fn build(&mut self) -> Result<&Graph, SceneError> {
        let t0 = Instant::now();
        let steps = self.cfg.history_steps as usize;
        self.history
            .sample(self.step_us(), steps, &mut self.sampled)?;
        self.choose_agents()?;
        let t1 = Instant::now();
        self.timings.history = (t1 - t0).as_secs_f64();
        self.map_nodes()?;
        let t2 = Instant::now();
        self.timings.map = (t2 - t1).as_secs_f64();
        self.agent_nodes_and_edges()?;
        let t3 = Instant::now();
        self.timings.agent_edges = (t3 - t2).as_secs_f64();
        self.social_edges()?;
        let t4 = Instant::now();
        self.timings.social = (t4 - t3).as_secs_f64();
        self.anchor_edges()?;
        let t5 = Instant::now();
        self.timings.anchors = (t5 - t4).as_secs_f64();
        self.patches()?;
        self.timings.patches = t5.elapsed().as_secs_f64();
        self.graph.origin = Some(self.origin);
        Ok(&self.graph)
    }

    /// Picks at most the capacity per type (nearest to the focus, or to the centre of all agents), ordered by id;
    /// sets the origin.
    fn choose_agents(&mut self) -> Result<(), SceneError> {
        let s = &self.sampled;
        if s.agents.is_empty() {
            return Err(SceneError::NoAgents {
                timestamp_us: s.timestamp_us,
            });
        }
        let cur = |a: &SampledAgent| s.nodes[a.first + a.n - 1];
        let bbox_mid = |it: &mut dyn Iterator<Item = &SampledAgent>| -> [f64; 2] {
            let mut b = [
                f64::INFINITY,
                f64::INFINITY,
                f64::NEG_INFINITY,
                f64::NEG_INFINITY,
            ];
            for a in it {
                let n = cur(a);
                b = [b[0].min(n.x), b[1].min(n.y), b[2].max(n.x), b[3].max(n.y)];
            }
            [(b[0] + b[2]) * 0.5, (b[1] + b[3]) * 0.5]
        };
        // The scene's extent: all agents when they fit in one crop (the common case, and the frames the models
        // were trained on); otherwise only those within half a crop of a robust centre (the focus, else the
        // per-axis median of the current positions), so that one far detection (a ghost, a stray track) cannot
        // move the crop off the traffic and blind every other agent.
        let half = self.cfg.graph.crop_m * 0.5;
        let all_box = bbox_mid(&mut s.agents.iter());
        let fits = s.agents.iter().all(|a| {
            let n = cur(a);
            (n.x - all_box[0]).abs() <= half && (n.y - all_box[1]).abs() <= half
        });
        let keep = if fits {
            None
        } else {
            Some(self.focus.unwrap_or_else(|| {
                let median = |axis: usize, v: &mut Vec<(f64, i64, usize)>| {
                    v.clear();
                    v.extend(s.agents.iter().map(|a| {
                        let n = cur(a);
                        (if axis == 0 { n.x } else { n.y }, a.id, 0)
                    }));
                    v.sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
                    v[(v.len() - 1) / 2].0
                };
                [median(0, &mut self.order), median(1, &mut self.order)]
            }))
        };
        let inside = |a: &SampledAgent| {
            keep.is_none_or(|c| {
                let n = cur(a);
                (n.x - c[0]).abs() <= half && (n.y - c[1]).abs() <= half
            })
        };
        self.report.outside_crop = s.agents.iter().filter(|a| !inside(a)).count();
        if self.report.outside_crop == s.agents.len() {
            // The focus is away from every agent: nothing to forecast around it.
            return Err(SceneError::NoAgents {
                timestamp_us: s.timestamp_us,
            });
        }
        let centre = bbox_mid(&mut s.agents.iter().filter(|a| inside(a)));
        let all = self.focus.unwrap_or(centre);
        self.report.dropped_agents = 0;
        for (t, ty) in NodeType::AGENTS.iter().enumerate() {
            self.order.clear();
            for (i, a) in s
                .agents
                .iter()
                .enumerate()
                .filter(|(_, a)| a.ty == *ty && inside(a))
            {
                let n = cur(a);
                self.order
                    .push((libm::hypot(n.x - all[0], n.y - all[1]), a.id, i));
            }
            let limit = self.opts.agents[t];
            if self.order.len() > limit {
                self.report.dropped_agents += self.order.len() - limit;
                self.order
                    .sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
                self.order.truncate(limit);
            }
            self.order.sort_unstable_by_key(|e| e.1);
            self.chosen[t].clear();
            for &(_, _, i) in &self.order {
                self.chosen[t].push(i);
            }
        }
        self.origin = if self.report.dropped_agents == 0 {
            centre
        } else {
            let chosen = &self.chosen;
            bbox_mid(&mut chosen.iter().flatten().map(|&i| &s.agents[i]))
        };
        self.report.agents = [self.chosen[0].len(), self.chosen[1].len()];
        Ok(())
    }

    fn scene(&self, p: [f64; 2]) -> [f64; 2] {
        [p[0] - self.origin[0], p[1] - self.origin[1]]
    }

    /// Map nodes in the crop and the map relations among them.
    fn map_nodes(&mut self) -> Result<(), SceneError> {
        for &s in &self.crop {
            self.local[s as usize] = NONE;
        }
        self.crop.clear();
        let half = self.cfg.graph.crop_m * 0.5;
        let (o, g) = (self.origin, &self.map.segment_grid);
        if !self.map.segment.is_empty() {
            let (x0, y0) = g.cell_of(o[0] - half, o[1] - half);
            let (x1, y1) = g.cell_of(o[0] + half, o[1] + half);
            for cy in y0..=y1 {
                for cx in x0..=x1 {
                    let cell = cy * g.nx + cx;
                    for &i in &g.items[g.ptr[cell] as usize..g.ptr[cell + 1] as usize] {
                        let p = self.map.segment[i as usize];
                        if (p[0] - o[0]).abs() <= half && (p[1] - o[1]).abs() <= half {
                            push_bounded(&mut self.crop, i as u32, "map nodes in the crop")?;
                        }
                    }
                }
            }
        }
        self.crop.sort_unstable();
        self.report.map_nodes = self.crop.len();
        self.graph.m.clear();
        for (k, &s) in self.crop.iter().enumerate() {
            self.local[s as usize] = k as u32;
            let p = self.map.segment[s as usize];
            let q = self.scene([p[0], p[1]]);
            self.graph
                .m
                .push([q[0] as f32, q[1] as f32, p[2] as f32, p[3] as f32]);
        }
        for e in &mut self.graph.edges {
            e.src.clear();
            e.dst.clear();
            e.attr.clear();
        }
        let pos = |me: &Self, s: u32| -> [f64; 2] {
            let p = me.map.segment[s as usize];
            me.scene([p[0], p[1]])
        };
        for ri in 0..self.cfg.num_relations() {
            let r = self.cfg.relation(ri);
            let mut e = std::mem::take(&mut self.graph.edges[ri]);
            let res = (|| -> Result<(), SceneError> {
                match r.kind {
                    RelKind::MapSuc(k) | RelKind::MapPre(k) => {
                        let table = &self.mg.succ[k as usize - 1];
                        for &s in &self.crop {
                            for &t in table.row(s as usize) {
                                let lt = self.local[t as usize];
                                if lt == NONE {
                                    continue;
                                }
                                let ls = self.local[s as usize];
                                let (a, b) = if matches!(r.kind, RelKind::MapSuc(_)) {
                                    (s, t)
                                } else {
                                    (t, s)
                                };
                                let (la, lb) = if matches!(r.kind, RelKind::MapSuc(_)) {
                                    (ls, lt)
                                } else {
                                    (lt, ls)
                                };
                                geom(
                                    &mut e,
                                    la,
                                    lb,
                                    pos(self, a),
                                    pos(self, b),
                                    "map successor edges",
                                )?;
                            }
                        }
                    }
                    RelKind::Left | RelKind::Right => {
                        let table = if r.kind == RelKind::Left {
                            &self.mg.left
                        } else {
                            &self.mg.right
                        };
                        for &s in &self.crop {
                            let t = table[s as usize];
                            if t != NONE && self.local[t as usize] != NONE {
                                geom(
                                    &mut e,
                                    self.local[s as usize],
                                    self.local[t as usize],
                                    pos(self, s),
                                    pos(self, t),
                                    "left/right edges",
                                )?;
                            }
                        }
                    }
                    _ => {}
                }
                Ok(())
            })();
            self.graph.edges[ri] = e;
            res?;
        }
        Ok(())
    }

    /// Agent nodes, temporal, merge, drives-on and traffic-info edges.
    fn agent_nodes_and_edges(&mut self) -> Result<(), SceneError> {
        let min_speed = self.cfg.graph.heading_min_speed_mps;
        self.nodes.clear();
        for (t, ty) in NodeType::AGENTS.iter().enumerate() {
            let g = if t == 0 {
                &mut self.graph.rb
            } else {
                &mut self.graph.nrb
            };
            g.x.clear();
            g.tau.clear();
            g.agent.clear();
            g.cur.clear();
            g.track_id.clear();
            for (ai, &i) in self.chosen[t].iter().enumerate() {
                let a = self.sampled.agents[i];
                for k in 0..a.n {
                    let n = self.sampled.nodes[a.first + k];
                    let q = [n.x - self.origin[0], n.y - self.origin[1]];
                    let index = g.x.len() as u32;
                    push_bounded(
                        &mut g.x,
                        [q[0] as f32, q[1] as f32, n.vx as f32, n.vy as f32],
                        "agent nodes",
                    )?;
                    g.tau.push(n.tau);
                    g.agent.push(ai as u32);
                    let heading = if libm::hypot(n.vx, n.vy) > min_speed {
                        libm::atan2(n.vy, n.vx)
                    } else {
                        n.yaw
                    };
                    push_bounded(
                        &mut self.nodes,
                        NodeRef {
                            ty: *ty,
                            index,
                            agent: ai as u32,
                            state: n,
                            heading,
                            length: a.length,
                            width: a.width,
                        },
                        "agent nodes",
                    )?;
                }
                g.cur.push(g.x.len() as u32 - 1);
                g.track_id.push(a.id);
            }
        }
        let cfg = self.cfg;
        for ri in 0..cfg.num_relations() {
            let r = cfg.relation(ri);
            let mut e = std::mem::take(&mut self.graph.edges[ri]);
            let res = (|| -> Result<(), SceneError> {
                match r.kind {
                    RelKind::Suc | RelKind::Pre | RelKind::Merge => {
                        let g = self.graph.agents(r.src);
                        for i in 0..g.num_nodes() {
                            let (s, d) = match r.kind {
                                RelKind::Suc
                                    if i + 1 < g.num_nodes() && g.agent[i + 1] == g.agent[i] =>
                                {
                                    (i, i + 1)
                                }
                                RelKind::Pre
                                    if i + 1 < g.num_nodes() && g.agent[i + 1] == g.agent[i] =>
                                {
                                    (i + 1, i)
                                }
                                RelKind::Merge => (i, g.cur[g.agent[i] as usize] as usize),
                                _ => continue,
                            };
                            let (ps, pd) = (self.node_pos(r.src, s), self.node_pos(r.dst, d));
                            geom(
                                &mut e,
                                s as u32,
                                d as u32,
                                ps,
                                pd,
                                "temporal and merge edges",
                            )?;
                        }
                    }
                    RelKind::DrivesOn | RelKind::TrafficInfo => {
                        let agent_ty = if r.kind == RelKind::DrivesOn {
                            r.src
                        } else {
                            r.dst
                        };
                        let (radius, max, heading_test) = if r.kind == RelKind::DrivesOn {
                            let d = cfg.graph.drives_on;
                            (
                                d.radius_m,
                                d.max_edges as usize,
                                (agent_ty == NodeType::Rb)
                                    .then(|| d.max_heading_diff_deg.to_radians()),
                            )
                        } else {
                            (
                                cfg.graph.traffic_info.radius_m,
                                cfg.graph.traffic_info.max_edges as usize,
                                None,
                            )
                        };
                        for ni in 0..self.nodes.len() {
                            let n = self.nodes[ni];
                            if n.ty != agent_ty {
                                continue;
                            }
                            let p = [n.state.x, n.state.y];
                            self.map.segments_within(p, radius, &mut self.near);
                            self.ranked.clear();
                            for &s in &self.near {
                                if self.local[s as usize] == NONE {
                                    continue;
                                }
                                let seg = self.map.segment[s as usize];
                                if let Some(max_diff) = heading_test {
                                    if super::angle_diff(libm::atan2(seg[3], seg[2]), n.heading)
                                        .abs()
                                        > max_diff
                                    {
                                        continue;
                                    }
                                }
                                self.ranked
                                    .push((libm::hypot(seg[0] - p[0], seg[1] - p[1]), s));
                            }
                            self.ranked
                                .sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
                            for &(_, s) in self.ranked.iter().take(max) {
                                let (ls, ps) = (
                                    self.local[s as usize],
                                    self.scene([
                                        self.map.segment[s as usize][0],
                                        self.map.segment[s as usize][1],
                                    ]),
                                );
                                let pa = self.scene(p);
                                if r.kind == RelKind::DrivesOn {
                                    geom(&mut e, n.index, ls, pa, ps, "drives-on edges")?;
                                } else {
                                    geom(&mut e, ls, n.index, ps, pa, "traffic-info edges")?;
                                }
                            }
                        }
                    }
                    _ => {}
                }
                Ok(())
            })();
            self.graph.edges[ri] = e;
            res?;
        }
        Ok(())
    }

    /// Scene position of agent node `i` of type `ty`, from the f64 state (so edge features are rounded once).
    fn node_pos(&self, ty: NodeType, i: usize) -> [f64; 2] {
        // `nodes` holds the rb nodes, then the nrb nodes, each in graph order.
        let first = if ty == NodeType::Rb {
            0
        } else {
            self.graph.rb.num_nodes()
        };
        let n = &self.nodes[first + i];
        debug_assert!(n.index as usize == i && n.ty == ty);
        self.scene([n.state.x, n.state.y])
    }

    fn social_edges(&mut self) -> Result<(), SceneError> {
        let cfg = self.cfg;
        let Some(rels) = self.social else {
            return Ok(());
        };
        let mut lists = [
            std::mem::take(&mut self.graph.edges[rels[0]]),
            std::mem::take(&mut self.graph.edges[rels[1]]),
            std::mem::take(&mut self.graph.edges[rels[2]]),
            std::mem::take(&mut self.graph.edges[rels[3]]),
        ];
        let slot = |src: NodeType, dst: NodeType| -> usize {
            rels.iter()
                .position(|&i| cfg.relation(i).src == src && cfg.relation(i).dst == dst)
                .expect("every type pair")
        };
        let slots = [
            [
                slot(NodeType::Rb, NodeType::Rb),
                slot(NodeType::Rb, NodeType::Nrb),
            ],
            [
                slot(NodeType::Nrb, NodeType::Rb),
                slot(NodeType::Nrb, NodeType::Nrb),
            ],
        ];
        let res = match cfg.social {
            trajgraph_core::config::Social::Ssg => self.ssg.build(
                &self.map,
                &self.mg,
                &self.nodes,
                self.origin,
                &mut lists,
                &slots,
            ),
            trajgraph_core::config::Social::Full => {
                full_social(&self.nodes, self.origin, &mut lists, &slots)
            }
        };
        for (k, &i) in rels.iter().enumerate() {
            self.graph.edges[i] = std::mem::take(&mut lists[k]);
        }
        res
    }

    fn anchor_edges(&mut self) -> Result<(), SceneError> {
        if !self.cfg.anchors {
            return Ok(());
        }
        let range = self.cfg.anchor_relations();
        let graph = &mut self.graph;
        let anchors = graph.anchors.as_mut().expect("anchor variant");
        self.anchors.build(
            &self.map,
            &self.mg,
            &self.nodes,
            &self.local,
            self.origin,
            &mut graph.edges[range],
            anchors,
        )
    }

    fn patches(&mut self) -> Result<(), SceneError> {
        if !self.cfg.map_ae {
            return Ok(());
        }
        if !self.opts.render_patches {
            for g in [&mut self.graph.rb, &mut self.graph.nrb] {
                g.patches.as_mut().expect("MA variant").clear();
            }
            return Ok(());
        }
        let me = &self.cfg.map_encoder;
        let spec = PatchSpec {
            px: me.patch_px as usize,
            size_m: f64::from(me.patch_m),
            channels: me.channels as usize,
        };
        let bytes = spec.channels * spec.px * spec.px / 8;
        let prims = self.map.primitives();
        for t in 0..2 {
            let g = if t == 0 {
                &mut self.graph.rb
            } else {
                &mut self.graph.nrb
            };
            let out = g.patches.as_mut().expect("MA variant");
            out.clear();
            let n = g.x.len();
            if n * bytes > out.capacity() {
                return Err(SceneError::Capacity {
                    what: "patch bytes",
                    needed: n * bytes,
                    capacity: out.capacity(),
                });
            }
            out.resize(n * bytes, 0);
        }
        for ni in 0..self.nodes.len() {
            let n = self.nodes[ni];
            let g = if n.ty == NodeType::Rb {
                &mut self.graph.rb
            } else {
                &mut self.graph.nrb
            };
            let out = g.patches.as_mut().expect("MA variant");
            let i = n.index as usize;
            render_patch(
                &prims,
                &spec,
                [n.state.x, n.state.y],
                n.heading,
                &mut out[i * bytes..(i + 1) * bytes],
                &mut self.patch,
            );
        }
        Ok(())
    }
}

/// HG variant: every ordered pair of distinct agents at the same tau, default geometric features.
fn full_social(
    nodes: &[NodeRef],
    origin: [f64; 2],
    lists: &mut [EdgeList; 4],
    slots: &[[usize; 2]; 2],
) -> Result<(), SceneError> {
    for a in nodes {
        for b in nodes {
            if a.state.tau != b.state.tau || (a.ty == b.ty && a.agent == b.agent) {
                continue;
            }
            let e = &mut lists[slots[a.ty.index()][b.ty.index()]];
            let pa = [a.state.x - origin[0], a.state.y - origin[1]];
            let pb = [b.state.x - origin[0], b.state.y - origin[1]];
            geom(e, a.index, b.index, pa, pb, "social edges")?;
        }
    }
    Ok(())
}
