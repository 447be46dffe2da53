//! The compiled map: everything the graph builder needs, derived once from a [`LaneletMap`] and stored in the map
//! pack. Plain arrays (struct of arrays), so that the pack can hold them as they are.
//!
//! - Lanelets: id, subtype, passability, bounds and centre line (polylines in one point pool), lengths.
//! - The vehicle routing graph: vertices (lanelet, direction), out-edges (target, relation, cost).
//! - Map segments (docs/model.md D4): every lanelet's centre line cut into `n = ceil(length / segment_max_m)` pieces of
//!   equal arc length; a segment's node is the midpoint of its chord and the chord's unit direction.
//! - A uniform grid over segment midpoints for nearest and radius queries.
//! - Raster primitives for the ten layers of D15 (polygons and widened polylines, see [`Layer`]), with a grid.
//! - Line strings and areas by kind, for rendering.

use super::geometry::{length2d, P2};
use super::grid::{ring_cells, Grid};
use super::lanelet::lanelet_centerline;
use super::lanelet::LaneletMap;
use super::osm::tag;
use super::raster::LINE_WIDTH_M;
use super::routing::{relation_code, RoutingGraph};
use super::rules::{can_pass, LaneletRef, Participant};

/// The ten raster layers (docs/model.md D15), in channel order.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Layer {
    /// Vehicle lanelets and drivable areas (parking, exit).
    Drivable = 0,
    /// Vehicle lanelet polygons.
    Lane = 1,
    Crosswalk = 2,
    /// Walkway lanelets and areas.
    Walkway = 3,
    StopLine = 4,
    Parking = 5,
    /// curbstone, road_border, wall, fence, guard_rail.
    RoadBorder = 6,
    LaneDividerDashed = 7,
    LaneDividerSolid = 8,
    BicycleLane = 9,
}

pub const LAYERS: [Layer; 10] = [
    Layer::Drivable,
    Layer::Lane,
    Layer::Crosswalk,
    Layer::Walkway,
    Layer::StopLine,
    Layer::Parking,
    Layer::RoadBorder,
    Layer::LaneDividerDashed,
    Layer::LaneDividerSolid,
    Layer::BicycleLane,
];

impl Layer {
    pub fn name(self) -> &'static str {
        [
            "drivable",
            "lane",
            "crosswalk",
            "walkway",
            "stop_line",
            "parking",
            "road_border",
            "lane_divider_dashed",
            "lane_divider_solid",
            "bicycle_lane",
        ][self as usize]
    }
}

/// Lanelet subtypes with a code (others are `Other`).
pub const SUBTYPES: [&str; 12] = [
    "",
    "road",
    "highway",
    "play_street",
    "emergency_lane",
    "exit",
    "bicycle_lane",
    "walkway",
    "crosswalk",
    "stairs",
    "shared_walkway",
    "rail",
];
pub const SUBTYPE_OTHER: i64 = SUBTYPES.len() as i64;

/// Passability bits: (participant, direction) -> bit `2 * participant + inverted`.
pub fn pass_bit(p: Participant, inverted: bool) -> i64 {
    let pi = match p {
        Participant::Vehicle => 0,
        Participant::Pedestrian => 1,
        Participant::Bicycle => 2,
    };
    1 << (2 * pi + usize::from(inverted))
}

/// Line-string kinds for rendering.
pub const LINE_KINDS: [&str; 14] = [
    "virtual",
    "line_thin",
    "line_thick",
    "curbstone",
    "road_border",
    "wall",
    "fence",
    "guard_rail",
    "stop_line",
    "pedestrian_marking",
    "zebra_marking",
    "traffic_light",
    "traffic_sign",
    "other",
];

pub fn line_kind_code(t: &str) -> i64 {
    LINE_KINDS
        .iter()
        .position(|k| *k == t)
        .unwrap_or(LINE_KINDS.len() - 1) as i64
}

/// Area kinds for rendering and rasters.
pub const AREA_KINDS: [&str; 8] = [
    "parking",
    "walkway",
    "exit",
    "traffic_island",
    "vegetation",
    "building",
    "keepout",
    "other",
];

pub fn area_kind_code(t: &str) -> i64 {
    AREA_KINDS
        .iter()
        .position(|k| *k == t)
        .unwrap_or(AREA_KINDS.len() - 1) as i64
}

/// Options of the compilation.
#[derive(Clone, Copy, Debug)]
pub struct CompileOptions {
    pub segment_max_m: f64,
    pub grid_cell_m: f64,
    pub raster_cell_m: f64,
    /// Build and store the anchor table with these settings (`map compile` does; seconds to minutes on a
    /// large map, so in-memory compiles for tools and tests leave it out).
    pub anchors: Option<trajgraph_core::config::AnchorConfig>,
    /// Threads for the anchor table (the table does not depend on it).
    pub threads: usize,
}

impl Default for CompileOptions {
    fn default() -> Self {
        CompileOptions {
            segment_max_m: 2.0,
            grid_cell_m: 10.0,
            raster_cell_m: 25.0,
            anchors: None,
            threads: 2,
        }
    }
}

/// The compiled map (see the module docs).
#[derive(Clone, Debug, Default)]
pub struct CompiledMap {
    pub origin: Option<(f64, f64)>,
    pub segment_max_m: f64,
    /// Every OSM node, projected: ids ascending.
    pub point_id: Vec<i64>,
    pub point_xy: Vec<P2>,
    /// Point pool shared by every polyline below.
    pub pool: Vec<P2>,
    pub lanelet_id: Vec<i64>,
    pub lanelet_subtype: Vec<i64>,
    pub lanelet_pass: Vec<i64>,
    pub lanelet_left_ls: Vec<i64>,
    pub lanelet_right_ls: Vec<i64>,
    pub lanelet_left: Vec<i64>,
    pub lanelet_right: Vec<i64>,
    pub lanelet_center: Vec<i64>,
    pub lanelet_length: Vec<f64>,
    pub vertex: Vec<[i64; 2]>,
    pub edge_ptr: Vec<i64>,
    pub edge: Vec<[i64; 2]>,
    pub edge_cost: Vec<f64>,
    pub segment_ptr: Vec<i64>,
    pub segment: Vec<[f64; 4]>,
    pub segment_s: Vec<[f64; 2]>,
    pub segment_lanelet: Vec<i64>,
    pub segment_grid: Grid,
    pub prim_layers: Vec<i64>,
    pub prim_polygon: Vec<i64>,
    pub prim_width: Vec<f64>,
    pub prim_ptr: Vec<i64>,
    pub prim_grid: Grid,
    pub ls_id: Vec<i64>,
    pub ls_kind: Vec<i64>,
    pub ls_dashed: Vec<i64>,
    pub ls_ptr: Vec<i64>,
    pub area_id: Vec<i64>,
    pub area_kind: Vec<i64>,
    pub area_ptr: Vec<i64>,
    /// Every routing vertex's anchor paths (empty, without settings, when compiled without them).
    pub anchors: super::anchor_table::AnchorTable,
}

/// Cuts a polyline into `n` pieces of equal arc length; returns the `n + 1` cut points with their arc lengths.
pub fn resample(line: &[P2], n: usize) -> Vec<(P2, f64)> {
    let total = length2d(line);
    let mut out = Vec::with_capacity(n + 1);
    if line.is_empty() {
        return out;
    }
    let mut seg = 0usize;
    let mut acc = 0.0f64;
    for k in 0..=n {
        let s = if k == n {
            total
        } else {
            total * k as f64 / n as f64
        };
        while seg + 1 < line.len() - 1 && acc + super::geometry::dist2(line[seg], line[seg + 1]) < s
        {
            acc += super::geometry::dist2(line[seg], line[seg + 1]);
            seg += 1;
        }
        if line.len() == 1 {
            out.push((line[0], 0.0));
            continue;
        }
        let l = super::geometry::dist2(line[seg], line[seg + 1]);
        let t = if l > 0.0 {
            ((s - acc) / l).clamp(0.0, 1.0)
        } else {
            0.0
        };
        let p = [
            line[seg][0] + t * (line[seg + 1][0] - line[seg][0]),
            line[seg][1] + t * (line[seg + 1][1] - line[seg][1]),
        ];
        out.push((if k == n { line[line.len() - 1] } else { p }, s));
    }
    out
}

impl CompiledMap {
    pub fn compile(map: &LaneletMap, graph: &RoutingGraph, opts: &CompileOptions) -> CompiledMap {
        let mut c = CompiledMap {
            origin: match map.frame {
                super::lanelet::Frame::Utm { lat, lon } => Some((lat, lon)),
                super::lanelet::Frame::LocalTags => None,
            },
            segment_max_m: opts.segment_max_m,
            point_id: map.points.iter().map(|p| p.id).collect(),
            point_xy: map.points.iter().map(|p| [p.x, p.y]).collect(),
            ..CompiledMap::default()
        };
        // Lanelets in the map's order (ascending id). Per lanelet the pool holds left bound, right bound and
        // centre line back to back; `lanelet_left` has one more entry, the end of the last centre line.
        for (i, l) in map.lanelets.iter().enumerate() {
            let i = i as u32;
            c.lanelet_id.push(l.id);
            let st = tag(&l.tags, "subtype").unwrap_or("");
            c.lanelet_subtype.push(
                SUBTYPES
                    .iter()
                    .position(|s| *s == st)
                    .map_or(SUBTYPE_OTHER, |p| p as i64),
            );
            let mut pass = 0;
            for p in [
                Participant::Vehicle,
                Participant::Pedestrian,
                Participant::Bicycle,
            ] {
                for inv in [false, true] {
                    if can_pass(
                        map,
                        LaneletRef {
                            index: i,
                            inverted: inv,
                        },
                        p,
                    ) {
                        pass |= pass_bit(p, inv);
                    }
                }
            }
            c.lanelet_pass.push(pass);
            c.lanelet_left_ls
                .push(map.linestrings[l.left.ls as usize].id);
            c.lanelet_right_ls
                .push(map.linestrings[l.right.ls as usize].id);
            let center: Vec<P2> = lanelet_centerline(map, i)
                .iter()
                .map(|p| [p[0], p[1]])
                .collect();
            c.lanelet_length.push(length2d(&center));
            c.lanelet_left.push(c.pool.len() as i64);
            c.pool.extend(map.bound_xy(l.left));
            c.lanelet_right.push(c.pool.len() as i64);
            c.pool.extend(map.bound_xy(l.right));
            c.lanelet_center.push(c.pool.len() as i64);
            c.pool.extend(center);
        }
        c.lanelet_left.push(c.pool.len() as i64);
        let n = map.lanelets.len();

        for &r in &graph.vertices {
            c.vertex.push([i64::from(r.index), i64::from(r.inverted)]);
        }
        c.edge_ptr.push(0);
        for out in &graph.out {
            for e in out {
                c.edge.push([i64::from(e.to), relation_code(e.relation)]);
                c.edge_cost.push(e.cost);
            }
            c.edge_ptr.push(c.edge.len() as i64);
        }

        c.segment_ptr.push(0);
        for i in 0..n {
            let center = c.center(i).to_vec();
            let len = length2d(&center);
            let pieces = if len > 0.0 {
                (len / opts.segment_max_m).ceil().max(1.0) as usize
            } else {
                0
            };
            let cuts = resample(&center, pieces);
            for w in cuts.windows(2) {
                let ((a, sa), (b, sb)) = (w[0], w[1]);
                let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
                let norm = (dx * dx + dy * dy).sqrt();
                let d = if norm > 0.0 {
                    [dx / norm, dy / norm]
                } else {
                    [1.0, 0.0]
                };
                c.segment
                    .push([(a[0] + b[0]) * 0.5, (a[1] + b[1]) * 0.5, d[0], d[1]]);
                c.segment_s.push([sa, sb]);
                c.segment_lanelet.push(i as i64);
            }
            c.segment_ptr.push(c.segment.len() as i64);
        }
        let seg_boxes: Vec<[f64; 4]> = c.segment.iter().map(|s| [s[0], s[1], s[0], s[1]]).collect();
        c.segment_grid = Grid::build(&seg_boxes, opts.grid_cell_m);

        // Raster primitives.
        c.prim_ptr.push(c.pool.len() as i64);
        let mut boxes = Vec::new();
        let mut prim =
            |c: &mut CompiledMap, layers: i64, polygon: bool, width: f64, pts: Vec<P2>| {
                if pts.len() < if polygon { 3 } else { 2 } || layers == 0 {
                    return;
                }
                boxes.push(super::geometry::bbox(&pts));
                c.prim_layers.push(layers);
                c.prim_polygon.push(i64::from(polygon));
                c.prim_width.push(width);
                c.pool.extend(pts);
                c.prim_ptr.push(c.pool.len() as i64);
            };
        let bit = |l: Layer| 1i64 << (l as usize);
        for (i, l) in map.lanelets.iter().enumerate() {
            let st = tag(&l.tags, "subtype").unwrap_or("");
            let vehicle = c.lanelet_pass[i]
                & (pass_bit(Participant::Vehicle, false) | pass_bit(Participant::Vehicle, true))
                != 0;
            let mut layers = 0;
            if vehicle {
                layers |= bit(Layer::Drivable) | bit(Layer::Lane);
            }
            layers |= match st {
                "crosswalk" => bit(Layer::Crosswalk),
                "walkway" => bit(Layer::Walkway),
                "bicycle_lane" => bit(Layer::BicycleLane),
                "parking" => bit(Layer::Parking),
                _ => 0,
            };
            let mut poly = map.bound_xy(l.left);
            poly.extend(map.bound_xy(l.right).into_iter().rev());
            prim(&mut c, layers, true, 0.0, poly);
        }
        for a in &map.areas {
            let kind = tag(&a.tags, "subtype").unwrap_or("");
            let layers = match kind {
                "parking" => bit(Layer::Drivable) | bit(Layer::Parking),
                "exit" => bit(Layer::Drivable),
                "walkway" => bit(Layer::Walkway),
                _ => 0,
            };
            let pts: Vec<P2> = a
                .outer
                .iter()
                .map(|&p| [map.points[p as usize].x, map.points[p as usize].y])
                .collect();
            prim(&mut c, layers, true, 0.0, pts.clone());
            c.area_id.push(a.id);
            c.area_kind.push(area_kind_code(kind));
        }
        for ls in &map.linestrings {
            let (t, st) = ls.kind();
            let layers = match (t, st) {
                ("stop_line", _) => bit(Layer::StopLine),
                ("curbstone" | "road_border" | "wall" | "fence" | "guard_rail", _) => {
                    bit(Layer::RoadBorder)
                }
                ("line_thin" | "line_thick", "dashed" | "dashed_solid" | "solid_dashed") => {
                    bit(Layer::LaneDividerDashed)
                }
                ("line_thin" | "line_thick", "solid" | "solid_solid") => {
                    bit(Layer::LaneDividerSolid)
                }
                _ => 0,
            };
            let pts: Vec<P2> = ls
                .points
                .iter()
                .map(|&p| [map.points[p as usize].x, map.points[p as usize].y])
                .collect();
            prim(&mut c, layers, false, LINE_WIDTH_M, pts);
        }
        c.prim_grid = Grid::build(&boxes, opts.raster_cell_m);

        // Line strings and areas for rendering.
        c.ls_ptr.push(c.pool.len() as i64);
        for ls in &map.linestrings {
            let (t, st) = ls.kind();
            c.ls_id.push(ls.id);
            c.ls_kind.push(line_kind_code(t));
            c.ls_dashed.push(i64::from(st.contains("dashed")));
            c.pool.extend(
                ls.points
                    .iter()
                    .map(|&p| [map.points[p as usize].x, map.points[p as usize].y]),
            );
            c.ls_ptr.push(c.pool.len() as i64);
        }
        c.area_ptr.push(c.pool.len() as i64);
        for a in &map.areas {
            c.pool.extend(
                a.outer
                    .iter()
                    .map(|&p| [map.points[p as usize].x, map.points[p as usize].y]),
            );
            c.area_ptr.push(c.pool.len() as i64);
        }
        c
    }

    /// The map segment nearest to `p` (by its node, the chord midpoint) and the distance; `None` for a map
    /// without segments. Searches grid rings outwards until no closer segment can exist.
    pub fn nearest_segment(&self, p: P2) -> Option<(usize, f64)> {
        let g = &self.segment_grid;
        if self.segment.is_empty() {
            return None;
        }
        let (cx, cy) = g.cell_of(p[0], p[1]);
        let mut best: Option<(usize, f64)> = None;
        let max_ring = g.nx.max(g.ny);
        for ring in 0..=max_ring {
            // Every point outside the rings searched so far is at least this far from `p`.
            if let Some((_, d)) = best {
                let outside = self.ring_clearance(p, cx, cy, ring);
                if d <= outside {
                    break;
                }
            }
            for (x, y) in ring_cells(cx, cy, ring, g.nx, g.ny) {
                let cell = y * g.nx + x;
                for &i in &g.items[g.ptr[cell] as usize..g.ptr[cell + 1] as usize] {
                    let s = &self.segment[i as usize];
                    let d = libm::hypot(s[0] - p[0], s[1] - p[1]);
                    // Ties go to the lower index, so the answer does not depend on the visiting order.
                    if best.is_none_or(|(bi, bd)| d < bd || (d == bd && (i as usize) < bi)) {
                        best = Some((i as usize, d));
                    }
                }
            }
        }
        best
    }

    /// Whether some map segment's node lies within `radius` of `p`. Bounded work: only the cells of the square of
    /// side `2 radius` around `p` are visited, and a point beyond the grid by more than `radius` visits none.
    pub fn has_segment_within(&self, p: P2, radius: f64) -> bool {
        let g = &self.segment_grid;
        if self.segment.is_empty() || !(radius >= 0.0) || !p[0].is_finite() || !p[1].is_finite() {
            return false;
        }
        let (gx1, gy1) = (g.x0 + g.nx as f64 * g.cell, g.y0 + g.ny as f64 * g.cell);
        if p[0] + radius < g.x0
            || p[0] - radius > gx1
            || p[1] + radius < g.y0
            || p[1] - radius > gy1
        {
            return false;
        }
        let (x0, y0) = g.cell_of(p[0] - radius, p[1] - radius);
        let (x1, y1) = g.cell_of(p[0] + radius, p[1] + radius);
        (y0..=y1).any(|y| {
            (x0..=x1).any(|x| {
                let cell = y * g.nx + x;
                g.items[g.ptr[cell] as usize..g.ptr[cell + 1] as usize]
                    .iter()
                    .any(|&i| {
                        let s = &self.segment[i as usize];
                        libm::hypot(s[0] - p[0], s[1] - p[1]) <= radius
                    })
            })
        })
    }

    /// Distance from `p` to the outside of the square of cells within `ring - 1` of `(cx, cy)`; a point in an
    /// unsearched cell is at least this far away.
    fn ring_clearance(&self, p: P2, cx: usize, cy: usize, ring: usize) -> f64 {
        let g = &self.segment_grid;
        if ring == 0 {
            return 0.0;
        }
        let r = (ring - 1) as f64;
        let x0 = g.x0 + (cx as f64 - r) * g.cell;
        let x1 = g.x0 + (cx as f64 + r + 1.0) * g.cell;
        let y0 = g.y0 + (cy as f64 - r) * g.cell;
        let y1 = g.y0 + (cy as f64 + r + 1.0) * g.cell;
        // Clamped points (outside the grid) are treated as at the grid's edge: the clearance is never overstated.
        (p[0] - x0)
            .min(x1 - p[0])
            .min(p[1] - y0)
            .min(y1 - p[1])
            .max(0.0)
    }

    /// Indices of the segments whose node lies within `radius` of `p`, ascending, into `out` (cleared first; no
    /// allocation once `out` has the capacity).
    pub fn segments_within(&self, p: P2, radius: f64, out: &mut Vec<u32>) {
        out.clear();
        let g = &self.segment_grid;
        if self.segment.is_empty() || !(radius >= 0.0) {
            return;
        }
        let (x0, y0) = g.cell_of(p[0] - radius, p[1] - radius);
        let (x1, y1) = g.cell_of(p[0] + radius, p[1] + radius);
        for y in y0..=y1 {
            for x in x0..=x1 {
                let cell = y * g.nx + x;
                for &i in &g.items[g.ptr[cell] as usize..g.ptr[cell + 1] as usize] {
                    let s = &self.segment[i as usize];
                    if libm::hypot(s[0] - p[0], s[1] - p[1]) <= radius {
                        out.push(i as u32);
                    }
                }
            }
        }
        out.sort_unstable();
    }

    /// The raster primitives, borrowed for [`super::raster::render_patch`].
    pub fn primitives(&self) -> super::raster::Primitives<'_> {
        super::raster::Primitives {
            pool: &self.pool,
            layers: &self.prim_layers,
            polygon: &self.prim_polygon,
            width: &self.prim_width,
            ptr: &self.prim_ptr,
            grid: &self.prim_grid,
        }
    }

    pub fn num_lanelets(&self) -> usize {
        self.lanelet_id.len()
    }

    /// Bounds and centre line of lanelet `i` (the three polylines are consecutive in the pool).
    pub fn left(&self, i: usize) -> &[P2] {
        &self.pool[self.lanelet_left[i] as usize..self.lanelet_right[i] as usize]
    }

    pub fn right(&self, i: usize) -> &[P2] {
        &self.pool[self.lanelet_right[i] as usize..self.lanelet_center[i] as usize]
    }

    pub fn center(&self, i: usize) -> &[P2] {
        &self.pool[self.lanelet_center[i] as usize..self.lanelet_left[i + 1] as usize]
    }
}
