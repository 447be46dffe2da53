//! The engine against the PyTorch reference's committed outputs (weights/golden), for every golden config and
//! graph: trajectories, scores and probabilities, and every intermediate stage on the graphs that carry them.

use std::collections::BTreeMap;
use std::path::PathBuf;

use trajgraph::backend::{Backend, BackendError};
use trajgraph::config::ConfigFile;
use trajgraph::cpu::GemmKind;
use trajgraph::engine::{capacity_for, graph_input, Engine, EngineError};
use trajgraph::graph::Graph;
use trajgraph::tensorfile::{ElemType, TensorFile};
use trajgraph::weights::Weights;
use trajgraph_core::model::Probe;

#[path = "support/data.rs"]
mod data;

/// MODEL parity tolerance: |engine - reference| <= 1e-4 * (1 + |reference|).
const TOL: f32 = 1e-4;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The intermediates of a forward pass (when the second field asks for them).
struct Record(BTreeMap<String, Vec<f32>>, bool);

impl Probe for Record {
    fn wants_tensors(&self) -> bool {
        self.1
    }
    fn tensor(&mut self, name: &str, _rows: usize, _cols: usize, data: &[f32]) {
        self.0.insert(name.to_string(), data.to_vec());
    }
}

fn worst(got: &[f32], want: &[f32]) -> (f32, usize) {
    assert_eq!(got.len(), want.len());
    got.iter()
        .zip(want)
        .enumerate()
        .fold((0.0, 0), |(w, wi), (i, (&g, &r))| {
            let e = (g - r).abs() / (1.0 + r.abs());
            if e > w {
                (e, i)
            } else {
                (w, wi)
            }
        })
}

fn reference_f32(reference: &TensorFile<'_>, key: &str) -> Vec<f32> {
    let (_, bytes) = [1usize, 2, 3, 4]
        .iter()
        .find_map(|&rank| reference.get(key, ElemType::F32, &[None; 4][..rank]).ok())
        .unwrap_or_else(|| panic!("reference output lacks {key}"));
    bytes
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

/// The executor a parity run uses: the CPU backend with one kernel set, or the wgpu backend.
#[derive(Clone, Copy, Debug)]
enum Exec {
    Cpu(GemmKind),
    Wgpu,
}

/// Builds the engine for `exec`; `None` (after saying why) when the wgpu backend finds no adapter and
/// `TRAJGRAPH_REQUIRE_GPU` is unset. CI sets it, so there a missing Vulkan driver fails the test.
fn engine(weights: Weights, cap: trajgraph_core::model::Capacity, exec: Exec) -> Option<Engine> {
    match exec {
        Exec::Cpu(kind) => Some(Engine::with_kernels(weights, cap, kind).unwrap()),
        Exec::Wgpu => match Engine::with_backend(weights, cap, Backend::Wgpu) {
            Ok(e) => Some(e),
            Err(EngineError::Backend(e @ BackendError::NoAdapter(_))) => {
                data::skip(&e.to_string(), "TRAJGRAPH_REQUIRE_GPU");
                None
            }
            Err(e) => panic!("wgpu backend: {e}"),
        },
    }
}

fn check(name: &str, exec: Exec) {
    let cfg =
        ConfigFile::load(&root().join(format!("tools/reference/configs/{name}.json"))).unwrap();
    for i in 0..3 {
        let g = Graph::read(
            &root().join(format!("weights/golden/{name}.graph{i}.safetensors")),
            &cfg.config,
        )
        .unwrap();
        let out_bytes =
            std::fs::read(root().join(format!("weights/golden/{name}.graph{i}.out.safetensors")))
                .unwrap();
        let reference = TensorFile::parse(&out_bytes).unwrap();
        let weights = Weights::open(&root().join(format!("weights/golden/{name}.tgw"))).unwrap();
        let Some(mut engine) = engine(weights, capacity_for(&g, &cfg.config), exec) else {
            return;
        };
        // The device records no intermediates: its run compares the outputs.
        let mut rec = Record(BTreeMap::new(), matches!(exec, Exec::Cpu(_)));
        let p = engine
            .forward_with(&graph_input(&g, &cfg.config), &mut rec)
            .unwrap();
        // Intermediates first: they locate a divergence.
        let (mut compared, mut max_err) = (0, 0.0f32);
        for (stage, got) in &rec.0 {
            let key = format!("stage.{stage}");
            if reference.contains(&key) {
                let want = reference_f32(&reference, &key);
                let (e, at) = worst(got, &want);
                assert!(
                    e <= TOL,
                    "{name} graph {i} {exec:?}: stage {stage} differs by {e} at {at}: {} vs {}",
                    got[at],
                    want[at]
                );
                compared += 1;
                max_err = max_err.max(e);
            }
        }
        // Graph 0 carries every intermediate: the comparison must not be vacuous.
        if i == 0 && rec.1 {
            assert!(
                compared >= 10,
                "{name}: only {compared} intermediates compared"
            );
        }
        for (t, a) in [("rb", p.rb), ("nrb", p.nrb)] {
            for (what, got) in [("traj", a.traj), ("score", a.score), ("prob", a.prob)] {
                let key = format!("{what}_{t}");
                let (e, at) = worst(got, &reference_f32(&reference, &key));
                assert!(
                    e <= TOL,
                    "{name} graph {i} {exec:?}: {key} differs by {e} at {at}"
                );
                max_err = max_err.max(e);
            }
        }
        println!("{name} graph {i} ({exec:?}): {} rb, {} nrb agents, {compared} intermediates, max scaled error {max_err:.2e}", p.rb.agents, p.nrb.agents);
    }
}

#[test]
fn golden_full_matches_pytorch() {
    check("golden_full", Exec::Cpu(GemmKind::detect()));
    check("golden_full", Exec::Cpu(GemmKind::Portable));
}

#[test]
fn golden_hg_matches_pytorch() {
    check("golden_hg", Exec::Cpu(GemmKind::detect()));
}

#[test]
fn golden_mixed_matches_pytorch() {
    check("golden_mixed", Exec::Cpu(GemmKind::detect()));
    check("golden_mixed", Exec::Cpu(GemmKind::Reference));
}

#[cfg(feature = "wgpu")]
#[test]
fn golden_graphs_match_pytorch_on_wgpu() {
    for name in ["golden_full", "golden_hg", "golden_mixed"] {
        check(name, Exec::Wgpu);
    }
}
