//! Test data that is not in the repository, and the one way a test skips when it is missing.
//!
//! Two data sets are read, never committed: the Lanelet2 example map (`lanelet2/mapping_example.osm`, from the
//! Lanelet2 repository's `lanelet2_maps/res/`) and the INTERACTION dataset (`interaction/maps/*.osm`,
//! `interaction/recorded_trackfiles/*/*.csv`; its licence forbids redistribution). `TRAJGRAPH_DATA` names the
//! folder that holds `lanelet2/` and `interaction/`; unset, the tests look in the workspace's data folder beside
//! the repository (`../shared/data`).
//!
//! A test whose file is missing prints one `SKIPPED:` line (straight to the terminal, past the test harness's
//! capture, so `cargo test` lists every skip) and passes; with `TRAJGRAPH_REQUIRE_DATA=1` (CI sets it) it fails.
//! A missing GPU adapter goes through the same [`skip`] with `TRAJGRAPH_REQUIRE_GPU`.

#![allow(dead_code)]

use std::io::Write;
use std::path::PathBuf;

/// The folder that holds `lanelet2/` and `interaction/`.
pub fn data_dir() -> PathBuf {
    match std::env::var_os("TRAJGRAPH_DATA") {
        Some(d) if !d.is_empty() => PathBuf::from(d),
        _ => PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/data"),
    }
}

/// `what` is unavailable: panics when the variable `require` is set (non-empty), else prints one `SKIPPED:` line
/// to the terminal and returns, so that the caller can `return`.
pub fn skip(what: &str, require: &str) {
    if std::env::var_os(require).is_some_and(|v| !v.is_empty()) {
        panic!("{what} ({require} is set, so this is a failure)");
    }
    let test = std::thread::current()
        .name()
        .unwrap_or("a test")
        .to_string();
    // io::stderr() directly, not eprintln!: the harness captures the print macros of a passing test. One write of
    // the whole line, so that tests skipping in parallel do not interleave their lines.
    let line = format!("SKIPPED: {test}: {what} (set {require}=1 to make this a failure)\n");
    let _ = std::io::stderr().write_all(line.as_bytes());
}

/// The file `rel` (e.g. `lanelet2/mapping_example.osm`) under [`data_dir`], or `None` after [`skip`] when it is
/// not there.
pub fn data_file(rel: &str) -> Option<PathBuf> {
    let path = data_dir().join(rel);
    if path.exists() {
        return Some(path);
    }
    let set = match std::env::var_os("TRAJGRAPH_DATA") {
        Some(d) if !d.is_empty() => "under TRAJGRAPH_DATA",
        _ => "(TRAJGRAPH_DATA is unset and the default data folder has no such file)",
    };
    let source = if rel.starts_with("interaction/") {
        "the INTERACTION dataset, interaction-dataset.com"
    } else {
        "the Lanelet2 repository's lanelet2_maps/res/"
    };
    skip(
        &format!(
            "needs {rel} {set}; get it from {source} and set TRAJGRAPH_DATA to the folder that holds \
             lanelet2/ and interaction/"
        ),
        "TRAJGRAPH_REQUIRE_DATA",
    );
    None
}

/// The Lanelet2 example map, or `None` after a skip.
pub fn example_map() -> Option<PathBuf> {
    data_file("lanelet2/mapping_example.osm")
}

/// The INTERACTION folder (`maps/`, `recorded_trackfiles/`), or `None` after a skip. `probe` is a file under it
/// that the test reads (so a partial copy skips too).
pub fn interaction(probe: &str) -> Option<PathBuf> {
    data_file(&format!("interaction/{probe}"))?;
    Some(data_dir().join("interaction"))
}
