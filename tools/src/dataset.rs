//! `trajgraph dataset build`: training and evaluation samples from a track file and a map. One sample per
//! sampling time (every `--every-ms`, default the model step, 0.5 s) with the full history window before it
//! (2 s) and the full horizon after it (6 s); the graph is built by the engine's own graph builder from the frames
//! streamed in order (exactly as in the car), and the ground truth of every agent is attached (`t.gt_xy`,
//! `t.gt_mask`). Sample `j` belongs to shard `j mod N`, so `--shard i/N` on N machines covers every sample once.
//!
//! Output directory: `sample-JJJJJJ.safetensors` (graph interchange files with metadata `sample`,
//! `timestamp_ms`, `tracks`, `map`), `shard-I-of-N.json` (the shard's sample list), and with shard 0 the
//! drivable mask of the samples' area (`drivable.safetensors`, for the reference's off-road rate).

use std::path::Path;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use trajgraph::config::ConfigFile;
use trajgraph::graph::Graph;
use trajgraph::map::compiled::CompiledMap;
use trajgraph::scene::AgentState;
use trajgraph::tensorfile::write_atomic;
use trajgraph_tools::tracks::{frame, TrackIndex, Tracks};

use crate::scenecmd::{attach_ground_truth, builder_for_tracks};

/// Sampling times of a track file: every `every_ms` from the first frame with a full history window to the last
/// with a full horizon.
pub fn sample_times(
    tracks: &Tracks,
    cfg: &trajgraph_core::config::ModelConfig,
    every_ms: i64,
) -> Vec<i64> {
    let ts = tracks.timestamps();
    let (Some(&first), Some(&last)) = (ts.first(), ts.last()) else {
        return Vec::new();
    };
    let step = (f64::from(cfg.step_s) * 1000.0).round() as i64;
    let hist = i64::from(cfg.history_steps.saturating_sub(1)) * step;
    let fut = i64::from(cfg.future_steps) * step;
    ts.iter()
        .copied()
        .filter(|&t| t - first >= hist && t + fut <= last && (t - first - hist) % every_ms == 0)
        .collect()
}

pub fn parse_shard(s: &str) -> Result<(usize, usize)> {
    let (i, n) = s.split_once('/').context("--shard wants I/N, e.g. 0/4")?;
    let (i, n): (usize, usize) = (
        i.trim().parse().context("--shard I")?,
        n.trim().parse().context("--shard N")?,
    );
    if n == 0 || i >= n {
        bail!("--shard {i}/{n}: N must be positive and I in 0..N");
    }
    Ok((i, n))
}

#[allow(clippy::too_many_arguments)]
pub fn cmd_build(
    map: CompiledMap,
    map_path: &Path,
    map_name: &str,
    config: &Path,
    tracks_path: &Path,
    out: &Path,
    shard: (usize, usize),
    every_ms: i64,
    max_agents: usize,
    quiet: bool,
    force: bool,
) -> Result<()> {
    let t0 = Instant::now();
    let cfg = crate::inputs::load_config(config)?;
    let tracks = Tracks::read_list(&tracks_path.to_string_lossy())
        .with_context(|| format!("reading {}", tracks_path.display()))?;
    crate::mapcmd::check_tracks_on_map(&map, map_path, &tracks, tracks_path)?;
    if every_ms <= 0 {
        bail!("--every-ms must be positive");
    }
    let times = sample_times(&tracks, &cfg.config, every_ms);
    if times.is_empty() {
        bail!(
            "{}: too short for one sample ({} s of history and {} s of future are needed)",
            tracks_path.display(),
            f64::from(cfg.config.history_steps - 1) * f64::from(cfg.config.step_s),
            f64::from(cfg.config.future_steps) * f64::from(cfg.config.step_s)
        );
    }
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    prepare_output(out, shard, force)?;
    let mine: Vec<(usize, i64)> = times
        .iter()
        .copied()
        .enumerate()
        .filter(|(j, _)| j % shard.1 == shard.0)
        .collect();
    if shard.0 == 0 {
        write_drivable(&map, &tracks, &out.join("drivable.safetensors"))?;
    }
    let tracks_name = tracks_path
        .file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let mut manifest = Vec::with_capacity(mine.len());
    let mut agents = [0usize; 2];
    let setup_s = t0.elapsed().as_secs_f64();
    let bar = crate::progress::bar(mine.len() as u64, "samples", quiet);
    let build_s = build_samples(map, &cfg, &tracks, &mine, max_agents, |j, t, mut g| {
        g.metadata.insert("sample".into(), j.to_string());
        g.metadata.insert("timestamp_ms".into(), t.to_string());
        g.metadata.insert("tracks".into(), tracks_name.clone());
        g.metadata.insert("map".into(), map_name.to_string());
        crate::inputs::stamp_model(&mut g, &cfg);
        let name = format!("sample-{j:06}.safetensors");
        g.write(&out.join(&name), &cfg.config)
            .with_context(|| format!("writing {}", out.join(&name).display()))?;
        agents[0] += g.rb.num_agents();
        agents[1] += g.nrb.num_agents();
        manifest.push(serde_json::json!({
            "file": name,
            "sample": j,
            "timestamp_ms": t,
            "rb": g.rb.num_agents(),
            "nrb": g.nrb.num_agents(),
        }));
        bar.inc(1);
        Ok(())
    })
    .with_context(|| format!("{}", tracks_path.display()))?;
    bar.finish_and_clear();
    let mpath = out.join(format!("shard-{}-of-{}.json", shard.0, shard.1));
    let text = format!("{:#}\n", serde_json::Value::Array(manifest));
    write_atomic(&mpath, text.as_bytes())
        .with_context(|| format!("writing {}", mpath.display()))?;
    outln!(
        "{}: shard {}/{}: {} of {} samples ({} rb and {} nrb agents), set-up {:.1} s, graph build {:.1} ms per sample, {:.1} s in all; manifest {}",
        out.display(),
        shard.0,
        shard.1,
        mine.len(),
        times.len(),
        agents[0],
        agents[1],
        setup_s,
        build_s * 1e3 / mine.len().max(1) as f64,
        t0.elapsed().as_secs_f64(),
        mpath.display()
    );
    Ok(())
}

/// `shard-I-of-N.json` as (I, N).
fn manifest_shard(name: &str) -> Option<(usize, usize)> {
    let rest = name.strip_prefix("shard-")?.strip_suffix(".json")?;
    let (i, n) = rest.split_once("-of-")?;
    Some((i.parse().ok()?, n.parse().ok()?))
}

/// `sample-JJJJJJ.safetensors` as J.
fn sample_index(name: &str) -> Option<usize> {
    name.strip_prefix("sample-")?
        .strip_suffix(".safetensors")?
        .parse()
        .ok()
}

/// An output directory takes a build only when no earlier build's files would mix with it: this shard's
/// manifest or samples, or any file of a build with another shard count. Rebuilding into a used directory once
/// overwrote samples 0-15 and left the rest, and evaluation read all of them. `force` removes the files in the
/// way (this shard's, or every sample, manifest and mask of a build with another count) first.
fn prepare_output(out: &Path, shard: (usize, usize), force: bool) -> Result<()> {
    let mut in_the_way = Vec::new();
    let mut other_count = None;
    for e in std::fs::read_dir(out).with_context(|| format!("reading {}", out.display()))? {
        let e = e.with_context(|| format!("reading {}", out.display()))?;
        let name = e.file_name().to_string_lossy().into_owned();
        if let Some((i, n)) = manifest_shard(&name) {
            if n != shard.1 {
                other_count = Some(n);
            } else if i == shard.0 {
                in_the_way.push(e.path());
            }
        } else if let Some(j) = sample_index(&name) {
            if j % shard.1 == shard.0 {
                in_the_way.push(e.path());
            }
        }
    }
    if let Some(n) = other_count {
        if !force {
            bail!(
                "{}: holds a build with {n} shards; this one has {} (use another directory, or --force to clear it)",
                out.display(),
                shard.1
            );
        }
        in_the_way.clear();
        for e in std::fs::read_dir(out).with_context(|| format!("reading {}", out.display()))? {
            let e = e.with_context(|| format!("reading {}", out.display()))?;
            let name = e.file_name().to_string_lossy().into_owned();
            if manifest_shard(&name).is_some()
                || sample_index(&name).is_some()
                || name == "drivable.safetensors"
            {
                in_the_way.push(e.path());
            }
        }
    } else if !in_the_way.is_empty() && !force {
        bail!(
            "{}: holds shard {}/{} of an earlier build ({} files); use another directory, or --force to replace them",
            out.display(),
            shard.0,
            shard.1,
            in_the_way.len()
        );
    }
    for p in &in_the_way {
        std::fs::remove_file(p).with_context(|| format!("removing {}", p.display()))?;
    }
    Ok(())
}

/// The samples a `dataset build` directory lists: the files named by its manifests (`shard-I-of-N.json`, one
/// shard count), in sample order, and how many of the N shards are there. Sample files no manifest lists
/// (left by something else) are not read.
pub fn listed_samples(dir: &Path) -> Result<(Vec<std::path::PathBuf>, usize, usize)> {
    let mut shards = Vec::new();
    for e in std::fs::read_dir(dir).with_context(|| format!("reading {}", dir.display()))? {
        let e = e.with_context(|| format!("reading {}", dir.display()))?;
        if let Some(s) = manifest_shard(&e.file_name().to_string_lossy()) {
            shards.push((s, e.path()));
        }
    }
    shards.sort();
    let Some(&((_, n), _)) = shards.first() else {
        bail!(
            "{}: no shard-I-of-N.json manifest: not a `trajgraph dataset build` directory",
            dir.display()
        );
    };
    if let Some(((_, m), _)) = shards.iter().find(|((_, m), _)| *m != n) {
        bail!(
            "{}: manifests of {n} and of {m} shards: two builds mixed (rebuild with --force)",
            dir.display()
        );
    }
    let mut files = Vec::new();
    for (_, path) in &shards {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        let list: Vec<serde_json::Value> =
            serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
        for item in list {
            let (Some(file), Some(j)) = (item["file"].as_str(), item["sample"].as_u64()) else {
                bail!(
                    "{}: an entry without file and sample: {item}",
                    path.display()
                );
            };
            if std::path::Path::new(file).file_name() != Some(std::ffi::OsStr::new(file)) {
                bail!(
                    "{}: {file:?} is not a file name in the directory",
                    path.display()
                );
            }
            files.push((j, dir.join(file)));
        }
    }
    files.sort();
    Ok((files.into_iter().map(|(_, f)| f).collect(), shards.len(), n))
}

/// Streams every frame of `tracks` up to the last wanted sample through a graph builder sized for them (as the
/// car would) and hands `each` the graph, with ground truth attached, at every wanted `(sample index, time)`
/// (ascending). What `dataset build` writes and `eval --tracks` evaluates. Returns the seconds spent in building.
pub fn build_samples(
    map: CompiledMap,
    cfg: &ConfigFile,
    tracks: &Tracks,
    wanted: &[(usize, i64)],
    max_agents: usize,
    mut each: impl FnMut(usize, i64, Graph) -> Result<()>,
) -> Result<f64> {
    let ts = tracks.timestamps();
    let (Some(&from), Some(&(_, to))) = (ts.first(), wanted.last()) else {
        return Ok(0.0);
    };
    let mut b = builder_for_tracks(map, cfg, tracks, (from, to), max_agents)?;
    let index = TrackIndex::new(tracks);
    let mut states: Vec<AgentState> = Vec::new();
    let mut next = 0;
    let mut build_s = 0.0;
    for &t in ts.iter().filter(|&&t| t <= to) {
        tracks.states_at(t, &mut states);
        b.push(&frame(t, &states))
            .with_context(|| format!("frame at {t} ms"))?;
        if next >= wanted.len() || wanted[next].1 != t {
            continue;
        }
        let j = wanted[next].0;
        next += 1;
        let tb = Instant::now();
        let mut g = b
            .build()
            .with_context(|| format!("building the graph at {t} ms"))?
            .clone();
        build_s += tb.elapsed().as_secs_f64();
        attach_ground_truth(&mut g, tracks, &index, t, &cfg.config);
        each(j, t, g)?;
    }
    Ok(build_s)
}

/// A model configuration from a JSON file, or the one a weight file (.tgw) carries.
/// The drivable mask of the area of `tracks` (bounding box + 60 m), see [`write_drivable`].
pub fn drivable_mask(
    map: &CompiledMap,
    tracks: &Tracks,
) -> Result<trajgraph_tools::eval::DrivableMask> {
    let bb = tracks.bbox(i64::MIN, i64::MAX).context("no rows")?;
    trajgraph_tools::eval::DrivableMask::build(
        map,
        [bb[0] - 60.0, bb[1] - 60.0, bb[2] + 60.0, bb[3] + 60.0],
    )
    .map_err(|e| anyhow::anyhow!("drivable mask of the tracks' area: {e}"))
}

/// The drivable layer (docs/model.md D15) at 10 px/m over the samples' area (tracks' bounding box + 60 m), as the
/// nuScenes devkit indexes its mask: pixel (row, col) covers map x in [col/10, (col+1)/10) m and y likewise,
/// offset by (`x0`, `y0`), multiples of 0.1 m. Tensor `drivable` U8 [rows, cols / 8]: one bit per pixel, most
/// significant bit first; metadata `x0`, `y0`, `res_m`.
fn write_drivable(map: &CompiledMap, tracks: &Tracks, path: &Path) -> Result<()> {
    let mask = drivable_mask(map, tracks)?;
    let mut w = trajgraph::tensorfile::TensorFileWriter::new();
    w.metadata("x0", &format!("{}", mask.x0))
        .metadata("y0", &format!("{}", mask.y0))
        .metadata("res_m", "0.1");
    w.u8("drivable", &[mask.rows, mask.cols / 8], mask.packed());
    w.write(path)
        .with_context(|| format!("writing {}", path.display()))
}
