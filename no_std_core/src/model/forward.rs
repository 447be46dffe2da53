//! The forward pass (docs/model.md section 4) for every variant, over one planned arena. Allocation-free.
//!
//! [`forward`] checks the inputs, carves the arena and runs the configuration's [`Schedule`] on the CPU executor
//! (`CpuSteps`, one method or function per [`Step`]). Order (the schedule's): input checks -> CSR of every relation (destination-sorted, compact source and active destination lists
//! for GATv2) -> eGCN edge MLP hidden layers, reduced to per-destination means (once; edge embeddings never
//! change; a GATv2 relation's per-edge rows are rebuilt where a layer reads them, so that no relation's rows are
//! kept for the whole pass) -> node embedding + time encoding ->
//! Agent, Map, Fusion stages -> map encoder + map-context MLP (MA) -> Merge -> anchor GATv2s (AP) -> decoder heads.
//!
//! Heterogeneous layer, per destination type `T`: `acc_T = h_T . sum_r Wroot_r` (eGCN root terms), then per
//! relation: eGCN adds `mean_j h_j . W_h + [deg > 0] (mean_j hidden_e . D + c)`; GATv2 projects only the sources
//! that appear in its edges and only the destinations that have edges, aggregates, and adds its bias to every row
//! (a destination without edges gets the bias alone, as in PyG). Finally `h_T = LayerNorm(h_T + ReLU(acc_T))`.

use crate::kernels::gemm::{Im2col, Mat, MatMut};
use core::fmt;

use super::plan::{Plan, Region, PATCH_BATCH};
use super::schedule::{last_map_layer, run_schedule, Schedule, Step, Steps};
use super::{stage_index, Model};
use crate::kernels::act::add_bias;
use crate::kernels::conv::{conv2d, unpack_patch, ConvGeom};
use crate::kernels::csr::build_csr;
use crate::kernels::egcn::mean_gather_rows;
use crate::kernels::gatv2::GatOperands;
use crate::kernels::gemm::Gemm;
use crate::kernels::layernorm::residual_relu_norm;
use crate::kernels::softmax::softmax_rows;
use crate::manifest::{Gat, RelWeights};
use crate::model::input::{GraphInput, OutputBuffers, OutputCounts};
use crate::schema::{NodeType, Op, Stage};

/// Stage boundaries reported to a [`Probe`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Mark {
    Start,
    /// Input checks, CSR construction and the eGCN relations' mean edge hidden rows done.
    Graph,
    Embedding,
    Agent,
    Map,
    Fusion,
    MapEncoder,
    Merge,
    Anchors,
    Decoder,
}

/// Observes a forward pass: stage timing and, on request, intermediate tensors (for parity debugging).
pub trait Probe {
    fn mark(&mut self, _mark: Mark) {}
    /// Whether [`Probe::tensor`] should be called.
    fn wants_tensors(&self) -> bool {
        false
    }
    /// An intermediate tensor, named as in the reference's output file (`agent.0.rb`, `zmap.nrb`, ...).
    fn tensor(&mut self, _name: &str, _rows: usize, _cols: usize, _data: &[f32]) {}
}

/// A probe that observes nothing.
pub struct NoProbe;

impl Probe for NoProbe {}

/// Why a forward pass was refused. Nothing is computed when this is returned.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ForwardError {
    /// More of `what` than the plan's capacity.
    Capacity {
        what: &'static str,
        relation: Option<usize>,
        count: usize,
        capacity: usize,
    },
    /// An input slice has the wrong length.
    Shape {
        what: &'static str,
        relation: Option<usize>,
        len: usize,
        expected: usize,
    },
    /// An index points outside its node type (`what` names the tensor, `index` the element).
    Index {
        what: &'static str,
        relation: Option<usize>,
        index: usize,
        value: u32,
        bound: usize,
    },
    /// A non-finite feature.
    NotFinite {
        what: &'static str,
        relation: Option<usize>,
        index: usize,
    },
    /// The arenas or output buffers are smaller than the plan, or the plan is laid out for the other executor
    /// ([`Plan::cpu_layout`]).
    Arena,
    /// An output of agent `agent` (its index among the agents of type `ty`) is NaN or infinite: finite but huge
    /// weights overflowed. Never returned as a forecast.
    NonFiniteOutput { ty: NodeType, agent: usize },
    /// A device backend failed (the device was lost, reported an error, or its program did not fit).
    Device(&'static str),
}

impl fmt::Display for ForwardError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let rel = |f: &mut fmt::Formatter<'_>, r: &Option<usize>| match r {
            Some(r) => write!(f, " (relation {r})"),
            None => Ok(()),
        };
        match self {
            ForwardError::Capacity {
                what,
                relation,
                count,
                capacity,
            } => {
                write!(f, "{count} {what}")?;
                rel(f, relation)?;
                write!(f, " exceed the capacity of {capacity}")
            }
            ForwardError::Shape {
                what,
                relation,
                len,
                expected,
            } => {
                write!(f, "{what}")?;
                rel(f, relation)?;
                write!(f, " has {len} elements, expected {expected}")
            }
            ForwardError::Index {
                what,
                relation,
                index,
                value,
                bound,
            } => {
                write!(f, "{what}[{index}]")?;
                rel(f, relation)?;
                write!(f, " = {value} is outside 0..{bound}")
            }
            ForwardError::NotFinite {
                what,
                relation,
                index,
            } => {
                write!(f, "{what}[{index}]")?;
                rel(f, relation)?;
                write!(f, " is not finite")
            }
            ForwardError::Arena => write!(f, "arena or output buffers smaller than the plan"),
            ForwardError::NonFiniteOutput { ty, agent } => write!(
                f,
                "the outputs of {} agent {agent} are not finite (weights too large for f32 arithmetic?)",
                ty.name()
            ),
            ForwardError::Device(what) => write!(f, "device backend: {what}"),
        }
    }
}

impl core::error::Error for ForwardError {}

fn cap_err(
    what: &'static str,
    relation: Option<usize>,
    count: usize,
    capacity: usize,
) -> Result<(), ForwardError> {
    if count > capacity {
        Err(ForwardError::Capacity {
            what,
            relation,
            count,
            capacity,
        })
    } else {
        Ok(())
    }
}

fn shape_err(
    what: &'static str,
    relation: Option<usize>,
    len: usize,
    expected: usize,
) -> Result<(), ForwardError> {
    if len != expected {
        Err(ForwardError::Shape {
            what,
            relation,
            len,
            expected,
        })
    } else {
        Ok(())
    }
}

fn index_err(
    what: &'static str,
    relation: Option<usize>,
    v: &[u32],
    bound: usize,
) -> Result<(), ForwardError> {
    match v.iter().position(|&x| x as usize >= bound) {
        Some(index) => Err(ForwardError::Index {
            what,
            relation,
            index,
            value: v[index],
            bound,
        }),
        None => Ok(()),
    }
}

fn finite_err(what: &'static str, relation: Option<usize>, v: &[f32]) -> Result<(), ForwardError> {
    match v.iter().position(|x| !x.is_finite()) {
        Some(index) => Err(ForwardError::NotFinite {
            what,
            relation,
            index,
        }),
        None => Ok(()),
    }
}

/// Node counts `[rb, nrb, m]` of a graph that passed [`check_input`].
pub(crate) fn check_input(
    m: &Model<'_>,
    plan: &Plan,
    g: &GraphInput<'_>,
) -> Result<[usize; 3], ForwardError> {
    let cfg = &m.cfg;
    let names = [
        ("rb.x", "rb.tau", "rb.cur", "rb.patch"),
        ("nrb.x", "nrb.tau", "nrb.cur", "nrb.patch"),
    ];
    let mut n = [0usize; 3];
    for t in 0..2 {
        let a = g.agents(t);
        let (xn, tn, cn, pn) = names[t];
        let nodes = a.x.len() / 4;
        shape_err(xn, None, a.x.len(), nodes * 4)?;
        cap_err(xn, None, nodes, plan.nodes[t])?;
        cap_err(cn, None, a.cur.len(), plan.cap.agents[t] as usize)?;
        shape_err(tn, None, a.tau.len(), nodes)?;
        index_err(tn, None, a.tau, cfg.history_steps as usize)?;
        index_err(cn, None, a.cur, nodes)?;
        finite_err(xn, None, a.x)?;
        if cfg.map_ae && !a.z_map.is_empty() {
            let zn = if t == 0 { "rb.z_map" } else { "nrb.z_map" };
            shape_err(zn, None, a.z_map.len(), nodes * cfg.latent_dim())?;
            finite_err(zn, None, a.z_map)?;
        } else if cfg.map_ae {
            let px = cfg.map_encoder.patch_px as usize;
            shape_err(
                pn,
                None,
                a.patches.len(),
                nodes * cfg.map_encoder.channels as usize * px * px / 8,
            )?;
        }
        n[t] = nodes;
    }
    let nm = g.m.len() / 4;
    shape_err("m.x", None, g.m.len(), nm * 4)?;
    cap_err("m.x", None, nm, plan.nodes[2])?;
    finite_err("m.x", None, g.m)?;
    n[2] = nm;
    for i in 0..cfg.num_relations() {
        let r = cfg.relation(i);
        let e = &g.edges[i];
        cap_err("edges", Some(i), e.src.len(), plan.cap.edges[i] as usize)?;
        shape_err("edge dst", Some(i), e.dst.len(), e.src.len())?;
        shape_err(
            "edge attr",
            Some(i),
            e.attr.len(),
            e.src.len() * r.edge_dim(),
        )?;
        index_err("edge src", Some(i), e.src, n[r.src.index()])?;
        index_err("edge dst", Some(i), e.dst, n[r.dst.index()])?;
        finite_err("edge attr", Some(i), e.attr)?;
    }
    if cfg.anchors {
        shape_err(
            "rb.anchor_mask",
            None,
            g.anchor_mask.len(),
            g.rb.cur.len() * cfg.num_modes as usize,
        )?;
    }
    Ok(n)
}

/// Splits `arena` into the given regions (ascending, disjoint; empty regions give empty slices).
pub(crate) fn carve<'a, T, const N: usize>(
    arena: &'a mut [T],
    regs: [&Region; N],
) -> [&'a mut [T]; N] {
    let mut out: [&'a mut [T]; N] = core::array::from_fn(|_| Default::default());
    let mut rest = arena;
    let mut base = 0usize;
    for (i, r) in regs.iter().enumerate() {
        if r.is_empty() {
            continue;
        }
        let (_, tail) = core::mem::take(&mut rest).split_at_mut(r.start - base);
        let (mine, tail) = tail.split_at_mut(r.len());
        out[i] = mine;
        rest = tail;
        base = r.end;
    }
    out
}

struct Bufs<'a> {
    h: [&'a mut [f32]; 3],
    acc: [&'a mut [f32]; 3],
    t1: &'a mut [f32],
    xl: &'a mut [f32],
    xr: &'a mut [f32],
    ee: &'a mut [f32],
    scores: &'a mut [f32],
    patch: &'a mut [f32],
    cols: &'a mut [f32],
    act: [&'a mut [f32]; 2],
    z: [&'a mut [f32]; 2],
    z_agent: [&'a mut [f32]; 2],
    z_anchor: &'a mut [f32],
    head_hid: &'a mut [f32],
    head_out: &'a mut [f32],
}

/// Per-relation facts gathered while building the CSR.
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct RelRun {
    pub(crate) edges: usize,
    pub(crate) compact: usize,
    pub(crate) active: usize,
}

fn record<P: Probe>(p: &mut P, args: fmt::Arguments<'_>, rows: usize, cols: usize, data: &[f32]) {
    if p.wants_tensors() {
        let name = crate::name::NameBuf::format(args);
        p.tensor(name.as_str(), rows, cols, &data[..rows * cols]);
    }
}

/// Runs the network on `g`. `arena` and `iarena` must be at least `plan.f32_len` and `plan.u32_len` long; `out`
/// sized by [`Plan::output_lens`]. On success the first `counts.agents[t]` agents of `out` hold the predictions.
pub fn forward<G: Gemm, P: Probe>(
    m: &Model<'_>,
    plan: &Plan,
    g: &GraphInput<'_>,
    arena: &mut [f32],
    iarena: &mut [u32],
    gemm: &mut G,
    out: &mut OutputBuffers<'_>,
    probe: &mut P,
) -> Result<OutputCounts, ForwardError> {
    probe.mark(Mark::Start);
    let cfg = &m.cfg;
    if arena.len() < plan.f32_len || iarena.len() < plan.u32_len {
        return Err(ForwardError::Arena);
    }
    // A plan in the device layout (per-edge eGCN rows) is not this executor's.
    if !out.fits(plan.output_lens(cfg)) || !plan.cpu_layout {
        return Err(ForwardError::Arena);
    }
    let n = check_input(m, plan, g)?;
    // The hidden rows kept per relation, and the GATv2 rows' region right after them (the plan test checks the
    // order).
    let hid_span = plan.hid[0].start..plan.edge_hid.end;
    let [h0, h1, h2, a0, a1, a2, hid, t1, xl, xr, ee, scores, patch, cols, act0, act1, z0, z1, za0, za1, zan, hh, ho] =
        carve(
            arena,
            [
                &plan.h[0],
                &plan.h[1],
                &plan.h[2],
                &plan.acc[0],
                &plan.acc[1],
                &plan.acc[2],
                &hid_span,
                &plan.t1,
                &plan.xl,
                &plan.xr,
                &plan.ee,
                &plan.scores,
                &plan.patch,
                &plan.cols,
                &plan.act[0],
                &plan.act[1],
                &plan.z[0],
                &plan.z[1],
                &plan.z_agent[0],
                &plan.z_agent[1],
                &plan.z_anchor,
                &plan.head_hid,
                &plan.head_out,
            ],
        );
    let b = Bufs {
        h: [h0, h1, h2],
        acc: [a0, a1, a2],
        t1,
        xl,
        xr,
        ee,
        scores,
        patch,
        cols,
        act: [act0, act1],
        z: [z0, z1],
        z_agent: [za0, za1],
        z_anchor: zan,
        head_hid: hh,
        head_out: ho,
    };

    let mut cpu = CpuSteps {
        m,
        plan,
        g,
        n,
        runs: [RelRun::default(); crate::schema::MAX_RELATIONS],
        hid,
        hid_base: hid_span.start,
        iarena,
        b,
        gemm,
        out,
        last_map: last_map_layer(cfg),
    };
    let schedule = Schedule::new(cfg);
    let Ok(()) = run_schedule(&schedule, &mut cpu, probe);
    let na = [g.rb.cur.len(), g.nrb.cur.len()];
    check_outputs(cfg, cpu.out, na)?;
    Ok(OutputCounts { agents: na })
}

/// Refuses a forward pass whose outputs for the first `na[t]` agents hold a NaN or an infinity: a non-finite
/// output is an error, never a forecast (finite but huge weights, 3e38, which the weight format accepts as
/// finite, overflowed to 720 of 936 outputs non-finite in a forward pass that reported success). Every backend
/// ends with it.
pub fn check_outputs(
    cfg: &crate::config::ModelConfig,
    out: &OutputBuffers<'_>,
    na: [usize; 2],
) -> Result<(), ForwardError> {
    let (k, f) = (cfg.num_modes as usize, cfg.future_steps as usize);
    for (t, &n) in na.iter().enumerate() {
        let traj = out.traj[t][..n * k * f * 2].chunks_exact(k * f * 2);
        let scores = out.score[t][..n * k]
            .chunks_exact(k)
            .zip(out.prob[t][..n * k].chunks_exact(k));
        if let Some(agent) = traj
            .zip(scores)
            .position(|(x, (s, p))| x.iter().chain(s).chain(p).any(|v| !v.is_finite()))
        {
            return Err(ForwardError::NonFiniteOutput {
                ty: NodeType::AGENTS[t],
                agent,
            });
        }
    }
    Ok(())
}

/// The CPU executor of a [`Schedule`]: the arena carved into its buffers, the graph and the kernels.
struct CpuSteps<'a, 'g, 'o, G: Gemm> {
    m: &'a Model<'a>,
    plan: &'a Plan,
    g: &'a GraphInput<'g>,
    n: [usize; 3],
    runs: [RelRun; crate::schema::MAX_RELATIONS],
    /// The edge MLP hidden layers of every relation (written by the `Edges` steps, read after them).
    hid: &'a mut [f32],
    hid_base: usize,
    iarena: &'a mut [u32],
    b: Bufs<'a>,
    gemm: &'a mut G,
    out: &'a mut OutputBuffers<'o>,
    /// [`last_map_layer`] of the configuration, found once per pass.
    last_map: Option<(Stage, usize)>,
}

impl<G: Gemm> Steps for CpuSteps<'_, '_, '_, G> {
    type Error = core::convert::Infallible;

    fn run<P: Probe>(&mut self, step: Step, probe: &mut P) -> Result<(), Self::Error> {
        match step {
            Step::Edges { relation } => self.edges(relation as usize),
            Step::Embed { ty } => self.embed(ty, probe),
            Step::Hetero { stage, layer } => {
                let l = layer as usize;
                // The last layer updating the map rows computes only those that the anchors read, unless the
                // probe records every row.
                let live = (!probe.wants_tensors() && self.last_map == Some((stage, l)))
                    .then(|| self.list_live_map_rows());
                hetero_layer(self, stage, l, live);
                let h = self.m.cfg.hidden as usize;
                for t in self.m.cfg.stage_dst_types(stage) {
                    record(
                        probe,
                        format_args!("{}.{l}.{}", stage.name(), t.name()),
                        self.n[t.index()],
                        h,
                        self.b.h[t.index()],
                    );
                }
            }
            Step::MapContext => {
                fill_taps(&self.m.cfg, self.plan, self.iarena);
                map_context(
                    self.m,
                    self.plan,
                    self.g,
                    &self.n,
                    self.iarena,
                    &mut self.b,
                    self.gemm,
                    probe,
                );
            }
            Step::Gather => self.gather(probe),
            Step::Anchors => {
                anchors(self);
                let h = self.m.cfg.hidden as usize;
                record(
                    probe,
                    format_args!("z_anchor.rb"),
                    self.g.rb.cur.len() * self.m.cfg.num_modes as usize,
                    h,
                    self.b.z_anchor,
                );
            }
            Step::Decode => {
                let na = [self.g.rb.cur.len(), self.g.nrb.cur.len()];
                decode(self.m, self.g, &na, &mut self.b, self.gemm, self.out);
            }
        }
        Ok(())
    }
}

impl<G: Gemm> CpuSteps<'_, '_, '_, G> {
    /// Lists, ascending in the plan's `live_m`, the map rows that an anchor relation's edges start from (the
    /// rows the anchors read after the last layer updating the map: [`last_map_layer`]); their count, 0 without
    /// anchor paths.
    fn list_live_map_rows(&mut self) -> usize {
        let (cfg, plan) = (&self.m.cfg, self.plan);
        let nm = self.n[NodeType::M.index()];
        let ia = &mut *self.iarena;
        let marks = plan.src_map.start;
        ia[marks..marks + nm].iter_mut().for_each(|v| *v = 0);
        for ri in cfg.anchor_relations() {
            let list = plan.src_list[ri].start;
            for j in list..list + self.runs[ri].compact {
                let src = ia[j] as usize;
                ia[marks + src] = 1;
            }
        }
        let mut live = 0;
        for row in 0..nm {
            if ia[marks + row] != 0 {
                ia[plan.live_m.start + live] = row as u32;
                live += 1;
            }
        }
        live
    }

    /// CSR of relation `i`, its compact source and active destination lists (GATv2), its edge MLP hidden layer.
    fn edges(&mut self, i: usize) {
        let (m, plan, g, n) = (self.m, self.plan, self.g, self.n);
        let cfg = &m.cfg;
        let h = cfg.hidden as usize;
        let r = cfg.relation(i);
        let e = &g.edges[i];
        let ne = e.src.len();
        let run = relation_csr(cfg, plan, g, &n, self.iarena, i);
        self.runs[i] = run;
        let base = plan.hid[i].start - self.hid_base;
        if r.op() == Op::Gatv2 {
            // GATv2 rows are rebuilt by each reader (`gat_hidden`): nothing to keep.
            return;
        }
        // The eGCN reads only each destination's mean of the hidden rows, and they never change between layers:
        // reduce them here, once, into n_dst rows. The same sums in the same order as `mean_rows` over per-edge
        // rows, so the same bits, in a region the size of the nodes rather than the edges.
        let nd = n[r.dst.index()];
        if nd == 0 {
            // No destinations (and then maybe no scratch: a plan for a scene without nodes has an empty t1).
            return;
        }
        let mlp = EdgeHidden::new(m, g, plan, self.iarena, i, ne);
        let rowptr = &self.iarena[plan.rowptr[i].start..plan.rowptr[i].start + nd + 1];
        let means = &mut self.hid[base..base + nd * h];
        let tmp = &mut self.b.t1[..h];
        for (row, w) in means.chunks_exact_mut(h).zip(rowptr.windows(2)) {
            row.iter_mut().for_each(|v| *v = 0.0);
            let (a, b) = (w[0] as usize, w[1] as usize);
            for k in a..b {
                mlp.row(k, tmp);
                for (o, &s) in row.iter_mut().zip(tmp.iter()) {
                    *o += s;
                }
            }
            if b > a {
                let inv = 1.0 / (b - a) as f32;
                row.iter_mut().for_each(|v| *v *= inv);
            }
        }
    }

    /// Node embedding of `t`: relu(x . W1 + b1) . W2 + b2, plus the time encoding for agents.
    fn embed<P: Probe>(&mut self, t: NodeType, probe: &mut P) {
        let (m, g) = (self.m, self.g);
        let cfg = &m.cfg;
        let h = cfg.hidden as usize;
        let b = &mut self.b;
        let ti = t.index();
        let x = match t {
            NodeType::Rb => g.rb.x,
            NodeType::Nrb => g.nrb.x,
            NodeType::M => g.m,
        };
        let rows = self.n[ti];
        let emb = m.lay.node_embed[ti];
        let hidden = &mut b.t1[..rows * h];
        self.gemm.matmul(
            MatMut::dense(hidden, rows, h),
            Mat::dense(x, rows, 4).into(),
            Mat::dense(m.t(emb.l0().w()), 4, h),
            false,
        );
        add_bias(hidden, rows, h, h, m.t(emb.l0().b()));
        crate::kernels::act::relu(hidden);
        let dst = &mut b.h[ti][..rows * h];
        self.gemm.matmul(
            MatMut::dense(dst, rows, h),
            Mat::dense(hidden, rows, h).into(),
            Mat::dense(m.t(emb.l2().w()), h, h),
            false,
        );
        add_bias(dst, rows, h, h, m.t(emb.l2().b()));
        if t != NodeType::M {
            let te = m.d(m.der.te[ti], cfg.history_steps as usize * h);
            let tau = g.agents(ti).tau;
            for (row, &tv) in dst.chunks_exact_mut(h).zip(tau) {
                for (v, &e) in row
                    .iter_mut()
                    .zip(&te[tv as usize * h..(tv as usize + 1) * h])
                {
                    *v += e;
                }
            }
        }
        record(probe, format_args!("embed.{}", t.name()), rows, h, dst);
    }

    /// The agents' current rows of `h` into `z_agent`.
    fn gather<P: Probe>(&mut self, probe: &mut P) {
        let h = self.m.cfg.hidden as usize;
        let b = &mut self.b;
        for t in 0..2 {
            let cur = self.g.agents(t).cur;
            for (a, &c) in cur.iter().enumerate() {
                b.z_agent[t][a * h..(a + 1) * h]
                    .copy_from_slice(&b.h[t][c as usize * h..(c as usize + 1) * h]);
            }
            record(
                probe,
                format_args!("z_agent.{}", NodeType::AGENTS[t].name()),
                cur.len(),
                h,
                b.z_agent[t],
            );
        }
    }
}

/// CSR of relation `i` in the integer arena: the destination-sorted row pointers, the permutation into input
/// order, the sources in CSR order and, for GATv2, the compact source list (`ccol`, `src_list`) and the
/// destinations with edges (`active`). Shared by every backend: integer bookkeeping runs on the host.
pub(crate) fn relation_csr(
    cfg: &crate::config::ModelConfig,
    plan: &Plan,
    g: &GraphInput<'_>,
    n: &[usize; 3],
    iarena: &mut [u32],
    i: usize,
) -> RelRun {
    let r = cfg.relation(i);
    let e = &g.edges[i];
    let (ns, nd, ne) = (n[r.src.index()], n[r.dst.index()], e.src.len());
    let [rowptr, perm, col, ccol, slist, active, smap, scratch] = carve(
        iarena,
        [
            &plan.rowptr[i],
            &plan.perm[i],
            &plan.col[i],
            &plan.ccol[i],
            &plan.src_list[i],
            &plan.active[i],
            &plan.src_map,
            &plan.csr_scratch,
        ],
    );
    build_csr(
        &mut rowptr[..nd + 1],
        &mut perm[..ne],
        e.src,
        e.dst,
        ns,
        nd,
        scratch,
    );
    for k in 0..ne {
        col[k] = e.src[perm[k] as usize];
    }
    let mut run = RelRun {
        edges: ne,
        ..RelRun::default()
    };
    if r.op() == Op::Gatv2 {
        const NONE: u32 = u32::MAX;
        for &s in &col[..ne] {
            smap[s as usize] = NONE;
        }
        for k in 0..ne {
            let s = col[k] as usize;
            if smap[s] == NONE {
                smap[s] = run.compact as u32;
                slist[run.compact] = s as u32;
                run.compact += 1;
            }
            ccol[k] = smap[s];
        }
    }
    for row in 0..nd {
        if rowptr[row + 1] > rowptr[row] {
            active[run.active] = row as u32;
            run.active += 1;
        }
    }
    run
}

/// Heterogeneous layer `l` of `stage`. `live`: on the last layer updating the map rows, how many of them the
/// anchors read (listed in the plan's `live_m`, [`CpuSteps::list_live_map_rows`]); only those are computed, and
/// the other map rows keep the previous layer's values, which nothing reads. Each row is computed alone (root
/// product, eGCN products, layer norm), so those rows have the bits of a full layer.
fn hetero_layer<G: Gemm>(
    x: &mut CpuSteps<'_, '_, '_, G>,
    stage: Stage,
    l: usize,
    live: Option<usize>,
) {
    let (m, plan, n, runs) = (x.m, x.plan, &x.n, &x.runs);
    let (iarena, b, gemm, g) = (&*x.iarena, &mut x.b, &mut *x.gemm, x.g);
    let (hid, hid_base) = (&mut *x.hid, x.hid_base);
    let cfg = &m.cfg;
    let h = cfg.hidden as usize;
    let heads = cfg.gat_heads as usize;
    let slope = cfg.gat_negative_slope;
    let si = stage_index(stage);
    let hh = super::fold_len(h);
    let mi = NodeType::M.index();
    let live_m = live.map(|c| &iarena[plan.live_m.start..plan.live_m.start + c]);
    // The rows of type `t` this layer computes: all, or the live map rows.
    let only = |t: usize| if t == mi { live_m } else { None };
    for &t in cfg.stage_dst_types(stage) {
        let ti = t.index();
        let acc = &mut b.acc[ti][..n[ti] * h];
        let root = m.der.root[si][l][ti];
        match (root == usize::MAX, only(ti)) {
            (true, None) => acc.iter_mut().for_each(|v| *v = 0.0),
            (true, Some(rows)) => {
                for &r in rows {
                    acc[r as usize * h..(r as usize + 1) * h]
                        .iter_mut()
                        .for_each(|v| *v = 0.0);
                }
            }
            (false, None) => gemm.matmul(
                MatMut::dense(acc, n[ti], h),
                Mat::dense(b.h[ti], n[ti], h).into(),
                Mat::dense(m.d(root, h * h), h, h),
                false,
            ),
            (false, Some(rows)) => {
                // The live rows gathered, multiplied, put back.
                let nl = rows.len();
                for (p, &r) in b.t1.chunks_exact_mut(h).zip(rows) {
                    p.copy_from_slice(&b.h[ti][r as usize * h..(r as usize + 1) * h]);
                }
                gemm.matmul(
                    MatMut::dense(&mut b.xl[..nl * h], nl, h),
                    Mat::dense(&b.t1[..nl * h], nl, h).into(),
                    Mat::dense(m.d(root, h * h), h, h),
                    false,
                );
                for (p, &r) in b.xl.chunks_exact(h).zip(rows) {
                    acc[r as usize * h..(r as usize + 1) * h].copy_from_slice(p);
                }
            }
        }
    }
    let layer = m.lay.layer[si][l];
    for (pos, (ri, w)) in layer.relations(cfg, stage).enumerate() {
        let r = cfg.relation(ri);
        let (s, d) = (r.src.index(), r.dst.index());
        let run = runs[ri];
        if only(d).is_some_and(|rows| rows.is_empty()) {
            // No row of the destination is read: nothing to compute.
            continue;
        }
        let rowptr = &iarena[plan.rowptr[ri].start..plan.rowptr[ri].start + n[d] + 1];
        let fold = m.der.fold[si][l] + pos * hh;
        match w {
            RelWeights::Egcn(_) => {
                // One product over the destinations with edges only (`active`): [mean_j h_j | mean_j
                // hidden_ji] . [W_h ; D] into `xl`, then added with c to their rows of acc. The second half was
                // reduced once, in the `Edges` step. A destination without edges would add a zero product (+0:
                // a product's sum starts from +0, so it is never -0) and no c, which changes nothing, so leaving
                // it out gives the same bits with fewer rows (on a real EP0 scene, 17% of the map relations'
                // rows: 83% of left's and right's).
                let active = &iarena[plan.active[ri].start..plan.active[ri].start + run.active];
                // With live rows, the destinations with edges among them.
                let rows = Rows::new(active, only(d));
                let na = rows.clone().count();
                let col = &iarena[plan.col[ri].start..plan.col[ri].start + run.edges];
                let pair = &mut b.t1[..na * 2 * h];
                mean_gather_rows(pair, 2 * h, b.h[s], rowptr, col, h, rows.clone());
                let start = plan.hid[ri].start - hid_base;
                let means = &hid[start..start + n[d] * h];
                for (p, r) in pair.chunks_exact_mut(2 * h).zip(rows.clone()) {
                    p[h..].copy_from_slice(&means[r * h..(r + 1) * h]);
                }
                let msg = &mut b.xl[..na * h];
                gemm.matmul(
                    MatMut::dense(msg, na, h),
                    Mat::dense(pair, na, 2 * h).into(),
                    Mat::dense(m.d(fold, 2 * h * h), 2 * h, h),
                    false,
                );
                let bias = m.d(fold + 2 * h * h, h);
                let acc = &mut b.acc[d][..n[d] * h];
                for (msg, r) in msg.chunks_exact(h).zip(rows) {
                    let row = &mut acc[r * h..(r + 1) * h];
                    // (acc + product) + c, in the order of the accumulating product and the bias before.
                    for ((o, &v), &c) in row.iter_mut().zip(msg).zip(bias) {
                        *o = (*o + v) + c;
                    }
                }
            }
            RelWeights::Gat(w) => {
                let hid = gat_hidden(m, plan, g, iarena, hid, hid_base, ri, run.edges);
                let ccol = &iarena[plan.ccol[ri].start..plan.ccol[ri].start + run.edges];
                let slist = &iarena[plan.src_list[ri].start..plan.src_list[ri].start + run.compact];
                let active = &iarena[plan.active[ri].start..plan.active[ri].start + run.active];
                gat_relation(
                    gemm,
                    b,
                    GatArgs {
                        s,
                        d,
                        n_dst: n[d],
                        rowptr,
                        ccol,
                        slist,
                        active,
                        hid,
                        w,
                        fold,
                        heads,
                        slope,
                    },
                    m,
                    true,
                );
            }
        }
    }
    for (p, &t) in cfg.stage_dst_types(stage).iter().enumerate() {
        let ti = t.index();
        let norm = layer.norm(cfg, stage, p);
        let (gamma, beta) = (m.t(norm.gamma()), m.t(norm.beta()));
        let eps = cfg.layer_norm_eps;
        match only(ti) {
            None => residual_relu_norm(
                &mut b.h[ti][..n[ti] * h],
                &b.acc[ti][..n[ti] * h],
                n[ti],
                h,
                gamma,
                beta,
                eps,
            ),
            Some(rows) => {
                for &r in rows {
                    let span = r as usize * h..(r as usize + 1) * h;
                    let (out, acc) = (&mut b.h[ti][span.clone()], &b.acc[ti][span]);
                    residual_relu_norm(out, acc, 1, h, gamma, beta, eps);
                }
            }
        }
    }
}

/// The destination rows an eGCN product runs over: those with edges (`active`, ascending), or with `live`
/// (ascending too) those of them in it.
#[derive(Clone)]
struct Rows<'a> {
    active: &'a [u32],
    live: Option<&'a [u32]>,
}

impl<'a> Rows<'a> {
    fn new(active: &'a [u32], live: Option<&'a [u32]>) -> Self {
        Rows { active, live }
    }
}

impl Iterator for Rows<'_> {
    type Item = usize;

    fn next(&mut self) -> Option<usize> {
        loop {
            let (&a, rest) = self.active.split_first()?;
            self.active = rest;
            let Some(live) = self.live.as_mut() else {
                return Some(a as usize);
            };
            // Skip the live rows below a; a is kept if it is the next one.
            while let Some((&l, more)) = live.split_first() {
                if l >= a {
                    break;
                }
                *live = more;
            }
            match live.first() {
                Some(&l) if l == a => return Some(a as usize),
                Some(_) => {}
                None => return None,
            }
        }
    }
}

/// The edge MLP hidden layers of every relation (one region of the arena, read-only after the graph phase).
/// The first layer of relation `i`'s edge MLP over its edges in CSR order: row `k` is
/// `relu(attr[perm[k]] . W1 + b1)` (the attr width is 3 or 5).
struct EdgeHidden<'a> {
    attr: &'a [f32],
    perm: &'a [u32],
    d: usize,
    w1: &'a [f32],
    b1: &'a [f32],
}

impl<'a> EdgeHidden<'a> {
    fn new(
        m: &'a Model<'a>,
        g: &'a GraphInput<'_>,
        plan: &Plan,
        iarena: &'a [u32],
        i: usize,
        ne: usize,
    ) -> EdgeHidden<'a> {
        let l0 = m.lay.edge_embed[i].l0();
        EdgeHidden {
            attr: g.edges[i].attr,
            perm: &iarena[plan.perm[i].start..plan.perm[i].start + ne],
            d: m.cfg.relation(i).edge_dim(),
            w1: m.t(l0.w()),
            b1: m.t(l0.b()),
        }
    }

    fn row(&self, k: usize, row: &mut [f32]) {
        let (d, h) = (self.d, row.len());
        let a = &self.attr[self.perm[k] as usize * d..(self.perm[k] as usize + 1) * d];
        // Per element: sum over c in order, then the bias (as a Linear does); written column-wise so that it
        // vectorises over the output.
        row.iter_mut().for_each(|v| *v = 0.0);
        for (c, &av) in a.iter().enumerate() {
            for (v, &w) in row.iter_mut().zip(&self.w1[c * h..(c + 1) * h]) {
                *v += av * w;
            }
        }
        for (v, &bv) in row.iter_mut().zip(self.b1) {
            let s = *v + bv;
            *v = if s < 0.0 { 0.0 } else { s };
        }
    }
}

/// The hidden rows of GATv2 relation `ri` (its `ne` edges, CSR order), rebuilt in the plan's `edge_hid` region:
/// a few multiply-adds per element (3 or 5), against the H that the edge projection reading them spends, so
/// rebuilding costs about 3% of that product and saves keeping every relation's rows for the whole pass.
#[allow(clippy::too_many_arguments)]
fn gat_hidden<'h>(
    m: &Model<'_>,
    plan: &Plan,
    g: &GraphInput<'_>,
    iarena: &[u32],
    hid: &'h mut [f32],
    hid_base: usize,
    ri: usize,
    ne: usize,
) -> &'h [f32] {
    let h = m.cfg.hidden as usize;
    let mlp = EdgeHidden::new(m, g, plan, iarena, ri, ne);
    let start = plan.edge_hid.start - hid_base;
    let rows = &mut hid[start..start + ne * h];
    for (k, row) in rows.chunks_exact_mut(h).enumerate() {
        mlp.row(k, row);
    }
    rows
}

struct GatArgs<'a> {
    s: usize,
    d: usize,
    n_dst: usize,
    rowptr: &'a [u32],
    ccol: &'a [u32],
    slist: &'a [u32],
    active: &'a [u32],
    hid: &'a [f32],
    /// The relation's weights.
    w: Gat,
    /// Offset of its folded edge projection in the derived buffer.
    fold: usize,
    heads: usize,
    slope: f32,
}

/// One GATv2 relation added into `b.acc[d]`; with `bias_all`, its bias is added to every destination row.
fn gat_relation<G: Gemm>(
    gemm: &mut G,
    b: &mut Bufs<'_>,
    a: GatArgs<'_>,
    m: &Model<'_>,
    bias_all: bool,
) {
    let h = m.cfg.hidden as usize;
    let (nc, na, ne) = (a.slist.len(), a.active.len(), a.ccol.len());
    // Sources that appear in the relation's edges, projected with lin_l (bias included: it is the message).
    for (p, &s) in a.slist.iter().enumerate() {
        b.t1[p * h..(p + 1) * h].copy_from_slice(&b.h[a.s][s as usize * h..(s as usize + 1) * h]);
    }
    gemm.matmul(
        MatMut::dense(b.xl, nc, h),
        Mat::dense(b.t1, nc, h).into(),
        Mat::dense(m.t(a.w.lin_l().w()), h, h),
        false,
    );
    add_bias(b.xl, nc, h, h, m.t(a.w.lin_l().b()));
    // Destinations with edges, projected with lin_r.
    for (p, &d) in a.active.iter().enumerate() {
        b.t1[p * h..(p + 1) * h].copy_from_slice(&b.h[a.d][d as usize * h..(d as usize + 1) * h]);
    }
    gemm.matmul(
        MatMut::dense(b.xr, na, h),
        Mat::dense(b.t1, na, h).into(),
        Mat::dense(m.t(a.w.lin_r().w()), h, h),
        false,
    );
    add_bias(b.xr, na, h, h, m.t(a.w.lin_r().b()));
    // Edge projections from the edge MLP's hidden layer (its last layer folded in).
    gemm.matmul(
        MatMut::dense(b.ee, ne, h),
        Mat::dense(a.hid, ne, h).into(),
        Mat::dense(m.d(a.fold, h * h), h, h),
        false,
    );
    add_bias(b.ee, ne, h, h, m.d(a.fold + h * h, h));
    let acc = &mut b.acc[a.d][..a.n_dst * h];
    let ops = GatOperands {
        xl: b.xl,
        xr: b.xr,
        ee: b.ee,
        rowptr: a.rowptr,
        col: a.ccol,
        active: a.active,
        att: m.t(a.w.att()),
        heads: a.heads,
        slope: a.slope,
    };
    gemm.gat_aggregate(acc, &ops, b.scores);
    if bias_all {
        add_bias(acc, a.n_dst, h, h, m.t(a.w.bias()));
    }
}

fn conv_geom(l: &crate::config::ConvLayer) -> ConvGeom {
    ConvGeom::from(l)
}

#[allow(clippy::too_many_arguments)]
fn map_context<G: Gemm, P: Probe>(
    m: &Model<'_>,
    plan: &Plan,
    g: &GraphInput<'_>,
    n: &[usize; 3],
    iarena: &[u32],
    b: &mut Bufs<'_>,
    gemm: &mut G,
    probe: &mut P,
) {
    let cfg = &m.cfg;
    let h = cfg.hidden as usize;
    let latent = cfg.latent_dim();
    for t in 0..2 {
        let a = g.agents(t);
        if a.z_map.is_empty() {
            let [act0, act1] = &mut b.act;
            let enc = EncoderBufs {
                patch: &mut *b.patch,
                cols: &mut *b.cols,
                act: [&mut **act0, &mut **act1],
            };
            encode_into(
                m,
                plan,
                iarena,
                a.patches,
                n[t],
                &mut b.z[t][..n[t] * latent],
                enc,
                gemm,
            );
        } else {
            b.z[t][..n[t] * latent].copy_from_slice(a.z_map);
        }
        record(
            probe,
            format_args!("zmap.{}", NodeType::AGENTS[t].name()),
            n[t],
            latent,
            b.z[t],
        );
        // h <- relu([h ; z] . W1 + b1) . W2 + b2, with W1 split into its h rows and z rows.
        let ctx = m.lay.map_ctx[t];
        let (w1, b1) = (m.t(ctx.l0().w()), m.t(ctx.l0().b()));
        let (w2, b2) = (m.t(ctx.l2().w()), m.t(ctx.l2().b()));
        let rows = n[t];
        let hidden = &mut b.t1[..rows * h];
        gemm.matmul(
            MatMut::dense(hidden, rows, h),
            Mat::dense(b.h[t], rows, h).into(),
            Mat::dense(&w1[..h * h], h, h),
            false,
        );
        gemm.matmul(
            MatMut::dense(hidden, rows, h),
            Mat::dense(b.z[t], rows, latent).into(),
            Mat::dense(&w1[h * h..], latent, h),
            true,
        );
        add_bias(hidden, rows, h, h, b1);
        crate::kernels::act::relu(hidden);
        gemm.matmul(
            MatMut::dense(&mut b.h[t][..rows * h], rows, h),
            Mat::dense(hidden, rows, h).into(),
            Mat::dense(w2, h, h),
            false,
        );
        add_bias(&mut b.h[t][..rows * h], rows, h, h, b2);
        record(
            probe,
            format_args!("ctx.{}", NodeType::AGENTS[t].name()),
            rows,
            h,
            b.h[t],
        );
    }
}

fn anchors<G: Gemm>(x: &mut CpuSteps<'_, '_, '_, G>) {
    let (m, plan, g, n, runs) = (x.m, x.plan, x.g, &x.n, &x.runs);
    let (iarena, b, gemm) = (&*x.iarena, &mut x.b, &mut *x.gemm);
    let (hid, hid_base) = (&mut *x.hid, x.hid_base);
    let cfg = &m.cfg;
    let h = cfg.hidden as usize;
    let k_modes = cfg.num_modes as usize;
    let cur = g.rb.cur;
    for (k, ri) in cfg.anchor_relations().enumerate() {
        let run = runs[ri];
        let rb = NodeType::Rb.index();
        // The rows that matter are the agents' tau = 0 nodes; zero them, aggregate, add the bias.
        for &c in cur {
            b.acc[rb][c as usize * h..(c as usize + 1) * h]
                .iter_mut()
                .for_each(|v| *v = 0.0);
        }
        let rowptr = &iarena[plan.rowptr[ri].start..plan.rowptr[ri].start + n[rb] + 1];
        let ccol = &iarena[plan.ccol[ri].start..plan.ccol[ri].start + run.edges];
        let slist = &iarena[plan.src_list[ri].start..plan.src_list[ri].start + run.compact];
        let active = &iarena[plan.active[ri].start..plan.active[ri].start + run.active];
        let w = m.lay.anchor[k];
        let fold = m.der.anchor_fold + k * (h * h + h);
        let hid = gat_hidden(m, plan, g, iarena, hid, hid_base, ri, run.edges);
        let args = GatArgs {
            s: NodeType::M.index(),
            d: rb,
            n_dst: n[rb],
            rowptr,
            ccol,
            slist,
            active,
            hid,
            w,
            fold,
            heads: cfg.gat_heads as usize,
            slope: cfg.gat_negative_slope,
        };
        gat_relation(gemm, b, args, m, false);
        let acc = &b.acc[rb];
        let bias = m.t(w.bias());
        for (a, &c) in cur.iter().enumerate() {
            let z = &mut b.z_anchor[(a * k_modes + k) * h..(a * k_modes + k + 1) * h];
            if g.anchor_mask[a * k_modes + k] == 0 {
                z.iter_mut().for_each(|v| *v = 0.0);
            } else {
                for ((zv, &av), &bv) in z
                    .iter_mut()
                    .zip(&acc[c as usize * h..(c as usize + 1) * h])
                    .zip(bias)
                {
                    *zv = av + bv;
                }
            }
        }
    }
}

fn decode<G: Gemm>(
    m: &Model<'_>,
    g: &GraphInput<'_>,
    na: &[usize; 2],
    b: &mut Bufs<'_>,
    gemm: &mut G,
    out: &mut OutputBuffers<'_>,
) {
    let cfg = &m.cfg;
    let h = cfg.hidden as usize;
    let (k_modes, f) = (cfg.num_modes as usize, cfg.future_steps as usize);
    for t in 0..2 {
        let rows = na[t];
        if rows == 0 {
            continue;
        }
        let with_anchor = t == 0 && cfg.anchors;
        let x = g.agents(t).x;
        let cur = g.agents(t).cur;
        for k in 0..k_modes {
            let head = m.lay.heads[t][k];
            for (mlp, width, traj) in [(head.traj, 2 * f, true), (head.score, 1, false)] {
                let (w0, b0) = (m.t(mlp.l0().w()), m.t(mlp.l0().b()));
                let (w2, b2) = (m.t(mlp.l2().w()), m.t(mlp.l2().b()));
                let hidden = &mut b.head_hid[..rows * h];
                gemm.matmul(
                    MatMut::dense(hidden, rows, h),
                    Mat::dense(b.z_agent[t], rows, h).into(),
                    Mat::dense(&w0[..h * h], h, h),
                    false,
                );
                if with_anchor {
                    // z_anchor rows of mode k are strided by K rows.
                    gemm.matmul(
                        MatMut::dense(hidden, rows, h),
                        Mat::new(&b.z_anchor[k * h..], rows, h, k_modes * h).into(),
                        Mat::dense(&w0[h * h..], h, h),
                        true,
                    );
                }
                add_bias(hidden, rows, h, h, b0);
                crate::kernels::act::relu(hidden);
                let o = &mut b.head_out[..rows * width];
                gemm.matmul(
                    MatMut::dense(o, rows, width),
                    Mat::dense(hidden, rows, h).into(),
                    Mat::dense(w2, h, width),
                    false,
                );
                add_bias(o, rows, width, width, b2);
                if traj {
                    for a in 0..rows {
                        let (px, py) = (x[cur[a] as usize * 4], x[cur[a] as usize * 4 + 1]);
                        let dst = &mut out.traj[t]
                            [(a * k_modes + k) * 2 * f..(a * k_modes + k + 1) * 2 * f];
                        for s in 0..f {
                            dst[2 * s] = px + o[a * width + 2 * s];
                            dst[2 * s + 1] = py + o[a * width + 2 * s + 1];
                        }
                    }
                } else {
                    for a in 0..rows {
                        out.score[t][a * k_modes + k] = o[a];
                    }
                }
            }
        }
        softmax_rows(
            &mut out.prob[t][..rows * k_modes],
            &out.score[t][..rows * k_modes],
            rows,
            k_modes,
        );
    }
}

/// Whether the first encoder layer reads this bit-packed patch directly ([`crate::kernels::conv::bit_conv`]):
/// when at most a tenth of its bits are set. `bit_conv`'s additions are the set fraction of the dense product's
/// multiply-adds, but each costs several times more (a load, an add and a store per output element, and the bit
/// walk's branches; `cargo bench --bench kernels -- first_layer`: about as fast as the dense layer at 10% set), so
/// denser patches take the dense product and a frame's worst case stays the dense one. Rendered map patches set
/// 3-8% (INTERACTION DR_USA_Intersection_EP0). The choice depends on the patch alone, so a patch's latent does.
fn takes_bit_conv(bits: &[u8]) -> bool {
    let set: usize = bits.iter().map(|b| b.count_ones() as usize).sum();
    10 * set <= bits.len() * 8
}

/// One convolution layer over a batch of `nb` HWC images by the dense product (indirect through the tap offsets
/// where the kernels prefer it, else im2col into `cols`), with bias and LeakyReLU.
struct DenseConv<'a> {
    geom: &'a ConvGeom,
    wt: &'a [f32],
    bias: &'a [f32],
    slope: f32,
    offsets: &'a [u32],
}

impl DenseConv<'_> {
    fn run<G: Gemm>(
        &self,
        gemm: &mut G,
        dst: &mut [f32],
        src: &[f32],
        nb: usize,
        cols: &mut [f32],
    ) {
        let geom = self.geom;
        let in_len = geom.in_px * geom.in_px * geom.in_ch;
        let rows = geom.out_px * geom.out_px;
        let out_len = rows * geom.out_ch;
        if gemm.prefers_indirect() {
            gemm.matmul(
                MatMut::dense(dst, nb * rows, geom.out_ch),
                Im2col::new(
                    src,
                    self.offsets,
                    nb * rows,
                    geom.k * geom.k,
                    geom.in_ch,
                    rows,
                    in_len,
                )
                .into(),
                Mat::dense(self.wt, (geom.k * geom.k) * geom.in_ch, geom.out_ch),
                false,
            );
            add_bias(dst, nb * rows, geom.out_ch, geom.out_ch, self.bias);
            crate::kernels::act::leaky_relu(dst, self.slope);
        } else {
            for p in 0..nb {
                conv2d(
                    gemm,
                    &mut dst[p * out_len..(p + 1) * out_len],
                    &src[p * in_len..(p + 1) * in_len],
                    geom,
                    self.wt,
                    self.bias,
                    self.slope,
                    cols,
                    self.offsets,
                );
            }
        }
    }
}

/// The map-encoder scratch regions of the arena.
struct EncoderBufs<'a> {
    patch: &'a mut [f32],
    cols: &'a mut [f32],
    act: [&'a mut [f32]; 2],
}

pub(crate) fn fill_taps(cfg: &crate::config::ModelConfig, plan: &Plan, iarena: &mut [u32]) {
    for (i, l) in cfg.map_encoder.layers().iter().enumerate() {
        crate::kernels::conv::tap_offsets(&mut iarena[plan.taps[i].clone()], &conv_geom(l));
    }
}

/// Encodes `n` bit-packed patches into `z` (`[n][latent]`), in batches of [`PATCH_BATCH`]. Every output element
/// of every layer is one reduction in a fixed order over that patch's own inputs, so a patch's latent does not
/// depend on the batch it is in.
#[allow(clippy::too_many_arguments)]
fn encode_into<G: Gemm>(
    m: &Model<'_>,
    plan: &Plan,
    iarena: &[u32],
    patches: &[u8],
    n: usize,
    z: &mut [f32],
    b: EncoderBufs<'_>,
    gemm: &mut G,
) {
    let cfg = &m.cfg;
    let me = &cfg.map_encoder;
    let (ch, px) = (me.channels as usize, me.patch_px as usize);
    let latent = cfg.latent_dim();
    let bytes = ch * px * px / 8;
    let layers = me.layers();
    let EncoderBufs { patch, cols, act } = b;
    let [a0, a1] = act;
    let bits_tables = m.d(m.der.enc_bits.0, m.der.enc_bits.1);
    let mut start = 0;
    while start < n {
        let nb = PATCH_BATCH.min(n - start);
        // Layer 0 reads each bit-packed patch itself where few bits are set (bit_conv: work in proportion to the
        // set bits) and unpacks the others for the dense product; then ping-pong: layer i >= 1 reads
        // act[1 - cur] and writes act[cur].
        let mut cur = 0usize;
        for (i, l) in layers.iter().enumerate() {
            let geom = conv_geom(l);
            let in_len = geom.in_px * geom.in_px * geom.in_ch;
            let out_len = geom.out_px * geom.out_px * geom.out_ch;
            let lin = m.lay.map_enc[i];
            let (wt, bias) = (m.t(lin.w()), m.t(lin.b()));
            let offsets = &iarena[plan.taps[i].clone()];
            let layer = DenseConv {
                geom: &geom,
                wt,
                bias,
                slope: me.leaky_slope,
                offsets,
            };
            if i == 0 {
                for p in 0..nb {
                    let node = start + p;
                    let bits = &patches[node * bytes..(node + 1) * bytes];
                    let dst = &mut a0[p * out_len..(p + 1) * out_len];
                    if takes_bit_conv(bits) {
                        gemm.bit_conv(dst, bits, &geom, bits_tables);
                        crate::kernels::act::leaky_relu(dst, me.leaky_slope);
                    } else {
                        let src = &mut patch[..in_len];
                        unpack_patch(src, bits, ch, px);
                        layer.run(gemm, dst, src, 1, cols);
                    }
                }
            } else {
                let (src, dst): (&[f32], &mut [f32]) = match cur {
                    0 => (&a1[..nb * in_len], &mut a0[..nb * out_len]),
                    _ => (&a0[..nb * in_len], &mut a1[..nb * out_len]),
                };
                layer.run(gemm, dst, src, nb, cols);
            }
            if i + 1 < layers.len() {
                cur = 1 - cur;
            }
        }
        // Flatten each last HWC activation in PyTorch's CHW order.
        let last = layers[layers.len() - 1];
        let (op, oc) = ((last.out_px * last.out_px) as usize, last.out_ch as usize);
        let act: &[f32] = if cur == 0 { a0 } else { a1 };
        for p in 0..nb {
            let zp = &mut z[(start + p) * latent..(start + p + 1) * latent];
            let a = &act[p * op * oc..(p + 1) * op * oc];
            for c in 0..oc {
                for q in 0..op {
                    zp[c * op + q] = a[q * oc + c];
                }
            }
        }
        start += nb;
    }
}

/// The number of patches in `patches` when it holds whole bit-packed patches of `cfg`'s map encoder and `z` one
/// latent per patch: the checks of every backend's `encode_patches`.
pub fn check_patches(
    cfg: &crate::config::ModelConfig,
    patches: &[u8],
    z: &[f32],
) -> Result<usize, ForwardError> {
    if !cfg.map_ae {
        return Err(ForwardError::Shape {
            what: "patches (the model has no map encoder)",
            relation: None,
            len: patches.len(),
            expected: 0,
        });
    }
    let bytes = super::device::patch_bytes(cfg);
    let n = patches.len() / bytes.max(1);
    shape_err("patches", None, patches.len(), n * bytes)?;
    shape_err("z_map", None, z.len(), n * cfg.latent_dim())?;
    Ok(n)
}

/// Map latents of `n` bit-packed patches (`[node][channel][row][px / 8]`) into `z` (`[n][latent]`), with the
/// arena of a forward pass as scratch: exactly the latents [`forward`] computes for those patches, whatever
/// batch they come in. For callers that cache latents across frames.
pub fn encode_patches<G: Gemm>(
    m: &Model<'_>,
    plan: &Plan,
    patches: &[u8],
    z: &mut [f32],
    arena: &mut [f32],
    iarena: &mut [u32],
    gemm: &mut G,
) -> Result<(), ForwardError> {
    let cfg = &m.cfg;
    let n = check_patches(cfg, patches, z)?;
    if arena.len() < plan.f32_len || iarena.len() < plan.u32_len {
        return Err(ForwardError::Arena);
    }
    fill_taps(cfg, plan, iarena);
    let [patch, cols, act0, act1] =
        carve(arena, [&plan.patch, &plan.cols, &plan.act[0], &plan.act[1]]);
    let enc = EncoderBufs {
        patch,
        cols,
        act: [act0, act1],
    };
    encode_into(m, plan, iarena, patches, n, z, enc, gemm);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::Rows;
    use std::vec::Vec;

    #[test]
    fn rows_are_the_active_ones_or_those_also_live() {
        let active = [0u32, 2, 3, 7, 9];
        let all: Vec<usize> = Rows::new(&active, None).collect();
        assert_eq!(all, [0, 2, 3, 7, 9]);
        let both: Vec<usize> = Rows::new(&active, Some(&[1, 2, 7, 8, 9, 12])).collect();
        assert_eq!(both, [2, 7, 9]);
        assert_eq!(Rows::new(&active, Some(&[])).count(), 0);
        assert_eq!(Rows::new(&[], Some(&[1, 2])).count(), 0);
        assert_eq!(Rows::new(&active, Some(&[10, 11])).count(), 0);
    }
}
