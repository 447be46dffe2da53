//! The semantic scene graph (docs/model.md section 3.1, D6, D7), per history step, between the agent nodes of that
//! step.
//!
//! 1. Projection identities: every agent node is matched to lanelets (Lanelet2's probabilistic matching with an
//!    empty hull, position variance `match_pos_var_m2`, von Mises `match_kappa`, within `match_max_dist_m`; one
//!    match per lanelet, the lower Mahalanobis distance of its two directions). Probabilities proportional to
//!    `1 / (mahalanobis^2 + match_eps)`, normalised per node; the `max_matches` most probable are kept.
//! 2. Road graph: the vehicle routing graph without its Conflicting edges; shortest paths by routing cost from
//!    every matched lanelet, up to `max_path_m`.
//! 3. For an ordered pair of identities (origin on A at arc length s_o, target on B at s_t):
//!    - same lanelet and direction: longitudinal, distance `s_t - s_o`, only if it is >= 0 (rear to front);
//!    - a path A -> B of successors only: longitudinal; with exactly one lane change (Left, Right, AdjacentLeft
//!      or AdjacentRight) and otherwise successors: lateral; other paths: no relation. Distance: walk the path
//!      from the origin (successor: the rest of the lanelet; lane change: project the point onto the neighbour's
//!      centre line and add the lateral offset), then add `s_t - s_current` (so a lateral target behind is
//!      negative; longitudinal distances are >= 0 by construction);
//!    - intersecting, when shorter than any path A -> B: a path A -> C and a path B -> D with C, D conflicting;
//!      the distance is the walk to C plus the arc length on C up to where the centre lines of C and D cross (the
//!      closest point when they do not). Invalid if the origin (on C itself) is past that point by more than half
//!      its length, or the target (on D itself) is past the crossing on D by more than half its length.
//! 4. Per ordered pair of agents the most probable relation (product of the identity probabilities; ties:
//!    smaller |distance|, then lower lanelet ids), as an edge `[onehot(lon, lat, int), distance, 0]`, plus its
//!    reverse `[onehot, -distance, 1]` from target to origin.
//!
//! All buffers are sized at construction; building allocates nothing.

use std::cmp::Reverse;
use std::collections::BinaryHeap;

use trajgraph_core::config::ModelConfig;

use super::mapgraph::{point_at, project, MapGraph, NONE};
use super::matching::{Match, MatchParams, Matcher};
use super::node::NodeRef;
use super::{push_bounded, SceneError};
use crate::graph::EdgeList;
use crate::map::compiled::CompiledMap;
use crate::map::geometry::P2;
use crate::map::routing::relation_from_code;
use crate::map::routing::Relation;

/// Relation type of an SSG edge (the one-hot order of the edge feature).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SsgRelation {
    Longitudinal = 0,
    Lateral = 1,
    Intersecting = 2,
}

/// One projection identity.
#[derive(Clone, Copy, Debug)]
struct Identity {
    node: usize,
    /// Position of the node among the nodes of its step.
    k: usize,
    vertex: u32,
    lanelet: u32,
    inverted: bool,
    s: f64,
    prob: f64,
    /// Index of this identity's source in the path results.
    source: usize,
}

/// A vertex reached from a source: (vertex, cost, predecessor vertex, relation code of the last step).
type Reached = (u32, f64, u32, u8);

/// The SSG builder state.
pub struct Ssg {
    params: MatchParams,
    eps: f64,
    max_path: f64,
    max_matches: usize,
    matcher: Matcher,
    matches: Vec<Match>,
    ids: Vec<Identity>,
    /// Per source vertex: its reached set, sorted by vertex, in `reached[ptr..]`.
    sources: Vec<(u32, usize, usize)>,
    reached: Vec<Reached>,
    dist: Vec<f64>,
    pred: Vec<(u32, u8)>,
    stamp: Vec<u32>,
    epoch: u32,
    heap: BinaryHeap<Reverse<(u64, u32)>>,
    touched: Vec<u32>,
    /// Conflicting partners of each vertex.
    conflicts_ptr: Vec<u32>,
    conflicts: Vec<u32>,
    /// Agent nodes of the current step.
    step: Vec<usize>,
    /// Best relation per ordered pair of the step's nodes, row-major `[origin k][target k]`:
    /// (relation, distance, prob, origin lanelet, target lanelet).
    best: Vec<Option<(SsgRelation, f64, f64, u32, u32)>>,
    path: Vec<(u32, u8)>,
}

impl Ssg {
    /// `max_agents`: most agents (of both types) in a graph.
    pub fn new(
        map: &CompiledMap,
        mg: &MapGraph,
        cfg: &ModelConfig,
        max_agents: usize,
        max_matches: usize,
    ) -> Ssg {
        let s = &cfg.graph.ssg;
        let nv = map.vertex.len();
        let mut conflicts_ptr = vec![0u32];
        let mut conflicts = Vec::new();
        for v in 0..nv {
            for e in &map.edge[map.edge_ptr[v] as usize..map.edge_ptr[v + 1] as usize] {
                if relation_from_code(e[1]) == Some(Relation::Conflicting) {
                    conflicts.push(e[0] as u32);
                }
            }
            conflicts_ptr.push(conflicts.len() as u32);
        }
        let _ = mg;
        let max_ids = max_agents * max_matches.max(1);
        Ssg {
            params: MatchParams {
                pos_var: s.match_pos_var_m2,
                kappa: s.match_kappa,
                max_dist: s.match_max_dist_m,
            },
            eps: s.match_eps,
            max_path: s.max_path_m,
            max_matches: max_matches.max(1),
            matcher: Matcher::new(map),
            matches: Vec::with_capacity(256),
            ids: Vec::with_capacity(max_ids),
            sources: Vec::with_capacity(max_ids),
            // Lanelets within `max_path_m` of one source: at most 1024 (a dense city grid has a few hundred).
            reached: Vec::with_capacity(max_ids * nv.min(1024)),
            dist: vec![0.0; nv],
            pred: vec![(NONE, 0); nv],
            stamp: vec![0; nv],
            epoch: 0,
            heap: BinaryHeap::with_capacity(map.edge.len() + nv + 1),
            touched: Vec::with_capacity(nv),
            conflicts_ptr,
            conflicts,
            step: Vec::with_capacity(max_agents),
            best: Vec::with_capacity(max_agents * max_agents),
            path: Vec::with_capacity(nv),
        }
    }

    /// Builds the SSG edges of every step into `lists` (rb->rb, ... by `slots[src][dst]`).
    pub fn build(
        &mut self,
        map: &CompiledMap,
        mg: &MapGraph,
        nodes: &[NodeRef],
        origin: [f64; 2],
        lists: &mut [EdgeList; 4],
        slots: &[[usize; 2]; 2],
    ) -> Result<(), SceneError> {
        let max_tau = nodes.iter().map(|n| n.state.tau).max();
        let Some(max_tau) = max_tau else {
            return Ok(());
        };
        for tau in 0..=max_tau {
            self.identities(map, mg, nodes, tau)?;
            self.paths(map)?;
            self.relations(map, mg, nodes)?;
            let m = self.step.len();
            for (idx, best) in self.best.iter().enumerate() {
                let Some((rel, d, _, _, _)) = *best else {
                    continue;
                };
                let (a, b) = (&nodes[self.step[idx / m]], &nodes[self.step[idx % m]]);
                let mut feat = [0f32; 5];
                feat[rel as usize] = 1.0;
                feat[3] = d as f32;
                let e = &mut lists[slots[a.ty.index()][b.ty.index()]];
                push_bounded(&mut e.src, a.index, "SSG edges")?;
                e.dst.push(b.index);
                e.attr.extend_from_slice(&feat);
                feat[3] = -d as f32;
                feat[4] = 1.0;
                let e = &mut lists[slots[b.ty.index()][a.ty.index()]];
                push_bounded(&mut e.src, b.index, "SSG edges")?;
                e.dst.push(a.index);
                e.attr.extend_from_slice(&feat);
            }
        }
        let _ = origin;
        Ok(())
    }

    fn identities(
        &mut self,
        map: &CompiledMap,
        mg: &MapGraph,
        nodes: &[NodeRef],
        tau: u32,
    ) -> Result<(), SceneError> {
        self.ids.clear();
        self.step.clear();
        for (ni, n) in nodes.iter().enumerate() {
            if n.state.tau != tau {
                continue;
            }
            let k = self.step.len();
            push_bounded(&mut self.step, ni, "agents in one step")?;
            self.matcher.probabilistic(
                map,
                mg,
                [n.state.x, n.state.y, n.state.yaw],
                &[],
                &self.params,
                &mut self.matches,
            );
            // One match per lanelet: the better direction.
            self.matches.sort_unstable_by(|a, b| {
                a.lanelet
                    .cmp(&b.lanelet)
                    .then(a.maha_sq.total_cmp(&b.maha_sq))
                    .then(a.inverted.cmp(&b.inverted))
            });
            self.matches.dedup_by_key(|m| m.lanelet);
            let total: f64 = self
                .matches
                .iter()
                .map(|m| 1.0 / (m.maha_sq + self.eps))
                .sum();
            // Most probable first (ties: lower lanelet index), keep `max_matches`.
            self.matches.sort_unstable_by(|a, b| {
                a.maha_sq
                    .total_cmp(&b.maha_sq)
                    .then(a.lanelet.cmp(&b.lanelet))
            });
            for m in self.matches.iter().take(self.max_matches) {
                let vertex = if m.inverted {
                    mg.vertex_inv[m.lanelet as usize]
                } else {
                    mg.vertex[m.lanelet as usize]
                };
                let (s, _) = arc_coordinates(
                    map,
                    mg,
                    m.lanelet as usize,
                    m.inverted,
                    [n.state.x, n.state.y],
                );
                push_bounded(
                    &mut self.ids,
                    Identity {
                        node: ni,
                        k,
                        vertex,
                        lanelet: m.lanelet,
                        inverted: m.inverted,
                        s,
                        prob: 1.0 / (m.maha_sq + self.eps) / total,
                        source: usize::MAX,
                    },
                    "SSG identities",
                )?;
            }
        }
        Ok(())
    }

    /// Bounded shortest paths from every distinct matched vertex.
    fn paths(&mut self, map: &CompiledMap) -> Result<(), SceneError> {
        self.sources.clear();
        self.reached.clear();
        for i in 0..self.ids.len() {
            let v = self.ids[i].vertex;
            if v == NONE {
                continue;
            }
            if let Some(k) = self.sources.iter().position(|s| s.0 == v) {
                self.ids[i].source = k;
                continue;
            }
            let start = self.reached.len();
            self.dijkstra(map, v)?;
            self.reached[start..].sort_unstable_by_key(|r| r.0);
            push_bounded(
                &mut self.sources,
                (v, start, self.reached.len()),
                "SSG path sources",
            )?;
            self.ids[i].source = self.sources.len() - 1;
        }
        Ok(())
    }

    fn dijkstra(&mut self, map: &CompiledMap, src: u32) -> Result<(), SceneError> {
        self.epoch = self.epoch.wrapping_add(1);
        if self.epoch == 0 {
            self.stamp.iter_mut().for_each(|s| *s = 0);
            self.epoch = 1;
        }
        self.heap.clear();
        self.touched.clear();
        let key = |c: f64| c.to_bits();
        self.stamp[src as usize] = self.epoch;
        self.dist[src as usize] = 0.0;
        self.pred[src as usize] = (NONE, 0);
        self.touched.push(src);
        self.heap.push(Reverse((key(0.0), src)));
        while let Some(Reverse((k, v))) = self.heap.pop() {
            let d = f64::from_bits(k);
            if d > self.dist[v as usize] {
                continue;
            }
            for ei in map.edge_ptr[v as usize] as usize..map.edge_ptr[v as usize + 1] as usize {
                let e = map.edge[ei];
                let rel = e[1] as u8;
                if relation_from_code(e[1]) == Some(Relation::Conflicting) {
                    continue;
                }
                let (u, nd) = (e[0] as u32, d + map.edge_cost[ei]);
                if nd > self.max_path {
                    continue;
                }
                let ui = u as usize;
                if self.stamp[ui] != self.epoch || nd < self.dist[ui] {
                    if self.stamp[ui] != self.epoch {
                        self.stamp[ui] = self.epoch;
                        self.touched.push(u);
                    }
                    self.dist[ui] = nd;
                    self.pred[ui] = (v, rel);
                    if self.heap.len() == self.heap.capacity() {
                        return Err(SceneError::Capacity {
                            what: "SSG path search",
                            needed: self.heap.len() + 1,
                            capacity: self.heap.capacity(),
                        });
                    }
                    self.heap.push(Reverse((key(nd), u)));
                }
            }
        }
        for &v in &self.touched {
            push_bounded(
                &mut self.reached,
                (
                    v,
                    self.dist[v as usize],
                    self.pred[v as usize].0,
                    self.pred[v as usize].1,
                ),
                "SSG reached lanelets",
            )?;
        }
        Ok(())
    }

    fn lookup(&self, source: usize, v: u32) -> Option<Reached> {
        let (_, a, b) = self.sources[source];
        let r = &self.reached[a..b];
        r.binary_search_by_key(&v, |x| x.0).ok().map(|i| r[i])
    }

    /// Steps of the path source -> v, from the source, into `self.path` as (vertex entered, relation code).
    fn trace(&mut self, source: usize, v: u32) {
        self.path.clear();
        let mut cur = v;
        while let Some(r) = self.lookup(source, cur) {
            if r.2 == NONE {
                break;
            }
            self.path.push((cur, r.3));
            cur = r.2;
        }
        self.path.reverse();
    }

    fn relations(
        &mut self,
        map: &CompiledMap,
        mg: &MapGraph,
        nodes: &[NodeRef],
    ) -> Result<(), SceneError> {
        let m = self.step.len();
        self.best.clear();
        if m * m > self.best.capacity() {
            return Err(SceneError::Capacity {
                what: "SSG agent pairs",
                needed: m * m,
                capacity: self.best.capacity(),
            });
        }
        self.best.resize(m * m, None);
        for oi in 0..self.ids.len() {
            for ti in 0..self.ids.len() {
                let (o, t) = (self.ids[oi], self.ids[ti]);
                if o.k == t.k {
                    continue;
                }
                let Some((rel, d)) = self.relation(map, mg, nodes, &o, &t) else {
                    continue;
                };
                let prob = o.prob * t.prob;
                let slot = &mut self.best[o.k * m + t.k];
                let better = match *slot {
                    None => true,
                    Some((_, bd, bp, bo, bt)) => {
                        prob > bp
                            || (prob == bp
                                && (d.abs() < bd.abs()
                                    || (d.abs() == bd.abs() && (o.lanelet, t.lanelet) < (bo, bt))))
                    }
                };
                if better {
                    *slot = Some((rel, d, prob, o.lanelet, t.lanelet));
                }
            }
        }
        Ok(())
    }

    fn relation(
        &mut self,
        map: &CompiledMap,
        mg: &MapGraph,
        nodes: &[NodeRef],
        o: &Identity,
        t: &Identity,
    ) -> Option<(SsgRelation, f64)> {
        if o.lanelet == t.lanelet && o.inverted == t.inverted {
            let d = t.s - o.s;
            return (d >= 0.0).then_some((SsgRelation::Longitudinal, d));
        }
        if o.vertex == NONE || t.vertex == NONE {
            return None;
        }
        let direct = self.lookup(o.source, t.vertex).map(|r| r.1);
        // The cheapest intersecting route: A -> C, B -> D, C and D conflicting.
        let mut inter: Option<(f64, u32, u32)> = None;
        let (_, a, b) = self.sources[o.source];
        for k in a..b {
            let (c, cost_c, _, _) = self.reached[k];
            for &dv in &self.conflicts[self.conflicts_ptr[c as usize] as usize
                ..self.conflicts_ptr[c as usize + 1] as usize]
            {
                if let Some(rd) = self.lookup(t.source, dv) {
                    let total = cost_c + rd.1;
                    if inter.is_none_or(|(best, bc, bd)| {
                        total < best || (total == best && (c, dv) < (bc, bd))
                    }) {
                        inter = Some((total, c, dv));
                    }
                }
            }
        }
        match (direct, inter) {
            (Some(dc), i) if i.is_none_or(|(ic, _, _)| dc <= ic) => {
                self.trace(o.source, t.vertex);
                let lateral = self.path.iter().filter(|s| is_lane_change(s.1)).count();
                let rel = match lateral {
                    0 => SsgRelation::Longitudinal,
                    1 => SsgRelation::Lateral,
                    _ => return None,
                };
                let (acc, s_cur) = self.walk(map, mg, o)?;
                let d = acc + t.s - s_cur;
                if rel == SsgRelation::Longitudinal && d < 0.0 {
                    return None;
                }
                Some((rel, d))
            }
            (_, Some((_, c, dv))) => {
                self.trace(o.source, c);
                let (acc, s_cur) = self.walk(map, mg, o)?;
                let (cl, ci) = (
                    map.vertex[c as usize][0] as usize,
                    map.vertex[c as usize][1] == 1,
                );
                let (dl, di) = (
                    map.vertex[dv as usize][0] as usize,
                    map.vertex[dv as usize][1] == 1,
                );
                let (s_c, s_d) = crossing(map, mg, cl, ci, dl, di);
                // Past the crossing by more than half the agent's length: no longer in conflict.
                if c == o.vertex && o.s - s_c > 0.5 * nodes[o.node].length {
                    return None;
                }
                if dv == t.vertex && t.s - s_d > 0.5 * nodes[t.node].length {
                    return None;
                }
                Some((SsgRelation::Intersecting, acc + s_c - s_cur))
            }
            _ => None,
        }
    }

    /// Walks `self.path` from the origin identity: (accumulated distance, arc length on the last lanelet).
    fn walk(&self, map: &CompiledMap, mg: &MapGraph, o: &Identity) -> Option<(f64, f64)> {
        let (mut l, mut inv, mut s) = (o.lanelet as usize, o.inverted, o.s);
        let mut acc = 0.0;
        for &(v, rel) in &self.path {
            let (nl, ninv) = (
                map.vertex[v as usize][0] as usize,
                map.vertex[v as usize][1] == 1,
            );
            if is_lane_change(rel) {
                let p = point_on(map, mg, l, inv, s);
                let (ns, lateral) = arc_coordinates(map, mg, nl, ninv, p);
                acc += lateral.abs();
                s = ns;
            } else {
                acc += map.lanelet_length[l] - s;
                s = 0.0;
            }
            (l, inv) = (nl, ninv);
        }
        Some((acc, s))
    }
}

fn is_lane_change(code: u8) -> bool {
    matches!(
        relation_from_code(i64::from(code)),
        Some(Relation::Left | Relation::Right | Relation::AdjacentLeft | Relation::AdjacentRight)
    )
}

/// Arc length and signed lateral offset of `p` on lanelet `l`'s centre line in the given direction.
pub(crate) fn arc_coordinates(
    map: &CompiledMap,
    mg: &MapGraph,
    l: usize,
    inverted: bool,
    p: P2,
) -> (f64, f64) {
    let (s, lat, _, _) = project(map.center(l), mg.center_s(l), p);
    if inverted {
        (map.lanelet_length[l] - s, -lat)
    } else {
        (s, lat)
    }
}

/// The point at arc length `s` of lanelet `l` in the given direction.
pub(crate) fn point_on(map: &CompiledMap, mg: &MapGraph, l: usize, inverted: bool, s: f64) -> P2 {
    let at = if inverted {
        map.lanelet_length[l] - s
    } else {
        s
    };
    point_at(map.center(l), mg.center_s(l), at).0
}

/// Where the centre lines of two lanelets cross: arc lengths on each (in their directions). The first crossing
/// along the first lanelet; if they do not cross, the closest pair of points (vertex to polyline).
pub(crate) fn crossing(
    map: &CompiledMap,
    mg: &MapGraph,
    a: usize,
    ai: bool,
    b: usize,
    bi: bool,
) -> (f64, f64) {
    let (la, sa, lb, sb) = (map.center(a), mg.center_s(a), map.center(b), mg.center_s(b));
    let dir = |l: usize, inv: bool, s: f64| if inv { map.lanelet_length[l] - s } else { s };
    let mut first: Option<(f64, f64)> = None;
    for i in 0..la.len().saturating_sub(1) {
        for j in 0..lb.len().saturating_sub(1) {
            if let Some((t, u)) = seg_intersection(la[i], la[i + 1], lb[j], lb[j + 1]) {
                let (s1, s2) = (
                    sa[i] + t * (sa[i + 1] - sa[i]),
                    sb[j] + u * (sb[j + 1] - sb[j]),
                );
                let key = dir(a, ai, s1);
                if first.is_none_or(|(k, _)| key < k) {
                    first = Some((key, dir(b, bi, s2)));
                }
            }
        }
    }
    if let Some(f) = first {
        return f;
    }
    // Closest points: each vertex of one line against the other line.
    let mut best = (f64::INFINITY, 0.0, 0.0);
    for (k, &p) in la.iter().enumerate() {
        let (s2, _, d, _) = project(lb, sb, p);
        if d < best.0 {
            best = (d, sa[k], s2);
        }
    }
    for (k, &p) in lb.iter().enumerate() {
        let (s1, _, d, _) = project(la, sa, p);
        if d < best.0 {
            best = (d, s1, sb[k]);
        }
    }
    (dir(a, ai, best.1), dir(b, bi, best.2))
}

fn seg_intersection(p: P2, p2: P2, q: P2, q2: P2) -> Option<(f64, f64)> {
    let r = [p2[0] - p[0], p2[1] - p[1]];
    let s = [q2[0] - q[0], q2[1] - q[1]];
    let den = r[0] * s[1] - r[1] * s[0];
    if den == 0.0 {
        return None;
    }
    let qp = [q[0] - p[0], q[1] - p[1]];
    let t = (qp[0] * s[1] - qp[1] * s[0]) / den;
    let u = (qp[0] * r[1] - qp[1] * r[0]) / den;
    ((0.0..=1.0).contains(&t) && (0.0..=1.0).contains(&u)).then_some((t, u))
}
