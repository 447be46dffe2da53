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

fn trajgraph(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_trajgraph"))
        .current_dir(root())
        .args(args)
        .output()
        .unwrap()
}

/// The command fails, says `want`, and does not panic.
fn refused(args: &[&str], want: &str) {
    let out = trajgraph(args);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{args:?} succeeded");
    assert!(err.contains(want), "{args:?}: {err}");
    assert!(!err.contains("panicked"), "{args:?}: {err}");
}

/// Regressions (hostile arguments, issue 17 item 9): each of these once gave nonsense with exit 0 or a panic.
#[test]
fn hostile_arguments_get_errors_not_nonsense() {
    refused(
        &[
            "simulate",
            "--map",
            "weights/demo-map.osm",
            "--center",
            "nan,nan",
            "-o",
            "/dev/null",
        ],
        "expected two finite numbers",
    );
    refused(
        &[
            "anchors",
            "--map",
            "weights/demo-map.osm",
            "--pose",
            "1e300,1e300,0",
        ],
        "from the map's origin",
    );
    refused(
        &[
            "anchors",
            "--map",
            "weights/demo-map.osm",
            "--pose",
            "5,1,0",
            "--size=-5,-5",
        ],
        "must be positive",
    );
    refused(
        &[
            "bench",
            "--weights",
            "weights/demo.tgw",
            "--graph",
            "x",
            "--runs",
            "0",
        ],
        "0 is not in 1..",
    );
    // A pose on the map frame but off the map is said to be on no lanelet, not met with silence.
    let out = trajgraph(&[
        "anchors",
        "--map",
        "weights/demo-map.osm",
        "--pose",
        "90000,90000,0",
    ]);
    assert!(out.status.success());
    assert!(String::from_utf8_lossy(&out.stdout).contains("on no lanelet (the map spans x"));
    // `predict --demo` reads ./weights only, never a path baked in at compile time.
    let elsewhere = std::env::temp_dir();
    let out = Command::new(env!("CARGO_BIN_EXE_trajgraph"))
        .current_dir(&elsewhere)
        .args(["predict", "--demo"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("weights/demo.tgw not found in"));
}

/// Regression: `trajgraph inspect demo.tgw | head -1` panicked ("failed printing to stdout", exit 101). A reader
/// that goes away now ends the command quietly.
#[test]
fn a_closed_stdout_is_not_a_panic() {
    let mut child = Command::new(env!("CARGO_BIN_EXE_trajgraph"))
        .current_dir(root())
        .args(["inspect", "weights/demo.tgw"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stdout.take());
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{:?}: {err}", out.status);
    assert!(!err.contains("panicked"), "{err}");
}

/// Regression (issue 17 item 4): the graph builder's capacity came from the track file: 5,000 agents at one
/// timestamp in a 250 KB file asked for 326 GB and aborted. Capacity is `--max-agents` (default 64 per type):
/// 150 agents in a frame are cut to the 64 nearest the centre; 5,000 (more than the history's per-frame bound,
/// 4 x its track capacity) are refused with the capacity named.
#[test]
fn a_crowded_track_file_is_capped_not_sized_for() {
    let dir = std::env::temp_dir().join(format!("trajgraph-crowd-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let crowd = |n: usize, name: &str| {
        let mut csv = String::from(
            "track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy,psi_rad,length,width\n",
        );
        for t in 0..3 {
            for i in 0..n {
                let (x, y) = (
                    (i % 100) as f64 * 3.0 - 150.0,
                    (i / 100) as f64 * 3.0 - 75.0,
                );
                csv.push_str(&format!("{i},{t},{},car,{x},{y},1,0,0,4.5,1.8\n", t * 500));
            }
        }
        std::fs::write(dir.join(name), csv).unwrap();
        dir.join(name).display().to_string()
    };
    let (some, many) = (crowd(150, "some.csv"), crowd(5000, "many.csv"));
    let tgm = dir.join("demo.tgm");
    let out = trajgraph(&[
        "map",
        "compile",
        "weights/demo-map.osm",
        "-o",
        tgm.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let graph = dir.join("g.safetensors");
    let args = |tracks: &str, cap: &str| {
        vec![
            "graph".to_string(),
            "build".into(),
            "--map".into(),
            tgm.display().to_string(),
            "--config".into(),
            "tools/reference/configs/demo.json".into(),
            "--tracks".into(),
            tracks.to_string(),
            "--at".into(),
            "1000".into(),
            "-o".into(),
            graph.display().to_string(),
            "--max-agents".into(),
            cap.into(),
        ]
    };
    let a: Vec<String> = args(&some, "64");
    let out = trajgraph(&a.iter().map(String::as_str).collect::<Vec<_>>());
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(text.contains(": 64 rb and 0 nrb agents"), "{text}");
    let a: Vec<String> = args(&many, "64");
    let out = trajgraph(&a.iter().map(String::as_str).collect::<Vec<_>>());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("agents in one frame: 5000 needed, capacity"),
        "{err}"
    );
    assert!(!err.contains("memory allocation"), "{err}");
    let a: Vec<String> = args(&some, "0");
    let out = trajgraph(&a.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("at least 1"));
    std::fs::remove_dir_all(&dir).unwrap();
}
