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

fn linear<E>(f: &mut Visitor<'_, E>, p: NameBuf, din: u32, dout: u32, bias: bool) -> Result<(), E> {
    f(&spec(crate::name!("{p}.wt"), &[din, dout]))?;
    if bias {
        f(&spec(crate::name!("{p}.b"), &[dout]))?;
    }
    Ok(())
}

fn mlp<E>(f: &mut Visitor<'_, E>, p: NameBuf, din: u32, dhid: u32, dout: u32) -> Result<(), E> {
    linear(f, crate::name!("{p}.0"), din, dhid, true)?;
    linear(f, crate::name!("{p}.2"), dhid, dout, true)
}

fn gat<E>(f: &mut Visitor<'_, E>, p: NameBuf, h: u32) -> Result<(), E> {
    f(&spec(crate::name!("{p}.lin_l.wt"), &[h, h]))?;
    f(&spec(crate::name!("{p}.lin_l.b"), &[h]))?;
    f(&spec(crate::name!("{p}.lin_r.wt"), &[h, h]))?;
    f(&spec(crate::name!("{p}.lin_r.b"), &[h]))?;
    f(&spec(crate::name!("{p}.lin_edge.wt"), &[h, h]))?;
    f(&spec(crate::name!("{p}.att"), &[h]))?;
    f(&spec(crate::name!("{p}.bias"), &[h]))
}

/// Calls `f` for every engine tensor of `cfg`, in file order. Stops at the first error `f` returns.
pub fn visit<E>(
    cfg: &ModelConfig,
    f: &mut impl FnMut(&TensorSpec) -> Result<(), E>,
) -> Result<(), E> {
    let f: &mut Visitor<'_, E> = f;
    let h = cfg.hidden;
    for t in NodeType::ALL {
        mlp(
            f,
            crate::name!("node_embed.{}", t.name()),
            NODE_FEATURE_DIM as u32,
            h,
            h,
        )?;
    }
    for r in cfg.relations() {
        mlp(
            f,
            crate::name!("edge_embed.{}", r.key()),
            r.edge_dim() as u32,
            h,
            h,
        )?;
    }
    for t in NodeType::AGENTS {
        linear(f, crate::name!("time_enc.{}", t.name()), h, h, true)?;
    }
    f(&spec(crate::name!("time_table"), &[cfg.history_steps, h]))?;
    for stage in Stage::ALL {
        for l in 0..cfg.stage_layers(stage) {
            for i in cfg.stage_relations(stage) {
                let r = cfg.relation(i);
                let p = crate::name!("{}.{l}.{}", stage.name(), r.key());
                match r.op() {
                    Op::Egcn => {
                        f(&spec(crate::name!("{p}.lin_msg_h.wt"), &[h, h]))?;
                        f(&spec(crate::name!("{p}.lin_msg_e.wt"), &[h, h]))?;
                        f(&spec(crate::name!("{p}.lin_msg.b"), &[h]))?;
                        f(&spec(crate::name!("{p}.lin_root.wt"), &[h, h]))?;
                    }
                    Op::Gatv2 => gat(f, p, h)?,
                }
            }
            for t in cfg.stage_dst_types(stage) {
                f(&spec(
                    crate::name!("{}.{l}.norm.{}.weight", stage.name(), t.name()),
                    &[h],
                ))?;
                f(&spec(
                    crate::name!("{}.{l}.norm.{}.bias", stage.name(), t.name()),
                    &[h],
                ))?;
            }
        }
    }
    if cfg.map_ae {
        let latent = cfg.latent_dim() as u32;
        for t in NodeType::AGENTS {
            mlp(f, crate::name!("map_ctx.{}", t.name()), h + latent, h, h)?;
        }
        for (i, l) in cfg.map_encoder.layers().iter().enumerate() {
            f(&spec(
                crate::name!("map_encoder.{i}.wt"),
                &[l.kernel * l.kernel * l.in_ch, l.out_ch],
            ))?;
            f(&spec(crate::name!("map_encoder.{i}.b"), &[l.out_ch]))?;
        }
    }
    if cfg.anchors {
        for k in 0..cfg.num_modes {
            gat(f, crate::name!("anchor.{k}"), h)?;
        }
    }
    let fut2 = 2 * cfg.future_steps;
    for t in NodeType::AGENTS {
        let din = if t == NodeType::Rb {
            cfg.rb_head_in() as u32
        } else {
            h
        };
        for k in 0..cfg.num_modes {
            mlp(f, crate::name!("heads.{}.{k}.traj", t.name()), din, h, fut2)?;
            mlp(f, crate::name!("heads.{}.{k}.score", t.name()), din, h, 1)?;
        }
    }
    Ok(())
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
