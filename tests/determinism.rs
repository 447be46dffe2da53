//! Bit-identical outputs (docs/reliability.md item 8): the same graph 100 times interleaved with other graphs, in two
//! engines (different arena addresses). Process restarts: tools/tests/cli.rs.

use std::path::PathBuf;

#[path = "support/emulated.rs"]
mod emulated;

use trajgraph::config::ConfigFile;
use trajgraph::engine::{capacity_for, graph_input, Engine};
use trajgraph::graph::Graph;
use trajgraph::weights::Weights;
use trajgraph_tools::synthetic::{synthetic_graph, SceneSpec};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn bits(p: &trajgraph::engine::Prediction<'_>) -> Vec<u32> {
    [
        p.rb.traj,
        p.rb.score,
        p.rb.prob,
        p.nrb.traj,
        p.nrb.score,
        p.nrb.prob,
    ]
    .iter()
    .flat_map(|s| s.iter().map(|v| v.to_bits()))
    .collect()
}

#[test]
fn repeated_and_interleaved_runs_are_bit_identical() {
    for name in ["golden_full", "golden_hg", "golden_mixed"] {
        let cfg =
            ConfigFile::load(&root().join(format!("tools/reference/configs/{name}.json"))).unwrap();
        let target = synthetic_graph(
            &cfg.config,
            SceneSpec {
                agents: 20,
                segments: 300,
                seed: 42,
            },
        );
        let others: Vec<Graph> = (0..5)
            .map(|i| {
                synthetic_graph(
                    &cfg.config,
                    SceneSpec {
                        agents: 3 + 9 * i,
                        segments: 50 + 80 * i,
                        seed: i as u64,
                    },
                )
            })
            .collect();
        let cap = others
            .iter()
            .fold(capacity_for(&target, &cfg.config), |c, g| {
                c.max(&capacity_for(g, &cfg.config))
            });
        let w = || Weights::open(&root().join(format!("weights/golden/{name}.tgw"))).unwrap();
        let mut a = Engine::new(w(), cap).unwrap();
        let first = bits(&a.forward(&graph_input(&target, &cfg.config)).unwrap());
        assert!(!first.is_empty());
        for i in 0..emulated::scaled(100) {
            let o = &others[i % others.len()];
            a.forward(&graph_input(o, &cfg.config)).unwrap();
            assert_eq!(
                bits(&a.forward(&graph_input(&target, &cfg.config)).unwrap()),
                first,
                "{name}: run {i} differs"
            );
        }
        // A second engine, with its arena elsewhere and a different history.
        let mut b = Engine::new(w(), cap.max(&capacity_for(&others[4], &cfg.config))).unwrap();
        b.forward(&graph_input(&others[2], &cfg.config)).unwrap();
        assert_eq!(
            bits(&b.forward(&graph_input(&target, &cfg.config)).unwrap()),
            first,
            "{name}: second engine differs"
        );
    }
}
