//! The hostile-checkpoint corpus (made by `python -m trajgraph_ref hostile`, committed under tests/data/hostile):
//! every file is rejected with the expected error, nothing is executed, and memory stays bounded.
//!
//! One test function on purpose: the peak-allocation measurement uses a process-wide counting allocator.

use std::path::PathBuf;
use std::process::Command;
use std::time::Instant;

use trajgraph::config::ConfigFile;
use trajgraph_core::format::Dtype;
use trajgraph_tools::convert::{convert, Limits};

#[path = "../../tests/support/counting.rs"]
mod counting;

#[global_allocator]
static ALLOC: counting::Counting = counting::Counting;

/// Largest heap growth any hostile file may cause beyond its own size (a 64 MiB zip bomb must not inflate).
const MEMORY_BOUND: usize = 8 << 20;

#[test]
fn hostile_checkpoints_are_rejected_without_executing_anything() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let dir = root.join("tests/data/hostile");
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("expected.json")).unwrap()).unwrap();
    let marker = manifest["marker"].as_str().unwrap().to_string();
    let cfg = ConfigFile::load(
        &root
            .parent()
            .unwrap()
            .join("tools/reference/configs/golden_mixed.json"),
    )
    .unwrap();
    let errors = manifest["errors"].as_object().unwrap();
    assert!(errors.len() >= 20);
    let mut report = Vec::new();
    for (file, want) in errors {
        let bytes = std::fs::read(dir.join(file)).unwrap();
        let base = counting::start_peak();
        let t = Instant::now();
        let result = convert(
            &bytes,
            &cfg,
            Dtype::F32,
            &Limits::default(),
            &Default::default(),
            &mut |_, _| {},
        );
        let elapsed = t.elapsed();
        let grown = counting::peak_since(base);
        let err = match result {
            Ok(_) => panic!("{file}: accepted"),
            Err(e) => e.to_string(),
        };
        assert!(
            err.contains(want.as_str().unwrap()),
            "{file}: error {err:?} does not mention {want}"
        );
        assert!(grown < MEMORY_BOUND, "{file}: {grown} bytes allocated");
        report.push(format!(
            "{file:<34} {:>8.3} ms {:>9} B peak  {err}",
            elapsed.as_secs_f64() * 1e3,
            grown
        ));
    }
    println!("{}", report.join("\n"));

    // The command line, run from a scratch directory: every file fails and no payload runs.
    let scratch = std::env::temp_dir().join(format!("trajgraph-hostile-{}", std::process::id()));
    std::fs::create_dir_all(&scratch).unwrap();
    let cfg_path = root
        .parent()
        .unwrap()
        .join("tools/reference/configs/golden_mixed.json");
    for file in errors.keys() {
        let out = Command::new(env!("CARGO_BIN_EXE_trajgraph"))
            .current_dir(&scratch)
            .arg("convert")
            .arg(dir.join(file))
            .arg("--config")
            .arg(&cfg_path)
            .args(["-o", "out.tgw"])
            .output()
            .unwrap();
        assert!(
            !out.status.success(),
            "{file}: the command line accepted it"
        );
        assert!(
            !String::from_utf8_lossy(&out.stderr).contains("panicked"),
            "{file}: panic"
        );
    }
    let left: Vec<_> = std::fs::read_dir(&scratch)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert!(left.is_empty(), "files appeared: {left:?}");
    assert!(!scratch.join(&marker).exists() && !PathBuf::from(&marker).exists());
    std::fs::remove_dir_all(&scratch).unwrap();
}
