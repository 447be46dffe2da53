//! The inference engine: a validated weight file, the arena planned for a capacity, and the forward pass.
//!
//! Everything is allocated in [`Engine::new`]; [`Engine::forward`] allocates nothing (tests/alloc_free.rs proves
//! it with a counting allocator) and returns a typed error, before doing any work, for a graph beyond the
//! capacity or with inconsistent indices.

use std::fmt;
use std::sync::Arc;

use trajgraph_core::config::ModelConfig;
use trajgraph_core::kernels::gemm::CountMacs;
use trajgraph_core::model::{
    encode_patches, forward, AgentInput, Binding, Capacity, EdgeInput, ForwardError, GraphInput,
    Mark, Model, ModelError, NoProbe, OutputBuffers, OutputCounts, Plan, Probe,
};

use crate::backend::{open_wgpu, Backend, BackendError, KernelTimes, Wgpu};
use crate::cpu::split::{RowSplit, SplitGemm, SplitStats};
use crate::cpu::{CpuGemm, GemmKind};
use crate::graph::Graph;
use crate::weights::Weights;

/// Why an engine could not be built.
#[derive(Debug)]
pub enum EngineError {
    /// The weights do not bind to the model (a converter/engine version mismatch).
    Model(ModelError),
    /// The requested backend cannot run here.
    Backend(BackendError),
}

impl fmt::Display for EngineError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            EngineError::Model(e) => write!(f, "binding weights: {e}"),
            EngineError::Backend(e) => write!(f, "backend: {e}"),
        }
    }
}

impl std::error::Error for EngineError {}

/// Predictions for one agent type, for the agents of the last forward pass.
#[derive(Clone, Copy, Debug)]
pub struct AgentPrediction<'a> {
    /// `[agent][mode][step][x, y]`, scene frame.
    pub traj: &'a [f32],
    /// `[agent][mode]` raw scores.
    pub score: &'a [f32],
    /// `[agent][mode]` probabilities.
    pub prob: &'a [f32],
    pub agents: usize,
}

/// Predictions of the last forward pass: rb and nrb.
#[derive(Clone, Copy, Debug)]
pub struct Prediction<'a> {
    pub rb: AgentPrediction<'a>,
    pub nrb: AgentPrediction<'a>,
}

/// What an engine is built for: its arena layout and whether its kernels keep packed weight panels.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Role {
    /// The CPU forward pass: the CPU layout ([`Plan::new`]), the weights' panels packed once
    /// ([`CpuGemm::cache_weights`]).
    Network,
    /// A two-thread predictor's map encoder ([`Engine::encoder_twin`]): the CPU layout, panels packed per
    /// product (its products are few and large, so it reserves nothing for them).
    EncoderTwin,
    /// The wgpu executor's: its layout ([`Plan::for_device`]); the CPU kernels run no frame, so no panel cache.
    Device,
}

/// Multiply-adds of an engine's last passes ([`Engine::last_macs`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct LastMacs {
    /// The last [`Engine::forward`].
    pub forward: u64,
    /// The last [`Engine::encode_patches`].
    pub encode: u64,
}

/// A ready-to-run engine.
pub struct Engine {
    /// Shared with the map-latent helper's engine of a two-thread predictor ([`Engine::encoder_twin`]).
    weights: Arc<Weights>,
    ranges: Vec<(usize, usize)>,
    binding: Binding,
    derived: Vec<f32>,
    plan: Box<Plan>,
    arena: Vec<f32>,
    iarena: Vec<u32>,
    out: [[Vec<f32>; 3]; 2],
    counts: OutputCounts,
    gemm: CpuGemm,
    /// The helper thread of [`Engine::split_rows`]: the forward pass's large products are cut between it and
    /// the calling thread.
    split: Option<RowSplit>,
    /// The device executor of an engine built for [`Backend::Wgpu`]; `None` on the CPU backend.
    device: Option<Wgpu>,
    /// Multiply-adds of the matrix products of the last forward pass and the last `encode_patches` call.
    macs: LastMacs,
}

impl Engine {
    /// Builds an engine for graphs up to `cap`, with the fastest kernels of this CPU.
    pub fn new(weights: Weights, cap: Capacity) -> Result<Engine, EngineError> {
        Self::with_kernels(weights, cap, GemmKind::detect())
    }

    /// Builds an engine on a chosen backend ([`Backend::Cpu`]: as [`Engine::new`]; a backend this build lacks is
    /// a [`EngineError::Backend`] error).
    pub fn with_backend(
        weights: Weights,
        cap: Capacity,
        backend: Backend,
    ) -> Result<Engine, EngineError> {
        Self::build(weights, cap, backend, GemmKind::detect())
    }

    /// Builds an engine on a chosen backend with chosen CPU kernels (the kernels of [`Engine::with_kernels`]; on
    /// [`Backend::Wgpu`] they run no frame).
    pub fn build(
        weights: Weights,
        cap: Capacity,
        backend: Backend,
        kind: GemmKind,
    ) -> Result<Engine, EngineError> {
        // On the device the CPU kernels run no frame: no weight panel cache for them.
        let cpu = backend == Backend::Cpu;
        let role = if cpu { Role::Network } else { Role::Device };
        let mut e = Self::shared(Arc::new(weights), cap, kind, role)?;
        if !cpu {
            let cfg = *e.weights.config();
            let flat = e.weights.flat_storage();
            let model = Model::from_parts(&cfg, &e.binding, flat, &e.ranges, &e.derived);
            let device =
                open_wgpu(&model, &e.plan, flat, &e.derived).map_err(EngineError::Backend)?;
            e.device = Some(device);
        }
        Ok(e)
    }

    /// Builds an engine with a chosen matrix-product kernel (tests and benchmarks compare them).
    pub fn with_kernels(
        weights: Weights,
        cap: Capacity,
        kind: GemmKind,
    ) -> Result<Engine, EngineError> {
        Self::shared(Arc::new(weights), cap, kind, Role::Network)
    }

    /// A second engine over the same weights (not copied) with the smallest capacity: enough for
    /// [`Engine::encode_patches`], whose buffers do not depend on the capacity. A two-thread predictor's helper
    /// encodes its share of the patches with it; its latents are the bits this engine computes.
    pub fn encoder_twin(&self) -> Result<Engine, EngineError> {
        Self::shared(
            Arc::clone(&self.weights),
            Capacity::uniform([1, 1], 1, 1),
            self.gemm.kind(),
            Role::EncoderTwin,
        )
    }

    /// An engine over shared weights, set up for `role`.
    fn shared(
        weights: Arc<Weights>,
        cap: Capacity,
        kind: GemmKind,
        role: Role,
    ) -> Result<Engine, EngineError> {
        let cfg = *weights.config();
        let (flat, ranges) = weights.flat();
        let binding =
            Model::bind(&cfg, flat, &ranges, |i| weights.name(i)).map_err(EngineError::Model)?;
        let mut gemm = CpuGemm::new(kind, crate::cpu::max_inner_dim(&cfg));
        let mut derived = vec![0.0f32; Model::derived_len(&cfg)];
        Model::fill_derived(&cfg, &binding, flat, &ranges, &mut derived, &mut gemm)
            .map_err(EngineError::Model)?;
        // Every product's B is one of these weights, fixed from here on: their panels are packed once. (`derived`
        // moves into the engine below; its heap buffer, whose address the cache keeps, does not.)
        if role == Role::Network {
            gemm.cache_weights(&[flat, &derived]);
        }
        let plan = Box::new(match role {
            Role::Device => Plan::for_device(&cfg, &cap),
            Role::Network | Role::EncoderTwin => Plan::new(&cfg, &cap),
        });
        let lens = plan.output_lens(&cfg);
        let out = [0, 1].map(|t| {
            [
                vec![0.0; lens[t].0],
                vec![0.0; lens[t].1],
                vec![0.0; lens[t].1],
            ]
        });
        Ok(Engine {
            arena: vec![0.0; plan.f32_len],
            iarena: vec![0; plan.u32_len],
            weights,
            ranges,
            binding,
            derived,
            plan,
            out,
            counts: OutputCounts::default(),
            gemm,
            split: None,
            device: None,
            macs: LastMacs::default(),
        })
    }

    /// Starts a helper thread that computes the second part of every large matrix product of
    /// [`Engine::forward`] (rows cut in two; src/cpu/split.rs) and of every large GATv2 aggregation (destinations
    /// cut in two). The outputs stay bit-identical to one thread's:
    /// each row of a product is one fixed-order reduction whatever rows are computed with it. Idempotent.
    /// [`Engine::encode_patches`] stays on the calling thread.
    pub fn split_rows(&mut self) -> std::io::Result<()> {
        if self.split.is_none() {
            let max_k = crate::cpu::max_inner_dim(self.weights.config());
            let gat_scratch = self.plan.scores.len();
            self.split = Some(RowSplit::start(self.gemm.kind(), max_k, gat_scratch)?);
        }
        Ok(())
    }

    /// Stops and joins the helper of [`Engine::split_rows`] (if any): every product runs on the calling thread
    /// again, with the same results.
    pub fn stop_split_rows(&mut self) {
        self.split = None;
    }

    /// Whether [`Engine::split_rows`]' helper runs.
    pub fn split_rows_running(&self) -> bool {
        self.split.is_some()
    }

    /// What [`Engine::split_rows`]' helper has split so far (all zero without it).
    pub fn split_stats(&self) -> SplitStats {
        self.split
            .as_ref()
            .map_or(SplitStats::default(), RowSplit::stats)
    }

    pub fn config(&self) -> &ModelConfig {
        self.weights.config()
    }

    pub fn weights(&self) -> &Weights {
        &self.weights
    }

    pub fn capacity(&self) -> &Capacity {
        &self.plan.cap
    }

    /// The backend this engine runs on.
    pub fn backend(&self) -> Backend {
        match self.device {
            Some(_) => Backend::Wgpu,
            None => Backend::Cpu,
        }
    }

    /// The wgpu executor of a [`Backend::Wgpu`] engine (its adapter and device memory).
    pub fn device(&self) -> Option<&Wgpu> {
        self.device.as_ref()
    }

    pub fn kernels(&self) -> GemmKind {
        self.gemm.kind()
    }

    /// Bytes of working memory (arenas, outputs, derived tensors, the kernels' packing scratch and weight panel
    /// cache, the row-split helper's), allocated once at init.
    pub fn arena_bytes(&self) -> usize {
        4 * (self.arena.len() + self.iarena.len() + self.derived.len())
            + self.gemm.scratch_bytes()
            + self.split.as_ref().map_or(0, |s| s.scratch_bytes)
            + self
                .out
                .iter()
                .flatten()
                .map(|v| 4 * v.len())
                .sum::<usize>()
    }

    /// Runs the network on `g`.
    pub fn forward(&mut self, g: &GraphInput<'_>) -> Result<Prediction<'_>, ForwardError> {
        self.forward_with(g, &mut NoProbe)
    }

    /// Runs the network on `g`, reporting stage boundaries (and, if it asks, intermediates) to `probe`.
    pub fn forward_with<P: Probe>(
        &mut self,
        g: &GraphInput<'_>,
        probe: &mut P,
    ) -> Result<Prediction<'_>, ForwardError> {
        // Subnormals flushed while the network runs (3x faster on trained weights; src/cpu/fpmode.rs).
        let _fp = crate::cpu::fpmode::FlushSubnormals::new();
        let cfg = *self.weights.config();
        let flat = self.weights.flat_storage();
        let model = Model::from_parts(&cfg, &self.binding, flat, &self.ranges, &self.derived);
        let [[t0, s0, p0], [t1, s1, p1]] = &mut self.out;
        let mut bufs = OutputBuffers {
            traj: [t0, t1],
            score: [s0, s1],
            prob: [p0, p1],
        };
        if let Some(device) = self.device.as_mut() {
            if probe.wants_tensors() {
                return Err(ForwardError::Device(
                    "intermediate tensors are recorded by the cpu backend only",
                ));
            }
            // The device runs the whole pass as one submission: one stage from Start to Decoder.
            probe.mark(Mark::Start);
            self.counts = device.forward(&model, &self.plan, g, &mut self.iarena, &mut bufs)?;
            probe.mark(Mark::Decoder);
            return Ok(self.prediction());
        }
        let mut split = SplitGemm {
            gemm: &mut self.gemm,
            split: self.split.as_ref(),
        };
        let mut gemm = CountMacs::new(&mut split);
        let counts = forward(
            &model,
            &self.plan,
            g,
            &mut self.arena,
            &mut self.iarena,
            &mut gemm,
            &mut bufs,
            probe,
        );
        self.macs.forward = gemm.macs;
        self.counts = counts?;
        Ok(self.prediction())
    }

    /// On the wgpu backend, per device kernel its name, launches and seconds for `g`, each op run and waited
    /// for alone (`Wgpu::kernel_times`: diagnostics, it allocates); `None` on the CPU backend.
    pub fn kernel_times(
        &mut self,
        g: &GraphInput<'_>,
    ) -> Option<Result<KernelTimes, ForwardError>> {
        let cfg = *self.weights.config();
        let flat = self.weights.flat_storage();
        let model = Model::from_parts(&cfg, &self.binding, flat, &self.ranges, &self.derived);
        let device = self.device.as_mut()?;
        let [[t0, s0, p0], [t1, s1, p1]] = &mut self.out;
        let mut bufs = OutputBuffers {
            traj: [t0, t1],
            score: [s0, s1],
            prob: [p0, p1],
        };
        Some(device.kernel_times(&model, &self.plan, g, &mut self.iarena, &mut bufs))
    }

    /// Map latents (`[patch][latent]`, into `z`) of bit-packed patches, exactly as [`Engine::forward`] computes
    /// them, whatever batch they come in (for callers that cache latents across frames). Allocation-free.
    pub fn encode_patches(&mut self, patches: &[u8], z: &mut [f32]) -> Result<(), ForwardError> {
        let _fp = crate::cpu::fpmode::FlushSubnormals::new();
        let cfg = *self.weights.config();
        let flat = self.weights.flat_storage();
        let model = Model::from_parts(&cfg, &self.binding, flat, &self.ranges, &self.derived);
        if let Some(device) = self.device.as_mut() {
            return device.encode_patches(&model, &self.plan, patches, z);
        }
        let mut gemm = CountMacs::new(&mut self.gemm);
        let r = encode_patches(
            &model,
            &self.plan,
            patches,
            z,
            &mut self.arena,
            &mut self.iarena,
            &mut gemm,
        );
        self.macs.encode = gemm.macs;
        r
    }

    /// Multiply-adds of the matrix products of the last [`Engine::forward`] (map encoder included when the graph
    /// brought patches, not latents) and of the last [`Engine::encode_patches`]: the work their times can be
    /// held against the FMA peak with. GATv2 aggregations and the encoder's bit-packed first layer are not
    /// matrix products and are not counted. `None` on the wgpu backend, whose kernels are not counted.
    pub fn last_macs(&self) -> Option<LastMacs> {
        self.device.is_none().then_some(self.macs)
    }

    /// The predictions of the last successful forward pass.
    pub fn prediction(&self) -> Prediction<'_> {
        let (k, f) = (
            self.config().num_modes as usize,
            self.config().future_steps as usize,
        );
        let part = |t: usize| {
            let n = self.counts.agents[t];
            AgentPrediction {
                traj: &self.out[t][0][..n * k * f * 2],
                score: &self.out[t][1][..n * k],
                prob: &self.out[t][2][..n * k],
                agents: n,
            }
        };
        Prediction {
            rb: part(0),
            nrb: part(1),
        }
    }
}

/// A borrowed view of an owned graph, for [`Engine::forward`]. Allocation-free.
pub fn graph_input<'g>(g: &'g Graph, cfg: &ModelConfig) -> GraphInput<'g> {
    let agents = |a: &'g crate::graph::AgentNodes| AgentInput {
        x: a.x.as_flattened(),
        tau: &a.tau,
        cur: &a.cur,
        patches: a.patches.as_deref().unwrap_or(&[]),
        z_map: &[],
    };
    let mut input = GraphInput {
        rb: agents(&g.rb),
        nrb: agents(&g.nrb),
        m: g.m.as_flattened(),
        ..GraphInput::default()
    };
    for (i, e) in g.edges.iter().enumerate().take(cfg.num_relations()) {
        input.edges[i] = EdgeInput {
            src: &e.src,
            dst: &e.dst,
            attr: &e.attr,
        };
    }
    if let Some(a) = &g.anchors {
        input.anchor_mask = &a.mask;
    }
    input
}

/// The smallest capacity that holds `g`.
pub fn capacity_for(g: &Graph, cfg: &ModelConfig) -> Capacity {
    let mut cap = Capacity::uniform(
        [g.rb.num_agents() as u32, g.nrb.num_agents() as u32],
        g.m.len() as u32,
        0,
    );
    for (i, e) in g.edges.iter().enumerate().take(cfg.num_relations()) {
        cap.edges[i] = e.len() as u32;
    }
    cap
}
