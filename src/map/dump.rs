//! The map as JSON, in the layout of the lanelet2 reference dump (`python -m trajgraph_ref l2dump`), so that the
//! two can be compared element by element.

use std::fmt::Write;

use super::compiled::{pass_bit, CompiledMap};
use super::geometry::{centerline, P3};
use super::lanelet::LaneletMap;
use super::routing::{Relation, RoutingGraph};
use super::rules::{LaneletRef, Participant};

/// Distance along the routes of `possiblePaths` in the dump (metres).
pub const PATH_LENGTH_M: f64 = 100.0;

/// The centre line of a lanelet in its own direction (custom centre line if the map has one).
pub fn lanelet_centerline(map: &LaneletMap, index: u32) -> Vec<P3> {
    let l = &map.lanelets[index as usize];
    if let Some(ls) = l.centerline_ls {
        return map.linestrings[ls as usize]
            .points
            .iter()
            .map(|&p| {
                let q = &map.points[p as usize];
                [q.x, q.y, q.z]
            })
            .collect();
    }
    let pts = |b| {
        map.bound_points(b)
            .map(|p| (p.id, [p.x, p.y, p.z]))
            .collect::<Vec<_>>()
    };
    centerline(&pts(l.left), &pts(l.right))
}

fn signed(c: &CompiledMap, r: LaneletRef) -> i64 {
    let id = c.lanelet_id[r.index as usize];
    if r.inverted {
        -id
    } else {
        id
    }
}

fn json_f(v: f64) -> String {
    // Shortest round-trip representation, as Python's json writes floats.
    let s = format!("{v:?}");
    if s.contains('e') || s.contains('.') || s.contains("inf") || s.contains("NaN") {
        s
    } else {
        format!("{s}.0")
    }
}

/// The JSON dump of a compiled map (see the module docs; the schema is in docs/maps.md).
pub fn dump_json(c: &CompiledMap) -> String {
    let graph = RoutingGraph::from_compiled(c);
    let mut s = String::new();
    let origin = match c.origin {
        Some((lat, lon)) => format!("[{}, {}]", json_f(lat), json_f(lon)),
        None => "null".to_string(),
    };
    let _ = write!(s, "{{\"origin\": {origin}, \"points\": {{");
    for (i, (id, p)) in c.point_id.iter().zip(&c.point_xy).enumerate() {
        let _ = write!(
            s,
            "{}\"{}\": [{}, {}]",
            if i > 0 { ", " } else { "" },
            id,
            json_f(p[0]),
            json_f(p[1])
        );
    }
    s.push_str("}, \"lanelets\": [");
    let parts = [
        Participant::Vehicle,
        Participant::Pedestrian,
        Participant::Bicycle,
    ];
    for i in 0..c.num_lanelets() {
        let cl2 = c.center(i);
        let pass = |inverted: bool| -> String {
            let items: Vec<String> = parts
                .iter()
                .map(|&p| {
                    format!(
                        "\"{}\": {}",
                        p.name(),
                        c.lanelet_pass[i] & pass_bit(p, inverted) != 0
                    )
                })
                .collect();
            format!("{{{}}}", items.join(", "))
        };
        let _ = write!(
            s,
            "{}{{\"id\": {}, \"left\": {}, \"right\": {}, \"centerline\": [{}], \"length\": {}, \"passable\": {}, \"passable_inverted\": {}, \"routing\": {{",
            if i > 0 { ", " } else { "" },
            c.lanelet_id[i],
            c.lanelet_left_ls[i],
            c.lanelet_right_ls[i],
            cl2.iter().map(|p| format!("[{}, {}]", json_f(p[0]), json_f(p[1]))).collect::<Vec<_>>().join(", "),
            json_f(c.lanelet_length[i]),
            pass(false),
            pass(true)
        );
        let mut first = true;
        for inverted in [false, true] {
            let r = LaneletRef {
                index: i as u32,
                inverted,
            };
            let Some(v) = graph.vertex(r) else { continue };
            let ids = |vs: Vec<u32>| -> String {
                let mut x: Vec<i64> = vs
                    .iter()
                    .map(|&u| signed(c, graph.vertices[u as usize]))
                    .collect();
                x.sort_unstable();
                format!(
                    "[{}]",
                    x.iter()
                        .map(|v| v.to_string())
                        .collect::<Vec<_>>()
                        .join(", ")
                )
            };
            let one = |rel: Relation| -> String {
                graph
                    .related(v, rel)
                    .next()
                    .map_or("null".to_string(), |u| {
                        signed(c, graph.vertices[u as usize]).to_string()
                    })
            };
            let paths = |lc: bool| -> String {
                let mut ps: Vec<Vec<i64>> = graph
                    .possible_paths(v, PATH_LENGTH_M, lc)
                    .iter()
                    .map(|p| {
                        p.iter()
                            .map(|&u| signed(c, graph.vertices[u as usize]))
                            .collect()
                    })
                    .collect();
                ps.sort();
                format!(
                    "[{}]",
                    ps.iter()
                        .map(|p| format!(
                            "[{}]",
                            p.iter()
                                .map(|x| x.to_string())
                                .collect::<Vec<_>>()
                                .join(", ")
                        ))
                        .collect::<Vec<_>>()
                        .join(", ")
                )
            };
            let _ = write!(
                s,
                "{}\"{}\": {{\"following\": {}, \"previous\": {}, \"left\": {}, \"right\": {}, \"adjacent_left\": {}, \"adjacent_right\": {}, \"conflicting\": {}, \"paths\": {}, \"paths_no_lane_change\": {}}}",
                if first { "" } else { ", " },
                signed(c, r),
                ids(graph.related(v, Relation::Successor).collect()),
                ids(graph.previous(v)),
                one(Relation::Left),
                one(Relation::Right),
                one(Relation::AdjacentLeft),
                one(Relation::AdjacentRight),
                ids(graph.related(v, Relation::Conflicting).collect()),
                paths(true),
                paths(false)
            );
            first = false;
        }
        s.push_str("}}");
    }
    s.push_str("]}");
    s
}
