//! The arena plan: every buffer the forward pass uses, sized once for a declared capacity.
//!
//! The caller allocates one `f32` arena of [`Plan::f32_len`] and one `u32` arena of [`Plan::u32_len`] (the std
//! crate does it once at init; an ECU can use static memory) and hands them to every forward pass. A graph larger
//! than the capacity is rejected before any work starts.

use core::ops::Range;

use crate::config::ModelConfig;
use crate::kernels::conv::{im2col_len, tap_offsets_len};
use crate::kernels::csr::csr_scratch;
use crate::schema::{NodeType, Op, MAX_RELATIONS};

/// The largest scene a plan serves.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Capacity {
    /// Most agents per type (rb, nrb); agent nodes are at most `agents * history_steps`.
    pub agents: [u32; 2],
    /// Most map segments.
    pub map_nodes: u32,
    /// Most edges per relation, in canonical relation order.
    pub edges: [u32; MAX_RELATIONS],
}

impl Capacity {
    /// A capacity with the same edge bound for every relation.
    pub fn uniform(agents: [u32; 2], map_nodes: u32, edges_per_relation: u32) -> Capacity {
        Capacity {
            agents,
            map_nodes,
            edges: [edges_per_relation; MAX_RELATIONS],
        }
    }

    /// Bounds every relation can be shown to respect for scenes of `agents` and `map_nodes`, from the graph rules
    /// of the configuration (docs/model.md section 3): temporal and merge edges by the node count, social edges by full
    /// connection per step (twice that for the SSG, which adds reverse edges), agent-map edges by their neighbour limits, map relations by `fanout^i` successors
    /// (and at most 2 neighbours for left/right), anchors by `anchor_segments` per rb agent.
    pub fn for_scene(
        cfg: &ModelConfig,
        agents: [u32; 2],
        map_nodes: u32,
        fanout: u32,
        anchor_segments: u32,
    ) -> Capacity {
        let t = cfg.history_steps;
        // Saturating: the capacity options come from callers (a bound on the whole is checked before allocating).
        let nodes = [agents[0].saturating_mul(t), agents[1].saturating_mul(t)];
        let mut c = Capacity {
            agents,
            map_nodes,
            edges: [0; MAX_RELATIONS],
        };
        for i in 0..cfg.num_relations() {
            let r = cfg.relation(i);
            let (s, d) = (r.src.index(), r.dst.index());
            use crate::schema::RelKind::*;
            let bound: u64 = match r.kind {
                Suc | Pre => u64::from(nodes[s]),
                // Full connection per step; the SSG adds a reverse edge for every edge, so twice that.
                Social { ssg } => (1 + u64::from(ssg))
                    .saturating_mul(u64::from(t))
                    .saturating_mul(u64::from(agents[s]))
                    .saturating_mul(u64::from(agents[d])),
                MapSuc(k) | MapPre(k) => u64::from(map_nodes)
                    .saturating_mul(u64::from(fanout).saturating_pow(u32::from(k))),
                Left | Right => 2 * u64::from(map_nodes),
                DrivesOn => u64::from(nodes[s]) * u64::from(cfg.graph.drives_on.max_edges),
                TrafficInfo => u64::from(nodes[d]) * u64::from(cfg.graph.traffic_info.max_edges),
                Merge => u64::from(nodes[s]),
                Anchor(_) => u64::from(agents[0]) * u64::from(anchor_segments),
            };
            c.edges[i] = bound.min(u64::from(u32::MAX)) as u32;
        }
        c
    }

    /// The element-wise maximum of two capacities.
    pub fn max(&self, other: &Capacity) -> Capacity {
        let mut c = *self;
        for t in 0..2 {
            c.agents[t] = c.agents[t].max(other.agents[t]);
        }
        c.map_nodes = c.map_nodes.max(other.map_nodes);
        for (e, o) in c.edges.iter_mut().zip(other.edges) {
            *e = (*e).max(o);
        }
        c
    }

    /// Most nodes of a type.
    pub fn nodes(&self, cfg: &ModelConfig, t: NodeType) -> usize {
        match t {
            NodeType::Rb => self.agents[0] as usize * cfg.history_steps as usize,
            NodeType::Nrb => self.agents[1] as usize * cfg.history_steps as usize,
            NodeType::M => self.map_nodes as usize,
        }
    }
}

/// Map patches encoded together: the convolutions run as one product over the batch (better use of each packed
/// weight panel, larger products for the small late layers).
pub const PATCH_BATCH: usize = 8;

/// A region of one of the two arenas.
pub type Region = Range<usize>;

/// Offsets of every buffer.
#[derive(Clone, Debug)]
pub struct Plan {
    pub cap: Capacity,
    pub nodes: [usize; 3],
    // f32 arena
    pub h: [Region; 3],
    pub acc: [Region; 3],
    /// The edge MLP's hidden layer of each relation, kept from the `Edges` step to the layers. Device layout:
    /// one row per edge, in CSR order, for every relation. CPU layout ([`Plan::cpu_layout`]): for an eGCN
    /// relation one row per destination node, the mean of its incoming edges' rows (all the eGCN reads); for a
    /// GATv2 relation nothing (empty), its rows are rebuilt in [`Plan::edge_hid`] where they are read.
    pub hid: [Region; MAX_RELATIONS],
    /// CPU layout: the per-edge hidden rows of one GATv2 relation at a time (the most edges of any), rebuilt
    /// from the edge features by each layer that reads them. Empty in the device layout.
    pub edge_hid: Region,
    /// The CPU pass's layout ([`Plan::new`]) rather than the wgpu executor's ([`Plan::for_device`]): they differ
    /// in `hid`, `edge_hid` and `patch`, and each executor refuses the other's.
    pub cpu_layout: bool,
    pub t1: Region,
    pub xl: Region,
    pub xr: Region,
    pub ee: Region,
    pub scores: Region,
    /// Unpacked patches, [`Plan::unpack_batch`] of them.
    pub patch: Region,
    /// Patches `patch` holds: 1 in the CPU layout ([`Plan::new`]: the CPU encoder's first layer unpacks one
    /// patch at a time, or reads its bits directly), [`PATCH_BATCH`] in the device layout
    /// ([`Plan::for_device`]: the wgpu encoder unpacks a whole batch in one kernel).
    pub unpack_batch: usize,
    pub cols: Region,
    pub act: [Region; 2],
    pub z: [Region; 2],
    pub z_agent: [Region; 2],
    pub z_anchor: Region,
    pub head_hid: Region,
    pub head_out: Region,
    pub f32_len: usize,
    // u32 arena
    pub rowptr: [Region; MAX_RELATIONS],
    pub perm: [Region; MAX_RELATIONS],
    pub col: [Region; MAX_RELATIONS],
    pub ccol: [Region; MAX_RELATIONS],
    pub src_list: [Region; MAX_RELATIONS],
    pub active: [Region; MAX_RELATIONS],
    pub src_map: Region,
    /// The map rows that the last layer updating them computes, ascending ([`super::schedule::last_map_layer`]).
    pub live_m: Region,
    pub csr_scratch: Region,
    /// Tap offsets of each map-encoder layer (see `kernels::conv::tap_offsets`).
    pub taps: [Region; crate::config::MAX_CONV_LAYERS],
    pub u32_len: usize,
}

struct Bump(usize);

impl Bump {
    fn take(&mut self, n: usize) -> Region {
        // Regions start on 16-element (64-byte) boundaries so that every buffer is cache-line aligned when the
        // arena is.
        let start = self.0.div_ceil(16) * 16;
        self.0 = start + n;
        start..start + n
    }
}

fn empty<const N: usize>() -> [Region; N] {
    core::array::from_fn(|_| 0..0)
}

impl Plan {
    /// Lays out every buffer for `cap`, for the CPU forward pass (and the footprint an ECU build reserves).
    pub fn new(cfg: &ModelConfig, cap: &Capacity) -> Plan {
        Self::layout(cfg, cap, 1, true)
    }

    /// The wgpu executor's layout: as [`Plan::new`], with room to unpack [`PATCH_BATCH`] patches at once (5.2 MB
    /// more for the paper's encoder) and every relation's per-edge hidden rows kept from the `Edges` step (its
    /// kernels read them in every layer; the CPU pass keeps eGCN means and rebuilds GATv2 rows instead).
    pub fn for_device(cfg: &ModelConfig, cap: &Capacity) -> Plan {
        Self::layout(cfg, cap, PATCH_BATCH, false)
    }

    fn layout(cfg: &ModelConfig, cap: &Capacity, unpack_batch: usize, cpu_layout: bool) -> Plan {
        let h = cfg.hidden as usize;
        let nodes = NodeType::ALL.map(|t| cap.nodes(cfg, t));
        let max_nodes = nodes.iter().copied().max().unwrap_or(0);
        let nrel = cfg.num_relations();
        let edges = |i: usize| cap.edges[i] as usize;
        let max_edges = (0..nrel).map(edges).max().unwrap_or(0);
        let max_gat_edges = (0..nrel)
            .filter(|&i| cfg.relation(i).op() == Op::Gatv2)
            .map(edges)
            .max()
            .unwrap_or(0);
        let agents = [cap.agents[0] as usize, cap.agents[1] as usize];
        let k = cfg.num_modes as usize;

        let mut f = Bump(0);
        let hb = nodes.map(|n| f.take(n * h));
        let acc = nodes.map(|n| f.take(n * h));
        let mut hid = empty::<MAX_RELATIONS>();
        for (i, r) in hid.iter_mut().enumerate().take(nrel) {
            let rel = cfg.relation(i);
            let rows = match (rel.op(), cpu_layout) {
                (Op::Egcn, true) => nodes[rel.dst.index()],
                (Op::Gatv2, true) => 0,
                (_, false) => edges(i),
            };
            *r = f.take(rows * h);
        }
        let edge_hid = f.take(if cpu_layout { max_gat_edges * h } else { 0 });
        // Gathered rows, or the eGCN pair [mean h | mean hidden_e] (2H wide).
        let t1 = f.take(max_nodes * 2 * h);
        let xl = f.take(max_nodes * h);
        let xr = f.take(max_nodes * h);
        let ee = f.take(max_gat_edges * h);
        let scores = f.take(max_gat_edges * cfg.gat_heads as usize);
        let (mut patch, mut cols, mut act, mut z) = (0..0, 0..0, [0..0, 0..0], [0..0, 0..0]);
        if cfg.map_ae {
            let m = &cfg.map_encoder;
            let px = m.patch_px as usize;
            patch = f.take(unpack_batch * px * px * m.channels as usize);
            let layers = m.layers();
            let max_cols = layers
                .iter()
                .map(|l| im2col_len(l.out_px as usize, l.kernel as usize, l.in_ch as usize))
                .max()
                .unwrap_or(0);
            let max_act = layers
                .iter()
                .map(|l| (l.out_px * l.out_px * l.out_ch) as usize)
                .max()
                .unwrap_or(0);
            cols = f.take(max_cols);
            act = [f.take(PATCH_BATCH * max_act), f.take(PATCH_BATCH * max_act)];
            z = [
                f.take(nodes[0] * cfg.latent_dim()),
                f.take(nodes[1] * cfg.latent_dim()),
            ];
        }
        let z_agent = [f.take(agents[0] * h), f.take(agents[1] * h)];
        let z_anchor = if cfg.anchors {
            f.take(agents[0] * k * h)
        } else {
            0..0
        };
        let max_agents = agents[0].max(agents[1]);
        let head_hid = f.take(max_agents * h);
        let head_out = f.take(max_agents * 2 * cfg.future_steps as usize);
        let f32_len = f.0;

        let mut u = Bump(0);
        let (mut rowptr, mut perm, mut col, mut ccol, mut src_list, mut active) =
            (empty(), empty(), empty(), empty(), empty(), empty());
        for i in 0..nrel {
            let r = cfg.relation(i);
            let (ns, nd) = (nodes[r.src.index()], nodes[r.dst.index()]);
            rowptr[i] = u.take(nd + 1);
            perm[i] = u.take(edges(i));
            col[i] = u.take(edges(i));
            if r.op() == Op::Gatv2 {
                ccol[i] = u.take(edges(i));
                src_list[i] = u.take(ns.min(edges(i)));
            }
            active[i] = u.take(nd.min(edges(i)));
        }
        let src_map = u.take(max_nodes);
        let live_m = u.take(nodes[NodeType::M.index()]);
        let csr = u.take(csr_scratch(max_nodes, max_nodes, max_edges));
        let mut taps = empty::<{ crate::config::MAX_CONV_LAYERS }>();
        if cfg.map_ae {
            for (t, l) in taps.iter_mut().zip(cfg.map_encoder.layers()) {
                *t = u.take(tap_offsets_len(l.out_px as usize, l.kernel as usize));
            }
        }
        Plan {
            cap: *cap,
            nodes,
            unpack_batch,
            h: hb,
            acc,
            hid,
            edge_hid,
            cpu_layout,
            t1,
            xl,
            xr,
            ee,
            scores,
            patch,
            cols,
            act,
            z,
            z_agent,
            z_anchor,
            head_hid,
            head_out,
            f32_len,
            rowptr,
            perm,
            col,
            ccol,
            src_list,
            active,
            src_map,
            live_m,
            csr_scratch: csr,
            taps,
            u32_len: u.0,
        }
    }

    /// Output buffer lengths per agent type: (trajectories, scores) for the capacity.
    pub fn output_lens(&self, cfg: &ModelConfig) -> [(usize, usize); 2] {
        let (k, f) = (cfg.num_modes as usize, cfg.future_steps as usize);
        [0, 1].map(|t| {
            (
                self.cap.agents[t] as usize * k * f * 2,
                self.cap.agents[t] as usize * k,
            )
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The CPU layout keeps an eGCN relation's hidden rows per destination node and no GATv2 relation's (one shared
    /// region holds the relation being read); the device layout keeps one row per edge for every relation.
    #[test]
    fn cpu_layout_keeps_egcn_means_and_one_gatv2_region_device_layout_every_edge() {
        let cfg = ModelConfig::paper();
        let cap = Capacity::for_scene(&cfg, [64, 64], 1500, 2, 60);
        let (cpu, dev) = (Plan::new(&cfg, &cap), Plan::for_device(&cfg, &cap));
        assert!(cpu.cpu_layout && !dev.cpu_layout);
        let h = cfg.hidden as usize;
        let mut max_gat = 0;
        for i in 0..cfg.num_relations() {
            let r = cfg.relation(i);
            let e = cap.edges[i] as usize;
            assert_eq!(dev.hid[i].len(), e * h, "relation {i}");
            match r.op() {
                Op::Egcn => assert_eq!(
                    cpu.hid[i].len(),
                    cpu.nodes[r.dst.index()] * h,
                    "relation {i}"
                ),
                Op::Gatv2 => {
                    assert!(cpu.hid[i].is_empty(), "relation {i}");
                    max_gat = max_gat.max(e);
                }
            }
        }
        assert_eq!(cpu.edge_hid.len(), max_gat * h);
        assert!(dev.edge_hid.is_empty());
        // The paper model at 64 + 64 agents and 1,500 segments: the CPU arena is about a fifth of the device's
        // (71.7 MB against 356.5 MB).
        assert!(
            cpu.f32_len * 4 < dev.f32_len,
            "{} vs {}",
            cpu.f32_len,
            dev.f32_len
        );
        // The region after the kept rows is the shared one: the forward pass carves them as one span.
        let last = cpu.hid[cfg.num_relations() - 1].end;
        assert!(cpu.edge_hid.start >= last && cpu.edge_hid.start - last < 16);
    }
}
