//! The forward pass as a list of typed steps: the seam between the stage order (written once, here) and a backend
//! that executes it.
//!
//! [`Schedule::new`] lists, for a configuration, every [`Step`] of the forward pass in execution order with the
//! [`Mark`]s (stage boundaries) between them. A backend implements [`Steps::run`] for each kind of step and calls
//! [`run_schedule`]; it never re-creates the order. The CPU executor is `forward::forward`'s; a device backend
//! (wgpu) implements the same steps over its own buffers.
//!
//! [`Step::regions`] says which arena regions of a [`Plan`] a step writes (its outputs and its scratch), so a
//! backend that keeps data on a device knows what each step produces and what it may overwrite;
//! [`Step::weights`] which weight groups (typed handles of `manifest::layout`) define it, so that it knows what
//! to upload where. Every tensor of the manifest belongs to exactly one step (tested).
//!
//! The order (docs/model.md section 4): `Edges` for every relation (CSR and edge-MLP hidden layer) -> `Embed` per node
//! type -> `Hetero` layers of the Agent, Map and Fusion stages -> `MapContext` (MA) -> `Hetero` layers of Merge ->
//! `Gather` (the agents' current rows) -> `Anchors` (AP) -> `Decode`.

use super::forward::{Mark, Probe};
use super::plan::{Plan, Region};
use crate::config::ModelConfig;
use crate::manifest::{Gat, Head, Layer, Layout, Linear, Mlp};
use crate::schema::{NodeType, Op, Stage, MAX_RELATIONS};

/// One step of the forward pass.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Step {
    /// Relation `relation` (canonical order): its destination-sorted CSR (with the compact source and active
    /// destination lists for GATv2) and its edge MLP's hidden layer `relu(attr . W1 + b1)` in CSR order.
    Edges { relation: u8 },
    /// Node embedding of one type, `relu(x . W1 + b1) . W2 + b2`, plus the time encoding for agent types.
    Embed { ty: NodeType },
    /// Heterogeneous layer `layer` of `stage` (Agent, Map, Fusion or Merge) over the stage's relations.
    Hetero { stage: Stage, layer: u8 },
    /// MA: map latents of the agent nodes (the encoder over their patches, or the caller's latents) and the
    /// map-context MLP `h <- relu([h ; z] . W1 + b1) . W2 + b2` for rb and nrb nodes.
    MapContext,
    /// The agents' current (`tau = 0`) rows of `h` copied into `z_agent`.
    Gather,
    /// AP: one GATv2 over the anchor lanelets per mode into `z_anchor` (masked modes get zeros).
    Anchors,
    /// Decoder heads: trajectories and scores per mode, softmax probabilities, into the output buffers.
    Decode,
}

/// An entry of a [`Schedule`]: a step to run or a stage boundary to report.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Item {
    Run(Step),
    Mark(Mark),
}

/// Most entries a schedule can hold: relations, node types, every stage's layers, the fixed steps and the marks.
pub const MAX_ITEMS: usize = MAX_RELATIONS + 3 + 4 * super::MAX_LAYERS + 4 + 10;

/// The steps of one configuration's forward pass, in order. Fixed-size: building one allocates nothing.
#[derive(Clone, Copy, Debug)]
pub struct Schedule {
    items: [Item; MAX_ITEMS],
    len: usize,
}

impl Schedule {
    /// The schedule of `cfg`.
    pub fn new(cfg: &ModelConfig) -> Schedule {
        let mut s = Schedule {
            items: [Item::Mark(Mark::Start); MAX_ITEMS],
            len: 0,
        };
        for r in 0..cfg.num_relations() {
            s.push(Item::Run(Step::Edges { relation: r as u8 }));
        }
        s.push(Item::Mark(Mark::Graph));
        for ty in NodeType::ALL {
            s.push(Item::Run(Step::Embed { ty }));
        }
        s.push(Item::Mark(Mark::Embedding));
        for (stage, mark) in [
            (Stage::Agent, Mark::Agent),
            (Stage::Map, Mark::Map),
            (Stage::Fusion, Mark::Fusion),
        ] {
            s.layers(cfg, stage);
            s.push(Item::Mark(mark));
        }
        if cfg.map_ae {
            s.push(Item::Run(Step::MapContext));
            s.push(Item::Mark(Mark::MapEncoder));
        }
        s.layers(cfg, Stage::Merge);
        s.push(Item::Mark(Mark::Merge));
        s.push(Item::Run(Step::Gather));
        if cfg.anchors {
            s.push(Item::Run(Step::Anchors));
            s.push(Item::Mark(Mark::Anchors));
        }
        s.push(Item::Run(Step::Decode));
        s.push(Item::Mark(Mark::Decoder));
        s
    }

    fn layers(&mut self, cfg: &ModelConfig, stage: Stage) {
        for layer in 0..cfg.stage_layers(stage) {
            self.push(Item::Run(Step::Hetero {
                stage,
                layer: layer as u8,
            }));
        }
    }

    fn push(&mut self, item: Item) {
        // MAX_ITEMS bounds every configuration ModelConfig accepts (relations and layers per stage are bounded).
        self.items[self.len] = item;
        self.len += 1;
    }

    /// Every entry, in order (steps and the marks between them).
    pub fn items(&self) -> &[Item] {
        &self.items[..self.len]
    }

    /// The steps alone, in order.
    pub fn steps(&self) -> impl Iterator<Item = Step> + '_ {
        self.items().iter().filter_map(|i| match i {
            Item::Run(s) => Some(*s),
            Item::Mark(_) => None,
        })
    }
}

/// A backend's implementation of the steps.
pub trait Steps {
    /// Why a step failed (the CPU executor's steps cannot fail once the inputs are checked).
    type Error;
    /// Runs `step`; intermediate tensors go to `probe` when it asks for them.
    fn run<P: Probe>(&mut self, step: Step, probe: &mut P) -> Result<(), Self::Error>;
}

/// Runs every step of `schedule` on `exec` in order and reports each mark to `probe`.
pub fn run_schedule<S: Steps, P: Probe>(
    schedule: &Schedule,
    exec: &mut S,
    probe: &mut P,
) -> Result<(), S::Error> {
    for item in schedule.items() {
        match *item {
            Item::Run(step) => exec.run(step, probe)?,
            Item::Mark(mark) => probe.mark(mark),
        }
    }
    Ok(())
}

/// Which of the two arenas a region is in.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Arena {
    F32,
    U32,
}

/// What a step does with a region.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Use {
    /// Holds the step's result, read by later steps.
    Output,
    /// Overwritten by the step and meaningless after it.
    Scratch,
}

/// One region a step writes.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Access {
    pub arena: Arena,
    /// The [`Plan`] field (with its index), e.g. `"h[m]"`, `"rowptr"`.
    pub name: &'static str,
    pub region: Region,
    pub usage: Use,
}

/// Most regions one step writes.
pub const MAX_ACCESS: usize = 16;

/// The regions a step writes, in no particular order.
#[derive(Clone, Debug)]
pub struct Regions {
    items: [Option<Access>; MAX_ACCESS],
    len: usize,
}

impl Regions {
    fn new() -> Regions {
        Regions {
            items: core::array::from_fn(|_| None),
            len: 0,
        }
    }

    fn add(&mut self, arena: Arena, name: &'static str, region: &Region, usage: Use) {
        if region.is_empty() {
            return;
        }
        self.items[self.len] = Some(Access {
            arena,
            name,
            region: region.clone(),
            usage,
        });
        self.len += 1;
    }

    /// Every region written.
    pub fn iter(&self) -> impl Iterator<Item = &Access> + '_ {
        self.items[..self.len].iter().flatten()
    }
}

/// The last heterogeneous layer that updates the map nodes, as (stage, layer), when no later stage reads them:
/// after it only the anchor relations do, so its map rows are needed only where an anchor relation's edges start
/// (none without anchor paths), and the CPU pass computes only those (`hetero_layer`). `None` when no layer updates
/// the map nodes or a later layer reads or updates them.
pub fn last_map_layer(cfg: &ModelConfig) -> Option<(Stage, usize)> {
    let m = NodeType::M;
    let mut last = None;
    // The stages in schedule order.
    for stage in [Stage::Agent, Stage::Map, Stage::Fusion, Stage::Merge] {
        let layers = cfg.stage_layers(stage);
        if layers == 0 {
            continue;
        }
        if cfg.stage_dst_types(stage).contains(&m) {
            last = Some((stage, layers - 1));
        } else if last.is_some()
            && cfg.stage_relations(stage).any(|i| {
                let r = cfg.relation(i);
                r.src == m || r.dst == m
            })
        {
            return None;
        }
    }
    last
}

const H_NAMES: [&str; 3] = ["h[rb]", "h[nrb]", "h[m]"];
const ACC_NAMES: [&str; 3] = ["acc[rb]", "acc[nrb]", "acc[m]"];

impl Step {
    /// The arena regions of `plan` this step writes. The graph inputs and weights are read-only and not listed;
    /// `Decode` writes the caller's output buffers besides its scratch.
    pub fn regions(&self, cfg: &ModelConfig, plan: &Plan) -> Regions {
        use Arena::{F32, U32};
        use Use::{Output, Scratch};
        let mut r = Regions::new();
        let gat_scratch = |r: &mut Regions| {
            r.add(F32, "t1", &plan.t1, Scratch);
            r.add(F32, "xl", &plan.xl, Scratch);
            r.add(F32, "xr", &plan.xr, Scratch);
            r.add(F32, "ee", &plan.ee, Scratch);
            r.add(F32, "scores", &plan.scores, Scratch);
            r.add(F32, "edge_hid", &plan.edge_hid, Scratch);
        };
        match *self {
            Step::Edges { relation } => {
                let i = relation as usize;
                r.add(U32, "rowptr", &plan.rowptr[i], Output);
                r.add(U32, "perm", &plan.perm[i], Output);
                r.add(U32, "col", &plan.col[i], Output);
                r.add(U32, "ccol", &plan.ccol[i], Output);
                r.add(U32, "src_list", &plan.src_list[i], Output);
                r.add(U32, "active", &plan.active[i], Output);
                r.add(U32, "src_map", &plan.src_map, Scratch);
                r.add(U32, "csr_scratch", &plan.csr_scratch, Scratch);
                r.add(F32, "hid", &plan.hid[i], Output);
                // The CPU pass builds each edge's hidden row here before adding it to its destination's mean.
                r.add(F32, "t1", &plan.t1, Scratch);
            }
            Step::Embed { ty } => {
                r.add(F32, H_NAMES[ty.index()], &plan.h[ty.index()], Output);
                r.add(F32, "t1", &plan.t1, Scratch);
            }
            Step::Hetero { stage, layer } => {
                for &t in cfg.stage_dst_types(stage) {
                    r.add(F32, H_NAMES[t.index()], &plan.h[t.index()], Output);
                    r.add(F32, ACC_NAMES[t.index()], &plan.acc[t.index()], Scratch);
                }
                let gat = cfg
                    .stage_relations(stage)
                    .any(|i| cfg.relation(i).op() == Op::Gatv2);
                if gat {
                    gat_scratch(&mut r);
                } else {
                    // eGCN products: the gathered pairs in t1, the products in xl.
                    r.add(F32, "t1", &plan.t1, Scratch);
                    r.add(F32, "xl", &plan.xl, Scratch);
                }
                if last_map_layer(cfg) == Some((stage, layer as usize)) {
                    // The map rows that the anchor relations read, marked, then listed.
                    r.add(U32, "src_map", &plan.src_map, Scratch);
                    r.add(U32, "live_m", &plan.live_m, Scratch);
                }
            }
            Step::MapContext => {
                for (t, name) in [(0, "h[rb]"), (1, "h[nrb]")] {
                    r.add(F32, name, &plan.h[t], Output);
                }
                r.add(F32, "z[rb]", &plan.z[0], Output);
                r.add(F32, "z[nrb]", &plan.z[1], Output);
                r.add(F32, "t1", &plan.t1, Scratch);
                r.add(F32, "patch", &plan.patch, Scratch);
                r.add(F32, "cols", &plan.cols, Scratch);
                r.add(F32, "act[0]", &plan.act[0], Scratch);
                r.add(F32, "act[1]", &plan.act[1], Scratch);
                let layers = cfg.map_encoder.n_layers as usize;
                if let (Some(first), Some(last)) =
                    (plan.taps.first(), plan.taps.get(layers.max(1) - 1))
                {
                    r.add(U32, "taps", &(first.start..last.end), Output);
                }
            }
            Step::Gather => {
                r.add(F32, "z_agent[rb]", &plan.z_agent[0], Output);
                r.add(F32, "z_agent[nrb]", &plan.z_agent[1], Output);
            }
            Step::Anchors => {
                r.add(F32, "z_anchor", &plan.z_anchor, Output);
                r.add(F32, "acc[rb]", &plan.acc[0], Scratch);
                gat_scratch(&mut r);
            }
            Step::Decode => {
                r.add(F32, "head_hid", &plan.head_hid, Scratch);
                r.add(F32, "head_out", &plan.head_out, Scratch);
            }
        }
        r
    }
}

/// The weight groups that define a step, as typed handles into the manifest ([`crate::manifest::layout`]). Some
/// are folded into derived tensors at init (`Model::fill_derived`): the time encoding into the embedding's tables,
/// and each edge MLP's last layer into the products of the layers and anchors that read the relation.
#[derive(Clone, Copy, Debug)]
pub enum StepWeights<'l> {
    /// The relation's edge MLP.
    Edges(Mlp),
    /// The node embedding; for agent types also the time encoding Linear and the index of `time_table`.
    Embed {
        mlp: Mlp,
        time: Option<(Linear, usize)>,
    },
    /// The layer's relations and LayerNorms.
    Hetero(Layer),
    /// The map-context MLPs (rb, nrb) and the encoder's layers.
    MapContext {
        ctx: &'l [Mlp],
        encoder: &'l [Linear],
    },
    /// None.
    Gather,
    /// One GATv2 per mode.
    Anchors(&'l [Gat]),
    /// The heads per mode of rb and of nrb agents.
    Decode { rb: &'l [Head], nrb: &'l [Head] },
}

impl Step {
    /// The weight groups of `lay` (the layout of `cfg`) that define this step.
    pub fn weights<'l>(&self, cfg: &ModelConfig, lay: &'l Layout) -> StepWeights<'l> {
        let modes = cfg.num_modes as usize;
        match *self {
            Step::Edges { relation } => StepWeights::Edges(lay.edge_embed[relation as usize]),
            Step::Embed { ty } => StepWeights::Embed {
                mlp: lay.node_embed[ty.index()],
                time: (ty != NodeType::M).then(|| (lay.time_enc[ty.index()], lay.time_table)),
            },
            Step::Hetero { stage, layer } => {
                let si = Stage::ALL.iter().position(|&s| s == stage).unwrap_or(0);
                StepWeights::Hetero(lay.layer[si][layer as usize])
            }
            Step::MapContext => StepWeights::MapContext {
                ctx: &lay.map_ctx,
                encoder: &lay.map_enc[..cfg.map_encoder.n_layers as usize],
            },
            Step::Gather => StepWeights::Gather,
            Step::Anchors => StepWeights::Anchors(&lay.anchor[..modes]),
            Step::Decode => StepWeights::Decode {
                rb: &lay.heads[0][..modes],
                nrb: &lay.heads[1][..modes],
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::ModelConfig;
    use crate::model::plan::Capacity;

    trait CollectArray: Iterator<Item = Access> + Sized {
        fn collect_array(mut self) -> [Option<Access>; MAX_ACCESS] {
            core::array::from_fn(|_| self.next())
        }
    }
    impl<I: Iterator<Item = Access>> CollectArray for I {}

    #[test]
    fn the_paper_schedule_has_every_stage_in_model_order() {
        let cfg = ModelConfig::paper();
        let s = Schedule::new(&cfg);
        let steps: [Option<Step>; MAX_ITEMS] = {
            let mut a = [None; MAX_ITEMS];
            for (slot, step) in a.iter_mut().zip(s.steps()) {
                *slot = Some(step);
            }
            a
        };
        let n = s.steps().count();
        let nrel = cfg.num_relations();
        let layers: usize = Stage::ALL.iter().map(|&st| cfg.stage_layers(st)).sum();
        assert_eq!(n, nrel + 3 + layers + 1 + 1 + 1 + 1, "{:?}", s.items());
        assert_eq!(steps[0], Some(Step::Edges { relation: 0 }));
        assert_eq!(steps[nrel], Some(Step::Embed { ty: NodeType::Rb }));
        assert_eq!(steps[n - 1], Some(Step::Decode));
        assert_eq!(steps[n - 2], Some(Step::Anchors));
        assert_eq!(steps[n - 3], Some(Step::Gather));
        let marks = s
            .items()
            .iter()
            .filter(|i| matches!(i, Item::Mark(_)))
            .count();
        assert_eq!(marks, 9, "Graph .. Decoder, every stage of the paper model");
        // The map encoder runs after Fusion and before Merge.
        let pos = |want: Item| s.items().iter().position(|&i| i == want);
        assert!(pos(Item::Mark(Mark::Fusion)) < pos(Item::Run(Step::MapContext)));
        assert!(pos(Item::Run(Step::MapContext)) < pos(Item::Mark(Mark::Merge)));
    }

    /// Every tensor of the manifest belongs to exactly one step's weights (nothing unused, nothing twice), for the
    /// paper model and its HG-only variant.
    #[test]
    fn every_tensor_belongs_to_exactly_one_step() {
        use crate::manifest::{layout, RelWeights};
        let mut hg = ModelConfig::paper();
        hg.map_ae = false;
        hg.anchors = false;
        for cfg in [ModelConfig::paper(), hg] {
            let lay = layout(&cfg);
            let mut seen = [0u8; 4096];
            assert!(lay.count <= seen.len());
            let mut mark = |i: usize| seen[i] += 1;
            fn lin(l: Linear, mark: &mut dyn FnMut(usize)) {
                mark(l.w());
                mark(l.b());
            }
            fn mlp(m: Mlp, mark: &mut dyn FnMut(usize)) {
                lin(m.l0(), mark);
                lin(m.l2(), mark);
            }
            fn gat(g: Gat, mark: &mut dyn FnMut(usize)) {
                lin(g.lin_l(), mark);
                lin(g.lin_r(), mark);
                mark(g.lin_edge());
                mark(g.att());
                mark(g.bias());
            }
            for step in Schedule::new(&cfg).steps() {
                match step.weights(&cfg, &lay) {
                    StepWeights::Edges(m) => mlp(m, &mut mark),
                    StepWeights::Embed { mlp: m, time } => {
                        mlp(m, &mut mark);
                        if let Some((t, table)) = time {
                            lin(t, &mut mark);
                            // The table is shared by both agent types' time encodings: listed by each.
                            if step == (Step::Embed { ty: NodeType::Rb }) {
                                mark(table);
                            }
                        }
                    }
                    StepWeights::Hetero(layer) => {
                        let Step::Hetero { stage, .. } = step else {
                            unreachable!()
                        };
                        for (_, w) in layer.relations(&cfg, stage) {
                            match w {
                                RelWeights::Egcn(e) => {
                                    for i in [e.msg_h(), e.msg_e(), e.msg_b(), e.root()] {
                                        mark(i);
                                    }
                                }
                                RelWeights::Gat(g) => gat(g, &mut mark),
                            }
                        }
                        for pos in 0..cfg.stage_dst_types(stage).len() {
                            let n = layer.norm(&cfg, stage, pos);
                            mark(n.gamma());
                            mark(n.beta());
                        }
                    }
                    StepWeights::MapContext { ctx, encoder } => {
                        ctx.iter().for_each(|&m| mlp(m, &mut mark));
                        encoder.iter().for_each(|&l| lin(l, &mut mark));
                    }
                    StepWeights::Gather => {}
                    StepWeights::Anchors(g) => g.iter().for_each(|&g| gat(g, &mut mark)),
                    StepWeights::Decode { rb, nrb } => {
                        for h in rb.iter().chain(nrb) {
                            mlp(h.traj, &mut mark);
                            mlp(h.score, &mut mark);
                        }
                    }
                }
            }
            for (i, &n) in seen[..lay.count].iter().enumerate() {
                assert_eq!(n, 1, "tensor {i} belongs to {n} steps");
            }
        }
    }

    #[test]
    fn variants_without_ma_or_ap_have_no_such_steps() {
        let mut cfg = ModelConfig::paper();
        cfg.map_ae = false;
        cfg.anchors = false;
        let s = Schedule::new(&cfg);
        assert!(!s
            .steps()
            .any(|st| matches!(st, Step::MapContext | Step::Anchors)));
        assert!(!s
            .items()
            .iter()
            .any(|i| matches!(i, Item::Mark(Mark::MapEncoder | Mark::Anchors))));
    }

    #[test]
    fn the_last_map_layer_is_the_last_stage_layer_updating_the_map() {
        let mut cfg = ModelConfig::paper();
        assert_eq!(last_map_layer(&cfg), Some((Stage::Fusion, 1)));
        cfg.layers.fusion = 0;
        assert_eq!(last_map_layer(&cfg), Some((Stage::Map, 1)));
        cfg.layers.map = 0;
        assert_eq!(last_map_layer(&cfg), None);
    }

    #[test]
    fn step_regions_lie_in_the_plan_and_outputs_of_different_relations_are_disjoint() {
        let cfg = ModelConfig::paper();
        let plan = Plan::new(&cfg, &Capacity::uniform([8, 4], 300, 2000));
        let s = Schedule::new(&cfg);
        for step in s.steps() {
            for a in step.regions(&cfg, &plan).iter() {
                let len = match a.arena {
                    Arena::F32 => plan.f32_len,
                    Arena::U32 => plan.u32_len,
                };
                assert!(a.region.end <= len, "{step:?} {} {:?}", a.name, a.region);
            }
        }
        // Every step writes something, and two Edges steps never write the same output.
        for step in s.steps() {
            assert!(
                step.regions(&cfg, &plan).iter().next().is_some(),
                "{step:?}"
            );
        }
        let outputs = |i: u8| {
            Step::Edges { relation: i }
                .regions(&cfg, &plan)
                .iter()
                .filter(|a| a.usage == Use::Output)
                .cloned()
                .collect_array()
        };
        let (a, b) = (outputs(0), outputs(1));
        for x in a.iter().flatten() {
            for y in b.iter().flatten().filter(|y| y.arena == x.arena) {
                let apart = x.region.end <= y.region.start || y.region.end <= x.region.start;
                assert!(apart, "{x:?} {y:?}");
            }
        }
    }
}
