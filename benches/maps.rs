//! Map benchmarks on Lanelet2's example map: compile (OSM to compiled map), pack encode and open, nearest and
//! radius segment queries, and the two ways to make a 10-layer 128x128 patch (rasterise on demand vs sample a
//! global raster built once). Prints the pack size and the global raster's memory alongside.

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, Criterion};
use trajgraph::map::raster::{render_patch, GlobalRaster, PatchScratch, PatchSpec};
use trajgraph::map::{compile_osm, pack, CompileOptions};

#[path = "../tests/support/data.rs"]
mod data;

fn bench_maps(c: &mut Criterion) {
    let Some(path) = data::example_map() else {
        return;
    };
    let osm = std::fs::read(&path).expect("the example map is readable");
    let origin = Some((49.0, 8.4));
    let opts = CompileOptions::default();
    c.bench_function("map/compile mapping_example.osm", |b| {
        b.iter(|| compile_osm(black_box(&osm), origin, &opts).unwrap())
    });
    let m = compile_osm(&osm, origin, &opts).unwrap();
    let bytes = pack::to_bytes(&m);
    println!(
        "pack: {} bytes for {} bytes of OSM ({} lanelets, {} segments)",
        bytes.len(),
        osm.len(),
        m.num_lanelets(),
        m.segment.len()
    );
    c.bench_function("map/pack encode", |b| {
        b.iter(|| pack::to_bytes(black_box(&m)))
    });
    c.bench_function("map/pack open (validate + load)", |b| {
        b.iter(|| pack::from_bytes(black_box(&bytes)).unwrap())
    });

    // Query points: every 7th segment's node, nudged sideways.
    let points: Vec<[f64; 2]> = m
        .segment
        .iter()
        .step_by(7)
        .map(|s| [s[0] - 1.3 * s[3], s[1] + 1.3 * s[2]])
        .collect();
    let mut k = 0;
    c.bench_function("map/nearest segment", |b| {
        b.iter(|| {
            k = (k + 1) % points.len();
            m.nearest_segment(black_box(points[k]))
        })
    });
    let mut out = Vec::with_capacity(4096);
    c.bench_function("map/segments within 20 m", |b| {
        b.iter(|| {
            k = (k + 1) % points.len();
            m.segments_within(black_box(points[k]), 20.0, &mut out);
            out.len()
        })
    });

    let spec = PatchSpec {
        px: 128,
        size_m: 50.0,
        channels: 10,
    };
    let prims = m.primitives();
    let mut patch = vec![0u8; 10 * 128 * 16];
    let mut scratch = PatchScratch::default();
    let poses: Vec<([f64; 2], f64)> = m
        .segment
        .iter()
        .step_by(11)
        .map(|s| ([s[0], s[1]], s[3].atan2(s[2])))
        .collect();
    c.bench_function("map/patch on demand (10x128x128)", |b| {
        b.iter(|| {
            k = (k + 1) % poses.len();
            render_patch(
                &prims,
                &spec,
                poses[k].0,
                poses[k].1,
                &mut patch,
                &mut scratch,
            );
        })
    });
    let t = std::time::Instant::now();
    let g = GlobalRaster::build(&prims, 10, 50.0 / 128.0);
    println!(
        "global raster at {:.3} m/px: {} bytes, built in {:.0} ms",
        50.0 / 128.0,
        g.bytes(),
        t.elapsed().as_secs_f64() * 1e3
    );
    c.bench_function("map/patch from global raster (10x128x128)", |b| {
        b.iter(|| {
            k = (k + 1) % poses.len();
            g.sample_patch(&spec, poses[k].0, poses[k].1, &mut patch);
        })
    });
}

criterion_group!(benches, bench_maps);
criterion_main!(benches);
