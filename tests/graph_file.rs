//! Graph interchange files: the reference's golden graphs read, validate and write back byte-identically, and
//! malformed files give typed errors naming the tensor.

use std::path::{Path, PathBuf};

use trajgraph::config::ConfigFile;
use trajgraph::graph::{Graph, GraphFileError};
use trajgraph::tensorfile::{TensorFile, TensorFileWriter, TensorProblem};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

const GOLDEN: [&str; 3] = ["golden_full", "golden_hg", "golden_mixed"];

fn config(name: &str) -> ConfigFile {
    ConfigFile::load(&root().join(format!("tools/reference/configs/{name}.json"))).unwrap()
}

fn golden_graph(name: &str, i: usize) -> PathBuf {
    root().join(format!("weights/golden/{name}.graph{i}.safetensors"))
}

#[test]
fn golden_graphs_round_trip_byte_identically() {
    for name in GOLDEN {
        let cfg = config(name);
        for i in 0..3 {
            let path = golden_graph(name, i);
            let bytes = std::fs::read(&path).unwrap();
            let g = Graph::from_bytes(&bytes, &cfg.config)
                .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            assert_eq!(g.edges.len(), cfg.config.num_relations());
            assert_eq!(g.anchors.is_some(), cfg.config.anchors);
            assert_eq!(g.rb.patches.is_some(), cfg.config.map_ae);
            assert!(g.rb.gt.is_some());
            assert_eq!(
                g.to_bytes(&cfg.config),
                bytes,
                "{} does not write back identically",
                path.display()
            );
        }
    }
}

fn load(name: &str) -> (ConfigFile, Graph) {
    let cfg = config(name);
    let g = Graph::read(&golden_graph(name, 1), &cfg.config).unwrap();
    assert!(g.rb.num_agents() > 0 && g.nrb.num_agents() > 0 && !g.m.is_empty());
    (cfg, g)
}

fn reject(name: &str, mutate: impl FnOnce(&mut Graph)) -> GraphFileError {
    let (cfg, mut g) = load(name);
    mutate(&mut g);
    Graph::from_bytes(&g.to_bytes(&cfg.config), &cfg.config)
        .expect_err("mutated graph was accepted")
}

#[test]
fn node_order_violations_are_rejected() {
    let e = reject("golden_full", |g| g.rb.tau[0] += 1);
    assert!(
        matches!(&e, GraphFileError::NodeOrder { name, .. } if name == "rb.tau"),
        "{e}"
    );
    let e = reject("golden_full", |g| g.nrb.agent.reverse());
    assert!(
        matches!(&e, GraphFileError::NodeOrder { name, .. } if name == "nrb.agent"),
        "{e}"
    );
    let e = reject("golden_full", |g| g.rb.cur[0] += 1);
    assert!(
        matches!(&e, GraphFileError::NodeOrder { name, .. } if name == "rb.cur"),
        "{e}"
    );
}

#[test]
fn edges_out_of_range_are_rejected() {
    let (cfg, g) = load("golden_hg");
    let rel = (0..g.edges.len())
        .find(|&i| !g.edges[i].is_empty())
        .unwrap();
    let n_dst = g.num_nodes(cfg.config.relation(rel).dst);
    let e = reject("golden_hg", |g| g.edges[rel].dst[0] = n_dst as u32);
    match e {
        GraphFileError::EdgeOutOfRange {
            row: 1,
            edge: 0,
            count,
            ..
        } => assert_eq!(count, n_dst),
        other => panic!("{other}"),
    }
}

#[test]
fn non_finite_features_are_rejected() {
    let e = reject("golden_full", |g| g.m[3][1] = f32::NAN);
    match e {
        GraphFileError::Tensor {
            name,
            problem: TensorProblem::NonFinite { index: 13 },
        } => assert_eq!(name, "m.x"),
        other => panic!("{other}"),
    }
    let e = reject("golden_full", |g| g.edges[0].attr[0] = f32::INFINITY);
    assert!(
        matches!(&e, GraphFileError::Tensor { name, problem: TensorProblem::NonFinite { .. } } if name.starts_with("edge.rb__suc__rb")),
        "{e}"
    );
}

#[test]
fn anchor_and_mask_errors_are_rejected() {
    let e = reject("golden_full", |g| g.anchors.as_mut().unwrap().ptr.reverse());
    assert!(matches!(e, GraphFileError::AnchorPtr { .. }), "{e}");
    let e = reject("golden_full", |g| g.anchors.as_mut().unwrap().mask[0] = 2);
    assert!(
        matches!(&e, GraphFileError::BadValue { name, .. } if name == "rb.anchor_mask"),
        "{e}"
    );
}

fn reject_raw(name: &str, edit: impl FnOnce(&mut TensorFileWriter)) -> GraphFileError {
    let cfg = config(name);
    let bytes = std::fs::read(golden_graph(name, 1)).unwrap();
    let mut w = TensorFileWriter::from_file(&TensorFile::parse(&bytes).unwrap());
    assert_eq!(w.to_bytes(), bytes);
    edit(&mut w);
    Graph::from_bytes(&w.to_bytes(), &cfg.config).expect_err("edited graph was accepted")
}

#[test]
fn structural_errors_name_the_tensor() {
    let e = reject_raw("golden_full", |w| {
        w.remove("rb.gt_mask");
    });
    assert!(e.to_string().contains("must be given together"), "{e}");
    let e = reject_raw("golden_full", |w| {
        w.u8("rb.gt_mask", &[1, 12], &[1; 12]);
    });
    assert!(
        matches!(&e, GraphFileError::Tensor { name, problem: TensorProblem::Shape { .. } } if name == "rb.gt_mask"),
        "{e}"
    );
    let e = reject_raw("golden_full", |w| {
        w.f64("m.x", &[1, 4], &[0.0; 4]);
    });
    assert!(
        matches!(&e, GraphFileError::Tensor { name, problem: TensorProblem::Dtype { .. } } if name == "m.x"),
        "{e}"
    );
    let e = reject_raw("golden_hg", |w| {
        w.remove("edge.m__left__m.attr");
    });
    assert!(
        matches!(&e, GraphFileError::Tensor { name, problem: TensorProblem::Missing } if name == "edge.m__left__m.attr"),
        "{e}"
    );
    let e = reject_raw("golden_hg", |w| {
        w.metadata("version", "2");
    });
    assert!(
        matches!(e, GraphFileError::Metadata { key: "version", .. }),
        "{e}"
    );
}

#[test]
fn graphs_for_another_variant_are_rejected() {
    let bytes = std::fs::read(golden_graph("golden_full", 0)).unwrap();
    let hg = config("golden_hg");
    let e = Graph::from_bytes(&bytes, &hg.config).unwrap_err();
    assert!(e.to_string().contains("rb__social__rb"), "{e}");
    let mut cfg = config("golden_full").config;
    cfg.map_ae = false;
    match Graph::from_bytes(&bytes, &cfg).unwrap_err() {
        GraphFileError::Unknown { names } => assert!(names.contains(&"rb.patch".to_string())),
        other => panic!("{other}"),
    }
}

#[test]
fn truncated_and_foreign_files_are_rejected() {
    let cfg = config("golden_mixed");
    let bytes = std::fs::read(golden_graph("golden_mixed", 0)).unwrap();
    for cut in [0, 7, 8, 100, bytes.len() / 2, bytes.len() - 1] {
        let e = Graph::from_bytes(&bytes[..cut], &cfg.config).unwrap_err();
        assert!(matches!(e, GraphFileError::Container(_)), "cut {cut}: {e}");
    }
    let mut longer = bytes.clone();
    longer.push(0);
    assert!(matches!(
        Graph::from_bytes(&longer, &cfg.config),
        Err(GraphFileError::Container(_))
    ));
    let out =
        std::fs::read(root().join("weights/golden/golden_mixed.graph0.out.safetensors")).unwrap();
    assert!(matches!(
        Graph::from_bytes(&out, &cfg.config),
        Err(GraphFileError::Metadata { key: "format", .. })
    ));
}

#[test]
fn write_is_atomic_and_reads_back() {
    let (cfg, g) = load("golden_mixed");
    let dir = std::env::temp_dir().join(format!("trajgraph-graph-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("g.safetensors");
    g.write(&path, &cfg.config).unwrap();
    assert_eq!(Graph::read(&path, &cfg.config).unwrap(), g);
    let leftovers: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(leftovers.len(), 1, "{leftovers:?}");
    std::fs::remove_dir_all(&dir).unwrap();
    let missing = Path::new("/nonexistent/dir/g.safetensors");
    assert!(matches!(
        g.write(missing, &cfg.config),
        Err(GraphFileError::Io { .. })
    ));
}

/// docs/reliability.md item 11: a write that fails part-way leaves the previous file as it was. The temporary file's
/// name is occupied by a directory, so the write fails after the previous output exists.
#[test]
fn a_failed_write_leaves_the_previous_file_intact() {
    let dir = std::env::temp_dir().join(format!("trajgraph-atomic-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("out.bin");
    trajgraph::tensorfile::write_atomic(&path, b"previous").unwrap();
    std::fs::create_dir(dir.join(format!(".out.bin.tmp-{}", std::process::id()))).unwrap();
    assert!(trajgraph::tensorfile::write_atomic(&path, b"new and longer contents").is_err());
    assert_eq!(std::fs::read(&path).unwrap(), b"previous");
    std::fs::remove_dir_all(&dir).unwrap();
}
