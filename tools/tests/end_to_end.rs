//! The command-line chain on a synthesised map: map synth -> simulate -> dataset build (sharded) -> predict ->
//! eval, with the shipped demo weights. Checks that the pieces fit, that shards partition the samples and
//! reproduce the unsharded files byte for byte, that everything is deterministic, and that bad input is refused
//! with a message.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn run(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_trajgraph"))
        .args(args)
        .current_dir(root())
        .output()
        .expect("runs")
}

fn ok(args: &[&str]) -> String {
    let o = run(args);
    assert!(
        o.status.success(),
        "trajgraph {args:?} failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn samples(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut v: Vec<(String, Vec<u8>)> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| {
            p.file_name()
                .unwrap()
                .to_string_lossy()
                .starts_with("sample-")
        })
        .map(|p| {
            (
                p.file_name().unwrap().to_string_lossy().into_owned(),
                std::fs::read(&p).unwrap(),
            )
        })
        .collect();
    v.sort();
    v
}

#[test]
fn simulate_dataset_predict_eval() {
    let tmp = std::env::temp_dir().join(format!("trajgraph-e2e-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).unwrap();
    let p = |n: &str| tmp.join(n).to_string_lossy().into_owned();
    let weights = root()
        .join("weights/demo.tgw")
        .to_string_lossy()
        .into_owned();
    ok(&[
        "map",
        "synth",
        "--kind",
        "t-junction",
        "--seed",
        "5",
        "-o",
        &p("map.osm"),
    ]);
    ok(&[
        "simulate",
        "--map",
        &p("map.osm"),
        "--duration",
        "12",
        "--seed",
        "3",
        "--vehicles",
        "8",
        "-o",
        &p("t.csv"),
    ]);
    ok(&[
        "simulate",
        "--map",
        &p("map.osm"),
        "--duration",
        "12",
        "--seed",
        "3",
        "--vehicles",
        "8",
        "-o",
        &p("t2.csv"),
    ]);
    assert_eq!(
        std::fs::read(p("t.csv")).unwrap(),
        std::fs::read(p("t2.csv")).unwrap(),
        "simulation is deterministic"
    );

    // All samples at once, and in two shards: the same files.
    ok(&[
        "dataset",
        "build",
        "--map",
        &p("map.osm"),
        "--tracks",
        &p("t.csv"),
        "--config",
        &weights,
        "--quiet",
        "-o",
        &p("all"),
    ]);
    for s in ["0/2", "1/2"] {
        ok(&[
            "dataset",
            "build",
            "--map",
            &p("map.osm"),
            "--tracks",
            &p("t.csv"),
            "--config",
            &weights,
            "--shard",
            s,
            "--quiet",
            "-o",
            &p("sharded"),
        ]);
    }
    let all = samples(&tmp.join("all"));
    // 12 s of tracks, 2 s of history and 6 s of future: samples at 2.0, 2.5, ..., 6.0 s.
    assert_eq!(all.len(), 9);
    assert_eq!(all, samples(&tmp.join("sharded")));
    assert!(
        tmp.join("sharded/shard-0-of-2.json").is_file()
            && tmp.join("sharded/shard-1-of-2.json").is_file()
    );
    assert!(tmp.join("all/drivable.safetensors").is_file());

    // Predict one frame: picture, SVG and JSON; and a stream with latencies.
    let out = ok(&[
        "predict",
        "--map",
        &p("map.osm"),
        "--weights",
        &weights,
        "--tracks",
        &p("t.csv"),
        "--at",
        "5000",
        "--json",
        &p("f.json"),
        "--png",
        &p("f.png"),
        "--svg",
        &p("f.svg"),
    ]);
    assert!(out.contains("rb and"), "{out}");
    let png = std::fs::read(p("f.png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");
    assert!(std::fs::read_to_string(p("f.svg"))
        .unwrap()
        .contains("<polyline"));
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(p("f.json")).unwrap()).unwrap();
    let first = &json["agents"][0];
    assert!(
        first["modes"][0]["probability"].is_number() && first["anchors"].is_array(),
        "{first}"
    );
    assert_eq!(
        first["modes"][0]["path"][0].as_array().unwrap().len(),
        3,
        "x, y, heading"
    );
    let out = ok(&[
        "predict",
        "--map",
        &p("map.osm"),
        "--weights",
        &weights,
        "--tracks",
        &p("t.csv"),
        "--stream",
        "--json",
        &p("stream.json"),
    ]);
    assert!(
        out.contains("total") && out.contains("p99.9") && out.contains("cold first frame"),
        "{out}"
    );
    let stats: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(p("stream.json")).unwrap()).unwrap();
    for key in ["frames", "threads", "cold_ms"] {
        assert!(stats[key].is_number(), "{key} in {stats}");
    }
    for key in ["p50_ms", "p99_ms", "p999_ms", "max_ms"] {
        assert!(
            stats["total"][key].as_f64().unwrap() > 0.0,
            "total.{key} in {stats}"
        );
    }
    for stage in ["graph", "forward"] {
        assert!(
            stats["stages"][stage]["p50_ms"].as_f64().unwrap() > 0.0,
            "{stage} in {stats}"
        );
    }
    // Predictor::memory(): the parts add up to the total, and the engine and weights are never empty.
    let mem = &stats["memory_bytes"];
    let part = |k: &str| {
        mem[k]
            .as_u64()
            .unwrap_or_else(|| panic!("memory_bytes.{k} in {stats}"))
    };
    let parts = ["engine", "weights", "latents", "anchor_table", "forecasts"];
    assert_eq!(
        parts.iter().map(|k| part(k)).sum::<u64>(),
        part("total"),
        "{stats}"
    );
    assert!(part("engine") > 0 && part("weights") > 0, "{stats}");
    assert!(
        out.contains("memory ") && out.contains("MB (engine "),
        "{out}"
    );

    // Eval on the samples and straight from the tracks: the same numbers (the same graphs).
    let a = ok(&[
        "eval",
        "--samples",
        &p("all"),
        "--weights",
        &weights,
        "--json",
    ]);
    let b = ok(&[
        "eval",
        "--map",
        &p("map.osm"),
        "--tracks",
        &p("t.csv"),
        "--weights",
        &weights,
        "--json",
    ]);
    assert_eq!(a, b);
    assert!(
        a.contains("\"constant velocity\"") && a.contains("\"minADE\""),
        "{a}"
    );
    assert!(!a.contains("NaN"));
    // The recorded futures as a one-mode forecast: no displacement, no miss, an off-road rate in [0, 1].
    let v: serde_json::Value = serde_json::from_str(&a).unwrap();
    let rec = v["rows"]
        .as_array()
        .unwrap()
        .iter()
        .find(|r| r["model"] == "recorded future" && r["split"] == "all")
        .unwrap_or_else(|| panic!("no recorded-future row: {a}"));
    assert!(rec["agents"].as_u64().unwrap() > 0, "{rec}");
    for k in ["1", "5", "10"] {
        assert_eq!(rec["minADE"][k].as_f64(), Some(0.0), "{rec}");
        assert_eq!(rec["MR"][k].as_f64(), Some(0.0), "{rec}");
    }
    let orr = rec["ORR"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&orr), "{rec}");

    // Bad input: a clear message, no panic.
    let o = run(&[
        "dataset",
        "build",
        "--map",
        &p("map.osm"),
        "--tracks",
        &p("t.csv"),
        "--config",
        &weights,
        "--shard",
        "2/2",
        "-o",
        &p("x"),
    ]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("--shard"));
    std::fs::write(p("short.csv"), "track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy,psi_rad,length,width\n1,1,0,car,0,0,1,0,0,4,2\n").unwrap();
    let o = run(&[
        "dataset",
        "build",
        "--map",
        &p("map.osm"),
        "--tracks",
        &p("short.csv"),
        "--config",
        &weights,
        "-o",
        &p("x"),
    ]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("too short"));
    let o = run(&[
        "predict",
        "--map",
        &p("map.osm"),
        "--weights",
        &weights,
        "--tracks",
        &p("t.csv"),
        "--at",
        "5050",
    ]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("no frame at 5050"));
    let o = run(&[
        "eval",
        "--samples",
        &p("nonexistent"),
        "--weights",
        &weights,
    ]);
    assert!(!o.status.success());
    let _ = std::fs::remove_dir_all(&tmp);
}
