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
        Some(p) => {
            crate::dataset::load_config_or_weights(p)?
                .config
                .graph
                .anchors
        }
        None => trajgraph_core::config::ModelConfig::paper().graph.anchors,
    };
    let opts = CompileOptions {
        anchors: Some(anchors),
        ..CompileOptions::default()
    };
    let c = compile_osm_file(osm, origin, &opts).with_context(|| match origin {
        None => format!(
            "compiling {} (without --origin LAT,LON the nodes need local_x/local_y tags)",
            osm.display()
        ),
        Some(_) => format!("compiling {}", osm.display()),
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

/// A map pack, or an OSM file compiled in memory (`origin` defaults to the example map's and `map synth`'s).
pub fn load_any(path: &Path, origin: Option<(f64, f64)>) -> Result<CompiledMap> {
    if path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("osm"))
    {
        let origin = origin.unwrap_or(trajgraph::map::synth::DEFAULT_ORIGIN);
        return compile_osm_file(path, Some(origin), &CompileOptions::default())
            .with_context(|| format!("compiling {}", path.display()));
    }
    pack::open(path).with_context(|| format!("opening {}", path.display()))
}

/// A map for the predictor: a pack as it is, or an OSM file compiled in memory with its anchor table (seconds on a
/// large map; `map compile` it once to start in milliseconds).
pub fn load_for_model(
    path: &Path,
    origin: Option<(f64, f64)>,
    anchors: &trajgraph_core::config::AnchorConfig,
) -> Result<CompiledMap> {
    let origin = origin.or(Some(trajgraph::map::synth::DEFAULT_ORIGIN));
    trajgraph::map::open_for_model(path, origin, anchors)
        .with_context(|| format!("opening {}", path.display()))
}

/// [`load_any`] with the default origin (for commands without `--origin`).
pub fn load(path: &Path) -> Result<CompiledMap> {
    load_any(path, None)
}

pub fn inspect(path: &Path, json: bool) -> Result<String> {
    let c = load(path)?;
    if json {
        return Ok(trajgraph::map::dump::dump_json(&c));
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

pub fn render(path: &Path, out: &Path, layers: bool, width: usize) -> Result<()> {
    let c = load(path)?;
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
                let mut cv = Canvas::new(tw * 5 + 4 * 4, th * 2 + 4, [255, 255, 255]);
                for (k, layer) in LAYERS.iter().enumerate() {
                    let (ox, oy) = ((k % 5) * (tw + 4), (k / 5) * (th + 4));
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
                cv.png()
            }
        }
        other => bail!("unknown picture format {other:?}: use .png or .svg"),
    };
    write_atomic(out, &bytes).with_context(|| format!("writing {}", out.display()))?;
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
