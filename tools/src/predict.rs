//! `trajgraph predict` (one frame, a picture and JSON; or a whole track file frame by frame with latencies) and
//! `trajgraph eval` (metrics of MODEL.md section 8 against a constant-velocity baseline).

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use trajgraph::engine::{capacity_for, graph_input, Engine};
use trajgraph::eval::{mode_order, sample_metrics, DrivableMask, SampleMetrics, Summary};
use trajgraph::graph::Graph;
use trajgraph::map::compiled::CompiledMap;
use trajgraph::map::geometry::P2;
use trajgraph::scene::tracks::{frame, Tracks};
use trajgraph::scene::AgentState;
use trajgraph::tensorfile::write_atomic;
use trajgraph::timing::Stats;
use trajgraph::weights::Weights;
use trajgraph_core::model::Capacity;
use trajgraph_core::schema::NodeType;
use trajgraph_tools::render::{draw_map, map_svg, Canvas, Rgb, View};

use crate::scenecmd::builder_for_tracks;

/// One agent's prediction in the map frame.
pub struct AgentForecast {
    pub id: i64,
    pub rb: bool,
    /// Observed positions of the history window, oldest first.
    pub history: Vec<P2>,
    /// Modes by probability, descending: (probability, path).
    pub modes: Vec<(f64, Vec<P2>)>,
    /// Anchor paths (rb agents), in mode order of the model.
    pub anchors: Vec<Vec<P2>>,
}

/// Mode `m` of agent `i` (K modes, F steps) of an engine output, in the map frame (scene + `origin`).
fn mode_path(
    p: &trajgraph::engine::AgentPrediction<'_>,
    i: usize,
    m: usize,
    k: usize,
    f: usize,
    origin: [f64; 2],
) -> Vec<P2> {
    let base = (i * k + m) * f * 2;
    (0..f)
        .map(|s| {
            [
                f64::from(p.traj[base + 2 * s]) + origin[0],
                f64::from(p.traj[base + 2 * s + 1]) + origin[1],
            ]
        })
        .collect()
}

/// Forecasts of every agent of a graph from the engine's last output.
fn forecasts(g: &Graph, engine: &Engine, k: usize, f: usize) -> Vec<AgentForecast> {
    let o = g.origin.unwrap_or([0.0, 0.0]);
    let pred = engine.prediction();
    let mut out = Vec::new();
    let mut order = Vec::new();
    for (t, p) in [(NodeType::Rb, &pred.rb), (NodeType::Nrb, &pred.nrb)] {
        let a = g.agents(t);
        for i in 0..a.num_agents() {
            let history: Vec<P2> =
                a.x.iter()
                    .zip(&a.agent)
                    .filter(|(_, &ag)| ag as usize == i)
                    .map(|(x, _)| [f64::from(x[0]) + o[0], f64::from(x[1]) + o[1]])
                    .collect();
            let prob: Vec<f64> = p.prob[i * k..(i + 1) * k]
                .iter()
                .map(|&v| f64::from(v))
                .collect();
            mode_order(&prob, &mut order);
            let modes = order
                .iter()
                .map(|&m| (prob[m], mode_path(p, i, m, k, f, o)))
                .collect();
            let mut anchors = Vec::new();
            if let (NodeType::Rb, Some(an)) = (t, &g.anchors) {
                for m in 0..k {
                    if an.mask[i * k + m] == 1 {
                        let (lo, hi) = (an.ptr[i * k + m] as usize, an.ptr[i * k + m + 1] as usize);
                        anchors.push(
                            an.xy[lo..hi]
                                .iter()
                                .map(|q| [f64::from(q[0]) + o[0], f64::from(q[1]) + o[1]])
                                .collect(),
                        );
                    }
                }
            }
            out.push(AgentForecast {
                id: a.track_id[i],
                rb: t == NodeType::Rb,
                history,
                modes,
                anchors,
            });
        }
    }
    out
}

pub struct PredictArgs<'a> {
    pub map: CompiledMap,
    pub weights: &'a Path,
    pub tracks: &'a Path,
    pub at_ms: Option<i64>,
    pub json: Option<PathBuf>,
    pub png: Option<PathBuf>,
    pub svg: Option<PathBuf>,
    pub stream: bool,
}

pub fn cmd_predict(a: PredictArgs<'_>) -> Result<()> {
    let weights =
        Weights::open(a.weights).with_context(|| format!("loading {}", a.weights.display()))?;
    let cfg = weights.config_file().clone();
    let model = cfg.config;
    let tracks = Tracks::read_list(&a.tracks.to_string_lossy())
        .with_context(|| format!("reading {}", a.tracks.display()))?;
    let ts = tracks.timestamps();
    if ts.is_empty() {
        bail!("{}: no rows", a.tracks.display());
    }
    let (k, f) = (model.num_modes as usize, model.future_steps as usize);
    let span = i64::from(model.history_steps) * (f64::from(model.step_s) * 1000.0) as i64 + 1000;
    if a.stream {
        let mut b = builder_for_tracks(a.map, &cfg, &tracks, (ts[0], ts[ts.len() - 1]))?;
        let mut engine = Engine::new(weights, b.capacity()).context("setting up the engine")?;
        let mut states: Vec<AgentState> = Vec::new();
        let (mut build, mut fwd, mut total) = (Vec::new(), Vec::new(), Vec::new());
        for &t in &ts {
            tracks.states_at(t, &mut states);
            let t0 = Instant::now();
            b.push(&frame(t, &states))
                .with_context(|| format!("frame at {t} ms"))?;
            let g = match b.build() {
                Ok(g) => g,
                Err(trajgraph::scene::SceneError::NoAgents { .. }) => continue,
                Err(e) => return Err(e).with_context(|| format!("building the graph at {t} ms")),
            };
            let t1 = Instant::now();
            engine
                .forward(&graph_input(g, &model))
                .with_context(|| format!("forward pass at {t} ms"))?;
            let t2 = Instant::now();
            build.push((t1 - t0).as_secs_f64());
            fwd.push((t2 - t1).as_secs_f64());
            total.push((t2 - t0).as_secs_f64());
        }
        let n = total.len();
        let line = |name: &str, v: &mut Vec<f64>| {
            let s = Stats::of(v);
            format!(
                "{name:<14} p50 {:8.2} ms   p99 {:8.2} ms   max {:8.2} ms",
                s.median * 1e3,
                s.p99 * 1e3,
                s.max * 1e3
            )
        };
        println!(
            "{}: {n} frames streamed ({} ms to {} ms), model {}",
            a.tracks.display(),
            ts[0],
            ts[ts.len() - 1],
            cfg.name
        );
        println!("{}", line("graph build", &mut build));
        println!("{}", line("forward", &mut fwd));
        println!("{}", line("frame total", &mut total));
        return Ok(());
    }
    let at = match a.at_ms {
        Some(t) => t,
        None => bail!("--at TIMESTAMP_MS is needed (or --stream)"),
    };
    if ts.binary_search(&at).is_err() {
        let near = ts.iter().min_by_key(|&&t| (t - at).abs()).copied();
        bail!("no frame at {at} ms in the tracks (nearest: {near:?} ms)");
    }
    let mut b = builder_for_tracks(a.map, &cfg, &tracks, (at - span, at))?;
    let mut states: Vec<AgentState> = Vec::new();
    for &t in ts.iter().filter(|&&t| t <= at && t >= at - span) {
        tracks.states_at(t, &mut states);
        b.push(&frame(t, &states))
            .with_context(|| format!("frame at {t} ms"))?;
    }
    let t0 = Instant::now();
    let g = b
        .build()
        .with_context(|| format!("building the graph at {at} ms"))?
        .clone();
    let t1 = Instant::now();
    let mut engine = Engine::new(weights, b.capacity()).context("setting up the engine")?;
    let t2 = Instant::now();
    engine
        .forward(&graph_input(&g, &model))
        .context("forward pass")?;
    let t3 = Instant::now();
    let fc = forecasts(&g, &engine, k, f);
    println!(
        "{} at {at} ms, model {}: {} rb and {} nrb agents, {} map nodes; graph build {:.1} ms, forward {:.1} ms (engine set-up {:.1} ms)",
        a.tracks.display(),
        cfg.name,
        g.rb.num_agents(),
        g.nrb.num_agents(),
        g.m.len(),
        (t1 - t0).as_secs_f64() * 1e3,
        (t3 - t2).as_secs_f64() * 1e3,
        (t2 - t1).as_secs_f64() * 1e3
    );
    for af in fc.iter().take(8) {
        let (p, path) = &af.modes[0];
        let end = path.last().copied().unwrap_or([0.0, 0.0]);
        let now = af.history.last().copied().unwrap_or([0.0, 0.0]);
        println!(
            "  {:>4} {:<3} at ({:7.1}, {:7.1}): top mode p = {:.2}, in 6 s at ({:7.1}, {:7.1}), {:5.1} m away; {} anchors",
            af.id,
            if af.rb { "rb" } else { "nrb" },
            now[0],
            now[1],
            p,
            end[0],
            end[1],
            (end[0] - now[0]).hypot(end[1] - now[1]),
            af.anchors.len()
        );
    }
    if fc.len() > 8 {
        println!("  ... and {} more agents", fc.len() - 8);
    }
    let box_ = scene_box(&fc);
    if let Some(p) = &a.json {
        write_atomic(p, forecast_json(&fc, at).as_bytes())
            .with_context(|| format!("writing {}", p.display()))?;
        println!("wrote {}", p.display());
    }
    if let Some(p) = &a.png {
        write_atomic(p, &forecast_png(b.map(), &fc, box_, 1400))
            .with_context(|| format!("writing {}", p.display()))?;
        println!("wrote {}", p.display());
    }
    if let Some(p) = &a.svg {
        write_atomic(p, forecast_svg(b.map(), &fc, box_).as_bytes())
            .with_context(|| format!("writing {}", p.display()))?;
        println!("wrote {}", p.display());
    }
    Ok(())
}

/// The area worth drawing: every agent's history and most likely mode, plus a margin.
fn scene_box(fc: &[AgentForecast]) -> [f64; 4] {
    let pts: Vec<P2> = fc
        .iter()
        .flat_map(|a| {
            a.history
                .iter()
                .chain(a.modes.iter().flat_map(|m| m.1.iter()))
                .copied()
        })
        .collect();
    if pts.is_empty() {
        return [0.0, 0.0, 1.0, 1.0];
    }
    let b = trajgraph::map::geometry::bbox(&pts);
    [b[0] - 10.0, b[1] - 10.0, b[2] + 10.0, b[3] + 10.0]
}

fn forecast_json(fc: &[AgentForecast], at: i64) -> String {
    let line = |l: &[P2]| {
        format!(
            "[{}]",
            l.iter()
                .map(|p| format!("[{:.3},{:.3}]", p[0], p[1]))
                .collect::<Vec<_>>()
                .join(",")
        )
    };
    let mut s = format!("{{\"timestamp_ms\":{at},\"agents\":[");
    for (i, a) in fc.iter().enumerate() {
        let modes: Vec<String> = a
            .modes
            .iter()
            .map(|(p, l)| format!("{{\"probability\":{p:.6},\"path\":{}}}", line(l)))
            .collect();
        let anchors: Vec<String> = a.anchors.iter().map(|l| line(l)).collect();
        let _ = write!(
            s,
            "{}{{\"id\":{},\"type\":\"{}\",\"history\":{},\"modes\":[{}],\"anchors\":[{}]}}",
            if i > 0 { "," } else { "" },
            a.id,
            if a.rb { "rb" } else { "nrb" },
            line(&a.history),
            modes.join(","),
            anchors.join(",")
        );
    }
    s.push_str("]}\n");
    s
}

const RB_COLOR: Rgb = [30, 70, 200];
const NRB_COLOR: Rgb = [230, 110, 10];
const PRED_COLOR: Rgb = [200, 20, 60];
const ANCHOR_COLOR: Rgb = [40, 150, 60];

/// A mode's colour: the prediction colour faded towards white as its probability falls.
fn shade(p: f64) -> (Rgb, f64) {
    let a = (0.15 + 0.85 * p.clamp(0.0, 1.0).sqrt()).min(1.0);
    let c = PRED_COLOR.map(|v| (f64::from(v) * a + 255.0 * (1.0 - a)).round() as u8);
    (c, a)
}

pub fn forecast_png(map: &CompiledMap, fc: &[AgentForecast], b: [f64; 4], width: usize) -> Vec<u8> {
    let view = View::fit(b, width, 0.0);
    let mut cv = Canvas::new(view.w, view.h, [245, 245, 240]);
    draw_map(&mut cv, map, &view);
    let px = |l: &[P2]| -> Vec<[f64; 2]> { l.iter().map(|&p| view.px(p)).collect() };
    for a in fc {
        for an in &a.anchors {
            cv.line(&px(an), 1.2, ANCHOR_COLOR, Some(5.0));
        }
    }
    for a in fc {
        let now = *a.history.last().unwrap_or(&[0.0, 0.0]);
        // Least likely first, so the likely ones are on top.
        for (p, path) in a.modes.iter().rev() {
            let mut l = vec![now];
            l.extend_from_slice(path);
            let (c, _) = shade(*p);
            cv.line(&px(&l), 1.0 + 2.5 * p.clamp(0.0, 1.0), c, None);
            cv.dot(view.px(*path.last().unwrap_or(&now)), 1.5 + 2.0 * p, c);
        }
    }
    for a in fc {
        let c = if a.rb { RB_COLOR } else { NRB_COLOR };
        cv.line(&px(&a.history), 2.0, c, None);
        for p in &a.history {
            cv.dot(view.px(*p), 1.8, c);
        }
        cv.dot(view.px(*a.history.last().unwrap_or(&[0.0, 0.0])), 4.0, c);
    }
    cv.png()
}

pub fn forecast_svg(map: &CompiledMap, fc: &[AgentForecast], b: [f64; 4]) -> String {
    let mut s = map_svg(map, b);
    let tail = "</g>\n</svg>\n";
    if s.ends_with(tail) {
        s.truncate(s.len() - tail.len());
    }
    let pts = |l: &[P2]| {
        l.iter()
            .map(|q| format!("{:.2},{:.2}", q[0], q[1]))
            .collect::<Vec<_>>()
            .join(" ")
    };
    let rgb = |c: Rgb| format!("rgb({},{},{})", c[0], c[1], c[2]);
    for a in fc {
        for an in &a.anchors {
            let _ = writeln!(s, "<polyline points='{}' fill='none' stroke='{}' stroke-width='0.3' stroke-dasharray='1.5 1'/>", pts(an), rgb(ANCHOR_COLOR));
        }
    }
    for a in fc {
        let now = *a.history.last().unwrap_or(&[0.0, 0.0]);
        for (p, path) in a.modes.iter().rev() {
            let mut l = vec![now];
            l.extend_from_slice(path);
            let (c, op) = shade(*p);
            let _ = writeln!(s, "<polyline points='{}' fill='none' stroke='{}' stroke-opacity='{op:.2}' stroke-width='{:.2}'><title>agent {} p={p:.3}</title></polyline>", pts(&l), rgb(c), 0.3 + 0.7 * p, a.id);
        }
    }
    for a in fc {
        let c = if a.rb { RB_COLOR } else { NRB_COLOR };
        let now = *a.history.last().unwrap_or(&[0.0, 0.0]);
        let _ = writeln!(
            s,
            "<polyline points='{}' fill='none' stroke='{}' stroke-width='0.6'/>",
            pts(&a.history),
            rgb(c)
        );
        let _ = writeln!(
            s,
            "<circle cx='{:.2}' cy='{:.2}' r='1' fill='{}'><title>agent {} ({})</title></circle>",
            now[0],
            now[1],
            rgb(c),
            a.id,
            if a.rb { "rb" } else { "nrb" }
        );
    }
    s.push_str(tail);
    s
}

// ---------------------------------------------------------------------------------------------------------------
// eval

/// Where the samples come from.
pub enum EvalInput<'a> {
    /// Built here from track files (every `every_ms`), with each weight file's own configuration; one drivable
    /// mask per track file.
    Tracks {
        map: &'a CompiledMap,
        tracks: &'a [PathBuf],
        every_ms: i64,
        masks: Vec<DrivableMask>,
    },
    /// Sample directories of `trajgraph dataset build` (built for one configuration), each with its drivable mask.
    Samples {
        dirs: &'a [PathBuf],
        masks: Vec<DrivableMask>,
    },
}

pub const KS: [usize; 3] = [1, 5, 10];
const MISS_M: f64 = 2.0;

/// Per agent of one sample: which model, the sample, agent type and track id, the mode order and the metrics.
struct Row {
    model: usize,
    sample: usize,
    rb: bool,
    id: i64,
    order: Vec<usize>,
    m: SampleMetrics,
}

fn samples_from_dir(dir: &Path, cfg: &trajgraph_core::config::ModelConfig) -> Result<Vec<Graph>> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("reading {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("sample-") && n.ends_with(".safetensors"))
        })
        .collect();
    files.sort();
    if files.is_empty() {
        bail!("{}: no sample-*.safetensors", dir.display());
    }
    files
        .iter()
        .map(|f| Graph::read(f, cfg).with_context(|| format!("reading {}", f.display())))
        .collect()
}

fn samples_from_tracks(
    map: &CompiledMap,
    cfg: &trajgraph::config::ConfigFile,
    tracks_path: &Path,
    every_ms: i64,
) -> Result<Vec<Graph>> {
    let tracks = Tracks::read_list(&tracks_path.to_string_lossy())
        .with_context(|| format!("reading {}", tracks_path.display()))?;
    let times = crate::dataset::sample_times(&tracks, &cfg.config, every_ms);
    if times.is_empty() {
        bail!(
            "{}: too short for one sample (2 s history + 6 s future)",
            tracks_path.display()
        );
    }
    let wanted: Vec<(usize, i64)> = times.into_iter().enumerate().collect();
    let mut out = Vec::new();
    crate::dataset::build_samples(map.clone(), cfg, &tracks, &wanted, |_, _, g| {
        out.push(g);
        Ok(())
    })
    .with_context(|| format!("{}", tracks_path.display()))?;
    Ok(out)
}

/// `cap` grown to hold `g`.
fn max_capacity(
    mut cap: Capacity,
    g: &Graph,
    cfg: &trajgraph_core::config::ModelConfig,
) -> Capacity {
    let c = capacity_for(g, cfg);
    for i in 0..2 {
        cap.agents[i] = cap.agents[i].max(c.agents[i]);
    }
    cap.map_nodes = cap.map_nodes.max(c.map_nodes);
    for (e, ce) in cap.edges.iter_mut().zip(c.edges) {
        *e = (*e).max(ce);
    }
    cap
}

/// Agents of a graph with a complete horizon: (type, index, ground truth in the map frame).
fn targets(g: &Graph, f: usize) -> Vec<(NodeType, usize, Vec<P2>)> {
    let o = g.origin.unwrap_or([0.0, 0.0]);
    let mut out = Vec::new();
    for t in [NodeType::Rb, NodeType::Nrb] {
        let a = g.agents(t);
        let Some((xy, mask)) = &a.gt else { continue };
        for i in 0..a.num_agents() {
            if mask[i * f..(i + 1) * f].iter().all(|&m| m == 1) {
                out.push((
                    t,
                    i,
                    xy[i * f..(i + 1) * f]
                        .iter()
                        .map(|p| [f64::from(p[0]) + o[0], f64::from(p[1]) + o[1]])
                        .collect(),
                ));
            }
        }
    }
    out
}

pub struct EvalArgs<'a> {
    pub input: EvalInput<'a>,
    pub weights: &'a [PathBuf],
    pub json: bool,
    pub details: Option<PathBuf>,
}

pub fn cmd_eval(a: EvalArgs<'_>) -> Result<String> {
    if a.weights.is_empty() {
        bail!("eval needs at least one --weights file");
    }
    let mut names = vec!["constant velocity".to_string()];
    let mut rows: Vec<Row> = Vec::new();
    let mut n_samples = 0;
    for (wi, wpath) in a.weights.iter().enumerate() {
        let weights =
            Weights::open(wpath).with_context(|| format!("loading {}", wpath.display()))?;
        let cfg = weights.config_file().clone();
        let model = cfg.config;
        let (k, f) = (model.num_modes as usize, model.future_steps as usize);
        // Every sample with the index of its mask.
        let mut graphs: Vec<(Graph, usize)> = Vec::new();
        match &a.input {
            EvalInput::Tracks {
                map,
                tracks,
                every_ms,
                ..
            } => {
                for (ti, t) in tracks.iter().enumerate() {
                    graphs.extend(
                        samples_from_tracks(map, &cfg, t, *every_ms)?
                            .into_iter()
                            .map(|g| (g, ti)),
                    );
                }
            }
            EvalInput::Samples { dirs, .. } => {
                for (di, d) in dirs.iter().enumerate() {
                    graphs.extend(samples_from_dir(d, &model)?.into_iter().map(|g| (g, di)));
                }
            }
        }
        let masks: Vec<&DrivableMask> = match &a.input {
            EvalInput::Tracks { masks, .. } | EvalInput::Samples { masks, .. } => {
                masks.iter().collect()
            }
        };
        n_samples = graphs.len();
        let cap = graphs
            .iter()
            .fold(Capacity::uniform([1, 1], 1, 0), |c, (g, _)| {
                max_capacity(c, g, &model)
            });
        let mut engine = Engine::new(weights, cap).context("setting up the engine")?;
        names.push(format!(
            "{} ({})",
            cfg.name,
            wpath
                .file_name()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default()
        ));
        let mut order = Vec::new();
        for (si, (g, gi)) in graphs.iter().enumerate() {
            let mask = masks.get(*gi).copied();
            let tg = targets(g, f);
            if tg.is_empty() {
                continue;
            }
            engine
                .forward(&graph_input(g, &model))
                .with_context(|| format!("forward pass on sample {si}"))?;
            let pred = engine.prediction();
            let o = g.origin.unwrap_or([0.0, 0.0]);
            for (t, i, gt) in &tg {
                let p = if *t == NodeType::Rb {
                    &pred.rb
                } else {
                    &pred.nrb
                };
                let prob: Vec<f64> = p.prob[i * k..(i + 1) * k]
                    .iter()
                    .map(|&v| f64::from(v))
                    .collect();
                let modes: Vec<Vec<P2>> = (0..k).map(|m| mode_path(p, *i, m, k, f, o)).collect();
                mode_order(&prob, &mut order);
                let m = sample_metrics(&modes, &prob, gt, &KS, mask, MISS_M);
                let rb = *t == NodeType::Rb;
                let id = g.agents(*t).track_id[*i];
                rows.push(Row {
                    model: wi + 1,
                    sample: si,
                    rb,
                    id,
                    order: order.clone(),
                    m,
                });
                if wi == 0 {
                    // Constant velocity from the current node (position and finite-difference velocity).
                    let ag = g.agents(*t);
                    let x = ag.x[ag.cur[*i] as usize];
                    let step = f64::from(model.step_s);
                    let path: Vec<P2> = (1..=f)
                        .map(|s| {
                            [
                                f64::from(x[0]) + o[0] + f64::from(x[2]) * s as f64 * step,
                                f64::from(x[1]) + o[1] + f64::from(x[3]) * s as f64 * step,
                            ]
                        })
                        .collect();
                    let m = sample_metrics(&[path], &[1.0], gt, &KS, mask, MISS_M);
                    rows.push(Row {
                        model: 0,
                        sample: si,
                        rb,
                        id,
                        order: vec![0],
                        m,
                    });
                }
            }
        }
    }
    if let Some(p) = &a.details {
        let mut s = String::from("[\n");
        for (i, r) in rows.iter().enumerate() {
            let v = |x: &[f64]| {
                x.iter()
                    .map(|v| format!("{v:.6}"))
                    .collect::<Vec<_>>()
                    .join(",")
            };
            let _ = writeln!(
                s,
                "  {{\"model\":{},\"sample\":{},\"type\":\"{}\",\"id\":{},\"order\":[{}],\"ade\":[{}],\"fde\":[{}],\"miss\":[{}],\"orr\":{}}}{}",
                r.model,
                r.sample,
                if r.rb { "rb" } else { "nrb" },
                r.id,
                r.order.iter().map(|o| o.to_string()).collect::<Vec<_>>().join(","),
                v(&r.m.ade),
                v(&r.m.fde),
                v(&r.m.miss),
                r.m.orr.map_or("null".to_string(), |o| format!("{o:.6}")),
                if i + 1 < rows.len() { "," } else { "" }
            );
        }
        s.push_str("]\n");
        write_atomic(p, s.as_bytes()).with_context(|| format!("writing {}", p.display()))?;
    }
    // Summaries: per model, all agents and split rb / nrb.
    let mut table = Vec::new();
    for (mi, name) in names.iter().enumerate() {
        for (split, keep) in [("all", None), ("rb", Some(true)), ("nrb", Some(false))] {
            let items: Vec<SampleMetrics> = rows
                .iter()
                .filter(|r| r.model == mi && keep.is_none_or(|k| r.rb == k))
                .map(|r| r.m.clone())
                .collect();
            table.push((name.clone(), split, Summary::of(&items, KS.len())));
        }
    }
    Ok(if a.json {
        eval_json(&table, n_samples)
    } else {
        eval_text(&table, n_samples)
    })
}

fn eval_text(table: &[(String, &str, Summary)], n_samples: usize) -> String {
    let mut s = format!("{n_samples} samples; metrics of MODEL.md section 8 (nuScenes devkit semantics), k = 1, 5, 10\n");
    let _ = writeln!(
        s,
        "{:<34} {:>5} {:>6} | {:>7} {:>7} {:>7} | {:>7} {:>7} {:>7} | {:>5} {:>5} {:>5} | {:>5}",
        "model",
        "split",
        "agents",
        "ADE1",
        "ADE5",
        "ADE10",
        "FDE1",
        "FDE5",
        "FDE10",
        "MR1",
        "MR5",
        "MR10",
        "ORR"
    );
    for (name, split, m) in table {
        if m.samples == 0 {
            continue;
        }
        let orr = m.orr.map_or("-".to_string(), |o| format!("{o:.3}"));
        let _ = writeln!(
            s,
            "{:<34} {:>5} {:>6} | {:>7.3} {:>7.3} {:>7.3} | {:>7.3} {:>7.3} {:>7.3} | {:>5.3} {:>5.3} {:>5.3} | {:>5}",
            name, split, m.samples, m.ade[0], m.ade[1], m.ade[2], m.fde[0], m.fde[1], m.fde[2], m.miss[0], m.miss[1], m.miss[2], orr
        );
    }
    s
}

fn eval_json(table: &[(String, &str, Summary)], n_samples: usize) -> String {
    let num = |v: f64| {
        if v.is_finite() {
            format!("{v:.6}")
        } else {
            "null".to_string()
        }
    };
    let ks = |v: &[f64]| {
        format!(
            "{{{}}}",
            KS.iter()
                .zip(v)
                .map(|(k, x)| format!("\"{k}\":{}", num(*x)))
                .collect::<Vec<_>>()
                .join(",")
        )
    };
    let rows: Vec<String> = table
        .iter()
        .map(|(name, split, m)| {
            format!(
                "{{\"model\":{:?},\"split\":\"{split}\",\"agents\":{},\"minADE\":{},\"minFDE\":{},\"MR\":{},\"ORR\":{}}}",
                name,
                m.samples,
                ks(&m.ade),
                ks(&m.fde),
                ks(&m.miss),
                m.orr.map_or("null".to_string(), num)
            )
        })
        .collect();
    format!(
        "{{\"samples\":{n_samples},\"rows\":[\n  {}\n]}}\n",
        rows.join(",\n  ")
    )
}

/// The drivable mask of a sample directory (`drivable.safetensors` of `dataset build`).
pub fn read_mask(path: &Path) -> Result<DrivableMask> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let f = trajgraph::tensorfile::TensorFile::parse(&bytes)
        .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    let meta = f.metadata();
    let num = |k: &str| -> Result<f64> {
        meta.get(k)
            .and_then(|v| v.parse().ok())
            .with_context(|| format!("{}: metadata {k}", path.display()))
    };
    let (x0, y0) = (num("x0")?, num("y0")?);
    let (shape, data) = f
        .u8("drivable", &[None, None])
        .map_err(|e| anyhow::anyhow!("{}: tensor drivable: {e:?}", path.display()))?;
    DrivableMask::from_packed(x0, y0, shape[0], shape[1] * 8, &data)
        .map_err(|e| anyhow::anyhow!("{}: drivable mask: {e}", path.display()))
}
