//! The engine's commands run as separate processes.

use std::path::PathBuf;
use std::process::Command;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_path_buf()
}

/// Determinism across process restarts (RELIABILITY.md item 8).
#[test]
fn process_restarts_give_identical_output_files() {
    let dir = std::env::temp_dir().join(format!("trajgraph-det-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let run = |out: &str| {
        let s = Command::new(env!("CARGO_BIN_EXE_trajgraph"))
            .args(["forward", "--weights"])
            .arg(root().join("weights/golden/golden_full.tgw"))
            .arg("--graph")
            .arg(root().join("weights/golden/golden_full.graph1.safetensors"))
            .arg("-o")
            .arg(dir.join(out))
            .output()
            .unwrap();
        assert!(s.status.success(), "{}", String::from_utf8_lossy(&s.stderr));
        std::fs::read(dir.join(out)).unwrap()
    };
    assert_eq!(run("a.safetensors"), run("b.safetensors"));
    std::fs::remove_dir_all(&dir).unwrap();
}

/// `trajgraph plan` prints the arena the core's Footprint asks for, for the weights' configuration.
#[test]
fn plan_prints_the_footprint_of_a_capacity() {
    use trajgraph_core::model::{Capacity, Footprint, Plan};
    let w = root().join("weights/golden/golden_full.tgw");
    let out = Command::new(env!("CARGO_BIN_EXE_trajgraph"))
        .args(["plan", "--weights"])
        .arg(&w)
        .args(["--agents", "8", "--segments", "300"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8(out.stdout).unwrap();
    let cfg = *trajgraph::weights::Weights::open(&w).unwrap().config();
    let plan = Plan::new(&cfg, &Capacity::for_scene(&cfg, [8, 8], 300, 2, 60));
    let total = Footprint::new(&cfg, &plan).bytes();
    assert!(
        text.lines()
            .any(|l| l.trim_start().starts_with("total") && l.contains(&format!(" {total} bytes"))),
        "{text}"
    );
}
