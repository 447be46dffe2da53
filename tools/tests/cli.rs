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
