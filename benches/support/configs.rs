//! The paper-sized configuration (tools/reference/configs/paper.json, HG+SSG+AP+MA) and the same model without
//! the map autoencoder ("paper-no-ma"), as the benches compare them. Included with `#[path]`.

use std::path::PathBuf;

use trajgraph::config::ConfigFile;

/// `(paper, paper-no-ma)`.
pub fn paper_configs() -> (ConfigFile, ConfigFile) {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let paper = ConfigFile::load(&root.join("tools/reference/configs/paper.json")).unwrap();
    let mut raw: serde_json::Value = serde_json::from_str(&paper.json).unwrap();
    raw["variant"]["map_ae"] = false.into();
    raw["name"] = "paper-no-ma".into();
    let no_ma = ConfigFile::parse(&raw.to_string()).unwrap();
    (paper, no_ma)
}
