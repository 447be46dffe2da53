//! The wgpu backend (feature `wgpu`) on the first Vulkan adapter (CI: Mesa's lavapipe): its outputs against the
//! CPU backend's on random graphs of every golden configuration and with the trained INTERACTION weights,
//! bit-identical runs on the same device whatever ran before, its map latents, its input errors, its heap
//! allocations per frame, and the Predictor on it over real frames. The golden fixtures against PyTorch run on it in tests/parity_golden.rs.
//!
//! A test skips (one `SKIPPED:` line) only when no adapter exists and `TRAJGRAPH_REQUIRE_GPU` is unset, or, for the
//! Predictor over real frames, when the INTERACTION data is missing and `TRAJGRAPH_REQUIRE_DATA` is unset; CI sets
//! both.
#![cfg(feature = "wgpu")]

use std::path::PathBuf;

use trajgraph::backend::{Backend, BackendError};
use trajgraph::config::ConfigFile;
use trajgraph::engine::{capacity_for, graph_input, Engine, EngineError, Prediction};
use trajgraph::graph::Graph;
use trajgraph::weights::Weights;
use trajgraph_core::model::{Capacity, ForwardError};
use trajgraph_tools::synthetic::{synthetic_graph, synthetic_weights, SceneSpec};

#[path = "support/counting.rs"]
mod counting;
#[path = "support/data.rs"]
mod data;

#[global_allocator]
static A: counting::Counting = counting::Counting;

/// The stated tolerance of the wgpu backend against the CPU backend (and against PyTorch): |gpu - cpu| <=
/// 1e-4 (1 + |cpu|), the engine's parity tolerance. The device sums in the same orders except GATv2's scores
/// and LayerNorm's statistics (sequential on the device, 8 lanes on the CPU) and the map encoder's first layer
/// (dense on the device; from the set bits of sparse patches on the CPU), and uses its own exp.
const TOL: f32 = 1e-4;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The wgpu engine, or `None` (after saying why) without an adapter when `TRAJGRAPH_REQUIRE_GPU` is unset.
fn device(weights: Weights, cap: Capacity) -> Option<Engine> {
    match Engine::with_backend(weights, cap, Backend::Wgpu) {
        Ok(e) => {
            let d = e.device().expect("a wgpu engine has a device");
            println!(
                "wgpu adapter: {} ({} bytes of device memory)",
                d.adapter(),
                d.device_bytes()
            );
            Some(e)
        }
        Err(EngineError::Backend(e @ BackendError::NoAdapter(_))) => {
            data::skip(&e.to_string(), "TRAJGRAPH_REQUIRE_GPU");
            None
        }
        Err(e) => panic!("wgpu backend: {e}"),
    }
}

/// Every output of a prediction, in a fixed order.
fn outputs(p: &Prediction<'_>) -> Vec<f32> {
    let mut v = Vec::new();
    for a in [&p.rb, &p.nrb] {
        v.extend_from_slice(a.traj);
        v.extend_from_slice(a.score);
        v.extend_from_slice(a.prob);
    }
    v
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

/// The worst scaled difference `|g - c| / (1 + |c|)`.
fn worst(g: &[f32], c: &[f32]) -> f32 {
    assert_eq!(g.len(), c.len());
    g.iter()
        .zip(c)
        .map(|(&g, &c)| (g - c).abs() / (1.0 + c.abs()))
        .fold(0.0, f32::max)
}

fn graphs(cfg: &ConfigFile, specs: &[(usize, usize, u64)]) -> Vec<Graph> {
    specs
        .iter()
        .map(|&(agents, segments, seed)| {
            synthetic_graph(
                &cfg.config,
                SceneSpec {
                    agents,
                    segments,
                    seed,
                },
            )
        })
        .collect()
}

fn capacity(cfg: &ConfigFile, gs: &[Graph]) -> Capacity {
    gs.iter()
        .map(|g| capacity_for(g, &cfg.config))
        .reduce(|a, b| a.max(&b))
        .unwrap()
}

/// The device's outputs against the CPU backend's on every graph, through one engine each (so the device
/// also runs after larger and smaller frames); returns the worst scaled difference.
fn against_cpu(cfg: &ConfigFile, weights: impl Fn() -> Weights, gs: &[Graph]) -> Option<f32> {
    let cap = capacity(cfg, gs);
    let mut gpu = device(weights(), cap)?;
    let mut cpu = Engine::new(weights(), cap).unwrap();
    let mut max = 0.0f32;
    for (i, g) in gs.iter().enumerate() {
        let input = graph_input(g, &cfg.config);
        let want = outputs(&cpu.forward(&input).unwrap());
        let got = outputs(&gpu.forward(&input).unwrap());
        assert!(!want.is_empty(), "{}: graph {i} has no outputs", cfg.name);
        let e = worst(&got, &want);
        assert!(
            e <= TOL,
            "{} graph {i}: device vs cpu differs by {e}",
            cfg.name
        );
        max = max.max(e);
    }
    Some(max)
}

#[test]
fn device_matches_the_cpu_backend_on_random_graphs() {
    let specs = [(8, 120, 1), (3, 40, 2), (10, 160, 3), (1, 10, 4)];
    for name in ["golden_full", "golden_hg", "golden_mixed"] {
        let cfg =
            ConfigFile::load(&root().join(format!("tools/reference/configs/{name}.json"))).unwrap();
        let gs = graphs(&cfg, &specs);
        let Some(e) = against_cpu(&cfg, || synthetic_weights(&cfg), &gs) else {
            return;
        };
        println!(
            "{name}: {} graphs, device vs cpu worst scaled difference {e:.2e}",
            gs.len()
        );
    }
}

#[test]
fn device_matches_the_cpu_backend_with_the_trained_interaction_weights() {
    let path = root().join("weights/interaction.tgw");
    let cfg = Weights::open(&path).unwrap().config_file().clone();
    let gs = graphs(&cfg, &[(8, 300, 7), (20, 500, 8)]);
    let Some(e) = against_cpu(&cfg, || Weights::open(&path).unwrap(), &gs) else {
        return;
    };
    println!(
        "interaction (trained, hidden {}): device vs cpu worst scaled difference {e:.2e}",
        cfg.config.hidden
    );
}

#[test]
fn the_same_device_gives_the_same_bits_whatever_ran_before() {
    let cfg = ConfigFile::load(&root().join("tools/reference/configs/golden_full.json")).unwrap();
    let gs = graphs(&cfg, &[(6, 80, 11), (10, 150, 12), (2, 20, 13)]);
    let cap = capacity(&cfg, &gs);
    let Some(mut a) = device(synthetic_weights(&cfg), cap) else {
        return;
    };
    let mut b = device(synthetic_weights(&cfg), cap).unwrap();
    let inputs: Vec<_> = gs.iter().map(|g| graph_input(g, &cfg.config)).collect();
    let first: Vec<Vec<u32>> = inputs
        .iter()
        .map(|i| bits(&outputs(&a.forward(i).unwrap())))
        .collect();
    // Again in reverse order on the same engine, and on a fresh engine: the same bits.
    for (i, input) in inputs.iter().enumerate().rev() {
        assert_eq!(
            bits(&outputs(&a.forward(input).unwrap())),
            first[i],
            "graph {i} rerun"
        );
        assert_eq!(
            bits(&outputs(&b.forward(input).unwrap())),
            first[i],
            "graph {i} on a second engine"
        );
    }
}

#[test]
fn device_latents_are_the_latents_its_forward_pass_uses() {
    let cfg = ConfigFile::load(&root().join("tools/reference/configs/golden_full.json")).unwrap();
    assert!(cfg.config.map_ae);
    let g = &graphs(&cfg, &[(9, 120, 21)])[0];
    let cap = capacity_for(g, &cfg.config);
    let Some(mut gpu) = device(synthetic_weights(&cfg), cap) else {
        return;
    };
    let mut cpu = Engine::new(synthetic_weights(&cfg), cap).unwrap();
    let latent = cfg.config.latent_dim();
    let mut input = graph_input(g, &cfg.config);
    let encoded = |e: &mut Engine, t: usize| {
        let a = input.agents(t);
        let mut z = vec![0.0f32; a.tau.len() * latent];
        e.encode_patches(a.patches, &mut z).unwrap();
        z
    };
    let (z_rb, z_nrb) = (encoded(&mut gpu, 0), encoded(&mut gpu, 1));
    assert!(!z_rb.is_empty() && !z_nrb.is_empty());
    let e = worst(&z_rb, &encoded(&mut cpu, 0)).max(worst(&z_nrb, &encoded(&mut cpu, 1)));
    assert!(e <= TOL, "device latents vs cpu latents: {e}");
    // The frame with its latents computed on the device and the frame given those latents: the same bits.
    let fresh = bits(&outputs(&gpu.forward(&input).unwrap()));
    input.rb.z_map = &z_rb;
    input.nrb.z_map = &z_nrb;
    input.rb.patches = &[];
    input.nrb.patches = &[];
    assert_eq!(bits(&outputs(&gpu.forward(&input).unwrap())), fresh);
    println!("device latents vs cpu latents: worst scaled difference {e:.2e}");
}

#[test]
fn bad_inputs_get_the_cpu_backends_errors() {
    let cfg = ConfigFile::load(&root().join("tools/reference/configs/golden_hg.json")).unwrap();
    let gs = graphs(&cfg, &[(6, 60, 31), (12, 120, 32)]);
    let cap = capacity_for(&gs[0], &cfg.config);
    let Some(mut gpu) = device(synthetic_weights(&cfg), cap) else {
        return;
    };
    let mut cpu = Engine::new(synthetic_weights(&cfg), cap).unwrap();
    // Beyond the capacity.
    let big = graph_input(&gs[1], &cfg.config);
    let (ge, ce) = (gpu.forward(&big).err(), cpu.forward(&big).err());
    assert!(matches!(ge, Some(ForwardError::Capacity { .. })), "{ge:?}");
    assert_eq!(ge, ce);
    // An edge index outside its node type.
    let mut bad = gs[0].clone();
    bad.edges[0].src[0] = 1_000_000;
    let input = graph_input(&bad, &cfg.config);
    let (ge, ce) = (gpu.forward(&input).err(), cpu.forward(&input).err());
    assert!(matches!(ge, Some(ForwardError::Index { .. })), "{ge:?}");
    assert_eq!(ge, ce);
    // The engine still works after refusing them.
    let good = graph_input(&gs[0], &cfg.config);
    let e = worst(
        &outputs(&gpu.forward(&good).unwrap()),
        &outputs(&cpu.forward(&good).unwrap()),
    );
    assert!(e <= TOL);
}

/// This crate's code allocates nothing per frame on the device path either; wgpu does (its command encoder,
/// compute pass and submission bookkeeping). The count is measured, printed (docs/gpu.md) and must not grow
/// with frames: a frame's allocations are bounded, not a leak. wgpu's count jitters by one or two between
/// identical frames (seen: 527 and 528 for the same graph), so the later frames may exceed the earlier frames'
/// most by 5%, not by a count that grows with the frames.
#[test]
fn heap_allocations_per_device_frame_are_bounded() {
    let cfg = ConfigFile::load(&root().join("tools/reference/configs/golden_mixed.json")).unwrap();
    let gs = graphs(&cfg, &[(12, 200, 41), (4, 50, 42)]);
    let cap = capacity(&cfg, &gs);
    let Some(mut gpu) = device(synthetic_weights(&cfg), cap) else {
        return;
    };
    let inputs: Vec<_> = gs.iter().map(|g| graph_input(g, &cfg.config)).collect();
    for i in &inputs {
        gpu.forward(i).unwrap();
    }
    let mut per_frame = Vec::new();
    for round in 0..20 {
        let before = counting::thread_allocations();
        gpu.forward(&inputs[round % 2]).unwrap();
        per_frame.push(counting::thread_allocations() - before);
    }
    let (lo, hi) = (
        per_frame.iter().min().unwrap(),
        per_frame.iter().max().unwrap(),
    );
    println!("heap allocations per device frame (all inside wgpu): {lo} to {hi}");
    let (first, last) = (&per_frame[..10], &per_frame[10..]);
    let bound = first.iter().max().unwrap() * 21 / 20;
    assert!(
        last.iter().all(|&n| n <= bound),
        "allocations per frame grow past {bound}: {per_frame:?}"
    );
}

/// The Predictor on the wgpu backend (its map latents encoded and cached on the device) against the Predictor on
/// the CPU backend over real INTERACTION frames: the same agents, forecasts within the tolerance.
#[test]
fn the_predictor_on_wgpu_matches_the_predictor_on_the_cpu() {
    use trajgraph::map::{compile_osm_file, CompileOptions};
    use trajgraph::predictor::{Predictor, PredictorError, PredictorOptions};
    use trajgraph::scene::AgentState;
    use trajgraph_tools::tracks::{frame, Tracks};
    let weights = || Weights::open(&root().join("weights/golden/golden_full.tgw")).unwrap();
    let cfg = weights().config_file().clone();
    assert!(cfg.config.map_ae && cfg.config.anchors);
    let location = "DR_USA_Roundabout_SR";
    let Some(data) = data::interaction(&format!("maps/{location}.osm")) else {
        return;
    };
    let m = compile_osm_file(
        &data.join(format!("maps/{location}.osm")),
        Some((0.0, 0.0)),
        &CompileOptions {
            anchors: Some(cfg.config.graph.anchors),
            ..CompileOptions::default()
        },
    )
    .unwrap();
    let tracks = Tracks::read(&data.join(format!(
        "recorded_trackfiles/{location}/vehicle_tracks_000.csv"
    )))
    .unwrap();
    let opts = PredictorOptions {
        max_agents: [32, 32],
        max_tracks: 256,
        max_map_nodes: 4096,
        ..PredictorOptions::default()
    };
    let mut gpu = match Predictor::new(
        m.clone(),
        weights(),
        PredictorOptions {
            backend: Backend::Wgpu,
            ..opts
        },
    ) {
        Ok(p) => p,
        Err(PredictorError::Engine(EngineError::Backend(e @ BackendError::NoAdapter(_)))) => {
            data::skip(&e.to_string(), "TRAJGRAPH_REQUIRE_GPU");
            return;
        }
        Err(e) => panic!("{e}"),
    };
    let mut cpu = Predictor::new(m, weights(), opts).unwrap();
    let mut states: Vec<AgentState> = Vec::with_capacity(1024);
    let (mut compared, mut max) = (0, 0.0f32);
    for &t in tracks.timestamps().iter().skip(20).step_by(10).take(12) {
        tracks.states_at(t, &mut states);
        let f = frame(t, &states);
        gpu.push(&f).unwrap();
        cpu.push(&f).unwrap();
        let (a, b) = (gpu.predict().is_ok(), cpu.predict().is_ok());
        assert_eq!(a, b, "frame at {t} ms");
        if a {
            let (g, c) = (
                outputs(&gpu.engine().prediction()),
                outputs(&cpu.engine().prediction()),
            );
            assert!(!c.is_empty());
            let e = worst(&g, &c);
            assert!(
                e <= TOL,
                "frame at {t} ms: wgpu vs cpu predictor differ by {e}"
            );
            max = max.max(e);
            compared += 1;
        }
    }
    assert!(compared >= 10, "only {compared} frames with agents");
    println!(
        "{compared} INTERACTION frames: wgpu vs cpu predictor worst scaled difference {max:.2e}"
    );
}
