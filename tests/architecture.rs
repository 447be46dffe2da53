//! Import direction inside the runtime's module directories (docs/architecture.md): no module of `src/map` or
//! `src/scene` refers to a sibling that refers back to it, and `src/map` refers to nothing of `scene`, `graph`,
//! the engine or the predictor. Read from the source text (`super::NAME` and `crate::DIR::NAME` outside
//! comments), so a new circle fails here rather than in review.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

fn src() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("src")
}

/// The code of a file without its `//` comments (doc comments included).
fn code(path: &Path) -> String {
    std::fs::read_to_string(path)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
        .lines()
        .map(|l| l.find("//").map_or(l, |i| &l[..i]))
        .collect::<Vec<_>>()
        .join("\n")
}

/// Every file under `src/`, recursively.
fn runtime_files() -> Vec<PathBuf> {
    let (mut files, mut dirs) = (Vec::new(), vec![src()]);
    while let Some(d) = dirs.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                dirs.push(p);
            } else {
                files.push(p);
            }
        }
    }
    files
}

/// Identifiers that follow `prefix` in `text`.
fn names_after<'a>(text: &'a str, prefix: &str) -> BTreeSet<&'a str> {
    let mut out = BTreeSet::new();
    let mut rest = text;
    while let Some(i) = rest.find(prefix) {
        let after = &rest[i + prefix.len()..];
        let end = after
            .find(|c: char| !(c.is_ascii_alphanumeric() || c == '_'))
            .unwrap_or(after.len());
        out.insert(&after[..end]);
        rest = &after[end..];
    }
    out
}

/// For every module file of `dir` (not mod.rs): the sibling modules it refers to.
fn sibling_refs(dir: &str) -> BTreeMap<String, BTreeSet<String>> {
    let d = src().join(dir);
    let modules: BTreeSet<String> = std::fs::read_dir(&d)
        .unwrap()
        .filter_map(|e| {
            let p = e.unwrap().path();
            let stem = p.file_stem()?.to_str()?.to_string();
            (p.extension()? == "rs" && stem != "mod").then_some(stem)
        })
        .collect();
    modules
        .iter()
        .map(|m| {
            let text = code(&d.join(format!("{m}.rs")));
            let refs = names_after(&text, "super::")
                .into_iter()
                .chain(names_after(&text, &format!("crate::{dir}::")))
                .filter(|n| modules.contains(*n) && *n != m.as_str())
                .map(str::to_string)
                .collect();
            (m.clone(), refs)
        })
        .collect()
}

#[test]
fn no_module_of_map_or_scene_imports_one_that_imports_it_back() {
    let mut circles = Vec::new();
    for dir in ["map", "scene"] {
        let refs = sibling_refs(dir);
        assert!(refs.len() > 5, "{dir}: found only {} modules", refs.len());
        for (a, to) in &refs {
            for b in to {
                if a < b && refs[b].contains(a) {
                    circles.push(format!("{dir}/{a}.rs <-> {dir}/{b}.rs"));
                }
            }
        }
    }
    assert!(circles.is_empty(), "import circles: {circles:?}");
}

#[test]
fn the_map_modules_do_not_reach_up() {
    let d = src().join("map");
    for e in std::fs::read_dir(&d).unwrap() {
        let p = e.unwrap().path();
        let text = code(&p);
        for up in [
            "crate::scene",
            "crate::graph",
            "crate::engine",
            "crate::predictor",
        ] {
            assert!(!text.contains(up), "{} refers to {up}", p.display());
        }
    }
}

#[test]
fn the_scanner_sees_references() {
    // Guards the test itself: a known reference is found, and a commented one is not.
    assert!(sibling_refs("scene")["builder"].contains("node"));
    assert!(names_after(&code(&src().join("map/raster.rs")), "super::").contains("grid"));
    assert!(!names_after("let x = 1; ", "super::").contains("grid"));
}

/// The runtime crate holds what a vehicle links: the development code (procedural maps, map dumps, the traffic
/// simulator, track files, random graphs and weights, metrics) lives in the tools crate, and the runtime's
/// `[dependencies]` do not reach back into it (only its tests and benches do, as a dev-dependency).
#[test]
fn development_code_stays_out_of_the_runtime() {
    let mut found = Vec::new();
    for p in runtime_files() {
        let stem = p.file_stem().and_then(|s| s.to_str()).unwrap_or("");
        let dev = [
            "synth",
            "dump",
            "simulate",
            "tracks",
            "synthetic",
            "eval",
            "rng",
        ];
        if dev.contains(&stem) {
            found.push(p.display().to_string());
        }
        if p.extension().is_some_and(|x| x == "rs") && code(&p).contains("trajgraph_tools") {
            found.push(format!("{} uses trajgraph_tools", p.display()));
        }
    }
    assert!(
        found.is_empty(),
        "development code in the runtime: {found:?}"
    );
    let manifest =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("Cargo.toml")).unwrap();
    let deps = manifest
        .split("\n[dependencies]\n")
        .nth(1)
        .and_then(|s| s.split("\n[").next())
        .expect("a [dependencies] table");
    assert!(!deps.contains("trajgraph-tools"), "{deps}");
}

/// Issue 38 item 10: a Rust crate that depends on `trajgraph` compiled the 44 MB static library and the shared
/// library too, because `[lib]` listed them. The C libraries are built on request (`cargo rustc --crate-type`,
/// examples/c/Makefile); `[lib]` is an rlib only.
#[test]
fn a_rust_dependent_compiles_no_c_library() {
    let manifest =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("Cargo.toml")).unwrap();
    let lib = manifest
        .split("\n[")
        .find(|s| s.starts_with("lib]"))
        .expect("a [lib] section");
    let types: Vec<&str> = lib
        .lines()
        .filter(|l| l.trim_start().starts_with("crate-type"))
        .collect();
    assert_eq!(types, ["crate-type = [\"rlib\"]"], "{lib}");
}

/// Issue 42: the same forecast bits on every CPU and workstation. The runtime's floating-point functions beyond
/// the IEEE basic operations (sin, cos, atan2, hypot, exp, ...) come from the `libm` crate, one pure-Rust
/// implementation everywhere, never from `f64::sin` and friends, which call the platform's C library (glibc's
/// results differ by version and ISA in the last bit). `sqrt`, `abs`, `floor` and the like are exact IEEE
/// operations and stay.
#[test]
fn the_runtime_uses_no_platform_math_library() {
    const PLATFORM: [&str; 22] = [
        "sin", "cos", "sin_cos", "tan", "asin", "acos", "atan", "atan2", "sinh", "cosh", "tanh",
        "asinh", "acosh", "atanh", "exp", "exp2", "exp_m1", "ln", "log", "ln_1p", "hypot", "powf",
    ];
    let mut found = Vec::new();
    for p in runtime_files() {
        if p.extension().is_none_or(|x| x != "rs") {
            continue;
        }
        for (n, line) in code(&p).lines().enumerate() {
            for f in PLATFORM {
                // A method call `.NAME(`; `libm::NAME(` is a path, not a method.
                if line.contains(&format!(".{f}(")) {
                    found.push(format!("{}:{}: .{f}(", p.display(), n + 1));
                }
            }
        }
    }
    assert!(
        found.is_empty(),
        "platform math in the runtime (use libm::NAME): {found:#?}"
    );
}

/// The scanner above sees a method call.
#[test]
fn the_math_scanner_sees_a_call() {
    let dir = std::env::temp_dir().join(format!("tg-arch-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let f = dir.join("x.rs");
    std::fs::write(&f, "let y = x.atan2(z); // .sin( in a comment\n").unwrap();
    let text = code(&f);
    assert!(text.contains(".atan2(") && !text.contains(".sin("));
    std::fs::remove_dir_all(&dir).unwrap();
}
