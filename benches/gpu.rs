//! The wgpu backend (feature `wgpu`: `cargo bench --features wgpu --bench gpu`) beside the CPU backend on the
//! same scenes, paper-sized model without and with the map autoencoder. Each iteration is a whole frame: the
//! queue writes, one submission, and the wait for the read-back of the outputs (`Engine::forward` returns only
//! after the device has finished), so the clock stops when the device is done.
//!
//! On Mesa's lavapipe (a CPU Vulkan driver) a paper-sized frame with the map autoencoder takes about a minute,
//! so the map-autoencoder model runs only the small scene; on a GPU every scene fits.

use std::time::Duration;

use criterion::{criterion_group, criterion_main, Criterion};
use trajgraph::backend::Backend;
use trajgraph::engine::{capacity_for, graph_input, Engine};
use trajgraph_tools::synthetic::{synthetic_graph, synthetic_weights, SceneSpec, SCENES};

#[path = "support/configs.rs"]
mod configs;
use configs::paper_configs;

fn bench_gpu(c: &mut Criterion) {
    let (paper, no_ma) = paper_configs();
    let many = std::env::var_os("TRAJGRAPH_GPU_ALL_SCENES").is_some();
    for (cfg, label, scenes) in [
        (&no_ma, "paper-no-ma", 2),
        (&paper, "paper", if many { 3 } else { 1 }),
    ] {
        for &(name, agents, segments) in &SCENES[..scenes] {
            let g = synthetic_graph(
                &cfg.config,
                SceneSpec {
                    agents,
                    segments,
                    seed: 1,
                },
            );
            let cap = capacity_for(&g, &cfg.config);
            let input = graph_input(&g, &cfg.config);
            let mut group = c.benchmark_group(format!("gpu/{label}/{name}"));
            group.sample_size(10);
            group.measurement_time(Duration::from_secs(20));
            for backend in [Backend::Cpu, Backend::Wgpu] {
                let mut engine = match Engine::with_backend(synthetic_weights(cfg), cap, backend) {
                    Ok(e) => e,
                    Err(e) => {
                        eprintln!("{}: {e}; skipped", backend.name());
                        continue;
                    }
                };
                group.bench_function(backend.name(), |b| {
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
}

criterion_group!(benches, bench_gpu);
criterion_main!(benches);
