//! End-to-end forward latency of the paper-sized model on the benchmark scenes (small, typical, capacity), with
//! and without the map autoencoder. Per-stage latencies and the comparison with PyTorch come from
//! `python -m trajgraph_ref compare` (docs/performance.md).

use std::time::Duration;

use criterion::{criterion_group, criterion_main, Criterion};
use trajgraph::config::ConfigFile;
use trajgraph::engine::{capacity_for, graph_input, Engine};
use trajgraph::weights::Weights;
use trajgraph_tools::synthetic::{synthetic_graph, SceneSpec, SCENES};

#[path = "support/configs.rs"]
mod configs;
use configs::paper_configs;

fn weights(cfg: &ConfigFile) -> Weights {
    trajgraph_tools::synthetic::synthetic_weights(cfg)
}

fn bench_forward(c: &mut Criterion) {
    let (paper, no_ma) = paper_configs();
    for (cfg, label) in [(&paper, "paper"), (&no_ma, "paper-no-ma")] {
        let w = weights(cfg);
        let graphs: Vec<_> = SCENES
            .iter()
            .map(|&(n, a, s)| {
                (
                    n,
                    synthetic_graph(
                        &cfg.config,
                        SceneSpec {
                            agents: a,
                            segments: s,
                            seed: 1,
                        },
                    ),
                )
            })
            .collect();
        let cap = graphs
            .iter()
            .map(|(_, g)| capacity_for(g, &cfg.config))
            .reduce(|a, b| a.max(&b))
            .unwrap();
        let mut engine = Engine::new(w, cap).unwrap();
        let mut group = c.benchmark_group(format!("forward/{label}"));
        for (name, g) in &graphs {
            let heavy = *name == "capacity" || (label == "paper" && *name != "small");
            group.sample_size(if heavy { 10 } else { 30 });
            group.measurement_time(Duration::from_secs(if heavy { 30 } else { 10 }));
            let input = graph_input(g, &cfg.config);
            group.bench_function(*name, |b| {
                b.iter(|| {
                    engine
                        .forward(std::hint::black_box(&input))
                        .unwrap()
                        .rb
                        .agents
                })
            });
        }
        group.finish();
    }
}

criterion_group!(benches, bench_forward);
criterion_main!(benches);
