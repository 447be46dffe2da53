//! Synthetic traffic on a compiled map, for tests, benchmarks and the demo: vehicles drive along vehicle
//! lanelets' centre lines (choosing among successors at the end of a lanelet) at constant speed; pedestrians walk
//! straight lines near the road. Tracks are sampled at a frame rate and returned as [`Tracks`] (the INTERACTION
//! layout), so that they can be written and read back like recorded data. Deterministic per seed.

use super::mapgraph::{point_at, MapGraph, NONE};
use super::tracks::{TrackRow, Tracks};
use crate::map::compiled::{relation_from_code, CompiledMap};
use crate::map::routing::Relation;
use crate::rng::Rng;

/// What to simulate.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrafficSpec {
    pub vehicles: usize,
    pub pedestrians: usize,
    pub seed: u64,
    /// Duration (s) and frame rate (Hz).
    pub duration_s: f64,
    pub rate_hz: f64,
    /// Agents start within this distance of `center` (map frame).
    pub center: [f64; 2],
    pub radius_m: f64,
}

/// Simulated tracks (see the module docs). Vehicle ids count from 1, pedestrian ids are negative.
pub fn simulate(map: &CompiledMap, mg: &MapGraph, spec: &TrafficSpec) -> Tracks {
    let mut rng = Rng::new(spec.seed);
    let mut t = Tracks { rows: Vec::new(), classes: vec!["car".into(), "pedestrian/bicycle".into()] };
    let frames = (spec.duration_s * spec.rate_hz).round() as usize + 1;
    let dt_ms = (1000.0 / spec.rate_hz).round() as i64;
    // Vehicle starts: forward vertices of lanelets near the centre.
    let starts: Vec<u32> = (0..map.num_lanelets())
        .filter(|&l| mg.vertex[l] != NONE && map.lanelet_length[l] > 1.0)
        .filter(|&l| {
            let c = map.center(l);
            c.iter().any(|p| (p[0] - spec.center[0]).hypot(p[1] - spec.center[1]) < spec.radius_m)
        })
        .map(|l| mg.vertex[l])
        .collect();
    let next = |v: u32, rng: &mut Rng| -> Option<u32> {
        let (a, b) = (map.edge_ptr[v as usize] as usize, map.edge_ptr[v as usize + 1] as usize);
        let succ: Vec<u32> = map.edge[a..b].iter().filter(|e| relation_from_code(e[1]) == Some(Relation::Successor)).map(|e| e[0] as u32).collect();
        (!succ.is_empty()).then(|| succ[rng.below(succ.len())])
    };
    for id in 0..spec.vehicles {
        if starts.is_empty() {
            break;
        }
        let mut v = starts[rng.below(starts.len())];
        let speed = rng.range(3.0, 14.0);
        let mut s = rng.range(0.0, 1.0) * map.lanelet_length[map.vertex[v as usize][0] as usize];
        let (length, width) = (rng.range(3.8, 5.2), rng.range(1.7, 2.0));
        for f in 0..frames {
            let l = map.vertex[v as usize][0] as usize;
            let inv = map.vertex[v as usize][1] == 1;
            let len = map.lanelet_length[l];
            let at = if inv { len - s } else { s };
            let (p, d) = point_at(map.center(l), mg.center_s(l), at);
            let d = if inv { [-d[0], -d[1]] } else { d };
            let yaw = d[1].atan2(d[0]);
            let (vx, vy) = (speed * d[0], speed * d[1]);
            t.rows.push(TrackRow { id: id as i64 + 1, timestamp_ms: f as i64 * dt_ms, class: 0, x: p[0], y: p[1], vx, vy, yaw, length, width });
            s += speed / spec.rate_hz;
            while s > map.lanelet_length[map.vertex[v as usize][0] as usize] {
                s -= map.lanelet_length[map.vertex[v as usize][0] as usize];
                match next(v, &mut rng) {
                    Some(u) => v = u,
                    None => {
                        s = map.lanelet_length[map.vertex[v as usize][0] as usize];
                        break;
                    }
                }
            }
        }
    }
    for k in 0..spec.pedestrians {
        let a = rng.range(0.0, std::f64::consts::TAU);
        let r = rng.range(0.0, spec.radius_m);
        let (mut x, mut y) = (spec.center[0] + r * a.cos(), spec.center[1] + r * a.sin());
        let h = rng.range(-std::f64::consts::PI, std::f64::consts::PI);
        let speed = rng.range(0.8, 1.6);
        let (vx, vy) = (speed * h.cos(), speed * h.sin());
        for f in 0..frames {
            t.rows.push(TrackRow { id: -(k as i64 + 1), timestamp_ms: f as i64 * dt_ms, class: 1, x, y, vx, vy, yaw: h, length: 0.6, width: 0.6 });
            x += vx / spec.rate_hz;
            y += vy / spec.rate_hz;
        }
    }
    t.rows.sort_by_key(|r| (r.timestamp_ms, r.id));
    t
}
