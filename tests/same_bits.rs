//! The same f32 bits on every CPU (issue 42, docs/reliability.md promise 2): every kernel set this CPU supports
//! (reference, portable, AVX2, AVX-512, NEON), one thread or two, gives the same output bytes, and those bytes are
//! the ones recorded in `tests/same_bits.digests` (CRC-64 of the outputs), which were blessed on x86_64 and are
//! checked again on aarch64 under qemu (tools/cross/aarch64-test.sh): a car's log replays bit for bit on any
//! workstation.
//!
//! Three workloads: the golden graphs through the engine (from scratch); the bundled demo scene streamed through
//! the `Predictor` (the scene builder, the history, the map code's trigonometry and the network); and, when the
//! INTERACTION data is present, a real scene with the paper-sized model with map autoencoder
//! (`weights/interaction_ma.tgw`), streamed. `TRAJGRAPH_BLESS=1` rewrites the digests.

#[path = "support/data.rs"]
mod data;
#[path = "support/emulated.rs"]
mod emulated;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use trajgraph::config::ConfigFile;
use trajgraph::cpu::GemmKind;
use trajgraph::engine::{capacity_for, graph_input, Engine};
use trajgraph::graph::Graph;
use trajgraph::predictor::{Predictor, PredictorOptions};
use trajgraph::scene::{AgentState, Frame};
use trajgraph::weights::Weights;
use trajgraph_core::format::crc64::Crc64;
use trajgraph_tools::tracks::Tracks;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

const DIGESTS: &str = "tests/same_bits.digests";

/// Digests checked or (with `TRAJGRAPH_BLESS`) recorded by the tests of this file; written once all have run.
static BLESSED: Mutex<BTreeMap<String, String>> = Mutex::new(BTreeMap::new());

fn recorded() -> BTreeMap<String, String> {
    std::fs::read_to_string(root().join(DIGESTS))
        .unwrap_or_default()
        .lines()
        .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
        .filter_map(|l| {
            let (k, v) = l.split_once(' ')?;
            Some((k.to_string(), v.trim().to_string()))
        })
        .collect()
}

/// Compares `digest` with the recorded one for `key` (or records it under `TRAJGRAPH_BLESS`).
fn check_digest(key: &str, digest: u64) {
    let got = format!("{digest:016x}");
    if std::env::var_os("TRAJGRAPH_BLESS").is_some() {
        let mut all = BLESSED.lock().unwrap();
        if all.is_empty() {
            *all = recorded();
        }
        all.insert(key.to_string(), got);
        let mut text = String::from(
            "# CRC-64 of the output bytes of each workload (tests/same_bits.rs); TRAJGRAPH_BLESS=1 rewrites it.\n",
        );
        for (k, v) in all.iter() {
            text.push_str(&format!("{k} {v}\n"));
        }
        let path = root().join(DIGESTS);
        let tmp = path.with_extension("digests.tmp");
        std::fs::write(&tmp, text).unwrap();
        std::fs::rename(&tmp, &path).unwrap();
        return;
    }
    let want = recorded().remove(key).unwrap_or_else(|| {
        panic!("{DIGESTS} has no digest for {key}: bless it (TRAJGRAPH_BLESS=1)")
    });
    assert_eq!(
        got,
        want,
        "{key}: the outputs are not the recorded bytes ({} on {})",
        GemmKind::detect().name(),
        std::env::consts::ARCH
    );
}

fn crc(words: impl IntoIterator<Item = u32>) -> u64 {
    let mut c = Crc64::default();
    for w in words {
        c.update(&w.to_le_bytes());
    }
    c.finish()
}

/// The kernel sets to compare: every one this CPU supports, the reference (a triple loop) only where `small`.
fn kinds(small: bool) -> Vec<GemmKind> {
    GemmKind::all_supported()
        .into_iter()
        .filter(|&k| small || k != GemmKind::Reference)
        .collect()
}

/// Asserts every run's bytes equal the first's, naming the first that differs.
fn all_equal(what: &str, runs: &[(String, Vec<u32>)]) {
    let (first, want) = &runs[0];
    for (name, got) in &runs[1..] {
        assert_eq!(got.len(), want.len(), "{what}: {name} vs {first}: lengths");
        if let Some(i) = got.iter().zip(want).position(|(a, b)| a != b) {
            panic!(
                "{what}: {name} differs from {first} at output {i}: {} vs {}",
                f32::from_bits(got[i]),
                f32::from_bits(want[i])
            );
        }
    }
}

#[test]
fn golden_graphs_give_the_same_bytes_with_every_kernel_set() {
    for name in ["golden_full", "golden_hg", "golden_mixed"] {
        let cfg = ConfigFile::load(&root().join(format!("tools/reference/configs/{name}.json")))
            .unwrap()
            .config;
        for i in 0..3 {
            let g = Graph::read(
                &root().join(format!("weights/golden/{name}.graph{i}.safetensors")),
                &cfg,
            )
            .unwrap();
            let mut runs = Vec::new();
            for kind in kinds(true) {
                for threads in [1, 2] {
                    let w =
                        Weights::open(&root().join(format!("weights/golden/{name}.tgw"))).unwrap();
                    let mut e = Engine::with_kernels(w, capacity_for(&g, &cfg), kind).unwrap();
                    if threads == 2 {
                        e.split_rows().unwrap();
                    }
                    let p = e.forward(&graph_input(&g, &cfg)).unwrap();
                    let bits: Vec<u32> = [p.rb, p.nrb]
                        .iter()
                        .flat_map(|a| a.traj.iter().chain(a.score).chain(a.prob))
                        .map(|v| v.to_bits())
                        .collect();
                    runs.push((format!("{} x{threads}", kind.name()), bits));
                }
            }
            let what = format!("{name}.graph{i}");
            all_equal(&what, &runs);
            check_digest(&what, crc(runs[0].1.iter().copied()));
            println!(
                "{what}: {} runs, the same {} outputs",
                runs.len(),
                runs[0].1.len()
            );
        }
    }
}

/// The bits of every forecast (track id, probabilities, poses as f64 words) of the last predict.
fn forecast_words(p: &mut Predictor) -> Vec<u32> {
    let f = p.predict().unwrap();
    let mut out = Vec::new();
    for a in f.iter() {
        out.extend(
            a.track_id()
                .to_le_bytes()
                .chunks(4)
                .map(|c| u32::from_le_bytes(c.try_into().unwrap())),
        );
        for m in a.modes() {
            out.push(m.probability.to_bits());
            for q in m.path {
                for v in [q.x, q.y, q.heading] {
                    let b = v.to_bits();
                    out.extend([b as u32, (b >> 32) as u32]);
                }
            }
        }
    }
    out
}

/// Streams `tracks` from `from_ms` to `to_ms` through a predictor per kernel set (and with two threads), predicting
/// every `every` frames; all must give the same bytes, whose digest is `key`'s.
#[allow(clippy::too_many_arguments)]
fn stream_everywhere(
    key: &str,
    map: &Path,
    origin: Option<(f64, f64)>,
    weights: &Path,
    tracks: &Tracks,
    (from_ms, to_ms): (i64, i64),
    every: usize,
    kinds: &[GemmKind],
) {
    let w = Weights::open(weights).unwrap();
    let m = trajgraph::map::open_for_model(map, origin, &w.config().graph.anchors).unwrap();
    let times: Vec<i64> = tracks
        .timestamps()
        .into_iter()
        .filter(|t| (from_ms..=to_ms).contains(t))
        .collect();
    assert!(times.len() >= every, "{key}: {} frames", times.len());
    let mut runs = Vec::new();
    let mut states = Vec::new();
    for &kind in kinds {
        for threads in [1, 2] {
            let opts = PredictorOptions {
                kernels: Some(kind),
                threads,
                ..PredictorOptions::default()
            };
            let mut p = Predictor::new(m.clone(), Weights::open(weights).unwrap(), opts).unwrap();
            let mut words = Vec::new();
            for (k, &t) in times.iter().enumerate() {
                tracks.states_at(t, &mut states);
                let agents: Vec<AgentState<'_>> = states.clone();
                p.push(&Frame {
                    timestamp_us: t * 1000,
                    agents: &agents,
                })
                .unwrap();
                if (k + 1) % every == 0 {
                    words.extend(forecast_words(&mut p));
                }
            }
            runs.push((format!("{} x{threads}", kind.name()), words));
        }
    }
    all_equal(key, &runs);
    check_digest(key, crc(runs[0].1.iter().copied()));
    println!(
        "{key}: {} runs ({}), the same {} words",
        runs.len(),
        runs.iter()
            .map(|r| r.0.as_str())
            .collect::<Vec<_>>()
            .join(", "),
        runs[0].1.len()
    );
}

/// The bundled demo scene (committed: runs everywhere, also under qemu): 3 s streamed, a predict every 0.5 s.
#[test]
fn the_demo_stream_gives_the_same_bytes_with_every_kernel_set() {
    let w = root().join("weights");
    let tracks = Tracks::read(&w.join("demo-tracks.csv")).unwrap();
    stream_everywhere(
        "demo.stream",
        &w.join("demo-map.osm"),
        None,
        &w.join("demo.tgw"),
        &tracks,
        (9_000, 12_000),
        5,
        &kinds(false),
    );
}

/// A real scene with the paper-sized model with map autoencoder: 2 s of DR_USA_Intersection_EP0 recording 005
/// (a validation recording), predicted at the end. Under emulation only the CPU's SIMD kernels run (the portable
/// ones are equal by the suite and the tests above, and take minutes under qemu here).
#[test]
fn a_real_scene_with_the_ma_model_gives_the_same_bytes_with_every_kernel_set() {
    let rec = "recorded_trackfiles/DR_USA_Intersection_EP0";
    let Some(dir) = data::interaction(&format!("{rec}/pedestrian_tracks_005.csv")) else {
        return;
    };
    let tracks = Tracks::read_list(&format!(
        "{},{}",
        dir.join(rec).join("vehicle_tracks_005.csv").display(),
        dir.join(rec).join("pedestrian_tracks_005.csv").display()
    ))
    .unwrap();
    let kinds: Vec<GemmKind> = if emulated::emulated() {
        vec![GemmKind::detect()]
    } else {
        kinds(false)
    };
    stream_everywhere(
        "interaction_ma.EP0_005",
        &dir.join("maps/DR_USA_Intersection_EP0.osm"),
        Some((0.0, 0.0)),
        &root().join("weights/interaction_ma.tgw"),
        &tracks,
        (20_000, 22_000),
        21,
        &kinds,
    );
}

/// The no_std harness (no_std_core/harness, run on aarch64-unknown-none under qemu by
/// tools/cross/nostd-harness.sh) checks its forward pass of golden_full's graph 0 against a digest of its own:
/// it must be the one recorded here, so that the bare-metal portable kernels are held to the same bits.
#[test]
fn the_no_std_harness_checks_the_recorded_digest() {
    let src = std::fs::read_to_string(root().join("no_std_core/harness/src/lib.rs")).unwrap();
    let line = src
        .lines()
        .find(|l| l.starts_with("const SAME_BITS_DIGEST: u64 = 0x"))
        .expect("the harness's digest constant");
    let hex: String = line["const SAME_BITS_DIGEST: u64 = 0x".len()..]
        .chars()
        .filter(char::is_ascii_hexdigit)
        .collect();
    assert_eq!(
        Some(&hex),
        recorded().get("golden_full.graph0"),
        "no_std_core/harness/src/lib.rs SAME_BITS_DIGEST"
    );
}
