//! Parsing and validating graph interchange files (the `forward` command's input path).

use std::path::PathBuf;

use criterion::{criterion_group, criterion_main, Criterion};
use trajgraph::config::ConfigFile;
use trajgraph::graph::Graph;

fn bench_graph_read(c: &mut Criterion) {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let cfg = ConfigFile::load(&root.join("tools/reference/configs/golden_full.json")).unwrap();
    let bytes = std::fs::read(root.join("weights/golden/golden_full.graph1.safetensors")).unwrap();
    c.bench_function("graph_file/parse+validate golden_full.graph1", |b| {
        b.iter(|| Graph::from_bytes(std::hint::black_box(&bytes), &cfg.config).unwrap())
    });
    let g = Graph::from_bytes(&bytes, &cfg.config).unwrap();
    c.bench_function("graph_file/write golden_full.graph1", |b| {
        b.iter(|| g.to_bytes(&cfg.config))
    });
}

criterion_group!(benches, bench_graph_read);
criterion_main!(benches);
