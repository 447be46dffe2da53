//! Streaming latency of the [`Predictor`] (push + predict per frame, 10 Hz, history full): the paper-sized model
//! with the map autoencoder (synthetic weights of trained magnitude), simulated traffic on Lanelet2's example map,
//! typical (32 agents) and capacity (128 agents) scenes. Beside it, the same frames computed from scratch (latent
//! reuse off), so the printed ratio is what frame-to-frame reuse buys.

#[path = "../tests/support/data.rs"]
mod data;
#[path = "support/frames.rs"]
mod support;

use std::path::PathBuf;
use std::time::{Duration, Instant};

use criterion::{criterion_group, criterion_main, Criterion};
use trajgraph::config::ConfigFile;
use trajgraph::map::{compile_osm_file, CompileOptions};
use trajgraph::predictor::{Predictor, PredictorOptions};
use trajgraph::scene::mapgraph::MapGraph;
use trajgraph_tools::simulate::{simulate, TrafficSpec};
use trajgraph_tools::synthetic::synthetic_weights;
use trajgraph_tools::tracks::frame;

fn bench(c: &mut Criterion) {
    let Some(osm) = data::example_map() else {
        return;
    };
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let cfg = ConfigFile::load(&root.join("tools/reference/configs/paper.json")).unwrap();
    let t = Instant::now();
    let map = compile_osm_file(
        &osm,
        Some((49.0, 8.4)),
        &CompileOptions {
            anchors: Some(cfg.config.graph.anchors),
            ..CompileOptions::default()
        },
    )
    .unwrap();
    println!(
        "map compile with the anchor table: {:.1} s",
        t.elapsed().as_secs_f64()
    );
    let mg = MapGraph::new(&map, 1);
    for (name, veh, ped) in [("typical", 24, 8), ("capacity", 96, 32)] {
        let tracks = simulate(
            &map,
            &mg,
            &TrafficSpec {
                vehicles: veh,
                pedestrians: ped,
                cyclists: 0,
                seed: 7,
                duration_s: 30.0,
                rate_hz: 10.0,
                center: [1800.0, 330.0],
                radius_m: 90.0,
            },
        );
        let frames = support::frames(&tracks);
        for (mode, cache) in [
            ("reuse", PredictorOptions::default().latent_cache),
            ("from scratch", 0),
        ] {
            let t = Instant::now();
            let mut p = Predictor::new(
                map.clone(),
                synthetic_weights(&cfg),
                PredictorOptions {
                    max_agents: [96, 64],
                    latent_cache: cache,
                    ..PredictorOptions::default()
                },
            )
            .unwrap();
            let new_ms = t.elapsed().as_secs_f64() * 1e3;
            // Frames cycle through the stream; at the end the history restarts and 25 untimed frames refill it.
            let mut k = 0usize;
            let mut next = |p: &mut Predictor, timed: &mut Duration| {
                if k == 0 || k == frames.len() {
                    p.reset();
                    for f in &frames[..25] {
                        p.push(&frame(f.0, &f.1)).unwrap();
                        p.predict().unwrap();
                    }
                    k = 25;
                }
                let f = &frames[k];
                let t = Instant::now();
                p.push(&frame(f.0, &f.1)).unwrap();
                p.predict().unwrap();
                *timed += t.elapsed();
                k += 1;
            };
            let label = format!("streaming/{name} ({veh} vehicles + {ped} pedestrians)/{mode}");
            println!(
                "{label}: Predictor::new {new_ms:.1} ms, memory {} MB",
                p.memory().total() / 1_000_000
            );
            c.bench_function(&label, |b| {
                b.iter_custom(|iters| {
                    let mut timed = Duration::ZERO;
                    for _ in 0..iters {
                        next(&mut p, &mut timed);
                    }
                    timed
                })
            });
        }
    }
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(10).warm_up_time(Duration::from_secs(2)).measurement_time(Duration::from_secs(20));
    targets = bench
}
criterion_main!(benches);
