//! The engine's commands run as separate processes.

use std::path::PathBuf;
use std::process::Command;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_path_buf()
}

/// Determinism across process restarts (docs/reliability.md item 8).
#[test]
fn process_restarts_give_identical_output_files() {
    let dir = scratch("det");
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

/// A fresh directory for one test's files (removed by the test at its end).
fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("trajgraph-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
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
/// 150 agents in a frame are cut to the 64 nearest the centre. 5,000 (ten times the history's 512 tracks) are
/// taken the same way (issue 38 item 5: one capacity policy, no frame refused for its size): the history keeps the
/// 512 nearest the focus, agents off the map are left out, and the graph holds 64.
#[test]
fn a_crowded_track_file_is_capped_not_sized_for() {
    let dir = scratch("crowd");
    let crowd = |n: usize, name: &str| {
        let mut csv = String::from(
            "track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy,psi_rad,length,width\n",
        );
        for t in 0..3 {
            for i in 0..n {
                // 40 abreast over the demo map (x -71..77 m), rows from y = -60 m northwards.
                let (x, y) = ((i % 40) as f64 * 3.0 - 60.0, (i / 40) as f64 * 3.0 - 60.0);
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
    assert!(out.status.success(), "{err}");
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains(": 64 rb and 0 nrb agents"), "{text}");
    assert!(!err.contains("memory allocation"), "{err}");
    let a: Vec<String> = args(&some, "0");
    let out = trajgraph(&a.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("at least 1"));
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Every command and every flag says what it is for (issue 16 item 3): a flag line of `--help` without text
/// after it fails, and so does a command this list does not know (add it here with its help).
#[test]
fn every_flag_has_help_text() {
    const COMMANDS: [&str; 22] = [
        "convert",
        "inspect",
        "forward",
        "bench",
        "bench-kernels",
        "plan",
        "config",
        "map compile",
        "map inspect",
        "map render",
        "map synth",
        "anchors",
        "simulate",
        "predict",
        "eval",
        "dataset build",
        "graph inspect",
        "graph build",
        "graph render",
        "graph synth",
        "map",
        "graph",
    ];
    let top = String::from_utf8(trajgraph(&["--help"]).stdout).unwrap();
    let listed: Vec<&str> = top
        .lines()
        .skip_while(|l| !l.starts_with("Commands:"))
        .skip(1)
        .take_while(|l| l.starts_with("  "))
        .filter_map(|l| l.split_whitespace().next())
        .filter(|c| *c != "help")
        .collect();
    for c in &listed {
        assert!(
            COMMANDS.contains(c) || *c == "dataset",
            "command {c} is not checked here"
        );
    }
    let mut missing = Vec::new();
    for cmd in COMMANDS {
        let mut args: Vec<&str> = cmd.split(' ').collect();
        args.push("--help");
        let out = trajgraph(&args);
        assert!(out.status.success(), "{cmd} --help");
        let text = String::from_utf8(out.stdout).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        let indent = |l: &str| l.len() - l.trim_start().len();
        for (i, line) in lines.iter().enumerate() {
            let t = line.trim_start();
            let is_item = line.starts_with("  ") && (t.starts_with('-') || t.starts_with('<'));
            // The help is on the same line, or (clap's long layout) on the next, indented further.
            let next_line_help = lines
                .get(i + 1)
                .is_some_and(|n| indent(n) > indent(line) && !n.trim().is_empty());
            if is_item && !t.contains("  ") && !next_line_help && !t.starts_with("-h, --help") {
                missing.push(format!("{cmd}: {t}"));
            }
        }
    }
    assert!(
        missing.is_empty(),
        "flags without help:\n{}",
        missing.join("\n")
    );
}

/// Every map argument takes a Lanelet2 OSM file or a map pack, every configuration argument JSON or a weight
/// file; a file of another kind is named, not fed to the wrong parser (issue 16 item 2).
#[test]
fn inputs_are_told_apart_by_content_and_wrong_kinds_are_named() {
    let dir = scratch("kinds");
    let g = dir.join("g.safetensors").display().to_string();
    // OSM map and weight file as configuration, where only packs and JSON worked before.
    for cmd in [
        vec!["map", "inspect", "weights/demo-map.osm"],
        vec!["config", "weights/demo.tgw"],
        vec![
            "anchors",
            "--map",
            "weights/demo-map.osm",
            "--pose",
            "-3,-40,1.57",
        ],
        vec![
            "graph",
            "build",
            "--map",
            "weights/demo-map.osm",
            "--config",
            "weights/demo.tgw",
            "--tracks",
            "weights/demo-tracks.csv",
            "--at",
            "12000",
            "-o",
            &g,
        ],
    ] {
        let out = trajgraph(&cmd);
        assert!(
            out.status.success(),
            "{cmd:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    refused(
        &["map", "inspect", "weights/demo.tgw"],
        "expected a map, a Lanelet2 OSM file or a map pack (.tgm, from `trajgraph map compile`); this is an engine weight file (.tgw)",
    );
    refused(
        &["config", "weights/demo-tracks.csv"],
        "this is a file of unknown kind, beginning \"track_id,frame_i\"",
    );
    refused(
        &[
            "bench",
            "--weights",
            "tools/reference/configs/demo.json",
            "--graph",
            &g,
        ],
        "expected an engine weight file (.tgw, from `trajgraph convert`); this is a JSON file",
    );
    refused(
        &["graph", "inspect", &g, "--config", "weights/demo-map.osm"],
        "this is a Lanelet2 OSM file (XML)",
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Tracks that miss the map are refused with a hint, and tracks that partly miss it warn (issue 16 item 1); a
/// wrong origin names the origin it used.
#[test]
fn tracks_off_the_map_and_wrong_origins_are_said() {
    let dir = scratch("offmap");
    let write = |name: &str, rows: &[(i64, f64, f64)]| {
        let mut csv = String::from("track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy\n");
        for t in 0..5 {
            for &(id, x, y) in rows {
                csv.push_str(&format!(
                    "{id},{t},{},car,{},{y},1,0\n",
                    t * 500,
                    x + t as f64 * 0.5
                ));
            }
        }
        std::fs::write(dir.join(name), csv).unwrap();
        dir.join(name).display().to_string()
    };
    let far = write("far.csv", &[(1, 5000.0, 5000.0), (2, 5010.0, 5000.0)]);
    let some = write("some.csv", &[(1, -3.0, -40.0), (2, 5010.0, 5000.0)]);
    let predict = |tracks: &str| {
        trajgraph(&[
            "predict",
            "--map",
            "weights/demo-map.osm",
            "--weights",
            "weights/demo.tgw",
            "--tracks",
            tracks,
            "--at",
            "2000",
        ])
    };
    let out = predict(&far);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("no track comes within 50 m of the map") && err.contains("--origin"),
        "{err}"
    );
    let out = predict(&some);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(
        err.contains("warning:") && err.contains("1 of 2 tracks never come within 50 m"),
        "{err}"
    );
    refused(
        &[
            "map",
            "inspect",
            "weights/demo-map.osm",
            "--origin",
            "10,10",
        ],
        "projected around the origin 10,10 (set it with --origin LAT,LON",
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

/// `predict --stream` takes several recordings (the predictor reset between them); `--at` takes one.
#[test]
fn streams_of_several_recordings() {
    let two = |last: &[&'static str]| -> Vec<&'static str> {
        let mut a = vec![
            "predict",
            "--map",
            "weights/demo-map.osm",
            "--weights",
            "weights/demo.tgw",
        ];
        a.extend(["--tracks", "weights/demo-tracks.csv"].repeat(2));
        a.extend_from_slice(last);
        a
    };
    let out = trajgraph(&two(&["--stream", "--quiet"]));
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(text.contains("402 frames streamed (2 recordings"), "{text}");
    refused(
        &two(&["--at", "12000"]),
        "several --tracks are for --stream",
    );
}

/// `simulate` starts its traffic on a vehicle lane by default, and says so when a class ends up empty.
#[test]
fn simulate_places_traffic_or_warns() {
    let dir = scratch("sim");
    let out_csv = dir.join("t.csv").display().to_string();
    let sim = |extra: &[&str]| {
        let mut a = vec![
            "simulate",
            "--map",
            "weights/demo-map.osm",
            "--duration",
            "2",
            "-o",
            &out_csv,
        ];
        a.extend_from_slice(extra);
        trajgraph(&a)
    };
    let out = sim(&[]);
    let (text, err) = (
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr),
    );
    assert!(out.status.success(), "{err}");
    assert!(!err.contains("warning"), "{err}");
    assert!(!text.contains(" 0 vehicles"), "{text}");
    let out = sim(&["--center", "2000,2000", "--radius", "10"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(
        err.contains("warning: no vehicles could be placed within 10 m of (2000.0, 2000.0)"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Pictures say where they went, and JSON outputs parse (issue 16 items 5 and 8).
#[test]
fn pictures_and_json_outputs() {
    let dir = scratch("pics");
    let png = dir.join("m.png").display().to_string();
    for extra in [&[][..], &["--layers"][..]] {
        let mut a = vec!["map", "render", "weights/demo-map.osm", "-o", &png];
        a.extend_from_slice(extra);
        let out = trajgraph(&a);
        let text = String::from_utf8_lossy(&out.stdout);
        assert!(out.status.success());
        assert!(text.starts_with(&format!("{png}: ")), "{text}");
        assert!(std::fs::read(&png).unwrap().starts_with(b"\x89PNG"));
    }
    for args in [
        vec!["inspect", "--json", "weights/demo.tgw"],
        vec!["inspect", "--json", "weights/demo.pt"],
        vec![
            "anchors",
            "--map",
            "weights/demo-map.osm",
            "--pose",
            "-3,-40,1.57",
            "--json",
        ],
        vec!["map", "inspect", "weights/demo-map.osm", "--json"],
    ] {
        let out = trajgraph(&args);
        assert!(out.status.success(), "{args:?}");
        let v: Result<serde_json::Value, _> = serde_json::from_slice(&out.stdout);
        assert!(v.is_ok(), "{args:?}: {:?}", v.err());
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Issue 38 item 8: samples or a graph built for another model say which model they were built for and what to
/// run, instead of a missing tensor's name.
#[test]
fn graphs_of_another_model_name_the_model_they_were_built_for() {
    let dir = scratch("othermodel");
    let d = |f: &str| dir.join(f).display().to_string();
    let ok = |out: std::process::Output| {
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
    };
    ok(trajgraph(&[
        "simulate",
        "--map",
        "weights/demo-map.osm",
        "--duration",
        "10",
        "--seed",
        "2",
        "-o",
        &d("t.csv"),
    ]));
    // Samples and a graph for the HG ablation (no SSG, no anchors) ...
    ok(trajgraph(&[
        "dataset",
        "build",
        "--map",
        "weights/demo-map.osm",
        "--tracks",
        &d("t.csv"),
        "--config",
        "weights/demo_hg.tgw",
        "--quiet",
        "-o",
        &d("hg"),
    ]));
    ok(trajgraph(&[
        "graph",
        "build",
        "--map",
        "weights/demo-map.osm",
        "--config",
        "weights/demo_hg.tgw",
        "--tracks",
        &d("t.csv"),
        "--at",
        "3000",
        "-o",
        &d("hg.safetensors"),
    ]));
    // ... given to the HG+SSG+AP model.
    let want = "built for the model demo_hg (HG), not for demo (HG+SSG+AP)";
    refused(
        &[
            "eval",
            "--samples",
            &d("hg"),
            "--weights",
            "weights/demo.tgw",
            "--quiet",
        ],
        want,
    );
    refused(
        &[
            "forward",
            "--weights",
            "weights/demo.tgw",
            "--graph",
            &d("hg.safetensors"),
            "-o",
            &d("o.safetensors"),
        ],
        want,
    );
    refused(
        &[
            "graph",
            "inspect",
            &d("hg.safetensors"),
            "--config",
            "weights/demo.tgw",
        ],
        "dataset build --config",
    );
    // The right model reads them.
    ok(trajgraph(&[
        "eval",
        "--samples",
        &d("hg"),
        "--weights",
        "weights/demo_hg.tgw",
        "--quiet",
    ]));
    // A graph without the mark (the golden fixtures predate it) still gets the hint.
    refused(
        &[
            "forward",
            "--weights",
            "weights/demo.tgw",
            "--graph",
            "weights/golden/golden_hg.graph1.safetensors",
            "-o",
            &d("o.safetensors"),
        ],
        "a graph built for another model configuration?",
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Issue 38 item 9: the commands agree with each other and with the README.
#[test]
fn commands_are_consistent_and_quiet_about_internals() {
    let dir = scratch("consistent");
    let d = |f: &str| dir.join(f).display().to_string();
    // `map compile` defaults to the origin every other command defaults to (49,8.4) ...
    for (name, origin) in [
        ("default.tgm", None),
        ("explicit.tgm", Some("49,8.4")),
        ("local.tgm", Some("local")),
    ] {
        let out = d(name);
        let mut a = vec!["map", "compile", "weights/demo-map.osm", "-o", &out];
        if let Some(o) = origin {
            a.extend(["--origin", o]);
        }
        let r = trajgraph(&a);
        assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    }
    let read = |f: &str| std::fs::read(dir.join(f)).unwrap();
    assert_eq!(read("default.tgm"), read("explicit.tgm"));
    // ... and `--origin local` takes the nodes' local_x/local_y tags.
    assert!(std::fs::metadata(dir.join("local.tgm")).unwrap().len() > 0);
    // `plan --config` as everywhere else (the old `--weights` still works).
    for flag in ["--config", "--weights"] {
        let r = trajgraph(&[
            "plan",
            flag,
            "weights/demo.tgw",
            "--agents",
            "8",
            "--segments",
            "300",
        ]);
        assert!(
            r.status.success(),
            "{flag}: {}",
            String::from_utf8_lossy(&r.stderr)
        );
    }
    // A user error prints its message and causes, never a backtrace, even with RUST_BACKTRACE=1.
    let r = Command::new(env!("CARGO_BIN_EXE_trajgraph"))
        .current_dir(root())
        .env("RUST_BACKTRACE", "1")
        .args([
            "predict",
            "--map",
            "/nonexistent.tgm",
            "--weights",
            "weights/demo.tgw",
            "--tracks",
            "x.csv",
            "--at",
            "0",
        ])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&r.stderr);
    assert!(!r.status.success());
    assert!(err.starts_with("Error: "), "{err}");
    assert!(!err.to_lowercase().contains("backtrace"), "{err}");
    // `bench` prints its whole summary on standard output (standard error only for --json).
    let r = trajgraph(&[
        "bench",
        "--weights",
        "weights/golden/golden_full.tgw",
        "--graph",
        "weights/golden/golden_full.graph1.safetensors",
        "--runs",
        "2",
    ]);
    assert!(r.status.success());
    let text = String::from_utf8_lossy(&r.stdout);
    assert!(text.contains("total") && text.contains("work: "), "{text}");
    assert!(
        r.stderr.is_empty(),
        "{}",
        String::from_utf8_lossy(&r.stderr)
    );
    // `predict` lists every agent; `eval` labels a model by its weight file and says off-road.
    let r = trajgraph(&[
        "predict",
        "--demo",
        "--png",
        &d("demo.png"),
        "--svg",
        &d("demo.svg"),
    ]);
    let text = String::from_utf8_lossy(&r.stdout);
    assert!(r.status.success());
    assert!(!text.contains("more agents"), "{text}");
    let forecasts = text.lines().filter(|l| l.contains("top mode p = ")).count();
    assert!(forecasts > 8, "{forecasts} agents listed:\n{text}");
    let r = trajgraph(&[
        "simulate",
        "--map",
        "weights/demo-map.osm",
        "--duration",
        "9",
        "--seed",
        "4",
        "-o",
        &d("t.csv"),
    ]);
    assert!(r.status.success());
    let r = trajgraph(&[
        "eval",
        "--map",
        "weights/demo-map.osm",
        "--tracks",
        &d("t.csv"),
        "--weights",
        "weights/demo.tgw",
        "--quiet",
    ]);
    let text = String::from_utf8_lossy(&r.stdout);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    assert!(text.contains("off-road") && !text.contains("ORR"), "{text}");
    assert!(
        text.lines().any(|l| l.starts_with("demo.tgw (demo)")),
        "{text}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Issue 38 item 9: a successful wgpu run on Mesa's drivers printed "XDG_RUNTIME_DIR is invalid" six times when
/// the variable was unset (CI, containers, ssh).
#[cfg(feature = "wgpu")]
#[test]
fn a_wgpu_run_prints_no_display_server_noise() {
    let r = Command::new(env!("CARGO_BIN_EXE_trajgraph"))
        .current_dir(root())
        .env_remove("XDG_RUNTIME_DIR")
        .args([
            "bench",
            "--weights",
            "weights/golden/golden_hg.tgw",
            "--graph",
            "weights/golden/golden_hg.graph1.safetensors",
            "--runs",
            "1",
            "--backend",
            "wgpu",
        ])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&r.stderr);
    if !r.status.success() && err.contains("adapter") {
        assert!(
            std::env::var_os("TRAJGRAPH_REQUIRE_GPU").is_none(),
            "no Vulkan adapter: {err}"
        );
        eprintln!("SKIPPED: a_wgpu_run_prints_no_display_server_noise: no Vulkan adapter (set TRAJGRAPH_REQUIRE_GPU=1 to make this a failure)");
        return;
    }
    assert!(r.status.success(), "{err}");
    assert!(!err.contains("XDG_RUNTIME_DIR"), "{err}");
}

/// Issue 36 item 4: a rebuilt dataset mixed runs (a build into a used directory overwrote samples 0-15 and left
/// the rest, and `eval --samples` read every file, 31 where the manifest listed 16). A used directory is refused
/// unless `--force`; shards of one build share it; evaluation reads what the manifests list.
#[test]
fn a_dataset_directory_holds_one_build() {
    let dir = scratch("dsdir");
    let d = |f: &str| dir.join(f).display().to_string();
    let run = |args: &[&str]| {
        let r = trajgraph(args);
        assert!(
            r.status.success(),
            "{args:?}: {}",
            String::from_utf8_lossy(&r.stderr)
        );
        String::from_utf8_lossy(&r.stdout).into_owned()
    };
    for (name, secs) in [("long.csv", "14"), ("short.csv", "10")] {
        run(&[
            "simulate",
            "--map",
            "weights/demo-map.osm",
            "--duration",
            secs,
            "--seed",
            "3",
            "-o",
            &d(name),
        ]);
    }
    let build = |tracks: &str, shard: &str, force: bool| {
        let mut a = vec![
            "dataset",
            "build",
            "--map",
            "weights/demo-map.osm",
            "--tracks",
            tracks,
            "--config",
            "weights/demo.tgw",
            "--quiet",
            "--shard",
            shard,
            "-o",
        ];
        let out = d("samples");
        a.push(&out);
        if force {
            a.push("--force");
        }
        trajgraph(&a)
    };
    let samples =
        |text: &str| -> usize { text.split_whitespace().next().unwrap().parse().unwrap() };
    let eval = || {
        run(&[
            "eval",
            "--samples",
            &d("samples"),
            "--weights",
            "weights/demo.tgw",
            "--quiet",
        ])
    };
    // Two shards of one build share the directory.
    assert!(build(&d("long.csv"), "0/2", false).status.success());
    assert!(build(&d("long.csv"), "1/2", false).status.success());
    let all = samples(&eval());
    assert!(all > 8, "{all} samples");
    // The same shard again, or another shard count: refused, nothing touched.
    let r = build(&d("short.csv"), "0/2", false);
    assert!(!r.status.success());
    assert!(String::from_utf8_lossy(&r.stderr).contains("holds shard 0/2 of an earlier build"));
    let r = build(&d("short.csv"), "0/1", false);
    assert!(!r.status.success());
    assert!(String::from_utf8_lossy(&r.stderr).contains("holds a build with 2 shards"));
    assert_eq!(samples(&eval()), all);
    // --force replaces the earlier build whole; a stray sample file beside it is not read.
    assert!(build(&d("short.csv"), "0/1", true).status.success());
    let short = samples(&eval());
    assert!(short < all, "{short} vs {all}");
    std::fs::copy(
        dir.join("samples/sample-000000.safetensors"),
        dir.join("samples/sample-000999.safetensors"),
    )
    .unwrap();
    assert_eq!(samples(&eval()), short);
    std::fs::remove_dir_all(&dir).unwrap();
}
