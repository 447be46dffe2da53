//! The network of docs/model.md section 4 over validated weights: binding, init-time algebra, and the forward pass.
//!
//! [`Model::bind`] binds the engine tensors (manifest order, checked by name), and precomputes into a caller buffer
//! (length [`Model::derived_len`]) what is constant per model:
//!
//! - the time-encoding tables `TE_t[tau] = B[tau] . W_t + b_t` for `tau < history_steps`;
//! - per layer and destination type, the sum of the eGCN root weights of every relation into that type (the
//!   relations' root terms add up, so one product replaces one per relation);
//! - per relation and layer, the edge-embedding MLP's last layer folded into the consumer: for eGCN
//!   `D = W2 . W_e`, `c = b2 . W_e + b_m` (so the per-layer message term is `mean(hidden_e) . D + c`, exact in real
//!   arithmetic because the mean and the Linear commute), stored under `W_h` as one `[2H x H]` matrix so that the
//!   whole message is one product of `[mean h | mean hidden_e]`; for GATv2 `D = W2 . W_edge`, `c = b2 . W_edge`
//!   (so the per-edge projection starts from the edge MLP's hidden layer);
//! - with the map encoder, its first layer's tables for reading bit-packed patches directly: `2 W` and, per
//!   output pixel, the bias minus the weight rows of the taps inside the image
//!   ([`crate::kernels::conv::bit_conv_tables`]).
//!
//! [`forward()`] then runs over one arena planned by [`plan::Plan`]; it allocates nothing.

pub mod device;
pub mod footprint;
pub mod forward;
pub mod input;
pub mod plan;
pub mod schedule;

use crate::kernels::gemm::{Mat, MatMut};
use core::fmt;

use crate::config::ModelConfig;
use crate::kernels::act::add_bias;
use crate::kernels::gemm::Gemm;
use crate::manifest::{self, Layout, RelWeights};
use crate::name::NameBuf;
use crate::schema::{NodeType, Op, Stage};

pub use footprint::{ArenaParts, ArenaTooSmall, Footprint};
pub use forward::{encode_patches, forward, ForwardError, Mark, NoProbe, Probe};
pub use input::{AgentInput, EdgeInput, GraphInput, OutputBuffers, OutputCounts};
pub use plan::{Capacity, Plan};

/// Most layers per stage (the configuration's limit).
pub const MAX_LAYERS: usize = 16;

/// Why weights could not be bound.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ModelError {
    /// The tensor list is not the configuration's manifest.
    TensorCount { expected: usize, found: usize },
    /// Tensor `index` is not the expected one.
    TensorName { index: usize, expected: NameBuf },
    /// Tensor `index` has the wrong number of elements.
    TensorSize {
        index: usize,
        expected: usize,
        found: usize,
    },
    /// The derived buffer is shorter than [`Model::derived_len`].
    DerivedTooShort { needed: usize, found: usize },
    /// The configuration needs more heads than the GATv2 kernel supports.
    TooManyHeads,
}

impl fmt::Display for ModelError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ModelError::TensorCount { expected, found } => {
                write!(f, "{found} tensors, the model has {expected}")
            }
            ModelError::TensorName { index, expected } => {
                write!(f, "tensor {index} is not {expected}")
            }
            ModelError::TensorSize {
                index,
                expected,
                found,
            } => {
                write!(
                    f,
                    "tensor {index} has {found} elements, expected {expected}"
                )
            }
            ModelError::DerivedTooShort { needed, found } => {
                write!(f, "derived buffer of {found}, needs {needed}")
            }
            ModelError::TooManyHeads => write!(f, "more GATv2 heads than the kernel supports"),
        }
    }
}

impl core::error::Error for ModelError {}

/// Offsets of the derived tensors.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Derived {
    pub te: [usize; 2],
    /// Root-sum matrix per [stage][layer][node type], `usize::MAX` where no eGCN relation targets the type.
    pub root: [[[usize; 3]; MAX_LAYERS]; 4],
    /// Folds of relation `i` (position within the stage) of layer `l`: `fold[s][l] + i * FOLD` floats, with
    /// `FOLD = 2*H*H + H`: eGCN `[W_h ; D]` then `c`; GATv2 `D`, `c` (the first `H*H + H`).
    pub fold: [[usize; MAX_LAYERS]; 4],
    pub anchor_fold: usize,
    /// The first map-encoder layer's tables for the bit-packed input ([`crate::kernels::conv::bit_conv_tables`]),
    /// as (start, length); length 0 without a map encoder.
    pub enc_bits: (usize, usize),
    pub len: usize,
}

/// Floats per relation in a layer's fold region.
pub(crate) const fn fold_len(h: usize) -> usize {
    2 * h * h + h
}

fn stage_index(s: Stage) -> usize {
    match s {
        Stage::Agent => 0,
        Stage::Map => 1,
        Stage::Fusion => 2,
        Stage::Merge => 3,
    }
}

/// Offsets of the derived tensors of `cfg` (the derived buffer is the engine's own, not part of the manifest).
fn derived_layout(cfg: &ModelConfig) -> Derived {
    let h = cfg.hidden as usize;
    let mut d = Derived {
        te: [0, cfg.history_steps as usize * h],
        root: [[[usize::MAX; 3]; MAX_LAYERS]; 4],
        fold: [[0; MAX_LAYERS]; 4],
        anchor_fold: 0,
        enc_bits: (0, 0),
        len: 0,
    };
    let mut dn = 2 * cfg.history_steps as usize * h;
    for stage in Stage::ALL {
        let si = stage_index(stage);
        let rels = cfg.stage_relations(stage);
        for l in 0..cfg.stage_layers(stage) {
            for t in NodeType::ALL {
                if rels
                    .clone()
                    .any(|i| cfg.relation(i).op() == Op::Egcn && cfg.relation(i).dst == t)
                {
                    d.root[si][l][t.index()] = dn;
                    dn += h * h;
                }
            }
            d.fold[si][l] = dn;
            dn += rels.len() * fold_len(h);
        }
    }
    d.anchor_fold = dn;
    dn += cfg.anchor_relations().len() * (h * h + h);
    if let (true, Some(l)) = (cfg.map_ae, cfg.map_encoder.layers().first()) {
        let n = crate::kernels::conv::bit_conv_tables_len(&l.into());
        d.enc_bits = (dn, n);
        dn += n;
    }
    d.len = dn;
    d
}

/// Where everything of a bound model lives: tensor groups in manifest order and the derived tensors. Plain data
/// (no borrows), so an owner can keep it next to the weights and rebuild a [`Model`] view for free.
#[derive(Clone, Copy, Debug)]
pub struct Binding {
    pub(crate) lay: Layout,
    pub(crate) der: Derived,
}

/// A model bound to its weights: a cheap view, rebuilt per call by owners that cannot hold borrows.
#[derive(Clone, Copy)]
pub struct Model<'w> {
    pub cfg: ModelConfig,
    flat: &'w [f32],
    ranges: &'w [(usize, usize)],
    derived: &'w [f32],
    pub(crate) lay: Layout,
    pub(crate) der: Derived,
}

impl<'w> Model<'w> {
    /// Floats of the derived buffer [`Model::fill_derived`] writes.
    pub fn derived_len(cfg: &ModelConfig) -> usize {
        derived_layout(cfg).len
    }

    /// Checks that tensor `i` is `flat[ranges[i].0 ..][.. ranges[i].1]` and named as the manifest of `cfg` says,
    /// and returns the binding. `name_of(i)` is tensor `i`'s name.
    pub fn bind<'n>(
        cfg: &ModelConfig,
        flat: &[f32],
        ranges: &[(usize, usize)],
        name_of: impl Fn(usize) -> &'n str,
    ) -> Result<Binding, ModelError> {
        if cfg.gat_heads as usize > crate::kernels::gatv2::MAX_HEADS {
            return Err(ModelError::TooManyHeads);
        }
        let expected = manifest::num_tensors(cfg);
        if ranges.len() != expected {
            return Err(ModelError::TensorCount {
                expected,
                found: ranges.len(),
            });
        }
        let mut i = 0usize;
        // One walk checks every tensor and hands out the handles the forward pass reads them by.
        let lay = manifest::walk(cfg, &mut |spec| {
            let n = spec.shape.numel().unwrap_or(0) as usize;
            if name_of(i) != spec.name.as_str() {
                return Err(ModelError::TensorName {
                    index: i,
                    expected: spec.name,
                });
            }
            let (start, len) = ranges[i];
            if len != n || start.checked_add(len).is_none_or(|e| e > flat.len()) {
                return Err(ModelError::TensorSize {
                    index: i,
                    expected: n,
                    found: len,
                });
            }
            i += 1;
            Ok(())
        })?;
        let der = derived_layout(cfg);
        Ok(Binding { lay, der })
    }

    /// Computes the derived tensors (see the module docs) into `derived`.
    pub fn fill_derived<G: Gemm>(
        cfg: &ModelConfig,
        b: &Binding,
        flat: &[f32],
        ranges: &[(usize, usize)],
        derived: &mut [f32],
        gemm: &mut G,
    ) -> Result<(), ModelError> {
        if derived.len() < b.der.len {
            return Err(ModelError::DerivedTooShort {
                needed: b.der.len,
                found: derived.len(),
            });
        }
        let t = |i: usize| &flat[ranges[i].0..ranges[i].0 + ranges[i].1];
        fill_derived(cfg, &t, &b.lay, &b.der, derived, gemm);
        Ok(())
    }

    /// The view over bound parts (no checks: `b` must come from [`Model::bind`] over the same `flat`/`ranges`,
    /// and `derived` from [`Model::fill_derived`]).
    pub fn from_parts(
        cfg: &ModelConfig,
        b: &Binding,
        flat: &'w [f32],
        ranges: &'w [(usize, usize)],
        derived: &'w [f32],
    ) -> Model<'w> {
        Model {
            cfg: *cfg,
            flat,
            ranges,
            derived,
            lay: b.lay,
            der: b.der,
        }
    }

    pub(crate) fn t(&self, i: usize) -> &'w [f32] {
        let (s, n) = self.ranges[i];
        &self.flat[s..s + n]
    }

    pub(crate) fn d(&self, start: usize, len: usize) -> &'w [f32] {
        &self.derived[start..start + len]
    }
}

fn fill_derived<'t, G: Gemm>(
    cfg: &ModelConfig,
    t: &dyn Fn(usize) -> &'t [f32],
    lay: &Layout,
    der: &Derived,
    out: &mut [f32],
    g: &mut G,
) {
    let h = cfg.hidden as usize;
    let th = cfg.history_steps as usize;
    let tt = t(lay.time_table);
    for a in 0..2 {
        let dst = &mut out[der.te[a]..der.te[a] + th * h];
        let enc = lay.time_enc[a];
        g.matmul(
            MatMut::dense(dst, th, h),
            Mat::dense(tt, th, h).into(),
            Mat::dense(t(enc.w()), h, h),
            false,
        );
        add_bias(dst, th, h, h, t(enc.b()));
    }
    // Writes D = W2 . w into out[..H*H] and c = b2 . w (+ bias) into out[H*H..H*H + H], where W2, b2 are the last
    // layer of relation `r`'s edge-embedding MLP.
    let mut fold = |out: &mut [f32], r: usize, w: &[f32], bias: Option<&[f32]>| {
        let l2 = lay.edge_embed[r].l2();
        let (w2, b2) = (t(l2.w()), t(l2.b()));
        let (dm, dc) = out.split_at_mut(h * h);
        g.matmul(
            MatMut::dense(dm, h, h),
            Mat::dense(w2, h, h).into(),
            Mat::dense(w, h, h),
            false,
        );
        g.matmul(
            MatMut::dense(&mut dc[..h], 1, h),
            Mat::dense(b2, 1, h).into(),
            Mat::dense(w, h, h),
            false,
        );
        if let Some(b) = bias {
            for (c, &v) in dc[..h].iter_mut().zip(b) {
                *c += v;
            }
        }
    };
    for stage in Stage::ALL {
        let si = stage_index(stage);
        for l in 0..cfg.stage_layers(stage) {
            for (pos, (ri, w)) in lay.layer[si][l].relations(cfg, stage).enumerate() {
                let r = cfg.relation(ri);
                let at = der.fold[si][l] + pos * fold_len(h);
                match w {
                    RelWeights::Egcn(e) => {
                        // [W_h ; D] then c.
                        out[at..at + h * h].copy_from_slice(t(e.msg_h()));
                        fold(
                            &mut out[at + h * h..at + 2 * h * h + h],
                            ri,
                            t(e.msg_e()),
                            Some(t(e.msg_b())),
                        );
                        let root = der.root[si][l][r.dst.index()];
                        let first = cfg.stage_relations(stage).find(|&j| {
                            cfg.relation(j).op() == Op::Egcn && cfg.relation(j).dst == r.dst
                        }) == Some(ri);
                        let dst = &mut out[root..root + h * h];
                        if first {
                            dst.copy_from_slice(t(e.root()));
                        } else {
                            for (d, &v) in dst.iter_mut().zip(t(e.root())) {
                                *d += v;
                            }
                        }
                    }
                    RelWeights::Gat(gw) => {
                        fold(&mut out[at..at + h * h + h], ri, t(gw.lin_edge()), None)
                    }
                }
            }
        }
    }
    for (k, ri) in cfg.anchor_relations().enumerate() {
        let at = der.anchor_fold + k * (h * h + h);
        fold(
            &mut out[at..at + h * h + h],
            ri,
            t(lay.anchor[k].lin_edge()),
            None,
        );
    }
    if let (true, Some(l)) = (der.enc_bits.1 > 0, cfg.map_encoder.layers().first()) {
        let lin = lay.map_enc[0];
        crate::kernels::conv::bit_conv_tables(
            &mut out[der.enc_bits.0..der.enc_bits.0 + der.enc_bits.1],
            &l.into(),
            t(lin.w()),
            t(lin.b()),
        );
    }
}
