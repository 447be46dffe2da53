//! The network of MODEL.md section 4 over validated weights: binding, init-time algebra, and the forward pass.
//!
//! [`Model::new`] binds the engine tensors (manifest order, checked by name), and precomputes into a caller buffer
//! (length [`Model::derived_len`]) what is constant per model:
//!
//! - the time-encoding tables `TE_t[tau] = B[tau] . W_t + b_t` for `tau < history_steps`;
//! - per layer and destination type, the sum of the eGCN root weights of every relation into that type (the
//!   relations' root terms add up, so one product replaces one per relation);
//! - per relation and layer, the edge-embedding MLP's last layer folded into the consumer: for eGCN
//!   `D = W2 . W_e`, `c = b2 . W_e + b_m` (so the per-layer message term is `mean(hidden_e) . D + c`, exact in real
//!   arithmetic because the mean and the Linear commute), stored under `W_h` as one `[2H x H]` matrix so that the
//!   whole message is one product of `[mean h | mean hidden_e]`; for GATv2 `D = W2 . W_edge`, `c = b2 . W_edge`
//!   (so the per-edge projection starts from the edge MLP's hidden layer).
//!
//! [`forward`] then runs over one arena planned by [`plan::Plan`]; it allocates nothing.

pub mod footprint;
pub mod forward;
pub mod input;
pub mod plan;
pub mod schedule;

use core::fmt;

use crate::config::ModelConfig;
use crate::kernels::act::add_bias;
use crate::kernels::gemm::Gemm;
use crate::manifest;
use crate::name::NameBuf;
use crate::schema::{NodeType, Op, Stage};

pub use footprint::{ArenaParts, ArenaTooSmall, Footprint};
pub use forward::{encode_patches, forward, ForwardError, Mark, NoProbe, Probe};
pub use input::{AgentInput, EdgeInput, GraphInput, OutputBuffers, OutputCounts};
pub use plan::{Capacity, Plan};

/// Most layers per stage (the configuration's limit).
pub const MAX_LAYERS: usize = 16;

/// Tensors per eGCN relation and per GATv2 relation in a layer.
pub const fn rel_len(op: Op) -> usize {
    match op {
        Op::Egcn => 4,
        Op::Gatv2 => 7,
    }
}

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

/// Base indices of the tensor groups in manifest order.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Index {
    pub edge_embed: usize,
    pub time_enc: usize,
    pub time_table: usize,
    pub layer: [[usize; MAX_LAYERS]; 4],
    pub map_ctx: usize,
    pub map_enc: usize,
    pub anchor: usize,
    pub heads: usize,
}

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

fn layout(cfg: &ModelConfig) -> (Index, Derived) {
    let h = cfg.hidden as usize;
    let nrel = cfg.num_relations();
    let edge_embed = 3 * 4;
    let time_enc = edge_embed + 4 * nrel;
    let time_table = time_enc + 4;
    let mut next = time_table + 1;
    let mut layer = [[0usize; MAX_LAYERS]; 4];
    let mut d = Derived {
        te: [0, cfg.history_steps as usize * h],
        root: [[[usize::MAX; 3]; MAX_LAYERS]; 4],
        fold: [[0; MAX_LAYERS]; 4],
        anchor_fold: 0,
        len: 0,
    };
    let mut dn = 2 * cfg.history_steps as usize * h;
    for stage in Stage::ALL {
        let si = stage_index(stage);
        let rels = cfg.stage_relations(stage);
        for l in 0..cfg.stage_layers(stage) {
            layer[si][l] = next;
            next += rels
                .clone()
                .map(|i| rel_len(cfg.relation(i).op()))
                .sum::<usize>();
            next += 2 * cfg.stage_dst_types(stage).len();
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
    let map_ctx = next;
    let map_enc = map_ctx + if cfg.map_ae { 8 } else { 0 };
    let anchor = map_enc
        + if cfg.map_ae {
            2 * cfg.map_encoder.n_layers as usize
        } else {
            0
        };
    let heads = anchor
        + if cfg.anchors {
            7 * cfg.num_modes as usize
        } else {
            0
        };
    d.anchor_fold = dn;
    dn += cfg.anchor_relations().len() * (h * h + h);
    d.len = dn;
    (
        Index {
            edge_embed,
            time_enc,
            time_table,
            layer,
            map_ctx,
            map_enc,
            anchor,
            heads,
        },
        d,
    )
}

/// Where everything of a bound model lives: tensor groups in manifest order and the derived tensors. Plain data
/// (no borrows), so an owner can keep it next to the weights and rebuild a [`Model`] view for free.
#[derive(Clone, Copy, Debug)]
pub struct Binding {
    pub(crate) idx: Index,
    pub(crate) der: Derived,
}

/// A model bound to its weights: a cheap view, rebuilt per call by owners that cannot hold borrows.
#[derive(Clone, Copy)]
pub struct Model<'w> {
    pub cfg: ModelConfig,
    flat: &'w [f32],
    ranges: &'w [(usize, usize)],
    derived: &'w [f32],
    pub(crate) idx: Index,
    pub(crate) der: Derived,
}

impl<'w> Model<'w> {
    /// Floats of the derived buffer [`Model::fill_derived`] writes.
    pub fn derived_len(cfg: &ModelConfig) -> usize {
        layout(cfg).1.len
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
        manifest::visit(cfg, &mut |spec| {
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
        let (idx, der) = layout(cfg);
        // The arithmetic layout must agree with the manifest: check the first tensor of every group by name.
        let check = |index: usize, expected: NameBuf| {
            if name_of(index) == expected.as_str() {
                Ok(())
            } else {
                Err(ModelError::TensorName { index, expected })
            }
        };
        check(
            idx.edge_embed,
            crate::name!("edge_embed.{}.0.wt", cfg.relation(0).key()),
        )?;
        check(idx.time_enc, crate::name!("time_enc.rb.wt"))?;
        check(idx.time_table, crate::name!("time_table"))?;
        for stage in Stage::ALL {
            let si = stage_index(stage);
            for l in 0..cfg.stage_layers(stage) {
                let mut off = idx.layer[si][l];
                for ri in cfg.stage_relations(stage) {
                    let r = cfg.relation(ri);
                    let first = if r.op() == Op::Egcn {
                        "lin_msg_h.wt"
                    } else {
                        "lin_l.wt"
                    };
                    check(
                        off,
                        crate::name!("{}.{l}.{}.{first}", stage.name(), r.key()),
                    )?;
                    off += rel_len(r.op());
                }
                check(
                    off,
                    crate::name!(
                        "{}.{l}.norm.{}.weight",
                        stage.name(),
                        cfg.stage_dst_types(stage)[0].name()
                    ),
                )?;
            }
        }
        if cfg.map_ae {
            check(idx.map_ctx, crate::name!("map_ctx.rb.0.wt"))?;
            check(idx.map_enc, crate::name!("map_encoder.0.wt"))?;
        }
        if cfg.anchors {
            check(idx.anchor, crate::name!("anchor.0.lin_l.wt"))?;
        }
        check(idx.heads, crate::name!("heads.rb.0.traj.0.wt"))?;
        check(
            ranges.len() - 1,
            crate::name!("heads.nrb.{}.score.2.b", cfg.num_modes - 1),
        )?;
        Ok(Binding { idx, der })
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
        fill_derived(cfg, &t, &b.idx, &b.der, derived, gemm);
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
            idx: b.idx,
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
    idx: &Index,
    der: &Derived,
    out: &mut [f32],
    g: &mut G,
) {
    let h = cfg.hidden as usize;
    let th = cfg.history_steps as usize;
    let tt = t(idx.time_table);
    for a in 0..2 {
        let dst = &mut out[der.te[a]..der.te[a] + th * h];
        g.gemm(th, h, h, tt, h, t(idx.time_enc + 2 * a), h, dst, h, false);
        add_bias(dst, th, h, h, t(idx.time_enc + 2 * a + 1));
    }
    // W2 and b2 of relation `r`'s edge-embedding MLP.
    let edge2 = |r: usize| (t(idx.edge_embed + 4 * r + 2), t(idx.edge_embed + 4 * r + 3));
    // Writes D = W2 . w into out[..H*H] and c = b2 . w (+ bias) into out[H*H..H*H + H].
    let mut fold = |out: &mut [f32], r: usize, w: &[f32], bias: Option<&[f32]>| {
        let (w2, b2) = edge2(r);
        let (dm, dc) = out.split_at_mut(h * h);
        g.gemm(h, h, h, w2, h, w, h, dm, h, false);
        g.gemm(1, h, h, b2, h, w, h, &mut dc[..h], h, false);
        if let Some(b) = bias {
            for (c, &v) in dc[..h].iter_mut().zip(b) {
                *c += v;
            }
        }
    };
    for stage in Stage::ALL {
        let si = stage_index(stage);
        for l in 0..cfg.stage_layers(stage) {
            let mut off = idx.layer[si][l];
            for (pos, ri) in cfg.stage_relations(stage).enumerate() {
                let r = cfg.relation(ri);
                let at = der.fold[si][l] + pos * fold_len(h);
                match r.op() {
                    Op::Egcn => {
                        // [W_h ; D] then c.
                        out[at..at + h * h].copy_from_slice(t(off));
                        fold(
                            &mut out[at + h * h..at + 2 * h * h + h],
                            ri,
                            t(off + 1),
                            Some(t(off + 2)),
                        );
                        let root = der.root[si][l][r.dst.index()];
                        let first = cfg.stage_relations(stage).find(|&j| {
                            cfg.relation(j).op() == Op::Egcn && cfg.relation(j).dst == r.dst
                        }) == Some(ri);
                        let dst = &mut out[root..root + h * h];
                        if first {
                            dst.copy_from_slice(t(off + 3));
                        } else {
                            for (d, &v) in dst.iter_mut().zip(t(off + 3)) {
                                *d += v;
                            }
                        }
                    }
                    Op::Gatv2 => fold(&mut out[at..at + h * h + h], ri, t(off + 4), None),
                }
                off += rel_len(r.op());
            }
        }
    }
    for (k, ri) in cfg.anchor_relations().enumerate() {
        let at = der.anchor_fold + k * (h * h + h);
        fold(
            &mut out[at..at + h * h + h],
            ri,
            t(idx.anchor + 7 * k + 4),
            None,
        );
    }
}
