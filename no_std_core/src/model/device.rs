//! The forward pass lowered to a device program: the [`Schedule`]'s steps as a list of kernel launches ([`Op`])
//! over three flat buffers, for an executor that runs them on a GPU (the root crate's wgpu backend).
//!
//! Buffers (element offsets, never bytes):
//! - `W` (f32, read-only): the model's tensors as bound (`flat`), then the derived tensors ([`Model::derived_len`]);
//! - `F` (f32, read-write): the CPU arena's layout ([`Plan`]: every step writes the same regions it writes on the
//!   CPU, as [`super::schedule::Step::regions`] lists them), then the frame's float inputs and the outputs
//!   ([`DeviceLayout`]);
//! - `U` (u32, read-only on the device): the CPU integer arena (CSR, tap offsets), then the frame's integer inputs.
//!
//! The integer work of a frame (input checks, the CSR of every relation) runs on the host, in [`prepare`], with
//! the CPU backend's own code; everything in floating point is an [`Op`]. [`program`] emits, for a prepared
//! frame, every launch in schedule order; launches run in that order, each seeing the writes of the ones before.
//!
//! Every op is defined so that each output element is computed by one invocation as one reduction in a fixed
//! order (ascending `k`, ascending edge), with no atomics: the same device gives the same bits every run.
//! The parameter words of each kernel are its `*Op` struct's fields in declaration order (the WGSL reads them by
//! position; src/gpu/kernels.wgsl mirrors each struct).

use super::forward::{check_input, fill_taps, relation_csr, ForwardError, NoProbe, Probe, RelRun};
use super::plan::{Plan, PATCH_BATCH};
use super::schedule::{run_schedule, Schedule, Step, Steps};
use super::{stage_index, Model};
use crate::config::ModelConfig;
use crate::manifest::{Gat, RelWeights};
use crate::model::input::GraphInput;
use crate::schema::{NodeType, Stage, MAX_RELATIONS};

/// "No buffer" in an optional offset parameter.
pub const NONE: u32 = u32::MAX;
/// Parameter words per op (one 128-byte uniform block).
pub const PARAMS: usize = 32;

/// The kernels a program launches (entry points of the device's shader module, [`Kernel::entry`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kernel {
    Gemm,
    MeanGather,
    Gat,
    Norm,
    GatherRows,
    AddRows,
    ZeroRows,
    Unpack,
    Flatten,
    Traj,
    Score,
    Softmax,
}

impl Kernel {
    pub const ALL: [Kernel; 12] = [
        Kernel::Gemm,
        Kernel::MeanGather,
        Kernel::Gat,
        Kernel::Norm,
        Kernel::GatherRows,
        Kernel::AddRows,
        Kernel::ZeroRows,
        Kernel::Unpack,
        Kernel::Flatten,
        Kernel::Traj,
        Kernel::Score,
        Kernel::Softmax,
    ];

    /// The shader entry point's name.
    pub fn entry(self) -> &'static str {
        match self {
            Kernel::Gemm => "gemm",
            Kernel::MeanGather => "mean_gather",
            Kernel::Gat => "gat",
            Kernel::Norm => "norm",
            Kernel::GatherRows => "gather_rows",
            Kernel::AddRows => "add_rows",
            Kernel::ZeroRows => "zero_rows",
            Kernel::Unpack => "unpack",
            Kernel::Flatten => "flatten",
            Kernel::Traj => "traj",
            Kernel::Score => "score",
            Kernel::Softmax => "softmax",
        }
    }

    /// Its position in [`Kernel::ALL`].
    pub fn index(self) -> usize {
        self as usize
    }
}

/// One launch: `threads` invocations (each computes what its kernel's doc says for one index) with parameters.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Op {
    pub kernel: Kernel,
    pub threads: u32,
    pub params: [u32; PARAMS],
}

fn op(kernel: Kernel, threads: usize, words: &[u32]) -> Op {
    let mut params = [0u32; PARAMS];
    params[..words.len()].copy_from_slice(words);
    Op {
        kernel,
        threads: threads as u32,
        params,
    }
}

/// Activation applied in a [`GemmOp`]'s store.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Act {
    None = 0,
    Relu = 1,
    Leaky = 2,
}

/// `C[r, j] = act((accumulate ? C[r, j] : 0) + sum_{kk < k} A[r, kk] * B[kk, j] + bias[j])` for `r < rows`,
/// `j < n`, the sum an ascending chain of fused multiply-adds. `B` (`[k][n]`, dense) and the bias are in `W`;
/// `A` and `C` in `F`. `A[r, kk]` is `F[a + row(r) * lda + kk]` with `row(r) = U[a_idx + r]` (or `r` when
/// `a_idx` is [`NONE`]); in im2col form (`taps` not [`NONE`]) it is `F[a + img * img_stride + U[taps + (r %
/// img_rows) * ntaps + kk / ch] + kk % ch]` with `img = r / img_rows`, or 0 where that tap offset is the padding
/// mark. With `bias_rowptr` set, the bias is added only to rows `r` with `U[bias_rowptr + r + 1] >
/// U[bias_rowptr + r]` (eGCN: destinations with edges).
#[derive(Clone, Copy, Debug)]
pub struct GemmOp {
    pub rows: u32,
    pub n: u32,
    pub k: u32,
    pub a: u32,
    pub lda: u32,
    pub a_idx: u32,
    pub b: u32,
    pub c: u32,
    pub ldc: u32,
    pub bias: u32,
    pub act: Act,
    pub slope: f32,
    pub accumulate: bool,
    pub bias_rowptr: u32,
    pub taps: u32,
    pub ntaps: u32,
    pub ch: u32,
    pub img_rows: u32,
    pub img_stride: u32,
}

impl GemmOp {
    /// `C = A . B` over dense rows, nothing else.
    fn dense(rows: usize, n: usize, k: usize, a: u32, b: u32, c: u32) -> GemmOp {
        GemmOp {
            rows: rows as u32,
            n: n as u32,
            k: k as u32,
            a,
            lda: k as u32,
            a_idx: NONE,
            b,
            c,
            ldc: n as u32,
            bias: NONE,
            act: Act::None,
            slope: 0.0,
            accumulate: false,
            bias_rowptr: NONE,
            taps: NONE,
            ntaps: 0,
            ch: 0,
            img_rows: 1,
            img_stride: 0,
        }
    }

    fn bias(self, bias: u32) -> GemmOp {
        GemmOp { bias, ..self }
    }

    fn relu(self) -> GemmOp {
        GemmOp {
            act: Act::Relu,
            ..self
        }
    }

    fn accumulate(self) -> GemmOp {
        GemmOp {
            accumulate: true,
            ..self
        }
    }

    fn rows_from(self, a_idx: u32) -> GemmOp {
        GemmOp { a_idx, ..self }
    }

    fn op(&self) -> Op {
        op(
            Kernel::Gemm,
            self.rows as usize * self.n as usize,
            &[
                self.rows,
                self.n,
                self.k,
                self.a,
                self.lda,
                self.a_idx,
                self.b,
                self.c,
                self.ldc,
                self.bias,
                self.act as u32,
                self.slope.to_bits(),
                self.accumulate as u32,
                self.bias_rowptr,
                self.taps,
                self.ntaps,
                self.ch,
                self.img_rows,
                self.img_stride,
            ],
        )
    }
}

/// Where the frame's inputs and outputs sit after the arenas in `F` and `U`.
#[derive(Clone, Copy, Debug)]
pub struct DeviceLayout {
    /// Node features `[x, y, vx, vy]` of rb, nrb and `[x, y, dx, dy]` of map nodes.
    pub x: [u32; 3],
    /// Raw edge attributes of every relation, in input order.
    pub attr: [u32; MAX_RELATIONS],
    /// Caller-given map latents of rb and nrb nodes (map-AE variant).
    pub z_map: [u32; 2],
    /// Outputs per agent type: trajectories, raw scores, probabilities ([`Plan::output_lens`] each).
    pub traj: [u32; 2],
    pub score: [u32; 2],
    pub prob: [u32; 2],
    /// `F`'s length, and where the outputs start (they run to the end).
    pub f_len: usize,
    pub out_start: usize,
    /// In `U`: `tau` and `cur` per agent type, the anchor mask (one word per entry), the bit-packed patches per
    /// agent type (four bytes per word, little-endian).
    pub tau: [u32; 2],
    pub cur: [u32; 2],
    pub mask: u32,
    pub patches: [u32; 2],
    pub u_len: usize,
    /// `W`: where the derived tensors start (the bound tensors' total length), and its length.
    pub derived: usize,
    pub w_len: usize,
}

impl DeviceLayout {
    /// The layout for `plan`; `flat_len` and `derived_len` are the lengths of the bound tensors and the derived
    /// buffer. `None` when an offset would not fit a `u32` (a capacity too large for a device program).
    pub fn new(
        cfg: &ModelConfig,
        plan: &Plan,
        flat_len: usize,
        derived_len: usize,
    ) -> Option<DeviceLayout> {
        let nodes = plan.nodes;
        let mut f = plan.f32_len;
        let take = |at: &mut usize, n: usize| -> Option<u32> {
            let start = u32::try_from(*at).ok()?;
            *at = at.checked_add(n)?;
            u32::try_from(*at).ok()?;
            Some(start)
        };
        let mut x = [0u32; 3];
        for t in 0..3 {
            x[t] = take(&mut f, nodes[t] * 4)?;
        }
        let mut attr = [0u32; MAX_RELATIONS];
        for (i, a) in attr.iter_mut().enumerate().take(cfg.num_relations()) {
            *a = take(
                &mut f,
                plan.cap.edges[i] as usize * cfg.relation(i).edge_dim(),
            )?;
        }
        let latent = if cfg.map_ae { cfg.latent_dim() } else { 0 };
        let z_map = [
            take(&mut f, nodes[0] * latent)?,
            take(&mut f, nodes[1] * latent)?,
        ];
        let out_start = f;
        let lens = plan.output_lens(cfg);
        let mut traj = [0u32; 2];
        let mut score = [0u32; 2];
        let mut prob = [0u32; 2];
        for t in 0..2 {
            traj[t] = take(&mut f, lens[t].0)?;
            score[t] = take(&mut f, lens[t].1)?;
            prob[t] = take(&mut f, lens[t].1)?;
        }
        let mut u = plan.u32_len;
        let tau = [take(&mut u, nodes[0])?, take(&mut u, nodes[1])?];
        let agents = plan.cap.agents.map(|a| a as usize);
        let cur = [take(&mut u, agents[0])?, take(&mut u, agents[1])?];
        let mask = take(&mut u, agents[0] * cfg.num_modes as usize)?;
        let words = if cfg.map_ae { patch_bytes(cfg) / 4 } else { 0 };
        let patches = [
            take(&mut u, nodes[0] * words)?,
            take(&mut u, nodes[1] * words)?,
        ];
        let mut w = flat_len;
        let derived = take(&mut w, derived_len)? as usize;
        Some(DeviceLayout {
            x,
            attr,
            z_map,
            traj,
            score,
            prob,
            f_len: f,
            out_start,
            tau,
            cur,
            mask,
            patches,
            u_len: u,
            derived,
            w_len: w,
        })
    }
}

/// Bytes of one bit-packed patch (a multiple of 8: the patch side is a multiple of 8).
pub fn patch_bytes(cfg: &ModelConfig) -> usize {
    let me = &cfg.map_encoder;
    (me.channels * me.patch_px * me.patch_px / 8) as usize
}

/// The counts of a prepared frame, which [`program`] lowers.
#[derive(Clone, Copy, Debug)]
pub struct Frame {
    pub(crate) n: [usize; 3],
    pub(crate) runs: [RelRun; MAX_RELATIONS],
    pub(crate) agents: [usize; 2],
    /// Whether the caller gave the map latents of rb / nrb nodes (then the encoder does not run for them).
    pub(crate) z_given: [bool; 2],
}

impl Frame {
    /// Nodes per type (rb, nrb, map).
    pub fn nodes(&self) -> [usize; 3] {
        self.n
    }

    /// Agents per type (rb, nrb).
    pub fn agents(&self) -> [usize; 2] {
        self.agents
    }

    /// The largest frame `plan` holds, with every map latent left to the encoder: its program is the longest.
    pub fn capacity(cfg: &ModelConfig, plan: &Plan) -> Frame {
        let n = plan.nodes;
        let mut runs = [RelRun::default(); MAX_RELATIONS];
        for (i, r) in runs.iter_mut().enumerate().take(cfg.num_relations()) {
            let rel = cfg.relation(i);
            let e = plan.cap.edges[i] as usize;
            *r = RelRun {
                edges: e,
                compact: n[rel.src.index()].min(e),
                active: n[rel.dst.index()].min(e),
            };
        }
        Frame {
            n,
            runs,
            agents: plan.cap.agents.map(|a| a as usize),
            z_given: [false; 2],
        }
    }
}

/// Checks `g` against the plan (the CPU backend's checks, same errors) and builds, in `iarena` (at least
/// `plan.u32_len`), the CSR of every relation and the encoder's tap offsets: everything integer a frame needs.
pub fn prepare(
    m: &Model<'_>,
    plan: &Plan,
    g: &GraphInput<'_>,
    iarena: &mut [u32],
) -> Result<Frame, ForwardError> {
    // The device reads per-edge eGCN rows: a CPU layout (per-destination means) is not its plan.
    if iarena.len() < plan.u32_len || plan.cpu_layout {
        return Err(ForwardError::Arena);
    }
    let cfg = &m.cfg;
    let n = check_input(m, plan, g)?;
    let mut runs = [RelRun::default(); MAX_RELATIONS];
    for (i, run) in runs.iter_mut().enumerate().take(cfg.num_relations()) {
        *run = relation_csr(cfg, plan, g, &n, iarena, i);
    }
    if cfg.map_ae {
        fill_taps(cfg, plan, iarena);
    }
    Ok(Frame {
        n,
        runs,
        agents: [g.rb.cur.len(), g.nrb.cur.len()],
        z_given: [!g.rb.z_map.is_empty(), !g.nrb.z_map.is_empty()],
    })
}

/// Writes the map encoder's tap offsets into their regions of `iarena` (at least `plan.u32_len`): the integer
/// data [`encoder_program`] reads, which depends on the model alone.
pub fn encoder_taps(cfg: &ModelConfig, plan: &Plan, iarena: &mut [u32]) {
    if cfg.map_ae {
        fill_taps(cfg, plan, iarena);
    }
}

/// Receives a program's ops.
pub trait Sink {
    /// Takes one op; `Err(())` when full (the caller sized it with [`max_ops`]).
    fn push(&mut self, op: Op) -> Result<(), ProgramFull>;
}

/// A sink ran out of room: sized below [`max_ops`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ProgramFull;

/// Counts ops (for [`max_ops`]).
struct Count(usize);

impl Sink for Count {
    fn push(&mut self, _op: Op) -> Result<(), ProgramFull> {
        self.0 += 1;
        Ok(())
    }
}

/// The most ops [`program`] emits for any frame `plan` holds (the capacity frame's count: every op is either
/// independent of the counts or skipped when its count is zero, and the encoder's batches grow with nodes).
pub fn max_ops(m: &Model<'_>, plan: &Plan, lay: &DeviceLayout) -> usize {
    let mut c = Count(0);
    let Ok(()) = program(m, plan, lay, &Frame::capacity(&m.cfg, plan), &mut c) else {
        unreachable!("counting never fails")
    };
    c.0
}

/// Emits the ops of `frame`'s forward pass into `sink`, in schedule order.
pub fn program<S: Sink>(
    m: &Model<'_>,
    plan: &Plan,
    lay: &DeviceLayout,
    frame: &Frame,
    sink: &mut S,
) -> Result<(), ProgramFull> {
    let mut l = Lower {
        m,
        plan,
        lay,
        f: frame,
        sink,
    };
    run_schedule(&Schedule::new(&m.cfg), &mut l, &mut NoProbe)
}

/// The ops that encode `count` patches placed at `U[lay.patches[0]]` into `z_map`'s rb region
/// (`F[lay.z_map[0]]`, `count` rows): the map encoder alone, as [`program`] runs it. `count` at most the rb
/// node capacity.
pub fn encoder_program<S: Sink>(
    m: &Model<'_>,
    plan: &Plan,
    lay: &DeviceLayout,
    count: usize,
    sink: &mut S,
) -> Result<(), ProgramFull> {
    let frame = Frame::capacity(&m.cfg, plan);
    let mut l = Lower {
        m,
        plan,
        lay,
        f: &frame,
        sink,
    };
    l.encode(lay.patches[0], count, lay.z_map[0])
}

struct Lower<'a, 'm, S: Sink> {
    m: &'a Model<'m>,
    plan: &'a Plan,
    lay: &'a DeviceLayout,
    f: &'a Frame,
    sink: &'a mut S,
}

fn u(x: usize) -> u32 {
    x as u32
}

impl<S: Sink> Steps for Lower<'_, '_, S> {
    type Error = ProgramFull;

    fn run<P: Probe>(&mut self, step: Step, _probe: &mut P) -> Result<(), ProgramFull> {
        match step {
            Step::Edges { relation } => self.edges(relation as usize),
            Step::Embed { ty } => self.embed(ty),
            Step::Hetero { stage, layer } => self.hetero(stage, layer as usize),
            Step::MapContext => self.map_context(),
            Step::Gather => self.gather(),
            Step::Anchors => self.anchors(),
            Step::Decode => self.decode(),
        }
    }
}

impl<S: Sink> Lower<'_, '_, S> {
    /// `W` offset of bound tensor `i`.
    fn wt(&self, i: usize) -> u32 {
        u(self.m.ranges[i].0)
    }

    /// `W` offset of a derived tensor.
    fn wd(&self, off: usize) -> u32 {
        u(self.lay.derived + off)
    }

    fn h(&self) -> usize {
        self.m.cfg.hidden as usize
    }

    fn push(&mut self, op: Op) -> Result<(), ProgramFull> {
        if op.threads == 0 {
            return Ok(());
        }
        self.sink.push(op)
    }

    fn gemm(&mut self, g: GemmOp) -> Result<(), ProgramFull> {
        self.push(g.op())
    }

    fn edges(&mut self, i: usize) -> Result<(), ProgramFull> {
        let (cfg, plan) = (&self.m.cfg, self.plan);
        let h = self.h();
        let d = cfg.relation(i).edge_dim();
        let l0 = self.m.lay.edge_embed[i].l0();
        let ne = self.f.runs[i].edges;
        let g = GemmOp::dense(
            ne,
            h,
            d,
            self.lay.attr[i],
            self.wt(l0.w()),
            u(plan.hid[i].start),
        )
        .rows_from(u(plan.perm[i].start))
        .bias(self.wt(l0.b()))
        .relu();
        self.gemm(g)
    }

    fn embed(&mut self, t: NodeType) -> Result<(), ProgramFull> {
        let (plan, h, ti) = (self.plan, self.h(), t.index());
        let rows = self.f.n[ti];
        let emb = self.m.lay.node_embed[ti];
        let t1 = u(plan.t1.start);
        let hb = u(plan.h[ti].start);
        self.gemm(
            GemmOp::dense(rows, h, 4, self.lay.x[ti], self.wt(emb.l0().w()), t1)
                .bias(self.wt(emb.l0().b()))
                .relu(),
        )?;
        self.gemm(
            GemmOp::dense(rows, h, h, t1, self.wt(emb.l2().w()), hb).bias(self.wt(emb.l2().b())),
        )?;
        if t != NodeType::M {
            let te = self.wd(self.m.der.te[ti]);
            self.push(op(
                Kernel::AddRows,
                rows * h,
                &[u(rows), u(h), hb, te, self.lay.tau[ti]],
            ))?;
        }
        Ok(())
    }

    fn hetero(&mut self, stage: Stage, l: usize) -> Result<(), ProgramFull> {
        let m = self.m;
        let cfg = &m.cfg;
        let (plan, h, n) = (self.plan, self.h(), self.f.n);
        let si = stage_index(stage);
        let hh = super::fold_len(h);
        for &t in cfg.stage_dst_types(stage) {
            let ti = t.index();
            let root = m.der.root[si][l][ti];
            let acc = u(plan.acc[ti].start);
            // Without an eGCN relation into the type, the root term is zero: a product over k = 0 writes zeros.
            let (k, b) = if root == usize::MAX {
                (0, 0)
            } else {
                (h, self.wd(root))
            };
            let mut g = GemmOp::dense(n[ti], h, k, u(plan.h[ti].start), b, acc);
            g.lda = h as u32;
            self.gemm(g)?;
        }
        let layer = m.lay.layer[si][l];
        for (pos, (ri, w)) in layer.relations(cfg, stage).enumerate() {
            let r = cfg.relation(ri);
            let (s, d) = (r.src.index(), r.dst.index());
            let run = self.f.runs[ri];
            let fold = m.der.fold[si][l] + pos * hh;
            match w {
                RelWeights::Egcn(_) => {
                    let pair = u(plan.t1.start);
                    self.push(op(
                        Kernel::MeanGather,
                        n[d] * 2 * h,
                        &[
                            u(n[d]),
                            u(h),
                            u(plan.rowptr[ri].start),
                            u(plan.col[ri].start),
                            u(plan.h[s].start),
                            u(plan.hid[ri].start),
                            pair,
                        ],
                    ))?;
                    let mut g =
                        GemmOp::dense(n[d], h, 2 * h, pair, self.wd(fold), u(plan.acc[d].start))
                            .accumulate()
                            .bias(self.wd(fold + 2 * h * h));
                    g.bias_rowptr = u(plan.rowptr[ri].start);
                    self.gemm(g)?;
                }
                RelWeights::Gat(w) => {
                    self.gat(ri, s, d, run, w, self.wd(fold), u(plan.acc[d].start))?;
                    self.push(op(
                        Kernel::AddRows,
                        n[d] * h,
                        &[u(n[d]), u(h), u(plan.acc[d].start), self.wt(w.bias()), NONE],
                    ))?;
                }
            }
        }
        for (p, &t) in cfg.stage_dst_types(stage).iter().enumerate() {
            let ti = t.index();
            let norm = layer.norm(cfg, stage, p);
            self.push(op(
                Kernel::Norm,
                n[ti],
                &[
                    u(n[ti]),
                    u(h),
                    u(plan.h[ti].start),
                    u(plan.acc[ti].start),
                    self.wt(norm.gamma()),
                    self.wt(norm.beta()),
                    cfg.layer_norm_eps.to_bits(),
                ],
            ))?;
        }
        Ok(())
    }

    /// One GATv2 relation's aggregation added into `F[acc]` (destination rows with edges only; the bias is the
    /// caller's). `fold`: the folded edge projection `D` then `c`.
    #[allow(clippy::too_many_arguments)]
    fn gat(
        &mut self,
        ri: usize,
        s: usize,
        d: usize,
        run: RelRun,
        w: Gat,
        fold: u32,
        acc: u32,
    ) -> Result<(), ProgramFull> {
        let cfg = &self.m.cfg;
        let (plan, h) = (self.plan, self.h());
        let heads = cfg.gat_heads as usize;
        let (xl, xr, ee) = (u(plan.xl.start), u(plan.xr.start), u(plan.ee.start));
        let mut g = GemmOp::dense(
            run.compact,
            h,
            h,
            u(plan.h[s].start),
            self.wt(w.lin_l().w()),
            xl,
        )
        .rows_from(u(plan.src_list[ri].start))
        .bias(self.wt(w.lin_l().b()));
        g.lda = h as u32;
        self.gemm(g)?;
        let mut g = GemmOp::dense(
            run.active,
            h,
            h,
            u(plan.h[d].start),
            self.wt(w.lin_r().w()),
            xr,
        )
        .rows_from(u(plan.active[ri].start))
        .bias(self.wt(w.lin_r().b()));
        g.lda = h as u32;
        self.gemm(g)?;
        self.gemm(
            GemmOp::dense(run.edges, h, h, u(plan.hid[ri].start), fold, ee).bias(fold + u(h * h)),
        )?;
        self.push(op(
            Kernel::Gat,
            run.active * heads,
            &[
                u(run.active),
                u(heads),
                u(h / heads),
                u(plan.rowptr[ri].start),
                u(plan.ccol[ri].start),
                u(plan.active[ri].start),
                xl,
                xr,
                ee,
                self.wt(w.att()),
                u(plan.scores.start),
                acc,
                cfg.gat_negative_slope.to_bits(),
            ],
        ))
    }

    /// The map encoder over `count` patches at `U[bits]` into `count` rows of latents at `F[z]`, in batches of
    /// [`PATCH_BATCH`] over the plan's encoder regions ([`Plan::for_device`]; of one patch over a CPU plan's).
    fn encode(&mut self, bits: u32, count: usize, z: u32) -> Result<(), ProgramFull> {
        let cfg = &self.m.cfg;
        let plan = self.plan;
        let me = &cfg.map_encoder;
        let (ch, px) = (me.channels as usize, me.patch_px as usize);
        let words = patch_bytes(cfg) / 4;
        let latent = cfg.latent_dim();
        let layers = me.layers();
        let mut start = 0;
        while start < count {
            // As many as the plan's unpack region holds (a device layout: the whole batch).
            let nb = plan.unpack_batch.clamp(1, PATCH_BATCH).min(count - start);
            let patch = u(plan.patch.start);
            self.push(op(
                Kernel::Unpack,
                nb * px * px * ch,
                &[u(nb), u(ch), u(px), bits + u(start * words), patch],
            ))?;
            let mut src = patch;
            let mut cur = 0usize;
            for (i, l) in layers.iter().enumerate() {
                let geom = crate::kernels::conv::ConvGeom::from(l);
                let in_len = geom.in_px * geom.in_px * geom.in_ch;
                let rows = geom.out_px * geom.out_px;
                let lin = self.m.lay.map_enc[i];
                let dst = u(plan.act[cur].start);
                self.gemm(GemmOp {
                    rows: u(nb * rows),
                    n: u(geom.out_ch),
                    k: u(geom.k * geom.k * geom.in_ch),
                    a: src,
                    lda: 0,
                    a_idx: NONE,
                    b: self.wt(lin.w()),
                    c: dst,
                    ldc: u(geom.out_ch),
                    bias: self.wt(lin.b()),
                    act: Act::Leaky,
                    slope: me.leaky_slope,
                    accumulate: false,
                    bias_rowptr: NONE,
                    taps: u(plan.taps[i].start),
                    ntaps: u(geom.k * geom.k),
                    ch: u(geom.in_ch),
                    img_rows: u(rows),
                    img_stride: u(in_len),
                })?;
                src = dst;
                if i + 1 < layers.len() {
                    cur = 1 - cur;
                }
            }
            let last = layers[layers.len() - 1];
            let (opx, oc) = ((last.out_px * last.out_px) as usize, last.out_ch as usize);
            self.push(op(
                Kernel::Flatten,
                nb * opx * oc,
                &[u(nb), u(opx), u(oc), src, z + u(start * latent)],
            ))?;
            start += nb;
        }
        Ok(())
    }

    fn map_context(&mut self) -> Result<(), ProgramFull> {
        let m = self.m;
        let cfg = &m.cfg;
        let (plan, h, n) = (self.plan, self.h(), self.f.n);
        let latent = cfg.latent_dim();
        for t in 0..2 {
            let z = u(plan.z[t].start);
            if self.f.z_given[t] {
                self.push(op(
                    Kernel::GatherRows,
                    n[t] * latent,
                    &[
                        u(n[t]),
                        u(latent),
                        z,
                        u(latent),
                        self.lay.z_map[t],
                        u(latent),
                        NONE,
                        NONE,
                        NONE,
                        0,
                    ],
                ))?;
            } else {
                self.encode(self.lay.patches[t], n[t], z)?;
            }
            let ctx = m.lay.map_ctx[t];
            let (w1, b1) = (self.wt(ctx.l0().w()), self.wt(ctx.l0().b()));
            let (w2, b2) = (self.wt(ctx.l2().w()), self.wt(ctx.l2().b()));
            let (hb, t1) = (u(plan.h[t].start), u(plan.t1.start));
            self.gemm(GemmOp::dense(n[t], h, h, hb, w1, t1))?;
            self.gemm(
                GemmOp::dense(n[t], h, latent, z, w1 + u(h * h), t1)
                    .accumulate()
                    .bias(b1)
                    .relu(),
            )?;
            self.gemm(GemmOp::dense(n[t], h, h, t1, w2, hb).bias(b2))?;
        }
        Ok(())
    }

    fn gather(&mut self) -> Result<(), ProgramFull> {
        let (plan, h) = (self.plan, self.h());
        for t in 0..2 {
            let rows = self.f.agents[t];
            self.push(op(
                Kernel::GatherRows,
                rows * h,
                &[
                    u(rows),
                    u(h),
                    u(plan.z_agent[t].start),
                    u(h),
                    u(plan.h[t].start),
                    u(h),
                    self.lay.cur[t],
                    NONE,
                    NONE,
                    0,
                ],
            ))?;
        }
        Ok(())
    }

    fn anchors(&mut self) -> Result<(), ProgramFull> {
        let m = self.m;
        let cfg = &m.cfg;
        let (plan, h) = (self.plan, self.h());
        let k_modes = cfg.num_modes as usize;
        let rb = NodeType::Rb.index();
        let na = self.f.agents[0];
        let acc = u(plan.acc[rb].start);
        for (k, ri) in cfg.anchor_relations().enumerate() {
            self.push(op(
                Kernel::ZeroRows,
                na * h,
                &[u(na), u(h), acc, self.lay.cur[0]],
            ))?;
            let w = m.lay.anchor[k];
            let fold = self.wd(m.der.anchor_fold + k * (h * h + h));
            self.gat(ri, NodeType::M.index(), rb, self.f.runs[ri], w, fold, acc)?;
            self.push(op(
                Kernel::GatherRows,
                na * h,
                &[
                    u(na),
                    u(h),
                    u(plan.z_anchor.start + k * h),
                    u(k_modes * h),
                    acc,
                    u(h),
                    self.lay.cur[0],
                    self.wt(w.bias()),
                    self.lay.mask + u(k),
                    u(k_modes),
                ],
            ))?;
        }
        Ok(())
    }

    fn decode(&mut self) -> Result<(), ProgramFull> {
        let m = self.m;
        let cfg = &m.cfg;
        let (plan, h) = (self.plan, self.h());
        let (k_modes, f) = (cfg.num_modes as usize, cfg.future_steps as usize);
        let (hid, out) = (u(plan.head_hid.start), u(plan.head_out.start));
        for t in 0..2 {
            let rows = self.f.agents[t];
            if rows == 0 {
                continue;
            }
            let with_anchor = t == 0 && cfg.anchors;
            let za = u(plan.z_agent[t].start);
            for k in 0..k_modes {
                let head = m.lay.heads[t][k];
                for (mlp, width, traj) in [(head.traj, 2 * f, true), (head.score, 1, false)] {
                    let (w0, b0) = (self.wt(mlp.l0().w()), self.wt(mlp.l0().b()));
                    let (w2, b2) = (self.wt(mlp.l2().w()), self.wt(mlp.l2().b()));
                    let first = GemmOp::dense(rows, h, h, za, w0, hid);
                    if with_anchor {
                        self.gemm(first)?;
                        let mut g = GemmOp::dense(
                            rows,
                            h,
                            h,
                            u(plan.z_anchor.start + k * h),
                            w0 + u(h * h),
                            hid,
                        )
                        .accumulate()
                        .bias(b0)
                        .relu();
                        g.lda = u(k_modes * h);
                        self.gemm(g)?;
                    } else {
                        self.gemm(first.bias(b0).relu())?;
                    }
                    self.gemm(GemmOp::dense(rows, width, h, hid, w2, out).bias(b2))?;
                    if traj {
                        self.push(op(
                            Kernel::Traj,
                            rows * width,
                            &[
                                u(rows),
                                u(f),
                                u(k_modes),
                                u(k),
                                self.lay.x[t],
                                self.lay.cur[t],
                                out,
                                self.lay.traj[t],
                            ],
                        ))?;
                    } else {
                        self.push(op(
                            Kernel::Score,
                            rows,
                            &[u(rows), u(k_modes), u(k), out, self.lay.score[t]],
                        ))?;
                    }
                }
            }
            self.push(op(
                Kernel::Softmax,
                rows,
                &[u(rows), u(k_modes), self.lay.score[t], self.lay.prob[t]],
            ))?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kernel_indices_follow_the_list() {
        for (i, k) in Kernel::ALL.iter().enumerate() {
            assert_eq!(k.index(), i);
        }
    }
}
