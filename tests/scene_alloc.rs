//! No heap allocation per frame after warm-up: pushing frames into the graph builder and building graphs (history,
//! map crop and edges, agent-map edges, SSG, anchors, patches), then running the engine on them, counted by a
//! global allocator over hundreds of frames of simulated traffic on the real map.
//!
//! Allocations are counted on the test's own thread (libtest's "running for over 60 seconds" notice allocates on
//! another one and was once counted here).

#[path = "support/counting.rs"]
mod counting;

#[path = "support/data.rs"]
mod data;

#[global_allocator]
static A: counting::Counting = counting::Counting;

use std::path::PathBuf;

use trajgraph::config::ConfigFile;
use trajgraph::engine::{graph_input, Engine};
use trajgraph::map::{compile_osm_file, CompileOptions};
use trajgraph::scene::builder::{BuilderOptions, GraphBuilder};
use trajgraph::scene::AgentState;
use trajgraph::weights::Weights;
use trajgraph_tools::simulate::{simulate, TrafficSpec};
use trajgraph_tools::tracks::{frame, Tracks};

#[test]
fn building_graphs_does_not_allocate_after_warm_up() {
    let Some(osm) = data::example_map() else {
        return;
    };
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let cfg = ConfigFile::load(&root.join("tools/reference/configs/golden_full.json")).unwrap();
    let map = compile_osm_file(&osm, Some((49.0, 8.4)), &CompileOptions::default()).unwrap();
    let mut b = GraphBuilder::new(
        map,
        &cfg,
        BuilderOptions {
            agents: [32, 32],
            map_nodes: 4096,
            ..BuilderOptions::default()
        },
    )
    .unwrap();
    let mut engine = Engine::new(
        Weights::open(&root.join("weights/golden/golden_full.tgw")).unwrap(),
        b.capacity(),
    )
    .unwrap();
    let centers = [
        [1800.0, 330.0],
        [1150.0, 580.0],
        [1750.0, 1050.0],
        [1800.0, 400.0],
    ];
    let drives: Vec<Tracks> = (0..4)
        .map(|i| {
            simulate(
                b.map(),
                b.map_graph(),
                &TrafficSpec {
                    vehicles: 20,
                    pedestrians: 8,
                    cyclists: 0,
                    seed: 10 + i as u64,
                    duration_s: 6.0,
                    rate_hz: 10.0,
                    center: centers[i],
                    radius_m: 70.0,
                },
            )
        })
        .collect();
    // Every frame's agent states, prepared before counting (the caller's data, not the builder's).
    let frames: Vec<Vec<(i64, Vec<AgentState>)>> = drives
        .iter()
        .map(|t| {
            t.timestamps()
                .into_iter()
                .map(|ms| {
                    let mut v = Vec::new();
                    t.states_at(ms, &mut v);
                    (ms, v)
                })
                .collect()
        })
        .collect();
    let model = cfg.config;
    let drive =
        |b: &mut GraphBuilder, engine: &mut Engine, frames: &[(i64, Vec<AgentState>)]| -> usize {
            b.reset();
            let mut built = 0;
            for (ms, states) in frames {
                b.push(&frame(*ms, states)).unwrap();
                let g = b.build().unwrap();
                engine.forward(&graph_input(g, &model)).unwrap();
                built += 1;
            }
            built
        };
    // Warm-up: one pass over every drive (scratch buffers of the rasteriser reach their sizes).
    for f in &frames {
        drive(&mut b, &mut engine, f);
    }
    let before = counting::thread_allocations();
    let mut built = 0;
    for f in &frames {
        built += drive(&mut b, &mut engine, f);
    }
    let allocs = counting::thread_allocations() - before;
    assert!(built >= 240, "{built} frames");
    assert_eq!(
        allocs, 0,
        "{allocs} heap allocations in {built} frames (push + build + forward)"
    );
    println!("{built} frames built and predicted, 0 allocations");
}
