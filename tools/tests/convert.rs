//! Checkpoint conversion against the reference's golden checkpoints.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::Command;

use half::{bf16, f16};
use trajgraph::config::ConfigFile;
use trajgraph::weights::Weights;
use trajgraph_core::format::Dtype;
use trajgraph_tools::convert::checkpoint::{read_pt, read_safetensors, CkptTensor, Values};
use trajgraph_tools::convert::{convert, mapping, ConvertError, Limits};

const GOLDEN: [&str; 3] = ["golden_full", "golden_hg", "golden_mixed"];

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_path_buf()
}

fn config(name: &str) -> ConfigFile {
    ConfigFile::load(&root().join(format!("tools/reference/configs/{name}.json"))).unwrap()
}

fn golden(file: &str) -> Vec<u8> {
    std::fs::read(root().join("weights/golden").join(file)).unwrap()
}

fn run(ckpt: &[u8], cfg: &ConfigFile, dtype: Dtype) -> Result<Vec<u8>, ConvertError> {
    convert(
        ckpt,
        cfg,
        dtype,
        &Limits::default(),
        &Default::default(),
        &mut |_, _| {},
    )
}

#[test]
fn golden_checkpoints_convert_to_the_committed_weight_files() {
    for name in GOLDEN {
        let cfg = config(name);
        let out = run(&golden(&format!("{name}.pt")), &cfg, Dtype::F32).unwrap();
        assert!(
            out == golden(&format!("{name}.tgw")),
            "{name}: conversion differs from weights/golden/{name}.tgw (regenerate?)"
        );
        Weights::from_bytes(&out).unwrap();
    }
}

#[test]
fn pt_and_safetensors_give_identical_checkpoints_and_weight_files() {
    let cfg = config("golden_mixed");
    let pt = golden("golden_mixed.pt");
    let st = golden("golden_mixed.safetensors");
    let a = read_pt(&pt, &Limits::default()).unwrap();
    let b = read_safetensors(&st, &Limits::default()).unwrap();
    assert_eq!(
        a.tensors, b.tensors,
        "our .pt reader and the safetensors crate disagree"
    );
    for dtype in [Dtype::F32, Dtype::F16, Dtype::Bf16] {
        assert_eq!(
            run(&pt, &cfg, dtype).unwrap(),
            run(&st, &cfg, dtype).unwrap(),
            "{dtype:?}"
        );
    }
}

fn f32s(t: &CkptTensor) -> &[f32] {
    match &t.values {
        Values::F32(v) => v,
        Values::I64(_) => panic!("integer tensor"),
    }
}

/// The engine views against the checkpoint, through the documented mapping, read independently of the converter.
fn check_views(
    w: &Weights,
    sd: &BTreeMap<String, CkptTensor>,
    round: impl Fn(f32) -> f32,
    cfg: &ConfigFile,
) {
    let h = cfg.config.hidden as usize;
    let mut checked = 0;
    for i in 0..w.len() {
        let t = w.tensor_at(i);
        let name = t.name;
        let get = |n: &str| f32s(&sd[n]);
        if name.starts_with("map_encoder.") {
            // BatchNorm folding: w' = w * g / sqrt(v + eps), b' = (b - m) * g / sqrt(v + eps) + beta.
            let layer: usize = name.split('.').nth(1).unwrap().parse().unwrap();
            let bn = format!("map_encoder.blocks.{layer}.bn");
            let conv = format!("map_encoder.blocks.{layer}.conv");
            let (g, v, m, beta) = (
                get(&format!("{bn}.weight")),
                get(&format!("{bn}.running_var")),
                get(&format!("{bn}.running_mean")),
                get(&format!("{bn}.bias")),
            );
            let eps = f64::from(cfg.config.map_encoder.bn_eps);
            let out = g.len();
            let scale: Vec<f64> = (0..out)
                .map(|o| f64::from(g[o]) / (f64::from(v[o]) + eps).sqrt())
                .collect();
            if name.ends_with(".wt") {
                let cw = get(&format!("{conv}.weight"));
                let shape = &sd[&format!("{conv}.weight")].shape;
                let (c, k) = (shape[1] as usize, shape[2] as usize);
                for o in 0..out {
                    for ci in 0..c {
                        for ky in 0..k {
                            for kx in 0..k {
                                let want = round(
                                    (f64::from(cw[((o * c + ci) * k + ky) * k + kx]) * scale[o])
                                        as f32,
                                );
                                let row = (ky * k + kx) * c + ci;
                                assert_eq!(t.data[row * out + o], want, "{name}[{row},{o}]");
                            }
                        }
                    }
                }
            } else {
                let cb = get(&format!("{conv}.bias"));
                for o in 0..out {
                    let want = round(
                        ((f64::from(cb[o]) - f64::from(m[o])) * scale[o] + f64::from(beta[o]))
                            as f32,
                    );
                    assert_eq!(t.data[o], want, "{name}[{o}]");
                }
            }
            checked += 1;
            continue;
        }
        let mapped = mapping_name(name);
        if name == "time_table" {
            let src = get("time_table");
            assert!(
                t.data.iter().zip(src).all(|(a, &b)| *a == round(b)),
                "{name}"
            );
        } else if let Some(src) = name
            .strip_suffix(".lin_msg_h.wt")
            .or(name.strip_suffix(".lin_msg_e.wt"))
        {
            let wsrc = get(&format!("{}.lin_msg.weight", mapping_name(src)));
            let col0 = if name.ends_with("_h.wt") { 0 } else { h };
            for r in 0..h {
                for o in 0..h {
                    assert_eq!(
                        t.data[r * h + o],
                        round(wsrc[o * 2 * h + col0 + r]),
                        "{name}[{r},{o}]"
                    );
                }
            }
        } else if let Some(src) = name.strip_suffix(".wt") {
            let wsrc = get(&format!("{}.weight", mapping_name(src)));
            let (inp, out) = (t.shape.dims()[0] as usize, t.shape.dims()[1] as usize);
            for r in 0..inp {
                for o in 0..out {
                    assert_eq!(
                        t.data[r * out + o],
                        round(wsrc[o * inp + r]),
                        "{name}[{r},{o}]"
                    );
                }
            }
        } else if let Some(src) = name.strip_suffix(".b") {
            let b = get(&format!("{}.bias", mapping_name(src)));
            assert!(t.data.iter().zip(b).all(|(a, &x)| *a == round(x)), "{name}");
        } else {
            let src = get(&mapped);
            assert_eq!(src.len(), t.data.len(), "{name}");
            assert!(
                t.data.iter().zip(src).all(|(a, &x)| *a == round(x)),
                "{name}"
            );
        }
        checked += 1;
    }
    assert_eq!(checked, w.len());
}

/// The documented engine-name -> state-dict-name rule, restated independently here.
fn mapping_name(engine: &str) -> String {
    let parts: Vec<&str> = engine.split('.').collect();
    let rest = |i: usize| {
        if parts.len() > i {
            format!(".{}", parts[i..].join("."))
        } else {
            String::new()
        }
    };
    match parts[0] {
        "agent" | "map" | "fusion" | "merge" if parts[2] == "norm" => {
            format!("{}_stage.{}.norms{}", parts[0], parts[1], rest(3))
        }
        "agent" | "map" | "fusion" | "merge" => {
            let (s, r, d) = {
                let k: Vec<&str> = parts[2].split("__").collect();
                (k[0], k[1], k[2])
            };
            format!(
                "{}_stage.{}.conv.convs.<{s}___{r}___{d}>{}",
                parts[0],
                parts[1],
                rest(3)
            )
        }
        "anchor" => format!("anchor_convs{}", rest(1)),
        _ => engine.to_string(),
    }
}

#[test]
fn engine_views_equal_the_checkpoint_values() {
    for name in GOLDEN {
        let cfg = config(name);
        let pt = golden(&format!("{name}.pt"));
        let sd = read_pt(&pt, &Limits::default()).unwrap().tensors;
        let w = Weights::from_bytes(&golden(&format!("{name}.tgw"))).unwrap();
        check_views(&w, &sd, |x| x, &cfg);
        for (dtype, round) in [
            (
                Dtype::F16,
                (|x| f16::from_f32(x).to_f32()) as fn(f32) -> f32,
            ),
            (Dtype::Bf16, |x| bf16::from_f32(x).to_f32()),
        ] {
            let w = Weights::from_bytes(&run(&pt, &cfg, dtype).unwrap()).unwrap();
            assert!((0..w.len()).all(|i| w.stored_dtype(i) == dtype));
            check_views(&w, &sd, round, &cfg);
        }
    }
    // The safetensors checkpoint, read by the safetensors crate, against our .pt-derived weight file.
    let cfg = config("golden_mixed");
    let sd = read_safetensors(&golden("golden_mixed.safetensors"), &Limits::default())
        .unwrap()
        .tensors;
    check_views(
        &Weights::from_bytes(&golden("golden_mixed.tgw")).unwrap(),
        &sd,
        |x| x,
        &cfg,
    );
}

#[test]
fn state_dict_mismatches_are_all_listed_in_one_error() {
    let cfg = config("golden_hg");
    let mut ck = read_pt(&golden("golden_hg.pt"), &Limits::default()).unwrap();
    let removed = "fusion_stage.1.norms.m.weight".to_string();
    ck.tensors.remove(&removed).unwrap();
    let extra = ck.tensors["time_table"].clone();
    ck.tensors.insert("extra.weight".into(), extra);
    ck.tensors.get_mut("heads.rb.0.traj.0.bias").unwrap().shape = vec![3, 3];
    let e = mapping::build_engine_tensors(&cfg, &ck, &mut |_, _| {}).unwrap_err();
    assert_eq!(e.missing, vec![(removed, vec![8])]);
    assert_eq!(e.unexpected, vec!["extra.weight".to_string()]);
    assert_eq!(
        e.misshaped,
        vec![("heads.rb.0.traj.0.bias".to_string(), vec![8], vec![3, 3])]
    );
    let msg = e.to_string();
    assert!(
        msg.contains("1 missing, 1 unexpected, 1 misshaped"),
        "{msg}"
    );
}

#[test]
fn a_checkpoint_for_another_config_is_rejected() {
    // golden_mixed.pt against golden_hg's config: every tensor is wrong.
    let e = run(&golden("golden_mixed.pt"), &config("golden_hg"), Dtype::F32).unwrap_err();
    assert!(matches!(e, ConvertError::Mapping(_)), "{e}");
    // The safetensors twin records its config; a different --config is caught before mapping.
    let mut other = config("golden_mixed");
    other.config.graph.crop_m = 100.0;
    let e = run(&golden("golden_mixed.safetensors"), &other, Dtype::F32).unwrap_err();
    assert!(matches!(e, ConvertError::ConfigDiffers { .. }), "{e}");
}

#[test]
fn f16_overflow_is_an_error_not_an_infinity() {
    let cfg = config("golden_mixed");
    let mut ck = read_pt(&golden("golden_mixed.pt"), &Limits::default()).unwrap();
    if let Values::F32(v) = &mut ck
        .tensors
        .get_mut("heads.nrb.1.score.2.bias")
        .unwrap()
        .values
    {
        v[0] = 1e6;
    }
    let tensors = mapping::build_engine_tensors(&cfg, &ck, &mut |_, _| {}).unwrap();
    let e = trajgraph::weights::encode_weight_file(&cfg, &tensors, Dtype::F16).unwrap_err();
    assert!(e.to_string().contains("heads.nrb.1.score.2.b"), "{e}");
    assert!(trajgraph::weights::encode_weight_file(&cfg, &tensors, Dtype::Bf16).is_ok());
}

fn bin() -> &'static str {
    env!("CARGO_BIN_EXE_trajgraph")
}

#[test]
fn command_line_convert_and_inspect() {
    let dir = std::env::temp_dir().join(format!("trajgraph-convert-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let out = dir.join("m.tgw");
    let cfg = root().join("tools/reference/configs/golden_full.json");
    let status = Command::new(bin())
        .args(["convert"])
        .arg(root().join("weights/golden/golden_full.pt"))
        .arg("--config")
        .arg(&cfg)
        .arg("-o")
        .arg(&out)
        .args(["--dtype", "bf16"])
        .output()
        .unwrap();
    assert!(
        status.status.success(),
        "{}",
        String::from_utf8_lossy(&status.stderr)
    );
    let w = Weights::open(&out).unwrap();
    assert_eq!(w.stored_dtype(0), Dtype::Bf16);
    let inspect = Command::new(bin())
        .arg("inspect")
        .arg(&out)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&inspect.stdout);
    assert!(inspect.status.success());
    for needle in [
        "config golden_full",
        "node_embed.rb.0.wt",
        "bf16",
        "checksum (CRC-64/XZ)",
        "valid: yes",
    ] {
        assert!(
            text.contains(needle),
            "inspect output lacks {needle:?}:\n{text}"
        );
    }
    // A corrupted file: inspect reports it and fails.
    let mut bytes = std::fs::read(&out).unwrap();
    let n = bytes.len();
    bytes[n / 2] ^= 0x10;
    let bad = dir.join("bad.tgw");
    std::fs::write(&bad, &bytes).unwrap();
    let inspect = Command::new(bin())
        .arg("inspect")
        .arg(&bad)
        .output()
        .unwrap();
    assert!(!inspect.status.success());
    assert!(String::from_utf8_lossy(&inspect.stdout).contains("checksum mismatch"));
    // A failed conversion leaves an existing output untouched and no temporary file behind.
    let before = std::fs::read(&out).unwrap();
    let fail = Command::new(bin())
        .arg("convert")
        .arg(root().join("weights/golden/golden_mixed.pt"))
        .arg("--config")
        .arg(&cfg)
        .arg("-o")
        .arg(&out)
        .output()
        .unwrap();
    assert!(!fail.status.success());
    assert_eq!(std::fs::read(&out).unwrap(), before);
    let names: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(names.len(), 2, "{names:?}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A checkpoint as other training code saves it: the state dict nested under "state_dict" beside an epoch and an
/// optimizer state, every name under DataParallel's "module." (tools/tests/data/golden_hg.nested.pt, made from
/// weights/golden/golden_hg.pt with torch.save).
#[test]
fn nested_and_prefixed_checkpoints_convert_with_a_key_map() {
    use trajgraph_tools::convert::KeyMap;
    let ck = std::fs::read(root().join("tools/tests/data/golden_hg.nested.pt")).unwrap();
    let cfg = config("golden_hg");
    let with = |keys: &KeyMap| {
        convert(
            &ck,
            &cfg,
            Dtype::F32,
            &Limits::default(),
            keys,
            &mut |_, _| {},
        )
    };
    // Without the prefix stripped every name is unexpected, and the error says what to do.
    let e = with(&KeyMap::default()).unwrap_err().to_string();
    assert!(
        e.contains("unexpected module.") && e.contains("--strip-prefix module."),
        "{e}"
    );
    let strip = KeyMap {
        strip_prefixes: vec!["model.".into(), "module.".into()],
        ..KeyMap::default()
    };
    assert!(
        with(&strip).unwrap() == golden("golden_hg.tgw"),
        "the nested checkpoint converts to another weight file than golden_hg.pt"
    );
    // A rename whose source is missing is a typo, not silently nothing.
    let mut typo = strip.clone();
    typo.renames.insert("no.such.tensor".into(), "x".into());
    let e = with(&typo).unwrap_err().to_string();
    assert!(e.contains("\"no.such.tensor\""), "{e}");
    // Two names onto one are refused, naming both.
    let mut clash = strip.clone();
    clash.renames.insert(
        "time_table".into(),
        "agent_stage.0.conv.convs.<nrb___pre___nrb>.lin_msg.bias".into(),
    );
    let e = with(&clash).unwrap_err().to_string();
    assert!(e.contains("both become"), "{e}");
}

/// `trajgraph convert --strip-prefix --rename` on the command line, and `inspect` of a checkpoint.
#[test]
fn convert_and_inspect_take_foreign_checkpoints_on_the_command_line() {
    let dir = std::env::temp_dir().join(format!("trajgraph-keys-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let nested = root().join("tools/tests/data/golden_hg.nested.pt");
    let out = dir.join("w.tgw");
    let s = Command::new(env!("CARGO_BIN_EXE_trajgraph"))
        .arg("convert")
        .arg(&nested)
        .arg("--config")
        .arg(root().join("tools/reference/configs/golden_hg.json"))
        .args(["--strip-prefix", "module.", "-o"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(s.status.success(), "{}", String::from_utf8_lossy(&s.stderr));
    assert!(std::fs::read(&out).unwrap() == golden("golden_hg.tgw"));
    let s = Command::new(env!("CARGO_BIN_EXE_trajgraph"))
        .args(["inspect", "--json"])
        .arg(&nested)
        .output()
        .unwrap();
    assert!(s.status.success(), "{}", String::from_utf8_lossy(&s.stderr));
    let v: serde_json::Value = serde_json::from_slice(&s.stdout).unwrap();
    assert_eq!(v["kind"], "checkpoint");
    let names: Vec<&str> = v["tensor_table"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t["name"].as_str().unwrap())
        .collect();
    assert!(names.iter().all(|n| n.starts_with("module.")), "{names:?}");
    std::fs::remove_dir_all(&dir).unwrap();
}
