//! `trajgraph map ...`: compile, inspect, render, synthesise Lanelet2 maps.

use std::fmt::Write as _;
use std::path::Path;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use trajgraph::map::compiled::{CompiledMap, Layer, LAYERS, SUBTYPES};
use trajgraph::map::raster::GlobalRaster;
use trajgraph::map::{compile_osm_file, pack, CompileOptions};
use trajgraph::tensorfile::write_atomic;

use trajgraph_tools::render::{draw_map, map_bbox, map_svg, Canvas, View};

/// `map compile`: the pack with its anchor table, made with the anchor settings of `config` (a model
/// configuration or weight file; default: the paper configuration's, which every shipped model uses).
pub fn compile(
    osm: &Path,
    out: &Path,
    origin: Option<(f64, f64)>,
    config: Option<&Path>,
) -> Result<()> {
    let t = Instant::now();
    let anchors = match config {
        Some(p) => crate::inputs::load_config(p)?.config.graph.anchors,
        None => trajgraph_core::config::ModelConfig::paper().graph.anchors,
    };
    let opts = CompileOptions {
        anchors: Some(anchors),
        ..CompileOptions::default()
    };
    let spin = crate::progress::spinner(format!(
        "compiling {} (lanelets, routing, segments, raster primitives, anchor table)",
        osm.display()
    ));
    let c = compile_osm_file(osm, origin, &opts);
    spin.finish_and_clear();
    let c = c.with_context(|| match origin {
        None => format!(
            "compiling {} (without --origin LAT,LON the nodes need local_x/local_y tags)",
            osm.display()
        ),
        Some((lat, lon)) => format!(
            "compiling {} projected around the origin {lat},{lon} (it must be near the map: INTERACTION maps \
             use 0,0, the Lanelet2 example map 49,8.4)",
            osm.display()
        ),
    })?;
    pack::write(&c, out).with_context(|| format!("writing {}", out.display()))?;
    let size = std::fs::metadata(out).map(|m| m.len()).unwrap_or(0);
    outln!(
        "{}: {} lanelets, {} routing vertices, {} edges, {} segments, {} raster primitives, {} anchors; {} bytes in {:.0} ms",
        out.display(),
        c.num_lanelets(),
        c.vertex.len(),
        c.edge.len(),
        c.segment.len(),
        c.prim_layers.len(),
        c.anchors.anchors.len(),
        size,
        t.elapsed().as_secs_f64() * 1e3
    );
    Ok(())
}

/// Where `simulate` starts its traffic by default: the point of a vehicle lanelet's centre line nearest the map's
/// bounding-box centre (the centre itself is often an empty field between roads, where nothing can be placed).
pub fn traffic_centre(m: &CompiledMap) -> Option<[f64; 2]> {
    use trajgraph::map::compiled::pass_bit;
    use trajgraph::map::rules::Participant;
    let b = map_bbox(m);
    let mid = [(b[0] + b[2]) / 2.0, (b[1] + b[3]) / 2.0];
    let d2 = |p: &[f64; 2]| (p[0] - mid[0]).powi(2) + (p[1] - mid[1]).powi(2);
    (0..m.num_lanelets())
        .filter(|&i| {
            m.lanelet_pass[i]
                & (pass_bit(Participant::Vehicle, false) | pass_bit(Participant::Vehicle, true))
                != 0
        })
        .flat_map(|i| m.center(i).iter().copied())
        .min_by(|p, q| d2(p).total_cmp(&d2(q)))
}

/// Refuses tracks that lie wholly outside the map (a wrong `--origin`, or another location's map), and warns
/// when some tracks never come near it: either way the graphs would have no map nodes and no anchors.
pub fn check_tracks_on_map(
    m: &CompiledMap,
    map_path: &Path,
    tracks: &trajgraph_tools::tracks::Tracks,
    tracks_path: &Path,
) -> Result<()> {
    // The library's rule (a Predictor leaves such agents out of their frames and counts them).
    const MARGIN_M: f64 = trajgraph::scene::history::OFF_MAP_M;
    let b = map_bbox(m);
    let near = |x: f64, y: f64| m.has_segment_within([x, y], MARGIN_M);
    // Each track's rows; up to 8 of them, evenly spaced, are looked up (a recording has 10^5 rows).
    let mut rows = std::collections::BTreeMap::<i64, Vec<usize>>::new();
    for (i, r) in tracks.rows.iter().enumerate() {
        rows.entry(r.id).or_default().push(i);
    }
    let ids: std::collections::BTreeMap<i64, bool> = rows
        .iter()
        .map(|(&id, idx)| {
            let step = idx.len().div_ceil(8).max(1);
            let on = idx
                .iter()
                .step_by(step)
                .chain(idx.last())
                .any(|&i| near(tracks.rows[i].x, tracks.rows[i].y));
            (id, on)
        })
        .collect();
    let off = ids.values().filter(|&&on| !on).count();
    if ids.is_empty() || off == 0 {
        return Ok(());
    }
    let tb = tracks.bbox(i64::MIN, i64::MAX).unwrap_or([0.0; 4]);
    let extent = format!(
        "the tracks span x {:.0}..{:.0}, y {:.0}..{:.0} m; the map {} spans x {:.0}..{:.0}, y {:.0}..{:.0} m",
        tb[0],
        tb[2],
        tb[1],
        tb[3],
        map_path.display(),
        b[0],
        b[2],
        b[1],
        b[3]
    );
    if off == ids.len() {
        bail!(
            "{}: no track comes within {MARGIN_M} m of the map ({extent}). Is it the recording's map, and is \
             --origin right? (INTERACTION maps: --origin 0,0)",
            tracks_path.display()
        );
    }
    eprintln!(
        "warning: {}: {off} of {} tracks never come within {MARGIN_M} m of the map; they get no map context \
         ({extent})",
        tracks_path.display(),
        ids.len()
    );
    Ok(())
}

pub fn inspect(path: &Path, origin: Option<(f64, f64)>, json: bool) -> Result<String> {
    let c = crate::inputs::load_map(path, origin)?;
    if json {
        return Ok(trajgraph_tools::map_dump::dump_json(&c));
    }
    let b = map_bbox(&c);
    let mut s = String::new();
    match c.origin {
        Some((lat, lon)) => {
            let _ = writeln!(s, "origin ({lat}, {lon}), UTM local frame");
        }
        None => {
            let _ = writeln!(s, "local frame from local_x/local_y tags");
        }
    }
    let _ = writeln!(
        s,
        "extent x {:.1}..{:.1} m, y {:.1}..{:.1} m ({:.0} x {:.0} m)",
        b[0],
        b[2],
        b[1],
        b[3],
        b[2] - b[0],
        b[3] - b[1]
    );
    let _ = writeln!(
        s,
        "{} points, {} line strings, {} areas",
        c.point_id.len(),
        c.ls_id.len(),
        c.area_id.len()
    );
    let mut by_sub = std::collections::BTreeMap::<&str, usize>::new();
    for &st in &c.lanelet_subtype {
        *by_sub
            .entry(SUBTYPES.get(st as usize).copied().unwrap_or("other"))
            .or_default() += 1;
    }
    let subs: Vec<String> = by_sub
        .iter()
        .map(|(k, v)| format!("{} {}", v, if k.is_empty() { "(no subtype)" } else { k }))
        .collect();
    let _ = writeln!(s, "{} lanelets: {}", c.num_lanelets(), subs.join(", "));
    let total: f64 = c.lanelet_length.iter().sum();
    let _ = writeln!(
        s,
        "centre lines {:.1} km; {} segments of at most {} m",
        total / 1000.0,
        c.segment.len(),
        c.segment_max_m
    );
    let mut rel = [0usize; 6];
    for e in &c.edge {
        rel[e[1] as usize] += 1;
    }
    let _ = writeln!(
        s,
        "vehicle routing graph: {} vertices; edges: {} successor, {} left, {} right, {} adjacent left, {} adjacent right, {} conflicting",
        c.vertex.len(), rel[0], rel[1], rel[2], rel[3], rel[4], rel[5]
    );
    let mut per_layer = [0usize; 10];
    for &l in &c.prim_layers {
        for (k, n) in per_layer.iter_mut().enumerate() {
            if l & (1 << k) != 0 {
                *n += 1;
            }
        }
    }
    let layers: Vec<String> = LAYERS
        .iter()
        .map(|l| format!("{} {}", l.name(), per_layer[*l as usize]))
        .collect();
    let _ = writeln!(s, "raster primitives per layer: {}", layers.join(", "));
    Ok(s)
}

pub fn render(
    path: &Path,
    origin: Option<(f64, f64)>,
    out: &Path,
    layers: bool,
    width: usize,
) -> Result<()> {
    let c = crate::inputs::load_map(path, origin)?;
    let b = map_bbox(&c);
    let ext = out.extension().and_then(|e| e.to_str()).unwrap_or("");
    let bytes = match ext {
        "svg" => map_svg(&c, b).into_bytes(),
        "png" => {
            let view = View::fit(b, width, 10.0);
            if layers {
                // The ten raster layers of the whole map as a 5 x 2 grid of images (0.5 m per pixel at most).
                let res = ((b[2] - b[0]).max(b[3] - b[1]) / (width as f64 / 5.0)).max(0.25);
                let prims = c.primitives();
                let g = GlobalRaster::build(&prims, 10, res);
                let (tw, th) = (
                    ((b[2] - b[0]) / res) as usize + 1,
                    ((b[3] - b[1]) / res) as usize + 1,
                );
                let label_h = 12;
                let mut cv = Canvas::new(tw * 5 + 4 * 4, (th + label_h) * 2 + 4, [255, 255, 255]);
                for (k, layer) in LAYERS.iter().enumerate() {
                    let (ox, oy) = ((k % 5) * (tw + 4), (k / 5) * (th + label_h + 4) + label_h);
                    cv.text(ox, oy - label_h, layer.name(), 1, [20, 20, 20]);
                    for y in 0..th {
                        for x in 0..tw {
                            let wx = b[0] + (x as f64 + 0.5) * res;
                            let wy = b[3] - (y as f64 + 0.5) * res;
                            if g.get(*layer as usize, wx, wy) {
                                let i = ((oy + y) * cv.w + ox + x) * 3;
                                cv.px[i..i + 3].copy_from_slice(&layer_color(*layer));
                            } else {
                                let i = ((oy + y) * cv.w + ox + x) * 3;
                                cv.px[i..i + 3].copy_from_slice(&[235, 235, 235]);
                            }
                        }
                    }
                }
                cv.png()
            } else {
                let mut cv = Canvas::new(view.w, view.h, [245, 245, 240]);
                draw_map(&mut cv, &c, &view);
                cv.legend(&trajgraph_tools::render::map_legend(), 2);
                cv.png()
            }
        }
        other => bail!("unknown picture format {other:?}: use .png or .svg"),
    };
    write_atomic(out, &bytes).with_context(|| format!("writing {}", out.display()))?;
    outln!(
        "{}: {} ({} lanelets, x {:.0}..{:.0}, y {:.0}..{:.0} m), {} bytes",
        out.display(),
        if layers {
            "the ten raster layers"
        } else {
            "the map"
        },
        c.num_lanelets(),
        b[0],
        b[2],
        b[1],
        b[3],
        bytes.len()
    );
    Ok(())
}

fn layer_color(l: Layer) -> [u8; 3] {
    match l {
        Layer::Drivable => [90, 90, 100],
        Layer::Lane => [60, 90, 160],
        Layer::Crosswalk => [220, 160, 40],
        Layer::Walkway => [170, 120, 80],
        Layer::StopLine => [200, 40, 40],
        Layer::Parking => [100, 100, 200],
        Layer::RoadBorder => [30, 30, 30],
        Layer::LaneDividerDashed => [40, 160, 90],
        Layer::LaneDividerSolid => [20, 110, 60],
        Layer::BicycleLane => [190, 80, 140],
    }
}
