//! Human-readable summaries of configurations and graphs.

use std::fmt::Write;
use trajgraph_core::kernels::gemm::{Im2col, Mat, MatMut};

use trajgraph::config::ConfigFile;
use trajgraph::graph::Graph;
use trajgraph_core::config::Social;
use trajgraph_core::schema::{NodeType, Op, Stage};

/// The configuration's field description ([`trajgraph_core::config::fields::FIELDS`]) as JSON, with every range
/// evaluated for `cfg` (`time_table_len`'s lower bound is its `history_steps`):
/// `{"fields": [{"path", "type", "min", "max", "finite"}]}`, `type` one of u32, f32, f64, bool, social,
/// conv_layers; `min`/`max` null where the field has no range; `finite` whether a non-finite value is refused.
pub fn config_fields_json(cfg: &trajgraph_core::config::ModelConfig) -> String {
    use trajgraph_core::config::fields::{Rule, Slot, FIELDS};
    let mut c = *cfg;
    let fields: Vec<serde_json::Value> = FIELDS
        .iter()
        .filter(|f| !f.path.is_empty())
        .map(|f| {
            let ty = match (f.slot)(&mut c) {
                Slot::U32(_) => "u32",
                Slot::F32(_) => "f32",
                Slot::F64(_) => "f64",
                Slot::Bool(_) => "bool",
                Slot::Social(_) => "social",
                Slot::ConvLayers(_) => "conv_layers",
                Slot::RecordPad => "pad",
            };
            let (min, max, finite) = match f.rule {
                Rule::Range { min, max } => (Some(min), Some(max), true),
                Rule::AtLeastHistorySteps { max } => (Some(f64::from(cfg.history_steps)), Some(max), true),
                Rule::Finite => (None, None, true),
                Rule::Any => (None, None, false),
            };
            serde_json::json!({"path": f.path, "type": ty, "min": min, "max": max, "finite": finite})
        })
        .collect();
    serde_json::to_string_pretty(&serde_json::json!({ "fields": fields }))
        .expect("JSON of numbers and strings")
}

pub fn config_summary(cfg: &ConfigFile) -> String {
    let c = &cfg.config;
    let mut s = String::new();
    let social = match c.social {
        Social::Ssg => "SSG",
        Social::Full => "fully connected (HG)",
    };
    let _ = writeln!(
        s,
        "config {}: hidden {}, {} modes, {} history / {} future steps of {} s",
        cfg.name, c.hidden, c.num_modes, c.history_steps, c.future_steps, c.step_s
    );
    let _ = writeln!(
        s,
        "variant: social {social}, anchors {}, map autoencoder {}",
        c.anchors, c.map_ae
    );
    let _ = writeln!(
        s,
        "GATv2: {} heads x {} channels; relations: {}",
        c.gat_heads,
        c.gat_channels(),
        c.num_relations()
    );
    for stage in Stage::ALL {
        let _ = writeln!(
            s,
            "  {:<7} {} layer(s), {} relations",
            stage.name(),
            c.stage_layers(stage),
            c.stage_relations(stage).len()
        );
    }
    if c.map_ae {
        let macs: u64 = c.map_encoder.layers().iter().map(|l| l.macs()).sum();
        let _ = writeln!(
            s,
            "map encoder: {} layers, {}x{}x{} -> {} latent, {:.4} M multiply-adds per patch",
            c.map_encoder.n_layers,
            c.map_encoder.channels,
            c.map_encoder.patch_px,
            c.map_encoder.patch_px,
            c.latent_dim(),
            macs as f64 * 1e-6
        );
    }
    s
}

pub fn graph_summary(cfg: &ConfigFile, g: &Graph) -> String {
    let c = &cfg.config;
    let mut s = String::new();
    let _ = writeln!(
        s,
        "rb: {} agents, {} nodes; nrb: {} agents, {} nodes; m: {} segments",
        g.rb.num_agents(),
        g.rb.num_nodes(),
        g.nrb.num_agents(),
        g.nrb.num_nodes(),
        g.m.len()
    );
    for (r, e) in c.relations().zip(&g.edges) {
        let op = match r.op() {
            Op::Egcn => "eGCN",
            Op::Gatv2 => "GATv2",
        };
        let _ = writeln!(
            s,
            "  {:<24} {:>5} {:>7} edges",
            r.key().to_string(),
            op,
            e.len()
        );
    }
    if let Some(a) = &g.anchors {
        let with = (0..g.rb.num_agents())
            .filter(|&i| {
                a.mask[i * c.num_modes as usize..][..c.num_modes as usize]
                    .iter()
                    .any(|&m| m == 1)
            })
            .count();
        let _ = writeln!(
            s,
            "anchors: {with} of {} rb agents, {} polyline points",
            g.rb.num_agents(),
            a.xy.len()
        );
    }
    for t in NodeType::AGENTS {
        if g.agents(t).gt.is_some() {
            let _ = writeln!(s, "{}: ground truth attached", t.name());
        }
    }
    if let Some(o) = g.origin {
        let _ = writeln!(s, "scene origin: ({:.3}, {:.3})", o[0], o[1]);
    }
    s
}

/// The variant's name as the paper writes it: HG, then +SSG, +AP (anchor paths), +MA (map autoencoder).
pub fn variant_name(c: &trajgraph_core::config::ModelConfig) -> String {
    let mut v = String::from("HG");
    if c.social == Social::Ssg {
        v.push_str("+SSG");
    }
    if c.anchors {
        v.push_str("+AP");
    }
    if c.map_ae {
        v.push_str("+MA");
    }
    v
}

/// `trajgraph inspect`: a weight file (a one-screen summary, then the full report of [`weights_report`]) or a
/// checkpoint (its tensors, listed without converting); as text or JSON (docs/cli-json.md). The flag says whether
/// the file validates (a weight file) or could be read (a checkpoint).
pub fn inspect_report(bytes: &[u8], json: bool) -> (String, bool) {
    use trajgraph::weights::Weights;
    if !bytes.starts_with(&trajgraph_core::format::MAGIC) {
        return checkpoint_report(bytes, json);
    }
    let w = match Weights::from_bytes(bytes) {
        Ok(w) => w,
        Err(e) if json => {
            let v = serde_json::json!({"kind": "weights", "bytes": bytes.len(), "valid": false,
                                       "error": e.to_string()});
            return (format!("{v:#}\n"), false);
        }
        Err(_) => return weights_report(bytes),
    };
    let c = w.config();
    let params: usize = (0..w.len()).map(|i| w.tensor_at(i).data.len()).sum();
    let mut dtypes = std::collections::BTreeMap::<&str, usize>::new();
    for i in 0..w.len() {
        *dtypes.entry(w.stored_dtype(i).name()).or_default() += 1;
    }
    if json {
        let tensors: Vec<serde_json::Value> = (0..w.len())
            .map(|i| {
                let t = w.tensor_at(i);
                let d = w.stored_dtype(i);
                serde_json::json!({"name": t.name, "dtype": d.name(), "shape": t.shape.dims(),
                                   "bytes": t.data.len() * d.size()})
            })
            .collect();
        let v = serde_json::json!({
            "kind": "weights",
            "valid": true,
            "model": w.config_file().name,
            "variant": variant_name(c),
            "hidden": c.hidden,
            "num_modes": c.num_modes,
            "history_steps": c.history_steps,
            "future_steps": c.future_steps,
            "step_s": c.step_s,
            "tensors": w.len(),
            "parameters": params,
            "bytes": bytes.len(),
            "dtypes": dtypes,
            "fingerprint": format!("{:016x}", w.preamble().fingerprint),
            "checksum": format!("{:016x}", w.checksum()),
            "tensor_table": tensors,
        });
        return (format!("{v:#}\n"), true);
    }
    let mut s = String::new();
    let _ = writeln!(
        s,
        "weights: model {:?}, {} (hidden {}, {} modes, {} s history / {} s future)",
        w.config_file().name,
        variant_name(c),
        c.hidden,
        c.num_modes,
        f64::from(c.history_steps - 1) * f64::from(c.step_s),
        f64::from(c.future_steps) * f64::from(c.step_s)
    );
    let _ = writeln!(
        s,
        "{} tensors, {:.2} M parameters ({}), {:.1} MB; fingerprint {:016x}, checksum {:016x}; valid: yes",
        w.len(),
        params as f64 * 1e-6,
        dtypes
            .iter()
            .map(|(d, n)| format!("{n} {d}"))
            .collect::<Vec<_>>()
            .join(", "),
        bytes.len() as f64 / 1e6,
        w.preamble().fingerprint,
        w.checksum()
    );
    s.push_str("\n");
    let (detail, valid) = weights_report(bytes);
    s.push_str(&detail);
    (s, valid)
}

/// A checkpoint's tensors (name, stored dtype, shape), read by the converter's reader, not converted.
fn checkpoint_report(bytes: &[u8], json: bool) -> (String, bool) {
    use crate::convert::{read_checkpoint, Limits};
    let kind = if bytes.starts_with(b"PK\x03\x04") {
        "PyTorch zip"
    } else {
        "safetensors"
    };
    let ck = match read_checkpoint(bytes, &Limits::default()) {
        Ok(ck) => ck,
        Err(e) => {
            let s = if json {
                let v = serde_json::json!({"kind": "checkpoint", "bytes": bytes.len(), "valid": false,
                                           "error": e.to_string()});
                format!("{v:#}\n")
            } else {
                format!(
                    "{} bytes: not a weight file, and not a readable checkpoint: {e}\n",
                    bytes.len()
                )
            };
            return (s, false);
        }
    };
    let params: u64 = ck
        .tensors
        .values()
        .map(|t| t.shape.iter().product::<u64>())
        .sum();
    if json {
        let tensors: Vec<serde_json::Value> = ck
            .tensors
            .iter()
            .map(|(n, t)| serde_json::json!({"name": n, "dtype": t.stored, "shape": t.shape}))
            .collect();
        let v = serde_json::json!({
            "kind": "checkpoint",
            "format": kind,
            "valid": true,
            "tensors": ck.tensors.len(),
            "parameters": params,
            "bytes": bytes.len(),
            "metadata": ck.metadata,
            "tensor_table": tensors,
        });
        return (format!("{v:#}\n"), true);
    }
    let mut s = String::new();
    let _ = writeln!(
        s,
        "checkpoint ({kind}): {} tensors, {:.2} M elements, {:.1} MB; not converted (`trajgraph convert` with its \
         configuration makes a weight file)",
        ck.tensors.len(),
        params as f64 * 1e-6,
        bytes.len() as f64 / 1e6
    );
    for k in ck.metadata.keys() {
        let _ = writeln!(s, "metadata: {k}");
    }
    let _ = writeln!(s, "{:<64} {:>5} {:>18}", "tensor", "dtype", "shape");
    for (n, t) in &ck.tensors {
        let _ = writeln!(
            s,
            "{n:<64} {:>5} {:>18}",
            t.stored,
            format!("{:?}", t.shape)
        );
    }
    (s, true)
}

/// A report on a weight file: preamble, configuration, tensor table, and the validation verdict.
pub fn weights_report(bytes: &[u8]) -> (String, bool) {
    use trajgraph::weights::Weights;
    use trajgraph_core::format::{Preamble, MAGIC, PREAMBLE_LEN};
    let mut s = String::new();
    let _ = writeln!(s, "file: {} bytes", bytes.len());
    if bytes.len() >= PREAMBLE_LEN && bytes[..8] == MAGIC {
        let u32_at = |o: usize| u32::from_le_bytes(bytes[o..o + 4].try_into().unwrap_or([0; 4]));
        let u64_at = |o: usize| u64::from_le_bytes(bytes[o..o + 8].try_into().unwrap_or([0; 8]));
        let p = Preamble {
            file_len: u64_at(16),
            data_offset: u64_at(24),
            data_len: u64_at(32),
            tensor_count: u32_at(40),
            json_len: u32_at(44),
            fingerprint: u64_at(48),
            header_len: u32_at(56),
        };
        let _ = writeln!(
            s,
            "format version {}, {} tensors, data {} bytes at offset {}, fingerprint {:016x}",
            u32_at(8),
            p.tensor_count,
            p.data_len,
            p.data_offset,
            p.fingerprint
        );
    }
    match Weights::from_bytes(bytes) {
        Err(e) => {
            let _ = writeln!(s, "valid: NO: {e}");
            (s, false)
        }
        Ok(w) => {
            s.push_str(&config_summary(w.config_file()));
            let _ = writeln!(
                s,
                "{:<56} {:>5} {:>14} {:>10}",
                "tensor", "dtype", "shape", "bytes"
            );
            let mut by_dtype = std::collections::BTreeMap::<&str, (usize, usize)>::new();
            for i in 0..w.len() {
                let t = w.tensor_at(i);
                let d = w.stored_dtype(i);
                let nbytes = t.data.len() * d.size();
                let e = by_dtype.entry(d.name()).or_default();
                e.0 += 1;
                e.1 += nbytes;
                let _ = writeln!(
                    s,
                    "{:<56} {:>5} {:>14} {:>10}",
                    t.name,
                    d.name(),
                    t.shape.to_string(),
                    nbytes
                );
            }
            let params: usize = (0..w.len()).map(|i| w.tensor_at(i).data.len()).sum();
            for (d, (n, b)) in by_dtype {
                let _ = writeln!(s, "{n} tensors in {d}: {b} bytes");
            }
            let _ = writeln!(
                s,
                "parameters: {params}; checksum (CRC-64/XZ) {:016x}; fingerprint {:016x}",
                w.checksum(),
                w.preamble().fingerprint
            );
            let _ = writeln!(s, "valid: yes");
            (s, true)
        }
    }
}

/// What a benchmark report says about its setup.
pub struct BenchInfo {
    pub engine: &'static str,
    pub detail: String,
    pub graph: String,
    pub runs: usize,
    pub threads: usize,
    pub agents: usize,
    pub nodes: usize,
    pub edges: usize,
    pub patches: usize,
    /// Whether the run timed each stage (the CPU backend); a device pass is one submission, timed whole.
    pub staged: bool,
}

/// A per-stage latency table (milliseconds), or the same as JSON (the layout `python -m trajgraph_ref bench
/// --json` prints too, so that scripts can compare the two).
pub fn bench_report(
    per_stage: &[Vec<f64>],
    total: &mut [f64],
    json: bool,
    info: &BenchInfo,
) -> String {
    use trajgraph::timing::{Stats, STAGES};
    let ms = |v: f64| v * 1e3;
    let mut stats: Vec<(&str, Stats)> = STAGES
        .iter()
        .zip(per_stage)
        .filter(|_| info.staged)
        .map(|(n, v)| (*n, Stats::of(&mut v.clone())))
        .collect();
    stats.push(("total", Stats::of(total)));
    let mut s = String::new();
    if json {
        let stages: serde_json::Map<String, serde_json::Value> = stats
            .iter()
            .map(|(n, st)| {
                // Milliseconds to the nanosecond, not to f64's last digit.
                let r = |v: f64| (v * 1e9).round() / 1e6;
                let v = serde_json::json!({"median_ms": r(st.median), "p99_ms": r(st.p99),
                                           "max_ms": r(st.max), "min_ms": r(st.min)});
                (n.to_string(), v)
            })
            .collect();
        let v = serde_json::json!({
            "engine": info.engine, "detail": info.detail, "graph": info.graph, "runs": info.runs,
            "threads": info.threads, "agents": info.agents, "nodes": info.nodes, "edges": info.edges,
            "patches": info.patches, "stages": stages,
        });
        let _ = writeln!(s, "{v}");
    } else {
        let _ = writeln!(
            s,
            "{} ({}, {} thread(s)) on {}: {} agents, {} nodes, {} edges, {} patches; {} runs",
            info.engine,
            info.detail,
            info.threads,
            info.graph,
            info.agents,
            info.nodes,
            info.edges,
            info.patches,
            info.runs
        );
        let _ = writeln!(
            s,
            "{:<12} {:>11} {:>11} {:>11}",
            "stage", "median ms", "p99 ms", "max ms"
        );
        for (n, st) in &stats {
            let _ = writeln!(
                s,
                "{:<12} {:>11.3} {:>11.3} {:>11.3}",
                n,
                ms(st.median),
                ms(st.p99),
                ms(st.max)
            );
        }
        if !info.staged {
            let _ = writeln!(s, "(one device submission per frame: no per-stage split)");
        }
        if info.patches > 0 && info.staged {
            let enc = stats
                .iter()
                .find(|(n, _)| *n == "map_encoder")
                .map(|(_, st)| st.median)
                .unwrap_or(0.0);
            let _ = writeln!(
                s,
                "map encoder per patch: {:.3} ms",
                ms(enc) / info.patches as f64
            );
        }
    }
    s
}

/// `trajgraph bench-kernels`: on each of the model's matrix-product shapes, our kernel (the fastest this CPU
/// supports), faer's `matmul` (sequential, the same row-major operands) and this core's FMA peak, measured in the
/// same run. Each figure is the best of 7 timed rounds of about 0.2 GFLOP each, ours and faer alternating, after
/// one warm-up call of each, so that both see the same machine state.
pub fn kernel_report(cfg: &trajgraph_core::config::ModelConfig, json: bool) -> String {
    use trajgraph::cpu::{fma_peak_gflops, model_shapes, CpuGemm, GemmKind};
    use trajgraph_core::kernels::conv::{tap_offsets, tap_offsets_len, ConvGeom};
    use trajgraph_core::kernels::gemm::Gemm;
    let kind = GemmKind::detect();
    let peak = fma_peak_gflops(kind);
    let h = cfg.hidden as usize;
    let mut shapes = model_shapes(cfg, 1500);
    shapes.insert(
        1,
        (1500, 2 * h, h, "eGCN message+root, 1500 rows".to_string()),
    );
    shapes.push((23, 2 * h, h, "decoder head, 23 rows".to_string()));
    let fill = |len: usize, period: usize| -> Vec<f32> {
        (0..len)
            .map(|i| ((i % period) as f32 - (period / 2) as f32) * 0.05)
            .collect()
    };
    let mut rows = Vec::new();
    for (m, k, n, label) in shapes {
        let (a, b) = (fill(m * k, 13), fill(k * n, 7));
        let mut c = vec![0.0f32; m * n];
        let mut gemm = [CpuGemm::new(kind, k), CpuGemm::new(kind, k)];
        gemm[1].cache_weights(&[&b]);
        let ours = |g: usize| {
            gemm[g].matmul(
                MatMut::dense(&mut c, m, n),
                Mat::dense(&a, m, k).into(),
                Mat::dense(&b, k, n),
                false,
            )
        };
        rows.push((
            label,
            m,
            k,
            n,
            time_kernels(ours, faer_matmul(&a, &b, m, k, n), m * k * n),
        ));
    }
    // The map encoder as the engine runs it: the indirect (im2col-free) product over a batch of patches, read
    // through the layer's tap offsets; faer runs the same product on the materialised im2col matrix.
    if cfg.map_ae {
        let batch = trajgraph_core::model::plan::PATCH_BATCH;
        for (i, l) in cfg.map_encoder.layers().iter().enumerate() {
            let geom = ConvGeom::from(l);
            let (taps, ch) = (geom.k * geom.k, geom.in_ch);
            let (img_rows, in_len) = (geom.out_px * geom.out_px, geom.in_px * geom.in_px * ch);
            let (m, k, n) = (batch * img_rows, taps * ch, geom.out_ch);
            let mut offsets = vec![0u32; tap_offsets_len(geom.out_px, geom.k)];
            tap_offsets(&mut offsets, &geom);
            let (input, b, a) = (fill(batch * in_len, 13), fill(k * n, 7), fill(m * k, 13));
            let mut c = vec![0.0f32; m * n];
            let mut gemm = [CpuGemm::new(kind, k), CpuGemm::new(kind, k)];
            gemm[1].cache_weights(&[&b]);
            let ours = |g: usize| {
                gemm[g].matmul(
                    MatMut::dense(&mut c, m, n),
                    Im2col::new(&input, &offsets, m, taps, ch, img_rows, in_len).into(),
                    Mat::dense(&b, taps * ch, n),
                    false,
                )
            };
            let label = format!("map encoder layer {} indirect x{batch}", i + 1);
            rows.push((
                label,
                m,
                k,
                n,
                time_kernels(ours, faer_matmul(&a, &b, m, k, n), m * k * n),
            ));
        }
    }
    let mut s = String::new();
    if json {
        let items: Vec<serde_json::Value> = rows
            .iter()
            .map(|(l, m, k, n, t)| {
                serde_json::json!({"name": l, "m": m, "k": k, "n": n, "ours_gflops": t.ours,
                                   "ours_cached_gflops": t.cached, "faer_gflops": t.faer})
            })
            .collect();
        let v = serde_json::json!({"peak_gflops": peak, "kernel": kind.name(), "shapes": items});
        let _ = writeln!(s, "{v}");
        return s;
    }
    match peak {
        Some(p) => {
            let _ = writeln!(
                s,
                "measured FMA peak of one core: {p:.1} GFLOP/s; our kernel: {}; faer {} (Par::Seq)",
                kind.name(),
                "0.24"
            );
        }
        None => {
            let _ = writeln!(
                s,
                "no SIMD FMA on this CPU: no peak measured; our kernel: {}",
                kind.name()
            );
        }
    }
    if !cfg!(feature = "faer") {
        let _ = writeln!(
            s,
            "faer is not compiled in (feature `faer` of trajgraph-tools is off): its column reads \"-\""
        );
    }
    let _ = writeln!(
        s,
        "\"cached\": our kernel with B's panels packed once (CpuGemm::cache_weights), as the engine runs its weights"
    );
    let _ = writeln!(
        s,
        "{:<36} {:>5} {:>5} {:>4} | {:>9} {:>6} | {:>9} {:>6} | {:>9} {:>6} | {:>9} {:>9}",
        "shape",
        "m",
        "k",
        "n",
        "ours GF/s",
        "% peak",
        "cached",
        "% peak",
        "faer GF/s",
        "% peak",
        "ours/faer",
        "cach/faer"
    );
    for (l, m, k, n, t) in &rows {
        let pct = |g: f64| peak.map_or(String::from("-"), |p| format!("{:.0}%", 100.0 * g / p));
        let (fg, fp, ratio, cratio) = match t.faer {
            Some(f) => (
                format!("{f:.1}"),
                pct(f),
                format!("{:.2}x", t.ours / f),
                format!("{:.2}x", t.cached / f),
            ),
            None => ("-".into(), "-".into(), "-".into(), "-".into()),
        };
        let _ = writeln!(
            s,
            "{:<36} {:>5} {:>5} {:>4} | {:>9.1} {:>6} | {:>9.1} {:>6} | {:>9} {:>6} | {:>9} {:>9}",
            l,
            m,
            k,
            n,
            t.ours,
            pct(t.ours),
            t.cached,
            pct(t.cached),
            fg,
            fp,
            ratio,
            cratio
        );
    }
    s
}

/// One shape's rates, GFLOP/s: our kernel packing `B` per product, ours with `B`'s panels cached, faer.
struct KernelRates {
    ours: f64,
    cached: f64,
    faer: Option<f64>,
}

/// [`KernelRates`] of a product of `macs` multiply-adds: `ours(0)` packs per product, `ours(1)` has the cache.
/// One warm-up call each (the cached kernel packs there), then the best of 7 rounds of about 0.2 GFLOP, the three
/// alternating so that all see the same machine state.
fn time_kernels(
    mut ours: impl FnMut(usize),
    mut theirs: Option<impl FnMut()>,
    macs: usize,
) -> KernelRates {
    let flop = 2.0 * macs as f64;
    let reps = ((2e8 / flop) as usize).max(1);
    let round = |f: &mut dyn FnMut()| {
        let t = std::time::Instant::now();
        for _ in 0..reps {
            f();
        }
        t.elapsed().as_secs_f64() / reps as f64
    };
    ours(0);
    ours(1);
    if let Some(f) = theirs.as_mut() {
        f();
    }
    let mut best = [f64::MAX; 3];
    for _ in 0..7 {
        best[0] = best[0].min(round(&mut || ours(0)));
        best[1] = best[1].min(round(&mut || ours(1)));
        if let Some(f) = theirs.as_mut() {
            best[2] = best[2].min(round(f));
        }
    }
    let gflops = |secs: f64| flop / secs / 1e9;
    KernelRates {
        ours: gflops(best[0]),
        cached: gflops(best[1]),
        faer: theirs.is_some().then(|| gflops(best[2])),
    }
}

/// faer's sequential `matmul` of the same row-major operands, as a closure to time; `None` when the tools are
/// built without the `faer` feature (the fuzz build leaves it out).
#[cfg(feature = "faer")]
fn faer_matmul<'a>(
    a: &'a [f32],
    b: &'a [f32],
    m: usize,
    k: usize,
    n: usize,
) -> Option<impl FnMut() + 'a> {
    let (fa, fb) = (
        faer::MatRef::from_row_major_slice(a, m, k),
        faer::MatRef::from_row_major_slice(b, k, n),
    );
    let mut fc = vec![0.0f32; m * n];
    Some(move || {
        faer::linalg::matmul::matmul(
            faer::MatMut::from_row_major_slice_mut(&mut fc, m, n),
            faer::Accum::Replace,
            fa,
            fb,
            1.0f32,
            faer::Par::Seq,
        )
    })
}

#[cfg(not(feature = "faer"))]
fn faer_matmul(_: &[f32], _: &[f32], _: usize, _: usize, _: usize) -> Option<fn()> {
    None
}

/// `trajgraph plan`: the footprint of one forward pass at a capacity, part by part.
pub fn plan_summary(
    cfg: &ConfigFile,
    weight_bytes: Option<u64>,
    agents: u32,
    segments: u32,
    fanout: u32,
    anchor_segments: u32,
) -> String {
    use trajgraph_core::model::{Capacity, Footprint, Plan};
    let c = &cfg.config;
    let cap = Capacity::for_scene(c, [agents, agents], segments, fanout, anchor_segments);
    let plan = Plan::new(c, &cap);
    let fp = Footprint::new(c, &plan);
    let mb = |elems: usize| 4.0 * elems as f64 / 1e6;
    let tensors = trajgraph_core::manifest::num_tensors(c);
    let mut s = String::new();
    let _ = writeln!(
        s,
        "model {}: capacity {agents} rb + {agents} nrb agents ({} + {} nodes), {segments} map segments, \
         fanout {fanout}, {anchor_segments} segments per anchor",
        cfg.name,
        cap.nodes(c, NodeType::Rb),
        cap.nodes(c, NodeType::Nrb)
    );
    let outputs: usize = fp.outputs.iter().flatten().sum();
    for (what, elems, why) in [
        (
            "derived",
            fp.derived,
            "folded weights (time tables, root sums, edge MLPs)",
        ),
        (
            "arena f32",
            fp.arena_f32,
            "activations, edge hidden rows, map-encoder batch",
        ),
        ("arena u32", fp.arena_u32, "sorted edges (CSR), tap offsets"),
        ("outputs", outputs, "trajectories, scores, probabilities"),
    ] {
        let _ = writeln!(
            s,
            "  {what:<10} {:>12} bytes ({:>8.2} MB)  {why}",
            4 * elems,
            mb(elems)
        );
    }
    let _ = writeln!(
        s,
        "  {:<10} {:>12} bytes ({:>8.2} MB)  one caller arena (Footprint::bytes, 64-byte aligned parts)",
        "total",
        fp.bytes(),
        fp.bytes() as f64 / 1e6
    );
    let _ = writeln!(
        s,
        "  plus the weights{} and a table of {tensors} (start, len) tensor ranges ({} bytes)",
        weight_bytes.map_or(String::new(), |b| format!(
            " ({b} bytes, read in place when f32)"
        )),
        tensors * 2 * std::mem::size_of::<usize>()
    );
    let mut heavy: Vec<(usize, &str)> = vec![
        (
            plan.hid.iter().map(|r| r.len()).sum::<usize>() + plan.edge_hid.len(),
            "edge MLP hidden rows (eGCN means per destination, one GATv2 relation's per edge)",
        ),
        (plan.cols.len(), "map-encoder columns"),
        (
            plan.act.iter().map(|r| r.len()).sum(),
            "map-encoder activations",
        ),
        (plan.h.iter().map(|r| r.len()).sum(), "node features"),
    ];
    heavy.sort_by(|a, b| b.0.cmp(&a.0));
    let _ = writeln!(s, "largest f32 regions:");
    for (elems, what) in heavy {
        let _ = writeln!(s, "  {:>8.2} MB  {what}", mb(elems));
    }
    s
}
