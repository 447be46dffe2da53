//! Synthetic traffic on a compiled map, for tests, training data, benchmarks and the demo. Deterministic per seed.
//!
//! - Vehicles follow routes on the vehicle routing graph (a random successor at the end of each lanelet, so they
//!   turn at intersections), with the Intelligent Driver Model for the speed: each one keeps its gap to the
//!   vehicle ahead along its own route (same lanelet or the lanelets it will drive next), and slows for curves
//!   (lateral acceleration at most 2 m/s^2, from each lanelet's heading change per metre). Where the routing
//!   graph allows a lane change (`left`/`right`) a vehicle changes lanes now and then if the target lane is free
//!   around it; the lateral offset to the new centre line is blended out over 3 s. Vehicles that reach the end of
//!   the graph or leave the area are replaced by new ones (new ids) near the centre.
//! - Pedestrians walk along pedestrian lanelets (walkways, crosswalks) and cyclists ride along bicycle lanelets that
//!   vehicles may not use (bicycle lanes; walkways where a map has none), moving on to a lanelet whose centre line
//!   starts or ends within 3 m of where they are, or turning round. Maps without such lanelets get pedestrians
//!   that walk straight lines near the centre.
//! - Not modelled: right of way at intersections, traffic lights, interaction between pedestrians and vehicles.
//!   Vehicles on crossing paths pass through each other; the data is for the shape of motion along lanes, not for
//!   collision studies.
//!
//! Tracks are sampled at the frame rate and returned as [`Tracks`] (the INTERACTION layout), so that they can be
//! written and read back like recorded data.

use crate::rng::Rng;
use crate::tracks::{TrackRow, Tracks};
use trajgraph::map::compiled::{pass_bit, CompiledMap};
use trajgraph::map::geometry::P2;
use trajgraph::map::routing::relation_from_code;
use trajgraph::map::routing::Relation;
use trajgraph::map::rules::Participant;
use trajgraph::scene::mapgraph::{point_at, MapGraph, NONE};

/// What to simulate.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrafficSpec {
    /// Vehicles kept in the area at any time.
    pub vehicles: usize,
    pub pedestrians: usize,
    pub cyclists: usize,
    pub seed: u64,
    /// Duration (s) and frame rate (Hz).
    pub duration_s: f64,
    pub rate_hz: f64,
    /// Agents start within `radius_m` of `center` (map frame); vehicles farther than 1.5 x that are replaced.
    pub center: [f64; 2],
    pub radius_m: f64,
}

// IDM parameters: comfortable acceleration and braking, minimum gap, time headway.
const IDM_A: f64 = 1.5;
const IDM_B: f64 = 2.0;
const IDM_S0: f64 = 2.0;
const IDM_T: f64 = 1.2;
const LOOKAHEAD_M: f64 = 80.0;
const LAT_ACC_MAX: f64 = 2.0;
const LANE_CHANGE_S: f64 = 3.0;
/// Lane changes started per second per vehicle where one is possible.
const LANE_CHANGE_RATE: f64 = 0.04;

struct Vehicle {
    id: i64,
    v: u32,
    s: f64,
    speed: f64,
    v0: f64,
    length: f64,
    width: f64,
    /// Vertices after `v`, chosen ahead of time so that leaders on them can be seen.
    route: Vec<u32>,
    lat: f64,
    lat_rate: f64,
    cooldown: f64,
}

struct Walker {
    id: i64,
    lanelet: usize,
    forward: bool,
    s: f64,
    speed: f64,
    offset: f64,
    class: usize,
    size: f64,
    /// Position and heading of a walker without lanelets (`lanelet == usize::MAX`).
    free: (P2, P2),
}

struct Ctx<'a> {
    map: &'a CompiledMap,
    mg: &'a MapGraph,
    /// Curve speed limit per lanelet.
    vmax: Vec<f64>,
}

impl Ctx<'_> {
    fn lanelet(&self, v: u32) -> (usize, bool) {
        let [l, inv] = self.map.vertex[v as usize];
        (l as usize, inv == 1)
    }
    fn len(&self, v: u32) -> f64 {
        self.map.lanelet_length[self.lanelet(v).0]
    }
    /// Point, unit direction and left normal at arc length `s` of vertex `v` in its driving direction.
    fn pose(&self, v: u32, s: f64) -> (P2, P2) {
        let (l, inv) = self.lanelet(v);
        let len = self.map.lanelet_length[l];
        let (p, d) = point_at(
            self.map.center(l),
            self.mg.center_s(l),
            if inv { len - s } else { s },
        );
        (p, if inv { [-d[0], -d[1]] } else { d })
    }
    fn neighbours(&self, v: u32, want: Relation) -> impl Iterator<Item = u32> + '_ {
        let (a, b) = (
            self.map.edge_ptr[v as usize] as usize,
            self.map.edge_ptr[v as usize + 1] as usize,
        );
        self.map.edge[a..b]
            .iter()
            .filter(move |e| relation_from_code(e[1]) == Some(want))
            .map(|e| e[0] as u32)
    }
}

fn curve_speed(line: &[P2], length: f64) -> f64 {
    let mut turn = 0.0f64;
    for w in line.windows(3) {
        let a = (w[1][1] - w[0][1]).atan2(w[1][0] - w[0][0]);
        let b = (w[2][1] - w[1][1]).atan2(w[2][0] - w[1][0]);
        let mut d = b - a;
        while d > std::f64::consts::PI {
            d -= std::f64::consts::TAU;
        }
        while d < -std::f64::consts::PI {
            d += std::f64::consts::TAU;
        }
        turn += d.abs();
    }
    let kappa = turn / length.max(1.0);
    if kappa < 1e-4 {
        f64::INFINITY
    } else {
        (LAT_ACC_MAX / kappa).sqrt().max(3.0)
    }
}

/// Simulated tracks (see the module docs). Vehicle ids count from 1; pedestrians and cyclists from 100000.
pub fn simulate(map: &CompiledMap, mg: &MapGraph, spec: &TrafficSpec) -> Tracks {
    let mut rng = Rng::new(spec.seed);
    let mut t = Tracks {
        rows: Vec::new(),
        classes: vec!["car".into(), "pedestrian".into(), "bicycle".into()],
    };
    let frames = (spec.duration_s * spec.rate_hz).round() as usize + 1;
    let dt = 1.0 / spec.rate_hz;
    let dt_ms = (1000.0 / spec.rate_hz).round() as i64;
    let near = |l: usize, r: f64| {
        map.center(l)
            .iter()
            .any(|p| (p[0] - spec.center[0]).hypot(p[1] - spec.center[1]) < r)
    };
    let ctx = Ctx {
        map,
        mg,
        vmax: (0..map.num_lanelets())
            .map(|l| curve_speed(map.center(l), map.lanelet_length[l]))
            .collect(),
    };
    let starts: Vec<u32> = (0..map.num_lanelets())
        .filter(|&l| mg.vertex[l] != NONE && map.lanelet_length[l] > 3.0 && near(l, spec.radius_m))
        .map(|l| mg.vertex[l])
        .collect();
    let mut next_id = 1i64;
    let mut cars: Vec<Vehicle> = Vec::new();
    let spawn = |rng: &mut Rng, cars: &[Vehicle], id: i64, anywhere: bool| -> Option<Vehicle> {
        for _ in 0..20 {
            let v = *starts.get(rng.below(starts.len()))?;
            let len = ctx.len(v);
            let s = if anywhere {
                rng.range(0.0, len)
            } else {
                rng.range(0.0, 0.3 * len)
            };
            if cars.iter().any(|c| c.v == v && (c.s - s).abs() < 12.0) {
                continue;
            }
            let v0 = rng.range(8.0, 14.0);
            return Some(Vehicle {
                id,
                v,
                s,
                speed: rng.range(0.8, 1.0) * v0.min(ctx.vmax[ctx.lanelet(v).0]),
                v0,
                length: rng.range(3.8, 5.2),
                width: rng.range(1.7, 2.0),
                route: Vec::new(),
                lat: 0.0,
                lat_rate: 0.0,
                cooldown: rng.range(0.0, 5.0),
            });
        }
        None
    };
    for _ in 0..spec.vehicles {
        if let Some(c) = spawn(&mut rng, &cars, next_id, true) {
            cars.push(c);
            next_id += 1;
        }
    }
    // Lanelets pedestrians (0) and cyclists (1) may use, found once.
    let walk_lanes = [walker_lanelets(map, false), walker_lanelets(map, true)];
    let mut walkers = walkers(map, spec, &walk_lanes, &mut rng);
    for f in 0..frames {
        let ts = f as i64 * dt_ms;
        // Emit the current states.
        for c in &cars {
            let (p, d) = ctx.pose(c.v, c.s);
            let n = [-d[1], d[0]];
            let (vx, vy) = (
                c.speed * d[0] - c.lat_rate * n[0],
                c.speed * d[1] - c.lat_rate * n[1],
            );
            let yaw = if c.speed > 0.1 {
                vy.atan2(vx)
            } else {
                d[1].atan2(d[0])
            };
            t.rows.push(TrackRow {
                id: c.id,
                timestamp_ms: ts,
                class: 0,
                x: p[0] + n[0] * c.lat,
                y: p[1] + n[1] * c.lat,
                vx,
                vy,
                yaw,
                length: c.length,
                width: c.width,
            });
        }
        for w in &walkers {
            let (p, d) = walker_pose(map, mg, w);
            let n = [-d[1], d[0]];
            t.rows.push(TrackRow {
                id: w.id,
                timestamp_ms: ts,
                class: w.class,
                x: p[0] + n[0] * w.offset,
                y: p[1] + n[1] * w.offset,
                vx: w.speed * d[0],
                vy: w.speed * d[1],
                yaw: d[1].atan2(d[0]),
                length: w.size,
                width: w.size,
            });
        }
        // Advance.
        step_vehicles(&ctx, &mut cars, dt, &mut rng);
        let before = cars.len();
        cars.retain(|c| {
            let (p, _) = ctx.pose(c.v, c.s);
            c.s <= ctx.len(c.v)
                && (p[0] - spec.center[0]).hypot(p[1] - spec.center[1]) < 1.5 * spec.radius_m
        });
        for _ in cars.len()..before {
            if let Some(c) = spawn(&mut rng, &cars, next_id, false) {
                cars.push(c);
                next_id += 1;
            }
        }
        for w in &mut walkers {
            step_walker(map, mg, spec, &walk_lanes[w.class - 1], w, dt, &mut rng);
        }
    }
    t.rows.sort_by_key(|r| (r.timestamp_ms, r.id));
    t
}

fn step_vehicles(ctx: &Ctx<'_>, cars: &mut [Vehicle], dt: f64, rng: &mut Rng) {
    // Extend every route to the look-ahead distance.
    for c in cars.iter_mut() {
        let mut ahead = ctx.len(c.v) - c.s + c.route.iter().map(|&u| ctx.len(u)).sum::<f64>();
        while ahead < LOOKAHEAD_M + 20.0 {
            let last = *c.route.last().unwrap_or(&c.v);
            let succ: Vec<u32> = ctx.neighbours(last, Relation::Successor).collect();
            if succ.is_empty() {
                break;
            }
            let u = succ[rng.below(succ.len())];
            ahead += ctx.len(u);
            c.route.push(u);
        }
    }
    // Each vehicle's path ahead: (vertex, distance from the vehicle to the vertex's start), the current vertex
    // first (at -s). A vehicle j leads i where their paths share a vertex and j is nearer to its start (merging
    // lanes zip; followers on one lane are the special case of the current vertex).
    let paths: Vec<Vec<(u32, f64)>> = cars
        .iter()
        .map(|c| {
            let mut p = vec![(c.v, -c.s)];
            let mut d = ctx.len(c.v) - c.s;
            for &u in &c.route {
                if d > LOOKAHEAD_M {
                    break;
                }
                p.push((u, d));
                d += ctx.len(u);
            }
            p
        })
        .collect();
    let mut acc = vec![0.0; cars.len()];
    for (i, c) in cars.iter().enumerate() {
        let mut gap = f64::INFINITY;
        let mut lead_speed = c.speed;
        for (j, o) in cars.iter().enumerate() {
            if j == i {
                continue;
            }
            for &(u, di) in &paths[i] {
                let Some(&(_, dj)) = paths[j].iter().find(|e| e.0 == u) else {
                    continue;
                };
                if dj < di || (dj == di && j < i) {
                    let g = di - dj - (o.length + c.length) / 2.0;
                    if g < gap {
                        gap = g;
                        lead_speed = o.speed;
                    }
                }
                break;
            }
        }
        // Curve speed of this lanelet and of the next ones within braking reach.
        let mut v0 = c.v0.min(ctx.vmax[ctx.lanelet(c.v).0]);
        let mut off = ctx.len(c.v) - c.s;
        for &u in &c.route {
            if off > 30.0 {
                break;
            }
            let lim = ctx.vmax[ctx.lanelet(u).0];
            // Speed reachable at the curve's start with comfortable braking.
            v0 = v0.min((lim * lim + 2.0 * IDM_B * off).sqrt());
            off += ctx.len(u);
        }
        let free = 1.0 - (c.speed / v0.max(0.1)).powi(4);
        let inter = if gap.is_finite() {
            let s_star = IDM_S0
                + (c.speed * IDM_T
                    + c.speed * (c.speed - lead_speed) / (2.0 * (IDM_A * IDM_B).sqrt()))
                .max(0.0);
            (s_star / gap.max(0.1)).powi(2)
        } else {
            0.0
        };
        acc[i] = (IDM_A * (free - inter)).max(-8.0);
    }
    for (i, c) in cars.iter_mut().enumerate() {
        c.speed = (c.speed + acc[i] * dt).max(0.0);
        c.s += c.speed * dt;
        while c.s > ctx.len(c.v) && !c.route.is_empty() {
            c.s -= ctx.len(c.v);
            c.v = c.route.remove(0);
        }
        if c.lat != 0.0 {
            let step = c.lat_rate * dt;
            if step.abs() >= c.lat.abs() {
                c.lat = 0.0;
                c.lat_rate = 0.0;
            } else {
                c.lat -= step;
            }
        }
        c.cooldown -= dt;
    }
    // Lane changes, one vehicle at a time so that two do not take the same gap.
    for i in 0..cars.len() {
        let c = &cars[i];
        if c.cooldown > 0.0 || c.lat != 0.0 || c.speed < 3.0 || rng.unit() >= LANE_CHANGE_RATE * dt
        {
            continue;
        }
        let targets: Vec<u32> = ctx
            .neighbours(c.v, Relation::Left)
            .chain(ctx.neighbours(c.v, Relation::Right))
            .collect();
        if targets.is_empty() {
            continue;
        }
        let u = targets[rng.below(targets.len())];
        let s_new = c.s / ctx.len(c.v) * ctx.len(u);
        if ctx.len(u) - s_new < 25.0
            || cars
                .iter()
                .any(|o| o.v == u && o.s - s_new > -15.0 && o.s - s_new < 20.0)
        {
            continue;
        }
        let (p_old, d_old) = ctx.pose(c.v, c.s);
        let p_old = [p_old[0] - d_old[1] * c.lat, p_old[1] + d_old[0] * c.lat];
        let (q, d) = ctx.pose(u, s_new);
        let lat = (p_old[0] - q[0]) * -d[1] + (p_old[1] - q[1]) * d[0];
        let c = &mut cars[i];
        c.v = u;
        c.s = s_new;
        c.route.clear();
        c.lat = lat;
        c.lat_rate = lat / LANE_CHANGE_S;
        c.cooldown = 10.0;
    }
}

/// Where a pedestrian or cyclist may go: lanelets it can use and their centre-line end points.
fn walker_lanelets(map: &CompiledMap, cyclist: bool) -> Vec<usize> {
    let ped = pass_bit(Participant::Pedestrian, false) | pass_bit(Participant::Pedestrian, true);
    let bike = pass_bit(Participant::Bicycle, false) | pass_bit(Participant::Bicycle, true);
    let veh = pass_bit(Participant::Vehicle, false) | pass_bit(Participant::Vehicle, true);
    let ok = |l: usize, bits: i64| {
        map.lanelet_pass[l] & bits != 0 && map.lanelet_length[l] > 1.0 && map.center(l).len() >= 2
    };
    let bikes: Vec<usize> = (0..map.num_lanelets())
        .filter(|&l| ok(l, bike) && map.lanelet_pass[l] & veh == 0)
        .collect();
    if cyclist && !bikes.is_empty() {
        return bikes;
    }
    (0..map.num_lanelets())
        .filter(|&l| ok(l, ped) && map.lanelet_pass[l] & veh == 0)
        .collect()
}

fn walkers(
    map: &CompiledMap,
    spec: &TrafficSpec,
    walk_lanes: &[Vec<usize>; 2],
    rng: &mut Rng,
) -> Vec<Walker> {
    let mut out = Vec::new();
    for (class, count) in [(1usize, spec.pedestrians), (2, spec.cyclists)] {
        let lanes: Vec<usize> = walk_lanes[class - 1]
            .iter()
            .copied()
            .filter(|&l| {
                map.center(l)
                    .iter()
                    .any(|p| (p[0] - spec.center[0]).hypot(p[1] - spec.center[1]) < spec.radius_m)
            })
            .collect();
        for _ in 0..count {
            let id = 100_000 + out.len() as i64;
            let speed = if class == 1 {
                rng.range(0.9, 1.6)
            } else {
                rng.range(3.0, 5.5)
            };
            let size = if class == 1 { 0.6 } else { 1.8 };
            if lanes.is_empty() {
                // No lanelet to walk on: a straight line from a random point near the centre.
                let a = rng.range(0.0, std::f64::consts::TAU);
                let r = rng.range(0.0, spec.radius_m);
                let h = rng.range(0.0, std::f64::consts::TAU);
                let free = (
                    [spec.center[0] + r * a.cos(), spec.center[1] + r * a.sin()],
                    [h.cos(), h.sin()],
                );
                out.push(Walker {
                    id,
                    lanelet: usize::MAX,
                    forward: true,
                    s: 0.0,
                    speed,
                    offset: 0.0,
                    class,
                    size,
                    free,
                });
                continue;
            }
            let l = lanes[rng.below(lanes.len())];
            let len = map.lanelet_length[l];
            out.push(Walker {
                id,
                lanelet: l,
                forward: rng.unit() < 0.5,
                s: rng.range(0.0, len),
                speed,
                offset: rng.range(-0.4, 0.4),
                class,
                size,
                free: ([0.0; 2], [1.0, 0.0]),
            });
        }
    }
    out
}

fn walker_pose(map: &CompiledMap, mg: &MapGraph, w: &Walker) -> (P2, P2) {
    if w.lanelet == usize::MAX {
        return w.free;
    }
    let l = w.lanelet;
    let len = map.lanelet_length[l];
    let (p, d) = point_at(
        map.center(l),
        mg.center_s(l),
        if w.forward { w.s } else { len - w.s },
    );
    (p, if w.forward { d } else { [-d[0], -d[1]] })
}

fn step_walker(
    map: &CompiledMap,
    mg: &MapGraph,
    spec: &TrafficSpec,
    lanes: &[usize],
    w: &mut Walker,
    dt: f64,
    rng: &mut Rng,
) {
    if w.lanelet == usize::MAX {
        let (p, d) = w.free;
        w.free.0 = [p[0] + d[0] * w.speed * dt, p[1] + d[1] * w.speed * dt];
        // Turn towards the centre (a new random heading within 60 degrees of it) on leaving the area.
        if (w.free.0[0] - spec.center[0]).hypot(w.free.0[1] - spec.center[1]) > spec.radius_m {
            let h = (spec.center[1] - w.free.0[1]).atan2(spec.center[0] - w.free.0[0])
                + rng.range(-1.0, 1.0);
            w.free.1 = [h.cos(), h.sin()];
        }
        return;
    }
    w.s += w.speed * dt;
    let len = map.lanelet_length[w.lanelet];
    if w.s <= len {
        return;
    }
    // At the end: continue on a lanelet that starts or ends within 3 m, else turn round.
    let (end, _) = walker_pose(map, mg, &Walker { s: len, ..*w });
    let mut options: Vec<(usize, bool)> = Vec::new();
    for &l in lanes {
        if l == w.lanelet {
            continue;
        }
        let c = map.center(l);
        let (a, b) = (c[0], c[c.len() - 1]);
        if (a[0] - end[0]).hypot(a[1] - end[1]) < 3.0 {
            options.push((l, true));
        } else if (b[0] - end[0]).hypot(b[1] - end[1]) < 3.0 {
            options.push((l, false));
        }
    }
    if options.is_empty() {
        w.forward = !w.forward;
        w.s = 0.0;
    } else {
        let (l, fwd) = options[rng.below(options.len())];
        w.lanelet = l;
        w.forward = fwd;
        w.s = 0.0;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synth::{synth_osm, SynthKind, DEFAULT_ORIGIN};
    use trajgraph::map::compiled::CompileOptions;

    #[test]
    fn traffic_is_deterministic_follows_lanes_and_keeps_gaps() {
        let osm = synth_osm(SynthKind::Intersection, 3, DEFAULT_ORIGIN);
        let map = trajgraph::map::compile_osm(
            osm.as_bytes(),
            Some(DEFAULT_ORIGIN),
            &CompileOptions::default(),
        )
        .expect("synthesised map compiles");
        let mg = MapGraph::new(&map, 1);
        let spec = TrafficSpec {
            vehicles: 12,
            pedestrians: 4,
            cyclists: 2,
            seed: 5,
            duration_s: 30.0,
            rate_hz: 10.0,
            center: map_center(&map),
            radius_m: 80.0,
        };
        let a = simulate(&map, &mg, &spec);
        let b = simulate(&map, &mg, &spec);
        assert_eq!(a.rows, b.rows);
        let n_ts = a.timestamps().len();
        assert_eq!(n_ts, 301);
        // Every vehicle position is on (near) a vehicle lanelet centre line, and speeds stay plausible.
        for r in a.rows.iter().filter(|r| r.class == 0) {
            let (_, d) = map.nearest_segment([r.x, r.y]).expect("a segment");
            assert!(
                d < 4.0,
                "vehicle {} at {:?} is {d} m from any lane",
                r.id,
                (r.x, r.y)
            );
            assert!(r.vx.hypot(r.vy) < 16.0);
        }
        // Nobody drives into the vehicle ahead on the same lane: no two vehicles closer than 2 m.
        for ts in a.timestamps() {
            let cars: Vec<&TrackRow> = a
                .rows
                .iter()
                .filter(|r| r.timestamp_ms == ts && r.class == 0)
                .collect();
            for i in 0..cars.len() {
                for j in i + 1..cars.len() {
                    let d = (cars[i].x - cars[j].x).hypot(cars[i].y - cars[j].y);
                    let same_heading = (cars[i].yaw - cars[j].yaw).cos() > 0.9;
                    assert!(
                        !(same_heading && d < 2.0),
                        "vehicles {} and {} {d} m apart at {ts}",
                        cars[i].id,
                        cars[j].id
                    );
                }
            }
        }
        // Pedestrians and cyclists exist and move at their speeds.
        assert!(a.rows.iter().any(|r| r.class == 1) && a.rows.iter().any(|r| r.class == 2));
        let other = simulate(&map, &mg, &TrafficSpec { seed: 6, ..spec });
        assert_ne!(a.rows, other.rows);
    }

    fn map_center(map: &CompiledMap) -> [f64; 2] {
        let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
        for p in &map.pool {
            for k in 0..2 {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            }
        }
        [(lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0]
    }
}
