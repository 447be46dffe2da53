//! The JSON configuration loader against the reference's files and rules.

use std::path::PathBuf;

use trajgraph::config::{ConfigFile, ConfigFileError};
use trajgraph_core::config::ModelConfig;
use trajgraph_core::schema::NodeType;

fn configs() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tools/reference/configs")
}

fn paper_json() -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(configs().join("paper.json")).unwrap()).unwrap()
}

#[test]
fn paper_json_is_the_paper_default() {
    let c = ConfigFile::load(&configs().join("paper.json")).unwrap();
    assert_eq!(c.config, ModelConfig::paper());
    assert_eq!(c.name, "paper");
    assert_eq!(c.classes.node_type("vehicle.car"), Some(NodeType::Rb));
    assert_eq!(
        c.classes.node_type("pedestrian/bicycle"),
        Some(NodeType::Nrb)
    );
    assert_eq!(c.classes.node_type("animal"), None);
    assert_eq!(c.train.epochs, 40);
}

#[test]
fn golden_configs_load() {
    for name in ["golden_full", "golden_hg", "golden_mixed"] {
        let c = ConfigFile::load(&configs().join(format!("{name}.json"))).unwrap();
        assert_eq!(c.name, name);
    }
}

fn expect_error(mutate: impl FnOnce(&mut serde_json::Value), want: &str) {
    let mut v = paper_json();
    mutate(&mut v);
    let err = ConfigFile::parse(&v.to_string()).unwrap_err();
    let msg = err.to_string();
    assert!(
        msg.contains(want),
        "error {msg:?} does not contain {want:?}"
    );
}

#[test]
fn bad_configs_name_the_field() {
    expect_error(|c| c["extra"] = 1.into(), "$: unknown field(s) extra");
    expect_error(
        |c| drop(c.as_object_mut().unwrap().remove("hidden")),
        "$: missing field(s) hidden",
    );
    expect_error(
        |c| c["hidden"] = "128".into(),
        "$.hidden: expected an integer",
    );
    expect_error(
        |c| c["hidden"] = 130.into(),
        "$.gat_heads: hidden 130 is not divisible",
    );
    expect_error(
        |c| c["variant"]["social"] = "gcn".into(),
        "$.variant.social",
    );
    expect_error(|c| c["layers"]["agent"] = (-1).into(), "$.layers.agent");
    expect_error(
        |c| c["map_encoder"]["layers"][5]["kernel"] = 9.into(),
        "kernel 9 does not fit",
    );
    expect_error(
        |c| c["map_encoder"]["patch_px"] = 100.into(),
        "multiple of 8",
    );
    expect_error(
        |c| {
            c["graph"]["classes"]["nrb"]
                .as_array_mut()
                .unwrap()
                .push("vehicle.car".into())
        },
        "already listed under rb",
    );
    expect_error(|c| c["schema_version"] = 2.into(), "$.schema_version");
    expect_error(|c| c["step_s"] = true.into(), "$.step_s: expected a number");
    expect_error(
        |c| c["graph"]["drives_on"]["max_edges"] = 1000.into(),
        "$.graph.drives_on.max_edges",
    );
}

/// With several faults the first one reported is the one the reference's parser reports: keys in its order, and
/// each rule that relates fields checked right after the field it belongs to.
#[test]
fn several_faults_report_the_references_first_one() {
    expect_error(
        |c| {
            let o = c.as_object_mut().unwrap();
            o.remove("schema");
            o.remove("hidden");
        },
        "$: missing field(s) schema, hidden",
    );
    expect_error(
        |c| {
            c["hidden"] = 130.into();
            c["loss"]["smooth_l1_beta"] = 0.0.into();
        },
        "$.gat_heads: hidden 130 is not divisible",
    );
    expect_error(
        |c| {
            c["map_encoder"]["patch_px"] = 100.into();
            c["graph"]["crop_m"] = 0.0.into();
        },
        "$.map_encoder.patch_px: 100 is not a multiple of 8",
    );
}

#[test]
fn broken_json_reports_the_position() {
    match ConfigFile::parse("{\n  \"hidden\": ,\n}") {
        Err(ConfigFileError::Json { line: 2, .. }) => {}
        other => panic!("{other:?}"),
    }
}
