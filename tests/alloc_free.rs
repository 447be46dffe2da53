//! Zero heap allocations inside the forward pass after initialisation (docs/reliability.md item 7): a counting global
//! allocator, 1,000 graphs of varying size (empty to the capacity of the test) across every golden config, and a
//! few paper-sized ones.
//!
//! Allocations are counted on the test's own thread (libtest's "running for over 60 seconds" notice allocates on
//! another one and was once counted here).

use std::path::PathBuf;

use trajgraph::config::ConfigFile;
use trajgraph::engine::{capacity_for, graph_input, Engine};
use trajgraph::graph::Graph;
use trajgraph::weights::{encode_weight_file, EngineTensor, Weights};
use trajgraph_core::format::Dtype;
use trajgraph_core::manifest;
use trajgraph_tools::synthetic::{synthetic_graph, SceneSpec};

#[path = "support/counting.rs"]
mod counting;
#[path = "support/emulated.rs"]
mod emulated;

#[global_allocator]
static A: counting::Counting = counting::Counting;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn run(weights: Weights, cfg: &ConfigFile, graphs: &[Graph]) -> usize {
    let cap = graphs
        .iter()
        .map(|g| capacity_for(g, &cfg.config))
        .reduce(|a, b| a.max(&b))
        .unwrap();
    let mut engine = Engine::new(weights, cap).unwrap();
    let inputs: Vec<_> = graphs.iter().map(|g| graph_input(g, &cfg.config)).collect();
    engine.forward(&inputs[0]).unwrap();
    let before = counting::thread_allocations();
    let mut agents = 0;
    for input in &inputs {
        let p = engine.forward(input).unwrap();
        agents += p.rb.agents + p.nrb.agents;
    }
    let allocs = counting::thread_allocations() - before;
    assert_eq!(
        allocs,
        0,
        "{}: {allocs} heap allocations in {} forward passes",
        cfg.name,
        inputs.len()
    );
    agents
}

#[test]
fn forward_passes_do_not_allocate() {
    let mut total = 0;
    for (name, count) in [
        ("golden_full", 400),
        ("golden_hg", 300),
        ("golden_mixed", 300),
    ] {
        let cfg =
            ConfigFile::load(&root().join(format!("tools/reference/configs/{name}.json"))).unwrap();
        let graphs: Vec<Graph> = (0..emulated::scaled(count))
            .map(|i| {
                synthetic_graph(
                    &cfg.config,
                    SceneSpec {
                        agents: (i * 7) % 41,
                        segments: (i * 37) % 400,
                        seed: i as u64,
                    },
                )
            })
            .collect();
        let w = Weights::open(&root().join(format!("weights/golden/{name}.tgw"))).unwrap();
        let agents = run(w, &cfg, &graphs);
        total += graphs.len();
        println!(
            "{name}: {} graphs, {agents} agents predicted, 0 allocations",
            graphs.len()
        );
    }
    // The paper-sized model (random weights of the right shapes) on a few scenes up to the typical size.
    let cfg = ConfigFile::load(&root().join("tools/reference/configs/paper.json")).unwrap();
    let mut tensors = Vec::new();
    manifest::visit::<()>(&cfg.config, &mut |s| {
        let n = s.shape.numel().unwrap() as usize;
        tensors.push(EngineTensor {
            name: s.name.as_str().into(),
            shape: s.shape.dims().to_vec(),
            values: (0..n).map(|i| ((i % 7) as f32 - 3.0) * 0.01).collect(),
        });
        Ok(())
    })
    .unwrap();
    let w = Weights::from_bytes(&encode_weight_file(&cfg, &tensors, Dtype::F32).unwrap()).unwrap();
    // Under emulation the paper-sized map encoder (0.22 GFLOP per agent node) would take minutes per graph: one
    // small graph still runs every stage.
    let sizes: &[(usize, usize)] = if emulated::scaled(10) < 10 {
        &[(0, 0), (1, 20)]
    } else {
        &[(0, 0), (8, 300), (3, 50), (16, 600)]
    };
    let graphs: Vec<Graph> = sizes
        .iter()
        .enumerate()
        .map(|(i, &(agents, segments))| {
            synthetic_graph(
                &cfg.config,
                SceneSpec {
                    agents,
                    segments,
                    seed: i as u64,
                },
            )
        })
        .collect();
    run(w, &cfg, &graphs);
    total += graphs.len();
    assert!(total >= emulated::scaled(1000));
}
