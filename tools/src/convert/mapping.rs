//! From the reference's state dict to the engine's tensors (the table in docs/weight-format.md).
//!
//! For every engine tensor of the manifest, a rule names its state-dict sources and how to build it: transpose a
//! Linear weight, split eGCN's message weight into its `h` and `e` columns, flatten `att`, keep the first rows of
//! the time table, fold BatchNorm into the preceding convolution. The expected state dict is the union of the
//! sources (plus BatchNorm's `num_batches_tracked`, which is expected and ignored); every missing, unexpected or
//! misshaped entry is reported in one error.

use std::collections::{BTreeMap, BTreeSet};
use std::fmt;

use trajgraph::config::ConfigFile;
use trajgraph::weights::EngineTensor;
use trajgraph_core::config::ModelConfig;
use trajgraph_core::manifest;

use super::checkpoint::{Checkpoint, CkptTensor, Values};

/// How one engine tensor is made.
#[derive(Clone, Debug)]
enum Rule {
    /// Same values, possibly another shape (`att` [1, heads, C] -> [H]).
    Copy { src: String, src_shape: Vec<u64> },
    /// A Linear weight [out, in] stored as [in, out].
    Transpose { src: String, out: u64, inp: u64 },
    /// Columns `col..col+width` of a Linear weight [out, cols], transposed to [width, out].
    TransposeCols {
        src: String,
        out: u64,
        cols: u64,
        col: u64,
        width: u64,
    },
    /// The first `rows` rows of a [total_rows, width] table.
    Rows {
        src: String,
        total_rows: u64,
        rows: u64,
        width: u64,
    },
    /// Conv weight [out, in, k, k] with BatchNorm folded, stored as [k*k*in, out], rows in (ky, kx, c) order.
    FoldWeight {
        conv: String,
        bn: String,
        out: u64,
        inp: u64,
        k: u64,
    },
    /// Conv bias with BatchNorm folded.
    FoldBias { conv: String, bn: String, out: u64 },
}

/// The state dict does not match the configuration. All problems are listed.
#[derive(Debug, Default, PartialEq)]
pub struct MappingError {
    pub missing: Vec<(String, Vec<u64>)>,
    pub unexpected: Vec<String>,
    pub misshaped: Vec<(String, Vec<u64>, Vec<u64>)>,
    pub wrong_dtype: Vec<(String, &'static str)>,
    /// What would fix it, when the names tell: e.g. every unexpected name is an expected one under a prefix.
    pub hint: Option<String>,
}

impl fmt::Display for MappingError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        // Long lists are cut: the counts below say how many there are in all.
        const SHOW: usize = 25;
        writeln!(f, "the checkpoint does not match the configuration:")?;
        let more = |f: &mut fmt::Formatter<'_>, n: usize| {
            if n > SHOW {
                writeln!(f, "  ... and {} more", n - SHOW)
            } else {
                Ok(())
            }
        };
        for (n, s) in self.missing.iter().take(SHOW) {
            writeln!(f, "  missing    {n} {s:?}")?;
        }
        more(f, self.missing.len())?;
        for n in self.unexpected.iter().take(SHOW) {
            writeln!(f, "  unexpected {n}")?;
        }
        more(f, self.unexpected.len())?;
        for (n, want, got) in self.misshaped.iter().take(SHOW) {
            writeln!(f, "  misshaped  {n}: {got:?}, expected {want:?}")?;
        }
        more(f, self.misshaped.len())?;
        for (n, d) in self.wrong_dtype.iter().take(SHOW) {
            writeln!(f, "  dtype      {n}: {d}, expected a floating-point tensor")?;
        }
        more(f, self.wrong_dtype.len())?;
        write!(
            f,
            "({} missing, {} unexpected, {} misshaped, {} with the wrong dtype)",
            self.missing.len(),
            self.unexpected.len(),
            self.misshaped.len(),
            self.wrong_dtype.len()
        )?;
        if let Some(h) = &self.hint {
            write!(f, "\nhint: {h}")?;
        }
        Ok(())
    }
}

/// A prefix that, stripped from every unexpected name, gives expected names only: the usual wrapper prefixes
/// (`module.`, `model.`, `net.`) of other training code.
fn prefix_hint(unexpected: &[String], expected: &BTreeMap<String, Vec<u64>>) -> Option<String> {
    let first = unexpected.first()?;
    let cut = first.find('.')? + 1;
    let prefix = &first[..cut];
    let all = unexpected.iter().all(|u| {
        u.strip_prefix(prefix)
            .is_some_and(|rest| expected.contains_key(rest))
    });
    all.then(|| format!("every unexpected name is an expected one under {prefix:?}: convert with --strip-prefix {prefix}"))
}

impl std::error::Error for MappingError {}

const STAGES: [&str; 4] = ["agent", "map", "fusion", "merge"];

/// The state-dict prefix of an engine tensor-name prefix (everything before the last component(s)).
fn sd_prefix(engine: &str) -> String {
    let parts: Vec<&str> = engine.split('.').collect();
    let tail = |from: usize| {
        parts[from..]
            .iter()
            .map(|p| format!(".{p}"))
            .collect::<String>()
    };
    if parts.len() >= 3 && STAGES.contains(&parts[0]) {
        let (stage, layer) = (parts[0], parts[1]);
        if parts[2] == "norm" {
            return format!("{stage}_stage.{layer}.norms{}", tail(3));
        }
        let key = parts[2].replace("__", "___");
        return format!("{stage}_stage.{layer}.conv.convs.<{key}>{}", tail(3));
    }
    if parts[0] == "anchor" {
        return format!("anchor_convs{}", tail(1));
    }
    engine.to_string()
}

fn rules(cfg: &ModelConfig) -> Vec<(String, Vec<u32>, Rule)> {
    let h = u64::from(cfg.hidden);
    let mut out = Vec::new();
    let _ = manifest::visit::<()>(cfg, &mut |spec| {
        let name = spec.name.as_str();
        let dims: Vec<u64> = spec.shape.dims().iter().map(|&d| u64::from(d)).collect();
        let rule = if let Some(i) = name
            .strip_prefix("map_encoder.")
            .and_then(|r| r.split('.').next())
        {
            let i: usize = i.parse().expect("manifest index");
            let l = cfg.map_encoder.layers()[i];
            let conv = format!("map_encoder.blocks.{i}.conv");
            let bn = format!("map_encoder.blocks.{i}.bn");
            if name.ends_with(".wt") {
                Rule::FoldWeight {
                    conv,
                    bn,
                    out: u64::from(l.out_ch),
                    inp: u64::from(l.in_ch),
                    k: u64::from(l.kernel),
                }
            } else {
                Rule::FoldBias {
                    conv,
                    bn,
                    out: u64::from(l.out_ch),
                }
            }
        } else if name == "time_table" {
            Rule::Rows {
                src: "time_table".into(),
                total_rows: u64::from(cfg.time_table_len),
                rows: dims[0],
                width: h,
            }
        } else if let Some(p) = name.strip_suffix(".lin_msg_h.wt") {
            Rule::TransposeCols {
                src: format!("{}.lin_msg.weight", sd_prefix(p)),
                out: h,
                cols: 2 * h,
                col: 0,
                width: h,
            }
        } else if let Some(p) = name.strip_suffix(".lin_msg_e.wt") {
            Rule::TransposeCols {
                src: format!("{}.lin_msg.weight", sd_prefix(p)),
                out: h,
                cols: 2 * h,
                col: h,
                width: h,
            }
        } else if let Some(p) = name.strip_suffix(".wt") {
            Rule::Transpose {
                src: format!("{}.weight", sd_prefix(p)),
                out: dims[1],
                inp: dims[0],
            }
        } else if let Some(p) = name.strip_suffix(".b") {
            Rule::Copy {
                src: format!("{}.bias", sd_prefix(p)),
                src_shape: dims,
            }
        } else if let Some(p) = name.strip_suffix(".att") {
            let heads = u64::from(cfg.gat_heads);
            Rule::Copy {
                src: format!("{}.att", sd_prefix(p)),
                src_shape: vec![1, heads, h / heads],
            }
        } else {
            // GATv2 `bias`, LayerNorm `weight`/`bias`: same values and shape.
            Rule::Copy {
                src: sd_prefix(name),
                src_shape: dims,
            }
        };
        out.push((name.to_string(), spec.shape.dims().to_vec(), rule));
        Ok(())
    });
    out
}

/// The state dict the reference's model of `cfg` has: name -> shape (a scalar has shape []).
pub fn expected_state_dict(cfg: &ModelConfig) -> BTreeMap<String, Vec<u64>> {
    let mut sd = BTreeMap::new();
    for (_, _, rule) in rules(cfg) {
        match rule {
            Rule::Copy { src, src_shape } => {
                sd.insert(src, src_shape);
            }
            Rule::Transpose { src, out, inp } => {
                sd.insert(src, vec![out, inp]);
            }
            Rule::TransposeCols { src, out, cols, .. } => {
                sd.insert(src, vec![out, cols]);
            }
            Rule::Rows {
                src,
                total_rows,
                width,
                ..
            } => {
                sd.insert(src, vec![total_rows, width]);
            }
            Rule::FoldWeight {
                conv, out, inp, k, ..
            } => {
                sd.insert(format!("{conv}.weight"), vec![out, inp, k, k]);
            }
            Rule::FoldBias { conv, bn, out } => {
                sd.insert(format!("{conv}.bias"), vec![out]);
                for p in ["weight", "bias", "running_mean", "running_var"] {
                    sd.insert(format!("{bn}.{p}"), vec![out]);
                }
                sd.insert(format!("{bn}.num_batches_tracked"), vec![]);
            }
        }
    }
    sd
}

fn f32s<'c>(ck: &'c Checkpoint, name: &str) -> &'c [f32] {
    match &ck.tensors[name].values {
        Values::F32(v) => v,
        Values::I64(_) => unreachable!("dtype checked before building"),
    }
}

/// Builds the engine tensors of `config` from a checkpoint, in manifest order.
///
/// `progress(done, total)` is called after each tensor.
pub fn build_engine_tensors(
    config: &ConfigFile,
    ck: &Checkpoint,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<Vec<EngineTensor>, MappingError> {
    let cfg = &config.config;
    let expected = expected_state_dict(cfg);
    let mut err = MappingError::default();
    for (name, shape) in &expected {
        match ck.tensors.get(name) {
            None => err.missing.push((name.clone(), shape.clone())),
            Some(t) if &t.shape != shape => {
                err.misshaped
                    .push((name.clone(), shape.clone(), t.shape.clone()))
            }
            Some(CkptTensor {
                values: Values::I64(_),
                stored,
                ..
            }) if !name.ends_with("num_batches_tracked") => {
                err.wrong_dtype.push((name.clone(), stored))
            }
            Some(_) => {}
        }
    }
    let known: BTreeSet<&String> = expected.keys().collect();
    err.unexpected = ck
        .tensors
        .keys()
        .filter(|k| !known.contains(k))
        .cloned()
        .collect();
    err.hint = prefix_hint(&err.unexpected, &expected);
    if err != MappingError::default() {
        return Err(err);
    }

    let rules = rules(cfg);
    let total = rules.len();
    let eps = f64::from(cfg.map_encoder.bn_eps);
    let mut out = Vec::with_capacity(total);
    for (i, (name, shape, rule)) in rules.into_iter().enumerate() {
        let values: Vec<f32> = match &rule {
            Rule::Copy { src, .. } => f32s(ck, src).to_vec(),
            Rule::Transpose { src, out, inp } => {
                let w = f32s(ck, src);
                let (o, n) = (*out as usize, *inp as usize);
                (0..n * o).map(|j| w[(j % o) * n + j / o]).collect()
            }
            Rule::TransposeCols {
                src,
                out,
                cols,
                col,
                width,
            } => {
                let w = f32s(ck, src);
                let (o, c, c0, wd) = (
                    *out as usize,
                    *cols as usize,
                    *col as usize,
                    *width as usize,
                );
                (0..wd * o).map(|j| w[(j % o) * c + c0 + j / o]).collect()
            }
            Rule::Rows {
                src, rows, width, ..
            } => f32s(ck, src)[..(*rows * *width) as usize].to_vec(),
            Rule::FoldWeight {
                conv,
                bn,
                out,
                inp,
                k,
            } => {
                // PyTorch [out][c][ky][kx] -> engine row (ky, kx, c), column out.
                let w = f32s(ck, &format!("{conv}.weight"));
                let scale = bn_scale(ck, bn, eps);
                let (o, c, k) = (*out as usize, *inp as usize, *k as usize);
                let mut v = vec![0f32; k * k * c * o];
                for oc in 0..o {
                    for ci in 0..c {
                        for ky in 0..k {
                            for kx in 0..k {
                                let src = ((oc * c + ci) * k + ky) * k + kx;
                                let row = (ky * k + kx) * c + ci;
                                v[row * o + oc] = (f64::from(w[src]) * scale[oc]) as f32;
                            }
                        }
                    }
                }
                v
            }
            Rule::FoldBias { conv, bn, .. } => {
                let b = f32s(ck, &format!("{conv}.bias"));
                let scale = bn_scale(ck, bn, eps);
                let mean = f32s(ck, &format!("{bn}.running_mean"));
                let beta = f32s(ck, &format!("{bn}.bias"));
                (0..b.len())
                    .map(|o| {
                        ((f64::from(b[o]) - f64::from(mean[o])) * scale[o] + f64::from(beta[o]))
                            as f32
                    })
                    .collect()
            }
        };
        out.push(EngineTensor {
            name,
            shape,
            values,
        });
        progress(i + 1, total);
    }
    Ok(out)
}

/// gamma / sqrt(running_var + eps), in f64.
fn bn_scale(ck: &Checkpoint, bn: &str, eps: f64) -> Vec<f64> {
    let gamma = f32s(ck, &format!("{bn}.weight"));
    let var = f32s(ck, &format!("{bn}.running_var"));
    gamma
        .iter()
        .zip(var)
        .map(|(&g, &v)| f64::from(g) / (f64::from(v) + eps).sqrt())
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn prefixes_follow_the_module_tree() {
        assert_eq!(
            sd_prefix("fusion.1.m__traffic_info__rb.lin_l"),
            "fusion_stage.1.conv.convs.<m___traffic_info___rb>.lin_l"
        );
        assert_eq!(sd_prefix("agent.0.norm.rb"), "agent_stage.0.norms.rb");
        assert_eq!(sd_prefix("anchor.3.lin_edge"), "anchor_convs.3.lin_edge");
        assert_eq!(sd_prefix("heads.rb.2.traj.0"), "heads.rb.2.traj.0");
        assert_eq!(
            sd_prefix("map.1.m__suc2__m"),
            "map_stage.1.conv.convs.<m___suc2___m>"
        );
    }
}
