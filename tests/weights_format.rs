//! The `.tgw` weight format: every load path, and a malformed-file corpus generated here (docs/reliability.md items
//! 1 and 10): truncation at every header byte, bad lengths, overlapping and out-of-range offsets, overflowing
//! shapes, misalignment, duplicate names, trailing bytes, NaN/Inf weights, a flipped bit anywhere, a file for
//! another architecture. Each must be a typed error; none may panic.

use std::path::PathBuf;

use trajgraph::config::ConfigFile;
use trajgraph::weights::{encode_weight_file, EngineTensor, LockStatus, Weights, WeightsError};
use trajgraph_core::format::{
    config_record, crc64::crc64, ArchMismatch, Dtype, EntryProblem, FormatError, CONFIG_RECORD_LEN,
    ENTRY_LEN, PREAMBLE_LEN,
};
use trajgraph_core::manifest;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn config(name: &str) -> ConfigFile {
    ConfigFile::load(&root().join(format!("tools/reference/configs/{name}.json"))).unwrap()
}

fn golden_tgw(name: &str) -> Vec<u8> {
    std::fs::read(root().join(format!("weights/golden/{name}.tgw"))).unwrap()
}

/// A deterministic weight file for `cfg`, values from a small LCG.
fn synthetic(cfg: &ConfigFile, dtype: Dtype) -> Vec<u8> {
    let mut state = 0x2545_F491_4F6C_DD1Du64;
    let mut tensors = Vec::new();
    manifest::visit::<()>(&cfg.config, &mut |spec| {
        let n = spec.shape.numel().unwrap() as usize;
        let values = (0..n)
            .map(|_| {
                state = state
                    .wrapping_mul(6_364_136_223_846_793_005)
                    .wrapping_add(1_442_695_040_888_963_407);
                ((state >> 40) as f32 / (1u64 << 24) as f32) - 0.5
            })
            .collect();
        tensors.push(EngineTensor {
            name: spec.name.as_str().to_string(),
            shape: spec.shape.dims().to_vec(),
            values,
        });
        Ok(())
    })
    .unwrap();
    encode_weight_file(cfg, &tensors, dtype).unwrap()
}

/// The smallest configuration: hidden 2, one mode, one dilation, no anchors or map AE, no message-passing layers.
fn tiny() -> ConfigFile {
    let mut v: serde_json::Value = serde_json::from_str(&config("golden_hg").json).unwrap();
    v["hidden"] = 2.into();
    v["gat_heads"] = 1.into();
    v["num_modes"] = 1.into();
    v["map_dilations"] = 1.into();
    v["layers"] = serde_json::json!({"agent": 0, "map": 0, "fusion": 1, "merge": 0});
    v["time_table_len"] = 5.into();
    ConfigFile::parse(&v.to_string()).unwrap()
}

fn reseal(b: &mut [u8]) {
    let n = b.len();
    let crc = crc64(&b[..n - 8]);
    b[n - 8..].copy_from_slice(&crc.to_le_bytes());
}

fn format_err(b: &[u8]) -> FormatError {
    match Weights::from_bytes(b) {
        Err(WeightsError::Format(e)) => e,
        Err(other) => panic!("expected a format error, got {other}"),
        Ok(_) => panic!("malformed file accepted"),
    }
}

fn u64_at(b: &[u8], o: usize) -> u64 {
    u64::from_le_bytes(b[o..o + 8].try_into().unwrap())
}

fn entry_at(i: usize) -> usize {
    PREAMBLE_LEN + CONFIG_RECORD_LEN + i * ENTRY_LEN
}

#[test]
fn golden_weight_files_load_by_every_path() {
    for name in ["golden_full", "golden_hg", "golden_mixed"] {
        let path = root().join(format!("weights/golden/{name}.tgw"));
        let opened = Weights::open(&path).unwrap();
        // SAFETY: test fixtures are not modified while the test runs.
        let mut mapped = unsafe { Weights::map(&path) }.unwrap();
        let from_bytes = Weights::from_bytes(&std::fs::read(&path).unwrap()).unwrap();
        assert_eq!(opened.len(), manifest::num_tensors(opened.config()));
        for i in 0..opened.len() {
            assert_eq!(opened.tensor_at(i).data, mapped.tensor_at(i).data);
            assert_eq!(opened.tensor_at(i).data, from_bytes.tensor_at(i).data);
        }
        assert_eq!(opened.config_file().name, name);
        assert_eq!(opened.checksum(), mapped.checksum());
        let t = opened.tensor("time_table").unwrap();
        assert_eq!(
            t.shape.dims(),
            &[opened.config().history_steps, opened.config().hidden]
        );
        match mapped.lock() {
            LockStatus::Locked => {}
            LockStatus::Failed(e) => {
                eprintln!("mlock not permitted here ({e}); weights stay usable")
            }
            LockStatus::NotRequested => unreachable!(),
        }
    }
}

#[test]
fn truncation_at_every_header_byte_and_trailing_bytes() {
    let good = golden_tgw("golden_mixed");
    let data_offset = u64_at(&good, 24) as usize;
    for cut in 0..=data_offset {
        let e = format_err(&good[..cut]);
        assert!(
            matches!(
                e,
                FormatError::TooShort { .. }
                    | FormatError::LengthMismatch { .. }
                    | FormatError::BadMagic
            ),
            "cut {cut}: {e}"
        );
    }
    let mut longer = good.clone();
    longer.push(0);
    assert!(matches!(
        format_err(&longer),
        FormatError::LengthMismatch { .. }
    ));
    // Trailing bytes hidden by a consistent file length and checksum: the data length no longer adds up.
    let mut longer = good.clone();
    longer.extend_from_slice(&[0; 8]);
    let n = longer.len() as u64;
    longer[16..24].copy_from_slice(&n.to_le_bytes());
    reseal(&mut longer);
    assert_eq!(
        format_err(&longer),
        FormatError::BadHeader { field: "data_len" }
    );
}

#[test]
fn every_single_bit_flip_is_detected() {
    let good = synthetic(&tiny(), Dtype::F32);
    Weights::from_bytes(&good).unwrap();
    // Exhaustive in release builds (CI); every 13th bit in debug builds to keep `cargo test` quick.
    let step = if cfg!(debug_assertions) { 13 } else { 1 };
    let mut flips = 0;
    let mut buf = good.clone();
    for bit in (0..good.len() * 8).step_by(step) {
        buf[bit / 8] ^= 1 << (bit % 8);
        let e = format_err(&buf);
        assert!(
            matches!(
                e,
                FormatError::ChecksumMismatch { .. }
                    | FormatError::LengthMismatch { .. }
                    | FormatError::BadMagic
                    | FormatError::UnsupportedVersion { .. }
                    | FormatError::TooShort { .. }
            ),
            "bit {bit}: {e}"
        );
        buf[bit / 8] ^= 1 << (bit % 8);
        flips += 1;
    }
    assert_eq!(buf, good);
    println!(
        "{flips} single-bit flips of a {}-byte weight file: all detected",
        good.len()
    );
}

fn mutate(base: &[u8], f: impl FnOnce(&mut Vec<u8>)) -> FormatError {
    let mut b = base.to_vec();
    f(&mut b);
    reseal(&mut b);
    format_err(&b)
}

fn put_u32(b: &mut [u8], o: usize, v: u32) {
    b[o..o + 4].copy_from_slice(&v.to_le_bytes());
}

fn put_u64(b: &mut [u8], o: usize, v: u64) {
    b[o..o + 8].copy_from_slice(&v.to_le_bytes());
}

#[test]
fn structural_corruption_gives_typed_errors() {
    let good = golden_tgw("golden_mixed");
    let entry_err = |e: FormatError| match e {
        FormatError::Entry { index, problem } => (index, problem),
        other => panic!("expected an entry error, got {other}"),
    };
    assert_eq!(mutate(&good, |b| b[0] = b'X'), FormatError::BadMagic);
    assert_eq!(
        mutate(&good, |b| put_u32(b, 8, 2)),
        FormatError::UnsupportedVersion { found: 2 }
    );
    assert_eq!(
        mutate(&good, |b| put_u32(b, 12, 1)),
        FormatError::BadHeader { field: "flags" }
    );
    assert_eq!(
        mutate(&good, |b| put_u32(b, 60, 1)),
        FormatError::BadHeader { field: "reserved" }
    );
    assert_eq!(
        mutate(&good, |b| put_u32(b, 40, u32::MAX)),
        FormatError::BadHeader {
            field: "tensor_count"
        }
    );
    assert_eq!(
        mutate(&good, |b| put_u32(b, 40, 5000)),
        FormatError::BadHeader {
            field: "header_len"
        }
    );
    assert_eq!(
        mutate(&good, |b| put_u32(b, 44, 1 << 30)),
        FormatError::BadHeader { field: "json_len" }
    );
    assert_eq!(
        mutate(&good, |b| put_u32(b, 56, u32::MAX)),
        FormatError::BadHeader {
            field: "header_len"
        }
    );
    let off = u64_at(&good, 24);
    assert_eq!(
        mutate(&good, |b| put_u64(b, 24, off + 4)),
        FormatError::BadHeader {
            field: "data_offset"
        }
    );
    assert_eq!(
        mutate(&good, |b| put_u64(b, 24, u64::MAX - 63)),
        FormatError::BadHeader {
            field: "data_offset"
        }
    );
    assert_eq!(
        mutate(&good, |b| put_u64(b, 32, 1)),
        FormatError::BadHeader { field: "data_len" }
    );

    let e1 = entry_at(1);
    let (i, p) = entry_err(mutate(&good, |b| {
        let v = u64_at(b, e1 + 24);
        put_u64(b, e1 + 24, v + 4)
    }));
    assert_eq!(
        (i, p),
        (
            1,
            EntryProblem::Misaligned {
                offset: u64_at(&good, e1 + 24) + 4
            }
        )
    );
    let (_, p) = entry_err(mutate(&good, |b| put_u64(b, e1 + 24, 1 << 40)));
    assert!(matches!(p, EntryProblem::OutOfBounds { .. }), "{p}");
    let (_, p) = entry_err(mutate(&good, |b| put_u64(b, e1 + 24, u64::MAX - 63)));
    assert!(matches!(p, EntryProblem::OutOfBounds { .. }), "{p}");
    let (i, p) = entry_err(mutate(&good, |b| put_u64(b, e1 + 24, 0)));
    assert_eq!(i, 1);
    assert!(matches!(p, EntryProblem::Overlap { offset: 0, .. }), "{p}");
    let (_, p) = entry_err(mutate(&good, |b| {
        b[e1 + 7] = 4;
        for d in 0..4 {
            put_u32(b, e1 + 8 + 4 * d, u32::MAX);
        }
    }));
    assert_eq!(p, EntryProblem::ShapeOverflow);
    let (_, p) = entry_err(mutate(&good, |b| {
        let v = u64_at(b, e1 + 32);
        put_u64(b, e1 + 32, v + 4)
    }));
    assert!(matches!(p, EntryProblem::SizeMismatch { .. }), "{p}");
    assert_eq!(
        entry_err(mutate(&good, |b| b[e1 + 6] = 7)).1,
        EntryProblem::BadDtype(7)
    );
    assert_eq!(
        entry_err(mutate(&good, |b| b[e1 + 7] = 0)).1,
        EntryProblem::BadRank(0)
    );
    assert_eq!(
        entry_err(mutate(&good, |b| b[e1 + 7] = 5)).1,
        EntryProblem::BadRank(5)
    );
    assert_eq!(
        entry_err(mutate(&good, |b| put_u64(b, e1 + 40, 1))).1,
        EntryProblem::ReservedNonZero
    );
    assert_eq!(
        entry_err(mutate(&good, |b| put_u32(b, e1, u32::MAX))).1,
        EntryProblem::NameOutOfBounds
    );
    assert_eq!(
        entry_err(mutate(&good, |b| b[e1 + 4..e1 + 6]
            .copy_from_slice(&0u16.to_le_bytes())))
        .1,
        EntryProblem::BadName
    );
    // Duplicate names: entry 2 points at entry 0's name.
    let e2 = entry_at(2);
    let e0 = entry_at(0);
    let e = mutate(&good, |b| {
        let (name0, len0) = (b[e0..e0 + 4].to_vec(), b[e0 + 4..e0 + 6].to_vec());
        b[e2..e2 + 4].copy_from_slice(&name0);
        b[e2 + 4..e2 + 6].copy_from_slice(&len0);
    });
    assert!(
        matches!(e, FormatError::DuplicateName { index: 2, .. }),
        "{e}"
    );
    // Padding before the data section.
    let header_end = PREAMBLE_LEN + u32::from_le_bytes(good[56..60].try_into().unwrap()) as usize;
    if header_end < off as usize {
        assert_eq!(
            mutate(&good, |b| b[header_end] = 1),
            FormatError::PaddingNonZero {
                offset: header_end as u64
            }
        );
    }
}

#[test]
fn non_finite_weights_are_rejected_in_every_dtype() {
    for (dtype, bad) in [
        (Dtype::F32, f32::NAN.to_le_bytes().to_vec()),
        (Dtype::F32, f32::NEG_INFINITY.to_le_bytes().to_vec()),
        (Dtype::F16, vec![0x00, 0x7C]),
        (Dtype::Bf16, vec![0xC0, 0x7F]),
    ] {
        let good = synthetic(&config("golden_mixed"), dtype);
        Weights::from_bytes(&good).unwrap();
        let e3 = entry_at(3);
        let start = u64_at(&good, 24) + u64_at(&good, e3 + 24);
        let e = mutate(&good, |b| {
            let s = start as usize + dtype.size();
            b[s..s + bad.len()].copy_from_slice(&bad);
        });
        match e {
            FormatError::NonFinite { tensor, element: 1 } => {
                assert_eq!(tensor.as_str(), "node_embed.rb.2.b")
            }
            other => panic!("{dtype:?}: {other}"),
        }
    }
}

/// Regression (hostile files): finite but huge weights (3e38) converted and loaded, and a forward pass then gave
/// 720 of 936 outputs non-finite. Writing them is refused; the forward pass's own check is in engine_inputs.rs.
#[test]
fn huge_finite_weights_are_refused_when_written() {
    let cfg = config("golden_hg");
    let mut tensors = Vec::new();
    manifest::visit::<()>(&cfg.config, &mut |spec| {
        let n = spec.shape.numel().unwrap() as usize;
        tensors.push(EngineTensor {
            name: spec.name.as_str().to_string(),
            shape: spec.shape.dims().to_vec(),
            values: vec![0.5; n],
        });
        Ok(())
    })
    .unwrap();
    encode_weight_file(&cfg, &tensors, Dtype::F32).unwrap();
    for (value, ok) in [(1e6f32, true), (-1e6, true), (1.5e6, false), (-3e38, false)] {
        tensors[3].values[1] = value;
        let r = encode_weight_file(&cfg, &tensors, Dtype::F32);
        assert_eq!(r.is_ok(), ok, "{value}");
        if let Err(e) = r {
            assert!(
                e.to_string().starts_with(&format!(
                    "tensor {}: element 1 = {value:e} exceeds the magnitude limit",
                    tensors[3].name
                )),
                "{e}"
            );
        }
    }
}

#[test]
fn files_for_another_architecture_are_rejected() {
    let good = golden_tgw("golden_mixed");
    // The record of another configuration: the stored fingerprint no longer matches.
    let hg = config("golden_hg");
    let e = mutate(&good, |b| {
        b[PREAMBLE_LEN..PREAMBLE_LEN + CONFIG_RECORD_LEN]
            .copy_from_slice(&config_record::encode(&hg.config))
    });
    assert!(
        matches!(
            e,
            FormatError::Architecture(ArchMismatch::Fingerprint { .. })
        ),
        "{e}"
    );
    // A consistent fingerprint for the other configuration: the tensor count differs.
    let e = mutate(&good, |b| {
        b[PREAMBLE_LEN..PREAMBLE_LEN + CONFIG_RECORD_LEN]
            .copy_from_slice(&config_record::encode(&hg.config));
        put_u64(b, 48, manifest::fingerprint(&hg.config));
    });
    assert!(
        matches!(e, FormatError::Architecture(ArchMismatch::Count { .. })),
        "{e}"
    );
    // A renamed tensor (same length).
    let names_start = entry_at(manifest::num_tensors(&config("golden_mixed").config));
    let e = mutate(&good, |b| b[names_start] = b'X');
    assert!(
        matches!(
            e,
            FormatError::Architecture(ArchMismatch::Name { index: 0, .. })
        ),
        "{e}"
    );
    // A transposed shape with the same byte count.
    let e0 = entry_at(0);
    let e = mutate(&good, |b| {
        let (d0, d1) = (b[e0 + 8..e0 + 12].to_vec(), b[e0 + 12..e0 + 16].to_vec());
        b[e0 + 8..e0 + 12].copy_from_slice(&d1);
        b[e0 + 12..e0 + 16].copy_from_slice(&d0);
    });
    assert!(
        matches!(
            e,
            FormatError::Architecture(ArchMismatch::Shape { index: 0, .. })
        ),
        "{e}"
    );
    // An invalid configuration record.
    let e = mutate(&good, |b| put_u32(b, PREAMBLE_LEN, 3));
    assert!(matches!(e, FormatError::Config(_)), "{e}");
    let e = mutate(&good, |b| b[PREAMBLE_LEN + 20] = 9);
    assert_eq!(e, FormatError::BadConfigRecord);
}

#[test]
fn stored_json_must_agree_with_the_record() {
    let good = golden_tgw("golden_mixed");
    let json_len = u32::from_le_bytes(good[44..48].try_into().unwrap()) as usize;
    let header_end = PREAMBLE_LEN + u32::from_le_bytes(good[56..60].try_into().unwrap()) as usize;
    let json_start = header_end - json_len;
    let text = std::str::from_utf8(&good[json_start..header_end]).unwrap();
    let pos = json_start + text.find("\"crop_m\": 190.0").unwrap() + "\"crop_m\": 1".len();
    let mut b = good.clone();
    b[pos] = b'8';
    reseal(&mut b);
    assert!(matches!(
        Weights::from_bytes(&b),
        Err(WeightsError::ConfigMismatch)
    ));
    let mut b = good.clone();
    b[json_start] = b'!';
    reseal(&mut b);
    assert!(matches!(
        Weights::from_bytes(&b),
        Err(WeightsError::ConfigJson(_))
    ));
    let mut b = good.clone();
    b[json_start] = 0xFF;
    reseal(&mut b);
    assert!(matches!(
        Weights::from_bytes(&b),
        Err(WeightsError::Format(FormatError::JsonNotUtf8))
    ));
}

#[test]
fn random_mutations_never_panic() {
    let good = golden_tgw("golden_hg");
    let mut state = 0x9E37_79B9_7F4A_7C15u64;
    let mut next = || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        state
    };
    let data_offset = u64_at(&good, 24) as usize;
    let (mut rejected, mut accepted) = (0, 0);
    let n = if cfg!(debug_assertions) { 300 } else { 3000 };
    for round in 0..n {
        let mut b = good.clone();
        for _ in 0..1 + next() % 4 {
            // Mostly the header, where the structure lives.
            let pos = if next() % 4 == 0 {
                next() as usize % b.len()
            } else {
                next() as usize % data_offset
            };
            b[pos] = next() as u8;
        }
        if round % 2 == 0 {
            reseal(&mut b);
        }
        match Weights::from_bytes(&b) {
            Ok(_) => accepted += 1,
            Err(e) => {
                assert!(!e.to_string().is_empty());
                rejected += 1;
            }
        }
    }
    println!("{n} random mutations: {rejected} rejected with typed errors, {accepted} harmless (e.g. JSON whitespace)");
    assert!(rejected > n * 9 / 10);
}
