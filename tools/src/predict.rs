//! `trajgraph predict` (one frame, a picture and JSON; or a whole track file frame by frame with latencies) and
//! `trajgraph eval` (metrics of docs/model.md section 8 against a constant-velocity baseline).

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use trajgraph::backend::Backend;
use trajgraph::engine::{capacity_for, graph_input, Engine};
use trajgraph::graph::Graph;
use trajgraph::map::compiled::CompiledMap;
use trajgraph::map::geometry::P2;
use trajgraph::predictor::{
    MemoryReport, Pose, Predictor, PredictorError, PredictorOptions, StageTimes,
};
use trajgraph::ranking::{expected_ade_order, RankScratch, Ranking};
use trajgraph::scene::AgentState;
use trajgraph::scene::SceneError;
use trajgraph::tensorfile::write_atomic;
use trajgraph::timing::Stats;
use trajgraph_core::model::Capacity;
use trajgraph_core::schema::NodeType;
use trajgraph_tools::eval::{mode_order, sample_metrics, DrivableMask, SampleMetrics, Summary};
use trajgraph_tools::render::{draw_map, map_svg, Canvas, Rgb, View};
use trajgraph_tools::tracks::{frame, Tracks};

/// One agent's prediction in the map frame, for pictures and JSON.
pub struct AgentForecast {
    pub id: i64,
    pub rb: bool,
    pub class: String,
    /// Observed positions of the history window, oldest first.
    pub history: Vec<P2>,
    /// Modes in the predictor's ranking (by default by probability, descending): (probability, path of (x, y,
    /// heading), anchor lanelet ids).
    pub modes: Vec<(f64, Vec<Pose>, Vec<i64>)>,
    /// Anchor paths (rb agents), in mode order of the model.
    pub anchors: Vec<Vec<P2>>,
}

/// The predictor's last forecasts, with each agent's history and anchor polylines from its last graph.
fn forecasts(p: &Predictor) -> Vec<AgentForecast> {
    let g = p.builder().graph();
    let o = g.origin.unwrap_or([0.0, 0.0]);
    let k = p.forecasts().num_modes();
    let scene = |q: &[f32; 2]| [f64::from(q[0]) + o[0], f64::from(q[1]) + o[1]];
    p.forecasts()
        .iter()
        .map(|a| {
            let t = a.kind();
            let nodes = g.agents(t);
            let j = nodes
                .track_id
                .iter()
                .position(|&id| id == a.track_id())
                .expect("forecast agents are the graph's");
            let history = nodes
                .x
                .iter()
                .zip(&nodes.agent)
                .filter(|(_, &ag)| ag as usize == j)
                .map(|(x, _)| scene(&[x[0], x[1]]))
                .collect();
            let mut anchors = Vec::new();
            if let (NodeType::Rb, Some(an)) = (t, &g.anchors) {
                for m in 0..k {
                    if an.mask[j * k + m] == 1 {
                        let (lo, hi) = (an.ptr[j * k + m] as usize, an.ptr[j * k + m + 1] as usize);
                        anchors.push(an.xy[lo..hi].iter().map(scene).collect());
                    }
                }
            }
            AgentForecast {
                id: a.track_id(),
                rb: t == NodeType::Rb,
                class: a.class().to_string(),
                history,
                modes: a
                    .modes()
                    .map(|m| {
                        (
                            f64::from(m.probability),
                            m.path.to_vec(),
                            m.anchor_lanelets.to_vec(),
                        )
                    })
                    .collect(),
                anchors,
            }
        })
        .collect()
}

pub struct PredictArgs<'a> {
    pub map: CompiledMap,
    pub weights: &'a Path,
    pub tracks: &'a Path,
    /// Further recordings to stream after `tracks` (with `stream`), the predictor reset before each.
    pub more_tracks: &'a [PathBuf],
    pub at_ms: Option<i64>,
    pub json: Option<PathBuf>,
    pub png: Option<PathBuf>,
    pub svg: Option<PathBuf>,
    pub stream: bool,
    /// Capacity per agent type (road-bound, non-road-bound); more are dropped by the predictor's policy.
    pub max_agents: usize,
    /// Seconds it took to open (or compile) the map.
    pub map_load_s: f64,
    /// The map's file, for messages.
    pub map_path: &'a Path,
    /// No progress bar.
    pub quiet: bool,
    /// The predictor's threads (1 or 2).
    pub threads: usize,
    /// The network's executor.
    pub backend: Backend,
    /// The order of each agent's modes.
    pub ranking: Ranking,
}

/// Latency of each stage over a stream, the first (cold) frame apart.
#[derive(Default)]
struct StreamStats {
    stages: [Vec<f64>; 6],
    total: Vec<f64>,
    cold: Option<f64>,
    nodes: usize,
    hits: usize,
    skipped: usize,
    /// Per warm frame, the multiply-adds of encode and forward ([`Predictor::work`]).
    macs: [Vec<u64>; 2],
    /// One core's measured FMA peak (GFLOP/s) of the engine's kernels; `None` where there is none to measure
    /// (portable kernels, the wgpu backend).
    peak_gflops: Option<f64>,
}

/// The stages whose matrix products [`StreamStats`] holds against the FMA peak, in [`StageTimes::NAMES`].
const FLOOR_STAGES: [&str; 2] = ["encode", "forward"];

/// The index of stage `name` in [`StageTimes::NAMES`] (and in [`StreamStats::stages`]).
fn stage_index(name: &str) -> usize {
    StageTimes::NAMES
        .iter()
        .position(|n| *n == name)
        .expect("a stage of StageTimes::NAMES")
}

/// One row of the work floor over a stream: the floor's distribution and how close the measured times come.
struct FloorRow {
    /// Multiply-adds per frame.
    macs: Stats,
    /// The same at the peak, in seconds per frame.
    floor: Stats,
    /// Per frame, floor / measured time: the median.
    efficiency_p50: f64,
}

impl StreamStats {
    fn add(&mut self, p: &Predictor) {
        let t = p.times();
        if self.cold.is_none() {
            self.cold = Some(t.total());
            return;
        }
        for (v, x) in self.stages.iter_mut().zip(t.values()) {
            v.push(x);
        }
        self.total.push(t.total());
        let w = p.work();
        self.macs[0].push(w.encode_macs);
        self.macs[1].push(w.forward_macs);
        self.nodes += p.cache_stats().nodes;
        self.hits += p.cache_stats().hits;
    }

    /// The work floor of each of [`FLOOR_STAGES`] and of both together (its third row): their matrix products'
    /// multiply-adds (2 flops each) at one core's FMA peak times `threads`, the cores the predictor computes on.
    /// `None` without a peak, or without counted work.
    fn floor(&self, threads: usize) -> Option<[FloorRow; 3]> {
        let peak = self.peak_gflops? * 1e9 * threads as f64;
        if self.macs[1].iter().all(|&m| m == 0) {
            return None;
        }
        let row = |macs: &dyn Fn(usize) -> u64, time: &dyn Fn(usize) -> f64| {
            let n = self.total.len();
            let mut m: Vec<f64> = (0..n).map(|i| macs(i) as f64).collect();
            let mut f: Vec<f64> = m.iter().map(|&x| 2.0 * x / peak).collect();
            let mut eff: Vec<f64> = (0..n)
                .filter(|&i| time(i) > 0.0 && macs(i) > 0)
                .map(|i| 2.0 * macs(i) as f64 / peak / time(i))
                .collect();
            FloorRow {
                macs: Stats::of(&mut m),
                floor: Stats::of(&mut f),
                efficiency_p50: Stats::of(&mut eff).median,
            }
        };
        let [e, f] = FLOOR_STAGES.map(stage_index);
        Some([
            row(&|i| self.macs[0][i], &|i| self.stages[e][i]),
            row(&|i| self.macs[1][i], &|i| self.stages[f][i]),
            row(&|i| self.macs[0][i] + self.macs[1][i], &|i| {
                self.stages[e][i] + self.stages[f][i]
            }),
        ])
    }

    fn text(&mut self, header: String, threads: usize) -> String {
        let mut s = header;
        let line = |name: &str, st: Stats| {
            format!(
                "  {name:<8} min {:8.2}  p50 {:8.2}  p99 {:8.2}  p99.9 {:8.2}  max {:8.2} ms\n",
                st.min * 1e3,
                st.median * 1e3,
                st.p99 * 1e3,
                st.p999 * 1e3,
                st.max * 1e3
            )
        };
        for (name, v) in StageTimes::NAMES.iter().zip(self.stages.iter_mut()) {
            s.push_str(&line(name, Stats::of(v)));
        }
        let total = Stats::of(&mut self.total);
        s.push_str(&line("total", total));
        let _ = writeln!(
            s,
            "  cold first frame {:.2} ms; max/p50 {:.2}; map latents reused for {:.0}% of agent nodes",
            self.cold.unwrap_or(0.0) * 1e3,
            total.max / total.median.max(1e-12),
            100.0 * self.hits as f64 / self.nodes.max(1) as f64
        );
        if let (Some(rows), Some(peak)) = (self.floor(threads), self.peak_gflops) {
            let _ = writeln!(
                s,
                "  work floor: each frame's matrix-product multiply-adds at {threads} x one core's measured FMA peak \
                 ({peak:.1} GFLOP/s); measured time against it, per frame (median):"
            );
            let names = [FLOOR_STAGES[0], FLOOR_STAGES[1], "both"];
            // A stage without products (encode, for a model without the map autoencoder) has no floor.
            for (name, r) in names.iter().zip(&rows).filter(|(_, r)| r.macs.max > 0.0) {
                let _ = writeln!(
                    s,
                    "  {name:<8} {:8.1} M MAC p50, {:8.1} p99; floor p50 {:7.2}  p99 {:7.2}  max {:7.2} ms; \
                     measured at {:5.1}% of peak",
                    r.macs.median / 1e6,
                    r.macs.p99 / 1e6,
                    r.floor.median * 1e3,
                    r.floor.p99 * 1e3,
                    r.floor.max * 1e3,
                    100.0 * r.efficiency_p50
                );
            }
        }
        s
    }

    fn json(&mut self, threads: usize, setup_s: f64, mem: &MemoryReport) -> serde_json::Value {
        let ms = |x: f64| (x * 1e6).round() / 1e3;
        let mut stages = serde_json::Map::new();
        for (name, v) in StageTimes::NAMES.iter().zip(self.stages.iter_mut()) {
            let st = Stats::of(v);
            stages.insert(
                name.to_string(),
                serde_json::json!({"p50_ms": ms(st.median), "p99_ms": ms(st.p99), "max_ms": ms(st.max)}),
            );
        }
        let t = Stats::of(&mut self.total);
        serde_json::json!({
            "frames": self.total.len(),
            "threads": threads,
            "stages": stages,
            "total": {"min_ms": ms(t.min), "p50_ms": ms(t.median), "p99_ms": ms(t.p99), "p999_ms": ms(t.p999), "max_ms": ms(t.max)},
            "cold_ms": ms(self.cold.unwrap_or(0.0)),
            "setup_ms": ms(setup_s),
            "skipped_frames": self.skipped,
            "latent_reuse": self.hits as f64 / self.nodes.max(1) as f64,
            "work": self.floor(threads).zip(self.peak_gflops).map(|(rows, peak)| {
                let row = |r: &FloorRow| serde_json::json!({
                    "macs_p50": r.macs.median, "macs_p99": r.macs.p99,
                    "floor_p50_ms": ms(r.floor.median), "floor_p99_ms": ms(r.floor.p99),
                    "floor_max_ms": ms(r.floor.max), "efficiency_p50": r.efficiency_p50,
                });
                serde_json::json!({"peak_gflops": peak, "encode": row(&rows[0]), "forward": row(&rows[1]),
                                   "encode_forward": row(&rows[2])})
            }),
            "memory_bytes": {"engine": mem.engine, "weights": mem.weights, "latents": mem.latents,
                             "anchor_table": mem.anchor_table, "forecasts": mem.forecasts, "total": mem.total()},
        })
    }
}

fn frame_of<'a>(
    tracks: &'a Tracks,
    t: i64,
    states: &'a mut Vec<AgentState<'a>>,
) -> trajgraph::scene::Frame<'a> {
    tracks.states_at(t, states);
    frame(t, states)
}

pub fn cmd_predict(a: PredictArgs<'_>) -> Result<()> {
    let t_w = Instant::now();
    let weights = crate::inputs::open_weights(a.weights)?;
    let weights_s = t_w.elapsed().as_secs_f64();
    let name = weights.config_file().name.clone();
    let model = *weights.config();
    let tracks = Tracks::read_list(&a.tracks.to_string_lossy())
        .with_context(|| format!("reading {}", a.tracks.display()))?;
    let ts = tracks.timestamps();
    if ts.is_empty() {
        bail!("{}: no rows", a.tracks.display());
    }
    crate::mapcmd::check_tracks_on_map(&a.map, a.map_path, &tracks, a.tracks)?;
    let opts = PredictorOptions {
        max_agents: [a.max_agents, a.max_agents],
        threads: a.threads,
        backend: a.backend,
        ranking: a.ranking,
        ..PredictorOptions::default()
    };
    let t_new = Instant::now();
    let mut p = Predictor::new(a.map, weights, opts).context("setting up the predictor")?;
    let new_s = t_new.elapsed().as_secs_f64();
    let mem = p.memory();
    let mb = |b: usize| b as f64 / 1e6;
    let setup = format!(
        "set-up: map {:.1} ms, weights {:.1} ms, Predictor::new {:.1} ms; memory {:.1} MB (engine {:.1}, weights \
         {:.1}, map latents {:.1}, anchor table {:.1}, forecasts {:.1})",
        a.map_load_s * 1e3,
        weights_s * 1e3,
        new_s * 1e3,
        mb(mem.total()),
        mb(mem.engine),
        mb(mem.weights),
        mb(mem.latents),
        mb(mem.anchor_table),
        mb(mem.forecasts)
    );
    if a.stream {
        let mut st = StreamStats {
            // Measured here, before the stream (about 0.1 s): the ceiling the encode and forward times are held
            // against.
            peak_gflops: match a.backend {
                Backend::Cpu => trajgraph::cpu::fma_peak_gflops(p.engine().kernels()),
                Backend::Wgpu => None,
            },
            ..StreamStats::default()
        };
        let mut recordings = vec![(a.tracks.to_path_buf(), tracks)];
        for path in a.more_tracks {
            let t = Tracks::read_list(&path.to_string_lossy())
                .with_context(|| format!("reading {}", path.display()))?;
            crate::mapcmd::check_tracks_on_map(p.builder().map(), a.map_path, &t, path)?;
            recordings.push((path.clone(), t));
        }
        let frames: usize = recordings.iter().map(|(_, t)| t.timestamps().len()).sum();
        let bar = crate::progress::bar(frames as u64, "frames", a.quiet);
        for (r, (path, tracks)) in recordings.iter().enumerate() {
            if r > 0 {
                // Another recording: a new drive for the predictor (its time starts again).
                p.reset();
            }
            for t in tracks.timestamps() {
                bar.inc(1);
                let mut states = Vec::new();
                p.push(&frame_of(tracks, t, &mut states))
                    .with_context(|| format!("{}: frame at {t} ms", path.display()))?;
                match p.predict() {
                    Ok(_) => st.add(&p),
                    Err(PredictorError::Scene(SceneError::NoAgents { .. })) => st.skipped += 1,
                    Err(e) => {
                        return Err(e)
                            .with_context(|| format!("{}: predicting at {t} ms", path.display()))
                    }
                }
            }
        }
        bar.finish_and_clear();
        if st.total.is_empty() {
            bail!(
                "{}: no frame had a modelled agent (classes the model knows: see `trajgraph inspect`)",
                a.tracks.display()
            );
        }
        let what = match recordings.len() {
            1 => format!("{} ms to {} ms", ts[0], ts[ts.len() - 1]),
            n => format!("{n} recordings, the predictor reset between them"),
        };
        let header = format!(
            "{}: {} frames streamed ({what}, {} without agents), model {name}, {} thread(s); {setup}; per frame:\n",
            a.tracks.display(),
            st.total.len() + st.skipped + 1,
            st.skipped,
            a.threads,
        );
        if let Some(path) = &a.json {
            let v = st.json(a.threads, a.map_load_s + weights_s + new_s, &mem);
            write_atomic(path, format!("{v:#}\n").as_bytes())
                .with_context(|| format!("writing {}", path.display()))?;
        }
        out!("{}", st.text(header, a.threads));
        if let Some(path) = &a.json {
            outln!("wrote {}", path.display());
        }
        return Ok(());
    }
    let at = match a.at_ms {
        Some(t) => t,
        None => bail!("--at TIMESTAMP_MS is needed (or --stream)"),
    };
    if ts.binary_search(&at).is_err() {
        let near = ts
            .iter()
            .min_by_key(|&&t| (t - at).abs())
            .copied()
            .unwrap_or(0);
        bail!("no frame at {at} ms in the tracks (the nearest is at {near} ms)");
    }
    let span = i64::from(model.history_steps) * (f64::from(model.step_s) * 1000.0) as i64 + 1000;
    for &t in ts.iter().filter(|&&t| t <= at && t >= at - span) {
        let mut states = Vec::new();
        p.push(&frame_of(&tracks, t, &mut states))
            .with_context(|| format!("frame at {t} ms"))?;
    }
    p.predict()
        .with_context(|| format!("predicting at {at} ms"))?;
    let times = *p.times();
    let fc = forecasts(&p);
    let g = p.builder().graph();
    outln!(
        "{} at {at} ms, model {name}: {} rb and {} nrb agents, {} map nodes; graph {:.1} ms, patches {:.1} ms, \
         map encoder {:.1} ms, network {:.1} ms ({setup})",
        a.tracks.display(),
        g.rb.num_agents(),
        g.nrb.num_agents(),
        g.m.len(),
        times.graph * 1e3,
        times.patches * 1e3,
        times.encode * 1e3,
        times.forward * 1e3,
    );
    if p.forecasts().dropped() > 0 {
        outln!(
            "  {} agents left out (capacity {} per type; --max-agents)",
            p.forecasts().dropped(),
            a.max_agents
        );
    }
    for af in fc.iter() {
        let (p, path, _) = &af.modes[0];
        let end = path.last().map_or([0.0, 0.0], |q| [q.x, q.y]);
        let now = af.history.last().copied().unwrap_or([0.0, 0.0]);
        outln!(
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
    let box_ = scene_box(&fc);
    let map = p.builder().map();
    if let Some(path) = &a.json {
        write_atomic(
            path,
            format!("{:#}\n", forecast_json(&fc, at, a.ranking)).as_bytes(),
        )
        .with_context(|| format!("writing {}", path.display()))?;
        outln!("wrote {}", path.display());
    }
    if let Some(path) = &a.png {
        write_atomic(path, &forecast_png(map, &fc, box_, 1400))
            .with_context(|| format!("writing {}", path.display()))?;
        outln!("wrote {}", path.display());
    }
    if let Some(path) = &a.svg {
        write_atomic(path, forecast_svg(map, &fc, box_).as_bytes())
            .with_context(|| format!("writing {}", path.display()))?;
        outln!("wrote {}", path.display());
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
                .copied()
                .chain(a.modes.iter().flat_map(|m| m.1.iter().map(|q| [q.x, q.y])))
        })
        .collect();
    if pts.is_empty() {
        return [0.0, 0.0, 1.0, 1.0];
    }
    let b = trajgraph::map::geometry::bbox(&pts);
    [b[0] - 10.0, b[1] - 10.0, b[2] + 10.0, b[3] + 10.0]
}

/// The forecast file of `predict --json` (schema in docs/predictor.md).
fn forecast_json(fc: &[AgentForecast], at: i64, ranking: Ranking) -> serde_json::Value {
    let r3 = |v: f64| (v * 1e3).round() / 1e3;
    let line = |l: &[P2]| -> Vec<[f64; 2]> { l.iter().map(|p| [r3(p[0]), r3(p[1])]).collect() };
    let agents: Vec<serde_json::Value> = fc
        .iter()
        .map(|a| {
            let modes: Vec<serde_json::Value> = a
                .modes
                .iter()
                .map(|(p, path, ids)| {
                    serde_json::json!({
                        "probability": (p * 1e6).round() / 1e6,
                        "path": path.iter().map(|q| [r3(q.x), r3(q.y), r3(q.heading)]).collect::<Vec<_>>(),
                        "anchor_lanelets": ids,
                    })
                })
                .collect();
            serde_json::json!({
                "id": a.id,
                "type": if a.rb { "rb" } else { "nrb" },
                "class": a.class,
                "history": line(&a.history),
                "modes": modes,
                "anchors": a.anchors.iter().map(|l| line(l)).collect::<Vec<_>>(),
            })
        })
        .collect();
    serde_json::json!({"timestamp_ms": at, "ranking": ranking.name(), "agents": agents})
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
        for (p, path, _) in a.modes.iter().rev() {
            let mut l = vec![now];
            l.extend(path.iter().map(|q| [q.x, q.y]));
            let (c, _) = shade(*p);
            cv.line(&px(&l), 1.0 + 2.5 * p.clamp(0.0, 1.0), c, None);
            cv.dot(view.px(*l.last().unwrap_or(&now)), 1.5 + 2.0 * p, c);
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
    cv.legend(
        &[
            (RB_COLOR, "road-bound agent, 2 s history"),
            (NRB_COLOR, "pedestrian / cyclist, 2 s history"),
            (PRED_COLOR, "forecast modes, darker = likelier"),
            (ANCHOR_COLOR, "anchor paths"),
        ],
        2,
    );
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
        for (p, path, _) in a.modes.iter().rev() {
            let mut l = vec![now];
            l.extend(path.iter().map(|q| [q.x, q.y]));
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

/// Where the samples come from.
pub enum EvalInput<'a> {
    /// Built here from track files (every `every_ms`), with each weight file's own configuration; one drivable
    /// mask per track file.
    Tracks {
        map: &'a CompiledMap,
        tracks: &'a [PathBuf],
        every_ms: i64,
        /// Capacity per agent type of the graph builder.
        max_agents: usize,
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

/// The samples a `dataset build` directory's manifests list (never a stray sample file beside them).
fn samples_from_dir(dir: &Path, cfg: &trajgraph::config::ConfigFile) -> Result<Vec<Graph>> {
    let (files, shards, of) = crate::dataset::listed_samples(dir)?;
    if shards < of {
        eprintln!(
            "warning: {}: {shards} of the {of} shards' manifests are there; evaluating those",
            dir.display()
        );
    }
    if files.is_empty() {
        bail!("{}: the manifests list no sample", dir.display());
    }
    files
        .iter()
        .map(|f| crate::inputs::read_graph(f, cfg))
        .collect()
}

fn samples_from_tracks(
    map: &CompiledMap,
    cfg: &trajgraph::config::ConfigFile,
    tracks_path: &Path,
    every_ms: i64,
    max_agents: usize,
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
    crate::dataset::build_samples(map.clone(), cfg, &tracks, &wanted, max_agents, |_, _, g| {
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

/// The name of `eval`'s last model: the recorded futures themselves (a floor for the off-road rate).
pub const RECORDED: &str = "recorded future";

pub struct EvalArgs<'a> {
    pub input: EvalInput<'a>,
    pub weights: &'a [PathBuf],
    pub json: bool,
    pub details: Option<PathBuf>,
    /// The order of each agent's modes for the k < K metrics (probability: the devkit's).
    pub ranking: Ranking,
    /// No progress bars.
    pub quiet: bool,
}

pub fn cmd_eval(a: EvalArgs<'_>) -> Result<String> {
    if a.weights.is_empty() {
        bail!("eval needs at least one --weights file");
    }
    let mut names = vec!["constant velocity".to_string()];
    let mut rows: Vec<Row> = Vec::new();
    // The recorded futures judged as a one-mode forecast: their distances are 0 by definition; their off-road rate
    // is how often real traffic leaves the drivable mask, the floor a forecast's rate is to be read against.
    let mut recorded: Vec<Row> = Vec::new();
    let mut n_samples = 0;
    for (wi, wpath) in a.weights.iter().enumerate() {
        let weights = crate::inputs::open_weights(wpath)?;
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
                max_agents,
                ..
            } => {
                let bar = crate::progress::bar(tracks.len() as u64, "building samples", a.quiet);
                for (ti, t) in tracks.iter().enumerate() {
                    bar.inc(1);
                    graphs.extend(
                        samples_from_tracks(map, &cfg, t, *every_ms, *max_agents)?
                            .into_iter()
                            .map(|g| (g, ti)),
                    );
                }
                bar.finish_and_clear();
            }
            EvalInput::Samples { dirs, .. } => {
                let bar = crate::progress::bar(dirs.len() as u64, "reading samples", a.quiet);
                for (di, d) in dirs.iter().enumerate() {
                    bar.inc(1);
                    graphs.extend(samples_from_dir(d, &cfg)?.into_iter().map(|g| (g, di)));
                }
                bar.finish_and_clear();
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
        // By the weight file's name (two files often share a configuration's name), then the configuration's.
        names.push(format!(
            "{} ({})",
            wpath
                .file_name()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default(),
            cfg.name,
        ));
        let mut order = Vec::new();
        let mut rank_scratch = RankScratch::new(k);
        let bar = crate::progress::bar(graphs.len() as u64, &names[wi + 1], a.quiet);
        for (si, (g, gi)) in graphs.iter().enumerate() {
            bar.inc(1);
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
                match a.ranking {
                    Ranking::Probability => mode_order(&prob, &mut order),
                    Ranking::ExpectedAde => {
                        order.resize(k, 0);
                        let traj = &p.traj[i * k * f * 2..(i + 1) * k * f * 2];
                        expected_ade_order(
                            &p.prob[i * k..(i + 1) * k],
                            traj,
                            f,
                            &mut rank_scratch,
                            &mut order,
                            None,
                        )
                        .with_context(|| format!("ranking the modes of sample {si}"))?;
                    }
                }
                let m = sample_metrics(&modes, &order, gt, &KS, mask, MISS_M);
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
                    let m = sample_metrics(&[path], &[0], gt, &KS, mask, MISS_M);
                    rows.push(Row {
                        model: 0,
                        sample: si,
                        rb,
                        id,
                        order: vec![0],
                        m,
                    });
                    recorded.push(Row {
                        model: usize::MAX, // numbered after the weight files below
                        sample: si,
                        rb,
                        id,
                        order: vec![0],
                        m: sample_metrics(std::slice::from_ref(gt), &[0], gt, &KS, mask, MISS_M),
                    });
                }
            }
        }
        bar.finish_and_clear();
    }
    names.push(RECORDED.to_string());
    rows.extend(recorded.into_iter().map(|r| Row {
        model: names.len() - 1,
        ..r
    }));
    if let Some(p) = &a.details {
        let items: Vec<serde_json::Value> = rows
            .iter()
            .map(|r| {
                serde_json::json!({
                    "model": r.model,
                    "sample": r.sample,
                    "type": if r.rb { "rb" } else { "nrb" },
                    "id": r.id,
                    "order": r.order,
                    "ade": r.m.ade,
                    "fde": r.m.fde,
                    "miss": r.m.miss,
                    "orr": r.m.orr,
                })
            })
            .collect();
        let s = format!("{}\n", serde_json::Value::Array(items));
        write_atomic(p, s.as_bytes()).with_context(|| format!("writing {}", p.display()))?;
        // On standard error: standard output may be the --json metrics.
        eprintln!("wrote {} ({} agent rows)", p.display(), rows.len());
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
        eval_json(&table, n_samples, a.ranking)
    } else {
        eval_text(&table, n_samples, a.ranking)
    })
}

fn eval_text(table: &[(String, &str, Summary)], n_samples: usize, ranking: Ranking) -> String {
    let mut s = format!(
        "{n_samples} samples; metrics of docs/model.md section 8 (nuScenes devkit semantics), k = 1, 5, 10; modes \
         ranked by {}\n",
        ranking.name()
    );
    let _ = writeln!(
        s,
        "{:<34} {:>5} {:>6} | {:>7} {:>7} {:>7} | {:>7} {:>7} {:>7} | {:>5} {:>5} {:>5} | {:>8}",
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
        "off-road"
    );
    for (name, split, m) in table {
        if m.samples == 0 {
            continue;
        }
        let orr = m.orr.map_or("-".to_string(), |o| format!("{o:.3}"));
        let _ = writeln!(
            s,
            "{:<34} {:>5} {:>6} | {:>7.3} {:>7.3} {:>7.3} | {:>7.3} {:>7.3} {:>7.3} | {:>5.3} {:>5.3} {:>5.3} | {:>8}",
            name, split, m.samples, m.ade[0], m.ade[1], m.ade[2], m.fde[0], m.fde[1], m.fde[2], m.miss[0], m.miss[1], m.miss[2], orr
        );
    }
    s
}

fn eval_json(table: &[(String, &str, Summary)], n_samples: usize, ranking: Ranking) -> String {
    // Non-finite metrics (no agent in a split) become null.
    let num = |v: f64| v.is_finite().then_some(v);
    let ks = |v: &[f64]| -> serde_json::Map<String, serde_json::Value> {
        KS.iter()
            .zip(v)
            .map(|(k, x)| (k.to_string(), serde_json::json!(num(*x))))
            .collect()
    };
    let rows: Vec<serde_json::Value> = table
        .iter()
        .map(|(name, split, m)| {
            serde_json::json!({
                "model": name,
                "split": split,
                "agents": m.samples,
                "minADE": ks(&m.ade),
                "minFDE": ks(&m.fde),
                "MR": ks(&m.miss),
                "ORR": m.orr.and_then(num),
            })
        })
        .collect();
    format!(
        "{:#}\n",
        serde_json::json!({"samples": n_samples, "ranking": ranking.name(), "rows": rows})
    )
}

/// The drivable mask of a sample directory (`drivable.safetensors` of `dataset build`).
pub fn read_mask(path: &Path) -> Result<DrivableMask> {
    let bytes = trajgraph::tensorfile::read_capped(path, trajgraph::graph::file::MAX_GRAPH_BYTES)
        .with_context(|| format!("reading {}", path.display()))?;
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
