//! Graph-build latency (push a frame into the history, build the graph) for the small, typical and capacity
//! scenes of the engine benchmark, on Lanelet2's example map with simulated traffic and the paper configuration;
//! then the median time of each part (history, map crop and edges, agent-map edges, SSG, anchors, patches).

#[path = "../tests/support/data.rs"]
mod data;
#[path = "support/frames.rs"]
mod support;

use std::path::PathBuf;

use criterion::{criterion_group, criterion_main, Criterion};
use trajgraph::config::ConfigFile;
use trajgraph::map::{compile_osm_file, CompileOptions};
use trajgraph::scene::builder::{BuildTimings, BuilderOptions, GraphBuilder};
use trajgraph_tools::simulate::{simulate, TrafficSpec};
use trajgraph_tools::tracks::frame;

fn bench(c: &mut Criterion) {
    let Some(osm) = data::example_map() else {
        return;
    };
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let cfg = ConfigFile::load(&root.join("tools/reference/configs/paper.json")).unwrap();
    let map = compile_osm_file(&osm, Some((49.0, 8.4)), &CompileOptions::default()).unwrap();
    let t = std::time::Instant::now();
    let mut b = GraphBuilder::new(
        map,
        &cfg,
        BuilderOptions {
            agents: [96, 64],
            map_nodes: 6000,
            ..BuilderOptions::default()
        },
    )
    .unwrap();
    println!(
        "builder set-up (anchor table of every lanelet): {:.1} s",
        t.elapsed().as_secs_f64()
    );
    // (name, vehicles, pedestrians): the agent counts of the engine benchmark's scenes (8, 32, 128 agents).
    for (name, veh, ped) in [("small", 6, 2), ("typical", 24, 8), ("capacity", 96, 32)] {
        let tracks = simulate(
            b.map(),
            b.map_graph(),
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
        b.reset();
        // Fill the history (2 s) before timing.
        let mut k = 0;
        while k < 25 {
            b.push(&frame(frames[k].0, &frames[k].1)).unwrap();
            k += 1;
        }
        let mut parts: Vec<[f64; 6]> = Vec::new();
        let g = b.build().unwrap();
        let label = format!(
            "graph_build/{name} ({} rb + {} nrb agents, {} map nodes)",
            g.rb.num_agents(),
            g.nrb.num_agents(),
            g.m.len()
        );
        c.bench_function(&label, |bch| {
            bch.iter(|| {
                if k == frames.len() {
                    b.reset();
                    k = 0;
                }
                b.push(&frame(frames[k].0, &frames[k].1)).unwrap();
                k += 1;
                b.build().unwrap();
                parts.push(b.timings().values());
            })
        });
        let median = |i: usize| {
            let mut v: Vec<f64> = parts.iter().map(|p| p[i]).collect();
            v.sort_by(f64::total_cmp);
            v[v.len() / 2] * 1e3
        };
        let cols: Vec<String> = BuildTimings::NAMES
            .iter()
            .enumerate()
            .map(|(i, n)| format!("{n} {:.3}", median(i)))
            .collect();
        println!("{name}: median ms per part: {}", cols.join(", "));
    }
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(20);
    targets = bench
}
criterion_main!(benches);
