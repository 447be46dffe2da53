//! The architecture manifest: the exact list of engine tensors (names, shapes, order) a configuration implies.
//!
//! A weight file is valid only if its tensor table equals this list; the architecture fingerprint is a hash of it.
//! Layout conventions of engine tensors (the converter produces them, docs/weight-format.md has the mapping from
//! PyTorch state-dict names):
//!
//! - `*.wt`: a Linear weight stored transposed, `[in, out]` row-major (PyTorch stores `[out, in]`), so that
//!   `y = x . wt + b` streams rows of `wt`; `*.b`: its bias `[out]`.
//! - eGCN's message Linear over `[h_src ; e]` is split into `lin_msg_h.wt` (the `h` columns) and `lin_msg_e.wt`
//!   (the `e` columns), bias `lin_msg.b`; `lin_root.wt` has no bias.
//! - GATv2: `lin_l`, `lin_r` (with bias), `lin_edge.wt`, `att` flattened to `[heads * channels]`, output `bias`.
//! - `map_encoder.<i>.wt`: the convolution with BatchNorm folded in, `[k * k * in, out]` with rows in
//!   (ky, kx, channel) order, the im2col column order over channels-last activations; `map_encoder.<i>.b` its
//!   folded bias.
//! - `time_table`: the first `history_steps` rows of the fixed HGT table.

use core::fmt;

use crate::config::{ModelConfig, GEOM_EDGE_DIM, NODE_FEATURE_DIM};
use crate::name::NameBuf;
use crate::schema::{NodeType, Op, Stage};

/// Most dimensions of an engine tensor.
pub const MAX_DIMS: usize = 4;

/// A tensor shape of 1 to [`MAX_DIMS`] dimensions.
#[derive(Clone, Copy, PartialEq, Eq)]
pub struct Shape {
    dims: [u32; MAX_DIMS],
    ndim: u8,
}

impl Shape {
    /// # Panics
    /// If `dims` is empty or longer than [`MAX_DIMS`].
    #[track_caller]
    pub fn new(dims: &[u32]) -> Shape {
        assert!(
            !dims.is_empty() && dims.len() <= MAX_DIMS,
            "shape of {} dims",
            dims.len()
        );
        let mut d = [0u32; MAX_DIMS];
        d[..dims.len()].copy_from_slice(dims);
        Shape {
            dims: d,
            ndim: dims.len() as u8,
        }
    }

    pub fn dims(&self) -> &[u32] {
        &self.dims[..self.ndim as usize]
    }

    /// Element count, or `None` on overflow.
    pub fn numel(&self) -> Option<u64> {
        self.dims()
            .iter()
            .try_fold(1u64, |acc, &d| acc.checked_mul(u64::from(d)))
    }
}

impl fmt::Debug for Shape {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("[")?;
        for (i, d) in self.dims().iter().enumerate() {
            if i > 0 {
                f.write_str(", ")?;
            }
            write!(f, "{d}")?;
        }
        f.write_str("]")
    }
}

impl fmt::Display for Shape {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        fmt::Debug::fmt(self, f)
    }
}

/// One expected tensor.
#[derive(Clone, Copy, Debug)]
pub struct TensorSpec {
    pub name: NameBuf,
    pub shape: Shape,
}

fn spec(name: NameBuf, dims: &[u32]) -> TensorSpec {
    TensorSpec {
        name,
        shape: Shape::new(dims),
    }
}

type Visitor<'v, E> = dyn FnMut(&TensorSpec) -> Result<(), E> + 'v;

/// The manifest being walked: hands every tensor to the visitor and counts them, so that each group's handle
/// records the index its first tensor gets.
struct Walk<'v, 'f, E> {
    f: &'f mut Visitor<'v, E>,
    next: u32,
}

impl<E> Walk<'_, '_, E> {
    fn tensor(&mut self, name: NameBuf, dims: &[u32]) -> Result<u32, E> {
        (self.f)(&spec(name, dims))?;
        self.next += 1;
        Ok(self.next - 1)
    }

    fn linear(&mut self, p: NameBuf, din: u32, dout: u32) -> Result<Linear, E> {
        let w = self.tensor(crate::name!("{p}.wt"), &[din, dout])?;
        self.tensor(crate::name!("{p}.b"), &[dout])?;
        Ok(Linear(w))
    }

    fn mlp(&mut self, p: NameBuf, din: u32, dhid: u32, dout: u32) -> Result<Mlp, E> {
        let l0 = self.linear(crate::name!("{p}.0"), din, dhid)?;
        self.linear(crate::name!("{p}.2"), dhid, dout)?;
        Ok(Mlp(l0.0))
    }

    fn egcn(&mut self, p: NameBuf, h: u32) -> Result<Egcn, E> {
        let first = self.tensor(crate::name!("{p}.lin_msg_h.wt"), &[h, h])?;
        self.tensor(crate::name!("{p}.lin_msg_e.wt"), &[h, h])?;
        self.tensor(crate::name!("{p}.lin_msg.b"), &[h])?;
        self.tensor(crate::name!("{p}.lin_root.wt"), &[h, h])?;
        Ok(Egcn(first))
    }

    fn gat(&mut self, p: NameBuf, h: u32) -> Result<Gat, E> {
        let first = self.linear(crate::name!("{p}.lin_l"), h, h)?;
        self.linear(crate::name!("{p}.lin_r"), h, h)?;
        self.tensor(crate::name!("{p}.lin_edge.wt"), &[h, h])?;
        self.tensor(crate::name!("{p}.att"), &[h])?;
        self.tensor(crate::name!("{p}.bias"), &[h])?;
        Ok(Gat(first.0))
    }
}

// Typed handles: the index of a group's first tensor, with accessors for its members. Each group's members are
// emitted by the `Walk` method of the same name, in the order the accessors count them; the tests check every
// accessor against the tensor's name.

/// A Linear: `.wt` `[in, out]` and its bias `.b`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Linear(u32);

impl Linear {
    pub fn w(self) -> usize {
        self.0 as usize
    }
    pub fn b(self) -> usize {
        self.0 as usize + 1
    }
}

/// A two-layer MLP `Linear -> ReLU -> Linear` (PyTorch's `.0` and `.2`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Mlp(u32);

impl Mlp {
    pub fn l0(self) -> Linear {
        Linear(self.0)
    }
    pub fn l2(self) -> Linear {
        Linear(self.0 + 2)
    }
}

/// An eGCN relation of one layer: the message Linear split into its `h` and `e` columns, its bias, the root
/// weight (no bias).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Egcn(u32);

impl Egcn {
    /// Tensors of the group.
    pub const LEN: u32 = 4;
    pub fn msg_h(self) -> usize {
        self.0 as usize
    }
    pub fn msg_e(self) -> usize {
        self.0 as usize + 1
    }
    pub fn msg_b(self) -> usize {
        self.0 as usize + 2
    }
    pub fn root(self) -> usize {
        self.0 as usize + 3
    }
}

/// A GATv2 weight set: `lin_l`, `lin_r` (with biases), `lin_edge` (no bias), `att`, the output `bias`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Gat(u32);

impl Gat {
    /// Tensors of the group.
    pub const LEN: u32 = 7;
    pub fn lin_l(self) -> Linear {
        Linear(self.0)
    }
    pub fn lin_r(self) -> Linear {
        Linear(self.0 + 2)
    }
    pub fn lin_edge(self) -> usize {
        self.0 as usize + 4
    }
    pub fn att(self) -> usize {
        self.0 as usize + 5
    }
    pub fn bias(self) -> usize {
        self.0 as usize + 6
    }
}

/// One relation's weights in a heterogeneous layer.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RelWeights {
    Egcn(Egcn),
    Gat(Gat),
}

/// A LayerNorm's `weight` (gamma) and `bias` (beta).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Norm(u32);

impl Norm {
    pub fn gamma(self) -> usize {
        self.0 as usize
    }
    pub fn beta(self) -> usize {
        self.0 as usize + 1
    }
}

/// Layer `l` of a stage: its relations' weight sets in the stage's relation order, then one LayerNorm per
/// destination type.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Layer(u32);

impl Layer {
    /// The weights of every relation of `stage` in this layer, with the relation's canonical index.
    pub fn relations(
        self,
        cfg: &ModelConfig,
        stage: Stage,
    ) -> impl Iterator<Item = (usize, RelWeights)> + '_ {
        let mut next = self.0;
        cfg.stage_relations(stage).map(move |i| {
            let w = match cfg.relation(i).op() {
                Op::Egcn => RelWeights::Egcn(Egcn(next)),
                Op::Gatv2 => RelWeights::Gat(Gat(next)),
            };
            next += match w {
                RelWeights::Egcn(_) => Egcn::LEN,
                RelWeights::Gat(_) => Gat::LEN,
            };
            (i, w)
        })
    }

    /// The LayerNorm of the stage's `pos`-th destination type.
    pub fn norm(self, cfg: &ModelConfig, stage: Stage, pos: usize) -> Norm {
        let rels: u32 = self
            .relations(cfg, stage)
            .map(|(_, w)| match w {
                RelWeights::Egcn(_) => Egcn::LEN,
                RelWeights::Gat(_) => Gat::LEN,
            })
            .sum();
        Norm(self.0 + rels + 2 * pos as u32)
    }
}

/// A decoder head of one mode: trajectory MLP, score MLP.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Head {
    pub traj: Mlp,
    pub score: Mlp,
}

/// Most modes a configuration may have (`$.num_modes`).
pub const MAX_MODES: usize = 64;

/// Where every tensor group of a configuration is, by typed handle (tensor indices in manifest order). Made by
/// [`layout`] from the same walk that [`visit`] is, so it cannot disagree with the manifest.
#[derive(Clone, Copy, Debug)]
pub struct Layout {
    /// Per node type (rb, nrb, m).
    pub node_embed: [Mlp; 3],
    /// Per relation, canonical order.
    pub edge_embed: [Mlp; crate::schema::MAX_RELATIONS],
    /// Per agent type (rb, nrb).
    pub time_enc: [Linear; 2],
    pub time_table: usize,
    /// Per stage (`Stage::ALL` order) and layer.
    pub layer: [[Layer; crate::model::MAX_LAYERS]; 4],
    /// MA: per agent type.
    pub map_ctx: [Mlp; 2],
    /// MA: per encoder layer (BatchNorm folded in).
    pub map_enc: [Linear; crate::config::MAX_CONV_LAYERS],
    /// AP: per mode.
    pub anchor: [Gat; MAX_MODES],
    /// Per agent type and mode.
    pub heads: [[Head; MAX_MODES]; 2],
    /// Tensors in all.
    pub count: usize,
}

/// Calls `f` for every engine tensor of `cfg`, in file order. Stops at the first error `f` returns.
pub fn visit<E>(
    cfg: &ModelConfig,
    f: &mut impl FnMut(&TensorSpec) -> Result<(), E>,
) -> Result<(), E> {
    walk(cfg, f).map(|_| ())
}

/// The typed handles of `cfg`'s tensor groups (`cfg` validated: its counts fit the handle arrays).
pub fn layout(cfg: &ModelConfig) -> Layout {
    match walk::<core::convert::Infallible>(cfg, &mut |_| Ok(())) {
        Ok(l) => l,
        Err(never) => match never {},
    }
}

/// [`visit`] and [`layout`] in one walk: calls `f` for every tensor and returns the handles (for a binder that
/// checks each tensor and then reads them by handle).
pub fn walk<E>(
    cfg: &ModelConfig,
    f: &mut impl FnMut(&TensorSpec) -> Result<(), E>,
) -> Result<Layout, E> {
    let f: &mut Visitor<'_, E> = f;
    let mut w = Walk { f, next: 0 };
    let mut out = Layout {
        node_embed: [Mlp::default(); 3],
        edge_embed: [Mlp::default(); crate::schema::MAX_RELATIONS],
        time_enc: [Linear::default(); 2],
        time_table: 0,
        layer: [[Layer::default(); crate::model::MAX_LAYERS]; 4],
        map_ctx: [Mlp::default(); 2],
        map_enc: [Linear::default(); crate::config::MAX_CONV_LAYERS],
        anchor: [Gat::default(); MAX_MODES],
        heads: [[Head::default(); MAX_MODES]; 2],
        count: 0,
    };
    let h = cfg.hidden;
    for t in NodeType::ALL {
        out.node_embed[t.index()] = w.mlp(
            crate::name!("node_embed.{}", t.name()),
            NODE_FEATURE_DIM as u32,
            h,
            h,
        )?;
    }
    // Handles go into fixed arrays sized for validated configurations; for any other the walk still visits every
    // tensor (format checks run on unvalidated records) and only the handles past the arrays are not kept.
    fn keep<T>(slot: Option<&mut T>, v: T) {
        if let Some(s) = slot {
            *s = v;
        }
    }
    for (i, r) in cfg.relations().enumerate() {
        let m = w.mlp(
            crate::name!("edge_embed.{}", r.key()),
            r.edge_dim() as u32,
            h,
            h,
        )?;
        keep(out.edge_embed.get_mut(i), m);
    }
    for t in NodeType::AGENTS {
        out.time_enc[t.index()] = w.linear(crate::name!("time_enc.{}", t.name()), h, h)?;
    }
    out.time_table = w.tensor(crate::name!("time_table"), &[cfg.history_steps, h])? as usize;
    for (si, stage) in Stage::ALL.into_iter().enumerate() {
        for l in 0..cfg.stage_layers(stage) {
            keep(out.layer[si].get_mut(l), Layer(w.next));
            for i in cfg.stage_relations(stage) {
                let r = cfg.relation(i);
                let p = crate::name!("{}.{l}.{}", stage.name(), r.key());
                match r.op() {
                    Op::Egcn => {
                        w.egcn(p, h)?;
                    }
                    Op::Gatv2 => {
                        w.gat(p, h)?;
                    }
                }
            }
            for t in cfg.stage_dst_types(stage) {
                w.tensor(
                    crate::name!("{}.{l}.norm.{}.weight", stage.name(), t.name()),
                    &[h],
                )?;
                w.tensor(
                    crate::name!("{}.{l}.norm.{}.bias", stage.name(), t.name()),
                    &[h],
                )?;
            }
        }
    }
    if cfg.map_ae {
        let latent = cfg.latent_dim() as u32;
        for t in NodeType::AGENTS {
            out.map_ctx[t.index()] =
                w.mlp(crate::name!("map_ctx.{}", t.name()), h + latent, h, h)?;
        }
        for (i, l) in cfg.map_encoder.layers().iter().enumerate() {
            let lin = w.linear(
                crate::name!("map_encoder.{i}"),
                l.kernel * l.kernel * l.in_ch,
                l.out_ch,
            )?;
            keep(out.map_enc.get_mut(i), lin);
        }
    }
    if cfg.anchors {
        for k in 0..cfg.num_modes as usize {
            let g = w.gat(crate::name!("anchor.{k}"), h)?;
            keep(out.anchor.get_mut(k), g);
        }
    }
    let fut2 = 2 * cfg.future_steps;
    for t in NodeType::AGENTS {
        let din = if t == NodeType::Rb {
            cfg.rb_head_in() as u32
        } else {
            h
        };
        for k in 0..cfg.num_modes as usize {
            let traj = w.mlp(crate::name!("heads.{}.{k}.traj", t.name()), din, h, fut2)?;
            let score = w.mlp(crate::name!("heads.{}.{k}.score", t.name()), din, h, 1)?;
            keep(out.heads[t.index()].get_mut(k), Head { traj, score });
        }
    }
    out.count = w.next as usize;
    Ok(out)
}

/// Number of engine tensors of `cfg`.
pub fn num_tensors(cfg: &ModelConfig) -> usize {
    let mut n = 0usize;
    let _ = visit::<()>(cfg, &mut |_| {
        n += 1;
        Ok(())
    });
    n
}

/// Total f32 parameter count of `cfg`.
pub fn num_parameters(cfg: &ModelConfig) -> u64 {
    let mut n = 0u64;
    let _ = visit::<()>(cfg, &mut |s| {
        n += s.shape.numel().unwrap_or(0);
        Ok(())
    });
    n
}

/// FNV-1a (64-bit) over every expected tensor's name, a 0 byte, its rank and dimensions (u32 LE).
/// It identifies the architecture; integrity is the checksum's job.
pub fn fingerprint(cfg: &ModelConfig) -> u64 {
    const OFFSET: u64 = 0xcbf2_9ce4_8422_2325;
    const PRIME: u64 = 0x0000_0100_0000_01b3;
    let mut hash = OFFSET;
    let mut feed = |bytes: &[u8]| {
        for &b in bytes {
            hash ^= u64::from(b);
            hash = hash.wrapping_mul(PRIME);
        }
    };
    let _ = visit::<()>(cfg, &mut |s| {
        feed(s.name.as_str().as_bytes());
        feed(&[0, s.shape.dims().len() as u8]);
        for d in s.shape.dims() {
            feed(&d.to_le_bytes());
        }
        Ok(())
    });
    hash
}

// Geometric edge features are 3-dim everywhere but SSG; the manifest relies on Relation::edge_dim for that.
const _: () = assert!(GEOM_EDGE_DIM == 3);

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Social;
    use std::string::String;
    use std::vec::Vec;

    fn names(cfg: &ModelConfig) -> Vec<String> {
        let mut v = Vec::new();
        visit::<()>(cfg, &mut |s| {
            v.push(String::from(s.name.as_str()));
            Ok(())
        })
        .unwrap();
        v
    }

    #[test]
    fn paper_manifest_is_unique_and_sized() {
        let cfg = ModelConfig::paper();
        let n = names(&cfg);
        let mut sorted = n.clone();
        sorted.sort();
        sorted.dedup();
        assert_eq!(sorted.len(), n.len(), "duplicate tensor names");
        assert_eq!(n[0], "node_embed.rb.0.wt");
        assert!(n.contains(&String::from("fusion.1.m__traffic_info__nrb.att")));
        assert!(n.contains(&String::from("map_encoder.5.wt")));
        // The paper-sized model has about 8.2 million parameters (the reference's state dict without BN stats).
        let p = num_parameters(&cfg);
        assert!((8_000_000..8_500_000).contains(&p), "{p}");
    }

    /// Every accessor of every handle points at the tensor its name says, for the paper model, a model with
    /// HG only (no map encoder, no anchors) and a model with fully connected social edges.
    #[test]
    fn every_handle_names_its_tensor() {
        let mut hg = ModelConfig::paper();
        hg.map_ae = false;
        hg.anchors = false;
        let mut full = ModelConfig::paper();
        full.social = Social::Full;
        for cfg in [ModelConfig::paper(), hg, full] {
            let n = names(&cfg);
            let lay = layout(&cfg);
            assert_eq!(lay.count, n.len());
            let is = |i: usize, suffix: &str| {
                assert!(
                    n[i].ends_with(suffix),
                    "tensor {i} is {}, expected *{suffix}",
                    n[i]
                );
            };
            let lin = |l: Linear, p: &str| {
                is(l.w(), &std::format!("{p}.wt"));
                is(l.b(), &std::format!("{p}.b"));
            };
            let mlp = |m: Mlp, p: &str| {
                lin(m.l0(), &std::format!("{p}.0"));
                lin(m.l2(), &std::format!("{p}.2"));
            };
            let gat = |g: Gat, p: &str| {
                lin(g.lin_l(), &std::format!("{p}.lin_l"));
                lin(g.lin_r(), &std::format!("{p}.lin_r"));
                is(g.lin_edge(), &std::format!("{p}.lin_edge.wt"));
                is(g.att(), &std::format!("{p}.att"));
                is(g.bias(), &std::format!("{p}.bias"));
            };
            for t in NodeType::ALL {
                mlp(
                    lay.node_embed[t.index()],
                    &std::format!("node_embed.{}", t.name()),
                );
            }
            for (i, r) in cfg.relations().enumerate() {
                mlp(lay.edge_embed[i], &std::format!("edge_embed.{}", r.key()));
            }
            for t in NodeType::AGENTS {
                lin(
                    lay.time_enc[t.index()],
                    &std::format!("time_enc.{}", t.name()),
                );
            }
            is(lay.time_table, "time_table");
            for (si, stage) in Stage::ALL.into_iter().enumerate() {
                for l in 0..cfg.stage_layers(stage) {
                    let layer = lay.layer[si][l];
                    for (i, w) in layer.relations(&cfg, stage) {
                        let p = std::format!("{}.{l}.{}", stage.name(), cfg.relation(i).key());
                        match w {
                            RelWeights::Egcn(e) => {
                                is(e.msg_h(), &std::format!("{p}.lin_msg_h.wt"));
                                is(e.msg_e(), &std::format!("{p}.lin_msg_e.wt"));
                                is(e.msg_b(), &std::format!("{p}.lin_msg.b"));
                                is(e.root(), &std::format!("{p}.lin_root.wt"));
                            }
                            RelWeights::Gat(g) => gat(g, &p),
                        }
                    }
                    for (pos, t) in cfg.stage_dst_types(stage).iter().enumerate() {
                        let norm = layer.norm(&cfg, stage, pos);
                        let p = std::format!("{}.{l}.norm.{}", stage.name(), t.name());
                        is(norm.gamma(), &std::format!("{p}.weight"));
                        is(norm.beta(), &std::format!("{p}.bias"));
                    }
                }
            }
            if cfg.map_ae {
                for t in NodeType::AGENTS {
                    mlp(
                        lay.map_ctx[t.index()],
                        &std::format!("map_ctx.{}", t.name()),
                    );
                }
                for i in 0..cfg.map_encoder.n_layers as usize {
                    lin(lay.map_enc[i], &std::format!("map_encoder.{i}"));
                }
            }
            for k in 0..cfg.num_modes as usize {
                if cfg.anchors {
                    gat(lay.anchor[k], &std::format!("anchor.{k}"));
                }
                for t in NodeType::AGENTS {
                    let hd = lay.heads[t.index()][k];
                    mlp(hd.traj, &std::format!("heads.{}.{k}.traj", t.name()));
                    mlp(hd.score, &std::format!("heads.{}.{k}.score", t.name()));
                }
            }
        }
    }

    /// The format checks walk the manifest of a decoded record before validating it: counts past the handle
    /// arrays must not panic.
    #[test]
    fn counts_beyond_a_valid_configuration_still_walk() {
        let mut cfg = ModelConfig::paper();
        cfg.num_modes = 100;
        cfg.layers.merge = 20;
        let n = num_tensors(&cfg);
        assert!(n > num_tensors(&ModelConfig::paper()));
        let _ = fingerprint(&cfg);
    }

    #[test]
    fn fingerprint_changes_with_the_architecture() {
        let a = ModelConfig::paper();
        let mut b = a;
        b.social = Social::Full;
        let mut c = a;
        c.layers.fusion = 1;
        let mut d = a;
        d.graph.crop_m = 100.0; // graph parameters do not change the network
        assert_ne!(fingerprint(&a), fingerprint(&b));
        assert_ne!(fingerprint(&a), fingerprint(&c));
        assert_eq!(fingerprint(&a), fingerprint(&d));
    }
}
