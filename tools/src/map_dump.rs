//! The map as JSON, in the layout of the lanelet2 reference dump (`python -m trajgraph_ref l2dump`), so that the
//! two can be compared element by element.

use trajgraph::map::compiled::{pass_bit, CompiledMap};
use trajgraph::map::routing::{Relation, RoutingGraph};
use trajgraph::map::rules::{LaneletRef, Participant};

/// Distance along the routes of `possiblePaths` in the dump (metres).
pub const PATH_LENGTH_M: f64 = 100.0;

fn signed(c: &CompiledMap, r: LaneletRef) -> i64 {
    let id = c.lanelet_id[r.index as usize];
    if r.inverted {
        -id
    } else {
        id
    }
}

/// The JSON dump of a compiled map (see the module docs; the schema is in docs/maps.md). Written with serde_json,
/// so every value is valid JSON whatever the map holds (a non-finite number would be `null`).
pub fn dump_json(c: &CompiledMap) -> String {
    use serde_json::{json, Map, Value};
    let graph = RoutingGraph::from_stored(&c.vertex, &c.edge_ptr, &c.edge, &c.edge_cost);
    let origin = c.origin.map_or(Value::Null, |(lat, lon)| json!([lat, lon]));
    let points: Map<String, Value> = c
        .point_id
        .iter()
        .zip(&c.point_xy)
        .map(|(id, p)| (id.to_string(), json!([p[0], p[1]])))
        .collect();
    let parts = [
        Participant::Vehicle,
        Participant::Pedestrian,
        Participant::Bicycle,
    ];
    let ids = |vs: Vec<u32>| -> Vec<i64> {
        let mut x: Vec<i64> = vs
            .iter()
            .map(|&u| signed(c, graph.vertices[u as usize]))
            .collect();
        x.sort_unstable();
        x
    };
    let mut lanelets = Vec::with_capacity(c.num_lanelets());
    for i in 0..c.num_lanelets() {
        let pass = |inverted: bool| -> Map<String, Value> {
            parts
                .iter()
                .map(|&p| {
                    let ok = c.lanelet_pass[i] & pass_bit(p, inverted) != 0;
                    (p.name().to_string(), Value::Bool(ok))
                })
                .collect()
        };
        let mut routing = Map::new();
        for inverted in [false, true] {
            let r = LaneletRef {
                index: i as u32,
                inverted,
            };
            let Some(v) = graph.vertex(r) else { continue };
            let one = |rel: Relation| -> Value {
                graph.related(v, rel).next().map_or(Value::Null, |u| {
                    json!(signed(c, graph.vertices[u as usize]))
                })
            };
            let paths = |lc: bool| -> Vec<Vec<i64>> {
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
                ps
            };
            routing.insert(
                signed(c, r).to_string(),
                json!({
                    "following": ids(graph.related(v, Relation::Successor).collect()),
                    "previous": ids(graph.previous(v)),
                    "left": one(Relation::Left),
                    "right": one(Relation::Right),
                    "adjacent_left": one(Relation::AdjacentLeft),
                    "adjacent_right": one(Relation::AdjacentRight),
                    "conflicting": ids(graph.related(v, Relation::Conflicting).collect()),
                    "paths": paths(true),
                    "paths_no_lane_change": paths(false),
                }),
            );
        }
        let centerline: Vec<[f64; 2]> = c.center(i).iter().map(|p| [p[0], p[1]]).collect();
        lanelets.push(json!({
            "id": c.lanelet_id[i],
            "left": c.lanelet_left_ls[i],
            "right": c.lanelet_right_ls[i],
            "centerline": centerline,
            "length": c.lanelet_length[i],
            "passable": pass(false),
            "passable_inverted": pass(true),
            "routing": routing,
        }));
    }
    json!({"origin": origin, "points": points, "lanelets": lanelets}).to_string()
}
