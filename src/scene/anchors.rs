//! Per-frame anchors (docs/model.md section 3.3, D8): matching of each rb agent, the selection of K anchors from the
//! map's stored table ([`crate::map::anchor_table`]) and the anchor-k edges.
//!
//! - **Selection** (D8, no random draw): K anchors apportioned over the matched lanelets by largest remainder of
//!   `p * K` (ties: higher probability, then lower lanelet id); each lanelet contributes its first c anchors
//!   (cycling if it has fewer); the concatenation is cycled to K. No match: no anchors.
//! - **Edges** anchor-k: segments of anchor k's lanelets in the crop whose node projects onto the anchor
//!   polyline between `edge_back_m` behind and `edge_fwd_m` ahead of the agent's projection (the segments'
//!   projections are stored with the table).

use trajgraph_core::config::{AnchorConfig, ModelConfig};

use super::mapgraph::{project, MapGraph, NONE};
use super::matching::{anchor_probabilities, Match, MatchParams, Matcher};
use super::node::{geom, NodeRef};
use super::{push_bounded, SceneError};
use crate::graph::{Anchors as GraphAnchors, EdgeList};
use crate::map::compiled::CompiledMap;

pub use crate::map::anchor_paths::{
    anchors_for_vertex, buffer_iou, combined, diversity_order, diversity_order_with, enumerate,
    simplify,
};
pub use crate::map::anchor_table::{Anchor, AnchorTable};

/// Per-frame anchor state: matches, selections and polylines of the rb agents.
pub struct Anchors {
    table: AnchorTable,
    params: MatchParams,
    cfg: AnchorConfig,
    k: usize,
    max_matches: usize,
    matcher: Matcher,
    matches: Vec<Match>,
    probs: Vec<(f64, u32)>,
    /// Per rb agent of the last graph: the selected anchors (table indices), K each, or none.
    pub selected: Vec<Option<u32>>,
    /// Per rb agent: its matches (lanelet index, inverted, probability), `match_ptr` delimits.
    pub agent_matches: Vec<(u32, bool, f64)>,
    pub match_ptr: Vec<u32>,
    quota: Vec<(usize, f64, i64, u32)>,
}

impl Anchors {
    pub fn new(
        map: &CompiledMap,
        table: AnchorTable,
        cfg: &ModelConfig,
        max_rb: usize,
        max_matches: usize,
    ) -> Anchors {
        let a = cfg.graph.anchors;
        let k = cfg.num_modes as usize;
        Anchors {
            table,
            params: MatchParams {
                pos_var: a.match_pos_var_m2,
                kappa: 1.0 / a.match_yaw_std_deg.to_radians(),
                max_dist: a.match_max_dist_m,
            },
            cfg: a,
            k,
            max_matches: max_matches.max(1),
            matcher: Matcher::new(map),
            matches: Vec::with_capacity(256),
            probs: Vec::with_capacity(256),
            selected: Vec::with_capacity(max_rb * k),
            agent_matches: Vec::with_capacity(max_rb * max_matches.max(1)),
            match_ptr: Vec::with_capacity(max_rb + 1),
            quota: Vec::with_capacity(256),
        }
    }

    pub fn table(&self) -> &AnchorTable {
        &self.table
    }

    /// Matches, probabilities and the selection of one pose: appends to `agent_matches` and `selected` (K
    /// entries).
    pub fn select(
        &mut self,
        map: &CompiledMap,
        mg: &MapGraph,
        pose: [f64; 3],
        length: f64,
        width: f64,
    ) -> Result<(), SceneError> {
        let (c, s) = (libm::cos(pose[2]), libm::sin(pose[2]));
        let corner = |dl: f64, dw: f64| [pose[0] + dl * c - dw * s, pose[1] + dl * s + dw * c];
        let (hl, hw) = (length * 0.5, width * 0.5);
        let hull = [
            corner(-hl, hw),
            corner(-hl, -hw),
            corner(hl, -hw),
            corner(hl, hw),
        ];
        self.matcher
            .probabilistic(map, mg, pose, &hull, &self.params, &mut self.matches);
        anchor_probabilities(&self.matches, &self.cfg, &mut self.probs);
        self.probs.truncate(self.max_matches);
        for &(p, mi) in &self.probs {
            let m = &self.matches[mi as usize];
            push_bounded(
                &mut self.agent_matches,
                (m.lanelet, m.inverted, p),
                "anchor matches",
            )?;
        }
        push_bounded(
            &mut self.match_ptr,
            self.agent_matches.len() as u32,
            "anchor matches",
        )?;
        // Largest-remainder apportionment of K over the matches that have anchors.
        self.quota.clear();
        let k = self.k;
        for &(p, mi) in &self.probs {
            let m = &self.matches[mi as usize];
            let v = if m.inverted {
                mg.vertex_inv[m.lanelet as usize]
            } else {
                mg.vertex[m.lanelet as usize]
            };
            if v == NONE || self.table.of(v).is_empty() {
                continue;
            }
            let id = map.lanelet_id[m.lanelet as usize];
            push_bounded(
                &mut self.quota,
                (0, p, if m.inverted { -id } else { id }, v),
                "anchor matches",
            )?;
        }
        if self.quota.is_empty() {
            for _ in 0..k {
                push_bounded(&mut self.selected, None, "anchor selections")?;
            }
            return Ok(());
        }
        let total: f64 = self.quota.iter().map(|q| q.1).sum();
        let mut given = 0;
        for q in self.quota.iter_mut() {
            q.0 = (q.1 / total * k as f64).floor() as usize;
            given += q.0;
        }
        // Remainders, largest first; ties: higher probability, then lower lanelet id.
        while given < k {
            let best = (0..self.quota.len())
                .max_by(|&a, &b| {
                    let (qa, qb) = (&self.quota[a], &self.quota[b]);
                    let ra = qa.1 / total * k as f64 - qa.0 as f64;
                    let rb = qb.1 / total * k as f64 - qb.0 as f64;
                    ra.total_cmp(&rb)
                        .then(qa.1.total_cmp(&qb.1))
                        .then(qb.2.cmp(&qa.2))
                })
                .expect("non-empty");
            self.quota[best].0 += 1;
            given += 1;
        }
        // Order of contribution: by probability (descending), then lanelet id.
        self.quota
            .sort_unstable_by(|a, b| b.1.total_cmp(&a.1).then(a.2.cmp(&b.2)));
        let start = self.selected.len();
        for qi in 0..self.quota.len() {
            let (c, _, _, v) = self.quota[qi];
            let base = self.table.ptr[v as usize];
            let n = self.table.of(v).len() as u32;
            for j in 0..c as u32 {
                push_bounded(&mut self.selected, Some(base + j % n), "anchor selections")?;
            }
        }
        // Cycle to K (the quotas sum to K already; kept for clarity when some lanelet had fewer anchors).
        let got = self.selected.len() - start;
        for j in got..k {
            let x = self.selected[start + j % got];
            push_bounded(&mut self.selected, x, "anchor selections")?;
        }
        Ok(())
    }

    /// Selection, polylines, masks and anchor-k edges of the frame's rb agents.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn build(
        &mut self,
        map: &CompiledMap,
        mg: &MapGraph,
        nodes: &[NodeRef],
        local: &[u32],
        origin: [f64; 2],
        edges: &mut [EdgeList],
        out: &mut GraphAnchors,
    ) -> Result<(), SceneError> {
        self.selected.clear();
        self.agent_matches.clear();
        self.match_ptr.clear();
        push_bounded(&mut self.match_ptr, 0, "anchor matches")?;
        out.mask.clear();
        out.ptr.clear();
        out.xy.clear();
        push_bounded(&mut out.ptr, 0, "anchor polylines")?;
        let k = self.k;
        for n in nodes
            .iter()
            .filter(|n| n.ty == trajgraph_core::schema::NodeType::Rb && n.state.tau == 0)
        {
            let start = self.selected.len();
            self.select(
                map,
                mg,
                [n.state.x, n.state.y, n.state.yaw],
                n.length,
                n.width,
            )?;
            for j in 0..k {
                let sel = self.selected[start + j];
                push_bounded(&mut out.mask, u8::from(sel.is_some()), "anchor masks")?;
                if let Some(ai) = sel {
                    let a = &self.table.anchors[ai as usize];
                    for p in &a.line {
                        push_bounded(
                            &mut out.xy,
                            [(p[0] - origin[0]) as f32, (p[1] - origin[1]) as f32],
                            "anchor polyline points",
                        )?;
                    }
                    // Edges: segments of the anchor's lanelets near the path, from behind to ahead of the agent.
                    let p_agent = [n.state.x, n.state.y];
                    let (s_agent, _, _, _) = project(&a.line, &a.s, p_agent);
                    let e = &mut edges[j];
                    let mut seg_s = a.seg_s.iter();
                    for &v in &a.vertices {
                        let l = map.vertex[v as usize][0] as usize;
                        for sgi in map.segment_ptr[l] as usize..map.segment_ptr[l + 1] as usize {
                            let s_seg = *seg_s.next().expect("seg_s has one entry per segment");
                            let ls = local[sgi];
                            if ls == NONE {
                                continue;
                            }
                            let sp = [map.segment[sgi][0], map.segment[sgi][1]];
                            let ds = s_seg - s_agent;
                            if ds < -self.cfg.edge_back_m || ds > self.cfg.edge_fwd_m {
                                continue;
                            }
                            // A lanelet visited twice (a loop) gives its segments once.
                            if e.src.len() > 0 && contains_edge(e, ls, n.index) {
                                continue;
                            }
                            geom(
                                e,
                                ls,
                                n.index,
                                [sp[0] - origin[0], sp[1] - origin[1]],
                                [p_agent[0] - origin[0], p_agent[1] - origin[1]],
                                "anchor edges",
                            )?;
                        }
                    }
                }
                push_bounded(&mut out.ptr, out.xy.len() as u32, "anchor polylines")?;
            }
        }
        Ok(())
    }
}

fn contains_edge(e: &EdgeList, src: u32, dst: u32) -> bool {
    // Edges of one agent are contiguous at the end of the list.
    e.src
        .iter()
        .zip(&e.dst)
        .rev()
        .take_while(|(_, &d)| d == dst)
        .any(|(&s, _)| s == src)
}
