//! `trajgraph graph build`, `graph render` and `anchors`: graphs from tracks and a map, pictures of them, and the
//! anchors of a pose or a lanelet.

use std::fmt::Write as _;
use std::path::Path;

use anyhow::{bail, Context, Result};
use trajgraph::config::ConfigFile;
use trajgraph::graph::Graph;
use trajgraph::map::compiled::CompiledMap;
use trajgraph::scene::anchors::{anchors_for_vertex, Anchors};
use trajgraph::scene::builder::{BuilderOptions, GraphBuilder};
use trajgraph::scene::mapgraph::{MapGraph, NONE};
use trajgraph::scene::AgentState;
use trajgraph::tensorfile::write_atomic;
use trajgraph_core::config::{AnchorConfig, ModelConfig};
use trajgraph_core::schema::{NodeType, RelKind};
use trajgraph_tools::render::{draw_map, Canvas, Rgb, View};
use trajgraph_tools::tracks::{frame, TrackIndex, Tracks};

/// Builds the graph of `tracks` at `at_ms` (every earlier frame goes through the history first) and attaches the
/// ground truth of the following frames when the file has them. At most `max_agents` agents per type.
pub fn build_graph(
    map: CompiledMap,
    cfg: &ConfigFile,
    tracks: &Tracks,
    at_ms: i64,
    max_agents: usize,
) -> Result<(GraphBuilder, Graph)> {
    let ts = tracks.timestamps();
    if ts.binary_search(&at_ms).is_err() {
        match ts.iter().min_by_key(|&&t| (t - at_ms).abs()) {
            Some(near) => {
                bail!("no frame at {at_ms} ms in the tracks (the nearest is at {near} ms)")
            }
            None => bail!("no frame at {at_ms} ms: the tracks have no rows"),
        }
    }
    let span =
        i64::from(cfg.config.history_steps) * (f64::from(cfg.config.step_s) * 1000.0) as i64 + 1000;
    let window = (at_ms - span, at_ms);
    let mut b = builder_for_tracks(map, cfg, tracks, window, max_agents)?;
    let mut states: Vec<AgentState> = Vec::new();
    for &t in ts.iter().filter(|&&t| t <= at_ms && t >= at_ms - span) {
        tracks.states_at(t, &mut states);
        b.push(&frame(t, &states))
            .with_context(|| format!("frame at {t} ms"))?;
    }
    let mut g = b
        .build()
        .with_context(|| format!("building the graph at {at_ms} ms"))?
        .clone();
    crate::inputs::stamp_model(&mut g, cfg);
    attach_ground_truth(&mut g, tracks, &TrackIndex::new(tracks), at_ms, &cfg.config);
    Ok((b, g))
}

/// A graph builder sized for the rows of `tracks` in the time window `[from, to]` ms: capacity for the most agents
/// in one frame, at most `max_agents` per type (the capacity comes from the caller, never from the file alone: a
/// 250 KB file with 5,000 agents in one frame asked for 326 GB; over it, the builder keeps the agents nearest to
/// the centre of all and reports the others dropped); the map pack's anchor table when it has one for the configuration's settings, else anchors only
/// for the lanelets near the tracks (an OSM file compiled in memory has no table).
pub fn builder_for_tracks(
    mut map: CompiledMap,
    cfg: &ConfigFile,
    tracks: &Tracks,
    (from, to): (i64, i64),
    max_agents: usize,
) -> Result<GraphBuilder> {
    if max_agents == 0 {
        bail!("the capacity (--max-agents) must be at least 1");
    }
    let mut per_frame = std::collections::BTreeMap::<i64, usize>::new();
    for r in tracks
        .rows
        .iter()
        .filter(|r| r.timestamp_ms >= from && r.timestamp_ms <= to)
    {
        *per_frame.entry(r.timestamp_ms).or_default() += 1;
    }
    let bb = tracks.bbox(from, to).unwrap_or([0.0; 4]);
    let near_box = [bb[0] - 5.0, bb[1] - 5.0, bb[2] + 5.0, bb[3] + 5.0];
    let agents = per_frame
        .values()
        .copied()
        .max()
        .unwrap_or(0)
        .clamp(1, max_agents);
    let opts = BuilderOptions {
        agents: [agents, agents],
        history: trajgraph::scene::history::HistoryOptions {
            max_tracks: (3 * agents).max(16),
            ..Default::default()
        },
        ..BuilderOptions::default()
    };
    let mg = MapGraph::new(&map, cfg.config.map_dilations as usize);
    let acfg = &cfg.config.graph.anchors;
    let stored = std::mem::take(&mut map.anchors);
    let table = if !cfg.config.anchors {
        Default::default()
    } else if stored.matches(acfg) {
        stored
    } else {
        let near = |v: u32| {
            let l = map.vertex[v as usize][0] as usize;
            trajgraph::map::geometry::bboxes_overlap(
                &trajgraph::map::geometry::bbox(map.center(l)),
                &near_box,
            )
        };
        trajgraph::scene::anchors::AnchorTable::build_where(&map, acfg, near)
    };
    GraphBuilder::with_anchor_table(map, mg, table, cfg, opts)
        .context("setting up the graph builder")
}

/// Future positions (scene frame) of every agent at `at + k * step`, k = 1..=F, where the tracks have them
/// (interpolated between rows; a step outside the track's time span is masked out).
pub fn attach_ground_truth(
    g: &mut Graph,
    tracks: &Tracks,
    index: &TrackIndex,
    at_ms: i64,
    cfg: &ModelConfig,
) {
    let origin = g.origin.unwrap_or([0.0, 0.0]);
    let step = (f64::from(cfg.step_s) * 1000.0).round() as i64;
    let f = cfg.future_steps as usize;
    let mut any = false;
    for t in [NodeType::Rb, NodeType::Nrb] {
        let nodes = if t == NodeType::Rb {
            &mut g.rb
        } else {
            &mut g.nrb
        };
        let mut xy = vec![[0f32; 2]; nodes.num_agents() * f];
        let mut mask = vec![0u8; nodes.num_agents() * f];
        for (a, &id) in nodes.track_id.iter().enumerate() {
            for k in 0..f {
                if let Some(p) = index.position_at(tracks, id, at_ms + (k as i64 + 1) * step) {
                    xy[a * f + k] = [(p[0] - origin[0]) as f32, (p[1] - origin[1]) as f32];
                    mask[a * f + k] = 1;
                    any = true;
                }
            }
        }
        nodes.gt = Some((xy, mask));
    }
    if !any {
        g.rb.gt = None;
        g.nrb.gt = None;
    }
}

pub fn cmd_build(
    m: CompiledMap,
    map_path: &Path,
    config: &Path,
    tracks: &Path,
    at_ms: i64,
    max_agents: usize,
    output: &Path,
) -> Result<()> {
    let cfg = crate::inputs::load_config(config)?;
    let tr = Tracks::read_list(&tracks.to_string_lossy())
        .with_context(|| format!("reading {}", tracks.display()))?;
    crate::mapcmd::check_tracks_on_map(&m, map_path, &tr, tracks)?;
    let (b, g) = build_graph(m, &cfg, &tr, at_ms, max_agents)?;
    g.write(output, &cfg.config)
        .with_context(|| format!("writing {}", output.display()))?;
    let edges: usize = g.edges.iter().map(|e| e.len()).sum();
    let t = b.timings();
    outln!(
        "{}: {} rb and {} nrb agents ({} and {} nodes), {} map nodes, {} edges; origin ({:.2}, {:.2}); build {:.2} ms (history {:.2}, map {:.2}, agent-map {:.2}, social {:.2}, anchors {:.2}, patches {:.2})",
        output.display(),
        g.rb.num_agents(),
        g.nrb.num_agents(),
        g.rb.num_nodes(),
        g.nrb.num_nodes(),
        g.m.len(),
        edges,
        b.origin()[0],
        b.origin()[1],
        t.total() * 1e3,
        t.history * 1e3,
        t.map * 1e3,
        t.agent_edges * 1e3,
        t.social * 1e3,
        t.anchors * 1e3,
        t.patches * 1e3
    );
    if b.report().dropped_agents > 0 {
        outln!(
            "{} agents were left out (capacity)",
            b.report().dropped_agents
        );
    }
    Ok(())
}

fn relation_color(k: RelKind) -> Option<(Rgb, f64)> {
    Some(match k {
        RelKind::Suc | RelKind::Pre => ([30, 30, 30], 1.0),
        RelKind::Social { .. } => ([220, 40, 160], 0.7),
        RelKind::MapSuc(1) => ([150, 150, 150], 0.8),
        RelKind::MapSuc(_) | RelKind::MapPre(_) => return None,
        RelKind::Left | RelKind::Right => ([90, 160, 220], 0.8),
        RelKind::DrivesOn => ([20, 170, 60], 1.2),
        RelKind::TrafficInfo => return None,
        RelKind::Merge => ([120, 60, 20], 1.0),
        RelKind::Anchor(_) => return None,
    })
}

/// Draws a graph over its map: map nodes, edges by relation (suc-1, left/right, drives-on, social edges of the
/// current step, temporal, merge; the dilated and traffic-info edges are left out to keep it readable), agent nodes (rb blue, nrb
/// orange, the current step larger), anchors (one colour per k).
pub fn cmd_render(
    m: CompiledMap,
    config: &Path,
    graph: &Path,
    output: &Path,
    width: usize,
) -> Result<()> {
    let cfg = crate::inputs::load_config(config)?;
    let g = crate::inputs::read_graph(graph, &cfg)?;
    let o = g.origin.unwrap_or([0.0, 0.0]);
    let half = cfg.config.graph.crop_m / 2.0;
    let view = View::fit(
        [o[0] - half, o[1] - half, o[0] + half, o[1] + half],
        width,
        0.0,
    );
    let mut cv = Canvas::new(view.w, view.h, [245, 245, 240]);
    draw_map(&mut cv, &m, &view);
    let px = |p: [f32; 2]| view.px([f64::from(p[0]) + o[0], f64::from(p[1]) + o[1]]);
    for mx in &g.m {
        cv.dot(px([mx[0], mx[1]]), 1.2, [110, 110, 110]);
    }
    let pos = |t: NodeType, i: u32| -> [f32; 2] {
        match t {
            NodeType::M => [g.m[i as usize][0], g.m[i as usize][1]],
            _ => {
                let x = g.agents(t).x[i as usize];
                [x[0], x[1]]
            }
        }
    };
    for (ri, e) in g.edges.iter().enumerate() {
        let r = cfg.config.relation(ri);
        let Some((c, w)) = relation_color(r.kind) else {
            continue;
        };
        for (&s, &d) in e.src.iter().zip(&e.dst) {
            // Social edges of the current step only (every step has its own, and they would hide everything).
            if matches!(r.kind, RelKind::Social { .. }) && g.agents(r.src).tau[s as usize] != 0 {
                continue;
            }
            cv.line(&[px(pos(r.src, s)), px(pos(r.dst, d))], w, c, None);
        }
    }
    if let Some(a) = &g.anchors {
        let palette: [Rgb; 10] = [
            [230, 25, 75],
            [60, 180, 75],
            [255, 180, 0],
            [0, 130, 200],
            [245, 130, 48],
            [145, 30, 180],
            [70, 200, 200],
            [240, 50, 230],
            [128, 128, 0],
            [0, 0, 128],
        ];
        let k = cfg.config.num_modes as usize;
        for i in 0..a.ptr.len().saturating_sub(1) {
            let pts: Vec<[f64; 2]> = a.xy[a.ptr[i] as usize..a.ptr[i + 1] as usize]
                .iter()
                .map(|&p| px(p))
                .collect();
            cv.line(&pts, 1.5, palette[(i % k) % palette.len()], Some(6.0));
        }
    }
    for (t, c) in [
        (NodeType::Rb, [30, 70, 200]),
        (NodeType::Nrb, [240, 130, 20]),
    ] {
        let a = g.agents(t);
        for (i, x) in a.x.iter().enumerate() {
            let r = if a.tau[i] == 0 { 3.5 } else { 2.0 };
            cv.dot(px([x[0], x[1]]), r, c);
        }
    }
    let mut legend: Vec<(Rgb, &str)> = vec![
        ([30, 70, 200], "road-bound agent (large: now)"),
        ([240, 130, 20], "pedestrian, cyclist"),
        ([110, 110, 110], "map segment"),
    ];
    for (kind, label) in [
        (RelKind::Suc, "temporal edge"),
        (RelKind::Social { ssg: true }, "social edge (now)"),
        (RelKind::MapSuc(1), "map successor"),
        (RelKind::Left, "map left / right"),
        (RelKind::DrivesOn, "drives on"),
        (RelKind::Merge, "merge"),
    ] {
        if let Some((c, _)) = relation_color(kind) {
            legend.push((c, label));
        }
    }
    if g.anchors.is_some() {
        legend.push(([230, 25, 75], "anchor paths (one colour per mode)"));
    }
    cv.legend(&legend, 2);
    let png = cv.png();
    write_atomic(output, &png).with_context(|| format!("writing {}", output.display()))?;
    outln!(
        "{}: graph over its map, {} x {} px, {} bytes",
        output.display(),
        cv.w,
        cv.h,
        png.len()
    );
    Ok(())
}

fn anchor_config(config: Option<&Path>, length: Option<f64>) -> Result<AnchorConfig> {
    let mut a = match config {
        Some(p) => crate::inputs::load_config(p)?.config.graph.anchors,
        None => ModelConfig::paper().graph.anchors,
    };
    if let Some(l) = length {
        if !(l.is_finite() && l > 0.0) {
            bail!("--length must be a positive number of metres");
        }
        a.length_m = l;
    }
    Ok(a)
}

/// The anchors of a start lanelet as JSON: `[{"lanelets": [...], "polyline": [[x, y], ...]}, ...]`.
fn anchors_json(m: &CompiledMap, cfg: &AnchorConfig, v: u32) -> serde_json::Value {
    anchors_for_vertex(m, cfg, v)
        .iter()
        .map(|x| serde_json::json!({"lanelets": x.lanelet_ids, "polyline": x.line}))
        .collect()
}

/// `trajgraph anchors`: one pose (`x, y, yaw, length, width`), many poses from a JSON file, or one lanelet.
pub fn cmd_anchors(
    m: CompiledMap,
    poses: &[[f64; 5]],
    lanelet: Option<i64>,
    config: Option<&Path>,
    length: Option<f64>,
    json: bool,
) -> Result<String> {
    let mg = MapGraph::new(&m, 1);
    let acfg = anchor_config(config, length)?;
    let mut out = String::new();
    if let Some(id) = lanelet {
        let l = m
            .lanelet_id
            .binary_search(&id)
            .map_err(|_| anyhow::anyhow!("lanelet {id} is not in the map"))?;
        let v = mg.vertex[l];
        if v == NONE {
            bail!("lanelet {id} is not passable for vehicles in its direction");
        }
        if json {
            let v = serde_json::json!({"lanelet": id, "anchors": anchors_json(&m, &acfg, v)});
            return Ok(format!("{v}\n"));
        }
        for (i, a) in anchors_for_vertex(&m, &acfg, v).iter().enumerate() {
            let _ = writeln!(
                out,
                "{i:>3}: {} ({:.1} m, {} points)",
                a.lanelet_ids
                    .iter()
                    .map(|x| x.to_string())
                    .collect::<Vec<_>>()
                    .join(" -> "),
                a.s.last().copied().unwrap_or(0.0),
                a.line.len()
            );
        }
        return Ok(out);
    }
    let mut cfg = ModelConfig::paper();
    cfg.graph.anchors = acfg;
    let mut state = Anchors::new(&m, Default::default(), &cfg, 1, 64);
    let mut items = Vec::new();
    for pose in poses {
        state.agent_matches.clear();
        state.match_ptr.clear();
        state.match_ptr.push(0);
        state.selected.clear();
        state
            .select(&m, &mg, [pose[0], pose[1], pose[2]], pose[3], pose[4])
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        let mut matches = Vec::new();
        let mut per = serde_json::Map::new();
        if state.agent_matches.is_empty() && !json {
            // Said, not left blank: a pose far off the map (a wrong frame or --origin) printed nothing.
            let b = trajgraph_tools::render::map_bbox(&m);
            let _ = writeln!(
                out,
                "pose ({:.2}, {:.2}, {:.3}): on no lanelet (the map spans x {:.1}..{:.1} m, y {:.1}..{:.1} m)",
                pose[0], pose[1], pose[2], b[0], b[2], b[1], b[3]
            );
        }
        for &(l, inv, p) in &state.agent_matches {
            let id = m.lanelet_id[l as usize];
            matches.push(serde_json::json!({"lanelet": id, "inverted": inv, "probability": p}));
            let v = mg.vertex[l as usize];
            if v != NONE {
                per.insert(id.to_string(), anchors_json(&m, &acfg, v));
            }
            if !json {
                let _ = writeln!(
                    out,
                    "pose ({:.2}, {:.2}, {:.3}): lanelet {id}{} p = {p:.4}",
                    pose[0],
                    pose[1],
                    pose[2],
                    if inv { " (inverted)" } else { "" }
                );
                if v != NONE {
                    for (i, a) in anchors_for_vertex(&m, &acfg, v).iter().enumerate() {
                        let _ = writeln!(
                            out,
                            "  {i:>3}: {}",
                            a.lanelet_ids
                                .iter()
                                .map(|x| x.to_string())
                                .collect::<Vec<_>>()
                                .join(" -> ")
                        );
                    }
                }
            }
        }
        items.push(serde_json::json!({"pose": pose, "matches": matches, "anchors": per}));
    }
    if json {
        return Ok(format!("{}\n", serde_json::Value::Array(items)));
    }
    Ok(out)
}
